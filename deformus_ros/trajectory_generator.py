"""Random probe trajectories for datasets: sweeps, presses, tilts and freehand scans that stay on the tissue.

`deformus trajectories --kind sweep|press|tilt|freehand --count N --seed S --out DIR [--config YAML]
[--set key=value]` writes N trajectory files (`trajectory.py`'s YAML). Every trajectory is drawn from its
own generator seeded by (seed, kind, index), so file i is the same whatever the count, and the same seed
always gives the same files.

The distributions (`TrajectoryDistribution`, mm / s / deg / Hz in the key names) are ranges `[min, max]`
drawn uniformly once per trajectory:

- `path_length_mm`, `speed_mm_s`: how far and how fast the probe-face centre travels (sweep, freehand);
  `speed_mm_s` is the pressing speed along the beam for `press`.
- `indentation_mm`: how deep the probe presses along its beam, from the pose where it first touches. A
  sweep or tilt holds one depth; a press goes from touching to a peak depth and back; freehand wanders
  inside the range.
- `tilt_deg` (about the probe's elevation axis, the paper's tilt), `roll_deg` (about the array axis),
  `yaw_deg` (the array's direction on the surface): held by sweep and press; `tilt` rocks from one
  drawn tilt to another at `angular_speed_deg_s`; freehand wanders inside the ranges.
- `frame_rate_Hz`: poses per second (the stamps' spacing).
- `tremor`: physiological hand tremor, a sum of sines in `frequency_Hz` with RMS `amplitude_mm` on the
  surface position and `amplitude_deg` on each angle, added to every pose.

"Stays on the tissue": the corners of the probe face stay over the phantom's top surface, `margin_mm` in
from its side edges, at every pose; parameters under which that cannot hold are refused with the reason.
Poses are written in the tracker frame (the scene's tracker -> phantom transform undone), so that
`deformus simulate` sees them where they were generated.
"""
from __future__ import annotations

import hashlib
import math
import sys
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np
import yaml

from .backprojection import back_project
from .pose import Pose, quaternion_from_rotation, rotation_from_quaternion, tilted_pose_mm
from .scene import Scene, SceneError, apply_override
from .trajectory import StampedPose, write_yaml

KINDS = ("sweep", "press", "tilt", "freehand")
MAX_ANGLE_DEG = 60.0  # beyond this the face meets the skin edge-on: not a scan
MAX_FRAMES = 100_000  # one trajectory
PLACEMENT_ATTEMPTS = 500


class GeneratorError(ValueError):
    """Generator parameters that are invalid or cannot keep the probe on the tissue; names key and value."""


@dataclass(frozen=True)
class Tremor:
    amplitude_mm: float = 0.05
    amplitude_deg: float = 0.2
    frequency_Hz: tuple[float, float] = (8.0, 12.0)


@dataclass(frozen=True)
class TrajectoryDistribution:
    path_length_mm: tuple[float, float] = (10.0, 30.0)
    speed_mm_s: tuple[float, float] = (5.0, 20.0)
    indentation_mm: tuple[float, float] = (0.5, 3.0)
    tilt_deg: tuple[float, float] = (-15.0, 15.0)
    roll_deg: tuple[float, float] = (-5.0, 5.0)
    yaw_deg: tuple[float, float] = (0.0, 360.0)
    angular_speed_deg_s: tuple[float, float] = (10.0, 30.0)
    frame_rate_Hz: tuple[float, float] = (10.0, 30.0)
    margin_mm: float = 1.0
    tremor: Tremor = Tremor()


def load_distribution(path: str | Path | None = None, overrides: list[str] | tuple[str, ...] = ()
                      ) -> TrajectoryDistribution:
    """Defaults, then the YAML file's keys, then `key=value` overrides (values parsed as YAML), validated."""
    source = str(path) if path is not None else "<defaults>"
    raw: dict = {}
    if path is not None:
        try:
            raw = yaml.safe_load(Path(path).read_text()) or {}
        except FileNotFoundError:
            raise GeneratorError(f"{path}: file not found") from None
        except yaml.YAMLError as e:
            raise GeneratorError(f"{path}: not valid YAML: {e}") from None
        if not isinstance(raw, dict):
            raise GeneratorError(f"{path}: got {raw!r}, expected a mapping of distribution keys")
    defaults = _as_dict(TrajectoryDistribution())
    merged = {**defaults, **raw, "tremor": {**defaults["tremor"], **(raw.get("tremor") or {})}}
    for item in overrides:
        try:
            apply_override(merged, item, "--set")
        except SceneError as e:
            raise GeneratorError(str(e)) from None
    return _distribution_from_dict(merged, source)


