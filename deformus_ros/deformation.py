"""Stage C, second half: move the reference scatterers with the displacement field, keep what is imaged.

A scatterer seen at the current pose P sits at X + u(X), where X is its reference (undeformed) position.
An X outside the field of view at P lies beyond one of its faces by at most how far tissue moves in through
that face, so fetching the reference map in the field of view grown by each face's inflow (plus a margin;
`mechanics.displacement_bounds_in_box`), displacing, and cropping back to the real field of view at P gives
exactly the scatterers that belong in the image. Under a probe that inflow is about the indentation through
the face under the probe and little elsewhere. Fetching only the real field of view (the ablation) loses
those that moved in from outside it, which leaves voids near the probe (paper, Table 2).

A sequence's frames draw their reference scatterers through a `ScattererCache`: 2 mm blocks of cells, each
located in the mesh once and kept, so a frame draws and locates only the blocks it sees for the first time.
"""
from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass
from typing import Callable

import numba
import numpy as np

from .mechanics.fields import PointLocation
from .pose import Pose
from .scatterers import (ScattererSet, box_corners_phantom, fetch_blocks, fetch_box, field_of_view_box,
                         inside_oriented_box, shadowed)
from .scene import Scene

EXPANSION_MARGIN_M = 0.5e-3
# The scatterer cache keeps blocks of this many cells a side (2 mm at the default 1 mm cells: little beyond the
# expanded view is drawn, and a hand-held sequence, about 1 mm a frame at 30 Hz, draws a new layer of blocks
# every other frame) and at most this many blocks (about 50 MB; a tilted view needs about 2500).
BLOCK_CELLS = 2
MAX_CACHED_BLOCKS = 4096


@dataclass(frozen=True)
class DeformedScatterers:
    scatterers: ScattererSet  # deformed positions (phantom frame), in the real field of view at the pose
    fetched: int  # reference scatterers fetched (the expanded field of view)
    dropped_outside_tissue: int  # no displacement there: void lumen or outside the mesh
    expansion_m: np.ndarray  # (2, 3) how far the field of view was grown at the lower and upper end of each axis


