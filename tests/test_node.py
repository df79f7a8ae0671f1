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
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseStamped, WrenchStamped
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rcl_interfaces.msg import ParameterType
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image
from visualization_msgs.msg import MarkerArray

from deformus_ros.node import DeformusNode
from deformus_ros.recording import image_array, pose_message, read_recording, recover, stamp_to_ns

DOWN = (0.0, 1.0, 0.0, 0.0)  # untilted probe, beam along -z of the phantom
TESTS = Path(__file__).resolve().parent


class FakeSimulator:
    """deform/render whose frame depends on every pose value, so an unchecked NaN would show in the envelope.
    `gate`/`delay_s` hold the mechanics stage."""

    def __init__(self, scene=None, preset=None, gate: threading.Event | None = None, delay_s: float = 0.0,
                 extra_stages: dict | None = None):
        self.scene, self.preset = scene, preset
        self.gate, self.delay_s, self.envelopes = gate, delay_s, []
        self.extra_stages = extra_stages or {}
        self.x_m = (np.arange(30) + 0.5) * 1e-3 - 15e-3
        self.z_m = (np.arange(20) + 0.5) * 1e-3

    def deform(self, pose):
        if self.gate is not None:
            self.gate.wait(10)
        if self.delay_s:
            time.sleep(self.delay_s)
        return SimpleNamespace(pose=pose, depth=max(0.0, -float(pose.position_m[2])))

    def render(self, deformation):
        pose, depth = deformation.pose, deformation.depth
        envelope = (np.outer(np.exp(-self.z_m * 50), np.ones(30)) * (1 + np.tanh(pose.rotation.sum()))
                    + depth).astype(np.float32)
        self.envelopes.append(envelope)
        bmode = np.clip(envelope / max(float(envelope.max()), 1e-12) * 255, 0, 255).astype(np.uint8)
        bmode[0, 0] = int(round(pose.position_m[0] * 1e3)) % 256  # tells the frames apart
        touching = depth > 0
        return SimpleNamespace(
            bmode=bmode, envelope=envelope, x_m=self.x_m, z_m=self.z_m, stages=("backprojection", "imaging"),
            stage_seconds={"backprojection": 1e-4, **self.extra_stages, "imaging": 2e-3, "imaging.das": 1e-3},
            indentation_m=depth, contact_force_n=np.array([0.01, 0.0, -40.0 * depth]) if touching else None,
            contact_torque_n_m=np.array([0.0, 0.002, 0.0]) if touching else None,
            contact_area_m2=1e-4 if touching else 0.0, max_displacement_m=depth, pose=pose,
            displacement_at=(lambda pts: np.tile([0.0, 0.0, -depth], (len(pts), 1))) if touching else None)


