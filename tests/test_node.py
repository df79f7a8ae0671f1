"""The ROS 2 node without launch: in-process nodes on their own context (discovery OFF, see conftest), and
one cross-process run of the console script with a separate tracker/viewer process."""
from __future__ import annotations

import json
import math
import os
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image
from visualization_msgs.msg import MarkerArray

from deformus_ros.node import DeformusNode
from deformus_ros.recording import image_array, pose_message, read_recording, recover, stamp_to_ns

DOWN = (0.0, 1.0, 0.0, 0.0)  # untilted probe, beam along -z of the phantom
TESTS = Path(__file__).resolve().parent


class FakeSimulator:
    """Frame-like output that depends on every pose value, so an unchecked NaN would show in the envelope."""

    def __init__(self, scene=None, preset=None, gate: threading.Event | None = None, delay_s: float = 0.0):
        self.gate, self.delay_s, self.envelopes = gate, delay_s, []
        self.x_m = (np.arange(30) + 0.5) * 1e-3 - 15e-3
        self.z_m = (np.arange(20) + 0.5) * 1e-3

    def simulate(self, pose):
        if self.gate is not None:
            self.gate.wait(10)
        if self.delay_s:
            time.sleep(self.delay_s)
        depth = max(0.0, -float(pose.position_m[2]))
        envelope = (np.outer(np.exp(-self.z_m * 50), np.ones(30)) * (1 + np.tanh(pose.rotation.sum()))
                    + depth).astype(np.float32)
        self.envelopes.append(envelope)
        bmode = np.clip(envelope / max(float(envelope.max()), 1e-12) * 255, 0, 255).astype(np.uint8)
        bmode[0, 0] = int(round(pose.position_m[0] * 1e3)) % 256  # tells the frames apart
        return SimpleNamespace(
            bmode=bmode, envelope=envelope, x_m=self.x_m, z_m=self.z_m, stages=("backprojection", "imaging"),
            stage_seconds={"backprojection": 1e-4, "imaging": 2e-3, "imaging.das": 1e-3},
            indentation_m=depth, contact_force_n=np.array([0.0, 0.0, 40.0 * depth]) if depth else None,
            contact_area_m2=1e-4 if depth else 0.0, max_displacement_m=depth, pose=pose,
            displacement_at=(lambda pts: np.tile([0.0, 0.0, -depth], (len(pts), 1))) if depth else None)


class Harness:
    """A context, an executor thread, and a `probe` node that plays tracker and viewer."""

    def __init__(self):
        self.ctx = Context()
        rclpy.init(context=self.ctx)
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.probe = rclpy.create_node("probe", context=self.ctx)
        qos = QoSProfile(depth=2000, reliability=ReliabilityPolicy.RELIABLE)
        self.pub = self.probe.create_publisher(PoseStamped, "/probe/pose", qos)
        self.images, self.diagnostics, self.markers = [], [], []
        self.image_sub = self.probe.create_subscription(Image, "/us/bmode", self.images.append, qos)
        self.probe.create_subscription(DiagnosticArray, "/diagnostics", self.diagnostics.append, 100)
        self.probe.create_subscription(MarkerArray, "/us/markers", self.markers.append, qos)
        self.executor.add_node(self.probe)
        self.node = None
        self.thread = threading.Thread(target=self.executor.spin, daemon=True)
        self.thread.start()

    def start(self, simulator=None, **params) -> DeformusNode:
        self.simulator = simulator or FakeSimulator()
        self.node = DeformusNode(simulator_factory=lambda scene, preset: self.simulator, context=self.ctx,
                                 parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])
        self.executor.add_node(self.node)
        wait_for(lambda: self.pub.get_subscription_count() and self.image_sub.get_publisher_count())
        wait_for(lambda: self.node._state == "running")
        return self.node

    def send(self, stamp_ns, position=(0.0, 0.0, -0.001), q=DOWN, frame_id="tracker"):
        self.pub.publish(pose_message(stamp_ns, frame_id, position, q))

    def status(self) -> dict[str, str]:
        return {kv.key: kv.value for kv in self.node.diagnostics().status[0].values}

    def close(self):
        if self.node is not None:
            self.node.destroy_node()
        self.executor.shutdown(timeout_sec=2)
        self.probe.destroy_node()
        rclpy.shutdown(context=self.ctx)
        self.thread.join(5)


