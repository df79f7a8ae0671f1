"""Stage A: the tissue's scatterer map, SCUS-style — hashed cubic cells, nothing stored.

Space is cut into cubic cells of side h. The scatterers of cell (i, j, k) are a pure function of the cell index
and the scene seed: a stateless counter-based hash (splitmix64) gives the cell a Poisson count with mean
density * h^3, uniform positions inside the cell and N(0, 1) amplitudes. Because every cell is an independent
Poisson process of the same intensity, the union is a homogeneous Poisson process with no seams at cell
faces; because nothing depends on which query asked, two overlapping queries (or two processes) return
bit-identical scatterers on their overlap. Memory is the size of the answer, never of the phantom.
"""
from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from .pose import Pose
from .scene import Scene, tissue_labels

# Poisson counts are drawn by inversion in chunks of this mean or less, so exp(-mean) never underflows.
_POISSON_CHUNK_MEAN = 64.0
_CELL_OFFSET = 1 << 31  # cell indices are shifted to non-negative before hashing
# Acoustic shadow: rays along the beam this far apart (lateral, elevation; below the lateral resolution),
# sampled at this step (well below a bone cortex's 2-3 mm); the bone's surface layer that still echoes.
SHADOW_RAY_SPACING_M = (0.2e-3, 0.5e-3)
SHADOW_STEP_M = 0.1e-3
SHADOW_SURFACE_LAYER_M = 0.5e-3


@dataclass(frozen=True)
class ScattererSet:
    positions_m: np.ndarray  # (N, 3) reference (undeformed) positions, phantom frame
    amplitudes: np.ndarray  # (N,) N(0, 1) draw times the echogenicity of the tissue at the reference position
    labels: np.ndarray  # (N,) tissue label (index into scene.materials)

    def __len__(self) -> int:
        return len(self.amplitudes)


