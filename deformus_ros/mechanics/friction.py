"""Stage C: what friction remembers from frame to frame -- where each contact node sticks to the probe.

Adhesion friction (Adams) is a 2-D stick-slip law with history, solved by return mapping: a contact node
sticks to a point of the probe (its anchor, fixed in the probe frame) while the tangential force holding it
there stays within tau0 A + alpha lambda (A its load area, lambda its normal force); beyond that it slips,
with exactly that force, along the holding force's direction, and its anchor moves to where it comes to rest.

The anchors of a frame are the deformed positions of its contact nodes, in the probe frame, handed to the
next frame of the sequence with the displacement of the frame's whole tile. In a first frame a node is
anchored where the probe, moved rigidly from its back-projected first-contact pose, carries the node's
undeformed position: straight-down indentation holds the skin under the face from spreading, a tilted press
carries it along. In a later frame a node without an anchor is anchored where the skin, displaced as the last
frame left it, meets the probe (`contact._contact_from_history`).
The history is forgotten when contact is lost or the probe jumps (any point of its face moves more than
`Friction.history_reset_m` between frames), since a single frame cannot stand for such a path.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..pose import Pose
from ..scene import Probe


@dataclass(frozen=True, eq=False)
class ContactHistory:
    pose: Pose  # the pose the anchors were left at
    points: np.ndarray  # (K,) finite-element points in contact, sorted
    anchors_probe_m: np.ndarray  # (K, 3) where each sticks, probe frame
    # The frame's whole tile: its points, sorted, and their displacement (phantom frame), from which the next
    # frame predicts where the skin around the contact is (dragged skin is not where it was undeformed).
    surface_points: np.ndarray
    surface_displacement_m: np.ndarray

    def displacement_for(self, points: np.ndarray) -> np.ndarray:
        """(B, 3) the last frame's displacement of finite-element points, zero where it had none."""
        return _values_at(self.surface_points, self.surface_displacement_m, points)[1]

    def anchors_for(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(has_anchor (B,) bool, anchors (B, 3) probe frame, zero where none) for finite-element points."""
        return _values_at(self.points, self.anchors_probe_m, points)


def _values_at(sorted_points: np.ndarray, values: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(known (B,) bool, rows of `values` (B, 3), zero where unknown) for the points, looked up among
    `sorted_points` (the finite-element points `values` belongs to, sorted)."""
    out = np.zeros((len(points), 3))
    if not len(sorted_points):
        return np.zeros(len(points), bool), out
    where = np.minimum(np.searchsorted(sorted_points, points), len(sorted_points) - 1)
    known = sorted_points[where] == points
    out[known] = values[where[known]]
    return known, out


def face_corners_probe_m(probe: Probe) -> np.ndarray:
    half_x, half_y = probe.face_length_m / 2, probe.face_width_m / 2
    return np.array([[sx * half_x, sy * half_y, 0.0] for sx in (-1, 1) for sy in (-1, 1)])


def pose_jump_m(probe: Probe, before: Pose, after: Pose) -> float:
    """The largest distance any point of the probe face moved between two poses (a rigid motion's largest
    displacement over a rectangle is at a corner)."""
    corners = face_corners_probe_m(probe)
    return float(np.linalg.norm(after.to_phantom(corners) - before.to_phantom(corners), axis=1).max())


def history_for(probe: Probe, history: ContactHistory | None, pose: Pose, reset_distance_m: float
                ) -> ContactHistory | None:
    """The history a frame at `pose` continues from: None when there is none or the probe jumped."""
    if history is None or pose_jump_m(probe, history.pose, pose) > reset_distance_m:
        return None
    return history


def history_after(pose: Pose, points: np.ndarray, reference_m: np.ndarray, displacement_m: np.ndarray,
                  in_contact: np.ndarray) -> ContactHistory | None:
    """What a frame leaves: its contact nodes where they are now (reference + displacement), in the probe
    frame, as anchors, and the displacement of all its tile's points."""
    deformed_m = reference_m + displacement_m
    if not in_contact.any():
        return None
    order = np.argsort(points[in_contact], kind="stable")
    everywhere = np.argsort(points, kind="stable")
    return ContactHistory(pose, points[in_contact][order], pose.to_probe(deformed_m[in_contact])[order],
                          points[everywhere], displacement_m[everywhere])
