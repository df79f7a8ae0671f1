"""Compression ultrasound: the vein that collapses (config/scenes/vein_compression.yaml) and the lumen
measurements behind it."""
import csv

import numpy as np
import pytest

from conftest import REPO
from deformus_ros.lumen import lumen_ring, lumen_section, polygon_crosses_itself, write_lumen_csv
from deformus_ros.scene import SceneError, load_scene
from deformus_ros.scene.inclusions import HollowCylinder

VEIN_SCENE = REPO / "config" / "scenes" / "vein_compression.yaml"


def _tube(axis=(0.0, 1.0, 0.0)):
    return HollowCylinder("tube", "wall", (1e-3, 0.0, -10e-3), axis, float("inf"), 3.5e-3, 3e-3, "blood")


def test_a_lumen_stretched_by_an_affine_map_scales_its_area_by_the_determinant():
    tube = _tube()
    centre = np.asarray(tube.center_m)
    stretch = np.diag([1.3, 1.0, 0.4])  # wider across, flattened along depth: a vein being squeezed

    def displacement(points):
        return (points - centre) @ (stretch - np.eye(3)).T

    untouched, squeezed = lumen_section(tube, centre, None), lumen_section(tube, centre, displacement)
    polygon = 0.5 * 96 * tube.inner_radius_m ** 2 * np.sin(2 * np.pi / 96)
    assert untouched.area_m2 == pytest.approx(polygon, rel=1e-12)
    assert squeezed.area_fraction == pytest.approx(1.3 * 0.4, rel=1e-12)
    assert not squeezed.walls_crossed


def test_walls_that_pass_through_each_other_are_reported_not_measured():
    tube = _tube()
    centre, r = np.asarray(tube.center_m), tube.inner_radius_m

    def top_wall_pushed(through_width_m):
        def displacement(points):
            u = np.zeros_like(points)
            pushed = (points[:, 2] > centre[2]) & (np.abs(points[:, 0] - centre[0]) < through_width_m)
            u[pushed, 2] = -2.5 * (points[pushed, 2] - centre[2])  # its top ends 1.5 r below the centre
            return u
        return displacement

    wholly = lumen_section(tube, centre, top_wall_pushed(2 * r))  # a crescent traversed the other way round
    partly = lumen_section(tube, centre, top_wall_pushed(0.5 * r))  # the top wall's middle crosses the bottom's
    assert lumen_section(tube, centre, top_wall_pushed(0.0)).walls_crossed is False
    for section in (wholly, partly):
        assert section.walls_crossed and np.isnan(section.area_m2)
    square = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    assert not polygon_crosses_itself(square)
    assert polygon_crosses_itself(square[[0, 1, 3, 2]])  # a bow tie


def test_a_ring_that_leaves_the_mesh_is_written_as_outside_it_not_measured(tmp_path):
    from types import SimpleNamespace
    tube = _tube()
    centre = np.asarray(tube.center_m)

    def partly_known(points):  # the mesh ends at the tube's axis: beyond it the field is not known
        u = np.zeros_like(points)
        u[points[:, 0] > centre[0]] = np.nan
        return u

    sections = [lumen_section(tube, centre, None), lumen_section(tube, centre, partly_known)]
    assert sections[1].outside_mesh and not sections[1].walls_crossed and np.isnan(sections[1].area_m2)
    frames = [SimpleNamespace(indentation_m=depth, contact_force_norm_n=0.1 * k) for k, depth in enumerate((0, 1e-3))]
    write_lumen_csv(tmp_path / "lumen.csv", [0, 1], frames, {"tube": sections})
    with open(tmp_path / "lumen.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["tube_outside_mesh"] for r in rows] == ["0", "1"] and [r["tube_crossed"] for r in rows] == ["0", "0"]
    assert rows[0]["tube_area_fraction"] == "1.00000" and rows[1]["tube_area_mm2"] == "nan"


def test_the_lumen_ring_lies_on_the_inner_wall_across_the_axis_nearest_the_probe():
    tube = _tube(axis=(0.6, 0.8, 0.0))
    points, u, v = lumen_ring(tube, near_m=(5e-3, 2e-3, 0.0))
    axis, centre = np.asarray(tube.axis), np.asarray(tube.center_m)
    along = (points - centre) @ axis
    assert np.ptp(along) < 1e-15 and along[0] == pytest.approx((np.array([5e-3, 2e-3, 0.0]) - centre) @ axis)
    radial = points - centre - along[:, None] * axis
    assert np.allclose(np.linalg.norm(radial, axis=1), tube.inner_radius_m, rtol=1e-12)
    assert abs(u @ axis) < 1e-15 and abs(v @ axis) < 1e-15 and abs(u @ v) < 1e-15


def test_a_scene_names_its_demo_trajectory_and_a_missing_one_is_refused(tmp_path):
    scene = load_scene(VEIN_SCENE)
    assert scene.demo_trajectory == str(REPO / "config" / "trajectories" / "vein_compression.yaml")
    assert load_scene(REPO / "config" / "scenes" / "vessel_phantom.yaml").demo_trajectory is None
    with pytest.raises(SceneError, match=r"demo\.trajectory: got 'nowhere\.yaml', expected a trajectory file"):
        load_scene(VEIN_SCENE, ["demo.trajectory=nowhere.yaml"])
    with pytest.raises(SceneError, match=r"demo\.frames: unknown key"):
        load_scene(VEIN_SCENE, ["demo.frames=3"])


def test_the_vein_collapses_under_the_probe_while_the_artery_stays_open(tmp_path, capsys, isolated_fem_cache):
    """`deformus demo --scene config/scenes/vein_compression.yaml`, the command README gives: the untilted probe
    pressed to 14 mm across both vessels, neo-Hookean, every frame through the contact checks (converged, no
    penetration, det F > 0, finite)."""
    from deformus_ros import cli
    assert cli.main(["demo", "--scene", str(VEIN_SCENE), "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "10 of 10 poses simulated, 0 rejected" in out
    with open(tmp_path / "lumen_area.csv") as f:
        rows = list(csv.DictReader(f))
    force = np.array([float(r["force_n"]) for r in rows])
    vein = np.array([float(r["vein_area_fraction"]) for r in rows])
    artery = np.array([float(r["artery_area_fraction"]) for r in rows])
    assert np.all(np.diff(force) > 0)  # pressing harder at every frame
    assert np.all(np.diff(vein) < 0) and np.all(np.diff(artery) < 0)
    # the criterion: the vein's lumen falls by at least 80 %, the artery keeps most of its own
    assert vein[-1] <= 0.20 and artery.min() > 0.5
    assert not any(int(r["vein_crossed"]) or int(r["artery_crossed"]) for r in rows)  # no wall passes through
    assert not any(int(r["vein_outside_mesh"]) or int(r["artery_outside_mesh"]) for r in rows)  # all measured
    for name in ("lumen_area.png", "contact_sheet.png", "demo.mcap", "demo.gif"):
        assert (tmp_path / name).is_file()