def wait_for(predicate, timeout=10.0, what="condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.005)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


@pytest.fixture
def ros():
    h = Harness()
    yield h
    h.close()


# --------------------------------------------------------------------------------------------- in-process
def test_image_has_pose_stamp_frame_and_pixel_geometry(ros):
    node = ros.start()
    ros.send(1_234_567_891, position=(0.007, 0.0, -0.002))
    wait_for(lambda: ros.images and ros.markers, what="an image and markers")
    img = ros.images[0]
    assert stamp_to_ns(img.header.stamp) == 1_234_567_891
    assert (img.header.frame_id, img.encoding, img.height, img.width, img.step) == ("us_probe", "mono8", 20, 30, 30)
    assert image_array(img)[0, 0] == 7
    # the pixel grid reaches consumers as read-only parameters, and in every diagnostics message
    assert node.get_parameter("image.pixel_spacing_m").value == pytest.approx([1e-3, 1e-3])
    assert node.get_parameter("image.origin_m").value == pytest.approx([-14.5e-3, 0.5e-3])
    wait_for(lambda: any(kv.key == "stages" for d in ros.diagnostics for kv in d.status[0].values))
    diag = next({kv.key: kv.value for kv in d.status[0].values} for d in reversed(ros.diagnostics)
                if any(kv.key == "stages" for kv in d.status[0].values))
    assert diag["stages"] == "backprojection,imaging"
    assert float(diag["stage_s.imaging"]) == pytest.approx(2e-3)
    assert float(diag["contact_force_n"].split()[2]) == pytest.approx(0.08)
    assert diag["image.pixel_spacing_m"] == "0.001 0.001" and diag["image.width"] == "30"
    assert diag["frames_published"] == "1" and diag["poses_rejected"] == "0"
    # markers: the probe body, and the vessel rings moved by the frame's displacement field
    probe, wall = ros.markers[0].markers[:2]
    assert probe.header.frame_id == "phantom" and probe.pose.position.z > 0  # body rises above the face
    zs = np.array([p.z for p in wall.points])
    assert zs.max() == pytest.approx(-0.012 + 0.003 - 0.002, abs=1e-6)  # vessel top, pushed down 2 mm


@pytest.mark.parametrize("bad, reason", [
    (dict(position=(math.nan, 0.0, 0.0)), "position"),
    (dict(position=(0.0, math.inf, 0.0)), "position"),
    (dict(q=(0.0, 0.0, 0.0, 0.0)), "orientation"),
    (dict(q=(0.0, 1.1, 0.0, 0.0)), "orientation"),
    (dict(q=(math.nan, 1.0, 0.0, 0.0)), "orientation"),
    (dict(position=(0.0, 0.0, 2.0)), "outside_phantom"),
    (dict(frame_id="map"), "frame_id"),
])
def test_bad_pose_is_rejected_counted_and_node_keeps_running(ros, bad, reason):
    ros.start()
    ros.send(10, **bad)
    wait_for(lambda: ros.status()["poses_rejected"] == "1", what="the rejection")
    status = ros.status()
    assert status[f"rejected.{reason}"] == "1"
    assert reason.split("_")[0] in ros.node.diagnostics().status[0].message.replace("header.", "")
    ros.send(20)
    wait_for(lambda: len(ros.images) == 1, what="an image after the bad pose")
    assert stamp_to_ns(ros.images[0].header.stamp) == 20


def test_stamp_going_backwards_is_rejected(ros):
    ros.start(mode="replay")
    for stamp in (100, 300, 200, 400):
        ros.send(stamp)
    wait_for(lambda: len(ros.images) == 3)
    assert [stamp_to_ns(i.header.stamp) for i in ros.images] == [100, 300, 400]
    status = ros.status()
    assert status["rejected.stamp_backwards"] == "1"
    assert "earlier than the previous" in status["last_problem"]


def test_realtime_answers_while_computing_and_drops_all_but_newest(ros):
    gate = threading.Event()
    ros.start(FakeSimulator(gate=gate))
    ros.send(1)
    wait_for(lambda: ros.node._busy, what="the first frame to start")
    for i in range(1000):  # a burst well within one second
        ros.send(2 + i)
    # the executor thread keeps taking poses while the worker is stuck in simulate()
    wait_for(lambda: ros.status()["poses_received"] == "1001", what="all poses received during the frame")
    assert ros.status()["busy"] == "true"
    gate.set()
    wait_for(lambda: len(ros.images) == 2, what="the frame in flight and the newest pose")
    time.sleep(0.2)
    status = ros.status()
    assert [stamp_to_ns(i.header.stamp) for i in ros.images] == [1, 1001]
    assert status["poses_dropped"] == "999" and status["frames_published"] == "2"
    assert float(status["drop_rate"]) == pytest.approx(999 / 1001, abs=1e-4)


def test_replay_mode_simulates_every_pose_in_order(ros):
    ros.start(FakeSimulator(delay_s=0.002), mode="replay")
    stamps = list(range(1000, 1060))
    for s in stamps:
        ros.send(s)
    wait_for(lambda: len(ros.images) == len(stamps), what="every pose's image")
    assert [stamp_to_ns(i.header.stamp) for i in ros.images] == stamps
    assert ros.status()["poses_dropped"] == "0"


def test_recording_holds_what_was_published_and_closes_valid(ros, tmp_path):
    out = tmp_path / "rec.mcap"
    ros.start(mode="replay", record=str(out))
    for k in range(5):
        ros.send(10 + k, position=(0.001 * k, 0.0, -0.001))
    ros.send(9, position=(0.0, 0.0, -0.001))  # backwards: rejected, still recorded as input
    wait_for(lambda: len(ros.images) == 5)
    ros.node.destroy_node()
    ros.node = None
    rec = read_recording(out)
    assert not rec.truncated
    images = [m.msg for m in rec.messages if m.topic == "/us/bmode"]
    poses = [m.msg for m in rec.messages if m.topic == "/probe/pose"]
    assert len(poses) == 6 and [stamp_to_ns(p.header.stamp) for p in poses][-1] == 9
    assert [stamp_to_ns(i.header.stamp) for i in images] == [stamp_to_ns(i.header.stamp) for i in ros.images]
    for got, sent in zip(images, ros.images):
        assert np.array_equal(image_array(got), image_array(sent))
    assert any(m.topic == "/diagnostics" for m in rec.messages)
    assert rec.metadata["deformus"]["scene_name"] == "vessel_phantom"
    assert rec.metadata["image_geometry"]["image.pixel_spacing_m"] == "[0.001, 0.001]"


class RecordingSimulator:
    """The real pipeline (preview preset), keeping every envelope it produced."""

    def __init__(self, scene, preset):
        from deformus_ros.pipeline import Simulator
        self.simulator = Simulator(scene, preset)
        self.envelopes = []

    def prepare(self):
        return self.simulator.prepare()

    def simulate(self, pose):
        frame = self.simulator.simulate(pose)
        self.envelopes.append(frame.envelope)
        return frame


def test_random_poses_never_crash_or_give_nan_pixels(ros, scene):
    """Property: whatever arrives, the node keeps going; every accepted pose gives a finite image."""
    sim = RecordingSimulator(scene, "preview")
    sim.prepare()  # JIT compile and FEM precompute (cold in CI) before the node's start-up timeout runs
    ros.start(sim, mode="replay")
    near = st.floats(-0.035, 0.035, allow_nan=False)  # over the phantom
    depth = st.floats(-0.006, 0.01, allow_nan=False)  # above it, touching, or indenting up to 6 mm
    anything = st.one_of(near, st.floats(allow_nan=True, allow_infinity=True))
    near_down = (st.tuples(st.floats(-0.3, 0.3), st.floats(0.7, 1), st.floats(-0.3, 0.3), st.floats(-0.3, 0.3))
                 .map(lambda q: tuple(v / math.sqrt(sum(w * w for w in q)) for v in q)))
    # Half the orientations are valid and point into the tissue, so that many poses reach the pipeline.
    quat = st.one_of(near_down, near_down, st.tuples(*[st.floats(-1, 1)] * 4), st.tuples(*[anything] * 4))
    stamp = [0]

    @settings(max_examples=40, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)
    @given(position=st.tuples(near, near, st.one_of(depth, depth, anything)), q=quat)
    def check(position, q):
        stamp[0] += 1
        before = dict(ros.status())
        ros.send(stamp[0], position=position, q=q)
        wait_for(lambda: int(ros.status()["poses_received"]) == int(before["poses_received"]) + 1, timeout=30)
        wait_for(lambda: int(ros.status()["frames_published"]) + int(ros.status()["poses_rejected"])
                 == int(before["frames_published"]) + int(before["poses_rejected"]) + 1, timeout=30)
        assert ros.status()["frames_failed"] == "0"

    check()
    assert all(np.all(np.isfinite(e)) for e in sim.envelopes)
    assert len(sim.envelopes) == int(ros.status()["frames_published"]) > 5


# --------------------------------------------------------------------------------------------- cross-process
VIEWER = r"""
import json, sys, time
import rclpy
from geometry_msgs.msg import PoseStamped
from sensor_msgs.msg import Image
from rclpy.qos import QoSProfile, ReliabilityPolicy
from deformus_ros.recording import pose_message, stamp_to_ns
n_poses = int(sys.argv[1])
rclpy.init()
node = rclpy.create_node("viewer")
qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
stamps = []
sub = node.create_subscription(Image, "/us/bmode", lambda m: stamps.append(stamp_to_ns(m.header.stamp)), qos)
pub = node.create_publisher(PoseStamped, "/probe/pose", qos)
deadline = time.monotonic() + 30
while (pub.get_subscription_count() == 0 or sub.get_publisher_count() == 0) and time.monotonic() < deadline:
    rclpy.spin_once(node, timeout_sec=0.05)
t0 = time.time_ns()
for i in range(n_poses):
    pub.publish(pose_message(t0 + i * 33_000_000, "tracker", (0.001 * i, 0.0, -0.001), (0.0, 1.0, 0.0, 0.0)))
    end = time.monotonic() + 1 / 30
    while time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.005)
quiet = time.monotonic()
while time.monotonic() - quiet < 1.5 and time.monotonic() < deadline + 30:
    count = len(stamps)
    rclpy.spin_once(node, timeout_sec=0.05)
    if len(stamps) != count:
        quiet = time.monotonic()
print(json.dumps({"stamps": stamps}), flush=True)
"""


def _ros_env(tmp_path: Path) -> dict:
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=str(random.randint(1, 100)),
               PYTHONPATH=os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")]),
               ROS_LOG_DIR=str(tmp_path / "log"))
    return env


