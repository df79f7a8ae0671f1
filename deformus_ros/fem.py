"""Stage A: linear elasticity of the phantom, factorised once and condensed onto the top surface the probe
can reach.

Quasi-static small-strain elasticity with per-element Lame parameters, assembled with scikit-fem (P1, or
P2 for near-incompressible tissue, which P1 locks for). Bottom fixed, sides and top traction-free; void
tissues are not meshed. Because the stiffness never changes, a frame only needs the compliance of the
reachable top-surface nodes, C = (K^-1)_BB: the inverse of the Schur complement of K onto those DOFs. MKL
PARDISO computes that Schur complement directly from a partial factorisation (seconds, where solving for
every column would take minutes); SciPy's SuperLU is the fallback when PARDISO is missing.

Everything a frame needs is cached on disk by the scene's geometry hash, and in memory per process.
"""
from __future__ import annotations

import ctypes
import hashlib
import os
import tempfile
import time
from dataclasses import dataclass, field

# Frames must be bit-identical run to run. MKL (PARDISO) otherwise picks its thread count and code path
# at run time, by load and CPU, and reorders its sums; fix both before pypardiso loads MKL.
os.environ.setdefault("MKL_NUM_THREADS", "1")
os.environ.setdefault("MKL_DYNAMIC", "FALSE")
os.environ.setdefault("MKL_CBWR", "COMPATIBLE")

import numba  # noqa: E402
import numpy as np  # noqa: E402
import scipy.linalg  # noqa: E402
import scipy.sparse as sp  # noqa: E402

from .mesh import TetMesh, build_mesh, mesh_key  # noqa: E402
from .paths import cache_dir  # noqa: E402
from .scene import Scene  # noqa: E402

FEM_FORMAT_VERSION = 2
SUPPORTS = ("fixed", "roller")
# P2 local edges as scikit-fem numbers them for a tetrahedron (checked against mesh.t2e at build time).
P2_LOCAL_EDGES = ((0, 1), (1, 2), (0, 2), (0, 3), (1, 3), (2, 3))
_MEMORY: dict[str, "Mechanics"] = {}


@dataclass(frozen=True, eq=False)
class Mechanics:
    key: str
    mesh: TetMesh
    order: int  # 1 (P1) or 2 (P2)
    points_m: np.ndarray  # (P, 3) finite-element nodes: mesh vertices, then edge midpoints for P2
    element_points: np.ndarray  # (M, 4 or 10) point indices per element (vertices, then P2_LOCAL_EDGES)
    point_dofs: np.ndarray  # (P, 3) global DOF of each point's x, y, z displacement
    stiffness: sp.csr_matrix  # full K (reactions at the support need the fixed rows)
    fixed_dofs: np.ndarray
    free_order: np.ndarray  # free DOFs in factorised order: interior first, condensed last
    condensed_points: np.ndarray  # (B,) top-surface points in the probe's reach
    compliance: np.ndarray  # (3B, 3B) displacement of condensed DOFs per unit nodal force
    nodal_area_m2: np.ndarray  # (B,) top-surface area each condensed point carries (contact area)
    load_area_m2: np.ndarray  # (B,) nodal force per unit uniform traction (P2: 0 at vertices)
    surface_mass: sp.csr_matrix  # (B, B) nodal forces = surface_mass @ traction (P1: lumped areas)
    uncondensed_top_points: np.ndarray  # top-surface points outside the reach
    seconds: dict  # precompute timings (from the run that built the cache)
    loaded_from_cache: bool = False
    _runtime: dict = field(default_factory=dict, repr=False)

    @property
    def condensed_points_m(self) -> np.ndarray:
        return self.points_m[self.condensed_points]

    def factorisation(self) -> "_Factorisation":
        if "factor" not in self._runtime:
            ordered = self.stiffness[self.free_order][:, self.free_order]
            self._runtime["factor"] = _Factorisation(ordered)
        return self._runtime["factor"]

    def displacement_from_condensed_forces(self, condensed_forces_n: np.ndarray) -> np.ndarray:
        """Displacement of every point (P x 3) under nodal forces (B x 3) on the condensed points only."""
        rhs = np.zeros(len(self.free_order))
        rhs[len(self.free_order) - condensed_forces_n.size:] = condensed_forces_n.ravel()
        u = np.zeros(self.stiffness.shape[0])
        u[self.free_order] = self.factorisation().solve(rhs)
        return u[self.point_dofs]

    def support_reaction_n(self, point_displacement_m: np.ndarray) -> np.ndarray:
        """Total force (3,) the support exerts on the tissue for a displacement field (P x 3)."""
        u = np.zeros(self.stiffness.shape[0])
        u[self.point_dofs] = point_displacement_m
        reaction = np.zeros(self.stiffness.shape[0])
        reaction[self.fixed_dofs] = (self.stiffness[self.fixed_dofs] @ u)
        return reaction[self.point_dofs].sum(axis=0)


