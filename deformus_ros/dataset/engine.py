"""`deformus dataset`: many trajectories simulated on Ray, each exactly as `deformus simulate` records it.

The driver (this process) reads and checksums the trajectory files, skips those already done, and hands
the rest, one at a time, to warm workers: Ray actors that have compiled the kernels and built the FEM
precompute once. A worker runs `sequence.simulate_sequence` — the function `deformus simulate` runs — into
a file on its own node's disk and sends back the bytes, the checksum and the frame rows; the driver writes
them atomically into the output directory (so the cluster needs no shared filesystem) and, at the end, the
frame index. A worker that dies (SIGKILL, node lost) loses only the trajectory it was on, which is given to
a fresh worker; an exception inside a trajectory is recorded as that trajectory's failure, and the rest go
on.
"""
from __future__ import annotations

import math
import os
import socket
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, replace
from glob import glob
from pathlib import Path

from .store import (DatasetError, Job, check_output, claim_output, failed_record, identity, load_done,
                    save_result, sha256_bytes, write_index, write_manifest)

CONNECT_TIMEOUT_S = 20.0  # an unreachable --address fails within this (the issue asks for 30 s)
DEFAULT_MAX_ATTEMPTS = 3  # a trajectory whose worker died this many times is recorded as failed
_THREAD_VARIABLES = ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


# --------------------------------------------------------------------------------------------- planning
def find_trajectories(pattern: str) -> list[Path]:
    paths = sorted(Path(p) for p in glob(os.path.expanduser(pattern), recursive=True) if Path(p).is_file())
    if not paths:
        raise DatasetError(f"--trajectories: {pattern!r} matches no file")
    seen: dict[str, Path] = {}
    for path in paths:
        if path.stem in seen:
            raise DatasetError(f"--trajectories: {seen[path.stem]} and {path} would both be trajectory "
                               f"{path.stem!r}; names (file stems) must be unique")
        seen[path.stem] = path
    return paths


def plan(paths: list[Path], root: Path) -> tuple[list[Job], dict[str, dict], dict[str, dict]]:
    """Jobs still to run; records of the trajectories already done; failure records of unreadable files
    (not yet saved: nothing is written before the output directory is claimed)."""
    from ..trajectory import TrajectoryError, read_trajectory
    jobs, done, unreadable = [], {}, {}
    for path in paths:
        digest = sha256_bytes(path.read_bytes())
        record = load_done(root, path.stem, digest)
        if record is not None:
            done[path.stem] = record
            continue
        try:
            poses = tuple(read_trajectory(path))
        except TrajectoryError as e:
            unreadable[path.stem] = failed_record(Job(path.stem, str(path), digest, ()), str(e), 1)
            continue
        jobs.append(Job(path.stem, str(path), digest, poses))
    return jobs, done, unreadable


# --------------------------------------------------------------------------------------------- Ray
def connect(address: str | None, cpus: int):
    """The Ray session to run on: this process's own if it already has one (a notebook's `ray.init`), else a
    local instance with `cpus` CPUs started here, or the cluster at `address`. Returns the ray module and
    whether this call started the session (and so must shut it down)."""
    import logging

    import ray
    if ray.is_initialized():
        return ray, False
    options = dict(log_to_driver=False, logging_level=logging.WARNING)
    if address is None:
        ray.init(address="local", num_cpus=cpus, include_dashboard=False, **options)  # never a stale cluster file
        return ray, True
    if address != "auto":
        check_reachable(address)
    outcome: dict = {}

    def attach():
        try:
            ray.init(address=address, **options)
            outcome["ok"] = True
        except Exception as e:  # ConnectionError, RuntimeError, ValueError: all mean "not a usable cluster"
            outcome["error"] = e

    thread = threading.Thread(target=attach, daemon=True)
    thread.start()
    thread.join(CONNECT_TIMEOUT_S)
    if "ok" not in outcome:
        reason = outcome.get("error") or f"no answer within {CONNECT_TIMEOUT_S:g} s"
        raise DatasetError(f"--address {address}: cannot attach to a Ray cluster there: {reason}")
    return ray, True


def check_reachable(address: str, timeout_s: float = 5.0) -> None:
    """A TCP connection to the head's GCS port, so that a wrong address fails in seconds (ray.init would
    retry for minutes)."""
    target = address.split("://", 1)[-1]
    host, _, port = target.rpartition(":")
    if not host or not port.isdigit():
        raise DatasetError(f"--address: got {address!r}, expected HOST:PORT (the head's `ray start --head` "
                           "address, e.g. 10.0.0.1:6379) or 'auto'")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s):
            pass
    except OSError as e:
        raise DatasetError(f"--address {address}: cannot reach a Ray head there: "
                           f"{e.strerror or type(e).__name__}") from None


