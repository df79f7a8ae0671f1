"""A closed triangulated surface (STL, OBJ, PLY, VTK, ... read with meshio) as an inclusion of one tissue.

On load the surface is checked to bound a solid: every edge is shared by exactly two triangles that use it
in opposite directions (closed, edge-manifold and consistently oriented), no triangle is degenerate, the
enclosed volume is not zero, and no edge passes through a triangle it does not belong to (self-intersection;
two triangles overlapping in one plane are not detected). The triangles are oriented outward (a surface
written inside-out is flipped). Inside is decided by the generalised winding number (the solid angle the
surface subtends, over 4 pi), which is robust to points exactly above vertices or edges, where a ray-parity
test miscounts.
"""
from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numba
import numpy as np

from .inclusions import Inclusion
from .model import SceneError

MESH_SUFFIXES = (".stl", ".obj", ".ply", ".vtk", ".vtu", ".off", ".msh")
# A degenerate triangle: area below this fraction of the squared mean edge length.
DEGENERATE_AREA_FRACTION = 1e-12
MAX_BUCKETS = 1 << 21  # the self-intersection search's grid


@dataclass(frozen=True, eq=False)
class SurfaceMesh(Inclusion):
    """Triangles `triangles` (K x 3) over `vertices_m` (V x 3, phantom frame), oriented outward."""
    name: str
    tissue: str
    path: str
    vertices_m: np.ndarray = field(repr=False)
    triangles: np.ndarray = field(repr=False)
    sha256: str = ""
    kind: ClassVar[str] = "surface_mesh"

    @property
    def lower_m(self) -> np.ndarray:
        return self.vertices_m.min(axis=0)

    @property
    def upper_m(self) -> np.ndarray:
        return self.vertices_m.max(axis=0)

    def contains(self, points_m: np.ndarray) -> np.ndarray:
        p = np.ascontiguousarray(np.asarray(points_m, dtype=float).reshape(-1, 3))
        inside = np.zeros(len(p), dtype=bool)
        near = np.flatnonzero(np.all((p >= self.lower_m) & (p <= self.upper_m), axis=1))
        if len(near):
            corners = np.ascontiguousarray(self.vertices_m[self.triangles])
            inside[near] = _winding_numbers(np.ascontiguousarray(p[near]), corners) > 0.5
        return inside

    def paint(self, points_m, labels, label_of) -> None:
        inside = self.contains(points_m) & (labels >= 0)
        labels[inside] = label_of(self.tissue)

    def mesher_volumes(self, occ, box):
        # One plane surface per triangle, stitched into a shell; OCC fragments it with the box like any solid.
        points = [occ.addPoint(*v) for v in self.vertices_m]
        edge_tags: dict[tuple[int, int], int] = {}
        surfaces = []
        for tri in self.triangles:
            loop = []
            for a, b in ((tri[0], tri[1]), (tri[1], tri[2]), (tri[2], tri[0])):
                key = (min(a, b), max(a, b))
                if key not in edge_tags:
                    edge_tags[key] = occ.addLine(points[key[0]], points[key[1]])
                loop.append(edge_tags[key] if a < b else -edge_tags[key])
            surfaces.append(occ.addPlaneSurface([occ.addCurveLoop(loop)]))
        return [occ.addVolume([occ.addSurfaceLoop(surfaces)])]

    def volume_m3(self, box) -> float:
        return enclosed_volume_m3(self.vertices_m, self.triangles)

    def outlines(self, box, near_m):
        edges = np.unique(np.sort(self.triangles[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1), axis=0)
        return [self.vertices_m[edges].reshape(-1, 3)]

    def describe(self):
        return f"{self.kind} {self.path} ({len(self.triangles)} triangles), {self.tissue}"


def read_surface_mesh(path: Path, where: str, source: str, scale_m: float) -> tuple[np.ndarray, np.ndarray, str]:
    """Vertices (m), outward triangles and the SHA-256 of a closed surface file, or a SceneError naming it."""
    import meshio

    if not path.is_file():
        raise SceneError(f"{source}: {where}.file: {str(path)!r} not found")
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise SceneError(f"{source}: {where}.file: {str(path)!r}: expected a surface mesh file "
                         f"({', '.join(MESH_SUFFIXES)})")
    try:
        mesh = meshio.read(path)
    except Exception as e:  # meshio raises many kinds of errors for a broken file
        raise SceneError(f"{source}: {where}.file: {str(path)!r} could not be read as a mesh: {e}") from None
    triangles = [block.data for block in mesh.cells if block.type == "triangle"]
    if not triangles:
        raise SceneError(f"{source}: {where}.file: {str(path)!r} holds no triangles (cell types: "
                         f"{sorted({b.type for b in mesh.cells})})")
    vertices = np.asarray(mesh.points, dtype=float)[:, :3] * scale_m
    tris = np.concatenate(triangles).astype(np.int64)
    # STL stores each triangle's corners separately: weld coincident vertices before looking at edges.
    vertices, inverse = np.unique(vertices, axis=0, return_inverse=True)
    tris = inverse.reshape(-1)[tris]
    problem = closed_surface_problem(vertices, tris)
    if problem:
        raise SceneError(f"{source}: {where}.file: {str(path)!r} does not bound a solid: {problem}")
    if enclosed_volume_m3(vertices, tris) < 0:
        tris = tris[:, [0, 2, 1]]
    return vertices, tris, hashlib.sha256(path.read_bytes()).hexdigest()


def closed_surface_problem(vertices: np.ndarray, triangles: np.ndarray) -> str:
    """Why the triangles do not bound a solid ("" when they do): degenerate triangles, edges not shared by
    exactly two triangles, neighbours that disagree on the orientation, zero enclosed volume, or an edge
    through another triangle (coplanar overlaps are not detected)."""
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    edge = np.mean([np.linalg.norm(b - a, axis=1), np.linalg.norm(c - b, axis=1), np.linalg.norm(a - c, axis=1)])
    degenerate = np.flatnonzero((area <= DEGENERATE_AREA_FRACTION * edge ** 2)
                                | (triangles[:, 0] == triangles[:, 1]) | (triangles[:, 1] == triangles[:, 2])
                                | (triangles[:, 2] == triangles[:, 0]))
    if len(degenerate):
        return f"{len(degenerate)} degenerate triangles (first: triangle {int(degenerate[0])})"
    directed = triangles[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    undirected, counts = np.unique(np.sort(directed, axis=1), axis=0, return_counts=True)
    if np.any(counts != 2):
        open_edges = int(np.count_nonzero(counts == 1))
        shared = int(np.count_nonzero(counts > 2))
        return (f"{open_edges} edges belong to one triangle only (holes) and {shared} to more than two "
                "(not edge-manifold); every edge must join exactly two triangles")
    _, directed_counts = np.unique(directed, axis=0, return_counts=True)
    if np.any(directed_counts != 1):
        return (f"{int(np.count_nonzero(directed_counts > 1))} edges are used in the same direction by both of "
                "their triangles (inconsistent orientation, or a non-orientable surface)")
    if abs(enclosed_volume_m3(vertices, triangles)) <= 1e-12 * np.ptp(vertices, axis=0).prod():
        return "it encloses no volume"
    # Two triangles that cross each other (not in one plane) always have an edge through the other one.
    piercing = _piercing_edges(vertices, triangles, undirected)
    if piercing.any():
        return (f"it intersects itself: {int(piercing.sum())} edges pass through a triangle they do not belong "
                f"to (first: the edge between vertices {undirected[np.argmax(piercing)].tolist()})")
    return ""


def _piercing_edges(vertices, triangles, edges) -> np.ndarray:
    """(E,) bool: whether each edge meets a triangle that shares no vertex with it."""
    corners = np.ascontiguousarray(vertices[triangles])
    lower, upper = corners.min(axis=1), corners.max(axis=1)
    extent = np.maximum(vertices.max(axis=0) - vertices.min(axis=0), 1e-300)
    # Bucket cells about twice the mean edge, fewer than MAX_BUCKETS in all.
    mean_edge = float(np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1).mean())
    cell = max(2 * mean_edge, float(np.prod(extent) / MAX_BUCKETS) ** (1 / 3))
    origin = vertices.min(axis=0)
    shape = (np.floor(extent / cell).astype(np.int64) + 1)
    first = np.floor((lower - origin) / cell).astype(np.int64)
    last = np.floor((upper - origin) / cell).astype(np.int64)
    starts, members = _bucket_triangles(first, last, shape)
    return _edges_through_triangles(np.ascontiguousarray(vertices), np.ascontiguousarray(triangles),
                                    np.ascontiguousarray(edges), corners, origin, cell, shape, starts, members)


@numba.njit(cache=True)
def _bucket_triangles(first, last, shape):
    """CSR lists of the triangles whose bounding box touches each cell."""
    counts = np.zeros(shape[0] * shape[1] * shape[2] + 1, dtype=np.int64)
    for t in range(first.shape[0]):
        for i in range(first[t, 0], last[t, 0] + 1):
            for j in range(first[t, 1], last[t, 1] + 1):
                for k in range(first[t, 2], last[t, 2] + 1):
                    counts[(i * shape[1] + j) * shape[2] + k + 1] += 1
    starts = np.cumsum(counts)
    fill = starts[:-1].copy()
    members = np.empty(starts[-1], dtype=np.int64)
    for t in range(first.shape[0]):
        for i in range(first[t, 0], last[t, 0] + 1):
            for j in range(first[t, 1], last[t, 1] + 1):
                for k in range(first[t, 2], last[t, 2] + 1):
                    c = (i * shape[1] + j) * shape[2] + k
                    members[fill[c]] = t
                    fill[c] += 1
    return starts, members


@numba.njit(cache=True, parallel=True)
def _edges_through_triangles(vertices, triangles, edges, corners, origin, cell, shape, starts, members):
    """Per edge: whether its open segment meets a triangle not sharing its vertices (Moeller-Trumbore)."""
    out = np.zeros(len(edges), dtype=np.bool_)
    for e in numba.prange(len(edges)):
        a, b = edges[e, 0], edges[e, 1]
        p, q = vertices[a], vertices[b]
        lo = np.minimum(p, q)
        hi = np.maximum(p, q)
        c0 = np.floor((lo - origin) / cell).astype(np.int64)
        c1 = np.floor((hi - origin) / cell).astype(np.int64)
        d = q - p
        for i in range(c0[0], c1[0] + 1):
            for j in range(c0[1], c1[1] + 1):
                for k in range(c0[2], c1[2] + 1):
                    c = (i * shape[1] + j) * shape[2] + k
                    for m in range(starts[c], starts[c + 1]):
                        t = members[m]
                        if out[e]:
                            break
                        tri = triangles[t]
                        if tri[0] == a or tri[1] == a or tri[2] == a or tri[0] == b or tri[1] == b or tri[2] == b:
                            continue
                        v0 = corners[t, 0]
                        e1 = corners[t, 1] - v0
                        e2 = corners[t, 2] - v0
                        h = np.cross(d, e2)
                        det = np.dot(e1, h)
                        scale = np.sqrt(np.dot(d, d) * np.dot(e1, e1) * np.dot(e2, e2))
                        if abs(det) <= 1e-12 * scale:
                            continue  # parallel to the triangle's plane
                        s = p - v0
                        u = np.dot(s, h) / det
                        qv = np.cross(s, e1)
                        v = np.dot(d, qv) / det
                        w = np.dot(e2, qv) / det
                        # On the triangle's boundary counts (the surface touches itself there); at the
                        # edge's own ends it does not (a vertex lying on the other surface is caught by its
                        # other edges, and round-off at shared corners stays out).
                        margin = 1e-9
                        if u >= 0.0 and v >= 0.0 and u + v <= 1.0 and margin < w < 1 - margin:
                            out[e] = True
    return out


def enclosed_volume_m3(vertices: np.ndarray, triangles: np.ndarray) -> float:
    """Signed volume by the divergence theorem (positive for outward-oriented triangles)."""
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


@numba.njit(cache=True, parallel=True)
def _winding_numbers(points, corners):
    """Generalised winding number of each point: the solid angle of the oriented triangles (Van Oosterom and
    Strackee) summed, over 4 pi: 1 inside a closed outward surface, 0 outside."""
    out = np.empty(len(points))
    for n in numba.prange(len(points)):
        total = 0.0
        px, py, pz = points[n, 0], points[n, 1], points[n, 2]
        for t in range(len(corners)):
            ax, ay, az = corners[t, 0, 0] - px, corners[t, 0, 1] - py, corners[t, 0, 2] - pz
            bx, by, bz = corners[t, 1, 0] - px, corners[t, 1, 1] - py, corners[t, 1, 2] - pz
            cx, cy, cz = corners[t, 2, 0] - px, corners[t, 2, 1] - py, corners[t, 2, 2] - pz
            la = math.sqrt(ax * ax + ay * ay + az * az)
            lb = math.sqrt(bx * bx + by * by + bz * bz)
            lc = math.sqrt(cx * cx + cy * cy + cz * cz)
            det = ax * (by * cz - bz * cy) - ay * (bx * cz - bz * cx) + az * (bx * cy - by * cx)
            denominator = (la * lb * lc + (ax * bx + ay * by + az * bz) * lc + (ax * cx + ay * cy + az * cz) * lb
                           + (bx * cx + by * cy + bz * cz) * la)
            total += 2.0 * math.atan2(det, denominator)
        out[n] = total / (4.0 * math.pi)
    return out