def _as_dict(distribution) -> dict:
    out = {}
    for f in fields(distribution):
        value = getattr(distribution, f.name)
        out[f.name] = _as_dict(value) if isinstance(value, Tremor) else list(value) if isinstance(value, tuple) \
            else value
    return out


def _distribution_from_dict(raw: dict, source: str) -> TrajectoryDistribution:
    known = {f.name for f in fields(TrajectoryDistribution)}
    _refuse_unknown(raw, known, "", source)
    tremor_raw = raw["tremor"]
    if not isinstance(tremor_raw, dict):
        raise GeneratorError(f"{source}: tremor: got {tremor_raw!r}, expected a mapping")
    _refuse_unknown(tremor_raw, {f.name for f in fields(Tremor)}, "tremor.", source)

    def span(key, value, low=-math.inf, high=math.inf, positive=False):
        ok = (isinstance(value, list) and len(value) == 2
              and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value))
        if not ok or value[0] > value[1]:
            raise GeneratorError(f"{source}: {key}: got {value!r}, expected [min, max] with min <= max")
        if value[0] < low or value[1] > high or (positive and value[0] <= 0):
            bound = f"inside ({low:g}, {high:g})" if positive and math.isfinite(high) else \
                "> 0" if positive else f"inside [{low:g}, {high:g}]"
            raise GeneratorError(f"{source}: {key}: got {value!r}, expected values {bound}")
        return (float(value[0]), float(value[1]))

    def number(key, value, low=0.0):
        if (isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value)
                or value < low):
            raise GeneratorError(f"{source}: {key}: got {value!r}, expected a finite number >= {low:g}")
        return float(value)

    angle = MAX_ANGLE_DEG
    tremor = Tremor(number("tremor.amplitude_mm", tremor_raw["amplitude_mm"]),
                    number("tremor.amplitude_deg", tremor_raw["amplitude_deg"]),
                    span("tremor.frequency_Hz", tremor_raw["frequency_Hz"], positive=True))
    return TrajectoryDistribution(
        path_length_mm=span("path_length_mm", raw["path_length_mm"], low=0.0),
        speed_mm_s=span("speed_mm_s", raw["speed_mm_s"], positive=True),
        indentation_mm=span("indentation_mm", raw["indentation_mm"], low=0.0),
        tilt_deg=span("tilt_deg", raw["tilt_deg"], -angle, angle),
        roll_deg=span("roll_deg", raw["roll_deg"], -angle, angle),
        yaw_deg=span("yaw_deg", raw["yaw_deg"]),
        angular_speed_deg_s=span("angular_speed_deg_s", raw["angular_speed_deg_s"], positive=True),
        frame_rate_Hz=span("frame_rate_Hz", raw["frame_rate_Hz"], positive=True),
        margin_mm=number("margin_mm", raw["margin_mm"]),
        tremor=tremor)


def _refuse_unknown(raw: dict, known: set[str], prefix: str, source: str) -> None:
    unknown = sorted(set(raw) - known)
    if unknown:
        raise GeneratorError(f"{source}: {prefix}{unknown[0]}: unknown key (value {raw[unknown[0]]!r}); known "
                             f"keys: {', '.join(sorted(known))}")


# --------------------------------------------------------------------------------------------- motion
@dataclass(frozen=True)
class Motion:
    """A trajectory before it is put on the tissue: per sample, the time, the face centre's target on the
    surface, the angles and the indentation along the beam."""
    time_s: np.ndarray
    xy_m: np.ndarray  # (n, 2)
    yaw_deg: np.ndarray
    tilt_deg: np.ndarray
    roll_deg: np.ndarray
    indentation_m: np.ndarray


def check_feasible(scene: Scene, kind: str, d: TrajectoryDistribution) -> None:
    """Refuse parameters under which no trajectory of `kind` can keep the probe face over the tissue."""
    if kind not in KINDS:
        raise GeneratorError(f"--kind: got {kind!r}, expected one of {', '.join(KINDS)}")
    probe, box = scene.probe, scene.box
    margin = d.margin_mm * 1e-3
    usable = min(box.size_x_m, box.size_y_m) - 2 * margin
    if probe.face_length_m > usable:
        raise GeneratorError(f"margin_mm: got {d.margin_mm:g}; the {probe.face_length_m * 1e3:g} mm probe face "
                             f"does not fit on the {box.size_x_m * 1e3:g} x {box.size_y_m * 1e3:g} mm surface "
                             "with that margin on both sides")
    if d.indentation_mm[1] * 1e-3 >= box.depth_m / 2:
        raise GeneratorError(f"indentation_mm: got {list(d.indentation_mm)}; expected less than half the "
                             f"phantom's depth ({box.depth_m * 1e3 / 2:g} mm)")
    if kind == "sweep":
        # A straight sweep along the elevation axis is longest with the array along one side of the box.
        longest = max(box.size_x_m, box.size_y_m) - 2 * margin - probe.face_width_m - _tilt_reach(scene, d)
        if d.path_length_mm[1] * 1e-3 > longest:
            raise GeneratorError(f"path_length_mm: got {list(d.path_length_mm)}; a straight sweep of the "
                                 f"{probe.face_length_m * 1e3:g} x {probe.face_width_m * 1e3:g} mm face fits at "
                                 f"most {max(longest, 0) * 1e3:.1f} mm on the {box.size_x_m * 1e3:g} x "
                                 f"{box.size_y_m * 1e3:g} mm surface (margin {d.margin_mm:g} mm)")