class Harness:
    """A context, an executor thread, and a `probe` node that plays tracker and viewer."""

    def __init__(self):
        self.ctx = Context()
        rclpy.init(context=self.ctx)
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.probe = rclpy.create_node("probe", context=self.ctx)
        qos = QoSProfile(depth=2000, reliability=ReliabilityPolicy.RELIABLE)
        self.pub = self.probe.create_publisher(PoseStamped, "/probe/pose", qos)
        self.images, self.diagnostics, self.markers, self.wrenches = [], [], [], []
        self.image_sub = self.probe.create_subscription(Image, "/us/bmode", self.images.append, qos)
        self.probe.create_subscription(DiagnosticArray, "/diagnostics", self.diagnostics.append, 100)
        self.probe.create_subscription(MarkerArray, "/us/markers", self.markers.append, qos)
        self.probe.create_subscription(WrenchStamped, "/probe/wrench", self.wrenches.append, qos)
        self.executor.add_node(self.probe)
        self.node = None
        self.presets, self.scenes = [], []
        self.thread = threading.Thread(target=self.executor.spin, daemon=True)
        self.thread.start()

    def start(self, simulator=None, **params) -> DeformusNode:
        self.simulator = simulator or FakeSimulator()

        def factory(scene, preset):
            self.presets.append(preset)
            self.scenes.append(scene)
            return self.simulator

        self.node = DeformusNode(simulator_factory=factory, context=self.ctx,
                                 parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])
        self.executor.add_node(self.node)
        wait_for(lambda: self.pub.get_subscription_count() and self.image_sub.get_publisher_count())
        wait_for(lambda: self.node.state == "running")
        return self.node

    def send(self, stamp_ns, position=(0.0, 0.0, -0.001), q=DOWN, frame_id="tracker"):
        self.pub.publish(pose_message(stamp_ns, frame_id, position, q))

    def status(self) -> dict[str, str]:
        return {kv.key: kv.value for kv in self.node.diagnostics().status[0].values}

    def level_and_message(self):
        status = self.node.diagnostics().status[0]
        return status.level, status.message

    def stop_node(self):
        self.executor.remove_node(self.node)
        self.node.destroy_node()
        self.node = None

    def close(self):
        if self.node is not None:
            self.stop_node()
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
def test_image_wrench_and_markers_have_the_pose_stamp_frames_and_pixel_geometry(ros):
    node = ros.start()
    assert ros.presets == ["preview"]  # realtime mode defaults to the preview preset
    ros.send(1_234_567_891, position=(0.007, 0.0, -0.002))
    wait_for(lambda: ros.images and ros.markers and ros.wrenches, what="an image, markers and a wrench")
    assert node.wait_idle(5)
    img = ros.images[0]
    assert stamp_to_ns(img.header.stamp) == 1_234_567_891
    assert (img.header.frame_id, img.encoding, img.height, img.width, img.step) == ("us_probe", "mono8", 20, 30, 30)
    assert image_array(img)[0, 0] == 7
    # the wrench the tissue exerts on the probe, in us_probe: the probe (beam down) pressed 0.08 N into the
    # tissue, so the tissue pushes it back against its beam (-z of us_probe); probe x = phantom x, y = -y
    wrench = ros.wrenches[0]
    assert stamp_to_ns(wrench.header.stamp) == 1_234_567_891 and wrench.header.frame_id == "us_probe"
    f, t = wrench.wrench.force, wrench.wrench.torque
    assert (f.x, f.y, f.z) == pytest.approx((-0.01, 0.0, -0.08))
    assert (t.x, t.y, t.z) == pytest.approx((0.0, 0.002, 0.0))
    # the pixel grid reaches consumers as read-only parameters, and in every diagnostics message
    assert node.get_parameter("image.pixel_spacing_m").value == pytest.approx([1e-3, 1e-3])
    assert node.get_parameter("image.origin_m").value == pytest.approx([-14.5e-3, 0.5e-3])
    assert not node.set_parameters([Parameter("image.width", value=3)])[0].successful
    diag = ros.status()
    assert diag["stages"] == "backprojection,imaging" and diag["preset"] == "preview"
    assert float(diag["stage_s.imaging"]) == pytest.approx(2e-3)
    assert diag["wrench.force_n"] == "-0.01 0 -0.08"
    assert diag["image.pixel_spacing_m"] == "0.001 0.001" and diag["image.width"] == "30"
    assert diag["frames_published"] == "1" and diag["poses_rejected"] == "0"
    # markers: the probe body, and the vessel rings moved by the frame's displacement field
    probe, wall = ros.markers[0].markers[:2]
    assert probe.header.frame_id == "phantom" and probe.pose.position.z > 0  # body rises above the face
    zs = np.array([p.z for p in wall.points])
    assert zs.max() == pytest.approx(-0.012 + 0.003 - 0.002, abs=1e-6)  # vessel top, pushed down 2 mm
    # out of contact the wrench is published all the same, and is zero
    ros.send(1_300_000_000, position=(0.0, 0.0, 0.003))
    wait_for(lambda: len(ros.wrenches) == 2)
    f, t = ros.wrenches[1].wrench.force, ros.wrenches[1].wrench.torque
    assert (f.x, f.y, f.z, t.x, t.y, t.z) == (0.0,) * 6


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
    ros.start(diagnostics_period_s=60.0)  # one diagnostics period covers the test
    ros.send(10, **bad)
    wait_for(lambda: ros.status()["poses_rejected"] == "1", what="the rejection")
    assert ros.status()[f"rejected.{reason}"] == "1"
    level, message = ros.level_and_message()
    assert level == DiagnosticStatus.WARN and f"1 rejected ({reason})" in message
    ros.send(20)
    wait_for(lambda: len(ros.images) == 1, what="an image after the bad pose")
    assert stamp_to_ns(ros.images[0].header.stamp) == 20


