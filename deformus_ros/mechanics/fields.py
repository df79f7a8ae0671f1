"""Stage C: the displacement field anywhere in the mesh — point location, interpolation, det F.

A contact result carries the displacement of every finite-element point (recovered once per frame with one
solve of the factorised stiffness). Reference points (scatterers) are located in their tetrahedra once, by
a bucket grid and barycentric coordinates, and the field is interpolated with the element's shape functions.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numba
import numpy as np

from ..pose import Pose

if TYPE_CHECKING:
    from .assembly import Mechanics

# P2 local edges as scikit-fem numbers them for a tetrahedron (checked against mesh.t2e at assembly).
P2_LOCAL_EDGES = ((0, 1), (1, 2), (0, 2), (0, 3), (1, 3), (2, 3))
BARYCENTRIC_TOLERANCE = 1e-9
MAX_GRID_CELLS = 2_000_000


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


@dataclass(frozen=True)
class PointLocation:
    element: np.ndarray  # (N,) element index, -1 outside the mesh (void lumen, above the surface, outside)
    shape_values: np.ndarray  # (N, 4 or 10) shape-function values in that element


def locate_points(mechanics: Mechanics, points_m: np.ndarray) -> PointLocation:
    """Element and shape-function values of reference points (N x 3). Points in no element get element -1.

    The search is a uniform bucket grid over the mesh (each element listed in every cell its bounding box
    touches), then barycentric coordinates of the candidates in the point's cell: complete, and about ten
    times faster here than a k-d tree query over element centroids (70 ms for 1e5 points at k = 1 on two
    cores, before any barycentric test). Keep the result to reuse it for the same points in later frames.
    """
    points = np.ascontiguousarray(points_m, dtype=float).reshape(-1, 3)
    prepare_point_location(mechanics)
    origin, cell, shape, starts, members = mechanics._runtime["grid"]
    first_vertex, inverse_jacobian = element_gradients(mechanics)
    element, bary = _locate_in_grid(points, origin, cell, shape, starts, members, first_vertex,
                                    inverse_jacobian)
    return PointLocation(element, shape_functions(mechanics.order, bary))


def prepare_point_location(mechanics: Mechanics) -> None:
    """Build the bucket grid `locate_points` searches (once per process and mechanics)."""
    if "grid" not in mechanics._runtime:
        mechanics._runtime["grid"] = _build_grid(mechanics)


def _build_grid(mechanics: Mechanics):
    vertices = mechanics.points_m[mechanics.element_points[:, :4]]
    lower, upper = vertices.min(axis=1), vertices.max(axis=1)
    # Cells the size of the smallest elements' typical extent, so few candidates where points are wanted;
    # larger on a huge domain, so the grid stays below MAX_GRID_CELLS.
    extent = mechanics.points_m.max(axis=0) - mechanics.points_m.min(axis=0)
    cell = max(float(np.percentile(np.max(upper - lower, axis=1), 10)),
               float(np.prod(extent) / MAX_GRID_CELLS) ** (1 / 3))
    origin = mechanics.points_m.min(axis=0) - cell
    shape = np.ceil((mechanics.points_m.max(axis=0) + cell - origin) / cell).astype(np.int64) + 1
    pad = 1e-9 * cell
    first = np.floor((lower - pad - origin) / cell).astype(np.int64)
    last = np.floor((upper + pad - origin) / cell).astype(np.int64)
    centroids = vertices.mean(axis=1)
    starts, members = _fill_grid(first, last, shape, centroids, origin, cell)
    return origin, cell, shape, starts, members


@numba.njit(cache=True)
def _fill_grid(first, last, shape, centroids, origin, cell):
    """CSR lists of the elements touching each cell, nearest centroid first: the element that holds a
    point is then usually among the first few tried."""
    n_cells = shape[0] * shape[1] * shape[2]
    counts = np.zeros(n_cells + 1, dtype=np.int64)
    for e in range(first.shape[0]):
        for i in range(first[e, 0], last[e, 0] + 1):
            for j in range(first[e, 1], last[e, 1] + 1):
                for k in range(first[e, 2], last[e, 2] + 1):
                    counts[(i * shape[1] + j) * shape[2] + k + 1] += 1
    starts = np.cumsum(counts)
    fill = starts[:-1].copy()
    members = np.empty(starts[-1], dtype=np.int64)
    for e in range(first.shape[0]):
        for i in range(first[e, 0], last[e, 0] + 1):
            for j in range(first[e, 1], last[e, 1] + 1):
                for k in range(first[e, 2], last[e, 2] + 1):
                    c = (i * shape[1] + j) * shape[2] + k
                    members[fill[c]] = e
                    fill[c] += 1
    for i in range(shape[0]):
        for j in range(shape[1]):
            for k in range(shape[2]):
                c = (i * shape[1] + j) * shape[2] + k
                lo, hi = starts[c], starts[c + 1]
                if hi - lo < 2:
                    continue
                centre = origin + (np.array([i, j, k]) + 0.5) * cell
                distance = np.empty(hi - lo)
                for m in range(lo, hi):
                    d = centroids[members[m]] - centre
                    distance[m - lo] = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
                members[lo:hi] = members[lo:hi][np.argsort(distance, kind="mergesort")]
    return starts, members


@numba.njit(cache=True, parallel=True)
def _locate_in_grid(points, origin, cell, shape, starts, members, first_vertex, inverse_jacobian):
    """First element of the point's cell that contains it, else the least-outside one within tolerance."""
    n = points.shape[0]
    element = np.full(n, -1, dtype=np.int64)
    bary = np.zeros((n, 4))
    for p in numba.prange(n):
        i = int(np.floor((points[p, 0] - origin[0]) / cell))
        j = int(np.floor((points[p, 1] - origin[1]) / cell))
        k = int(np.floor((points[p, 2] - origin[2]) / cell))
        if i < 0 or j < 0 or k < 0 or i >= shape[0] or j >= shape[1] or k >= shape[2]:
            continue
        c = (i * shape[1] + j) * shape[2] + k
        best, best_element = -np.inf, -1
        b0 = b1 = b2 = b3 = 0.0
        for m in range(starts[c], starts[c + 1]):
            e = members[m]
            d0 = points[p, 0] - first_vertex[e, 0]
            d1 = points[p, 1] - first_vertex[e, 1]
            d2 = points[p, 2] - first_vertex[e, 2]
            l1 = inverse_jacobian[e, 0, 0] * d0 + inverse_jacobian[e, 0, 1] * d1 + inverse_jacobian[e, 0, 2] * d2
            l2 = inverse_jacobian[e, 1, 0] * d0 + inverse_jacobian[e, 1, 1] * d1 + inverse_jacobian[e, 1, 2] * d2
            l3 = inverse_jacobian[e, 2, 0] * d0 + inverse_jacobian[e, 2, 1] * d1 + inverse_jacobian[e, 2, 2] * d2
            l0 = 1.0 - l1 - l2 - l3
            worst = min(min(l0, l1), min(l2, l3))
            if worst > best:
                best, best_element = worst, e
                b0, b1, b2, b3 = l0, l1, l2, l3
                if worst >= 0.0:
                    break
        if best >= -BARYCENTRIC_TOLERANCE:
            element[p] = best_element
            bary[p, 0], bary[p, 1], bary[p, 2], bary[p, 3] = b0, b1, b2, b3
    return element, bary