class ScattererCache:
    """The reference scatterers of recently imaged blocks of cells, each with where it lies in the mesh
    (`locate(points)`: e.g. `mechanics.locate_points` bound to one mechanics), kept between the frames of a
    sequence: a frame draws and locates only the blocks its expanded view enters for the first time.

    A block's scatterers are a pure function of its cells and the seed, so what a frame gets does not depend
    on what was cached: the scatterers `fetch_box` draws in the same box (`tests/test_deformation.py`), in
    block order (blocks in x, y, z order, then their cells), the same for any history. The least recently
    used blocks are dropped beyond MAX_CACHED_BLOCKS. One cache serves one scene and mesh."""

    def __init__(self, scene: Scene, locate: Callable[[np.ndarray], PointLocation],
                 max_blocks: int = MAX_CACHED_BLOCKS):
        self.scene, self.locate, self.max_blocks = scene, locate, max_blocks
        self.blocks_drawn = 0
        # Each block's points lie in one run of rows of the `_store` arrays (positions, amplitudes, labels,
        # element, shape values): a frame selects its points from the runs of its blocks in place, where
        # joining its blocks (hundreds, two to three times its points) first cost more than the selection.
        self._runs: OrderedDict[tuple, tuple[int, int]] = OrderedDict()  # block key -> (first row, rows)
        self._store: tuple[np.ndarray, ...] | None = None
        self._rows_used = 0
        self._lock = threading.Lock()  # a simulator's frames may be rendered from more than one thread

    def fetch(self, pose: Pose, lower_probe_m, upper_probe_m, seed: int | None = None):
        """The scatterers in an oriented box (corners in the frame of `pose`), shadowed at `pose`, and their
        location in the mesh (`locate`'s result)."""
        blocks = self._blocks_meeting(pose, np.asarray(lower_probe_m, float), np.asarray(upper_probe_m, float))
        if not len(blocks):  # the box misses the phantom
            empty = fetch_box(self.scene, pose, lower_probe_m, upper_probe_m, seed)
            return empty, self.locate(empty.positions_m)
        keys = [(seed, *block) for block in blocks.tolist()]
        with self._lock:
            missing = [n for n, key in enumerate(keys) if key not in self._runs]
            if missing:
                self._draw(blocks[missing], [keys[n] for n in missing], seed)
            for key in keys:
                self._runs.move_to_end(key)
            runs = np.array([self._runs[key] for key in keys], np.int64)
            while len(self._runs) > max(self.max_blocks, len(keys)):
                self._runs.popitem(last=False)
            # Rows are only ever appended, or copied to new arrays: what a frame reads stays as it is.
            store = self._store
        positions, amplitudes, labels, element, shape_values = _rows_in_box(
            runs[:, 0], runs[:, 1], *store, pose.position_m, np.ascontiguousarray(pose.rotation),
            np.asarray(lower_probe_m, float), np.asarray(upper_probe_m, float))
        return shadowed(self.scene, ScattererSet(positions, amplitudes, labels), pose), PointLocation(element,
                                                                                                     shape_values)

    def _blocks_meeting(self, pose: Pose, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
        """Lowest cells (K x 3) of the blocks, within the phantom, that the oriented box meets, in x, y, z order."""
        scene, h = self.scene, self.scene.scatterers.cell_size_m
        side = BLOCK_CELLS * h
        corners = box_corners_phantom(pose, lower, upper)
        first = np.floor(np.maximum(corners.min(axis=0), scene.box.lower_m) / side).astype(np.int64)
        last = np.floor(np.minimum(corners.max(axis=0), scene.box.upper_m) / side).astype(np.int64)
        if np.any(last < first):
            return np.zeros((0, 3), np.int64)
        grid = np.stack(np.meshgrid(*(np.arange(a, b + 1) for a, b in zip(first, last)), indexing="ij"), axis=-1)
        grid = grid.reshape(-1, 3)
        centres = pose.to_probe((grid + 0.5) * side)
        slack = side * np.sqrt(3.0) / 2
        meets = np.all((centres >= lower - slack) & (centres <= upper + slack), axis=1)
        return grid[meets] * BLOCK_CELLS

    def _draw(self, blocks: np.ndarray, keys: list, seed: int | None) -> None:
        drawn, counts = fetch_blocks(self.scene, blocks, BLOCK_CELLS, seed)
        location = self.locate(drawn.positions_m)
        fields = (drawn.positions_m, drawn.amplitudes, drawn.labels, location.element, location.shape_values)
        self._make_room(fields)
        first = self._rows_used
        for target, field in zip(self._store, fields):
            target[first:first + len(drawn)] = field
        self._rows_used += len(drawn)
        ends = np.cumsum(counts)
        for key, start, end in zip(keys, ends - counts, ends):
            self._runs[key] = (first + int(start), int(end - start))
        self.blocks_drawn += len(keys)

    def _make_room(self, fields: tuple[np.ndarray, ...]) -> None:
        """Room in the store for the rows of `fields`: dropped blocks' rows are reclaimed once the store is
        full and they are half of it (the kept blocks copied, in their order, to new arrays), and the store
        grows by doubling."""
        rows = len(fields[0])
        if self._store is None:
            self._store = _empty_like(fields, max(rows, 1 << 16))
            return
        capacity = len(self._store[0])
        if self._rows_used + rows <= capacity:
            return
        kept = sum(count for _, count in self._runs.values())
        new = _empty_like(fields, max(capacity if 2 * kept < capacity else 2 * capacity, kept + rows))
        row = 0
        for key, (first, count) in self._runs.items():
            for target, field in zip(new, self._store):
                target[row:row + count] = field[first:first + count]
            self._runs[key] = (row, count)
            row += count
        self._store, self._rows_used = new, row


def _empty_like(fields: tuple[np.ndarray, ...], rows: int) -> tuple[np.ndarray, ...]:
    return tuple(np.empty((rows,) + field.shape[1:], field.dtype) for field in fields)


@numba.njit(cache=True, parallel=True)
def _rows_in_box(first, count, positions, amplitudes, labels, element, shape_values, position, rotation, lower,
                 upper):
    """The rows, in run order, of the runs first[r] .. first[r] + count[r] whose positions (phantom frame) lie
    in the box [lower, upper] of the frame (position, rotation): (positions, amplitudes, labels, element,
    shape values) of those rows."""
    n_runs = first.shape[0]
    scanned = np.zeros(n_runs + 1, np.int64)  # run r's rows are inside[scanned[r]:scanned[r + 1]]
    scanned[1:] = np.cumsum(count)
    inside = np.empty(scanned[-1], np.bool_)
    kept = np.empty(n_runs, np.int64)
    for r in numba.prange(n_runs):
        n = 0
        for j in range(count[r]):
            p = first[r] + j
            inside[scanned[r] + j] = inside_oriented_box(positions[p, 0], positions[p, 1], positions[p, 2],
                                                         position, rotation, lower, upper, 0.0)
            n += inside[scanned[r] + j]
        kept[r] = n
    offsets = np.zeros(n_runs + 1, np.int64)
    offsets[1:] = np.cumsum(kept)
    n_out = offsets[-1]
    out_positions = np.empty((n_out, 3), positions.dtype)
    out_amplitudes = np.empty(n_out, amplitudes.dtype)
    out_labels = np.empty(n_out, labels.dtype)
    out_element = np.empty(n_out, element.dtype)
    out_shape_values = np.empty((n_out, shape_values.shape[1]), shape_values.dtype)
    for r in numba.prange(n_runs):
        row = offsets[r]
        for j in range(count[r]):
            p = first[r] + j
            if inside[scanned[r] + j]:
                out_positions[row] = positions[p]
                out_amplitudes[row] = amplitudes[p]
                out_labels[row] = labels[p]
                out_element[row] = element[p]
                out_shape_values[row] = shape_values[p]
                row += 1
    return out_positions, out_amplitudes, out_labels, out_element, out_shape_values


def deformed_field_of_view(scene: Scene, pose: Pose, displacement_at: Callable[..., np.ndarray],
                           max_displacement_m, *, expand: bool = True, seed: int | None = None,
                           cache: ScattererCache | None = None) -> DeformedScatterers:
    """The deformed scatterers in the field of view at `pose`.

    `max_displacement_m` bounds how far tissue moves into the view: one number; one per probe axis
    (lateral, elevation, beam); or one per face (2 x 3: the lower ends, then the upper ends, as
    `displacement_bounds_in_box` gives them), which keeps the expanded volume small where little flows in.
    `displacement_at(points)` gives u at reference positions (NaN where there is no tissue to move them);
    with a `cache`, the scatterers come from it and `displacement_at(points, location)` is given where they
    lie in the mesh too.
    Scatterers pushed inside the probe need no test of their own: the rigid body lies behind its face
    (probe z <= 0), and the view starts at the face, so the crop drops them.
    """
    lower, upper = field_of_view_box(scene)
    expansion = (np.broadcast_to(np.asarray(max_displacement_m, dtype=float), (2, 3)) + EXPANSION_MARGIN_M
                 if expand else np.zeros((2, 3)))
    if cache is None:
        reference = fetch_box(scene, pose, lower - expansion[0], upper + expansion[1], seed)
        displacement = displacement_at(reference.positions_m)
    else:
        reference, location = cache.fetch(pose, lower - expansion[0], upper + expansion[1], seed)
        displacement = displacement_at(reference.positions_m, location)
    moved, keep, has_tissue = _moved_into_view(reference.positions_m, np.ascontiguousarray(displacement, dtype=float),
                                               pose.position_m, np.ascontiguousarray(pose.rotation), lower, upper)
    deformed = ScattererSet(moved[keep], reference.amplitudes[keep], reference.labels[keep])
    return DeformedScatterers(deformed, len(reference), int(np.count_nonzero(~has_tissue)), expansion)


def warm_up(scene: Scene) -> None:
    """Compile (or load) the kernels a deformed frame runs here, so that no frame pays for it."""
    point, frame = np.zeros((1, 3)), Pose(np.zeros(3), np.eye(3))
    drawn, _ = fetch_blocks(scene, np.zeros((1, 3), np.int64), 1)
    rows = len(drawn)
    _rows_in_box(np.zeros(1, np.int64), np.full(1, rows), drawn.positions_m, drawn.amplitudes, drawn.labels,
                 np.zeros(rows, np.int64), np.zeros((rows, 4)), frame.position_m, frame.rotation, -np.ones(3),
                 np.ones(3))
    _moved_into_view(point, point, frame.position_m, frame.rotation, -np.ones(3), np.ones(3))


@numba.njit(cache=True, parallel=True)
def _moved_into_view(positions, displacement, position, rotation, lower, upper):
    """Each point moved by its displacement; whether it has one (finite), and whether it then lies in the box
    [lower, upper] of the frame (position, rotation)."""
    n = positions.shape[0]
    moved = np.empty((n, 3))
    keep = np.zeros(n, dtype=np.bool_)
    has_tissue = np.zeros(n, dtype=np.bool_)
    for p in numba.prange(n):
        x = positions[p, 0] + displacement[p, 0]
        y = positions[p, 1] + displacement[p, 1]
        z = positions[p, 2] + displacement[p, 2]
        moved[p, 0], moved[p, 1], moved[p, 2] = x, y, z
        if np.isfinite(x) and np.isfinite(y) and np.isfinite(z):
            has_tissue[p] = True
            keep[p] = inside_oriented_box(x, y, z, position, rotation, lower, upper, 0.0)
    return moved, keep, has_tissue