def precompute(scene: Scene, *, bottom_support: str = "fixed",
               embed_circles_m: tuple[tuple[float, float, float], ...] = (),
               use_cache: bool = True) -> Mechanics:
    """Mesh, assemble, factorise and condense (or load all of it from the caches).

    `bottom_support`: "fixed" (the scene's model) or "roller" (bottom free to slide, rigid motions pinned
    at two bottom corners: a validation test's uniaxial state). `embed_circles_m`: see `mesh.build_mesh`.
    """
    if bottom_support not in SUPPORTS:
        raise ValueError(f"bottom_support: got {bottom_support!r}, expected one of {SUPPORTS}")
    key = _fem_key(scene, bottom_support, embed_circles_m)
    if use_cache and key in _MEMORY:
        return _MEMORY[key]
    path = cache_dir() / f"fem-{key}.npz"
    mesh = build_mesh(scene, embed_circles_m=embed_circles_m, use_cache=use_cache)
    if use_cache and path.is_file():
        mechanics = _load(path, key, mesh)
    else:
        mechanics = _build(scene, mesh, bottom_support, key)
        if use_cache:
            _save(path, mechanics)
    # A frame's field recovery and point location need these; pay for them at start, not in frame 1.
    mechanics.factorisation()
    from .contact import prepare_point_location
    prepare_point_location(mechanics)
    if use_cache:
        _MEMORY[key] = mechanics
    return mechanics


def _fem_key(scene: Scene, bottom_support: str, embed_circles_m) -> str:
    options = f"{FEM_FORMAT_VERSION}-{bottom_support}-{scene.mesh.element_order}"
    digest = hashlib.sha256(options.encode()).hexdigest()[:8]
    return f"{mesh_key(scene, embed_circles_m)}-{digest}"


