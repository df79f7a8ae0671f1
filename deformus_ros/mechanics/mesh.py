"""Stage A: the conforming tetrahedral mesh of the phantom (gmsh OCC), refined under the whole top surface.

The box and its inclusions are fragmented into conforming volumes, so a 1 mm vessel wall is meshed as a
wall rather than staircased (each inclusion kind gives the mesher its volumes). A segmented body (a label
volume) is meshed as its box and mapped onto its curved skin (`skin_mesh`), its tissue boundaries not
conforming. Each tetrahedron's material is the tissue at its centroid (`tissue_labels`); void tissues (a
lumen) are not meshed. The result is cached on disk by the scene's geometry hash, so a
second start reads a file instead of meshing.
"""
from __future__ import annotations

import hashlib
import json
import os
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ..paths import cache_dir
from ..scene import Scene, tissue_labels
from .skin_mesh import onto_skin, signed_volumes, skin_error_m, tet_gamma

MESH_FORMAT_VERSION = 5
# (element size under the top surface, element size far from it), metres. The probe can touch the top
# anywhere, and everything the imaging sees lies below where it touches.
LEVEL_SIZES_M = {"coarse": (2.5e-3, 12e-3), "default": (1.5e-3, 9e-3), "fine": (1.0e-3, 7e-3)}
REFINE_DEPTH_M = 20e-3  # the image is 20 mm deep by default; the vessel sits at 12 mm
GRADING_LAYERS = 4  # elements of one size before the size doubles, going away from the refined layer
RIM_REFINEMENT, RIM_LAYERS = 4, 3
FAR_SIZE_FRACTION = 8  # far from the refined layer, elements may grow to 1/8 of the box (large validation blocks)
ELEMENTS_PER_CIRCLE = 16  # curvature sizing so a 4 mm lumen is round, not a polygon of 6 sides
TOP_TOLERANCE_M = 1e-9


@dataclass(frozen=True)
class MeshQuality:
    """Element quality as gmsh's gamma (inscribed / circumscribed radius, normalised: 1 = regular)."""
    n_nodes: int
    n_tets: int
    min_gamma: float
    p01_gamma: float  # 1st percentile
    median_gamma: float
    n_poor: int  # gamma < 0.1
    min_volume_m3: float
    size_near_top_m: float
    size_far_m: float
    seconds: float
    # Largest distance between the mesh's skin and a curved skin between its nodes (0: the flat top is exact).
    skin_error_m: float = 0.0

    def summary(self) -> str:
        return (f"{self.n_nodes} nodes, {self.n_tets} tets, gamma min {self.min_gamma:.3f} "
                f"p1 {self.p01_gamma:.3f} median {self.median_gamma:.3f}, {self.n_poor} below 0.1, "
                f"h {self.size_near_top_m * 1e3:g}/{self.size_far_m * 1e3:g} mm, "
                f"skin error {self.skin_error_m * 1e3:.3f} mm, {self.seconds:.1f} s")


@dataclass(frozen=True)
class TetMesh:
    nodes_m: np.ndarray  # (N, 3) phantom frame
    tets: np.ndarray  # (M, 4) int, positively oriented
    labels: np.ndarray  # (M,) index into scene.materials
    quality: MeshQuality
    key: str  # cache key (scene section hash + mesh options)


def tet_faces(tets: np.ndarray) -> np.ndarray:
    """(4M, 3) each tetrahedron's faces as sorted vertex triples (first four columns of `tets`): row k M + e is
    element e's face opposite its vertex k, so a face two elements share appears twice and a boundary face once."""
    v = np.asarray(tets)[:, :4]
    return np.sort(np.concatenate([v[:, [1, 2, 3]], v[:, [0, 2, 3]], v[:, [0, 1, 3]], v[:, [0, 1, 2]]]), axis=1)


