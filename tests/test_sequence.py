"""`deformus simulate`: every pose in order, a bad pose reported and skipped, the MCAP readable and replayable."""
import subprocess
import sys

import numpy as np
import pytest

from deformus_ros.recording import image_array, read_recording
from deformus_ros.scene import load_scene
from deformus_ros.sequence import simulate_sequence
from deformus_ros.trajectory import StampedPose, read_trajectory


def _pose(i, z_mm, q=(0.0, 1.0, 0.0, 0.0)):
    return StampedPose(int(1e9 + i * 5e7), "tracker", (i * 0.5e-3, 0.0, z_mm * 1e-3), q, f"pose {i}")


@pytest.fixture(scope="module")
def recorded(tmp_path_factory, scene_path):
    scene = load_scene(scene_path)
    poses = [_pose(0, 1.0), _pose(1, -1.0), _pose(2, -1.5, (float("nan"), 1, 0, 0)), _pose(3, -2.0)]
    out = tmp_path_factory.mktemp("seq") / "run.mcap"
    result = simulate_sequence(scene, poses, out, preset="preview")
    return scene, poses, out, result


def test_every_good_pose_becomes_a_frame_and_the_bad_one_is_reported(recorded):
    scene, poses, out, result = recorded
    assert result.stamps_ns == [poses[i].stamp_ns for i in (0, 1, 3)]
    assert len(result.rejected) == 1 and "pose 2" in result.rejected[0] and "NaN" in result.rejected[0]
    assert "contact" not in result.frames[0].stages and "contact" in result.frames[1].stages


def test_the_mcap_holds_poses_in_images_out_with_equal_stamps(recorded):
    scene, poses, out, result = recorded
    rec = read_recording(out)
    assert rec.profile == "ros2" and not rec.truncated
    by_topic = {}
    for m in rec.messages:
        by_topic.setdefault(m.topic, []).append(m.msg)
    assert len(by_topic["/probe/pose"]) == 4 and len(by_topic["/us/bmode"]) == 3
    image_stamps = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in by_topic["/us/bmode"]]
    assert image_stamps == result.stamps_ns
    for msg, frame in zip(by_topic["/us/bmode"], result.frames):
        assert msg.encoding == "mono8" and msg.header.frame_id == "us_probe"
        np.testing.assert_array_equal(image_array(msg), frame.bmode)
    assert rec.metadata["scene"]["content_hash"] == scene.content_hash


def test_simulating_the_recorded_mcap_again_gives_the_same_frames(recorded, tmp_path, scene_path):
    scene, poses, out, result = recorded
    replayed = read_trajectory(out)
    assert [p.stamp_ns for p in replayed] == [p.stamp_ns for p in poses]
    again = simulate_sequence(scene, replayed, None, preset="preview")
    for a, b in zip(again.frames, result.frames):
        np.testing.assert_array_equal(a.bmode, b.bmode)


def test_cli_simulate_from_csv(tmp_path, scene_path):
    csv = tmp_path / "t.csv"
    csv.write_text("stamp_s,x_mm,y_mm,z_mm,qw,qx,qy,qz\n0,0,0,1,0,1,0,0\n0.1,0,0,-1,0,1,0,0\n")
    run = subprocess.run([sys.executable, "-m", "deformus_ros.cli", "simulate", "--scene", str(scene_path),
                          "--trajectory", str(csv), "--out", str(tmp_path / "o.mcap"), "--preset", "preview",
                          "--gif", str(tmp_path / "o.gif")], capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr
    assert "2 frames written" in run.stdout and (tmp_path / "o.gif").stat().st_size > 0
    missing = subprocess.run([sys.executable, "-m", "deformus_ros.cli", "simulate", "--trajectory",
                              str(tmp_path / "none.yaml"), "--out", str(tmp_path / "x.mcap")],
                             capture_output=True, text=True)
    assert missing.returncode == 2 and "none.yaml: trajectory file not found" in missing.stderr