def test_stamp_going_backwards_is_rejected(ros):
    ros.start(mode="replay", diagnostics_period_s=60.0)
    for stamp in (100, 300, 200, 400):
        ros.send(stamp)
    wait_for(lambda: len(ros.images) == 3)
    assert [stamp_to_ns(i.header.stamp) for i in ros.images] == [100, 300, 400]
    assert ros.status()["rejected.stamp_backwards"] == "1"
    assert "earlier than the previous" in ros.level_and_message()[1]


def test_poses_in_the_phantom_frame_are_not_transformed(ros):
    ros.start(mode="replay", tracker_to_phantom=[0.0, 0.0, -0.003, 1.0, 0.0, 0.0, 0.0])
    ros.send(1, position=(0.0, 0.0, 0.0), frame_id="tracker")  # 3 mm below the tracker origin
    ros.send(2, position=(0.0, 0.0, 0.0), frame_id="phantom")  # exactly what it says
    wait_for(lambda: len(ros.images) == 2)
    depths = [float(e[0, 0] - ros.simulator.envelopes[1][0, 0]) for e in ros.simulator.envelopes]
    assert depths == pytest.approx([0.003, 0.0], abs=1e-6)


def test_realtime_answers_while_computing_and_drops_all_but_newest(ros):
    gate = threading.Event()
    node = ros.start(FakeSimulator(gate=gate), diagnostics_period_s=60.0)  # one period covers the test
    ros.send(1)
    wait_for(lambda: node._scheduler.snapshot()["mechanics_busy_s"] is not None, what="the first frame to start")
    for i in range(1000):  # a burst well within one second
        ros.send(2 + i)
    # the executor thread keeps taking poses while the mechanics thread is stuck in deform(); a pose is
    # counted as received before it is checked and handed over, so wait for the hand-over of the last
    wait_for(lambda: node._scheduler.snapshot()["counts"]["accepted"] == 1001,
             what="all poses handed over during the frame")
    gate.set()
    wait_for(lambda: len(ros.images) == 2, what="the frame in flight and the newest pose")
    assert node.wait_idle(5)
    status = ros.status()
    assert [stamp_to_ns(i.header.stamp) for i in ros.images] == [1, 1001]
    assert status["poses_received"] == "1001"
    assert status["poses_dropped"] == "999" and status["frames_published"] == "2"
    assert float(status["drop_rate_total"]) == pytest.approx(999 / 1001, abs=1e-4)
    # drops are what realtime mode is for: OK, and shown as a rate
    level, message = ros.level_and_message()
    assert level == DiagnosticStatus.OK and "poses dropped (realtime: newest only)" in message


def test_replay_mode_simulates_every_pose_in_order(ros):
    ros.start(FakeSimulator(delay_s=0.002), mode="replay")
    stamps = list(range(1000, 1060))
    for s in stamps:
        ros.send(s)
    wait_for(lambda: len(ros.images) == len(stamps), what="every pose's image")
    assert [stamp_to_ns(i.header.stamp) for i in ros.images] == stamps
    assert ros.status()["poses_dropped"] == "0"


def test_levels_describe_the_current_period_and_rejection_logs_are_throttled(ros, capfd):
    import re
    node = ros.start(mode="replay", diagnostics_period_s=0.5)
    capfd.readouterr()
    for k in range(40):
        ros.send(10 + k, frame_id="map")
    wait_for(lambda: ros.status().get("rejected.frame_id") == "40", what="40 rejections")
    level, message = ros.level_and_message()
    assert level == DiagnosticStatus.WARN and "rejected (frame_id): pose: header.frame_id: got 'map'" in message
    ros.send(100)
    wait_for(lambda: len(ros.images) == 1)
    time.sleep(1.2)  # two periods: the rejections are history
    level, message = ros.level_and_message()
    assert level == DiagnosticStatus.OK and "map" not in message
    assert ros.status()["rejected.frame_id"] == "40"  # the totals stay
    # one line per period that saw rejections (the burst may straddle a period's end), the rest counted
    err = capfd.readouterr().err
    first_lines = err.count("pose rejected (frame_id)")
    summarised = sum(int(n) for n in re.findall(r"(\d+) more poses rejected \(frame_id\) in the last 0.5 s", err))
    assert first_lines in (1, 2) and first_lines + summarised == 40