def _tilt_reach(scene: Scene, d: TrajectoryDistribution) -> float:
    """How far a tilted or rolled face can reach sideways beyond its untilted footprint (both ends)."""
    worst = math.radians(max(abs(v) for v in (*d.tilt_deg, *d.roll_deg)))
    return 2 * scene.probe.fillet_radius_m * math.sin(worst)


def draw_motion(kind: str, d: TrajectoryDistribution, rng: np.random.Generator, start_xy_m: np.ndarray) -> Motion:
    """One trajectory's motion starting at `start_xy_m` (the caller places it and checks the footprint)."""
    def uniform(span):
        return float(rng.uniform(span[0], span[1]))

    rate = uniform(d.frame_rate_Hz)
    yaw, tilt, roll = uniform(d.yaw_deg), uniform(d.tilt_deg), uniform(d.roll_deg)
    if kind == "sweep":
        length, depth = uniform(d.path_length_mm) * 1e-3, uniform(d.indentation_mm) * 1e-3
        t = _times(length * 1e3 / uniform(d.speed_mm_s), rate)
        # Along the probe's elevation axis (a freehand 3-D sweep): tilted_pose_mm's yaw turns it with the array.
        along = _elevation_direction(yaw)
        xy = start_xy_m + np.outer(t / max(t[-1], 1e-12) * length, along)
        return Motion(t, xy, _const(t, yaw), _const(t, tilt), _const(t, roll), _const(t, depth))
    if kind == "press":
        peak = uniform(d.indentation_mm) * 1e-3
        t = _times(2 * peak * 1e3 / uniform(d.speed_mm_s), rate)
        depth = peak * (1 - np.abs(2 * t / max(t[-1], 1e-12) - 1))
        return Motion(t, np.tile(start_xy_m, (len(t), 1)), _const(t, yaw), _const(t, tilt), _const(t, roll), depth)
    if kind == "tilt":
        first, last = uniform(d.tilt_deg), uniform(d.tilt_deg)
        t = _times(abs(last - first) / uniform(d.angular_speed_deg_s), rate)
        tilts = first + (last - first) * t / max(t[-1], 1e-12)
        return Motion(t, np.tile(start_xy_m, (len(t), 1)), _const(t, yaw), tilts, _const(t, roll),
                      _const(t, uniform(d.indentation_mm) * 1e-3))
    # freehand: a smooth wandering path whose heading turns slowly; the probe sweeps along its elevation axis
    length = uniform(d.path_length_mm) * 1e-3
    t = _times(length * 1e3 / uniform(d.speed_mm_s), rate)
    s = t / max(t[-1], 1e-12)  # path fraction, 0..1
    heading = math.radians(yaw) + _wander(rng, s, 1.0)  # up to about a radian of turning
    step = np.diff(s, prepend=0.0) * length
    # (-sin, -cos) of the yaw is the elevation axis on the surface (as `_elevation_direction`)
    xy = start_xy_m + np.cumsum(step[:, None] * np.stack([-np.sin(heading), -np.cos(heading)], axis=1), axis=0)
    yaws = np.degrees(heading)

    def inside(span):
        mid, half = (span[0] + span[1]) / 2, (span[1] - span[0]) / 2
        return mid + half * np.clip(_wander(rng, s, 1.0), -1.0, 1.0)

    return Motion(t, xy, yaws, inside(d.tilt_deg), inside(d.roll_deg), inside(d.indentation_mm) * 1e-3)


def _times(duration_s: float, rate_hz: float) -> np.ndarray:
    n = int(math.floor(duration_s * rate_hz + 1e-9)) + 1
    if n > MAX_FRAMES:
        raise GeneratorError(f"a trajectory of {duration_s:.4g} s at {rate_hz:.4g} Hz has {n} frames; expected at "
                             f"most {MAX_FRAMES} (shorter paths, faster motion or a lower frame_rate_Hz)")
    return np.arange(max(n, 2)) / rate_hz