# --------------------------------------------------------------------------------------------- building
def _build(scene: Scene, tet_mesh: TetMesh, bottom_support: str, key: str) -> Mechanics:
    from skfem import Basis, BilinearForm, ElementTetP1, ElementTetP2, ElementVector, MeshTet, asm
    from skfem.helpers import ddot, div, sym_grad

    seconds = {"mesh": tet_mesh.quality.seconds}
    start = time.perf_counter()
    order = scene.mesh.element_order
    mesh = MeshTet(tet_mesh.nodes_m.T.copy(), tet_mesh.tets.T.copy())
    basis = Basis(mesh, ElementVector(ElementTetP2() if order == 2 else ElementTetP1()))
    # scikit-fem sorts each element's vertices; the labels stay with the element index.
    young = np.array([m.youngs_modulus_pa for m in scene.materials])[tet_mesh.labels]
    poisson = np.array([m.poisson_ratio for m in scene.materials])[tet_mesh.labels]
    lame_lambda = young * poisson / ((1 + poisson) * (1 - 2 * poisson))
    lame_mu = young / (2 * (1 + poisson))
    n_quadrature = basis.X.shape[1]

    @BilinearForm
    def elasticity(u, v, w):
        return w.lame_lambda * div(u) * div(v) + 2 * w.lame_mu * ddot(sym_grad(u), sym_grad(v))

    stiffness = asm(elasticity, basis,
                    lame_lambda=np.repeat(lame_lambda[:, None], n_quadrature, axis=1),
                    lame_mu=np.repeat(lame_mu[:, None], n_quadrature, axis=1)).tocsr()
    seconds["assembly"] = time.perf_counter() - start

    t = mesh.t.T
    if order == 2:
        points = np.vstack([mesh.p.T, mesh.p[:, mesh.edges].mean(axis=1).T])
        edges = mesh.t2e.T
        for j, (a, b) in enumerate(P2_LOCAL_EDGES):
            pair = np.sort(np.stack([t[:, a], t[:, b]]), axis=0)
            assert np.array_equal(pair, mesh.edges[:, edges[:, j]]), "scikit-fem changed its P2 edge order"
        element_points = np.hstack([t, mesh.nvertices + edges])
        point_dofs = np.vstack([basis.nodal_dofs.T, basis.edge_dofs.T])
    else:
        points, element_points, point_dofs = mesh.p.T.copy(), t.copy(), basis.nodal_dofs.T.copy()

    box = scene.box
    fixed_dofs = _support_dofs(points, point_dofs, box, bottom_support)
    top = np.flatnonzero(points[:, 2] == 0.0)
    reach_x, reach_y = scene.mesh.reach_x_m * (1 + 1e-9), scene.mesh.reach_y_m * (1 + 1e-9)
    in_reach = (np.abs(points[top, 0]) <= reach_x) & (np.abs(points[top, 1]) <= reach_y)
    condensed_points, uncondensed_top = top[in_reach], top[~in_reach]
    condensed_dofs = point_dofs[condensed_points].ravel()
    free = np.ones(stiffness.shape[0], dtype=bool)
    free[fixed_dofs] = False
    free[condensed_dofs] = False
    free_order = np.concatenate([np.flatnonzero(free), condensed_dofs])

    start = time.perf_counter()
    ordered = stiffness[free_order][:, free_order].tocsr()
    schur = _schur_complement(ordered, len(condensed_dofs))
    seconds["schur"] = time.perf_counter() - start
    start = time.perf_counter()
    compliance = _spd_inverse(schur)
    seconds["inverse"] = time.perf_counter() - start

    area = _top_nodal_area(mesh, points, order)
    surface_mass = _top_surface_mass(mesh, points, order, condensed_points, area)
    return Mechanics(key=key, mesh=tet_mesh, order=order, points_m=points, element_points=element_points,
                     point_dofs=point_dofs, stiffness=stiffness, fixed_dofs=fixed_dofs, free_order=free_order,
                     condensed_points=condensed_points, compliance=compliance,
                     nodal_area_m2=area[condensed_points], uncondensed_top_points=uncondensed_top,
                     load_area_m2=np.asarray(surface_mass.sum(axis=1)).ravel(), surface_mass=surface_mass,
                     seconds=seconds)


def _support_dofs(points, point_dofs, box, bottom_support: str) -> np.ndarray:
    bottom = np.flatnonzero(points[:, 2] <= -box.depth_m + 1e-9 * box.depth_m)
    if bottom_support == "fixed":
        return np.sort(point_dofs[bottom].ravel())
    # Roller: z held everywhere on the bottom; x, y at one corner and y at the next corner along x remove
    # the in-plane rigid motions without restraining the lateral (Poisson) expansion.
    lo, hi = box.lower_m, box.upper_m
    corner = bottom[np.argmin(np.linalg.norm(points[bottom] - lo, axis=1))]
    along_x = bottom[np.argmin(np.linalg.norm(points[bottom] - [hi[0], lo[1], lo[2]], axis=1))]
    dofs = [point_dofs[bottom, 2], point_dofs[corner, :2], point_dofs[along_x, 1:2]]
    return np.unique(np.concatenate(dofs))


def _top_nodal_area(mesh, points: np.ndarray, order: int) -> np.ndarray:
    """Area of the top surface each point carries. P2 vertex shape functions integrate to zero on a
    triangle, so P2 areas come from the triangle split at its edge midpoints (vertex A/12, midpoint A/4)."""
    facets = mesh.facets[:, mesh.boundary_facets()]
    facets = facets[:, np.all(points[facets, 2] == 0.0, axis=0)]
    a, b, c = (points[facets[k]] for k in range(3))
    tri_area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    area = np.zeros(len(points))
    if order == 1:
        for k in range(3):
            np.add.at(area, facets[k], tri_area / 3)
        return area
    edge_code = mesh.edges[0].astype(np.int64) * mesh.nvertices + mesh.edges[1]
    sorter = np.argsort(edge_code)
    for k in range(3):
        np.add.at(area, facets[k], tri_area / 12)
        i, j = np.sort(np.stack([facets[k], facets[(k + 1) % 3]]), axis=0)
        edge = sorter[np.searchsorted(edge_code, i.astype(np.int64) * mesh.nvertices + j, sorter=sorter)]
        np.add.at(area, mesh.nvertices + edge, tri_area / 4)
    return area