def barycentric_gradients(points_m: np.ndarray, tets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each tetrahedron's (first four columns of `tets`) barycentric gradients (M, 4, 3), d lambda_k / d x,
    and its volume (M,)."""
    vertices = points_m[np.asarray(tets)[:, :4]]
    jacobian = np.transpose(vertices[:, 1:] - vertices[:, :1], (0, 2, 1))
    inverse = np.linalg.inv(jacobian)
    gradients = np.concatenate([-inverse.sum(axis=1, keepdims=True), inverse], axis=1)
    return gradients, np.abs(np.linalg.det(jacobian)) / 6


def mesh_key(scene: Scene, embed_circles_m: tuple = (), refine_half_extent_m: tuple | None = None) -> str:
    # the mesh settings as resolved (defaults included), not only as written
    base = scene.section_hash("phantom", "inclusions", "materials", "probe") + f"-{scene.mesh.level}"
    if any(_sized_wall(scene, inc) for inc in scene.inclusions):
        base += f"-w{scene.mesh.elements_across_wall}"
    if not embed_circles_m and refine_half_extent_m is None:
        return f"v{MESH_FORMAT_VERSION}-{base}"
    extra = json.dumps([[list(map(float, c)) for c in embed_circles_m],
                        None if refine_half_extent_m is None else list(map(float, refine_half_extent_m))])
    return f"v{MESH_FORMAT_VERSION}-{base}-{hashlib.sha256(extra.encode()).hexdigest()[:8]}"


def _sized_wall(scene: Scene, inclusion) -> bool:
    """Whether the mesher gives this inclusion's wall its own element size."""
    return bool(inclusion.wall_thickness_m and scene.mesh.elements_across_wall)


def build_mesh(scene: Scene, *, embed_circles_m: tuple[tuple[float, float, float], ...] = (),
               refine_half_extent_m: tuple[float, float] | None = None, use_cache: bool = True) -> TetMesh:
    """Mesh the scene (or read the cached mesh).

    `embed_circles_m`: circles (centre x, centre y, radius) embedded in the top surface so that the mesh
    conforms to them, e.g. the edge of a flat punch in a validation test. `refine_half_extent_m`: refine only
    |x|, |y| below these instead of the whole top surface (validation blocks hundreds of radii wide, where
    only the middle is ever touched). Neither is part of the scene, so both are part of the cache key.
    """
    key = mesh_key(scene, embed_circles_m, refine_half_extent_m)
    path = cache_dir() / f"mesh-{key}.npz"
    if use_cache and path.is_file():
        return _load(path, key)
    if scene.label_volume is not None and (embed_circles_m or refine_half_extent_m is not None):
        raise ValueError("embed_circles_m and refine_half_extent_m are for box phantoms, not a label volume")
    mesh = _generate(scene, embed_circles_m, refine_half_extent_m, key)
    if use_cache:
        _save(path, mesh)
    return mesh


def _save(path: Path, mesh: TetMesh) -> None:
    # Write to a temporary name first so that a parallel reader never sees half a file.
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".npz")
    os.close(fd)
    np.savez(tmp, nodes_m=mesh.nodes_m, tets=mesh.tets, labels=mesh.labels,
             quality=json.dumps(asdict(mesh.quality)))
    os.replace(tmp, path)


def _load(path: Path, key: str) -> TetMesh:
    with np.load(path) as data:
        return TetMesh(data["nodes_m"], data["tets"], data["labels"],
                       MeshQuality(**json.loads(str(data["quality"]))), key)


