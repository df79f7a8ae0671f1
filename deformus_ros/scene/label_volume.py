"""A segmentation as the scene's body: a label volume (NIfTI, or .npy with its voxel spacing) and its skin.

Each label maps to a material of the scene or to `air` (outside the body); void materials (a lumen) are
allowed. The NIfTI affine is honoured: its voxel spacing, axis order and flips; it must be axis-aligned
(an oblique volume has to be resampled first). World z is up: the probe comes from +z.

The skin is wherever tissue meets air above it. It is modelled as a height field over the x-y plane (a limb
lying along y on its support, probed from above): every column of the body's x-y footprint holds tissue from
the volume's bottom up to the skin, with air above. The skin height is found to sub-voxel accuracy as the 0.5
level of the body indicator smoothed by a Gaussian of one voxel, smoothed again along the skin (four voxels)
to remove the terraces a binary volume leaves where the skin is nearly level, and interpolated bilinearly
between column centres. On a 40 mm radius cylinder at 0.5 mm voxels that skin is within 0.06 mm of the true
one and its normal within 1.4 degrees. The phantom frame puts the footprint's centre at x = y = 0 and the
highest skin point at z = 0.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numba
import numpy as np

from .model import Box, SceneError

AIR = "air"
NIFTI_SUFFIXES = (".nii", ".nii.gz")
# Columns of a linear part with entries below this fraction of the column's largest count as zero.
OBLIQUE_TOLERANCE = 1e-6
SMOOTHING_VOXELS = 1.0  # Gaussian sigma of the body indicator whose 0.5 level is the skin
SKIN_SMOOTHING_VOXELS = 4.0  # then of the skin heights along x and y
BISECTION_STEPS = 40  # halvings of the skin's height range (10 mm: to 1e-14 m)
# Part of the scene's hash: a mesh cached for one skin extraction is not reused for another.
SKIN_MODEL = f"height-field-v1-{SMOOTHING_VOXELS:g}-{SKIN_SMOOTHING_VOXELS:g}"
# NIfTI spatial units; a file that does not say ("unknown") is taken to be in mm, as scanners write them.
_NIFTI_UNIT_M = {"mm": 1e-3, "unknown": 1e-3, "meter": 1.0, "micron": 1e-6}


@dataclass(frozen=True, eq=False)
class HeightFieldSkin:
    """The undeformed skin z = s(x, y) (phantom frame), bilinear between column centres, constant over the
    outermost half voxel, NaN beyond the footprint. Same interface as `Box` (the flat skin)."""
    heights_m: np.ndarray = field(repr=False)  # (nx, ny) skin z at the column centres
    spacing_m: tuple[float, float]
    half_extent_m: tuple[float, float]  # the footprint is |x| <= half_x, |y| <= half_y
    depth_m: float  # the body's bottom is z = -depth
    flat = False
    # Between its nodes the mesh's skin is a chord of this one (within `MeshQuality.skin_error_m`, ~0.01 mm
    # where a probe touches): fields are sampled this far inside the tissue so that the point is in the mesh.
    sample_depth_m = 0.2e-3

    def _grid(self):
        return (np.ascontiguousarray(self.heights_m), np.asarray(self.spacing_m, dtype=float),
                np.asarray(self.half_extent_m, dtype=float))

    def height_at(self, xy_m: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy_m, dtype=float)
        pairs = np.ascontiguousarray(xy.reshape(-1, 2))
        return _heights(pairs, *self._grid()).reshape(xy.shape[:-1])

    def normal_at(self, xy_m: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy_m, dtype=float)
        step = 0.25 * np.asarray(self.spacing_m)
        gradient = [(self.height_at(xy + d) - self.height_at(xy - d)) / (2 * h)
                    for d, h in ((np.array([step[0], 0.0]), step[0]), (np.array([0.0, step[1]]), step[1]))]
        normal = np.stack([-gradient[0], -gradient[1], np.ones_like(gradient[0])], axis=-1)
        return normal / np.linalg.norm(normal, axis=-1, keepdims=True)

    def beam_depth(self, origins_m: np.ndarray, beam: np.ndarray) -> np.ndarray:
        """Distance along the downward unit `beam` from each origin to the skin (NaN: it misses the skin,
        or meets the body through a side wall). The skin is assumed met once from above along the beam."""
        o = np.ascontiguousarray(np.asarray(origins_m, dtype=float).reshape(-1, 3))
        return _beam_depths(o, np.asarray(beam, dtype=float), float(self.heights_m.min()), *self._grid())

    def on_skin(self, points_m: np.ndarray, tolerance_m: float = 1e-9) -> np.ndarray:
        p = np.asarray(points_m, dtype=float)
        return np.abs(p[..., 2] - self.height_at(p[..., :2])) <= tolerance_m


@dataclass(frozen=True, eq=False)
class LabelVolume:
    """The body from a segmentation, resampled onto phantom axes (x, y, z increasing)."""
    path: str
    labels: np.ndarray = field(repr=False)  # (nx, ny, nz) int32 material label per voxel, -1 air
    spacing_m: tuple[float, float, float]
    skin: HeightFieldSkin
    top_voxel: np.ndarray = field(repr=False)  # (nx, ny) index of each column's highest body voxel
    sha256: str
    kind: ClassVar[str] = "label_volume"

    @property
    def box(self) -> Box:
        nx, ny, _ = self.labels.shape
        return Box(nx * self.spacing_m[0], ny * self.spacing_m[1], self.skin.depth_m)

    def labels_at(self, points_m: np.ndarray) -> np.ndarray:
        """Material label at points (N x 3): the voxel's, -1 above the skin or outside the footprint.
        Between the smooth skin and the voxel staircase the column's top voxel stands in."""
        p = np.ascontiguousarray(np.asarray(points_m, dtype=float).reshape(-1, 3))
        heights, spacing, half = self.skin._grid()
        return _labels_at(p, self.labels, self.top_voxel, np.asarray(self.spacing_m), self.skin.depth_m,
                          heights, spacing, half)

    def volume_by_label_m3(self) -> dict[int, float]:
        values, counts = np.unique(self.labels[self.labels >= 0], return_counts=True)
        voxel = float(np.prod(self.spacing_m))
        return {int(v): float(c) * voxel for v, c in zip(values, counts)}


