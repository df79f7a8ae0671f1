"""Offline sequences: every pose of a trajectory, in order, recorded as rosbag2-compatible MCAP.

Poses pass the node's own acceptance rule (`acceptance.PoseAcceptance`: frame ids, stamp order, the
tracker transform for tracker-frame poses only, the pipeline's sanity checks), so `deformus simulate`, `demo`
and the live node accept and refuse the same poses. The recording has the node's topics and metadata
(`deformus`, `image_geometry`, `image.*` in diagnostics), with mode `offline`.
"""
from __future__ import annotations

import contextlib
import signal
import sys
import threading
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from .acceptance import PoseAcceptance, PoseRejected
from .pipeline import Frame, Simulator
from .pose import PoseError
from .scene import Scene
from .scheduling import refusal_reason
from .trajectory import StampedPose

POSE_TOPIC, IMAGE_TOPIC, DIAGNOSTICS_TOPIC = "/probe/pose", "/us/bmode", "/diagnostics"
WRENCH_TOPIC, MARKER_TOPIC = "/probe/wrench", "/us/markers"
TRACKER_FRAME, PHANTOM_FRAME, IMAGE_FRAME = "tracker", "phantom", "us_probe"


@dataclass
class SequenceResult:
    frames: list[Frame] = field(default_factory=list)
    stamps_ns: list[int] = field(default_factory=list)
    indices: list[int] = field(default_factory=list)  # trajectory index of each frame
    rejected: list[str] = field(default_factory=list)  # "source: reason message", in order
    reasons: Counter = field(default_factory=Counter)  # reason -> count (acceptance reasons, `simulator.*`)
    warm_up_seconds: dict[str, float] = field(default_factory=dict)
    interrupted: bool = False  # Ctrl-C: the frames so far are kept and the recording is closed valid

    def summary(self, total: int) -> str:
        reasons = ", ".join(f"{r} {n}" for r, n in sorted(self.reasons.items()))
        return (f"{len(self.frames)} of {total} poses simulated, {len(self.rejected)} rejected"
                + (f" ({reasons})" if reasons else "") + (" - interrupted" if self.interrupted else ""))


def simulate_sequence(scene: Scene, poses: list[StampedPose], out_mcap: str | Path | None, *,
                      preset: str | None = None, png_dir: str | Path | None = None, gif: str | Path | None = None,
                      progress: bool = False, simulator: Simulator | None = None) -> SequenceResult:
    """Simulate each pose; a pose that is refused is reported and skipped, the rest go on.

    The MCAP holds every input pose, every image, wrench and marker set (stamp = its pose's stamp) and a
    diagnostics message per pose; it is closed (valid) even when the loop is interrupted (Ctrl-C sets
    `interrupted` and returns what was simulated).
    """
    from .outputs import save_gif
    simulator = simulator or Simulator(scene, preset)
    result = SequenceResult(warm_up_seconds=simulator.prepare())
    acceptance = PoseAcceptance(scene, TRACKER_FRAME, PHANTOM_FRAME)
    recorder = None if out_mcap is None else _SequenceRecorder(scene, simulator.preset, acceptance, Path(out_mcap))
    if png_dir is not None:
        Path(png_dir).mkdir(parents=True, exist_ok=True)
    try:
        with _stop_request() as stop:
            result.interrupted = _simulate_poses(poses, acceptance, simulator, recorder, result, png_dir,
                                                 progress, stop)
    except KeyboardInterrupt:  # a second Ctrl-C, or one outside the loop
        result.interrupted = True
    finally:
        if progress:
            print(file=sys.stderr)
        if recorder is not None:
            recorder.close()
    if gif is not None and result.frames:
        save_gif(gif, result.frames)
    return result


@contextlib.contextmanager
def _stop_request():
    """A first Ctrl-C (SIGINT) asks to stop after the frame in flight - raised inside a numba kernel or the
    FEM solver it could surface as another error - and a second one interrupts at once."""
    stop = threading.Event()
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return

    def on_sigint(signum, frame):
        if stop.is_set():
            raise KeyboardInterrupt
        stop.set()

    previous = signal.signal(signal.SIGINT, on_sigint)
    try:
        yield stop
    finally:
        signal.signal(signal.SIGINT, previous)


