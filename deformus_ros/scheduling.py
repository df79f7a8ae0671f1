"""Frame scheduling, without ROS: which accepted pose is simulated when, on which thread, and what is counted.

A simulator is any object with `deform(pose) -> deformation` (mechanics, and the scatterers it moves) and
`render(deformation) -> frame` (imaging), and optionally `prepare()` (JIT and FEM precompute up front). The
scheduler builds it on its own thread, so a slow precompute never blocks the caller, and runs frames on
worker threads:

* `realtime`: a slot holds only the newest pose; a pose replaced before it was taken is counted as dropped.
* `replay`: an unbounded FIFO; every pose is simulated, in order.
* two-stage (default): the mechanics thread deforms pose k+1 while the imaging thread renders pose k. At most
  one deformation waits between the stages, and the mechanics thread takes a new pose only once imaging has
  taken the last one, so realtime frames stay as fresh as the two stages allow. One-stage: both steps on the
  mechanics thread.

`replace_simulator` builds a new simulator (changed preset, parameters or scene) while the old one keeps
serving; the new one takes over at the next pose the mechanics thread starts, and a deformation is always
rendered by the simulator that made it.

A `PoseError` from `deform` or `render` is a rejection, counted by `refusal_reason` (`simulator.<what>`),
any other exception a failed frame, and so is a frame whose envelope has NaN/Inf pixels: it is never handed
to `on_frame`.
"""
from __future__ import annotations

import re
import threading
import time
import traceback
from collections import Counter, deque
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from .pose import Pose, PoseError

MODES = ("realtime", "replay")
# Stages a frame can spend long in before the mechanics are ready in a new area: worth a diagnostic.
PREPARATION_STAGES = ("fem_precompute", "contact_prepare")


def refusal_reason(message: str) -> str:
    """`simulator.<what>` from a simulator's refusal, whose first words (before ':') name the field or the
    reason ('pose.position: got ...' -> 'simulator.pose_position')."""
    head, colon, _ = message.partition(":")
    slug = re.sub(r"[^a-z0-9]+", "_", head.strip().lower()).strip("_")[:40] if colon else ""
    return f"simulator.{slug}" if slug else "simulator"


@dataclass
class Job:
    pose: Pose  # phantom frame
    stamp_ns: int
    received_ns: int  # time.monotonic_ns() at receipt, for the latency
    context: Any = None  # what the caller needs back with the frame (e.g. the ROS stamp)


@dataclass
class Listener:
    """Callbacks, called from the scheduler's threads."""
    on_frame: Callable[[Job, Any, float, dict], None]  # (job, frame, compute seconds, simulator settings)
    on_rejected: Callable[[str, str], None]  # (reason, message) of a pose the simulator refused
    on_failed: Callable[[str, str, str], None]  # (kind 'frame' or 'build', message, traceback)
    on_ready: Callable[[dict, dict], None]  # (settings, prepare() seconds) when a simulator takes over