def read_label_volume(path: Path, where: str, source: str, mapping: dict[int, int],
                      spacing_mm: tuple[float, float, float] | None) -> LabelVolume:
    """Read, reorient, map and check a label volume. `mapping`: file label -> material index (-1: air)."""
    data, spacing_m = _read_voxels(path, where, source, spacing_mm)
    values = np.unique(data)
    unmapped = [int(v) for v in values if int(v) not in mapping]
    if unmapped:
        raise SceneError(f"{source}: {where}.labels: {str(path)!r} holds labels without a mapping: {unmapped} "
                         f"(mapped: {sorted(mapping)}); map each to a material or to {AIR!r}")
    lookup = np.full(int(values.max()) - int(values.min()) + 1, -1, dtype=np.int32)
    for v in values:
        lookup[int(v) - int(values.min())] = mapping[int(v)]
    labels = lookup[data - int(values.min())]
    return _as_body(labels, spacing_m, path, where, source)


def _read_voxels(path: Path, where: str, source: str, spacing_mm) -> tuple[np.ndarray, tuple]:
    if not path.is_file():
        raise SceneError(f"{source}: {where}.file: {str(path)!r} not found")
    name = path.name.lower()
    if name.endswith(".npy"):
        if spacing_mm is None:
            raise SceneError(f"{source}: {where}.spacing_mm: missing required key for the .npy file "
                             f"{str(path)!r} (voxel size along x, y, z in mm)")
        try:
            data = np.load(path, allow_pickle=False)
        except (ValueError, OSError) as e:
            raise SceneError(f"{source}: {where}.file: {str(path)!r} is not a readable .npy array: {e}") from None
        spacing = tuple(float(s) * 1e-3 for s in spacing_mm)
    elif name.endswith(NIFTI_SUFFIXES):
        if spacing_mm is not None:
            raise SceneError(f"{source}: {where}.spacing_mm: {str(path)!r} is NIfTI, whose affine gives the "
                             "spacing: remove the key")
        data, spacing = _read_nifti(path, where, source)
    else:
        raise SceneError(f"{source}: {where}.file: {str(path)!r}: expected a NIfTI (.nii, .nii.gz) or .npy file")
    if data.ndim != 3:
        raise SceneError(f"{source}: {where}.file: {str(path)!r} has shape {data.shape}, expected a 3-D volume")
    if not np.issubdtype(data.dtype, np.integer):
        whole = np.issubdtype(data.dtype, np.floating) and np.all(np.isfinite(data)) and np.all(data == np.round(data))
        if not whole:
            raise SceneError(f"{source}: {where}.file: {str(path)!r} holds non-integer values ({data.dtype}): "
                             "a label volume holds integer labels")
    return np.asarray(data).astype(np.int64), spacing


