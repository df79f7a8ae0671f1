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
from .skin_mesh import signed_volumes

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


@numba.njit(cache=True, parallel=True)
def _p1_det_f(u, elements, inverse_jacobian):
    out = np.empty(elements.shape[0])
    for e in numba.prange(elements.shape[0]):
        # F = I + sum_k (u_k - u_0) (x) grad lambda_k, grad lambda_k = row k-1 of J^-1 (k = 1..3)
        f00 = f01 = f02 = f10 = f11 = f12 = f20 = f21 = f22 = 0.0
        for k in range(3):
            du0 = u[elements[e, k + 1], 0] - u[elements[e, 0], 0]
            du1 = u[elements[e, k + 1], 1] - u[elements[e, 0], 1]
            du2 = u[elements[e, k + 1], 2] - u[elements[e, 0], 2]
            g0, g1, g2 = inverse_jacobian[e, k, 0], inverse_jacobian[e, k, 1], inverse_jacobian[e, k, 2]
            f00 += du0 * g0
            f01 += du0 * g1
            f02 += du0 * g2
            f10 += du1 * g0
            f11 += du1 * g1
            f12 += du1 * g2
            f20 += du2 * g0
            f21 += du2 * g1
            f22 += du2 * g2
        f00 += 1.0
        f11 += 1.0
        f22 += 1.0
        out[e] = (f00 * (f11 * f22 - f12 * f21) - f01 * (f10 * f22 - f12 * f20) + f02 * (f10 * f21 - f11 * f20))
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
    if point_displacement_m is None:
        out = np.full((len(location.element), 3), np.nan)
        out[location.element >= 0] = 0.0
        return out
    return _interpolate(location.element, location.shape_values, mechanics.element_points,
                        np.ascontiguousarray(point_displacement_m, dtype=float))


@numba.njit(cache=True, parallel=True)
def _interpolate(element, shape_values, element_points, point_values):
    """sum_k N_k(x) u_k over each point's element; NaN for points in no element."""
    out = np.full((element.shape[0], 3), np.nan)
    for p in numba.prange(element.shape[0]):
        e = element[p]
        if e < 0:
            continue
        for c in range(3):
            value = 0.0
            for k in range(shape_values.shape[1]):
                value += shape_values[p, k] * point_values[element_points[e, k], c]
            out[p, c] = value
    return out


def displacement_bounds_in_box(mechanics: Mechanics, point_displacement_m: np.ndarray | None, pose: Pose,
                               view_lower_probe_m, view_upper_probe_m, reach_m: float) -> tuple[float, np.ndarray]:
    """How far the field moves tissue near a box (probe frame at `pose`), from the finite-element points
    whose reference position lies within `reach_m` of it: the largest |u|, and the inflow through each face
    (2 x 3: row 0 the faces at the lower end of each probe axis, lateral, elevation, beam; row 1 the upper
    ones) -- through the lower face of axis a the largest u . e_a of the points whose elements reach beyond
    that face, through the upper face the largest -u . e_a, never below 0.

    A scatterer that ends in the box from a reference position outside a face crossed that face by at
    least its distance to it, and its displacement is interpolated from its element's points (a convex
    combination with linear elements), so the box grown by the inflow holds every scatterer that moves
    into it: under a probe, tissue flows in through the face under the probe (by about the indentation),
    hardly at all through the deep face, which it moves away from."""
    if point_displacement_m is None:
        return 0.0, np.zeros((2, 3))
    lower, upper = np.asarray(view_lower_probe_m, dtype=float), np.asarray(view_upper_probe_m, dtype=float)
    q = pose.to_probe(mechanics.points_m)
    near = np.all((q >= lower - reach_m) & (q <= upper + reach_m), axis=1)
    if not near.any():
        return 0.0, np.zeros((2, 3))
    q, u, element_reach = q[near], point_displacement_m[near] @ pose.rotation, _element_reach(mechanics)[near]
    beyond_lower = q < lower + element_reach[:, None]
    beyond_upper = q > upper - element_reach[:, None]
    inflow = np.stack([np.where(beyond_lower, u, 0.0).max(axis=0), np.where(beyond_upper, -u, 0.0).max(axis=0)])
    return float(np.linalg.norm(u, axis=1).max()), np.maximum(inflow, 0.0)


def _element_reach(mechanics: Mechanics) -> np.ndarray:
    """(P,) per finite-element point, the longest edge of the elements it belongs to (cached): how far from
    the point those elements reach."""
    if "element_reach" not in mechanics._runtime:
        vertices = mechanics.points_m[mechanics.element_points[:, :4]]
        longest = np.zeros(len(vertices))
        for a in range(4):
            for b in range(a + 1, 4):
                longest = np.maximum(longest, np.linalg.norm(vertices[:, a] - vertices[:, b], axis=1))
        reach = np.zeros(len(mechanics.points_m))
        np.maximum.at(reach, mechanics.element_points.ravel(), np.repeat(longest, mechanics.element_points.shape[1]))
        mechanics._runtime["element_reach"] = reach
    return mechanics._runtime["element_reach"]