def displacement_at(mechanics: Mechanics, point_displacement_m: np.ndarray | None, points_m: np.ndarray,
                    location: PointLocation | None = None) -> np.ndarray:
    """Displacement (N x 3) at reference points (phantom frame) of a field given at the finite-element
    points (P x 3; None: no deformation). Rows of points that lie in no element -- the void lumen, above the
    undeformed surface, outside the phantom -- are NaN: the caller drops them. Pass a `locate_points` result
    to skip the search for points located before."""
    location = location if location is not None else locate_points(mechanics, points_m)
    inside = location.element >= 0
    out = np.full((len(location.element), 3), np.nan)
    if point_displacement_m is None:
        out[inside] = 0.0
        return out
    nodes = mechanics.element_points[location.element[inside]]
    out[inside] = np.einsum("nk,nkc->nc", location.shape_values[inside], point_displacement_m[nodes])
    return out


def displacement_bounds_in_box(mechanics: Mechanics, point_displacement_m: np.ndarray | None, pose: Pose,
                               lower_probe_m, upper_probe_m) -> tuple[float, np.ndarray]:
    """Largest |u|, and largest |u . axis| for each probe axis (lateral, elevation, beam), of the
    finite-element points whose reference position, in the probe frame at `pose`, lies in the box
    [lower, upper]. The per-axis bounds say how far the field of view must grow along each axis to catch
    every scatterer that moves into it."""
    if point_displacement_m is None:
        return 0.0, np.zeros(3)
    q = pose.to_probe(mechanics.points_m)
    inside = np.all((q >= np.asarray(lower_probe_m)) & (q <= np.asarray(upper_probe_m)), axis=1)
    u = point_displacement_m[inside] @ pose.rotation
    if not len(u):
        return 0.0, np.zeros(3)
    return float(np.linalg.norm(u, axis=1).max()), np.abs(u).max(axis=0)