def _generate(scene: Scene, embed_circles_m, refine_half_extent_m, key: str) -> TetMesh:
    import gmsh

    start = time.perf_counter()
    h_fine, h_far = LEVEL_SIZES_M[scene.mesh.level]
    box = scene.box
    lo, hi = box.lower_m, box.upper_m
    initialised_here = not gmsh.isInitialized()
    if initialised_here:
        gmsh.initialize(interruptible=False)
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.option.setNumber("General.NumThreads", 1)  # one thread: the same mesh every time
        gmsh.model.add(f"phantom-{key}")
        occ = gmsh.model.occ
        box_tag = occ.addBox(*lo, *(hi - lo))
        on_skin = scene.label_volume is not None
        tools, walls = [], []  # walls: (index of the wall's volume in tools, how many volumes, size)
        for inc in [] if on_skin else scene.inclusions:
            volumes = inc.mesher_volumes(occ, box)
            if _sized_wall(scene, inc):
                walls.append((len(tools), len(volumes),
                              min(h_fine, inc.wall_thickness_m / scene.mesh.elements_across_wall)))
            tools += [(3, t) for t in volumes]
        tools += [(2, occ.addDisk(cx, cy, 0.0, r, r)) for cx, cy, r in embed_circles_m]
        pieces = occ.fragment([(3, box_tag)], tools)[1][1:] if tools else []  # each tool's pieces
        occ.synchronize()
        _remove_outside(gmsh, lo, hi)
        kept = set(gmsh.model.getEntities(3))
        wall_volumes = []
        for first, count, size in walls:
            inner = set().union(*pieces[first + 1: first + count])
            tags = [tag for dim, tag in sorted(set(pieces[first]) - inner) if (dim, tag) in kept]
            if tags:
                wall_volumes.append((tags, size))
        rims = [tag for _, tag in gmsh.model.getEntities(1)
                if any(_is_circle(gmsh, tag, circle) for circle in embed_circles_m)]

        h_far = max(h_far, float(np.max(hi - lo)) / FAR_SIZE_FRACTION)
        refined = (hi[:2] if refine_half_extent_m is None
                   else np.minimum(np.asarray(refine_half_extent_m, dtype=float), hi[:2]))
        _grade_from_top(gmsh.model.mesh.field, refined, lo, hi, h_fine, h_far, rims, wall_volumes)
        gmsh.option.setNumber("Mesh.MeshSizeExtendFromBoundary", 0)
        gmsh.option.setNumber("Mesh.MeshSizeFromPoints", 0)
        gmsh.option.setNumber("Mesh.MeshSizeFromCurvature", ELEMENTS_PER_CIRCLE)
        gmsh.option.setNumber("Mesh.MeshSizeMin", min([h_fine / RIM_REFINEMENT] + [s for _, s in wall_volumes]))
        gmsh.option.setNumber("Mesh.MeshSizeMax", h_far)
        # MeshAdapt, not the default Frontal-Delaunay: on the flat top the frontal mesher lays its nodes in rows
        # parallel to the box's edges (every 0.75 mm at the default size), so a probe aligned with the box
        # met a whole row at once and a slide's force wobbled by up to 1 % a 0.5 mm step with the rows'
        # period. MeshAdapt's nodes are in no rows, and its elements are no worse (min gamma 0.27 against 0.25).
        gmsh.option.setNumber("Mesh.Algorithm", 1)
        gmsh.option.setNumber("Mesh.Algorithm3D", 1)
        gmsh.option.setNumber("Mesh.Optimize", 1)
        gmsh.model.mesh.generate(3)

        node_tags, coords, _ = gmsh.model.mesh.getNodes()
        tet_tags, tet_nodes = gmsh.model.mesh.getElementsByType(4)
        gamma = np.asarray(gmsh.model.mesh.getElementQualities(tet_tags, "gamma"))
        gmsh.model.remove()
    finally:
        if initialised_here:
            gmsh.finalize()

    index_of = np.zeros(int(node_tags.max()) + 1, dtype=np.int64)
    index_of[node_tags.astype(np.int64)] = np.arange(len(node_tags))
    nodes = np.asarray(coords).reshape(-1, 3)
    tets = index_of[np.asarray(tet_nodes, dtype=np.int64).reshape(-1, 4)]
    skin_error = 0.0
    if on_skin:
        nodes[np.abs(nodes[:, 2]) <= TOP_TOLERANCE_M, 2] = 0.0
        nodes = onto_skin(scene.skin, box, nodes)
        gamma = tet_gamma(nodes, tets)
        skin_error = skin_error_m(scene.skin, nodes, tets)
    labels = tissue_labels(scene, nodes[tets].mean(axis=1))
    solid = np.array([not scene.materials[label].void for label in labels]) & (labels >= 0)
    tets, labels, gamma = tets[solid], labels[solid], gamma[solid]
    used, tets = np.unique(tets, return_inverse=True)
    tets = tets.reshape(-1, 4)
    nodes = nodes[used]
    if not on_skin:
        nodes[np.abs(nodes[:, 2]) <= TOP_TOLERANCE_M, 2] = 0.0  # the top is exactly z = 0 (contact needs it)

    volume = signed_volumes(nodes, tets)
    flip = volume < 0
    tets[flip] = tets[flip][:, [0, 2, 1, 3]]
    quality = MeshQuality(
        n_nodes=len(nodes), n_tets=len(tets), min_gamma=float(gamma.min()),
        p01_gamma=float(np.percentile(gamma, 1)), median_gamma=float(np.median(gamma)),
        n_poor=int(np.count_nonzero(gamma < 0.1)), min_volume_m3=float(np.abs(volume).min()),
        size_near_top_m=h_fine, size_far_m=h_far, seconds=time.perf_counter() - start, skin_error_m=skin_error)
    return TetMesh(nodes, tets.astype(np.int64), labels.astype(np.int32), quality, key)