@dataclass
class _Slot:
    actor: object
    job: Job | None = None
    ref: object = None


@dataclass
class RunSummary:
    records: dict[str, dict]
    ran: int  # trajectories simulated in this run
    skipped: int  # already done before it
    seconds: float
    frames: int  # frames simulated in this run
    workers: int
    index_rows: int = 0

    @property
    def failed(self) -> list[dict]:
        return [r for name, r in sorted(self.records.items()) if r["status"] == "failed"]


def run_dataset(scene, preset: str, trajectories: str, out: str | Path, *, workers: int | None = None,
                address: str | None = None, resume: bool = False, threads_per_worker: int = 1,
                max_attempts: int = DEFAULT_MAX_ATTEMPTS, progress=None) -> RunSummary:
    """Simulate every trajectory file matching `trajectories` into `out` (see the module docstring)."""
    from ..scene import PRESETS
    if preset not in PRESETS:
        raise DatasetError(f"--preset: got {preset!r}, expected one of {', '.join(PRESETS)}")
    for key, value in (("--workers", workers), ("--threads-per-worker", threads_per_worker),
                       ("--max-attempts", max_attempts)):
        if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
            raise DatasetError(f"{key}: got {value!r}, expected an integer >= 1")
    paths = find_trajectories(trajectories)
    root = Path(out)
    ident = identity(scene, preset)
    check_output(root, ident, resume)
    started = time.perf_counter()
    jobs, records, unreadable = plan(paths, root)
    summary = RunSummary(records, 0, len(records), 0.0, 0, 0)
    ray, started_ray, count = None, False, 0
    if jobs:  # connect first: an unreachable cluster leaves the output directory as it was
        count = workers or max(1, len(os.sched_getaffinity(0)) // threads_per_worker)
        ray, started_ray = connect(address, count * threads_per_worker)
        if address is not None and workers is None:
            count = max(1, int(ray.cluster_resources().get("CPU", 1)) // threads_per_worker)
    summary.workers = count
    bar = progress or Progress(len(paths), sum(len(j.poses) for j in jobs)
                               + sum(r["poses"] for r in [*records.values(), *unreadable.values()]))
    try:
        claim_output(root, ident)
        bar.advance(records.values())
        for name, record in unreadable.items():
            records[name] = save_result(root, name, None, record)
            bar.advance([record])
        if jobs:
            _schedule(ray, scene, preset, jobs, root, records, count, threads_per_worker, max_attempts, bar,
                      summary)
    finally:
        summary.seconds = time.perf_counter() - started
        bar.close()
        if records:
            summary.index_rows = write_index(root, {n: r for n, r in records.items() if r["status"] != "failed"})
        write_manifest(root, ident, records, {"seconds": summary.seconds, "ran": summary.ran,
                                              "skipped": summary.skipped, "workers": summary.workers,
                                              "address": address or "local"})
        if started_ray:
            ray.shutdown()
    return summary


def _schedule(ray, scene, preset, jobs, root, records, count, threads, max_attempts, bar, summary) -> None:
    """One trajectory in flight per worker; a dead worker is replaced and its trajectory queued again."""
    from ray.exceptions import RayActorError

    from .worker import TrajectoryWorker
    # Kernel threads = the worker's CPUs, so that workers side by side do not oversubscribe a node.
    runtime_env = {"env_vars": {name: str(threads) for name in _THREAD_VARIABLES}}
    actor_class = ray.remote(num_cpus=threads, max_restarts=0, runtime_env=runtime_env)(TrajectoryWorker)
    scene_ref = ray.put(scene)
    queue = deque(jobs)
    slots = [_Slot(actor_class.remote(scene_ref, preset)) for _ in range(min(count, len(jobs)))]
    while queue or any(s.job for s in slots):
        for slot in slots:
            if slot.job is None and queue:
                slot.job = queue.popleft()
                slot.ref = slot.actor.simulate.remote(slot.job)
        busy = {s.ref: s for s in slots if s.job is not None}
        ready, _ = ray.wait(list(busy), num_returns=1, timeout=1.0)
        for ref in ready:
            slot = busy[ref]
            job, slot.job, slot.ref = slot.job, None, None
            try:
                record, data = ray.get(ref)
            except RayActorError as e:
                attempts = job.attempts + 1
                cause = str(e).strip().splitlines()[0][:300] if str(e).strip() else type(e).__name__
                reason = f"worker died on attempt {attempts} of {max_attempts} ({cause})"
                ray.kill(slot.actor, no_restart=True)
                slot.actor = actor_class.remote(scene_ref, preset)
                if attempts < max_attempts:
                    queue.appendleft(replace(job, attempts=attempts))
                    bar.note(f"{job.name}: {reason}; retrying on a fresh worker")
                    continue
                record, data = failed_record(job, reason, attempts), None
            records[job.name] = save_result(root, job.name, data, record)
            summary.ran += 1
            summary.frames += record["frames"]
            bar.advance([record])
        bar.render()


# --------------------------------------------------------------------------------------------- progress
class Progress:
    """Trajectories and frames done, the rate and the expected time left, on one line of stderr (a line per
    finished trajectory when stderr is not a terminal)."""

    def __init__(self, trajectories: int, frames: int, stream=None):
        self.total, self.total_frames = trajectories, frames
        self.stream = stream or sys.stderr
        self.live = self.stream.isatty()
        self.done = self.frames = self.failed = self.frames_this_run = 0
        self.start = time.perf_counter()
        self._restored = False

    def advance(self, records) -> None:
        for r in records:
            self.done += 1
            self.frames += r["poses"]
            self.failed += r["status"] == "failed"
            if self._restored:
                self.frames_this_run += r["poses"]
                if not self.live:
                    reason = f" ({r['reason']})" if r["reason"] else ""
                    print(f"dataset: {r['trajectory']} {r['status']}{reason}; {self.line()}", file=self.stream,
                          flush=True)
        self._restored = True
        self.render()

    def line(self) -> str:
        elapsed = time.perf_counter() - self.start
        rate = self.frames_this_run / elapsed if elapsed > 0 else 0.0
        left = self.total_frames - self.frames
        eta = _duration(left / rate) if rate > 0 else "?"
        width = 24
        filled = int(width * self.frames / max(self.total_frames, 1))
        return (f"[{'#' * filled}{'.' * (width - filled)}] {self.done}/{self.total} trajectories, "
                f"{self.frames}/{self.total_frames} frames, {rate:.2f} frames/s, ETA {eta}"
                + (f", {self.failed} failed" if self.failed else ""))

    def render(self) -> None:
        if self.live:
            print(f"\r{self.line()}", end="", file=self.stream, flush=True)

    def note(self, text: str) -> None:
        print(("\n" if self.live else "") + f"dataset: {text}", file=self.stream, flush=True)

    def close(self) -> None:
        if self.live:
            print(file=self.stream)


def _duration(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    seconds = int(round(seconds))
    if seconds >= 3600:
        return f"{seconds // 3600}h{seconds // 60 % 60:02d}m"
    return f"{seconds // 60}m{seconds % 60:02d}s"


# --------------------------------------------------------------------------------------------- command
def cmd_dataset(args) -> int:
    from ..paths import default_scene_path
    from ..scene import load_scene
    scene = load_scene(args.scene or default_scene_path(), args.overrides)
    try:
        summary = run_dataset(scene, args.preset or scene.acquisition.preset, args.trajectories, args.out,
                              workers=args.workers, address=args.address, resume=args.resume,
                              threads_per_worker=args.threads_per_worker, max_attempts=args.max_attempts)
    except DatasetError as e:
        print(f"deformus dataset: {e}", file=sys.stderr)
        return 2
    print(f"{len(summary.records)} trajectories in {args.out}: {summary.ran} simulated now ({summary.frames} "
          f"frames, {summary.workers} workers, {summary.seconds:.1f} s), {summary.skipped} already done; "
          f"{summary.index_rows} frames in {Path(args.out) / 'index.parquet'}")
    for r in summary.failed:
        print(f"  failed: {r['trajectory']} ({r['source']}): {r['reason']}", file=sys.stderr)
    return 1 if summary.failed else 0


def add_dataset_parser(sub, scene_arguments) -> None:
    p = sub.add_parser("dataset", help="simulate many trajectories on Ray: one MCAP each, a Parquet frame index")
    scene_arguments(p)
    p.add_argument("--trajectories", required=True, help="glob of trajectory files, quoted: 'DIR/*.yaml'")
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument("--preset", choices=("reference", "fast", "preview"), default=None)
    p.add_argument("--workers", type=int, default=None,
                   help="warm workers (default: CPUs / threads per worker, of this machine or the cluster)")
    p.add_argument("--threads-per-worker", type=int, default=1, help="CPUs (and kernel threads) per worker")
    p.add_argument("--address", default=None, help="an existing Ray cluster (HOST:PORT of `ray start --head`, "
                                                   "or 'auto'); default: a local instance for this run")
    p.add_argument("--resume", action="store_true", help="continue the dataset already in --out")
    p.add_argument("--max-attempts", type=int, default=DEFAULT_MAX_ATTEMPTS,
                   help="tries per trajectory when its worker dies")
    p.set_defaults(run=cmd_dataset)