class FrameScheduler:
    def __init__(self, listener: Listener, *, mode: str = "realtime", two_stage: bool = True,
                 latency_window: int = 200):
        if mode not in MODES:
            raise ValueError(f"mode: got {mode!r}, expected one of {list(MODES)}")
        self.mode, self.two_stage = mode, two_stage
        self._listener = listener
        self._lock = threading.Condition()
        self._latest: Job | None = None
        self._queue: deque[Job] = deque()
        self._handoff: tuple | None = None  # (job, deformation, simulator, settings, start) between the stages
        self._simulator = None
        self._settings: dict = {}
        self._pending: tuple | None = None  # (simulator, settings) built, waiting for a frame boundary
        self._building = 0
        self._in_flight = 0  # poses taken and not yet published, refused or failed
        self._mechanics_since: float | None = None  # perf_counter when the pose in mechanics was taken
        self._imaging_since: float | None = None
        self._stop = False
        self.state = "starting"  # starting | running | failed
        self.counts = Counter()  # accepted, dropped, published, failed, rejected, rejected.<reason>
        self.latencies_s: deque[float] = deque(maxlen=latency_window)
        self._threads: list[threading.Thread] = []

    # ------------------------------------------------------------------------------------- simulator
    def replace_simulator(self, build: Callable[[], Any], settings: dict) -> None:
        """Build a simulator on a new thread; it takes over at the next pose, and until then the current one
        (if any) keeps serving. A build that fails leaves the current one in place (or the state `failed`)."""
        with self._lock:
            self._building += 1
        threading.Thread(target=self._build, args=(build, dict(settings)), name="deformus-build",
                         daemon=True).start()

    def _build(self, build, settings: dict) -> None:
        try:
            simulator = build()
            for step in ("deform", "render"):
                if not callable(getattr(simulator, step, None)):
                    raise TypeError(f"the simulator {type(simulator).__name__} has no {step}() method")
            prepare = getattr(simulator, "prepare", None)
            seconds = prepare() if callable(prepare) else {}
        except Exception as e:
            self._listener.on_failed("build", f"simulator could not be built: {type(e).__name__}: {e}",
                                     traceback.format_exc())
            with self._lock:
                self.counts["build_failed"] += 1
                self._building -= 1
                if self._simulator is None and self._pending is None and not self._building:
                    self.state = "failed"
            return
        with self._lock:
            self._building -= 1
            self._pending = (simulator, settings)
            first = not self._threads
            if first:
                self._start_workers()
            self._lock.notify_all()
        self._listener.on_ready(settings, seconds or {})

    def _start_workers(self) -> None:
        self.state = "running"
        self._threads.append(threading.Thread(target=self._run_mechanics, name="deformus-mechanics", daemon=True))
        if self.two_stage:
            self._threads.append(threading.Thread(target=self._run_imaging, name="deformus-imaging", daemon=True))
        for t in self._threads:
            t.start()

    @property
    def settings(self) -> dict:
        """Settings of the simulator serving now."""
        with self._lock:
            return dict(self._settings)

    # ------------------------------------------------------------------------------------- input
    def submit(self, job: Job) -> None:
        with self._lock:
            self.counts["accepted"] += 1
            if self.mode == "realtime":
                if self._latest is not None:
                    self.counts["dropped"] += 1
                self._latest = job
            else:
                self._queue.append(job)
            self._lock.notify_all()

    def count_rejection(self, reason: str) -> None:
        with self._lock:
            self.counts["rejected"] += 1
            self.counts[f"rejected.{reason}"] += 1

    # ------------------------------------------------------------------------------------- workers
    def _run_mechanics(self) -> None:
        while True:
            with self._lock:
                while not self._stop and (self._handoff is not None or (self._latest is None and not self._queue)):
                    self._lock.wait()
                if self._stop:
                    return
                if self._pending is not None:
                    (self._simulator, self._settings), self._pending = self._pending, None
                simulator, settings = self._simulator, dict(self._settings)
                if self._latest is not None:
                    job, self._latest = self._latest, None
                else:
                    job = self._queue.popleft()
                self._in_flight += 1
                self._mechanics_since = started = time.perf_counter()
            handed_off = False
            try:
                deformation = self._guarded(lambda: simulator.deform(job.pose))
                if deformation is None:
                    continue
                if not self.two_stage:
                    self._finish(job, simulator, settings, deformation, started)
                    continue
                with self._lock:
                    self._mechanics_since = None  # waiting for imaging is not mechanics work
                    while self._handoff is not None:
                        self._lock.wait()
                    self._handoff = (job, deformation, simulator, settings, started)
                    handed_off = True
                    self._lock.notify_all()
            finally:
                with self._lock:
                    self._mechanics_since = None
                    self._in_flight -= not handed_off  # a handed-off job is imaging's to finish
                    self._lock.notify_all()

    def _run_imaging(self) -> None:
        while True:
            with self._lock:
                # On stop, a deformation still being computed is rendered too: the frame in flight finishes.
                while self._handoff is None and not (self._stop and self._in_flight == 0):
                    self._lock.wait()
                if self._handoff is None:  # stopped, nothing left to render
                    return
                (job, deformation, simulator, settings, started), self._handoff = self._handoff, None
                self._imaging_since = time.perf_counter()
                self._lock.notify_all()
            try:
                self._finish(job, simulator, settings, deformation, started)
            finally:
                with self._lock:
                    self._imaging_since = None
                    self._in_flight -= 1
                    self._lock.notify_all()

    def _finish(self, job: Job, simulator, settings: dict, deformation, started: float) -> None:
        frame = self._guarded(lambda: simulator.render(deformation))
        if frame is None:
            return
        compute_s = time.perf_counter() - started
        try:
            self._listener.on_frame(job, frame, compute_s, settings)
        except Exception as e:
            self._fail(f"publishing the frame failed: {type(e).__name__}: {e}", traceback.format_exc())
            return
        with self._lock:
            self.counts["published"] += 1
            self.latencies_s.append((time.monotonic_ns() - job.received_ns) * 1e-9)

    def _guarded(self, compute):
        try:
            result = compute()
            envelope = getattr(result, "envelope", None)
            if envelope is not None and not np.all(np.isfinite(envelope)):
                raise FloatingPointError("the simulated envelope has NaN/Inf pixels")
            return result
        except PoseError as e:
            reason = refusal_reason(str(e))
            self.count_rejection(reason)
            self._listener.on_rejected(reason, str(e))
        except Exception as e:
            self._fail(f"simulation failed: {type(e).__name__}: {e}", traceback.format_exc())
        return None

    def _fail(self, message: str, trace: str) -> None:
        with self._lock:
            self.counts["failed"] += 1
        self._listener.on_failed("frame", message, trace)

    # ------------------------------------------------------------------------------------- status
    def snapshot(self) -> dict:
        """Counters and what the threads are doing now (seconds the current step has been running)."""
        now = time.perf_counter()
        with self._lock:
            return {"state": self.state, "counts": dict(self.counts),
                    "queued": len(self._queue) + (self._latest is not None) + (self._handoff is not None),
                    "mechanics_busy_s": None if self._mechanics_since is None else now - self._mechanics_since,
                    "imaging_busy_s": None if self._imaging_since is None else now - self._imaging_since,
                    "building": self._building > 0, "latencies_s": list(self.latencies_s)}

    def wait_idle(self, timeout_s: float) -> bool:
        """True once every accepted pose has been simulated (or refused) and nothing is in flight."""
        deadline = time.monotonic() + timeout_s
        with self._lock:
            while self._latest is not None or self._queue or self._in_flight:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._lock.wait(left)
        return True

    def close(self, timeout_s: float = 30.0) -> list[str]:
        """Stop; the frame in flight is finished and handed over. Returns the threads that did not finish."""
        with self._lock:
            self._stop = True
            self._lock.notify_all()
        late = []
        for t in self._threads:  # mechanics first: it hands its last deformation to imaging
            if t.is_alive() and threading.current_thread() is not t:
                t.join(timeout_s)
                if t.is_alive():
                    late.append(t.name)
        return late


