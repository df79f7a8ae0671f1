"""The ROS-free scheduler: realtime slot, replay FIFO, two-stage hand-off, simulator swap, counters, levels."""
from __future__ import annotations

import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest

from deformus_ros.pose import Pose, PoseError
from deformus_ros.scheduling import FrameScheduler, Job, Listener, period_status, refusal_reason


class FakeSimulator:
    """deform/render with gates, recording which thread ran what, and when."""

    def __init__(self, name="a", deform_gate=None, render_gate=None, render_s=0.0):
        self.name, self.deform_gate, self.render_gate, self.render_s = name, deform_gate, render_gate, render_s
        self.log = []  # (step, x, start, end)
        self.deforming = threading.Event()

    def deform(self, pose):
        self.deforming.set()
        start = time.perf_counter()
        if self.deform_gate is not None:
            assert self.deform_gate.wait(10)
        x = float(pose.position_m[0])
        if x < 0:
            raise PoseError("pose: the fake refuses x < 0")
        self.log.append(("deform", x, start, time.perf_counter()))
        return SimpleNamespace(pose=pose, by=self.name)

    def render(self, deformation):
        start = time.perf_counter()
        if self.render_gate is not None:
            assert self.render_gate.wait(10)
        time.sleep(self.render_s)
        x = float(deformation.pose.position_m[0])
        if x == 99:
            raise RuntimeError("the fake's imaging broke")
        envelope = np.full((2, 2), np.nan if x == 98 else x, dtype=np.float32)
        self.log.append(("render", x, start, time.perf_counter()))
        return SimpleNamespace(envelope=envelope, by=(deformation.by, self.name), x=x)


class Recorder:
    def __init__(self):
        self.frames, self.rejected, self.failed, self.ready = [], [], [], []
        self.listener = Listener(on_frame=lambda job, frame, s, settings: self.frames.append((job, frame, settings)),
                                 on_rejected=lambda r, m: self.rejected.append((r, m)),
                                 on_failed=lambda kind, m, tb: self.failed.append(m),
                                 on_ready=lambda settings, seconds: self.ready.append(settings))


def job(x, stamp=0):
    return Job(Pose(np.array([x, 0.0, 0.0]), np.eye(3)), stamp, time.monotonic_ns())


def wait_for(predicate, timeout=10.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.002)
    raise AssertionError("timed out")


@pytest.fixture
def started():
    made = []

    def start(simulator, **kwargs):
        rec = Recorder()
        scheduler = FrameScheduler(rec.listener, **kwargs)
        scheduler.replace_simulator(lambda: simulator, {"preset": simulator.name})
        wait_for(lambda: scheduler.state == "running")
        made.append(scheduler)
        return scheduler, rec

    yield start
    for s in made:
        s.close(5)


def test_realtime_keeps_only_the_newest_pose_and_counts_the_rest(started):
    gate = threading.Event()
    sim = FakeSimulator(deform_gate=gate)
    scheduler, rec = started(sim, mode="realtime")
    scheduler.submit(job(1))
    wait_for(sim.deforming.is_set)
    for x in range(2, 102):
        scheduler.submit(job(x))
    gate.set()
    assert scheduler.wait_idle(10)
    assert [f.x for _, f, _ in rec.frames] == [1, 101]
    counts = scheduler.snapshot()["counts"]
    assert (counts["accepted"], counts["dropped"], counts["published"]) == (101, 99, 2)


def test_replay_renders_every_pose_in_order_and_the_stages_overlap(started):
    sim = FakeSimulator(render_s=0.02)
    scheduler, rec = started(sim, mode="replay")
    for x in range(1, 21):
        scheduler.submit(job(x, stamp=x))
    assert scheduler.wait_idle(20)
    assert [f.x for _, f, _ in rec.frames] == list(range(1, 21))
    assert [j.stamp_ns for j, _, _ in rec.frames] == list(range(1, 21))
    deforms = {x: (s, e) for step, x, s, e in sim.log if step == "deform"}
    renders = {x: (s, e) for step, x, s, e in sim.log if step == "render"}
    # pose k+1's mechanics ran while pose k was being imaged
    overlapped = sum(renders[x][0] < deforms[x + 1][1] < renders[x][1] for x in range(1, 20))
    assert overlapped >= 15


def test_one_stage_runs_both_steps_on_one_thread(started):
    sim = FakeSimulator(render_s=0.01)
    scheduler, rec = started(sim, mode="replay", two_stage=False)
    for x in range(1, 6):
        scheduler.submit(job(x))
    assert scheduler.wait_idle(10)
    assert [f.x for _, f, _ in rec.frames] == [1, 2, 3, 4, 5]
    steps = sorted(sim.log, key=lambda r: r[2])
    assert all(a[3] <= b[2] for a, b in zip(steps, steps[1:]))  # never two steps at once


def test_refused_failed_and_nan_frames_are_counted_and_never_published(started):
    scheduler, rec = started(FakeSimulator(), mode="replay")
    for x in (1, -1, 99, 98, 2):
        scheduler.submit(job(x))
    assert scheduler.wait_idle(10)
    assert [f.x for _, f, _ in rec.frames] == [1, 2]
    counts = scheduler.snapshot()["counts"]
    assert counts["rejected.simulator.pose"] == 1 and counts["failed"] == 2 and counts["published"] == 2
    assert rec.rejected == [("simulator.pose", "pose: the fake refuses x < 0")]
    assert "imaging broke" in rec.failed[0] and "NaN/Inf" in rec.failed[1]


