"""Stage C, second half: move the reference scatterers with the displacement field, keep what is imaged.

A scatterer seen at the current pose P sits at X + u(X), where X is its reference (undeformed) position.
Any such X lies within max|u_a| of the field of view at P along each probe axis a, so fetching the reference
map in the field of view grown by the largest displacement along each axis (plus a margin), displacing, and
cropping back to the real field of view
at P gives exactly the scatterers that belong in the image. Fetching only the real field of view (the
ablation) loses those that moved in from outside it, which leaves voids near the probe (paper, Table 2).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numba
import numpy as np

from .pose import Pose
from .scatterers import ScattererSet, fetch_box, field_of_view_box, inside_oriented_box
from .scene import Scene

EXPANSION_MARGIN_M = 0.5e-3


@dataclass(frozen=True)
class DeformedScatterers:
    scatterers: ScattererSet  # deformed positions (phantom frame), in the real field of view at the pose
    fetched: int  # reference scatterers fetched (the expanded field of view)
    dropped_outside_tissue: int  # no displacement there: void lumen or outside the mesh
    expansion_m: np.ndarray  # how far the field of view was grown on both sides along each probe axis


def deformed_field_of_view(scene: Scene, pose: Pose, displacement_at: Callable[[np.ndarray], np.ndarray],
                           max_displacement_m, *, expand: bool = True,
                           seed: int | None = None) -> DeformedScatterers:
    """The deformed scatterers in the field of view at `pose`.

    `max_displacement_m` bounds |u| near the view: one number, or one per probe axis (lateral, elevation,
    beam), which keeps the expanded volume small where the field is (elevation under a linear probe).
    `displacement_at(points)` gives u at reference positions (NaN where there is no tissue to move them).
    Scatterers pushed inside the probe need no test of their own: the rigid body lies behind its face
    (probe z <= 0), and the view starts at the face, so the crop drops them.
    """
    lower, upper = field_of_view_box(scene)
    expansion = (np.broadcast_to(np.asarray(max_displacement_m, dtype=float), (3,)) + EXPANSION_MARGIN_M
                 if expand else np.zeros(3))
    reference = fetch_box(scene, pose, lower - expansion, upper + expansion, seed)
    displacement = displacement_at(reference.positions_m)
    moved, keep, has_tissue = _moved_into_view(reference.positions_m, np.ascontiguousarray(displacement, dtype=float),
                                               pose.position_m, np.ascontiguousarray(pose.rotation), lower, upper)
    deformed = ScattererSet(moved[keep], reference.amplitudes[keep], reference.labels[keep])
    return DeformedScatterers(deformed, len(reference), int(np.count_nonzero(~has_tissue)), expansion)


def warm_up() -> None:
    """Compile (or load) the kernel a deformed frame runs here, so that no frame pays for it."""
    point = np.zeros((1, 3))
    _moved_into_view(point, point, np.zeros(3), np.eye(3), -np.ones(3), np.ones(3))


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
