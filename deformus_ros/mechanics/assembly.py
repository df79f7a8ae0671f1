"""Stage A: linear elasticity of the phantom, assembled and factorised once.

Quasi-static small-strain elasticity with per-element Lame parameters, assembled with scikit-fem (P1 with
its volume change shared over small patches of elements so it does not lock, `volume_patches.py`; or P2 for
near-incompressible tissue). Bottom fixed, sides and top traction-free; void
tissues are not meshed. The stiffness never changes, so it is assembled once per scene and cached on disk
by the scene's geometry hash (and in memory per process); its factorisation serves every frame's field
recovery. Contact is condensed onto tiles of the top surface where the probe is (`condensation.py`).
"""
from __future__ import annotations

import hashlib
import os
import tempfile
import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from ..paths import cache_dir
from ..scene import Scene
from .fields import (P2_LOCAL_EDGES, averaged_deformation, deformation_gradient_det, displacement_at,
                     prepare_point_location)
from .mesh import TetMesh, build_mesh, mesh_key
from .solver import Factorisation
from .volume_patches import patch_lame_lambda, volume_constraint, volume_patches

FEM_FORMAT_VERSION = 5
# A recovered field is accepted at this relative residual |f - K u| / |f|. In one single-precision solve the
# default mesh reaches 0.6-1.2e-4 along the freehand sweep, where the displacement's error is 0.3-2e-4 of its
# largest value (at most 0.6 um: a three-hundredth of a wavelength, far below what moves speckle). The contact
# tile's own points take the tile's exact double-precision displacements (`contact.py`), so the contact
# checks never see this error.
RECOVERY_RESIDUAL_TOLERANCE = 5e-4
MAX_RECOVERY_REFINEMENTS = 2
PRESS_LOAD_RADIUS_M = 10e-3
SUPPORTS = ("fixed", "roller")
_MEMORY: dict[str, "Mechanics"] = {}


class FieldRecoveryError(RuntimeError):
    """A displacement field that no solve recovers to RECOVERY_RESIDUAL_TOLERANCE."""