def test_a_new_simulator_takes_over_at_a_frame_boundary_while_the_old_keeps_serving(started):
    old = FakeSimulator("old")
    scheduler, rec = started(old, mode="replay")
    building = threading.Event()
    new = FakeSimulator("new")

    def slow_build():
        assert building.wait(10)
        return new

    scheduler.replace_simulator(slow_build, {"preset": "new"})
    for x in (1, 2):
        scheduler.submit(job(x))
    assert scheduler.wait_idle(10)
    assert scheduler.snapshot()["building"]
    building.set()
    wait_for(lambda: len(rec.ready) == 2)
    scheduler.submit(job(3))
    assert scheduler.wait_idle(10)
    assert [(f.x, f.by, s["preset"]) for _, f, s in rec.frames] == [
        (1, ("old", "old"), "old"), (2, ("old", "old"), "old"), (3, ("new", "new"), "new")]


def test_a_failed_rebuild_keeps_the_old_simulator_and_a_failed_first_build_is_a_failed_state(started):
    scheduler, rec = started(FakeSimulator("old"), mode="replay")

    def broken():
        raise ValueError("preset: got 'nope'")

    scheduler.replace_simulator(broken, {"preset": "nope"})
    wait_for(lambda: rec.failed)
    scheduler.submit(job(1))
    assert scheduler.wait_idle(10)
    assert scheduler.state == "running" and rec.frames[0][2]["preset"] == "old"
    assert scheduler.snapshot()["counts"]["build_failed"] == 1

    lone = Recorder()
    first = FrameScheduler(lone.listener)
    first.replace_simulator(broken, {})
    wait_for(lambda: lone.failed)
    assert first.state == "failed" and "preset: got 'nope'" in lone.failed[0]
    no_render = Recorder()
    second = FrameScheduler(no_render.listener)
    second.replace_simulator(lambda: SimpleNamespace(deform=lambda pose: None), {})
    wait_for(lambda: no_render.failed)
    assert "has no render() method" in no_render.failed[0]


def test_period_status_levels_describe_the_last_period():
    base = {"accepted": 100, "dropped": 60, "published": 40}
    later = {"accepted": 130, "dropped": 80, "published": 50}
    ok = period_status("running", later, base, 1.0, "realtime", {})
    assert ok.level == "OK" and ok.message == "10.0 images/s, 67% of poses dropped (realtime: newest only)"
    rejected = dict(later, rejected=2, **{"rejected.frame_id": 2})
    warn = period_status("running", rejected, base, 1.0, "realtime", {"frame_id": "header.frame_id: got 'map'"})
    assert warn.level == "WARN" and "2 rejected (frame_id): header.frame_id: got 'map'" in warn.message
    # the next period without new rejections is OK again, and does not repeat the old message
    again = period_status("running", dict(rejected, published=60), rejected, 1.0, "realtime",
                          {"frame_id": "header.frame_id: got 'map'"})
    assert again.level == "OK" and "map" not in again.message
    failed = period_status("running", dict(later, failed=1), base, 1.0, "replay", {"failed": "simulation failed: X"})
    assert failed.level == "ERROR" and "1 frames failed: simulation failed: X" in failed.message
    stalled = period_status("running", later, base, 1.0, "replay", {}, mechanics_busy_s=7.5)
    assert stalled.level == "WARN" and "mechanics busy for 7.5 s" in stalled.message
    failed_build = period_status("failed", later, base, 1.0, "replay", {"build": "no scene"})
    assert (failed_build.level, failed_build.message) == ("ERROR", "no scene")
    rebuild = period_status("running", dict(later, build_failed=1), base, 1.0, "replay", {"build": "no GPU"})
    assert rebuild.level == "WARN" and "no GPU; the previous one keeps serving" in rebuild.message
    assert period_status("starting", {}, {}, 1.0, "replay", {}).level == "WARN"


def test_close_finishes_the_frame_in_flight_in_both_stages(started):
    deform_gate, render_gate = threading.Event(), threading.Event()
    sim = FakeSimulator(deform_gate=deform_gate, render_gate=render_gate)
    scheduler, rec = started(sim, mode="replay")
    deform_gate.set()
    scheduler.submit(job(1))
    wait_for(lambda: scheduler.snapshot()["imaging_busy_s"] is not None)  # pose 1 in imaging
    deform_gate.clear()
    sim.deforming.clear()
    scheduler.submit(job(2))
    wait_for(sim.deforming.is_set)  # pose 2 in mechanics
    assert not scheduler.wait_idle(0.05)
    closing = threading.Thread(target=scheduler.close)
    closing.start()
    render_gate.set()
    wait_for(lambda: len(rec.frames) == 1)
    time.sleep(0.05)  # imaging is idle now, with the stop already requested
    deform_gate.set()
    closing.join(10)
    assert [f.x for _, f, _ in rec.frames] == [1, 2]


def test_refusals_are_counted_by_the_reason_their_message_starts_with():
    assert refusal_reason("pose.position: got [0, 0, 90] mm") == "simulator.pose_position"
    assert refusal_reason("Contact not converged: 50 iterations") == "simulator.contact_not_converged"
    assert refusal_reason("no colon in this one") == "simulator"
