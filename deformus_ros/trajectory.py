"""Stamped probe trajectories: read from YAML, CSV or MCAP; the paper's §3.2 demo sequence.

YAML: `poses: [{stamp_s, position_mm: [x, y, z], orientation_wxyz: [w, x, y, z]}, ...]` (optional
top-level `frame_id`, and `generator`: how it was made, ignored by readers). CSV: a header
`stamp_s,x_mm,y_mm,z_mm,qw,qx,qy,qz`, one pose a row. MCAP:
`geometry_msgs/PoseStamped` on `/probe/pose`. Poses are in the tracker frame unless their frame_id is the
phantom's; `acceptance.PoseAcceptance` applies the scene's tracker -> phantom transform. A pose that fails
validation is kept as an error, not dropped silently: the simulation reports it and goes on with the next.
"""
from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from .pose import Pose, pose_from_values, quaternion_from_rotation, tilted_pose_mm
from .scene import Scene

CSV_COLUMNS = ("stamp_s", "x_mm", "y_mm", "z_mm", "qw", "qx", "qy", "qz")


class TrajectoryError(ValueError):
    """The trajectory file itself is unreadable (as opposed to one bad pose in it)."""


@dataclass(frozen=True)
class StampedPose:
    stamp_ns: int
    frame_id: str
    position_m: tuple[float, float, float]
    orientation_wxyz: tuple[float, float, float, float]
    source: str  # file and row, for error messages

    def to_pose(self) -> Pose:
        return pose_from_values(self.position_m, self.orientation_wxyz, self.source)


def read_trajectory(path: str | Path) -> list[StampedPose]:
    path = Path(path)
    if not path.is_file():
        raise TrajectoryError(f"{path}: trajectory file not found")
    suffix = path.suffix.lower()
    if suffix == ".mcap":
        from .recording import read_poses  # the MCAP reader lives with the recorder (rclpy serialisation)
        return [StampedPose(p.stamp_ns, p.frame_id, tuple(p.values[:3]), tuple(p.values[3:]),
                            f"{path}: message {i}") for i, p in enumerate(read_poses(path))]
    if suffix == ".csv":
        return _read_csv(path)
    if suffix in (".yaml", ".yml"):
        return _read_yaml(path)
    raise TrajectoryError(f"{path}: unknown trajectory format {suffix!r}, expected .yaml, .csv or .mcap")


def _read_yaml(path: Path) -> list[StampedPose]:
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise TrajectoryError(f"{path}: not valid YAML: {e}") from None
    if not isinstance(data, dict) or not isinstance(data.get("poses"), list):
        raise TrajectoryError(f"{path}: expected a mapping with a list 'poses'")
    frame_id = str(data.get("frame_id", "tracker"))
    poses = []
    for i, item in enumerate(data["poses"]):
        where = f"{path}: poses.{i}"
        if not isinstance(item, dict):
            raise TrajectoryError(f"{where}: got {item!r}, expected a mapping")
        unknown = set(item) - {"stamp_s", "position_mm", "orientation_wxyz"}
        if unknown:
            raise TrajectoryError(f"{where}.{sorted(unknown)[0]}: unknown key; expected stamp_s, position_mm, "
                                  "orientation_wxyz")
        stamp = _number(item.get("stamp_s"), f"{where}.stamp_s")
        position = _numbers(item.get("position_mm"), 3, f"{where}.position_mm")
        orientation = _numbers(item.get("orientation_wxyz"), 4, f"{where}.orientation_wxyz")
        poses.append(StampedPose(_stamp_ns(stamp, f"{where}.stamp_s"), frame_id,
                                 tuple(v * 1e-3 for v in position), tuple(orientation), where))
    return poses


def _read_csv(path: Path) -> list[StampedPose]:
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows or tuple(c.strip() for c in rows[0]) != CSV_COLUMNS:
        raise TrajectoryError(f"{path}: line 1: got {rows[0] if rows else 'an empty file'}, expected the header "
                              f"{','.join(CSV_COLUMNS)}")
    poses = []
    for line, row in enumerate(rows[1:], start=2):
        if not any(c.strip() for c in row):
            continue
        where = f"{path}: line {line}"
        if len(row) != len(CSV_COLUMNS):
            raise TrajectoryError(f"{where}: got {len(row)} columns, expected {len(CSV_COLUMNS)}")
        values = []
        for column, cell in zip(CSV_COLUMNS, row):
            try:
                values.append(float(cell))
            except ValueError:
                raise TrajectoryError(f"{where}: {column}: got {cell!r}, expected a number") from None
        poses.append(StampedPose(_stamp_ns(values[0], f"{where}: stamp_s"), "tracker",
                                 tuple(v * 1e-3 for v in values[1:4]), tuple(values[4:]), where))
    return poses


