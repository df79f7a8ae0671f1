"""Probe poses: validation and rigid-transform helpers shared by the CLI, the node and stage B.

A pose is the probe frame (x lateral, y elevation, z along the beam into the tissue) expressed in the phantom
frame (z up, tissue at z <= 0). The untilted probe touching the surface centre is position (0, 0, 0),
quaternion (w, x, y, z) = (0, 1, 0, 0): a half turn about x, so the beam points down.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

QUATERNION_NORM_TOLERANCE = 1e-3


class PoseError(ValueError):
    """A pose that cannot be simulated; the message names the field and the value."""


@dataclass(frozen=True)
class Pose:
    position_m: np.ndarray  # (3,) probe-face centre in the phantom frame
    rotation: np.ndarray  # (3, 3) columns = probe axes in the phantom frame

    @property
    def beam_direction(self) -> np.ndarray:
        return self.rotation[:, 2]

    def to_probe(self, points_m: np.ndarray) -> np.ndarray:
        """Phantom-frame points (N x 3) -> probe frame."""
        return (np.asarray(points_m) - self.position_m) @ self.rotation

    def to_phantom(self, points_probe_m: np.ndarray) -> np.ndarray:
        return np.asarray(points_probe_m) @ self.rotation.T + self.position_m

    def moved_to(self, position_m: np.ndarray) -> "Pose":
        return Pose(np.asarray(position_m, dtype=float), self.rotation)

    def same_as(self, other: "Pose | None") -> bool:
        return (other is not None and np.array_equal(self.position_m, other.position_m)
                and np.array_equal(self.rotation, other.rotation))


def unit_quaternion(wxyz, field: str = "orientation") -> np.ndarray:
    """Check a (w, x, y, z) quaternion: finite, norm within 1e-3 of 1 (then normalised), else PoseError."""
    q = np.asarray(wxyz, dtype=float).reshape(-1)
    if q.shape != (4,):
        raise PoseError(f"{field}: got {list(q)}, expected 4 numbers (w, x, y, z)")
    if not np.all(np.isfinite(q)):
        raise PoseError(f"{field}: got {q.tolist()}, expected finite numbers (NaN/Inf in the quaternion)")
    with np.errstate(over="ignore"):  # a component near the float maximum overflows to inf: rejected below
        norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
        raise PoseError(f"{field}: got {q.tolist()} with norm {norm:.6g}, expected a unit quaternion "
                        f"(|norm - 1| <= {QUATERNION_NORM_TOLERANCE:g})")
    return q / norm


def rotation_from_quaternion(wxyz) -> np.ndarray:
    w, x, y, z = wxyz
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def quaternion_from_rotation(rotation: np.ndarray) -> np.ndarray:
    """(w, x, y, z) with w >= 0, from a proper rotation matrix (Shepperd's method, stable for all angles)."""
    m = np.asarray(rotation, dtype=float)
    trace = np.trace(m)
    diag = np.diag(m)
    k = int(np.argmax([trace, *diag]))
    if k == 0:
        s = 2 * math.sqrt(1 + trace)
        q = [s / 4, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    else:
        i = k - 1
        j, l = (i + 1) % 3, (i + 2) % 3
        s = 2 * math.sqrt(1 + m[i, i] - m[j, j] - m[l, l])
        q = [0.0] * 4
        q[0] = (m[l, j] - m[j, l]) / s
        q[1 + i] = s / 4
        q[1 + j] = (m[j, i] + m[i, j]) / s
        q[1 + l] = (m[l, i] + m[i, l]) / s
    q = np.array(q)
    return q if q[0] >= 0 else -q


def pose_from_values(position_m, wxyz, field: str = "pose") -> Pose:
    p = np.asarray(position_m, dtype=float).reshape(-1)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise PoseError(f"{field}.position: got {np.asarray(position_m).tolist()}, expected 3 finite numbers")
    return Pose(p, rotation_from_quaternion(unit_quaternion(wxyz, f"{field}.orientation")))


def parse_pose_mm(text: str) -> Pose:
    """'x y z qw qx qy qz' with the position in mm (the CLI's --pose) -> Pose in metres."""
    parts = text.replace(",", " ").split()
    try:
        values = [float(v) for v in parts]
    except ValueError:
        raise PoseError(f"--pose: got {text!r}, expected 7 numbers 'x y z qw qx qy qz' (mm, quaternion)") from None
    if len(values) != 7:
        raise PoseError(f"--pose: got {len(values)} numbers in {text!r}, expected 7: 'x y z qw qx qy qz'")
    return pose_from_values(np.array(values[:3]) * 1e-3, values[3:], "--pose")


def tilted_pose_mm(position_mm, tilt_about_elevation_deg: float = 0.0, roll_about_lateral_deg: float = 0.0,
                   yaw_deg: float = 0.0) -> Pose:
    """A pose from the untilted downward probe, rotated about its own axes: first yaw (about the beam),
    then a tilt about the elevation axis y (the paper's 30 deg), then a roll about the lateral axis x."""
    down = rotation_from_quaternion((0.0, 1.0, 0.0, 0.0))
    rotation = down @ _axis_rotation(2, yaw_deg) @ _axis_rotation(1, tilt_about_elevation_deg) \
        @ _axis_rotation(0, roll_about_lateral_deg)
    return Pose(np.asarray(position_mm, dtype=float) * 1e-3, rotation)


def _axis_rotation(axis: int, degrees: float) -> np.ndarray:
    c, s = math.cos(math.radians(degrees)), math.sin(math.radians(degrees))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    r = np.eye(3)
    r[i, i], r[i, j], r[j, i], r[j, j] = c, -s, s, c
    return r


def apply_transform(translation_m, rotation_wxyz, pose: Pose) -> Pose:
    """Express a pose given in the tracker frame in the phantom frame."""
    r = rotation_from_quaternion(rotation_wxyz)
    return Pose(r @ pose.position_m + np.asarray(translation_m), r @ pose.rotation)
