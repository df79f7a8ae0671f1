"""Stage B: the probe's signed distance and the back-projection to first contact."""
import numpy as np
import pytest

from deformus_ros.backprojection import BackProjection, back_project, probe_signed_distance
from deformus_ros.pose import Pose, rotation_from_quaternion, tilted_pose_mm


def surface_grid(half_x=0.03, half_y=0.03, n=601):
    x, y = np.meshgrid(np.linspace(-half_x, half_x, n), np.linspace(-half_y, half_y, n // 4))
    return np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)


def test_signed_distance_of_the_rounded_cuboid(scene):
    probe = scene.probe
    pose = tilted_pose_mm((0, 0, 0))
    r = probe.fillet_radius_m
    half_l = probe.face_length_m / 2
    points = np.array([
        [0, 0, -1e-3],  # 1 mm below the face centre (tissue side)
        [0, 0, 1e-3],  # 1 mm inside, above the face
        [half_l + 1e-3, 0, 0.0],  # beside the end, at face level: distance to the fillet arc
        [half_l - r, 0, -1e-3],  # below the start of the fillet
    ])
    expected = [1e-3, -1e-3, np.hypot(r + 1e-3, r) - r, 1e-3]
    assert probe_signed_distance(probe, pose, points) == pytest.approx(expected, abs=1e-12)


def test_untilted_indentation_is_the_depth(scene):
    pose = tilted_pose_mm((2, -3, -4))
    bp = back_project(scene.probe, scene.box, pose)
    assert bp.in_contact and bp.indentation_m == pytest.approx(4e-3, abs=1e-15)
    assert bp.reference_pose.position_m == pytest.approx([2e-3, -3e-3, 0], abs=1e-15)
    assert np.array_equal(bp.reference_pose.rotation, pose.rotation)
    assert bp.rigid_displacement(np.zeros((2, 3))) == pytest.approx(np.array([[0, 0, -4e-3]] * 2), abs=1e-15)


@pytest.mark.parametrize("tilt, roll", [(30, 0), (12, 7), (-20, 3)])
def test_tilted_reference_pose_just_touches(scene, tilt, roll):
    pose = tilted_pose_mm((1, 2, -5), tilt, roll)
    bp = back_project(scene.probe, scene.box, pose)
    assert bp.in_contact
    assert np.linalg.norm(pose.position_m - bp.reference_pose.position_m) == pytest.approx(bp.indentation_m)
    distance = probe_signed_distance(scene.probe, bp.reference_pose, surface_grid())
    assert distance.min() > -1e-12  # nothing of the surface inside the probe at first contact
    assert probe_signed_distance(scene.probe, bp.reference_pose, bp.contact_point_m[None])[0] == \
        pytest.approx(0, abs=1e-12)
    assert bp.contact_point_m[2] == pytest.approx(0, abs=1e-15)
    if tilt == 30:  # a 30 degree probe first touches with its fillet, not its flat face
        q = bp.reference_pose.to_probe(bp.contact_point_m[None])[0]
        assert abs(q[0]) > scene.probe.face_length_m / 2 - scene.probe.fillet_radius_m


def test_probe_above_or_beside_the_phantom_has_no_contact(scene):
    for pose in (tilted_pose_mm((0, 0, 0.1)), tilted_pose_mm((80, 0, -3)), tilted_pose_mm((0, 0, -3), 90)):
        bp = back_project(scene.probe, scene.box, pose)
        assert not bp.in_contact and bp.indentation_m == 0.0


def test_probe_half_off_the_edge_touches_the_top_face(scene):
    pose = tilted_pose_mm((25, 0, -3), -20)  # its lowest end hangs beyond x = 30 mm
    bp = back_project(scene.probe, scene.box, pose)
    assert bp.in_contact and bp.contact_point_m[0] == pytest.approx(scene.box.size_x_m / 2, abs=1e-6)
    on_top = surface_grid(0.03, 0.03)
    assert probe_signed_distance(scene.probe, bp.reference_pose, on_top).min() > -1e-7
    unconstrained = back_project(scene.probe, scene.box.__class__(1.0, 1.0, 0.06), pose)
    assert unconstrained.indentation_m > bp.indentation_m  # the part beyond the edge would touch first


def test_rigid_displacement_with_a_rotation():
    rotation = rotation_from_quaternion((0.0, 1.0, 0.0, 0.0))
    turn = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    current = Pose(np.array([0.01, 0.0, -0.002]), turn @ rotation)
    reference = Pose(np.zeros(3), rotation)
    bp = BackProjection(current, reference, 0.002, True, np.zeros(3))
    x = np.array([[0.001, 0.0, 0.0]])
    expected = current.position_m + (turn @ (x[0] - reference.position_m)) - x[0]
    assert bp.rigid_displacement(x)[0] == pytest.approx(expected)