def test_a_stalled_mechanics_stage_is_reported_while_it_lasts(ros):
    gate = threading.Event()
    node = ros.start(FakeSimulator(gate=gate, extra_stages={"contact_prepare": 2.5}))
    ros.send(1)
    wait_for(lambda: "mechanics busy" in ros.level_and_message()[1], timeout=5, what="the stall to show")
    assert ros.level_and_message()[0] == DiagnosticStatus.WARN
    assert float(ros.status()["mechanics_busy_s"]) >= 2.0
    gate.set()
    wait_for(lambda: ros.images)
    assert node.wait_idle(5)
    assert ros.status()["last_preparation"] == "contact_prepare 2.50 s"
    assert "mechanics busy" not in ros.level_and_message()[1]


def test_replay_reports_what_the_node_would_refuse():
    from deformus_ros.recording import RecordedMessage
    from deformus_ros.replay import would_be_rejected
    stamps, frames = (10, 30, 20, 40), ("tracker", "tracker", "tracker", "map")
    poses = [RecordedMessage("/probe/pose", i, pose_message(s, f, (0.0, 0.0, -0.001), DOWN))
             for i, (s, f) in enumerate(zip(stamps, frames))]
    lines = would_be_rejected(poses, {}, restamp=False)
    assert lines[0].startswith("1 of 4 poses would be rejected (frame_id)")
    assert lines[1].startswith("1 of 4 poses would be rejected (stamp_backwards); first: message 2: header.stamp")
    assert lines[2] == "stamps go backwards: use --restamp"
    assert would_be_rejected(poses, {"tracker_frame": "map", "phantom_frame": "tracker"}, restamp=True) == []


def test_a_failed_rebuild_warns_and_the_previous_simulator_keeps_serving(ros):
    def factory(scene, preset):
        if preset == "reference":
            raise RuntimeError("reference needs more memory")
        return FakeSimulator(scene, preset)

    node = DeformusNode(simulator_factory=factory, context=ros.ctx, parameter_overrides=[
        Parameter("mode", value="replay"), Parameter("diagnostics_period_s", value=60.0)])
    ros.node = node
    ros.executor.add_node(node)
    wait_for(lambda: node.state == "running")
    assert node.set_parameters([Parameter("preset", value="reference")])[0].successful
    wait_for(lambda: "the previous one keeps serving" in ros.level_and_message()[1], what="the failed rebuild")
    level, message = ros.level_and_message()
    assert level == DiagnosticStatus.WARN and "reference needs more memory" in message
    assert _frame_setting(ros, "frame.preset", 1) == "fast"


def test_a_simulator_that_cannot_be_built_is_an_error(ros):
    def broken(scene, preset):
        raise RuntimeError("no GPU here")

    node = DeformusNode(simulator_factory=broken, context=ros.ctx)
    ros.node = node
    wait_for(lambda: node.state == "failed")
    level, message = ros.level_and_message()
    assert level == DiagnosticStatus.ERROR and "no GPU here" in message


