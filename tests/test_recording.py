"""MCAP recording: rosbag2 compatibility (read back with rosbags and mcap_ros2), truncation and foreign files."""
from __future__ import annotations

import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from visualization_msgs.msg import Marker, MarkerArray

from deformus_ros.recording import (McapRecorder, RecordingError, diagnostics_message, image_message,
                                    message_definition, pose_message, read_poses, read_recording, recover)

FRAME = SimpleNamespace(
    bmode=(np.arange(20 * 30) % 251).astype(np.uint8).reshape(20, 30), stages=("backprojection", "contact"),
    stage_seconds={"backprojection": 0.001, "contact": 0.002, "imaging.das": 0.0005}, indentation_m=0.002,
    contact_force_n=np.array([0.1, 0.0, 1.5]), contact_torque_n_m=np.array([0.0, 0.01, 0.0]), contact_area_m2=1.2e-4,
    max_displacement_m=0.0021, pose=SimpleNamespace(rotation=np.diag([1.0, -1.0, -1.0])))


def _write(path: Path, n: int = 12) -> None:
    with McapRecorder(path, {"seed": 7, "scene": {"name": "vessel_phantom", "content_hash": "abc"}},
                      chunk_size=4096) as rec:
        for i in range(n):
            t = 1_000_000_000 + i * 33_000_000
            rec.write("/probe/pose", pose_message(t, "tracker", (0.001 * i, 0.0, -0.002), (0.0, 1.0, 0.0, 0.0)), t)
            rec.write("/us/bmode", image_message(FRAME, t), t + 1000)
            rec.write("/diagnostics", diagnostics_message(t, FRAME, rejected=i), t + 2000)
            rec.write("/us/markers", MarkerArray(markers=[Marker(id=i, ns="probe")]), t + 3000)


@pytest.fixture
def bag(tmp_path) -> Path:
    path = tmp_path / "run.mcap"
    _write(path)
    return path


def test_rosbag2_profile_schemas_qos_statistics_and_metadata(bag):
    with open(bag, "rb") as f:
        reader = make_reader(f)
        header, summary = reader.get_header(), reader.get_summary()
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    assert header.profile == "ros2"
    assert summary.statistics.message_count == 48 and summary.statistics.channel_count == 4
    schemas = {s.name: s for s in summary.schemas.values()}
    assert set(schemas) == {"geometry_msgs/msg/PoseStamped", "sensor_msgs/msg/Image",
                            "diagnostic_msgs/msg/DiagnosticArray", "visualization_msgs/msg/MarkerArray"}
    text = schemas["visualization_msgs/msg/MarkerArray"].data.decode()
    assert all(s.encoding == "ros2msg" for s in schemas.values())
    deps = [line[5:] for line in text.splitlines() if line.startswith("MSG: ")]
    assert len(deps) == len(set(deps)) and "/msg/" not in "".join(deps)  # Foxglove rejects MSG: pkg/msg/T
    assert {"visualization_msgs/Marker", "std_msgs/Header", "geometry_msgs/Pose", "std_msgs/ColorRGBA",
            "sensor_msgs/CompressedImage", "builtin_interfaces/Duration"} <= set(deps)
    for channel in summary.channels.values():
        assert channel.message_encoding == "cdr"
        qos = yaml.safe_load(channel.metadata["offered_qos_profiles"])
        assert qos[0]["reliability"] == "reliable" and qos[0]["history"] == "keep_last"
    assert metadata["deformus"]["seed"] == "7" and metadata["deformus"]["deformus_ros_version"]
    assert metadata["scene"] == {"name": "vessel_phantom", "content_hash": "abc"}
    bag_info = yaml.safe_load(metadata["rosbag2"]["serialized_metadata"])
    assert bag_info["version"] == 9 and bag_info["message_count"] == 48


def test_rosbags_and_mcap_ros2_decode_the_same_messages(bag):
    from mcap_ros2.reader import read_ros2_messages
    from rosbags.highlevel import AnyReader
    ours = read_recording(bag).messages
    with AnyReader([bag]) as reader:
        theirs = [(c.topic, t, reader.deserialize(raw, c.msgtype)) for c, t, raw in reader.messages()]
    other = [(m.channel.topic, m.log_time_ns, m.ros_msg) for m in read_ros2_messages(str(bag))]
    assert [(m.topic, m.log_time_ns) for m in ours] == [t[:2] for t in theirs] == [o[:2] for o in other]
    for mine, (_, _, rb), (_, _, mr) in zip(ours, theirs, other):
        if mine.topic == "/us/bmode":
            assert bytes(mine.msg.data) == bytes(rb.data) == bytes(mr.data) == FRAME.bmode.tobytes()
            assert (rb.encoding, rb.width, rb.height, rb.header.frame_id) == ("mono8", 30, 20, "us_probe")
            assert mr.header.stamp.sec == mine.msg.header.stamp.sec
        elif mine.topic == "/probe/pose":
            assert rb.pose.position.x == mr.pose.position.x == mine.msg.pose.position.x
            assert rb.pose.orientation.x == mr.pose.orientation.x == 1.0
        elif mine.topic == "/diagnostics":
            values = {kv.key: kv.value for kv in rb.status[0].values}
            assert values["stages"] == "backprojection,contact" and values["stage_s.contact"] == "0.002000"
            assert values["contact_force_n"] == "0.1 0 1.5"
            assert [kv.key for kv in mr.status[0].values] == list(values)
        else:
            assert rb.markers[0].ns == mr.markers[0].ns == "probe"


