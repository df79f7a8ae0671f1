"""`deformus simulate`/`demo`: the node's acceptance rule, every pose in order, a bad pose reported and skipped,
the MCAP readable, replayable and with the node's metadata; exit codes; Ctrl-C."""
import signal
import subprocess
import sys
import time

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
    assert result.reasons == {"orientation": 1} and result.indices == [0, 1, 3]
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
    # the node's metadata: the deformus record, the pixel grid, image.* in every diagnostics message
    meta = rec.metadata["deformus"]
    assert (meta["scene_hash"], meta["preset"], meta["mode"]) == (scene.content_hash, "preview", "offline")
    spacing = rec.metadata["image_geometry"]["image.pixel_spacing_m"]
    assert [float(v) for v in spacing.strip("[]").split(",")] == pytest.approx([1e-4, 1e-4])
    diagnostics = [{kv.key: kv.value for kv in m.status[0].values} for m in by_topic["/diagnostics"]]
    assert len(diagnostics) == 4 and diagnostics[-1]["image.width"] == str(result.frames[0].bmode.shape[1])
    assert diagnostics[2]["rejected.orientation"] == "1" and "orientation" in diagnostics[2]["last_problem"]
    # the wrench on every frame: zero out of contact, pushing the probe back (-z of us_probe) in contact
    wrenches = [m.wrench.force.z for m in by_topic["/probe/wrench"]]
    assert wrenches[0] == 0.0 and wrenches[1] < 0 and wrenches[2] < wrenches[1]
    assert len(by_topic["/us/markers"]) == 3


def test_simulating_the_recorded_mcap_again_gives_the_same_frames(recorded, tmp_path, scene_path):
    scene, poses, out, result = recorded
    replayed = read_trajectory(out)
    assert [p.stamp_ns for p in replayed] == [p.stamp_ns for p in poses]
    again = simulate_sequence(scene, replayed, None, preset="preview")
    for a, b in zip(again.frames, result.frames):
        np.testing.assert_array_equal(a.bmode, b.bmode)


def test_the_node_rule_stamps_frames_and_transform(scene_path):
    """Stamps going backwards and unknown frames are refused; only tracker-frame poses are transformed."""
    scene = load_scene(scene_path, ["tracker_to_phantom.translation_mm=[0,0,-2]"])
    poses = [StampedPose(10, "tracker", (0.0, 0.0, 0.0), (0, 1, 0, 0), "a"),  # 2 mm deep once transformed
             StampedPose(20, "phantom", (0.0, 0.0, -0.002), (0, 1, 0, 0), "b"),  # the same pose, as it is
             StampedPose(15, "phantom", (0.0, 0.0, -0.002), (0, 1, 0, 0), "c"),  # backwards
             StampedPose(30, "map", (0.0, 0.0, -0.002), (0, 1, 0, 0), "d")]
    result = simulate_sequence(scene, poses, None, preset="preview")
    assert result.indices == [0, 1] and result.reasons == {"stamp_backwards": 1, "frame_id": 1}
    a, b = result.frames
    np.testing.assert_array_equal(a.pose.position_m, b.pose.position_m)
    np.testing.assert_array_equal(a.bmode, b.bmode)
    assert "c: header.stamp" in result.rejected[0] and "d: header.frame_id: got 'map'" in result.rejected[1]


def test_interrupted_sequence_keeps_its_frames_and_closes_the_recording(tmp_path, scene):
    from deformus_ros.pipeline import Simulator

    class Interrupted(Simulator):
        def simulate(self, pose):
            if pose.position_m[0] > 0.0007:
                raise KeyboardInterrupt
            return super().simulate(pose)

    out = tmp_path / "cut.mcap"
    poses = [_pose(i, -1.0) for i in range(4)]
    result = simulate_sequence(scene, poses, out, simulator=Interrupted(scene, "preview"))
    assert result.interrupted and len(result.frames) == 2 and "interrupted" in result.summary(4)
    rec = read_recording(out)
    assert not rec.truncated and len([m for m in rec.messages if m.topic == "/us/bmode"]) == 2


