"""Offline sequences: every pose of a trajectory, in order, recorded as rosbag2-compatible MCAP."""
from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path

from . import __version__
from .pipeline import Frame, Simulator
from .pose import PoseError
from .scene import Scene
from .trajectory import StampedPose, to_phantom

POSE_TOPIC, IMAGE_TOPIC, DIAGNOSTICS_TOPIC = "/probe/pose", "/us/bmode", "/diagnostics"


@dataclass
class SequenceResult:
    frames: list[Frame] = field(default_factory=list)
    stamps_ns: list[int] = field(default_factory=list)
    rejected: list[str] = field(default_factory=list)
    warm_up_seconds: dict[str, float] = field(default_factory=dict)


def simulate_sequence(scene: Scene, poses: list[StampedPose], out_mcap: str | Path | None, *,
                      preset: str | None = None, png_dir: str | Path | None = None, gif: str | Path | None = None,
                      progress: bool = False, simulator: Simulator | None = None) -> SequenceResult:
    """Simulate each pose; a pose that cannot be simulated is reported and skipped, the rest go on.

    The MCAP holds every input pose, every image (stamp = its pose's stamp) and a diagnostics message per
    frame; it is closed (valid) even when the loop is interrupted.
    """
    from .outputs import frame_title, save_gif, save_png
    simulator = simulator or Simulator(scene, preset)
    result = SequenceResult(warm_up_seconds=simulator.prepare())
    recorder = _open_recorder(scene, simulator.preset, out_mcap)
    if png_dir is not None:
        Path(png_dir).mkdir(parents=True, exist_ok=True)
    try:
        for index, stamped in enumerate(poses):
            if recorder is not None:
                recorder.write_pose(stamped)
            try:
                frame = simulator.simulate(to_phantom(scene, stamped.to_pose()))
            except PoseError as e:
                result.rejected.append(f"{stamped.source}: {e}")
                if recorder is not None:
                    recorder.write_rejection(stamped, str(e), len(result.rejected))
                continue
            result.frames.append(frame)
            result.stamps_ns.append(stamped.stamp_ns)
            if recorder is not None:
                recorder.write_frame(stamped, frame, len(result.rejected))
            if png_dir is not None:
                save_png(Path(png_dir) / f"frame_{index:04d}.png", frame, frame_title(index, frame))
            if progress:
                _progress(index + 1, len(poses), frame)
    finally:
        if progress:
            print(file=sys.stderr)
        if recorder is not None:
            recorder.close()
    if gif is not None and result.frames:
        save_gif(gif, result.frames)
    return result


def _progress(done: int, total: int, frame: Frame) -> None:
    width = 30
    filled = int(width * done / max(total, 1))
    print(f"\r[{'#' * filled}{'.' * (width - filled)}] {done}/{total} frames, last {frame.total_seconds:.2f} s",
          end="", file=sys.stderr, flush=True)


class _SequenceRecorder:
    """Poses in, images and diagnostics out, on the same topics the live node uses."""

    def __init__(self, scene: Scene, preset: str, path: Path):
        from .recording import McapRecorder
        self._recorder = McapRecorder(path, metadata={
            "scene": {"name": scene.name, "source": scene.source, "content_hash": scene.content_hash,
                      "seed": str(scene.seed), "resolved": scene.resolved},
            "software": {"package": "deformus_ros", "version": __version__, "preset": preset},
        })

    def write_pose(self, stamped: StampedPose) -> None:
        from .recording import pose_message
        self._recorder.write(POSE_TOPIC, pose_message(stamped.stamp_ns, stamped.frame_id, stamped.position_m,
                                                      stamped.orientation_wxyz), stamped.stamp_ns)

    def write_frame(self, stamped: StampedPose, frame: Frame, rejected: int) -> None:
        from .recording import diagnostics_message, image_message
        self._recorder.write(IMAGE_TOPIC, image_message(frame, stamped.stamp_ns), stamped.stamp_ns)
        self._recorder.write(DIAGNOSTICS_TOPIC, diagnostics_message(stamped.stamp_ns, frame, rejected=rejected),
                             stamped.stamp_ns)

    def write_rejection(self, stamped: StampedPose, reason: str, rejected: int) -> None:
        from .recording import diagnostics_message
        self._recorder.write(DIAGNOSTICS_TOPIC, diagnostics_message(stamped.stamp_ns, None, rejected=rejected,
                                                                    error=reason), stamped.stamp_ns)

    def close(self) -> None:
        self._recorder.close()


def _open_recorder(scene: Scene, preset: str, out_mcap) -> _SequenceRecorder | None:
    if out_mcap is None:
        return None
    Path(out_mcap).parent.mkdir(parents=True, exist_ok=True)
    return _SequenceRecorder(scene, preset, Path(out_mcap))
