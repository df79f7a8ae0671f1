"""Trajectory files: YAML and CSV parse, errors name the file, the row and the field."""
import numpy as np
import pytest

from deformus_ros.pose import PoseError, parse_pose_mm, quaternion_from_rotation, rotation_from_quaternion, \
    unit_quaternion
from deformus_ros.trajectory import TrajectoryError, read_trajectory, write_yaml, StampedPose


def test_yaml_round_trip(tmp_path):
    poses = [StampedPose(int(i * 1e8), "tracker", (1e-3 * i, 0.0, -1e-3), (0.0, 1.0, 0.0, 0.0), "") for i in range(3)]
    write_yaml(tmp_path / "t.yaml", poses)
    back = read_trajectory(tmp_path / "t.yaml")
    assert [p.stamp_ns for p in back] == [p.stamp_ns for p in poses]
    np.testing.assert_allclose([p.position_m for p in back], [p.position_m for p in poses], atol=1e-15)


def test_csv_reads_and_reports_the_bad_cell(tmp_path):
    good = tmp_path / "t.csv"
    good.write_text("stamp_s,x_mm,y_mm,z_mm,qw,qx,qy,qz\n0,0,0,0,0,1,0,0\n0.1,1,0,-1,0,1,0,0\n")
    assert len(read_trajectory(good)) == 2
    bad = tmp_path / "bad.csv"
    bad.write_text("stamp_s,x_mm,y_mm,z_mm,qw,qx,qy,qz\n0,0,0,0,0,1,0,0\n0.1,1,zero,-1,0,1,0,0\n")
    with pytest.raises(TrajectoryError, match=r"bad.csv: line 3: y_mm: got 'zero'"):
        read_trajectory(bad)
    header = tmp_path / "header.csv"
    header.write_text("t,x,y,z\n")
    with pytest.raises(TrajectoryError, match="expected the header"):
        read_trajectory(header)


def test_a_nan_pose_is_rejected_only_when_simulated(tmp_path):
    path = tmp_path / "t.yaml"
    path.write_text("poses:\n- {stamp_s: 0, position_mm: [0, 0, 0], orientation_wxyz: [.nan, 1, 0, 0]}\n")
    (pose,) = read_trajectory(path)
    with pytest.raises(PoseError, match="NaN"):
        pose.to_pose()


@pytest.mark.parametrize("q, fragment", [((0, 0, 0, 0), "norm 0"), ((0, 1.01, 0, 0), "norm 1.01"),
                                         ((np.inf, 0, 0, 1), "finite")])
def test_bad_quaternions_are_rejected_with_the_value(q, fragment):
    with pytest.raises(PoseError, match=fragment):
        unit_quaternion(q)


def test_nearly_unit_quaternion_is_normalised_and_rotation_round_trips():
    q = unit_quaternion((0.0, 1.0004, 0.0, 0.0))
    assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-15)
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        q *= np.sign(q[0])
        np.testing.assert_allclose(quaternion_from_rotation(rotation_from_quaternion(q)), q, atol=1e-12)


def test_cli_pose_is_in_mm():
    pose = parse_pose_mm("1 2 -3 0 1 0 0")
    np.testing.assert_allclose(pose.position_m, [1e-3, 2e-3, -3e-3])
    np.testing.assert_allclose(pose.beam_direction, [0, 0, -1], atol=1e-15)
    with pytest.raises(PoseError, match="expected 7"):
        parse_pose_mm("1 2 3")