def _simulate_poses(poses, acceptance, simulator, recorder, result, png_dir, progress, stop) -> bool:
    """The loop of `simulate_sequence`; True when it stopped early on request."""
    from .outputs import frame_title, save_png
    for index, stamped in enumerate(poses):
        if stop.is_set():
            return True
        if recorder is not None:
            recorder.write_pose(stamped)
        try:
            pose = acceptance.accept(stamped.stamp_ns, stamped.frame_id, stamped.position_m,
                                     stamped.orientation_wxyz, stamped.source)
            frame = simulator.simulate(pose)
        except PoseError as e:
            refused = not isinstance(e, PoseRejected)  # by the simulator, not by the acceptance rule
            reason = refusal_reason(str(e)) if refused else e.reason
            result.reasons[reason] += 1
            result.rejected.append(f"{stamped.source}: {e}" if refused else str(e))
            if recorder is not None:
                recorder.write_rejection(stamped, f"{reason}: {e}", result.reasons)
            continue
        result.frames.append(frame)
        result.stamps_ns.append(stamped.stamp_ns)
        result.indices.append(index)
        if recorder is not None:
            recorder.write_frame(stamped, frame, result.reasons)
        if png_dir is not None:
            save_png(Path(png_dir) / f"frame_{index:04d}.png", frame, frame_title(index, frame))
        if progress:
            _progress(index + 1, len(poses), frame)
    return False


def _progress(done: int, total: int, frame: Frame) -> None:
    width = 30
    filled = int(width * done / max(total, 1))
    print(f"\r[{'#' * filled}{'.' * (width - filled)}] {done}/{total} frames, last {frame.total_seconds:.2f} s",
          end="", file=sys.stderr, flush=True)


class _SequenceRecorder:
    """Poses in; images, wrench, markers and diagnostics out; on the node's topics, with its metadata."""

    def __init__(self, scene: Scene, preset: str, acceptance: PoseAcceptance, path: Path):
        from .recording import McapRecorder, recording_metadata
        self._scene, self._preset = scene, preset
        self._recorder = McapRecorder(path, recording_metadata(
            scene, preset, "offline", acceptance.tracker_to_phantom, TRACKER_FRAME, PHANTOM_FRAME, IMAGE_FRAME))
        self._geometry: dict | None = None

    def write_pose(self, stamped: StampedPose) -> None:
        from .recording import pose_message
        self._recorder.write(POSE_TOPIC, pose_message(stamped.stamp_ns, stamped.frame_id, stamped.position_m,
                                                      stamped.orientation_wxyz), stamped.stamp_ns)

    def write_frame(self, stamped: StampedPose, frame: Frame, reasons: Counter) -> None:
        from .markers import frame_markers
        from .recording import image_geometry, image_message, stamp_message, wrench_message
        geometry = image_geometry(frame)
        if geometry != self._geometry:
            self._geometry = geometry
            self._recorder.add_metadata("image_geometry", {**geometry, "frame_id": IMAGE_FRAME})
        stamp = stamped.stamp_ns
        self._recorder.write(IMAGE_TOPIC, image_message(frame, stamp, IMAGE_FRAME), stamp)
        self._recorder.write(WRENCH_TOPIC, wrench_message(frame, stamp, IMAGE_FRAME), stamp)
        markers = frame_markers(self._scene, frame, stamp_message(stamp), PHANTOM_FRAME)
        self._recorder.write(MARKER_TOPIC, markers, stamp)
        self._write_diagnostics(stamp, frame, reasons, "")

    def write_rejection(self, stamped: StampedPose, problem: str, reasons: Counter) -> None:
        self._write_diagnostics(stamped.stamp_ns, None, reasons, problem)

    def _write_diagnostics(self, stamp: int, frame, reasons: Counter, problem: str) -> None:
        from .recording import diagnostics_message, geometry_values
        values = {"mode": "offline", "preset": self._preset,
                  "scene": f"{self._scene.name} ({self._scene.content_hash})",
                  **{f"rejected.{r}": str(n) for r, n in sorted(reasons.items())}}
        if self._geometry is not None:
            values.update(geometry_values(self._geometry))
        self._recorder.write(DIAGNOSTICS_TOPIC, diagnostics_message(
            stamp, frame, rejected=sum(reasons.values()), error=problem, values=values), stamp)

    def close(self) -> None:
        self._recorder.close()

