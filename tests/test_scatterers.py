"""The hashed-cell scatterer map: Poisson density, uniformity without seams, determinism, coherence."""
import hashlib
import subprocess
import sys

import numpy as np
import pytest
from scipy.stats import qmc

from deformus_ros.pose import tilted_pose_mm
from deformus_ros.scatterers import fetch_box, fetch_field_of_view
from deformus_ros.scene import load_scene


@pytest.fixture(scope="module")
def homogeneous(scene_path):
    # No vessel, so every scatterer has the same echogenicity.
    return load_scene(scene_path, ["inclusions=[]"])


def _box_mm(scene, lower_mm, upper_mm):
    """Axis-aligned box given in phantom mm, queried through a pose with identity rotation."""
    from deformus_ros.pose import Pose
    return fetch_box(scene, Pose(np.zeros(3), np.eye(3)), np.array(lower_mm) * 1e-3, np.array(upper_mm) * 1e-3)


def test_density_within_poisson_tolerance(homogeneous):
    volume_mm3 = 10 * 10 * 10
    found = len(_box_mm(homogeneous, [-5.3, -4.1, -12.7], [4.7, 5.9, -2.7]))
    expected = 20 * volume_mm3
    assert abs(found - expected) < 4 * np.sqrt(expected)


def _unit_cube_discrepancy(points_mm, lower_mm, upper_mm):
    unit = (points_mm - np.array(lower_mm)) / (np.array(upper_mm) - np.array(lower_mm))
    return qmc.discrepancy(unit, method="L2-star") ** 2  # scipy returns the unsquared L2-star value


@pytest.mark.parametrize("lower_mm, upper_mm", [
    ([-1.0, -1.0, -6.0], [1.0, 1.0, -4.0]),  # a 2 mm cube centred on a cell corner: 8 cells meet inside
    ([-0.35, 2.2, -9.9], [1.65, 4.2, -7.9]),  # the same size, offset against the cell grid
])
def test_uniform_like_iid_points_across_cell_faces(homogeneous, lower_mm, upper_mm):
    points_mm = _box_mm(homogeneous, lower_mm, upper_mm).positions_m * 1e3
    n = len(points_mm)
    iid_expectation = (2.0**-3 - 3.0**-3) / n  # E[D*^2] for n iid uniform points in the unit cube
    ratio = _unit_cube_discrepancy(points_mm, lower_mm, upper_mm) / iid_expectation
    assert 0.2 < ratio < 4.0, ratio


def test_no_seams_at_cell_faces(homogeneous):
    # Slabs 0.1 mm thick straddling a cell face hold as many scatterers as slabs inside a cell.
    points = _box_mm(homogeneous, [-10, -10, -15], [10, 10, -5]).positions_m * 1e3
    fractional = np.mod(points[:, 0], 1.0)
    near_face = np.count_nonzero((fractional < 0.05) | (fractional > 0.95))
    mid_cell = np.count_nonzero(np.abs(fractional - 0.5) < 0.05)
    assert abs(near_face - mid_cell) < 4 * np.sqrt(mid_cell)


def test_amplitudes_are_standard_normal_times_echogenicity(homogeneous):
    amplitudes = _box_mm(homogeneous, [-5, -5, -10], [5, 5, 0]).amplitudes
    assert abs(amplitudes.mean()) < 4 / np.sqrt(len(amplitudes))
    assert amplitudes.std() == pytest.approx(1.0, abs=0.02)


def test_echogenicity_follows_tissue(scene):
    result = fetch_field_of_view(scene, tilted_pose_mm([0, 0, 0]))
    lumen = result.labels == scene.label_of("lumen")
    wall = result.labels == scene.label_of("vessel_wall")
    assert lumen.any() and wall.any()
    assert np.all(result.amplitudes[lumen] == 0)
    assert result.amplitudes[wall].std() == pytest.approx(2.0 * result.amplitudes[~lumen & ~wall].std(), rel=0.1)


def test_overlapping_queries_agree_exactly_on_their_overlap(scene):
    first = fetch_field_of_view(scene, tilted_pose_mm([0, 0, 0]))
    second = fetch_field_of_view(scene, tilted_pose_mm([4, 0.7, -1], tilt_about_elevation_deg=20))
    inside_second = _in_fov(scene, tilted_pose_mm([4, 0.7, -1], 20), first.positions_m)
    overlap_from_first = first.positions_m[inside_second]
    overlap_from_second = second.positions_m[_in_fov(scene, tilted_pose_mm([0, 0, 0]), second.positions_m)]
    assert len(overlap_from_first) > 1000 and inside_second.sum() == len(overlap_from_second)
    order = lambda p: p[np.lexsort(p.T)]
    np.testing.assert_array_equal(order(overlap_from_first), order(overlap_from_second))


def _in_fov(scene, pose, points):
    from deformus_ros.scatterers import field_of_view_box
    lower, upper = field_of_view_box(scene)
    probe = pose.to_probe(points)
    return np.all((probe >= lower) & (probe <= upper), axis=1)


def test_oriented_query_returns_exactly_the_scatterers_inside(scene):
    pose = tilted_pose_mm([2, -3, -1], tilt_about_elevation_deg=30, yaw_deg=15)
    result = fetch_field_of_view(scene, pose)
    assert np.all(_in_fov(scene, pose, result.positions_m))
    # A brute-force superset (an axis-aligned box around the oriented one) holds no other inside points.
    superset = _box_mm(scene, [-30, -30, -40], [30, 30, 0])
    assert np.count_nonzero(_in_fov(scene, pose, superset.positions_m)) == len(result)


def test_the_same_scatterers_in_another_process(scene_path, scene):
    code = ("import hashlib; from deformus_ros.scene import load_scene; from deformus_ros.pose import tilted_pose_mm;"
            "from deformus_ros.scatterers import fetch_field_of_view;"
            f"s = fetch_field_of_view(load_scene({str(scene_path)!r}), tilted_pose_mm([1, 2, -1], 10));"
            "print(hashlib.sha256(s.positions_m.tobytes() + s.amplitudes.tobytes()).hexdigest())")
    other = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    here = fetch_field_of_view(scene, tilted_pose_mm([1, 2, -1], 10))
    assert other == hashlib.sha256(here.positions_m.tobytes() + here.amplitudes.tobytes()).hexdigest()


def test_another_seed_gives_an_independent_map(scene):
    pose = tilted_pose_mm([0, 0, 0])
    a = fetch_field_of_view(scene, pose)
    b = fetch_field_of_view(scene, pose, seed=scene.seed + 1)
    assert abs(len(a) - len(b)) < 5 * np.sqrt(len(a))
    assert len(np.intersect1d(a.positions_m[:, 0], b.positions_m[:, 0])) == 0