def _read_nifti(path: Path, where: str, source: str):
    import nibabel

    try:
        image = nibabel.load(str(path))
        data = np.asanyarray(image.dataobj)
    except Exception as e:  # nibabel raises several kinds for a broken file
        raise SceneError(f"{source}: {where}.file: {str(path)!r} could not be read as NIfTI: {e}") from None
    if data.ndim == 4 and data.shape[3] == 1:  # a single-volume series
        data = data[..., 0]
    if data.ndim != 3:
        raise SceneError(f"{source}: {where}.file: {str(path)!r} has shape {data.shape}, expected a 3-D volume")
    linear = np.asarray(image.affine, dtype=float)[:3, :3]
    norms = np.linalg.norm(linear, axis=0)
    if not np.all(np.isfinite(linear)) or np.any(norms == 0):
        axis = int(np.flatnonzero(~(norms > 0))[0]) if np.any(~(norms > 0)) else -1
        raise SceneError(f"{source}: {where}.file: {str(path)!r} has an affine with a zero or non-finite voxel "
                         f"axis (column {axis} of {linear.round(6).tolist()}): no voxel size along it")
    significant = np.abs(linear) > OBLIQUE_TOLERANCE * norms
    world_axis = np.argmax(np.abs(linear), axis=0)
    if np.any(significant.sum(axis=0) != 1) or len(set(world_axis.tolist())) != 3:
        raise SceneError(f"{source}: {where}.file: {str(path)!r} has an oblique affine "
                         f"{linear.round(6).tolist()}: resample it onto axis-aligned voxels first")
    # Put voxel axes in world x, y, z order, each increasing.
    order = [int(np.flatnonzero(world_axis == w)[0]) for w in range(3)]
    data = np.transpose(data, order)
    for w, k in enumerate(order):
        if linear[w, k] < 0:
            data = np.flip(data, axis=w)
    unit = _NIFTI_UNIT_M.get(image.header.get_xyzt_units()[0])
    if unit is None:
        raise SceneError(f"{source}: {where}.file: {str(path)!r} gives its spatial unit as "
                         f"{image.header.get_xyzt_units()[0]!r}, expected mm, meter or micron")
    return np.ascontiguousarray(data), tuple(float(norms[k]) * unit for k in order)


def _as_body(labels: np.ndarray, spacing_m, path: Path, where: str, source: str) -> LabelVolume:
    body = labels >= 0
    if not body.any():
        raise SceneError(f"{source}: {where}: {str(path)!r} holds no tissue: every label maps to {AIR!r}")
    top_layer = int(np.count_nonzero(body[:, :, -1]))
    if top_layer:
        raise SceneError(f"{source}: {where}: {str(path)!r} has no air above the skin: tissue reaches the top "
                         f"of the volume in {top_layer} columns, so the skin there is cut off")
    columns = body.any(axis=2)
    ix, iy = np.flatnonzero(columns.any(axis=1)), np.flatnonzero(columns.any(axis=0))
    window = (slice(ix[0], ix[-1] + 1), slice(iy[0], iy[-1] + 1))
    labels, body, columns = labels[window], body[window], columns[window]
    if not columns.all():
        raise SceneError(f"{source}: {where}: {str(path)!r}: {int(np.count_nonzero(~columns))} columns inside the "
                         "body's x-y footprint hold no tissue; the skin must be a height field over a rectangle "
                         "(e.g. a limb along y, resting on its support)")
    top = body.shape[2] - 1 - np.argmax(body[:, :, ::-1], axis=2)  # highest body voxel per column
    below = np.arange(body.shape[2])[None, None, :] <= top[:, :, None]
    gaps = below & ~body
    if gaps.any():
        i, j, k = (int(v[0]) for v in np.nonzero(gaps))
        raise SceneError(f"{source}: {where}: {str(path)!r}: air below the skin in {int(gaps.any(axis=2).sum())} "
                         f"columns (first at voxel {i}, {j}, {k} of the footprint): the body must fill each column "
                         "from the volume's bottom up to its skin (map enclosed cavities to a void material)")
    labels = np.ascontiguousarray(labels[:, :, :int(top.max()) + 2])
    heights_from_bottom = _skin_heights(body[:, :, :int(top.max()) + 2], spacing_m[2])
    depth = float(heights_from_bottom.max())
    nx, ny = columns.shape
    skin = HeightFieldSkin(heights_from_bottom - depth, (spacing_m[0], spacing_m[1]),
                           (nx * spacing_m[0] / 2, ny * spacing_m[1] / 2), depth)
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    return LabelVolume(str(path), labels.astype(np.int32), tuple(spacing_m), skin, top.astype(np.int64), digest)