def _const(t: np.ndarray, value: float) -> np.ndarray:
    return np.full(len(t), value)


def _elevation_direction(yaw_deg: float) -> np.ndarray:
    return tilted_pose_mm([0, 0, 0], yaw_deg=yaw_deg).rotation[:2, 1]


def _wander(rng: np.random.Generator, s: np.ndarray, amplitude: float) -> np.ndarray:
    """A smooth random function of the path fraction s in [0, 1]: three slow sines, peak about `amplitude`."""
    cycles = rng.uniform(0.3, 1.5, size=3)
    phases = rng.uniform(0, 2 * math.pi, size=3)
    weights = rng.uniform(-1, 1, size=3)
    weights *= amplitude / max(np.abs(weights).sum(), 1e-12)
    return (weights[:, None] * np.sin(2 * math.pi * cycles[:, None] * s + phases[:, None])).sum(axis=0)


def _tremor(rng: np.random.Generator, t: np.ndarray, tremor: Tremor, channels: int) -> np.ndarray:
    """(channels, n) zero-mean sums of three sines in the tremor band, each with unit RMS."""
    f = rng.uniform(*tremor.frequency_Hz, size=(channels, 3))
    phase = rng.uniform(0, 2 * math.pi, size=(channels, 3))
    signal = np.sin(2 * math.pi * f[:, :, None] * t[None, None, :] + phase[:, :, None]).sum(axis=1)
    return signal * math.sqrt(2 / 3)  # three unit sines at distinct frequencies: RMS sqrt(3/2)


# --------------------------------------------------------------------------------------------- on the tissue
def motion_rotations(motion: Motion) -> np.ndarray:
    """(n, 3, 3) probe orientations of the samples, as `tilted_pose_mm` composes them."""
    return np.stack([tilted_pose_mm([0, 0, 0], tilt, roll, yaw).rotation
                     for yaw, tilt, roll in zip(motion.yaw_deg, motion.tilt_deg, motion.roll_deg)])


def motion_poses(scene: Scene, motion: Motion, rotations: np.ndarray) -> list[Pose]:
    """Phantom-frame poses: for each sample the orientation, the pose where the face first touches the
    surface with its centre above the target, then pressed `indentation_m` along the beam."""
    poses = []
    for i, rotation in enumerate(rotations):
        target = np.array([motion.xy_m[i, 0], motion.xy_m[i, 1], 0.0])
        # Pushed well into the tissue along the beam, then moved back by stage B to first contact.
        pushed = Pose(target + rotation[:, 2] * 0.01, rotation)
        touching = back_project(scene.probe, scene.skin, pushed).reference_pose
        poses.append(Pose(touching.position_m + rotation[:, 2] * motion.indentation_m[i], rotation))
    return poses


def face_on_tissue(scene: Scene, positions_m: np.ndarray, rotations: np.ndarray, margin_m: float) -> bool:
    """Every corner of the probe face (positions (n, 3), rotations (n, 3, 3)) over the top surface,
    `margin_m` in from its side edges."""
    probe, box = scene.probe, scene.box
    hx, hy = probe.face_length_m / 2, probe.face_width_m / 2
    corners = np.array([[hx, hy, 0], [hx, -hy, 0], [-hx, hy, 0], [-hx, -hy, 0]])
    xy = (positions_m[:, None, :] + np.einsum("nij,cj->nci", rotations, corners))[..., :2]
    limit = np.array([box.size_x_m / 2 - margin_m, box.size_y_m / 2 - margin_m])
    return bool(np.all(np.abs(xy) <= limit))


