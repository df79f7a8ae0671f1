"""`deformus trajectories`: seeded, on the tissue, the drawn motion, and refusals that name the parameter."""
import subprocess
import sys

import numpy as np
import pytest

from deformus_ros.backprojection import back_project
from deformus_ros.scene import load_scene
from deformus_ros.acceptance import PoseAcceptance
from deformus_ros.trajectory import read_trajectory
from deformus_ros.trajectory_generator import (KINDS, GeneratorError, generate_trajectory, load_distribution,
                                               write_trajectories)


@pytest.fixture(scope="module")
def distribution():
    return load_distribution()


def _in_phantom(scene, stamped):
    """A trajectory pose as the simulator receives it (the one acceptance rule: frames, transform, sanity)."""
    return PoseAcceptance(scene).accept(stamped.stamp_ns, stamped.frame_id, stamped.position_m,
                                        stamped.orientation_wxyz)


def _phantom_poses(scene, stamped):
    return [_in_phantom(scene, p) for p in stamped]


def _face_corners_xy(scene, pose):
    hx, hy = scene.probe.face_length_m / 2, scene.probe.face_width_m / 2
    corners = np.array([[hx, hy, 0], [hx, -hy, 0], [-hx, hy, 0], [-hx, -hy, 0]])
    return pose.to_phantom(corners)[:, :2]


@pytest.mark.parametrize("kind", KINDS)
def test_every_pose_keeps_the_face_on_the_tissue_and_spreads_over_the_whole_surface(scene, distribution, kind):
    limit = scene.box.size_x_m / 2 - distribution.margin_mm * 1e-3
    centres = []
    for index in range(25):
        stamped, _ = generate_trajectory(scene, kind, distribution, 11, index)
        for pose in _phantom_poses(scene, stamped):
            assert np.all(np.abs(_face_corners_xy(scene, pose)) <= limit + 1e-12)
            centres.append(pose.position_m[:2])
    centres = np.array(centres)
    # Not just the centre window the mechanics condenses today: the whole top surface is used.
    assert np.ptp(centres[:, 0]) > 0.02 and np.ptp(centres[:, 1]) > 0.02


@pytest.mark.parametrize("kind", KINDS)
def test_the_indentation_is_what_was_drawn_and_stays_in_its_range(scene, distribution, kind):
    low, high = distribution.indentation_mm
    for index in range(5):
        stamped, drawn = generate_trajectory(scene, kind, distribution, 5, index)
        depths = []
        for pose in _phantom_poses(scene, stamped):
            projection = back_project(scene.probe, scene.box, pose)
            depths.append(projection.indentation_m * 1e3 if projection.in_contact else 0.0)
        depths = np.array(depths)
        np.testing.assert_allclose([depths.min(), depths.max()], drawn["indentation_mm"], atol=1e-6)
        lowest = 0.0 if kind == "press" else low  # a press starts and ends just touching
        assert depths.min() >= lowest - 1e-6 and depths.max() <= high + 1e-6


def test_the_motions_move_as_their_kind_says(scene):
    d = load_distribution(overrides=["tremor.amplitude_mm=0", "tremor.amplitude_deg=0", "speed_mm_s=[10,10]",
                                     "path_length_mm=[20,20]", "frame_rate_Hz=[25,25]", "roll_deg=[0,0]"])
    sweep, drawn = generate_trajectory(scene, "sweep", d, 1, 0)
    poses = _phantom_poses(scene, sweep)
    travel = poses[-1].position_m - poses[0].position_m
    assert np.linalg.norm(travel[:2]) == pytest.approx(0.02, rel=1e-6)
    # along the probe's elevation axis, and 2 s at 10 mm/s with 25 poses a second
    elevation = poses[0].rotation[:2, 1]  # horizontal: the tilt turns about it, there is no roll
    assert abs(travel[:2] @ elevation) == pytest.approx(np.linalg.norm(travel[:2]), rel=1e-9)
    assert drawn["duration_s"] == pytest.approx(2.0) and len(poses) == 51
    np.testing.assert_allclose(np.diff([p.stamp_ns for p in sweep]), 4e7, atol=1)

    press, drawn = generate_trajectory(scene, "press", d, 1, 0)
    poses = _phantom_poses(scene, press)
    depths = [back_project(scene.probe, scene.box, p).indentation_m for p in poses]
    assert depths[0] == pytest.approx(0, abs=1e-12) and depths[-1] == pytest.approx(0, abs=1e-12)
    assert max(depths) == pytest.approx(drawn["indentation_mm"][1] * 1e-3)
    # in place (a tilted press slides its centre a little along the surface)
    assert np.ptp([p.position_m[:2] for p in poses], axis=0).max() < 1e-3

    tilt, drawn = generate_trajectory(scene, "tilt", d, 1, 0)
    assert drawn["tilt_deg"][1] - drawn["tilt_deg"][0] > 0.1

    freehand, drawn = generate_trajectory(scene, "freehand", d, 1, 0)
    assert drawn["surface_travel_mm"] == pytest.approx(20.0, rel=0.02)