# Consistent mass matrix of the 6-node triangle (corners, then midsides 01, 12, 20), times 180 / area.
_P2_TRIANGLE_MASS = np.array([[6, -1, -1, 0, -4, 0], [-1, 6, -1, 0, 0, -4], [-1, -1, 6, -4, 0, 0],
                              [0, 0, -4, 32, 16, 16], [-4, 0, 0, 16, 32, 16], [0, -4, 0, 16, 16, 32]]) / 180


def _top_surface_mass(mesh, points, order, condensed_points, area) -> sp.csr_matrix:
    """Maps a traction on the condensed top surface to nodal forces. P1 uses the lumped areas (a uniform
    pressure gives exactly those forces); P2 needs the consistent matrix, since its vertex forces under a
    uniform pressure are zero and pressure = force / area would be wrong at every node."""
    index = np.full(len(points), -1)
    index[condensed_points] = np.arange(len(condensed_points))
    if order == 1:
        return sp.diags(area[condensed_points]).tocsr()
    facets = mesh.facets[:, mesh.boundary_facets()]
    facets = facets[:, np.all(points[facets, 2] == 0.0, axis=0)]
    edge_code = mesh.edges[0].astype(np.int64) * mesh.nvertices + mesh.edges[1]
    sorter = np.argsort(edge_code)
    local = [facets[0], facets[1], facets[2]]
    for k in range(3):
        i, j = np.sort(np.stack([facets[k], facets[(k + 1) % 3]]), axis=0)
        local.append(mesh.nvertices + sorter[np.searchsorted(edge_code, i.astype(np.int64) * mesh.nvertices + j,
                                                             sorter=sorter)])
    local = index[np.stack(local)]  # (6, F)
    keep = np.all(local >= 0, axis=0)
    local = local[:, keep]
    a, b, c = (points[facets[k, keep]] for k in range(3))
    tri_area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    rows = np.repeat(local, 6, axis=0)
    cols = np.tile(local, (6, 1))
    values = _P2_TRIANGLE_MASS.reshape(-1, 1) * tri_area
    n = len(condensed_points)
    return sp.csr_matrix((values.ravel(), (rows.ravel(), cols.ravel())), shape=(n, n))


def _spd_inverse(matrix: np.ndarray) -> np.ndarray:
    factor, info = scipy.linalg.lapack.dpotrf(matrix, lower=False, clean=False, overwrite_a=False)
    if info != 0:
        raise np.linalg.LinAlgError(f"Schur complement is not positive definite (dpotrf info {info})")
    inverse, info = scipy.linalg.lapack.dpotri(factor, lower=False, overwrite_c=True)
    if info != 0:
        raise np.linalg.LinAlgError(f"dpotri info {info}")
    upper = np.triu(inverse)
    return upper + np.triu(inverse, 1).T


# --------------------------------------------------------------------------------------------- solvers
def _pardiso_library():
    try:
        import pypardiso
        solver = pypardiso.PyPardisoSolver(mtype=2)
        return solver._mkl_pardiso, solver._pt_type
    except Exception:  # pypardiso missing or MKL not loadable: SciPy fallback
        return None


_PARDISO = _pardiso_library()


