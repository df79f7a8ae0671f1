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

import numpy as np

from .pose import Pose
from .scatterers import ScattererSet, fetch_box, field_of_view_box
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
    moved = reference.positions_m + displacement_at(reference.positions_m)
    has_tissue = np.all(np.isfinite(moved), axis=1)
    moved_safe = np.where(has_tissue[:, None], moved, 0.0)
    probe_frame = pose.to_probe(moved_safe)
    keep = has_tissue & np.all((probe_frame >= lower) & (probe_frame <= upper), axis=1)
    deformed = ScattererSet(moved_safe[keep], reference.amplitudes[keep], reference.labels[keep])
    return DeformedScatterers(deformed, len(reference), int(np.count_nonzero(~has_tissue)), expansion)