@dataclass(frozen=True, eq=False)
class Mechanics:
    key: str
    mesh: TetMesh
    order: int  # 1 (P1) or 2 (P2)
    points_m: np.ndarray  # (P, 3) finite-element nodes: mesh vertices, then edge midpoints for P2
    element_points: np.ndarray  # (M, 4 or 10) point indices per element (vertices, then P2_LOCAL_EDGES)
    element_patch: np.ndarray  # (M,) each element's volume patch (`volume_patches.py`; its own for P2)
    # (patches,) each patch's lambda where the stiffness takes the volume term over patches
    # (`volume_patches.volume_constraint`); empty where each element takes its own (P2, one a patch)
    patch_lame_lambda_pa: np.ndarray
    point_dofs: np.ndarray  # (P, 3) global DOF of each point's x, y, z displacement
    stiffness: sp.csr_matrix  # full K (reactions at the support need the fixed rows)
    fixed_dofs: np.ndarray
    top_points: np.ndarray  # (T,) points on the undeformed skin (the top surface z = 0 of a box)
    top_nodal_area_m2: np.ndarray  # (T,) top-surface area each top point carries (contact area)
    top_load_area_m2: np.ndarray  # (T,) nodal force per unit uniform traction (P1: the area; P2: 0 at vertices)
    seconds: dict  # precompute timings (from the run that built the cache)
    use_cache: bool = True  # contact tiles are cached on disk too
    loaded_from_cache: bool = False
    _runtime: dict = field(default_factory=dict, repr=False)

    @property
    def top_points_m(self) -> np.ndarray:
        return self.points_m[self.top_points]

    @property
    def free_dofs(self) -> np.ndarray:
        if "free" not in self._runtime:
            free = np.ones(self.stiffness.shape[0], dtype=bool)
            free[self.fixed_dofs] = False
            self._runtime["free"] = np.flatnonzero(free)
        return self._runtime["free"]

    def factorisation(self) -> Factorisation:
        """The stiffness factorised in double precision: the recovery factor where single precision does not
        resolve this stiffness, else built only where a frame's recovery misses its residual tolerance
        (`displacement_from_forces`)."""
        if "double" not in self._runtime:
            self._runtime["double"] = Factorisation(self.free_stiffness)
        return self._runtime["double"]

    def recovery_factor(self) -> Factorisation:
        """The factorised stiffness that recovers every frame's field and preconditions the neo-Hookean
        tangent solves: in single precision, where it resolves this stiffness — a solve reads the whole factor
        from memory, so half the bytes take about two thirds of the time (82 -> 54 ms on the default mesh with
        each element its own volume, 2 cores) — and in double where it does not. Chosen once, by whether the
        single-precision factor reaches the recovery's residual tolerance for a press at the skin's centre
        (`_press_load`): tissue bonded to bone, a million times stiffer, leaves its solves 7 % off, where
        every frame would spend three solves in vain before falling back to double."""
        if "recovery" not in self._runtime:
            single = Factorisation(self.free_stiffness, single_precision=True)
            if _refined_solve(self.free_stiffness, single, self._press_load()[self.free_dofs]) is None:
                single = None  # one factorisation in memory at a time (nu = 0.4999 within 4 GiB)
            self._runtime["recovery"] = self.factorisation() if single is None else single
        return self._runtime["recovery"]

    def _press_load(self) -> np.ndarray:
        """Nodal forces (n_dofs,) of a unit traction along -z on the skin within PRESS_LOAD_RADIUS_M of its
        centre in x, y: a load like a probe's."""
        top = self.top_points_m
        pressed = np.linalg.norm(top[:, :2] - top[:, :2].mean(axis=0), axis=1) <= PRESS_LOAD_RADIUS_M
        load = np.zeros(self.stiffness.shape[0])
        load[self.point_dofs[self.top_points[pressed], 2]] = -self.top_load_area_m2[pressed]
        return load

    @property
    def free_stiffness(self) -> sp.csr_matrix:
        if "free_stiffness" not in self._runtime:
            free = self.free_dofs
            self._runtime["free_stiffness"] = self.stiffness[free][:, free].tocsr()
        return self._runtime["free_stiffness"]

    def displacement_from_forces(self, points: np.ndarray, forces_n: np.ndarray) -> np.ndarray:
        """Displacement of every point (P x 3) under nodal forces (B x 3) on the points `points` (B,).

        Solved with the recovery factor, its residual computed in double: accepted at a relative residual
        below RECOVERY_RESIDUAL_TOLERANCE, else refined (each step one more solve of the residual), and
        solved the same way with the double-precision factor if MAX_RECOVERY_REFINEMENTS do not reach it (a
        load that single precision resolves less well than the press that chose it). FieldRecoveryError
        where double precision does not reach it either."""
        load = np.zeros(self.stiffness.shape[0])
        load[self.point_dofs[points].ravel()] = np.asarray(forces_n, dtype=float).ravel()
        rhs = load[self.free_dofs]
        factor = self.recovery_factor()
        solution = _refined_solve(self.free_stiffness, factor, rhs)
        if solution is None and factor.single_precision:
            solution = _refined_solve(self.free_stiffness, self.factorisation(), rhs)
        if solution is None:
            raise FieldRecoveryError(f"the field recovery's double-precision solve misses its relative residual "
                                     f"tolerance {RECOVERY_RESIDUAL_TOLERANCE:g}: the stiffness is singular to "
                                     "working precision")
        u = np.zeros(self.stiffness.shape[0])
        u[self.free_dofs] = solution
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
               refine_half_extent_m: tuple[float, float] | None = None,
               use_cache: bool = True) -> Mechanics:
    """Mesh, assemble and factorise (or load the mesh and stiffness from the caches).

    `bottom_support`: "fixed" (the scene's model) or "roller" (bottom free to slide, rigid motions pinned
    at two bottom corners: a validation test's uniaxial state). `embed_circles_m` and
    `refine_half_extent_m`: see `mesh.build_mesh` (validation blocks).
    """
    if bottom_support not in SUPPORTS:
        raise ValueError(f"bottom_support: got {bottom_support!r}, expected one of {SUPPORTS}")
    key = _fem_key(scene, bottom_support, embed_circles_m, refine_half_extent_m)
    if use_cache and key in _MEMORY:
        return _MEMORY[key]
    path = cache_dir() / f"fem-{key}.npz"
    mesh = build_mesh(scene, embed_circles_m=embed_circles_m, refine_half_extent_m=refine_half_extent_m,
                      use_cache=use_cache)
    if use_cache and path.is_file():
        mechanics = _load(path, key, mesh)
    else:
        mechanics = _build(scene, mesh, bottom_support, key, use_cache)
        if use_cache:
            _save(path, mechanics)
    # A frame's field recovery and point location need these; pay for them at start, not in frame 1.
    start = time.perf_counter()
    mechanics.recovery_factor()
    mechanics.seconds["factorise"] = time.perf_counter() - start
    prepare_point_location(mechanics)
    _compile_field_kernels(mechanics)
    if use_cache:
        _MEMORY[key] = mechanics
    return mechanics