def field_of_view_box(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """The imaged region in the probe frame: the crop laterally and in depth, the elevation slab."""
    acq = scene.acquisition
    half_slab = acq.elevation_slab_m / 2
    lower = np.array([acq.crop_x_m[0], -half_slab, acq.crop_z_m[0]])
    upper = np.array([acq.crop_x_m[1], half_slab, acq.crop_z_m[1]])
    return lower, upper


def fetch_box(scene: Scene, pose: Pose, lower_probe_m, upper_probe_m, seed: int | None = None) -> ScattererSet:
    """All of the map's scatterers inside an oriented box, given by its corners in the frame of `pose`.

    `seed` replaces the scene seed (a re-seeded control map); the default is the scene's own map.
    """
    lower = np.asarray(lower_probe_m, dtype=float)
    upper = np.asarray(upper_probe_m, dtype=float)
    corners_phantom = box_corners_phantom(pose, lower, upper)
    # Cells beyond the phantom hold no tissue: clip the search to the box.
    aabb_lower = np.maximum(corners_phantom.min(axis=0), scene.box.lower_m)
    aabb_upper = np.minimum(corners_phantom.max(axis=0), scene.box.upper_m)
    if np.any(aabb_lower > aabb_upper):
        return _empty()
    h = scene.scatterers.cell_size_m
    cell_lower = np.floor(aabb_lower / h).astype(np.int64)
    cell_upper = np.floor(aabb_upper / h).astype(np.int64)
    positions, normal_draws, thinning = _scatterers_in_oriented_box(
        cell_lower, cell_upper, h, _seed(scene, seed), _drawn_density(scene) * h**3, pose.position_m,
        np.ascontiguousarray(pose.rotation), lower, upper, scene.box.lower_m, scene.box.upper_m)
    return shadowed(scene, _tissue(scene, positions, normal_draws, thinning)[0], pose)


def fetch_blocks(scene: Scene, block_lower_cells: np.ndarray, block_cells: int,
                 seed: int | None = None) -> tuple[ScattererSet, np.ndarray]:
    """Every scatterer of whole blocks of block_cells^3 cells, the blocks given by their lowest cell index
    (K x 3), within the phantom: block by block, a block's cells in x, y, z order. Not shadowed (that depends
    on the pose). Returns the set and each block's count (K,). The same scatterers as `fetch_box` draws there:
    a cell's scatterers depend on nothing but its index and the seed."""
    block_lower_cells = np.ascontiguousarray(block_lower_cells, dtype=np.int64).reshape(-1, 3)
    h = scene.scatterers.cell_size_m
    positions, normal_draws, thinning, block = _scatterers_of_blocks(
        block_lower_cells, block_cells, h, _seed(scene, seed), _drawn_density(scene) * h**3, scene.box.lower_m,
        scene.box.upper_m)
    scatterers, tissue = _tissue(scene, positions, normal_draws, thinning)
    return scatterers, np.bincount(block[tissue], minlength=len(block_lower_cells))


def box_corners_phantom(pose: Pose, lower_probe_m, upper_probe_m) -> np.ndarray:
    """The 8 corners (8 x 3, phantom frame) of the box [lower, upper] given in the frame of `pose`."""
    lower, upper = np.asarray(lower_probe_m, dtype=float), np.asarray(upper_probe_m, dtype=float)
    return pose.to_phantom(np.array([[(lower, upper)[b >> a & 1][a] for a in range(3)] for b in range(8)]))


def _seed(scene: Scene, seed: int | None) -> np.uint64:
    return np.uint64(scene.seed if seed is None else seed)


def _drawn_density(scene: Scene) -> float:
    """Tissues of their own density: the map is drawn at the densest and thinned per tissue, each scatterer
    kept by its own hashed uniform (a Poisson process thinned independently is Poisson at the lower rate)."""
    return max(scene.scatterers.density_per_m3, float(scene.scatterer_density_by_label.max()))


def _tissue(scene: Scene, positions, normal_draws, thinning) -> tuple[ScattererSet, np.ndarray]:
    """The drawn scatterers that lie in tissue and survive its thinning, with their echogenicity; and which
    of the drawn ones they are."""
    labels = tissue_labels(scene, positions)
    tissue = labels >= 0  # a segmented body has air inside its box
    density_by_label, drawn_density = scene.scatterer_density_by_label, _drawn_density(scene)
    if np.any(density_by_label != drawn_density):
        tissue &= thinning < density_by_label[np.maximum(labels, 0)] / drawn_density
    labels = labels[tissue]
    return ScattererSet(positions[tissue], normal_draws[tissue] * scene.echogenicity_by_label[labels], labels), tissue


def shadowed(scene: Scene, scatterers: ScattererSet, pose: Pose) -> ScattererSet:
    """The scatterers with those in a shadowing tissue's acoustic shadow at `pose` silenced."""
    if not any(m.shadowing for m in scene.materials):
        return scatterers
    amplitudes = scatterers.amplitudes.copy()
    amplitudes[acoustic_shadow(scene, scatterers.positions_m, pose)] = 0.0
    return ScattererSet(scatterers.positions_m, amplitudes, scatterers.labels)


def acoustic_shadow(scene: Scene, positions_m: np.ndarray, pose: Pose) -> np.ndarray:
    """(N,) bool: whether sound along the beam reaches each point only through a shadowing tissue (bone),
    beyond that tissue's first SHADOW_SURFACE_LAYER_M. Parallel rays along the beam, SHADOW_RAY_SPACING_M
    apart across it, are traced from above the points down through the undeformed tissue, and each point
    takes its nearest ray's first shadowing depth. Refraction and the steered plane waves' slanted paths are
    not modelled. A bone's surface layer stays: its bright boundary."""
    q = pose.to_probe(positions_m)
    if not len(q):
        return np.zeros(0, dtype=bool)
    spacing = np.asarray(SHADOW_RAY_SPACING_M)
    lower, upper = q[:, :2].min(axis=0), q[:, :2].max(axis=0)
    counts = np.floor((upper - lower) / spacing).astype(int) + 1
    gx, gy = np.meshgrid(lower[0] + np.arange(counts[0]) * spacing[0], lower[1] + np.arange(counts[1]) * spacing[1],
                         indexing="ij")
    depths = np.arange(q[:, 2].min() - SHADOW_STEP_M, q[:, 2].max() + SHADOW_STEP_M, SHADOW_STEP_M)
    samples = np.stack(np.broadcast_arrays(gx[:, :, None], gy[:, :, None], depths[None, None, :]), axis=-1)
    labels = tissue_labels(scene, pose.to_phantom(samples.reshape(-1, 3))).reshape(samples.shape[:3])
    shadowing = np.array([m.shadowing for m in scene.materials])[np.maximum(labels, 0)] & (labels >= 0)
    hit = np.where(shadowing.any(axis=2), depths[np.argmax(shadowing, axis=2)], np.inf)  # (rays x, rays y)
    ray = np.minimum(np.rint((q[:, :2] - lower) / spacing).astype(int), counts - 1)
    return q[:, 2] > hit[ray[:, 0], ray[:, 1]] + SHADOW_SURFACE_LAYER_M


def fetch_field_of_view(scene: Scene, pose: Pose, margin_m: float = 0.0, seed: int | None = None) -> ScattererSet:
    lower, upper = field_of_view_box(scene)
    return fetch_box(scene, pose, lower - margin_m, upper + margin_m, seed)


def expected_count(scene: Scene, volume_m3: float) -> float:
    return scene.scatterers.density_per_m3 * volume_m3


def _empty() -> ScattererSet:
    return ScattererSet(np.zeros((0, 3)), np.zeros(0), np.zeros(0, dtype=np.int32))


# ------------------------------------------------------------------------------------------ numba kernels
@numba.njit(cache=True, inline="always")
def _splitmix(z):
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


@numba.njit(cache=True, inline="always")
def _uniform(key, counter):
    """The counter-th uniform in [0, 1) of the stream `key` (53 random bits)."""
    bits = _splitmix(key + (np.uint64(counter) + np.uint64(1)) * np.uint64(0x9E3779B97F4A7C15))
    return np.float64(bits >> np.uint64(11)) * (1.0 / 9007199254740992.0)


@numba.njit(cache=True, inline="always")
def _cell_key(seed, i, j, k):
    h = _splitmix(seed ^ np.uint64(0xD1B54A32D192ED03))
    h = _splitmix(h ^ np.uint64(i + _CELL_OFFSET))
    h = _splitmix(h ^ np.uint64(j + _CELL_OFFSET))
    return _splitmix(h ^ np.uint64(k + _CELL_OFFSET))


@numba.njit(cache=True)
def _poisson_count(key, mean):
    count_stream = _splitmix(key ^ np.uint64(0x632BE59BD9B4E019))
    total = 0
    remaining = mean
    chunk = 0
    while remaining > 0.0:
        lam = min(remaining, _POISSON_CHUNK_MEAN)
        remaining -= lam
        u = _uniform(count_stream, chunk)
        chunk += 1
        term = np.exp(-lam)
        cdf = term
        n = 0
        while u > cdf and n < 1000:
            n += 1
            term *= lam / n
            cdf += term
        total += n
    return total


@numba.njit(cache=True, inline="always")
def _scatterer(key, serial, h, i, j, k):
    base = 5 * serial
    x = (i + _uniform(key, base)) * h
    y = (j + _uniform(key, base + 1)) * h
    z = (k + _uniform(key, base + 2)) * h
    # Box-Muller; 1 - u keeps the logarithm's argument in (0, 1].
    radius = np.sqrt(-2.0 * np.log(1.0 - _uniform(key, base + 3)))
    amplitude = radius * np.cos(2.0 * np.pi * _uniform(key, base + 4))
    return x, y, z, amplitude


@numba.njit(cache=True, inline="always")
def inside_oriented_box(x, y, z, position, rotation, lower, upper, slack):
    """Whether the point lies in the box [lower, upper] (grown by slack) of the frame (position, rotation)."""
    # Probe-frame coordinates are the phantom offset projected on the probe axes (rotation's columns).
    dx, dy, dz = x - position[0], y - position[1], z - position[2]
    for a in range(3):
        c = dx * rotation[0, a] + dy * rotation[1, a] + dz * rotation[2, a]
        if c < lower[a] - slack or c > upper[a] + slack:
            return False
    return True


@numba.njit(cache=True, inline="always")
def _draw_cell(seed, h, i, j, k, first_slot, count, points, amplitudes, thinning):
    """Write cell (i, j, k)'s `count` scatterers (positions, N(0, 1) amplitudes, thinning uniforms) into the
    slots from `first_slot` on."""
    key = _cell_key(seed, i, j, k)
    thinning_stream = _splitmix(key ^ np.uint64(0x2545F4914F6CDD1D))
    for s in range(count):
        x, y, z, a = _scatterer(key, s, h, i, j, k)
        slot = first_slot + s
        points[slot, 0], points[slot, 1], points[slot, 2] = x, y, z
        amplitudes[slot] = a
        thinning[slot] = _uniform(thinning_stream, s)


@numba.njit(cache=True, inline="always")
def _in_box(point, box_lower, box_upper):
    return (box_lower[0] <= point[0] <= box_upper[0] and box_lower[1] <= point[1] <= box_upper[1]
            and box_lower[2] <= point[2] <= box_upper[2])


@numba.njit(cache=True)
def _slots(counts):
    """For cells drawing `counts` scatterers each: each cell's first slot (and the total, last), and empty
    positions, amplitudes, thinning draws and keep flags for every slot."""
    offsets = np.zeros(len(counts) + 1, dtype=np.int64)
    offsets[1:] = np.cumsum(counts)
    total = offsets[-1]
    return (offsets, np.empty((total, 3)), np.empty(total), np.empty(total), np.zeros(total, dtype=np.bool_))


@numba.njit(cache=True)
def _block_cell(block_lower, block_cells, c):
    """Cell c of the blocks' cells (each block's in x, y, z order): its block and its cell index."""
    per_block = block_cells * block_cells * block_cells
    b, local = c // per_block, c % per_block
    return (b, block_lower[b, 0] + local // (block_cells * block_cells),
            block_lower[b, 1] + (local // block_cells) % block_cells, block_lower[b, 2] + local % block_cells)


@numba.njit(cache=True, parallel=True)
def _scatterers_of_blocks(block_lower, block_cells, h, seed, mean_per_cell, box_lower, box_upper):
    """Scatterers of every cell of each block (block b's cells in x, y, z order), those inside the box
    [box_lower, box_upper]; with each one's block."""
    n_cells = block_lower.shape[0] * block_cells ** 3
    counts = np.zeros(n_cells, dtype=np.int64)
    for c in numba.prange(n_cells):
        b, i, j, k = _block_cell(block_lower, block_cells, c)
        counts[c] = _poisson_count(_cell_key(seed, i, j, k), mean_per_cell)
    offsets, points, amplitudes, thinning, keep = _slots(counts)
    block = np.empty(offsets[-1], dtype=np.int64)
    for c in numba.prange(n_cells):
        b, i, j, k = _block_cell(block_lower, block_cells, c)
        _draw_cell(seed, h, i, j, k, offsets[c], counts[c], points, amplitudes, thinning)
        for slot in range(offsets[c], offsets[c + 1]):
            block[slot] = b
            keep[slot] = _in_box(points[slot], box_lower, box_upper)
    return points[keep], amplitudes[keep], thinning[keep], block[keep]


@numba.njit(cache=True, parallel=True)
def _scatterers_in_oriented_box(cell_lower, cell_upper, h, seed, mean_per_cell, position, rotation,
                                lower, upper, box_lower, box_upper):
    nx = cell_upper[0] - cell_lower[0] + 1
    ny = cell_upper[1] - cell_lower[1] + 1
    nz = cell_upper[2] - cell_lower[2] + 1
    n_cells = nx * ny * nz
    cell_slack = h * np.sqrt(3.0) / 2
    counts = np.zeros(n_cells, dtype=np.int64)
    for c in numba.prange(n_cells):
        i = cell_lower[0] + c // (ny * nz)
        j = cell_lower[1] + (c // nz) % ny
        k = cell_lower[2] + c % nz
        if inside_oriented_box((i + 0.5) * h, (j + 0.5) * h, (k + 0.5) * h, position, rotation, lower, upper,
                               cell_slack):
            counts[c] = _poisson_count(_cell_key(seed, i, j, k), mean_per_cell)
    offsets, points, amplitudes, thinning, keep = _slots(counts)
    for c in numba.prange(n_cells):
        if counts[c] == 0:
            continue
        i = cell_lower[0] + c // (ny * nz)
        j = cell_lower[1] + (c // nz) % ny
        k = cell_lower[2] + c % nz
        _draw_cell(seed, h, i, j, k, offsets[c], counts[c], points, amplitudes, thinning)
        for slot in range(offsets[c], offsets[c + 1]):
            x, y, z = points[slot, 0], points[slot, 1], points[slot, 2]
            keep[slot] = (inside_oriented_box(x, y, z, position, rotation, lower, upper, 0.0)
                          and _in_box(points[slot], box_lower, box_upper))
    return points[keep], amplitudes[keep], thinning[keep]
