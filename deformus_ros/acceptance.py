"""Pose acceptance: which incoming stamped poses are simulated, and where they are in the phantom frame.

One rule for every entry point (the node, `deformus simulate`, `deformus demo`, re-simulated recordings):

1. `frame_id` must be the tracker frame or the phantom frame;
2. the stamp may not go backwards (equal stamps are allowed: a repeated pose);
3. position finite, quaternion finite and of unit norm (within 1e-3, then normalised);
4. only a pose in the tracker frame is mapped with the tracker -> phantom transform (a recording of the
   node holds poses as they arrived, so re-simulating it transforms each exactly once);
5. the pipeline's sanity checks (probe face within `max_distance_m` of the phantom).

A rejected pose raises `PoseRejected` whose `reason` is one of `REASONS` (the key it is counted under) and
whose message names the field and the value. A rejected pose does not advance the stamp order.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .pipeline import MAX_DISTANCE_FROM_PHANTOM_M, check_beam_into_tissue, check_pose_near_phantom
from .pose import Pose, PoseError, apply_transform, pose_from_values
from .scene import Scene, Transform

REASONS = ("frame_id", "stamp_backwards", "position", "orientation", "outside_phantom")


class PoseRejected(PoseError):
    """A pose refused before simulation; `reason` is one of REASONS."""

    def __init__(self, reason: str, text: str):
        super().__init__(text)
        self.reason = reason


def transform_from_values(values, field: str = "tracker_to_phantom") -> Transform:
    """[tx ty tz qw qx qy qz] (metres, unit quaternion) -> Transform, or PoseError naming `field`."""
    v = np.asarray(values, dtype=float).reshape(-1)
    if v.shape != (7,) or not np.all(np.isfinite(v)):
        raise PoseError(f"{field}: got {list(np.asarray(values).reshape(-1))}, expected 7 finite numbers "
                        "[tx ty tz qw qx qy qz] (metres, unit quaternion)")
    pose_from_values(v[:3], v[3:], field)  # the quaternion check, with its message
    return Transform(tuple(float(x) for x in v[:3]), tuple(float(x) for x in v[3:] / np.linalg.norm(v[3:])))


@dataclass
class PoseAcceptance:
    """The acceptance state of one pose stream: its frames, transform and the last accepted stamp."""
    scene: Scene
    tracker_frame: str = "tracker"
    phantom_frame: str = "phantom"
    transform: Transform | None = None  # None: the scene's tracker_to_phantom
    max_distance_m: float = MAX_DISTANCE_FROM_PHANTOM_M
    last_stamp_ns: int | None = None

    @property
    def tracker_to_phantom(self) -> Transform:
        return self.transform if self.transform is not None else self.scene.tracker_to_phantom

    def accept(self, stamp_ns: int, frame_id: str, position_m, orientation_wxyz, field: str = "pose") -> Pose:
        """The pose in the phantom frame, or PoseRejected. `field` prefixes messages (e.g. a file and row)."""
        if frame_id not in (self.tracker_frame, self.phantom_frame):
            raise PoseRejected("frame_id", f"{field}: header.frame_id: got {frame_id!r}, expected "
                                           f"{self.tracker_frame!r} or {self.phantom_frame!r}")
        if self.last_stamp_ns is not None and stamp_ns < self.last_stamp_ns:
            raise PoseRejected("stamp_backwards", f"{field}: header.stamp: got {stamp_ns * 1e-9:.9f} s, earlier "
                                                  f"than the previous pose's {self.last_stamp_ns * 1e-9:.9f} s")
        try:
            with np.errstate(all="ignore"):  # an overflowing norm (|q| ~ 1e308) is rejected all the same
                pose = pose_from_values(position_m, orientation_wxyz, field)
        except PoseError as e:
            kind = "position" if str(e).startswith(f"{field}.position") else "orientation"
            raise PoseRejected(kind, str(e)) from None
        if frame_id == self.tracker_frame and frame_id != self.phantom_frame:
            t = self.tracker_to_phantom
            pose = apply_transform(t.translation_m, t.rotation_wxyz, pose)
        try:
            check_pose_near_phantom(self.scene, pose, self.max_distance_m)
        except PoseError as e:
            raise PoseRejected("outside_phantom", f"{field}: {e} (max_distance_m)") from None
        try:
            check_beam_into_tissue(pose)
        except PoseError as e:
            raise PoseRejected("beam_away", f"{field}: {e}") from None
        self.last_stamp_ns = stamp_ns
        return pose