def test_recording_holds_what_was_published_and_closes_valid(ros, tmp_path):
    out = tmp_path / "rec.mcap"
    ros.start(mode="replay", record=str(out))
    for k in range(5):
        ros.send(10 + k, position=(0.001 * k, 0.0, -0.001))
    ros.send(9, position=(0.0, 0.0, -0.001))  # backwards: rejected, still recorded as input
    wait_for(lambda: len(ros.images) == 5 and len(ros.wrenches) == 5)
    ros.stop_node()
    rec = read_recording(out)
    assert not rec.truncated
    by_topic = {}
    for m in rec.messages:
        by_topic.setdefault(m.topic, []).append(m.msg)
    assert len(by_topic["/probe/pose"]) == 6 and stamp_to_ns(by_topic["/probe/pose"][-1].header.stamp) == 9
    assert [stamp_to_ns(i.header.stamp) for i in by_topic["/us/bmode"]] == [stamp_to_ns(i.header.stamp)
                                                                             for i in ros.images]
    for got, sent in zip(by_topic["/us/bmode"], ros.images):
        assert np.array_equal(image_array(got), image_array(sent))
    assert [w.wrench.force.z for w in by_topic["/probe/wrench"]] == [w.wrench.force.z for w in ros.wrenches]
    assert "/diagnostics" in by_topic
    assert rec.metadata["deformus"]["scene_name"] == "vessel_phantom"
    assert rec.metadata["deformus"]["preset"] == "fast"  # replay mode: the scene's preset
    assert rec.metadata["image_geometry"]["image.pixel_spacing_m"] == "[0.001, 0.001]"