def _run_node_and_viewer(tmp_path: Path, out: Path, n_poses: int):
    env = _ros_env(tmp_path)
    node_script = Path(sys.executable).parent / "deformus_node"
    node = subprocess.Popen([str(node_script), "--record", str(out), "--ros-args",
                             "-p", "simulator:=test_node:FakeSimulator", "-p", "diagnostics_period_s:=0.2",
                             # reliable: the first poses of a writer that matched before we did still arrive
                             "-p", "pose_qos:=reliable"],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    viewer = subprocess.run([sys.executable, "-c", VIEWER, str(n_poses)], env=env, capture_output=True,
                            text=True, timeout=90)
    assert viewer.returncode == 0, viewer.stderr
    return node, json.loads(viewer.stdout.strip().splitlines()[-1])["stamps"]


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_console_script_node_serves_another_process_and_signals_leave_a_readable_bag(tmp_path, sig):
    out = tmp_path / "live.mcap"
    node, received = _run_node_and_viewer(tmp_path, out, n_poses=15)
    try:
        assert len(received) >= 10, f"only {len(received)} images reached the viewer"
        assert received == sorted(received)
        node.send_signal(sig)
        log = node.communicate(timeout=30)[0]
    finally:
        if node.poll() is None:
            node.kill()
    if sig == signal.SIGTERM:
        assert node.returncode == 0, log
        rec = read_recording(out)
        assert not rec.truncated
    else:
        # a SIGKILL leaves no summary: the reader recovers every flushed chunk, `recover` rewrites the file
        rec = read_recording(out)
        assert rec.truncated and ("ends inside a record" in rec.problem or "no footer" in rec.problem)
        fixed = tmp_path / "fixed.mcap"
        recover(out, fixed)
        assert not read_recording(fixed).truncated
        from rosbags.highlevel import AnyReader
        with AnyReader([fixed]) as reader:
            assert sum(c.msgcount for c in reader.connections if c.topic == "/us/bmode") == len(
                [m for m in rec.messages if m.topic == "/us/bmode"])
    recorded = [stamp_to_ns(m.msg.header.stamp) for m in rec.messages if m.topic == "/us/bmode"]
    assert set(received) <= set(recorded), "an image that was published is missing from the recording"
    assert len([m for m in rec.messages if m.topic == "/probe/pose"]) == 15


def test_real_simulator_preview_preset(ros):
    """With the real pipeline, which the node runs as two stages (mechanics, then imaging)."""
    from deformus_ros.pipeline import Simulator
    node = DeformusNode(simulator_factory=Simulator, context=ros.ctx, parameter_overrides=[
        Parameter("preset", value="preview"), Parameter("mode", value="replay")])
    ros.node = node
    ros.executor.add_node(node)
    wait_for(lambda: ros.pub.get_subscription_count() and ros.image_sub.get_publisher_count())
    wait_for(lambda: node._state != "starting", timeout=300, what="the simulator to build")
    assert node._state == "running", node._last_problem
    depths = (-0.002, 0.005, -0.001, -0.003, 0.002, -0.0015)  # in the tissue, or above it: no contact
    for stamp, z in enumerate(depths, start=5):
        ros.send(stamp, position=(0.0, 0.0, z))
    wait_for(lambda: len(ros.images) == len(depths), timeout=120, what="the real frames")
    # Replay through the two-stage pipeline: every pose, in order.
    assert [stamp_to_ns(m.header.stamp) for m in ros.images] == list(range(5, 5 + len(depths)))
    status = ros.status()
    assert status["frames_failed"] == "0" and "imaging" in status["stages"]
    width, height = node.get_parameter("image.width").value, node.get_parameter("image.height").value
    assert (ros.images[0].width, ros.images[0].height) == (width, height)
    assert np.ptp(image_array(ros.images[0])) > 0  # speckle, not a flat image