def generate_trajectory(scene: Scene, kind: str, d: TrajectoryDistribution, seed: int, index: int
                        ) -> tuple[list[StampedPose], dict]:
    """Trajectory `index` of (kind, seed): its poses (tracker frame) and what was drawn for it."""
    rng = np.random.default_rng([seed, KINDS.index(kind), index])
    margin = d.margin_mm * 1e-3
    half = np.array([scene.box.size_x_m / 2, scene.box.size_y_m / 2]) - margin
    for attempt in range(PLACEMENT_ATTEMPTS):
        start = rng.uniform(-half, half)
        motion = draw_motion(kind, d, rng, start)
        shake = _tremor(rng, motion.time_s, d.tremor, 5)
        motion = replace(motion, xy_m=motion.xy_m + shake[:2].T * d.tremor.amplitude_mm * 1e-3,
                         yaw_deg=motion.yaw_deg + shake[2] * d.tremor.amplitude_deg,
                         tilt_deg=motion.tilt_deg + shake[3] * d.tremor.amplitude_deg,
                         roll_deg=motion.roll_deg + shake[4] * d.tremor.amplitude_deg)
        rotations = motion_rotations(motion)
        targets = np.column_stack([motion.xy_m, np.zeros(len(motion.xy_m))])
        # The face over its surface targets first (cheap), then where stage B actually puts it.
        if not face_on_tissue(scene, targets, rotations, margin):
            continue
        poses = motion_poses(scene, motion, rotations)
        if face_on_tissue(scene, np.array([p.position_m for p in poses]), rotations, margin):
            break
    else:
        raise GeneratorError(f"trajectory {index} ({kind}, seed {seed}): no placement out of {PLACEMENT_ATTEMPTS} "
                             f"keeps the probe face on the tissue (margin_mm {d.margin_mm:g}); expected shorter "
                             "path_length_mm or smaller tilt_deg/roll_deg")
    stamped = [_stamped(scene, pose, t, f"{kind} {index} pose {i}") for i, (pose, t) in
               enumerate(zip(poses, motion.time_s))]
    drawn = {"kind": kind, "seed": seed, "index": index, "placement_attempts": attempt + 1,
             "frames": len(poses), "frame_rate_Hz": float(1 / (motion.time_s[1] - motion.time_s[0])),
             "duration_s": float(motion.time_s[-1]),
             "indentation_mm": [float(motion.indentation_m.min() * 1e3), float(motion.indentation_m.max() * 1e3)],
             "tilt_deg": [float(motion.tilt_deg.min()), float(motion.tilt_deg.max())],
             "surface_travel_mm": float(np.linalg.norm(np.diff(motion.xy_m, axis=0), axis=1).sum() * 1e3)}
    return stamped, drawn


def _stamped(scene: Scene, pose: Pose, time_s: float, source: str) -> StampedPose:
    """A phantom-frame pose as the tracker reports it: the scene's tracker -> phantom transform undone."""
    transform = scene.tracker_to_phantom
    r = rotation_from_quaternion(transform.rotation_wxyz)
    position = r.T @ (pose.position_m - np.asarray(transform.translation_m))
    orientation = quaternion_from_rotation(r.T @ pose.rotation)
    return StampedPose(int(round(time_s * 1e9)), "tracker", tuple(float(v) for v in position),
                       tuple(float(v) for v in orientation), source)


def write_trajectories(scene: Scene, kind: str, count: int, seed: int, out_dir: str | Path,
                       distribution: TrajectoryDistribution) -> list[Path]:
    """`count` files `<kind>_<index>.yaml` in `out_dir`; each records what was drawn for it."""
    if isinstance(count, bool) or not isinstance(count, int) or count < 1:
        raise GeneratorError(f"--count: got {count!r}, expected an integer >= 1")
    check_feasible(scene, kind, distribution)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    config = hashlib.sha256(yaml.safe_dump(_as_dict(distribution)).encode()).hexdigest()[:16]
    paths = []
    for index in range(count):
        poses, drawn = generate_trajectory(scene, kind, distribution, seed, index)
        path = out / f"{kind}_{index:05d}.yaml"
        write_yaml(path, poses, generator={**drawn, "distribution_hash": config, "scene": scene.content_hash})
        paths.append(path)
    return paths


def cmd_trajectories(args) -> int:
    from .paths import default_scene_path
    from .scene import load_scene
    scene = load_scene(args.scene or default_scene_path(), args.overrides)
    try:
        distribution = load_distribution(args.config, args.distribution_overrides)
        paths = write_trajectories(scene, args.kind, args.count, args.seed, args.out, distribution)
    except GeneratorError as e:
        print(f"deformus trajectories: {e}", file=sys.stderr)
        return 2
    frames = sum(len(yaml.safe_load(p.read_text())["poses"]) for p in paths)
    print(f"wrote {len(paths)} {args.kind} trajectories ({frames} poses) to {args.out}/ (seed {args.seed})")
    return 0


def add_trajectories_parser(sub, scene_arguments) -> None:
    p = sub.add_parser("trajectories", help="generate random trajectories (sweep, press, tilt, freehand) as YAML")
    scene_arguments(p)
    p.add_argument("--kind", choices=KINDS, required=True)
    p.add_argument("--count", type=int, required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument("--config", type=Path, default=None, help="distribution YAML (keys as in README)")
    p.add_argument("--param", dest="distribution_overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a distribution value, e.g. --param speed_mm_s=[5,10] (repeatable)")
    p.set_defaults(run=cmd_trajectories)