def test_a_bad_record_path_or_a_typo_is_an_error_naming_the_parameter(ros, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(ValueError, match="parameter record: cannot write"):
        DeformusNode(simulator_factory=FakeSimulator, context=ros.ctx, node_name="bad_record",
                     parameter_overrides=[Parameter("record", value=str(blocker / "x.mcap"))])
    with pytest.raises(ValueError, match="unknown parameter 'presett' \\(did you mean 'preset'\\?\\)"):
        DeformusNode(simulator_factory=FakeSimulator, context=ros.ctx, node_name="typo",
                     parameter_overrides=[Parameter("presett", value="fast")])


def test_the_console_script_exits_2_for_a_misspelt_parameter(tmp_path):
    run = subprocess.run([str(Path(sys.executable).parent / "deformus_node"), "--ros-args", "-p", "presett:=fast"],
                         env=_ros_env(tmp_path), capture_output=True, text=True, timeout=60)
    assert run.returncode == 2 and "unknown parameter 'presett' (did you mean 'preset'?)" in run.stderr


def test_every_parameter_can_be_listed_and_read_in_one_request_from_another_node(ros):
    from rclpy.parameter_client import AsyncParameterClient
    node = ros.start()
    ros.send(1)
    wait_for(lambda: ros.images)  # image.* are declared too
    client = AsyncParameterClient(ros.probe, "deformus")
    assert client.wait_for_services(5)
    future = client.list_parameters()
    wait_for(future.done)
    names = list(future.result().result.names)
    assert {"scene_overrides", "tracker_to_phantom", "preset", "image.width", "effects.friction",
            "dynamic_range_db"} <= set(names)
    future = client.get_parameters(names)
    wait_for(future.done)
    values = future.result().values
    assert len(values) == len(names)
    got = dict(zip(names, values))
    assert got["scene_overrides"].type == ParameterType.PARAMETER_STRING_ARRAY
    assert list(got["tracker_to_phantom"].double_array_value) == []
    assert got["dynamic_range_db"].double_value == 40.0
    # a read-only parameter is refused through the service too, with the reason
    future = client.set_parameters([Parameter("mode", value="replay")])
    wait_for(future.done)
    assert not future.result().results[0].successful and "read-only" in future.result().results[0].reason
    assert node.mode == "realtime"


def _frame_setting(ros, key, stamp):
    ros.send(stamp)
    wait_for(lambda: ros.status().get("frame_stamp_s") == f"{stamp * 1e-9:.9f}", what=f"frame {stamp}")
    return ros.status()[key]


def test_runtime_parameters_are_validated_and_apply_from_the_next_frame(ros, tmp_path):
    out = tmp_path / "rec.mcap"
    node = ros.start(mode="replay", record=str(out))
    assert _frame_setting(ros, "frame.preset", 1) == "fast"

    def set_(**values):
        return [r for r in node.set_parameters([Parameter(k, value=v) for k, v in values.items()])]

    bad = set_(preset="nope")[0]
    assert not bad.successful and "parameter preset: got 'nope'" in bad.reason
    assert not set_(**{"effects.friction": "maybe"})[0].successful
    assert not set_(dynamic_range_db=500.0)[0].successful  # the scene's own validation, with its message
    assert not set_(image_topic="relative")[0].successful
    assert set_(preset="preview")[0].successful
    wait_for(lambda: ros.presets == ["fast", "preview"])
    wait_for(lambda: not node._scheduler.snapshot()["building"])
    assert _frame_setting(ros, "frame.preset", 2) == "preview"
    assert set_(dynamic_range_db=55.0)[0].successful
    wait_for(lambda: not node._scheduler.snapshot()["building"] and len(ros.presets) == 3)
    assert _frame_setting(ros, "frame.dynamic_range_db", 3) == "55"
    assert ros.scenes[-1].acquisition.dynamic_range_db == 55.0  # built with the changed scene
    assert set_(**{"effects.friction": "off"})[0].successful
    wait_for(lambda: len(ros.presets) == 4 and not node._scheduler.snapshot()["building"])
    assert ros.scenes[-1].effects["friction"] == "off"
    assert ros.scenes[-1].acquisition.dynamic_range_db == 55.0  # earlier changes stay
    # acceptance and output parameters change at once
    assert set_(tracker_to_phantom=[0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0])[0].successful
    assert not set_(tracker_to_phantom=[0.0, 0.0, 0.0, 2.0, 0.0, 0.0, 0.0])[0].successful  # not a unit quaternion
    assert set_(max_distance_m=0.001)[0].successful
    ros.send(4, position=(0.0, 0.0, 0.01))  # 10 mm above the phantom
    wait_for(lambda: ros.status().get("rejected.outside_phantom") == "1")
    renamed = []
    ros.probe.create_subscription(Image, "/us/renamed", renamed.append, 10)
    assert set_(image_topic="/us/renamed")[0].successful
    wait_for(lambda: ros.image_sub.get_publisher_count() == 0)
    ros.send(5)
    wait_for(lambda: renamed, what="an image on the renamed topic")
    before = len(ros.diagnostics)
    assert set_(diagnostics_period_s=0.1)[0].successful  # from 1 s
    time.sleep(1.0)
    assert len(ros.diagnostics) - before >= 5
    assert ros.status()["parameter_changes"] == "7"
    ros.stop_node()
    rec = read_recording(out)
    assert rec.metadata["parameter_change.1"]["preset"] == '"preview"'
    assert rec.metadata["parameter_change.4"]["tracker_to_phantom"] == "[0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]"
    assert any(m.topic == "/us/renamed" for m in rec.messages)


def test_scene_reload_keeps_serving_until_the_new_scene_is_ready(ros, tmp_path, scene_path):
    import shutil
    from std_srvs.srv import Trigger
    scene_file = tmp_path / "scene.yaml"
    shutil.copy(scene_path, scene_file)
    (tmp_path / "L11-5v.yaml").write_text((scene_path.parent.parent / "probes" / "L11-5v.yaml").read_text())
    scene_file.write_text(scene_file.read_text().replace("../probes/L11-5v.yaml", "L11-5v.yaml"))
    release = threading.Event()
    built = []

    def factory(scene, preset):
        if built:
            assert release.wait(20)  # a slow rebuild
        built.append(scene)
        return FakeSimulator(scene, preset)

    node = DeformusNode(simulator_factory=factory, context=ros.ctx, parameter_overrides=[
        Parameter("scene", value=str(scene_file)), Parameter("mode", value="replay")])
    ros.node = node
    ros.executor.add_node(node)
    wait_for(lambda: node.state == "running")
    first_hash = built[0].content_hash
    scene_file.write_text(scene_file.read_text().replace("seed: 20251", "seed: 7"))
    client = ros.probe.create_client(Trigger, "/deformus/reload_scene")
    assert client.wait_for_service(5)
    future = client.call_async(Trigger.Request())
    wait_for(future.done)
    assert future.result().success and "serves until it is ready" in future.result().message
    _frame_setting(ros, "frame.scene", 1)
    assert ros.status()["frame.scene"] == f"vessel_phantom ({first_hash})"  # old scene, still serving
    assert ros.status()["building"] == "true"
    release.set()
    wait_for(lambda: not node._scheduler.snapshot()["building"])
    assert built[1].seed == 7
    assert _frame_setting(ros, "frame.scene", 2) == f"vessel_phantom ({built[1].content_hash})"
    scene_file.write_text("name: [broken")
    future = client.call_async(Trigger.Request())
    wait_for(future.done)
    assert not future.result().success and str(scene_file) in future.result().message


def test_secant_force_steps_are_bounded_and_head_for_the_target():
    from deformus_ros.force_servo import next_depth_mm
    assert next_depth_mm([(0.0, 0.0)], 2.0, 1.0, 1.5) == 1.0  # first move: one step deeper
    assert next_depth_mm([(0.0, 0.0), (1.0, 0.0)], 2.0, 1.0, 1.5) == 2.0  # no contact yet: deeper still
    assert next_depth_mm([(1.0, 0.5), (2.0, 1.0)], 2.0, 1.0, 1.5) == 3.5  # secant: 4 mm, capped at 1.5
    assert next_depth_mm([(3.0, 1.5), (4.0, 2.5)], 2.0, 1.0, 1.5) == pytest.approx(3.5)  # overshoot: back


def test_closed_loop_reaches_2_n_through_the_node_topics_only(ros, scene_path):
    """A robot's force loop: poses out on /probe/pose, /probe/wrench in, until the probe presses 2 N."""
    from deformus_ros.force_servo import ForceServo
    from deformus_ros.pipeline import Simulator
    node = DeformusNode(simulator_factory=Simulator, context=ros.ctx, parameter_overrides=[
        Parameter("preset", value="preview"), Parameter("markers", value=False),
        Parameter("scene_overrides", value=["mesh.level=coarse"])])
    ros.node = node
    ros.executor.add_node(node)
    wait_for(lambda: node.state != "starting", timeout=300, what="the simulator to build")
    servo = ForceServo(ros.probe)
    assert servo.wait_for_node(10)
    result = servo.run(2.0, tolerance_n=0.05, max_steps=10)
    assert result.reached, result.steps
    assert abs(result.force_n - 2.0) <= 0.05 and 1.0 < result.depth_mm < 6.0
    forces = [f for _, f in result.steps]
    assert forces[0] == 0.0 and len(forces) <= 8


def test_node_serves_a_segmented_forearm(ros, scene_path):
    """A label-volume scene with a curved skin, through the node: pressed 2 mm into the top of the limb."""
    from deformus_ros.pipeline import Simulator
    node = DeformusNode(simulator_factory=Simulator, context=ros.ctx, parameter_overrides=[
        Parameter("scene", value=str(scene_path.parent / "forearm.yaml")), Parameter("preset", value="preview"),
        Parameter("scene_overrides", value=["mesh.level=coarse"])])
    ros.node = node
    ros.executor.add_node(node)
    wait_for(lambda: node.state == "running", timeout=300, what="the simulator to build")
    wait_for(lambda: ros.pub.get_subscription_count() and ros.image_sub.get_publisher_count())
    ros.send(1_000_000_000, position=(0.0, 0.0, -0.0026), frame_id="phantom")  # the skin there: z = -0.6 mm
    wait_for(lambda: ros.images and ros.wrenches, timeout=120, what="an image and a wrench")
    assert image_array(ros.images[0]).mean() > 10  # the coupled face images tissue
    assert ros.wrenches[0].wrench.force.z < -0.1  # the tissue pushes the probe back against its beam
    diag = ros.status()
    assert diag["scene"].startswith("forearm") and "contact" in diag["stages"].split(",")


class WebSocketClient:
    """The least of a WebSocket client (RFC 6455) that a Foxglove server talks to."""

    def __init__(self, port: int, subprotocol: str = "foxglove.sdk.v1"):
        import base64
        import socket
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=10)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall((f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
                           f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
                           f"Sec-WebSocket-Protocol: {subprotocol}\r\n\r\n").encode())
        self.buffer = b""
        while b"\r\n\r\n" not in self.buffer:
            self.buffer += self.sock.recv(4096)
        head, self.buffer = self.buffer.split(b"\r\n\r\n", 1)
        assert head.startswith(b"HTTP/1.1 101"), head

    def _read(self, n: int) -> bytes:
        while len(self.buffer) < n:
            chunk = self.sock.recv(65536)
            assert chunk, "connection closed"
            self.buffer += chunk
        out, self.buffer = self.buffer[:n], self.buffer[n:]
        return out

    def receive(self) -> tuple[int, bytes]:
        """(opcode, payload) of the next frame (server frames are not masked, not fragmented here)."""
        b0, b1 = self._read(2)
        n = b1 & 0x7F
        if n == 126:
            n = int.from_bytes(self._read(2), "big")
        elif n == 127:
            n = int.from_bytes(self._read(8), "big")
        return b0 & 0x0F, self._read(n)

    def send_text(self, text: str) -> None:
        data, mask = text.encode(), os.urandom(4)
        header = bytes([0x81]) + (bytes([0x80 | len(data)]) if len(data) < 126
                                  else bytes([0x80 | 126]) + len(data).to_bytes(2, "big"))
        self.sock.sendall(header + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(data)))