def test_read_poses(bag):
    poses = read_poses(bag)
    assert len(poses) == 12
    stamp, frame_id, values = poses[3]
    assert (stamp, frame_id) == (1_099_000_000, "tracker")
    assert values == pytest.approx((0.003, 0.0, -0.002, 0.0, 1.0, 0.0, 0.0))


def test_truncated_file_recovers_the_flushed_prefix(bag, tmp_path, capsys):
    data = bag.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    poses = read_poses(cut)
    assert 0 < len(poses) < 12
    assert poses == read_poses(bag)[: len(poses)]
    assert "truncated" in capsys.readouterr().err
    fixed = tmp_path / "fixed.mcap"
    recover(cut, fixed)
    from rosbags.highlevel import AnyReader
    with AnyReader([fixed]) as reader:
        assert sum(c.msgcount for c in reader.connections if c.topic == "/probe/pose") == len(poses)
    assert not read_recording(fixed).truncated


def test_what_was_flushed_survives_a_writer_that_never_closes(tmp_path):
    """SIGKILL in miniature: copy the file while the recorder is still open, after flush()."""
    path, copy = tmp_path / "open.mcap", tmp_path / "killed.mcap"
    rec = McapRecorder(path, {}, chunk_size=10 ** 9, flush_interval_s=3600)
    for i in range(5):
        rec.write("/probe/pose", pose_message(i, "tracker", (0, 0, 0), (0, 1, 0, 0)), i)
    rec.flush()
    rec.write("/probe/pose", pose_message(99, "tracker", (0, 0, 0), (0, 1, 0, 0)), 99)  # still in memory
    shutil.copy(path, copy)
    rec.close()
    got = read_recording(copy)
    assert got.truncated and "no footer" in got.problem
    assert [m.log_time_ns for m in got.messages] == [0, 1, 2, 3, 4]
    assert len(read_poses(path)) == 6


@pytest.mark.parametrize("content, expected", [
    (b"", "not an MCAP file"),
    (b"P\x00\x00\x00", "not an MCAP file"),
    (b"\x89MCAP0\r\n", "no MCAP header"),
])
def test_foreign_or_empty_file_is_a_clear_error(tmp_path, content, expected):
    path = tmp_path / "x.mcap"
    path.write_bytes(content)
    with pytest.raises(RecordingError, match=expected) as err:
        read_poses(path)
    assert str(path) in str(err.value)


def test_mcap_of_another_profile_or_without_poses_is_rejected(tmp_path):
    from mcap.writer import Writer
    other = tmp_path / "json.mcap"
    with open(other, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="someone else")
        schema = w.register_schema("Thing", "jsonschema", b"{}")
        channel = w.register_channel("/thing", "json", schema)
        w.add_message(channel, 0, b"{}", 0)
        w.finish()
    with pytest.raises(RecordingError, match="profile is '', expected 'ros2'"):
        read_poses(other)
    images_only = tmp_path / "images.mcap"
    with McapRecorder(images_only, {}) as rec:
        rec.write("/us/bmode", image_message(FRAME, 5), 5)
    with pytest.raises(RecordingError, match=r"no topic /probe/pose .*/us/bmode \(sensor_msgs/msg/Image\)"):
        read_poses(images_only)
    with pytest.raises(RecordingError, match="has type sensor_msgs/msg/Image"):
        read_poses(images_only, topic="/us/bmode")


def test_message_definition_is_the_msg_file_with_dependencies_once():
    from sensor_msgs.msg import Image
    text = message_definition(Image)
    assert text.startswith("# This message contains an uncompressed image")
    assert text.count("MSG: std_msgs/Header") == 1 and text.count("MSG: builtin_interfaces/Time") == 1
    assert "=" * 80 + "\nMSG: std_msgs/Header\n" in text


def test_probe_wrench_is_the_tissue_reaction_in_the_probe_frame():
    from deformus_ros.pose import tilted_pose_mm
    from deformus_ros.recording import probe_wrench, wrench_message
    pose = tilted_pose_mm((0.0, 0.0, -2.0), tilt_about_elevation_deg=30.0, yaw_deg=10.0)
    push = np.array([0.3, -0.1, -2.0])  # the probe on the tissue, phantom frame: mostly down
    torque = np.array([0.001, 0.004, -0.0005])
    frame = SimpleNamespace(pose=pose, contact_force_n=push, contact_torque_n_m=torque)
    force_probe, torque_probe = probe_wrench(frame)
    np.testing.assert_allclose(pose.rotation @ force_probe, -push, atol=1e-15)  # back in the phantom frame
    np.testing.assert_allclose(pose.rotation @ torque_probe, -torque, atol=1e-15)
    assert force_probe[2] < 0  # pushed back against the beam
    msg = wrench_message(frame, 123, "us_probe")
    assert (msg.header.frame_id, msg.header.stamp.nanosec) == ("us_probe", 123)
    assert msg.wrench.force.z == force_probe[2] and msg.wrench.torque.y == torque_probe[1]
    out_of_contact = probe_wrench(SimpleNamespace(pose=pose, contact_force_n=None, contact_torque_n_m=None))
    assert all(np.array_equal(v, np.zeros(3)) for v in out_of_contact)