def _number(value, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise TrajectoryError(f"{where}: got {value!r}, expected a number")
    return float(value)


def _numbers(value, n: int, where: str) -> list[float]:
    # Non-finite values are left for pose validation, which rejects that one pose and not the file.
    if not isinstance(value, (list, tuple)) or len(value) != n:
        raise TrajectoryError(f"{where}: got {value!r}, expected a list of {n} numbers")
    return [_number(v, where) for v in value]


def _stamp_ns(stamp_s: float, where: str) -> int:
    if not math.isfinite(stamp_s) or stamp_s < 0:
        raise TrajectoryError(f"{where}: got {stamp_s!r}, expected a finite time >= 0 s")
    return int(round(stamp_s * 1e9))


def write_yaml(path: str | Path, poses: list[StampedPose], generator: dict | None = None) -> None:
    """`generator`: how the trajectory was made (kind, seed, drawn parameters), kept as a top-level
    `generator` mapping that readers ignore."""
    items = [{"stamp_s": float(p.stamp_ns * 1e-9), "position_mm": [round(float(v) * 1e3, 9) for v in p.position_m],
              "orientation_wxyz": [float(v) for v in p.orientation_wxyz]} for p in poses]
    document = {"frame_id": poses[0].frame_id if poses else "tracker"}
    if generator is not None:
        document["generator"] = generator
    document["poses"] = items
    Path(path).write_text(yaml.safe_dump(document, sort_keys=False))


def paper_indentation_sequence(scene: Scene, frames: int = 5, step_mm: float = 1.0, tilt_deg: float = 30.0,
                               position_jitter: float = 0.03, orientation_jitter_deg: float = 2.0,
                               seed: int = 7, frame_period_s: float = 0.1,
                               vessel_offset_m: float = 4.5e-3) -> list[StampedPose]:
    """The paper's §3.2 motion: the probe tilted about its elevation axis, each frame advancing `step_mm`
    laterally and indenting `step_mm` further along its normal, with hand-like noise: each frame's motion
    scaled by 1 ± `position_jitter` and its orientation perturbed by up to ± `orientation_jitter_deg` about
    each axis (uniform, fixed seed). Frame 0 just touches (the undeformed reference); frame k is indented
    k steps, so five frames reach 4 mm. With friction carried from frame to frame the touching end drags the
    skin it holds 1 mm further each frame: the linear model's strain under it (averaged over 3 mm cubes) is
    0.37 at 3.1 mm, 0.52 at 3.9 mm and 0.64 at 5 mm, flagged beyond mechanics.linear_strain_limit, and on the
    default mesh elements under the touching end invert from 3.9 mm (reported; the frames are refused only
    where the averaged deformation folds the tissue over); `mechanics.model: neo_hookean` (frictionless)
    solves it at large strain. Returned in the phantom frame
    (frame_id 'phantom')."""
    from .backprojection import back_project
    rng = np.random.default_rng(seed)
    vessel = np.asarray(scene.inclusions[0].center_m) if scene.inclusions else np.array([0, 0, -0.012])
    # A probe tilted by +tilt first touches with its -x end. Starting `vessel_offset_m` on the +x side of the
    # vessel and advancing along +x keeps the vessel in the image (deep, beside the touching end) while the
    # touching end slides towards it. A negative tilt mirrors all of this.
    side = 1.0 if tilt_deg >= 0 else -1.0
    start = np.array([vessel[0] + side * vessel_offset_m, 0.0, 0.0])
    poses = []
    for k in range(frames):
        scale = 1 + rng.uniform(-position_jitter, position_jitter, size=2)
        angles = rng.uniform(-orientation_jitter_deg, orientation_jitter_deg, size=3)
        jittered = tilted_pose_mm([0, 0, 0], tilt_deg + angles[1], angles[0], angles[2])
        # Push the probe well into the tissue along its beam; back-projection gives its first-contact pose.
        advanced = start + np.array([side, 0.0, 0.0]) * step_mm * 1e-3 * k * scale[0]
        touching = back_project(scene.probe, scene.skin,
                                jittered.moved_to(advanced + jittered.beam_direction * 0.01)).reference_pose
        position = touching.position_m + touching.beam_direction * step_mm * 1e-3 * k * scale[1]
        poses.append(StampedPose(int(round(k * frame_period_s * 1e9)), "phantom", tuple(position),
                                 tuple(quaternion_from_rotation(jittered.rotation)), f"demo frame {k}"))
    return poses