def test_live_view_serves_an_image_to_a_websocket_client(ros):
    node = ros.start(live_view=True, live_view_port=0)
    assert node.live_view.url.startswith("ws://127.0.0.1:")
    client = WebSocketClient(node.live_view.port)
    channels, deadline = {}, time.monotonic() + 10
    while "/us/bmode" not in channels and time.monotonic() < deadline:
        opcode, payload = client.receive()
        if opcode == 1:  # JSON: serverInfo, advertise
            msg = json.loads(payload)
            if msg.get("op") == "advertise":
                channels.update({c["topic"]: c for c in msg["channels"]})
    assert {"/us/bmode", "/us/markers", "/probe/wrench"} <= set(channels)
    assert channels["/us/bmode"]["schemaName"] == "foxglove.RawImage"
    client.send_text(json.dumps({"op": "subscribe", "subscriptions": [
        {"id": 7, "channelId": channels["/us/bmode"]["id"]}]}))
    time.sleep(0.3)  # the subscription reaches the server
    ros.send(1_500_000_000, position=(0.0, 0.0, -0.002))
    wait_for(lambda: ros.images)
    while True:
        opcode, payload = client.receive()
        if opcode == 2 and payload[0] == 1:  # binary message data: op, subscription id, log time, message
            assert int.from_bytes(payload[1:5], "little") == 7
            assert int.from_bytes(payload[5:13], "little") == 1_500_000_000
            assert len(payload) > 13 + 20 * 30 and bytes(image_array(ros.images[0])) in payload
            break


