"""Stage A, lazily per area: the stiffness condensed onto the tile of top surface the probe touches.

A frame's contact solve needs the compliance C = (K^-1)_BB of the top-surface nodes that can touch the probe.
For loads applied only to a set B of surface nodes, the Schur complement of K onto B is exact, whatever B is:
every other node, on the surface or inside, is eliminated, not clamped. So contact can be solved anywhere on
the top surface by condensing onto a tile that covers the nodes the probe can reach at this pose, and any two
tiles that both cover them give the same solution to round-off: tile boundaries never show in the result.

Tiles are chosen as a pure function of the pose (never of what happens to be cached), so a pose always gives
bit-identical frames: the centre of the nodes the probe can touch picks a cell of a TILE_PITCH_M grid centred
on the phantom's axis (the tile's core), and the tile reaches beyond the core by the extent of those nodes plus TILE_MARGIN_M, rounded
up to TILE_EXTENT_STEP_M. A probe sliding across the skin changes tile once per TILE_PITCH_M; a new tile costs
one partial factorisation (seconds), is cached on disk by the stiffness' key and tile index, and the last
MAX_TILES_IN_MEMORY are kept in memory (so memory does not grow with the distance swept).
"""
from __future__ import annotations

import math
import os
import tempfile
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, replace
from functools import cached_property

import numba
import numpy as np
import scipy.sparse as sp

from ..paths import cache_dir
from .assembly import Mechanics
from .solver import schur_complement, spd_inverse
from .volume_patches import volume_constraint

TILE_PITCH_M = 10e-3
TILE_EXTENT_STEP_M = 5e-3
# With this margin the L11-5v's footprint (nodes within +-2.5 mm of the face centre in elevation, +-19 mm
# laterally) sits mid-step of the extension ladder, so hand tremor does not flip a sweep between tile sizes.
TILE_MARGIN_M = 4.5e-3
MAX_TILES_IN_MEMORY = 3
TILE_FORMAT_VERSION = 4
_LOCK = threading.Lock()  # the node prepares tiles in one thread while another solves


@dataclass(frozen=True, eq=False)
class ContactTile:
    index: tuple[int, int, int, int]  # core cell (ix, iy), extension in steps (ex, ey)
    lower_m: np.ndarray  # (2,) x, y corner of the tile's region (before clipping to the phantom)
    upper_m: np.ndarray  # (2,)
    points: np.ndarray  # (B,) finite-element points: the top-surface points inside the region
    points_m: np.ndarray  # (B, 3)
    outside: np.ndarray  # (T,) bool over the mechanics' top points: not in the tile
    compliance: np.ndarray  # (3B, 3B) displacement of the tile's DOFs per unit nodal force on them
    nodal_area_m2: np.ndarray  # (B,) top-surface area each point carries
    load_area_m2: np.ndarray  # (B,) nodal force per unit uniform traction
    seconds: float  # to build or load it in this process
    loaded_from_cache: bool

    @cached_property
    def tangential_stiffness_n_m(self) -> np.ndarray:
        """(B,) force per unit in-plane displacement of each point on its own: 1 / its x, y compliance."""
        diagonal = np.diagonal(self.compliance).reshape(-1, 3)
        return 2.0 / (diagonal[:, 0] + diagonal[:, 1])

    def covers(self, lower_m, upper_m) -> bool:
        return bool(np.all(np.asarray(lower_m) >= self.lower_m) and np.all(np.asarray(upper_m) <= self.upper_m))


def tile_index(lower_m, upper_m) -> tuple[int, int, int, int]:
    """The tile for the x, y box [lower, upper] of the surface the probe can touch."""
    lower, upper = np.asarray(lower_m, dtype=float), np.asarray(upper_m, dtype=float)
    centre, half = (lower + upper) / 2, (upper - lower) / 2
    core = [math.floor(c / TILE_PITCH_M + 0.5) for c in centre]  # cells centred on multiples of the pitch
    extension = [max(1, math.ceil((h + TILE_MARGIN_M) / TILE_EXTENT_STEP_M)) for h in half]
    return core[0], core[1], extension[0], extension[1]


def tile_region(index: tuple[int, int, int, int]) -> tuple[np.ndarray, np.ndarray]:
    core, extension = np.array(index[:2], dtype=float), np.array(index[2:], dtype=float)
    reach = TILE_PITCH_M / 2 + extension * TILE_EXTENT_STEP_M
    return core * TILE_PITCH_M - reach, core * TILE_PITCH_M + reach