def _is_circle(gmsh, curve: int, circle) -> bool:
    cx, cy, r = circle
    xmin, ymin, zmin, xmax, ymax, zmax = gmsh.model.getBoundingBox(1, curve)
    slack = 1e-3 * r
    return (abs(zmin) < slack and abs(zmax) < slack and abs(xmin - (cx - r)) < slack
            and abs(xmax - (cx + r)) < slack and abs(ymin - (cy - r)) < slack and abs(ymax - (cy + r)) < slack)


def _grade_from_top(field, refined_half_extent, lo, hi, h_fine: float, h_far: float, rims=(),
                    wall_volumes=()) -> None:
    """Element size h_fine under the refined part of the top (|x|, |y| <= `refined_half_extent`, down to
    REFINE_DEPTH_M), doubling every GRADING_LAYERS elements
    away from it, up to h_far: geometric grading, so a large block costs little beyond its refined part.
    Embedded circles (a flat punch's rim: a stress singularity the rounded probe does not have) get
    RIM_REFINEMENT times smaller elements at the rim, graded back to h_fine over RIM_LAYERS fine sizes.
    `wall_volumes` ((volume tags, size), ...): thin walls meshed at their own size throughout."""
    boxes, size, margin = [], h_fine, 0.0
    for tags, wall_size in wall_volumes:
        wall = field.add("Constant")
        field.setNumbers(wall, "VolumesList", tags)
        field.setNumber(wall, "VIn", wall_size)
        field.setNumber(wall, "VOut", h_far)
        field.setNumber(wall, "IncludeBoundary", 1)
        boxes.append(wall)
    if rims:
        distance = field.add("Distance")
        field.setNumbers(distance, "CurvesList", list(rims))
        field.setNumber(distance, "Sampling", 400)
        threshold = field.add("Threshold")
        field.setNumber(threshold, "InField", distance)
        field.setNumber(threshold, "SizeMin", h_fine / RIM_REFINEMENT)
        field.setNumber(threshold, "SizeMax", h_far)
        field.setNumber(threshold, "DistMin", 0.0)
        field.setNumber(threshold, "DistMax", RIM_LAYERS * h_fine)
        boxes.append(threshold)
    while True:
        tag = field.add("Box")
        field.setNumber(tag, "VIn", min(size, h_far))
        field.setNumber(tag, "VOut", h_far)
        field.setNumber(tag, "XMin", max(lo[0], -refined_half_extent[0] - margin))
        field.setNumber(tag, "XMax", min(hi[0], refined_half_extent[0] + margin))
        field.setNumber(tag, "YMin", max(lo[1], -refined_half_extent[1] - margin))
        field.setNumber(tag, "YMax", min(hi[1], refined_half_extent[1] + margin))
        field.setNumber(tag, "ZMin", max(lo[2], -REFINE_DEPTH_M - margin))
        field.setNumber(tag, "ZMax", 1.0)
        field.setNumber(tag, "Thickness", GRADING_LAYERS * size)
        boxes.append(tag)
        if size >= h_far:
            break
        margin += GRADING_LAYERS * size
        size *= 2
    smallest = field.add("Min")
    field.setNumbers(smallest, "FieldsList", boxes)
    field.setAsBackgroundMesh(smallest)


def _remove_outside(gmsh, lo: np.ndarray, hi: np.ndarray) -> None:
    slack = 1e-3 * float(np.max(hi - lo))  # OCC bounding boxes are padded by its tolerance
    outside = []
    for dim, tag in gmsh.model.getEntities(3):
        xmin, ymin, zmin, xmax, ymax, zmax = gmsh.model.getBoundingBox(dim, tag)
        if (np.any(np.array([xmin, ymin, zmin]) < lo - slack)
                or np.any(np.array([xmax, ymax, zmax]) > hi + slack)):
            outside.append((dim, tag))
    if outside:
        gmsh.model.occ.remove(outside, recursive=True)
        gmsh.model.occ.synchronize()