@dataclass(frozen=True)
class PeriodStatus:
    level: str  # OK | WARN | ERROR
    message: str


def period_status(state: str, now: dict, before: dict, period_s: float, mode: str,
                  problems: dict[str, str], building: bool = False,
                  mechanics_busy_s: float | None = None, stall_after_s: float = 2.0) -> PeriodStatus:
    """Diagnostic level and message for the last period, from counter snapshots `now` and `before`.

    OK while frames flow (realtime drops are the design: they appear as a rate, not a warning); WARN when
    poses were rejected in the period, the mechanics stalled, or a new simulator (changed parameters or
    scene) could not be built while the previous one keeps serving; ERROR when the simulator failed (none
    could be built, or frames failed in the period). `problems` maps a rejection reason, `failed` (frames)
    and `build` to the latest message.
    """
    delta = {k: now.get(k, 0) - before.get(k, 0) for k in set(now) | set(before)}
    rate = delta.get("published", 0) / period_s if period_s > 0 else 0.0
    parts = []
    if state == "failed":
        return PeriodStatus("ERROR", problems.get("build", "the simulator could not be built"))
    if delta.get("failed"):
        parts.append(f"{delta['failed']} frames failed: {problems.get('failed', '')}".rstrip(": "))
        level = "ERROR"
    else:
        level = "OK"
    rejected = {k.split(".", 1)[1]: n for k, n in delta.items() if k.startswith("rejected.") and n}
    for reason, n in sorted(rejected.items()):
        parts.append(f"{n} rejected ({reason}): {problems.get(reason, '')}".rstrip(": "))
    if rejected and level == "OK":
        level = "WARN"
    if delta.get("build_failed"):
        parts.append(f"{problems.get('build', 'rebuilding the simulator failed')}; the previous one keeps serving")
        level = "ERROR" if level == "ERROR" else "WARN"
    if mechanics_busy_s is not None and mechanics_busy_s > stall_after_s:
        parts.append(f"mechanics busy for {mechanics_busy_s:.1f} s (preparing contact in a new area?)")
        level = "ERROR" if level == "ERROR" else "WARN"
    if state == "starting":
        parts.insert(0, "building the simulator")
        level = "ERROR" if level == "ERROR" else "WARN"
    elif building:
        parts.append("rebuilding the simulator (the current one keeps serving)")
    flow = f"{rate:.1f} images/s"
    if mode == "realtime" and delta.get("accepted"):
        flow += f", {delta.get('dropped', 0) / delta['accepted']:.0%} of poses dropped (realtime: newest only)"
    return PeriodStatus(level, "; ".join([flow] + parts))