class _Pardiso:
    """Thin ctypes handle on MKL PARDISO for a symmetric positive definite matrix (upper triangle)."""

    def __init__(self, matrix: sp.csr_matrix, schur_size: int = 0):
        self._call_fn, pt_type = _PARDISO
        self.pt = np.zeros(64, dtype=pt_type[1])
        self._pt_ctype = pt_type[0]
        self.iparm = np.zeros(64, dtype=np.int32)
        self.iparm[0] = 1  # the values below replace the defaults
        self.iparm[1] = 2  # METIS nested dissection (serial: the same ordering every run)
        self.iparm[9] = 8  # pivot perturbation 1e-8
        self.iparm[34] = 1  # zero-based indices
        upper = sp.triu(matrix, format="csr")
        upper.sort_indices()
        self.n = upper.shape[0]
        self.indptr = upper.indptr.astype(np.int32)
        self.indices = upper.indices.astype(np.int32)
        self.data = np.ascontiguousarray(upper.data, dtype=np.float64)
        self.perm = np.zeros(self.n, dtype=np.int32)
        self.schur = None
        if schur_size:
            self.iparm[35] = 1  # Schur complement of the last `schur_size` rows, returned dense
            self.perm[self.n - schur_size:] = 1
            out = np.zeros(schur_size * schur_size)
            self._call(12, np.zeros(self.n), out)
            self.schur = out.reshape(schur_size, schur_size)
        else:
            self._call(12, np.zeros(self.n), np.zeros(self.n))

    def _call(self, phase: int, rhs: np.ndarray, out: np.ndarray, nrhs: int = 1):
        error = ctypes.c_int32(0)
        int_p, double_p = ctypes.POINTER(ctypes.c_int32), ctypes.POINTER(ctypes.c_double)
        one = ctypes.c_int32(1)
        self._call_fn(self.pt.ctypes.data_as(ctypes.POINTER(self._pt_ctype)), ctypes.byref(one),
                      ctypes.byref(one), ctypes.byref(ctypes.c_int32(2)), ctypes.byref(ctypes.c_int32(phase)),
                      ctypes.byref(ctypes.c_int32(self.n)), self.data.ctypes.data_as(double_p),
                      self.indptr.ctypes.data_as(int_p), self.indices.ctypes.data_as(int_p),
                      self.perm.ctypes.data_as(int_p), ctypes.byref(ctypes.c_int32(nrhs)),
                      self.iparm.ctypes.data_as(int_p), ctypes.byref(ctypes.c_int32(0)),
                      rhs.ctypes.data_as(double_p), out.ctypes.data_as(double_p), ctypes.byref(error))
        if error.value != 0:
            raise RuntimeError(f"MKL PARDISO phase {phase} failed with error {error.value}")

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        rhs = np.ascontiguousarray(rhs, dtype=np.float64)
        out = np.zeros_like(rhs)
        self._call(33, rhs, out)
        return out

    def __del__(self):
        try:
            self._call(-1, np.zeros(1), np.zeros(1))
        except Exception:
            pass


class _Factorisation:
    def __init__(self, matrix: sp.csr_matrix):
        if _PARDISO is not None:
            self._solver = _Pardiso(matrix)
            self.solve = self._solver.solve
        else:
            import scipy.sparse.linalg as spla
            self.solve = spla.splu(matrix.tocsc()).solve


def _schur_complement(ordered: sp.csr_matrix, size: int) -> np.ndarray:
    """S = K_BB - K_BI K_II^-1 K_IB for the last `size` rows/columns of `ordered`."""
    if _PARDISO is not None:
        return _Pardiso(ordered, schur_size=size).schur
    import scipy.sparse.linalg as spla
    n_interior = ordered.shape[0] - size
    k_ii = ordered[:n_interior, :n_interior].tocsc()
    k_ib = ordered[:n_interior, n_interior:].toarray()
    return ordered[n_interior:, n_interior:].toarray() - k_ib.T @ spla.splu(k_ii).solve(k_ib)


# --------------------------------------------------------------------------------------------- cache
_ARRAYS = ("points_m", "element_points", "point_dofs", "fixed_dofs", "free_order", "condensed_points",
           "compliance", "nodal_area_m2", "load_area_m2", "uncondensed_top_points")


def _save(path, mechanics: Mechanics) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".npz")
    os.close(fd)
    k = mechanics.stiffness
    mass = mechanics.surface_mass
    np.savez(tmp, order=mechanics.order, k_data=k.data, k_indices=k.indices, k_indptr=k.indptr,
             k_shape=np.array(k.shape), m_data=mass.data, m_indices=mass.indices, m_indptr=mass.indptr,
             seconds_keys=np.array(list(mechanics.seconds)),
             seconds_values=np.array(list(mechanics.seconds.values())),
             **{name: getattr(mechanics, name) for name in _ARRAYS})
    os.replace(tmp, path)


