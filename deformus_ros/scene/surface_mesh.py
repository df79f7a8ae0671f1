"""A closed triangulated surface (STL, OBJ, PLY, VTK, ... read with meshio) as an inclusion of one tissue.

On load the surface is checked to bound a solid: every edge is shared by exactly two triangles that use it
in opposite directions (closed, edge-manifold and consistently oriented), no triangle is degenerate, and the
enclosed volume is not zero. Self-intersection is not checked. The triangles are oriented outward (a surface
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
        raise SceneError(f"{source}: {where}.file: {str(path)!r} is not a closed surface: {problem}")
    if enclosed_volume_m3(vertices, tris) < 0:
        tris = tris[:, [0, 2, 1]]
    return vertices, tris, hashlib.sha256(path.read_bytes()).hexdigest()


def closed_surface_problem(vertices: np.ndarray, triangles: np.ndarray) -> str:
    """Why the triangles do not bound a solid ("" when they do): degenerate triangles, edges not shared by
    exactly two triangles, or neighbours that disagree on the orientation, or zero enclosed volume."""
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
    return ""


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