def _refined_solve(stiffness: sp.csr_matrix, factor: Factorisation, rhs: np.ndarray) -> np.ndarray | None:
    """The factor's solution of stiffness x = rhs, refined (each step a solve of the residual) up to
    MAX_RECOVERY_REFINEMENTS times until its relative residual, computed in double, is below
    RECOVERY_RESIDUAL_TOLERANCE; None where it does not get there."""
    solution = factor.solve(rhs)
    threshold = RECOVERY_RESIDUAL_TOLERANCE * np.linalg.norm(rhs)
    for refinement in range(MAX_RECOVERY_REFINEMENTS + 1):
        residual = rhs - stiffness @ solution
        if np.linalg.norm(residual) <= threshold:
            return solution
        if refinement < MAX_RECOVERY_REFINEMENTS:
            solution = solution + factor.solve(residual)
    return None


def _compile_field_kernels(mechanics: Mechanics) -> None:
    """Run point location, interpolation, det F and the strain measure once, so their JIT compilation (or
    cache load) is not a frame's."""
    at_rest = np.zeros_like(mechanics.points_m)
    displacement_at(mechanics, at_rest, mechanics.top_points_m[:1])
    deformation_gradient_det(mechanics, at_rest)
    averaged_deformation(mechanics, at_rest, within_xy_m=(np.zeros(2), np.zeros(2)))


def _fem_key(scene: Scene, bottom_support: str, embed_circles_m, refine_half_extent_m) -> str:
    options = (f"{FEM_FORMAT_VERSION}-{bottom_support}-{scene.mesh.element_order}-"
               f"{scene.mesh.elements_per_volume_patch}")
    digest = hashlib.sha256(options.encode()).hexdigest()[:8]
    return f"{mesh_key(scene, embed_circles_m, refine_half_extent_m)}-{digest}"