def _cli(*args):
    return [sys.executable, "-m", "deformus_ros.cli", *args]


def test_cli_simulate_exit_codes(tmp_path, scene_path):
    csv = tmp_path / "t.csv"
    csv.write_text("stamp_s,x_mm,y_mm,z_mm,qw,qx,qy,qz\n0,0,0,1,0,1,0,0\n0.1,0,0,-1,0,1,0,0\n")
    run = subprocess.run(_cli("simulate", "--scene", str(scene_path), "--trajectory", str(csv), "--out",
                              str(tmp_path / "o.mcap"), "--preset", "preview", "--gif", str(tmp_path / "o.gif")),
                         capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr
    assert "2 frames written" in run.stdout and (tmp_path / "o.gif").stat().st_size > 0
    # a refused pose: the rest is simulated and recorded, and the exit status says something was refused
    bad = tmp_path / "bad.csv"
    bad.write_text(csv.read_text() + "0.05,0,0,-1,0,1,0,0\n")
    run = subprocess.run(_cli("simulate", "--scene", str(scene_path), "--trajectory", str(bad), "--out",
                              str(tmp_path / "b.mcap"), "--preset", "preview"), capture_output=True, text=True,
                         timeout=600)
    assert run.returncode == 2, run.stderr
    assert "2 of 3 poses simulated, 1 rejected (stamp_backwards 1)" in run.stdout
    assert "line 4: header.stamp" in run.stderr
    missing = subprocess.run(_cli("simulate", "--trajectory", str(tmp_path / "none.yaml"), "--out",
                                  str(tmp_path / "x.mcap")), capture_output=True, text=True)
    assert missing.returncode == 2 and "none.yaml: trajectory file not found" in missing.stderr


def test_cli_simulate_ctrl_c_ends_with_a_summary_and_a_valid_mcap(tmp_path, scene_path):
    trajectory = tmp_path / "long.csv"
    trajectory.write_text("stamp_s,x_mm,y_mm,z_mm,qw,qx,qy,qz\n"
                          + "".join(f"{i * 0.01:.2f},{i % 10 * 0.5},0,-1,0,1,0,0\n" for i in range(3000)))
    out = tmp_path / "long.mcap"
    proc = subprocess.Popen(_cli("simulate", "--scene", str(scene_path), "--trajectory", str(trajectory),
                                 "--out", str(out), "--preset", "preview"), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 300
        while not (out.is_file() and out.stat().st_size > 200_000) and time.monotonic() < deadline:
            time.sleep(0.1)  # frames are being written
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr and "interrupted" in stdout
    rec = read_recording(out)
    assert not rec.truncated and 0 < len([m for m in rec.messages if m.topic == "/us/bmode"]) < 3000


def test_demo_reports_a_frame_it_could_not_simulate_and_exits_2(tmp_path, monkeypatch, capsys):
    from deformus_ros import cli, trajectory
    real = trajectory.paper_indentation_sequence

    def with_a_bad_frame(scene, frames):
        poses = real(scene, frames=frames)
        bad = poses[1]
        return [poses[0], StampedPose(bad.stamp_ns, bad.frame_id, bad.position_m, (0.0, 0.0, 0.0, 0.0),
                                      bad.source)]

    monkeypatch.setattr(trajectory, "paper_indentation_sequence", with_a_bad_frame)
    assert cli.main(["demo", "--out", str(tmp_path), "--preset", "preview", "--frames", "2"]) == 2
    out, err = capsys.readouterr()
    assert "deformus demo: frame refused: demo frame 1.orientation" in err
    assert "1 of 2 poses simulated, 1 rejected (orientation 1)" in out
    assert (tmp_path / "contact_sheet.png").is_file()