class PipelineRecorder:
    """The real pipeline (preview preset), keeping every envelope it rendered."""

    def __init__(self, scene, preset):
        from deformus_ros.pipeline import Simulator
        self.simulator = Simulator(scene, preset)
        self.envelopes = []

    def prepare(self):
        return self.simulator.prepare()

    def deform(self, pose):
        return self.simulator.deform(pose)

    def render(self, deformation):
        frame = self.simulator.render(deformation)
        self.envelopes.append(frame.envelope)
        return frame


def test_random_poses_never_crash_or_give_nan_pixels(ros, scene):
    """Property: whatever arrives, the node keeps going; every accepted pose gives a finite image."""
    sim = PipelineRecorder(scene, "preview")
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
from rcl_interfaces.msg import ParameterType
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
last_pose = t0 + (n_poses - 1) * 33_000_000
while last_pose not in stamps and time.monotonic() < deadline + 30:
    rclpy.spin_once(node, timeout_sec=0.05)
print(json.dumps({"stamps": stamps, "last_pose": last_pose}), flush=True)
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
    return node, json.loads(viewer.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_console_script_node_serves_another_process_and_signals_leave_a_readable_bag(tmp_path, sig):
    out = tmp_path / "live.mcap"
    node, viewed = _run_node_and_viewer(tmp_path, out, n_poses=15)
    received = viewed["stamps"]
    try:
        # Realtime mode drops the poses that arrive while a frame is being made, as many as the machine's
        # speed makes it: how many images come is not this test's business, but the newest pose is always
        # served, so the last one's image arrives.
        assert viewed["last_pose"] in received, f"{len(received)} images reached the viewer, not the last pose's"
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
    wait_for(lambda: node.state != "starting", timeout=300, what="the simulator to build")
    assert node.state == "running", ros.level_and_message()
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
