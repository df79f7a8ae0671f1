"""What a dataset worker (a Ray actor) runs: warm up once, then trajectory after trajectory through
`sequence.simulate_sequence`, the function `deformus simulate` runs."""
from __future__ import annotations

import os
import socket
import tempfile
import time
from pathlib import Path

from ..pipeline import Simulator
from ..pose import tilted_pose_mm
from ..sequence import IMAGE_TOPIC, simulate_sequence
from .store import Job, failed_record, frame_rows, mcap_path, sha256_bytes


def warm_up(scene, preset: str) -> dict[str, float]:
    """Everything a process builds once: the kernels' JIT, the FEM precompute (memory-cached per process,
    disk-cached per machine) and, unless the scene is rigid, one throwaway frame in contact that compiles
    the contact and deformation kernels. Returns the seconds each took."""
    simulator = Simulator(scene, preset)
    seconds = simulator.prepare()
    if scene.effects["deformation"] != "off":
        start = time.perf_counter()
        simulator.simulate(tilted_pose_mm([0, 0, -1]))
        seconds["jit_contact_frame"] = time.perf_counter() - start
    return seconds


class WarmSimulator(Simulator):
    """A Simulator in a process that `warm_up` has already prepared. `simulate_sequence` prepares the
    simulator it is given, and `Simulator.prepare` renders its warm-up images every time (about 2 s with
    `fast`, one to two frames). Here it only attaches the mechanics, as `Simulator.prepare` does (from this
    process's memory cache: instant), so that no frame lists an `fem_precompute` stage. Only the warm-up
    timings `simulate_sequence` returns differ: no frame, pixel or message does."""

    def prepare(self, deformation: bool = True) -> dict[str, float]:
        if deformation and self.scene.effects["deformation"] != "off":
            self.mechanics()
        return {}


def simulate_trajectory(scene, preset: str, job: Job, work_dir: Path) -> tuple[dict, bytes]:
    """One trajectory as `deformus simulate` runs it, on a fresh simulator (its heavy parts come from this
    process's caches), so nothing of one trajectory (last contact, friction history) carries into the next.
    Call `warm_up` once in the process first. Returns the trajectory's record and its MCAP's bytes."""
    start, cpu_start = time.perf_counter(), time.process_time()
    out = work_dir / f"{job.name}.mcap"
    try:
        result = simulate_sequence(scene, list(job.poses), out, preset=preset,
                                   simulator=WarmSimulator(scene, preset))
        data = out.read_bytes()
    finally:
        out.unlink(missing_ok=True)
    file = mcap_path(Path(""), job.name).as_posix()
    rows = frame_rows(job.name, file, result.frames, result.stamps_ns, data, IMAGE_TOPIC)
    record = {"trajectory": job.name, "source": job.source, "source_sha256": job.source_sha256,
              "status": "partial" if result.rejected else "ok", "reason": "; ".join(result.rejected),
              "file": file, "sha256": sha256_bytes(data), "bytes": len(data), "poses": len(job.poses),
              "frames": len(result.frames), "rejected": result.rejected, "attempts": job.attempts + 1,
              "worker": f"{socket.gethostname()}:{os.getpid()}", "seconds": time.perf_counter() - start,
              "cpu_seconds": time.process_time() - cpu_start,
              "frame_seconds": sum(f.total_seconds for f in result.frames), "rows": rows}
    return record, data


class TrajectoryWorker:
    """A warm worker: one scene and preset, many trajectories."""

    def __init__(self, scene, preset: str):
        self.scene, self.preset = scene, preset
        self.where = f"{socket.gethostname()}:{os.getpid()}"
        self.warm_up_seconds = warm_up(scene, preset)
        self.work_dir = Path(tempfile.mkdtemp(prefix="deformus-dataset-"))

    def simulate(self, job: Job) -> tuple[dict, bytes | None]:
        try:
            return simulate_trajectory(self.scene, self.preset, job, self.work_dir)
        except Exception as e:  # isolated: this trajectory fails with its reason, the worker goes on
            return failed_record(job, f"{type(e).__name__}: {e}", job.attempts + 1, self.where), None