# --------------------------------------------------------------------------------------------- building
def _build(scene: Scene, tet_mesh: TetMesh, bottom_support: str, key: str, use_cache: bool) -> Mechanics:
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

    patch = volume_patches(tet_mesh.tets, tet_mesh.labels, scene.mesh.elements_per_volume_patch)
    pointwise_volume = order == 2 or scene.mesh.elements_per_volume_patch == 1

    @BilinearForm
    def elasticity(u, v, w):
        shear = 2 * w.lame_mu * ddot(sym_grad(u), sym_grad(v))
        return shear + w.lame_lambda * div(u) * div(v) if pointwise_volume else shear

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

    patch_lambda = np.zeros(0)
    if not pointwise_volume:
        patch_lambda = patch_lame_lambda(points, element_points, lame_lambda, patch)
        constraint = volume_constraint(points, element_points, point_dofs, patch, patch_lambda)
        stiffness = (stiffness + constraint.T @ constraint).tocsr()
        seconds["assembly"] = time.perf_counter() - start
    fixed_dofs = _support_dofs(points, point_dofs, scene.box, bottom_support)
    area, load_area = _top_areas(mesh, points, order, scene.skin.on_skin(mesh.p.T))
    top = np.flatnonzero(area > 0)  # every point of a skin facet carries some of its area
    return Mechanics(key=key, mesh=tet_mesh, order=order, points_m=points, element_points=element_points,
                     element_patch=patch, patch_lame_lambda_pa=patch_lambda, point_dofs=point_dofs,
                     stiffness=stiffness, fixed_dofs=fixed_dofs,
                     top_points=top, top_nodal_area_m2=area[top], top_load_area_m2=load_area[top],
                     seconds=seconds, use_cache=use_cache)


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


def _top_areas(mesh, points: np.ndarray, order: int, on_skin: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per point: the top-surface area it carries, and the nodal force a unit uniform traction puts on it.
    The top surface is the boundary facets whose vertices all lie on the skin (`on_skin`, per vertex).

    P1: both are a third of each adjacent triangle. P2: the carried area comes from the triangle split at its
    edge midpoints (vertex A/12, midpoint A/4), while the consistent load of a uniform traction is 0 at the
    vertices and A/3 at each midpoint (the row sums of the 6-node triangle's mass matrix), so pressure =
    force / load area holds at every node that carries load."""
    facets = mesh.facets[:, mesh.boundary_facets()]
    facets = facets[:, np.all(on_skin[facets], axis=0)]
    a, b, c = (points[facets[k]] for k in range(3))
    tri_area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    area = np.zeros(len(points))
    if order == 1:
        for k in range(3):
            np.add.at(area, facets[k], tri_area / 3)
        return area, area.copy()
    load = np.zeros(len(points))
    edge_code = mesh.edges[0].astype(np.int64) * mesh.nvertices + mesh.edges[1]
    sorter = np.argsort(edge_code)
    for k in range(3):
        np.add.at(area, facets[k], tri_area / 12)
        i, j = np.sort(np.stack([facets[k], facets[(k + 1) % 3]]), axis=0)
        midpoint = mesh.nvertices + sorter[np.searchsorted(edge_code, i.astype(np.int64) * mesh.nvertices + j,
                                                           sorter=sorter)]
        np.add.at(area, midpoint, tri_area / 4)
        np.add.at(load, midpoint, tri_area / 3)
    return area, load


# --------------------------------------------------------------------------------------------- cache
_ARRAYS = ("points_m", "element_points", "element_patch", "patch_lame_lambda_pa", "point_dofs", "fixed_dofs",
           "top_points", "top_nodal_area_m2", "top_load_area_m2")


def _save(path, mechanics: Mechanics) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".npz")
    os.close(fd)
    k = mechanics.stiffness
    np.savez(tmp, order=mechanics.order, k_data=k.data, k_indices=k.indices, k_indptr=k.indptr,
             k_shape=np.array(k.shape), seconds_keys=np.array(list(mechanics.seconds)),
             seconds_values=np.array(list(mechanics.seconds.values())),
             **{name: getattr(mechanics, name) for name in _ARRAYS})
    os.replace(tmp, path)


def _load(path, key: str, mesh: TetMesh) -> Mechanics:
    with np.load(path) as data:
        stiffness = sp.csr_matrix((data["k_data"], data["k_indices"], data["k_indptr"]),
                                  shape=tuple(data["k_shape"]))
        seconds = dict(zip(data["seconds_keys"].tolist(), data["seconds_values"].tolist()))
        arrays = {name: data[name] for name in _ARRAYS}
        order = int(data["order"])
    return Mechanics(key=key, mesh=mesh, order=order, stiffness=stiffness, seconds=seconds,
                     loaded_from_cache=True, **arrays)