# Strain is averaged over cubes of this side, so the measure does not grow as the mesh is refined under the
# probe's rounded corner (where the pointwise strain of a sharp-cornered contact grows without bound).
STRAIN_AVERAGING_LENGTH_M = 3e-3
# A contact's strain is measured over the elements under its contact nodes and this far beyond them.
STRAIN_REGION_MARGIN_M = 5e-3


def deformation_under_contact(mechanics: Mechanics, point_displacement_m: np.ndarray | None,
                              contact_points_m: np.ndarray) -> tuple[float, float]:
    """`averaged_deformation` under the contact nodes (K, 3) and STRAIN_REGION_MARGIN_M around them, through
    the whole depth; (0, 1) without contact nodes (a probe touching between nodes moves nothing)."""
    if point_displacement_m is None or not len(contact_points_m):
        return 0.0, 1.0
    touching = np.asarray(contact_points_m)[:, :2]
    return averaged_deformation(mechanics, point_displacement_m, within_xy_m=(
        touching.min(axis=0) - STRAIN_REGION_MARGIN_M, touching.max(axis=0) + STRAIN_REGION_MARGIN_M))


def averaged_deformation(mechanics: Mechanics, point_displacement_m: np.ndarray | None,
                         averaging_length_m: float = STRAIN_AVERAGING_LENGTH_M,
                         within_xy_m: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[float, float]:
    """grad u averaged (by volume) over each cube of side `averaging_length_m` on a fixed grid (stride half
    the side) that tissue fills at least half of; returns the largest principal strain magnitude of its
    small-strain tensor sym(grad u) and the smallest det(I + grad u). Mesh-independent measures of how far a
    linear solution is from small strain (0.2 = 20 %) and of whether it folds the tissue over at that scale
    (det <= 0), where single elements under the probe's rounded corner invert sooner the finer the mesh.
    `within_xy_m` (lower, upper x-y corners): only the elements whose centroid lies above that rectangle,
    through the whole depth (a frame's contact tile: where the probe strains the tissue)."""
    if point_displacement_m is None:
        return 0.0, 1.0
    centroid, volume, nodes, gradient = _centroid_strain_operators(mechanics)
    cell = averaging_length_m / 2
    key = ("strain_cells", cell)
    if key not in mechanics._runtime:  # each element's cell: fixed, like the mesh
        mechanics._runtime[key] = np.floor(centroid / cell).astype(np.int64)
    index = mechanics._runtime[key]
    if within_xy_m is None:
        lower_xy, upper_xy = np.full(2, -np.inf), np.full(2, np.inf)
        cells_lower, cells_upper = index.min(axis=0), index.max(axis=0)
    else:
        lower_xy, upper_xy = (np.asarray(c, dtype=float) for c in within_xy_m)
        # The rectangle's cells (an element's centroid in it lies in them), through the whole depth.
        cells_lower = np.concatenate([np.floor(lower_xy / cell), index[:, 2].min(keepdims=True)]).astype(np.int64)
        cells_upper = np.concatenate([np.floor(upper_xy / cell), index[:, 2].max(keepdims=True)]).astype(np.int64)
    if np.any(cells_upper < cells_lower):
        return 0.0, 1.0
    strain, det_f = _cube_deformation(centroid, index, lower_xy, upper_xy, cells_lower, cells_upper, nodes, gradient,
                                      volume, np.ascontiguousarray(point_displacement_m, dtype=float),
                                      0.5 * averaging_length_m ** 3)
    return float(strain), float(det_f)


def _centroid_strain_operators(mechanics: Mechanics):
    """Per element (cached): centroid (M, 3), volume (M,), and grad u at the centroid as a sum over local
    nodes, nodes (M, K) with gradients (M, K, 3): P1 its vertices; P2 its edge nodes, whose functions'
    gradients at the centroid are grad(l_a + l_b) while the vertex functions' vanish there."""
    if "centroid_strain" not in mechanics._runtime:
        _, inverse_jacobian = element_gradients(mechanics)
        grad_bary = np.concatenate([-inverse_jacobian.sum(axis=1, keepdims=True), inverse_jacobian], axis=1)
        vertices = mechanics.points_m[mechanics.element_points[:, :4]]
        volume = np.abs(signed_volumes(mechanics.points_m, mechanics.element_points[:, :4]))
        if mechanics.order == 1:
            nodes, gradient = mechanics.element_points[:, :4], grad_bary
        else:
            nodes = mechanics.element_points[:, 4:]
            gradient = np.stack([grad_bary[:, a] + grad_bary[:, b] for a, b in P2_LOCAL_EDGES], axis=1)
        mechanics._runtime["centroid_strain"] = (vertices.mean(axis=1), volume, np.ascontiguousarray(nodes),
                                                 np.ascontiguousarray(gradient))
    return mechanics._runtime["centroid_strain"]


@numba.njit(cache=True)
def _cube_deformation(centroid, index, lower_xy, upper_xy, cells_lower, cells_upper, nodes, gradient, volume, u,
                      least_tissue_m3):
    """Volume-averaged grad u per cube of 2 x 2 x 2 cells (cells indexed by `index`, per element) of the
    elements whose centroid lies above the rectangle [lower_xy, upper_xy] (their cells within
    [cells_lower, cells_upper]), over cubes holding at least `least_tissue_m3` of tissue; returns the largest
    |principal strain| of its symmetric part and the smallest det(I + grad u) (NaN, NaN where grad u is not
    finite)."""
    shape = np.zeros(3, np.int64)
    for d in range(3):
        shape[d] = cells_upper[d] - cells_lower[d] + 2
    weighted = np.zeros((shape[0], shape[1], shape[2], 9))
    filled = np.zeros((shape[0], shape[1], shape[2]))
    grad_u = np.zeros((3, 3))
    for e in range(volume.shape[0]):
        if not (lower_xy[0] <= centroid[e, 0] <= upper_xy[0] and lower_xy[1] <= centroid[e, 1] <= upper_xy[1]):
            continue
        grad_u[:] = 0.0
        for k in range(nodes.shape[1]):
            for c in range(3):
                for d in range(3):
                    grad_u[c, d] += u[nodes[e, k], c] * gradient[e, k, d]
        i = index[e, 0] - cells_lower[0]
        j = index[e, 1] - cells_lower[1]
        k = index[e, 2] - cells_lower[2]
        v = volume[e]
        for c in range(3):
            for d in range(3):
                weighted[i, j, k, 3 * c + d] += v * grad_u[c, d]
        filled[i, j, k] += v
    largest, smallest_det = 0.0, np.inf
    mean = np.zeros(9)
    strain = np.zeros(6)
    for i in range(shape[0] - 1):
        for j in range(shape[1] - 1):
            for k in range(shape[2] - 1):
                tissue = 0.0
                mean[:] = 0.0
                for a in range(2):
                    for b in range(2):
                        for c in range(2):
                            tissue += filled[i + a, j + b, k + c]
                if tissue < least_tissue_m3:
                    continue
                for a in range(2):
                    for b in range(2):
                        for c in range(2):
                            for t in range(9):
                                mean[t] += weighted[i + a, j + b, k + c, t]
                for t in range(9):
                    mean[t] /= tissue
                    if not np.isfinite(mean[t]):  # a field not known here: no measure, not a small one
                        return np.nan, np.nan
                strain[0], strain[1], strain[2] = mean[0], mean[4], mean[8]
                strain[3] = 0.5 * (mean[1] + mean[3])
                strain[4] = 0.5 * (mean[2] + mean[6])
                strain[5] = 0.5 * (mean[5] + mean[7])
                largest = max(largest, _largest_symmetric_eigenvalue(strain))
                f00, f01, f02 = 1.0 + mean[0], mean[1], mean[2]
                f10, f11, f12 = mean[3], 1.0 + mean[4], mean[5]
                f20, f21, f22 = mean[6], mean[7], 1.0 + mean[8]
                det = f00 * (f11 * f22 - f12 * f21) - f01 * (f10 * f22 - f12 * f20) + f02 * (f10 * f21 - f11 * f20)
                smallest_det = min(smallest_det, det)
    if smallest_det == np.inf:  # no cube holds enough tissue
        smallest_det = 1.0
    return largest, smallest_det


@numba.njit(cache=True)
def _largest_symmetric_eigenvalue(t):
    """max |eigenvalue| of the symmetric 3 x 3 tensor (xx, yy, zz, xy, xz, yz), in closed form."""
    off = t[3] * t[3] + t[4] * t[4] + t[5] * t[5]
    q = (t[0] + t[1] + t[2]) / 3
    p2 = (t[0] - q) ** 2 + (t[1] - q) ** 2 + (t[2] - q) ** 2 + 2 * off
    if p2 <= 1e-300:
        return abs(q)
    p = np.sqrt(p2 / 6)
    b0, b1, b2 = (t[0] - q) / p, (t[1] - q) / p, (t[2] - q) / p
    b3, b4, b5 = t[3] / p, t[4] / p, t[5] / p
    r = 0.5 * (b0 * (b1 * b2 - b5 * b5) - b3 * (b3 * b2 - b5 * b4) + b4 * (b3 * b5 - b1 * b4))
    phi = np.arccos(min(1.0, max(-1.0, r))) / 3
    return max(abs(q + 2 * p * np.cos(phi)), abs(q + 2 * p * np.cos(phi + 2 * np.pi / 3)))