def contact_tile(mechanics: Mechanics, lower_m, upper_m) -> tuple[ContactTile, bool]:
    """The tile covering the x, y box [lower, upper], and whether it had to be built or read from disk
    (False: it was in memory)."""
    index = tile_index(lower_m, upper_m)
    with _LOCK:
        tiles: OrderedDict = mechanics._runtime.setdefault("tiles", OrderedDict())
        if index in tiles:
            tiles.move_to_end(index)
            return tiles[index], False
        tile = _load_or_build(mechanics, index)
        tiles[index] = tile
        while len(tiles) > MAX_TILES_IN_MEMORY:
            tiles.popitem(last=False)
        return tile, True


def restricted_tile(tile: ContactTile, keep: np.ndarray) -> ContactTile:
    """The tile's points where `keep` (B,) holds, with their compliance: exact for loads on those points
    alone (a Schur complement restricted to some of its points is the Schur complement onto them). Its
    `outside` counts the points left out as outside."""
    if keep.all():
        return tile
    outside = tile.outside.copy()
    outside[np.flatnonzero(~tile.outside)[~keep]] = True
    compliance = compliance_among(tile.compliance, np.flatnonzero(keep)).reshape(3 * int(keep.sum()), -1)
    return replace(tile, points=tile.points[keep], points_m=tile.points_m[keep], outside=outside,
                   compliance=compliance, nodal_area_m2=tile.nodal_area_m2[keep],
                   load_area_m2=tile.load_area_m2[keep])


@numba.njit(cache=True)
def compliance_among(compliance, rows):
    """(R, 3, R, 3) the compliance (3B x 3B) among some of its points (`rows`, R indices into B): their
    3 x 3 blocks, gathered (a NumPy fancy index costs three times as much)."""
    n = rows.shape[0]
    out = np.empty((n, 3, n, 3))
    for i in range(n):
        for a in range(3):
            source = compliance[3 * rows[i] + a]
            for j in range(n):
                start = 3 * rows[j]
                for b in range(3):
                    out[i, a, j, b] = source[start + b]
    return out


def _load_or_build(mechanics: Mechanics, index) -> ContactTile:
    start = time.perf_counter()
    lower, upper = tile_region(index)
    top = mechanics.top_points_m
    slack = 1e-9
    inside = np.all((top[:, :2] >= lower - slack) & (top[:, :2] <= upper + slack), axis=1)
    rows = np.flatnonzero(inside)
    points = mechanics.top_points[rows]
    path = cache_dir() / f"tile-{mechanics.key}-v{TILE_FORMAT_VERSION}-{'_'.join(map(str, index))}.npy"
    loaded = False
    if mechanics.use_cache and path.is_file():
        compliance = np.load(path)
        loaded = compliance.shape == (3 * len(points), 3 * len(points))
    if not loaded:
        compliance = _condense(mechanics, points)
        if mechanics.use_cache:
            fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".npy")
            os.close(fd)
            np.save(tmp, compliance)
            os.replace(tmp, path)  # atomic: a parallel reader never sees half a file
    return ContactTile(index=index, lower_m=lower, upper_m=upper, points=points, points_m=mechanics.points_m[points],
                       outside=~inside,
                       compliance=compliance, nodal_area_m2=mechanics.top_nodal_area_m2[rows],
                       load_area_m2=mechanics.top_load_area_m2[rows], seconds=time.perf_counter() - start,
                       loaded_from_cache=loaded)


def _condense(mechanics: Mechanics, points: np.ndarray) -> np.ndarray:
    """C = S^-1, S the Schur complement of the free stiffness onto the points' DOFs.

    Where the stiffness takes the volume term over patches, K = K_shear + G^T G (`volume_constraint`), S is
    that of the mixed form [[K_shear, G^T], [G, -I]] with one pressure unknown a patch: eliminating the
    pressures gives K back, so S is the same to round-off, but the factor couples a patch's nodes through
    its pressure instead of each with every other, and fills in less (10.6-11.2 against 12.5-13.0 s for a
    tile of 825 points on the default mesh, 2 cores, run in turn)."""
    stiffness, tile_dofs = mechanics.stiffness, mechanics.point_dofs[points].ravel()
    interior = np.ones(stiffness.shape[0], dtype=bool)
    interior[mechanics.fixed_dofs] = False
    interior[tile_dofs] = False
    interior = np.flatnonzero(interior)
    if not len(mechanics.patch_lame_lambda_pa):
        order = np.concatenate([interior, tile_dofs])
        return spd_inverse(schur_complement(stiffness, order, len(tile_dofs)))
    constraint = volume_constraint(mechanics.points_m, mechanics.element_points, mechanics.point_dofs,
                                   mechanics.element_patch, mechanics.patch_lame_lambda_pa)
    n_patches = constraint.shape[0]
    mixed = sp.bmat([[stiffness - constraint.T @ constraint, constraint.T],
                     [constraint, -sp.identity(n_patches)]], format="csr")
    order = np.concatenate([interior, stiffness.shape[0] + np.arange(n_patches), tile_dofs])
    return spd_inverse(schur_complement(mixed, order, len(tile_dofs), definite=False))