def test_files_are_reproducible_from_the_seed_and_independent_of_the_count(scene, distribution, tmp_path):
    a = write_trajectories(scene, "freehand", 3, 42, tmp_path / "a", distribution)
    b = write_trajectories(scene, "freehand", 2, 42, tmp_path / "b", distribution)
    c = write_trajectories(scene, "freehand", 2, 43, tmp_path / "c", distribution)
    assert [p.read_bytes() for p in a[:2]] == [p.read_bytes() for p in b]
    assert a[0].read_bytes() != c[0].read_bytes()
    poses = read_trajectory(a[0])
    assert len(poses) >= 2 and poses[0].frame_id == "tracker"


def test_poses_are_written_in_the_tracker_frame(tmp_path, scene_path, distribution):
    moved = load_scene(scene_path, ["tracker_to_phantom.translation_mm=[100,-20,5]",
                                    "tracker_to_phantom.rotation_wxyz=[0.8660254037844387,0,0,0.5]"])
    path, = write_trajectories(moved, "sweep", 1, 3, tmp_path, distribution)
    expected, _ = generate_trajectory(load_scene(scene_path), "sweep", distribution, 3, 0)
    for written, phantom in zip(read_trajectory(path), expected):
        assert written.position_m != phantom.position_m
        np.testing.assert_allclose(_in_phantom(moved, written).position_m, phantom.position_m, atol=1e-11)


@pytest.mark.parametrize("overrides, message", [
    (["path_length_mm=[10,80]"], "path_length_mm: got [10.0, 80.0]; a straight sweep"),
    (["speed_mm_s=[5,-1]"], "speed_mm_s: got [5, -1], expected [min, max] with min <= max"),
    (["speed_mm_s=[0,1]"], "speed_mm_s: got [0, 1], expected values > 0"),
    (["tilt_deg=[-70,10]"], "tilt_deg: got [-70, 10], expected values inside [-60, 60]"),
    (["indentation_mm=[1,40]"], "indentation_mm: got [1.0, 40.0]; expected less than half"),
    (["margin_mm=12"], "margin_mm: got 12; the 38.4 mm probe face does not fit"),
    (["frame_rate_Hz=5"], "frame_rate_Hz: got 5, expected [min, max]"),
    (["tremor.frequency_Hz=[10,8]"], "tremor.frequency_Hz: got [10, 8]"),
    (["speeds_mm_s=[1,2]"], "speeds_mm_s: unknown key"),
])
def test_parameters_that_cannot_work_are_refused_by_name(scene, overrides, message):
    with pytest.raises(GeneratorError, match=None) as error:
        write_trajectories(scene, "sweep", 1, 0, "/nonexistent/never-written",
                           load_distribution(overrides=overrides))
    assert message in str(error.value)


def test_a_freehand_path_that_cannot_stay_on_the_tissue_is_refused(scene):
    d = load_distribution(overrides=["path_length_mm=[2000,2000]", "speed_mm_s=[1000,1000]"])
    with pytest.raises(GeneratorError, match="trajectory 0 .freehand, seed 0.: no placement out of"):
        generate_trajectory(scene, "freehand", d, 0, 0)


def test_cli(tmp_path, scene_path):
    config = tmp_path / "d.yaml"
    config.write_text("path_length_mm: [3, 4]\nframe_rate_Hz: [5, 5]\ntremor: {amplitude_mm: 0.1}\n")
    cli = [sys.executable, "-m", "deformus_ros.cli", "trajectories"]
    run = subprocess.run([*cli, "--kind", "press", "--count", "2", "--seed", "9", "--out", str(tmp_path / "t"),
                          "--config", str(config), "--param", "speed_mm_s=[2,2]"],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert sorted(p.name for p in (tmp_path / "t").iterdir()) == ["press_00000.yaml", "press_00001.yaml"]
    assert "wrote 2 press trajectories" in run.stdout
    bad = subprocess.run([*cli, "--kind", "sweep", "--count", "0", "--out", str(tmp_path / "u")],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "--count: got 0, expected an integer >= 1" in bad.stderr