def _load(path, key: str, mesh: TetMesh) -> Mechanics:
    with np.load(path) as data:
        stiffness = sp.csr_matrix((data["k_data"], data["k_indices"], data["k_indptr"]),
                                  shape=tuple(data["k_shape"]))
        seconds = dict(zip(data["seconds_keys"].tolist(), data["seconds_values"].tolist()))
        arrays = {name: data[name] for name in _ARRAYS}
        n = len(arrays["condensed_points"])
        arrays["surface_mass"] = sp.csr_matrix((data["m_data"], data["m_indices"], data["m_indptr"]), shape=(n, n))
        order = int(data["order"])
    return Mechanics(key=key, mesh=mesh, order=order, stiffness=stiffness, seconds=seconds,
                     loaded_from_cache=True, **arrays)


# --------------------------------------------------------------------------------------------- fields
def element_gradients(mechanics: Mechanics) -> tuple[np.ndarray, np.ndarray]:
    """Per element: the first vertex (M x 3) and the inverse Jacobian J^-1 (M x 3 x 3) that maps x - v0 to
    the barycentric coordinates (lambda1, lambda2, lambda3); its rows are grad lambda1..3."""
    if "geometry" not in mechanics._runtime:
        vertices = mechanics.points_m[mechanics.element_points[:, :4]]
        jacobian = np.transpose(vertices[:, 1:] - vertices[:, :1], (0, 2, 1))
        mechanics._runtime["geometry"] = (vertices[:, 0].copy(), np.linalg.inv(jacobian))
    return mechanics._runtime["geometry"]


def shape_functions(order: int, bary: np.ndarray) -> np.ndarray:
    """Shape-function values (N x 4 or N x 10) at barycentric coordinates (N x 4)."""
    if order == 1:
        return bary
    vertex = bary * (2 * bary - 1)
    edge = np.stack([4 * bary[:, a] * bary[:, b] for a, b in P2_LOCAL_EDGES], axis=1)
    return np.hstack([vertex, edge])


def deformation_gradient_det(mechanics: Mechanics, point_displacement_m: np.ndarray) -> np.ndarray:
    """Smallest det F = det(I + grad u) of each element (M,), evaluated at its vertices and centroid (P1:
    constant). Positive everywhere means no element is inverted."""
    _, inverse_jacobian = element_gradients(mechanics)
    if mechanics.order == 1:
        return _p1_det_f(np.ascontiguousarray(point_displacement_m), mechanics.element_points, inverse_jacobian)
    grad_bary = np.concatenate([-inverse_jacobian.sum(axis=1, keepdims=True), inverse_jacobian], axis=1)
    u = point_displacement_m[mechanics.element_points]  # (M, n_local, 3)
    smallest = np.full(len(u), np.inf)
    for bary in [*np.eye(4), np.full(4, 0.25)]:
        d_vertex = np.diag(4 * bary - 1)
        d_edge = np.zeros((6, 4))
        for j, (a, b) in enumerate(P2_LOCAL_EDGES):
            d_edge[j, a], d_edge[j, b] = 4 * bary[b], 4 * bary[a]
        grad_shape = np.vstack([d_vertex, d_edge]) @ grad_bary  # (M, 10, 3)
        grad_u = np.einsum("mkc,mkd->mcd", u, grad_shape)
        smallest = np.minimum(smallest, np.linalg.det(np.eye(3) + grad_u))
    return smallest


@numba.njit(cache=True)
def _p1_det_f(u, elements, inverse_jacobian):
    out = np.empty(elements.shape[0])
    f = np.empty((3, 3))
    for e in range(elements.shape[0]):
        for c in range(3):
            for d in range(3):
                # grad lambda_k = row k-1 of J^-1 (k = 1..3); grad lambda_0 = -(their sum)
                g = 0.0
                for k in range(3):
                    g += (u[elements[e, k + 1], c] - u[elements[e, 0], c]) * inverse_jacobian[e, k, d]
                f[c, d] = g + (1.0 if c == d else 0.0)
        out[e] = (f[0, 0] * (f[1, 1] * f[2, 2] - f[1, 2] * f[2, 1])
                  - f[0, 1] * (f[1, 0] * f[2, 2] - f[1, 2] * f[2, 0])
                  + f[0, 2] * (f[1, 0] * f[2, 1] - f[1, 1] * f[2, 0]))
    return out
