"""Dataset throughput on Ray: one warm worker against two, and what the engine adds per frame.

The same equal-length sweeps are simulated three ways: serially in this process by one warm simulator
(`simulate_trajectory`, what a worker runs, without Ray), then by `run_dataset` with one and with two
workers, alternately over rounds, on one local Ray instance. Throughput is taken in the steady state: from
the moment every worker has finished its first trajectory (start-up and warm-up are reported apart) to the
last. Engine overhead per frame = one Ray worker's steady wall time per frame - the time the worker itself
spent in `simulate_trajectory` per frame (the same run, so the other processes' load cancels out as far as
it can). The serial loop runs with one kernel thread, like a worker.
"""
from __future__ import annotations

import io
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from ..dataset.engine import Progress, plan, run_dataset
from ..dataset.worker import simulate_trajectory, warm_up
from ..paths import default_scene_path
from ..scene import load_scene
from ..trajectory_generator import load_distribution, write_trajectories


class _CompletionTimes(Progress):
    """A silent progress bar that keeps when each trajectory finished, and its frames."""

    def __init__(self, trajectories: int, frames: int):
        super().__init__(trajectories, frames, stream=io.StringIO())
        self.completions: list[tuple[float, int]] = []

    def advance(self, records) -> None:
        now = time.perf_counter()
        self.completions += [(now, r["frames"]) for r in records]
        super().advance(records)


def _steady(completions: list[tuple[float, int]], workers: int) -> tuple[float, float]:
    """Frames per second after each worker's first trajectory, and when that point came (s from start)."""
    times = sorted(completions)
    start, frames = times[workers - 1][0], sum(n for _, n in times[workers:])
    return frames / (times[-1][0] - start), start


def _ray_run(scene, preset: str, pattern: str, out: Path, workers: int, trajectories: int, frames: int) -> dict:
    bar = _CompletionTimes(trajectories, trajectories * frames)
    load = os.getloadavg()[0]
    started = time.perf_counter()
    run_dataset(scene, preset, pattern, out, workers=workers, progress=bar)
    rate, warm_point = _steady(bar.completions, workers)
    records = [json.loads(p.read_text()) for p in (out / "records").glob("*.json")]
    frames_done = sum(r["frames"] for r in records)
    cpu_per_frame = sum(r["cpu_seconds"] for r in records) / frames_done
    return {"configuration": f"Ray, {workers} worker{'s' * (workers > 1)}", "workers": workers,
            "frames/s": round(rate, 3), "s/frame": round(1 / rate, 4),
            "simulate s/frame": round(sum(r["seconds"] for r in records) / frames_done, 4),
            "simulate CPU s/frame": round(cpu_per_frame, 4), "cores obtained": round(cpu_per_frame * rate, 2),
            "start-up + warm-up s": round(warm_point - started, 1), "load at start": round(load, 2)}


def run(quick: bool) -> tuple[list[dict], list[str]]:
    import numba
    import ray
    preset = "preview" if quick else "fast"
    trajectories, frames, rounds = (6, 3, 1) if quick else (6, 5, 3)
    scene = load_scene(default_scene_path(), ["mesh.level=coarse"] if quick else [])
    # Equal sweeps: 2 mm at 10 mm/s, (frames - 1) intervals in 0.2 s.
    distribution = load_distribution(overrides=["path_length_mm=[2,2]", "speed_mm_s=[10,10]",
                                                f"frame_rate_Hz=[{5 * (frames - 1)},{5 * (frames - 1)}]"])
    load_start = os.getloadavg()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        write_trajectories(scene, "sweep", trajectories, 0, tmp / "in", distribution)
        pattern = str(tmp / "in" / "*.yaml")
        start = time.perf_counter()
        warm_up(scene, preset)
        warm_s = time.perf_counter() - start
        jobs, _, _ = plan(sorted((tmp / "in").glob("*.yaml")), tmp / "serial")
        serial_frames = serial_wall = serial_cpu = frame_s = 0.0
        threads = numba.get_num_threads()
        numba.set_num_threads(1)
        try:
            for job in jobs:
                start = time.perf_counter()
                record, _ = simulate_trajectory(scene, preset, job, tmp)
                serial_wall += time.perf_counter() - start
                serial_frames += record["frames"]
                serial_cpu += record["cpu_seconds"]
                frame_s += record["frame_seconds"]
        finally:
            numba.set_num_threads(threads)
        serial_per_frame, frame_per_frame = serial_wall / serial_frames, frame_s / serial_frames
        rows.append({"configuration": "serial, one warm process (no Ray)", "workers": 1,
                     "frames/s": round(1 / serial_per_frame, 3), "s/frame": round(serial_per_frame, 4),
                     "simulate s/frame": round(serial_per_frame, 4),
                     "simulate CPU s/frame": round(serial_cpu / serial_frames, 4),
                     "start-up + warm-up s": round(warm_s, 1), "load at start": round(load_start[0], 2)})
        ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
        try:
            runs = []
            for round_ in range(rounds):  # alternating, so that a change in the others' load hits both
                for workers in (1, 2):
                    runs.append(_ray_run(scene, preset, pattern, tmp / f"out-{round_}-{workers}", workers,
                                         trajectories, frames) | {"round": round_ + 1})
                    base = runs[-1] if workers == 1 else runs[-2]
                    runs[-1]["speed-up vs 1 worker"] = round(runs[-1]["frames/s"] / base["frames/s"], 2)
        finally:
            ray.shutdown()
    rows += runs
    load_end = os.getloadavg()
    one = [r for r in runs if r["workers"] == 1]
    overhead = float(np.median([r["s/frame"] - r["simulate s/frame"] for r in one]))
    speed_ups = [r["speed-up vs 1 worker"] for r in runs if r["workers"] == 2]
    notes = [
        f"{trajectories} sweeps of {frames} frames, preset {preset}, scene {scene.name}"
        f"{' (coarse mesh)' if quick else ''}; one local Ray instance with 2 CPUs, one CPU (and kernel thread) "
        f"per worker; {rounds} round(s) of 1 then 2 workers. Steady state: from every worker's first finished "
        "trajectory to the last.",
        f"A frame's own stages take {frame_per_frame:.3f} s; the serial loop adds "
        f"{serial_per_frame - frame_per_frame:.3f} s a frame (the fresh simulator, the MCAP, the index rows). "
        f"The engine (dispatch, transfer, atomic writes, idle: one worker's wall time a frame minus its time in "
        f"simulate_trajectory) adds {overhead * 1e3:.1f} ms a frame (median of rounds) = "
        f"{100 * overhead / frame_per_frame:.1f} % of a frame. 2 workers / 1 worker: {speed_ups}, median "
        f"{float(np.median(speed_ups)):.2f}.",
        f"CPU load average (1 min) {load_start[0]:.2f} at the start, {load_end[0]:.2f} at the end, on "
        f"{len(os.sched_getaffinity(0))} cores: other processes share them, which lowers the 2-worker speed-up. "
        "Linux shares the CPU fairly between sessions (autogroups), not processes: with other sessions busy, "
        "this one's workers together obtain about one core however many there are ('cores obtained' = CPU "
        "s/frame x frames/s); the speed-up can only show when the cores are free. CPU s/frame (the worker "
        "process's CPU time) is what the load disturbs least: a cluster's frames per second are about its "
        "cores / that."]
    return rows, notes