# Strain is averaged over cubes of this side, so the measure does not grow as the mesh is refined under the
# probe's rounded corner (where the pointwise strain of a sharp-cornered contact grows without bound).
STRAIN_AVERAGING_LENGTH_M = 3e-3


def averaged_principal_strain(mechanics: Mechanics, point_displacement_m: np.ndarray | None,
                              averaging_length_m: float = STRAIN_AVERAGING_LENGTH_M,
                              within_xy_m: tuple[np.ndarray, np.ndarray] | None = None) -> float:
    """The largest principal strain magnitude of the small-strain tensor sym(grad u) averaged (by volume) over
    any cube of side `averaging_length_m` on a fixed grid (stride half the side) that tissue fills at least
    half of: a mesh-independent measure of how far a linear solution is from small strain (0.2 = 20 %).
    `within_xy_m` (lower, upper x-y corners): only the elements whose centroid lies above that rectangle,
    through the whole depth (a frame's contact tile: where the probe strains the tissue)."""
    if point_displacement_m is None:
        return 0.0
    _, inverse_jacobian = element_gradients(mechanics)
    elements = slice(None)
    if within_xy_m is not None:
        if "centroid_xy" not in mechanics._runtime:
            mechanics._runtime["centroid_xy"] = mechanics.points_m[mechanics.element_points[:, :4]].mean(axis=1)[:, :2]
        centroid = mechanics._runtime["centroid_xy"]
        elements = np.flatnonzero(np.all((centroid >= within_xy_m[0]) & (centroid <= within_xy_m[1]), axis=1))
    inverse_jacobian = inverse_jacobian[elements]
    grad_bary = np.concatenate([-inverse_jacobian.sum(axis=1, keepdims=True), inverse_jacobian], axis=1)
    u = point_displacement_m[mechanics.element_points[elements]]
    if mechanics.order == 1:
        grad_u = np.einsum("mkc,mkd->mcd", u, grad_bary)
    else:  # at the centroid, where the vertex functions' gradients vanish and each edge's is grad(l_a + l_b)
        grad_u = np.einsum("mjc,mjd->mcd", u[:, 4:], np.stack([grad_bary[:, a] + grad_bary[:, b]
                                                             for a, b in P2_LOCAL_EDGES], axis=1))
    strain = 0.5 * (grad_u + np.transpose(grad_u, (0, 2, 1)))
    vertices = mechanics.points_m[mechanics.element_points[elements, :4]]
    volume = np.abs(np.linalg.det(np.transpose(vertices[:, 1:] - vertices[:, :1], (0, 2, 1)))) / 6
    cell = averaging_length_m / 2
    index = np.floor(vertices.mean(axis=1) / cell).astype(np.int64)
    index -= index.min(axis=0)
    shape = tuple(index.max(axis=0) + 2)
    flat = np.ravel_multi_index(index.T, shape)
    n_cells = int(np.prod(shape))
    weighted = np.stack([np.bincount(flat, volume * strain[:, i, j], n_cells) for i, j in
                         ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))], axis=1).reshape(*shape, 6)
    filled = np.bincount(flat, volume, n_cells).reshape(shape)

    def cube_sum(a):  # sum over the 2 x 2 x 2 cells that make one averaging cube
        return sum(a[i:a.shape[0] - 1 + i, j:a.shape[1] - 1 + j, k:a.shape[2] - 1 + k]
                   for i in (0, 1) for j in (0, 1) for k in (0, 1))

    tissue = cube_sum(filled)
    full = tissue >= 0.5 * averaging_length_m ** 3
    if not full.any():
        return 0.0
    mean = cube_sum(weighted)[full] / tissue[full, None]
    tensors = mean[:, [0, 3, 4, 3, 1, 5, 4, 5, 2]].reshape(-1, 3, 3)
    return float(np.abs(np.linalg.eigvalsh(tensors)).max())