def _skin_heights(body: np.ndarray, dz: float) -> np.ndarray:
    """Per column, the height above the volume's bottom where the smoothed body indicator falls through 0.5
    (a flat top at a voxel face gives that face exactly)."""
    from scipy.ndimage import gaussian_filter

    smooth = gaussian_filter(body.astype(np.float32), SMOOTHING_VOXELS, mode="nearest")
    # The highest voxel centre still at or above 0.5, and the one above it.
    at_or_above = smooth >= 0.5
    last = body.shape[2] - 1 - np.argmax(at_or_above[:, :, ::-1], axis=2)
    last = np.minimum(last, body.shape[2] - 2)
    lower = np.take_along_axis(smooth, last[:, :, None], axis=2)[:, :, 0].astype(float)
    upper = np.take_along_axis(smooth, last[:, :, None] + 1, axis=2)[:, :, 0].astype(float)
    fraction = np.clip((lower - 0.5) / np.maximum(lower - upper, 1e-12), 0.0, 1.0)
    # A skin nearly parallel to the voxel faces comes out in terraces of one voxel; smoothing the heights
    # along the skin evens them out (on a 40 mm radius it moves the skin by ~0.05 mm).
    return gaussian_filter((last + 0.5 + fraction) * dz, SKIN_SMOOTHING_VOXELS, mode="nearest")


# ------------------------------------------------------------------------------------------ numba kernels
@numba.njit(cache=True, inline="always")
def _height(x, y, heights, spacing, half):
    if abs(x) > half[0] or abs(y) > half[1]:
        return np.nan
    nx, ny = heights.shape
    # Column centres sit at -half + (i + 0.5) spacing.
    u = min(max((x + half[0]) / spacing[0] - 0.5, 0.0), nx - 1.0)
    v = min(max((y + half[1]) / spacing[1] - 0.5, 0.0), ny - 1.0)
    i, j = min(int(u), nx - 2), min(int(v), ny - 2)
    if nx == 1:
        i, u = 0, 0.0
    if ny == 1:
        j, v = 0, 0.0
    fu, fv = u - i, v - j
    i1, j1 = min(i + 1, nx - 1), min(j + 1, ny - 1)
    return ((1 - fu) * (1 - fv) * heights[i, j] + fu * (1 - fv) * heights[i1, j]
            + (1 - fu) * fv * heights[i, j1] + fu * fv * heights[i1, j1])


@numba.njit(cache=True)
def _heights(xy, heights, spacing, half):
    out = np.empty(len(xy))
    for n in range(len(xy)):
        out[n] = _height(xy[n, 0], xy[n, 1], heights, spacing, half)
    return out


@numba.njit(cache=True, parallel=True)
def _beam_depths(origins, beam, lowest, heights, spacing, half):
    out = np.full(len(origins), np.nan)
    for n in numba.prange(len(origins)):
        ox, oy, oz = origins[n, 0], origins[n, 1], origins[n, 2]
        # Between the plane z = 0 (at or above the skin) and the skin's lowest point (at or below it).
        t_above, t_below = -oz / beam[2], (lowest - oz) / beam[2]
        for _ in range(BISECTION_STEPS):
            t = 0.5 * (t_above + t_below)
            s = _height(ox + t * beam[0], oy + t * beam[1], heights, spacing, half)
            if np.isnan(s) or oz + t * beam[2] > s:
                t_above = t
            else:
                t_below = t
        t = 0.5 * (t_above + t_below)
        s = _height(ox + t * beam[0], oy + t * beam[1], heights, spacing, half)
        if not np.isnan(s) and abs(oz + t * beam[2] - s) <= 1e-12:
            out[n] = t
    return out


@numba.njit(cache=True, parallel=True)
def _labels_at(points, labels, top_voxel, voxel, depth, heights, spacing, half):
    out = np.full(len(points), -1, dtype=np.int32)
    nx, ny, nz = labels.shape
    for n in numba.prange(len(points)):
        x, y, z = points[n, 0], points[n, 1], points[n, 2]
        s = _height(x, y, heights, spacing, half)
        if np.isnan(s) or z > s or z < -depth:
            continue
        i = min(int((x + half[0]) / voxel[0]), nx - 1)
        j = min(int((y + half[1]) / voxel[1]), ny - 1)
        k = min(int((z + depth) / voxel[2]), top_voxel[i, j], nz - 1)
        out[n] = labels[i, j, k]
    return out
