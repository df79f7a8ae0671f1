"""Field-of-view expansion and scatterer update, against displacement fields whose answer is known."""
import numpy as np
import pytest
from scipy.spatial import cKDTree

from deformus_ros.deformation import deformed_field_of_view
from deformus_ros.pose import tilted_pose_mm
from deformus_ros.scatterers import fetch_box, field_of_view_box
from deformus_ros.scene import load_scene

PUSH_M = 2e-3


@pytest.fixture(scope="module")
def homogeneous(scene_path):
    return load_scene(scene_path, ["inclusions=[]"])


def downward(points):
    return np.tile([0.0, 0.0, -PUSH_M], (len(points), 1))


def test_translation_moves_every_scatterer_by_exactly_the_field(homogeneous):
    pose = tilted_pose_mm([0, 0, -5])
    result = deformed_field_of_view(homogeneous, pose, downward, PUSH_M)
    lower, upper = field_of_view_box(homogeneous)
    # Each deformed scatterer is a map scatterer moved by the field: undo it and find it in the map.
    reference = fetch_box(homogeneous, pose, lower - [0, 0, PUSH_M], upper + [0, 0, PUSH_M]).positions_m
    undone = result.scatterers.positions_m - downward(result.scatterers.positions_m)
    distance, _ = cKDTree(reference).query(undone)
    assert len(undone) > 10000 and distance.max() < 1e-15  # exact up to the rounding of x + u - u
    np.testing.assert_array_equal(result.expansion_m, np.full((2, 3), PUSH_M + 0.5e-3))


def _top_slab_count(scene, pose, scatterers, thickness_m):
    depth = pose.to_probe(scatterers.positions_m)[:, 2]
    return np.count_nonzero(depth < thickness_m)


def test_without_expansion_a_void_opens_where_tissue_moved_in(homogeneous):
    pose = tilted_pose_mm([0, 0, -5])
    expanded = deformed_field_of_view(homogeneous, pose, downward, PUSH_M, expand=True).scatterers
    ablated = deformed_field_of_view(homogeneous, pose, downward, PUSH_M, expand=False).scatterers
    acq = homogeneous.acquisition
    slab_volume = (acq.crop_x_m[1] - acq.crop_x_m[0]) * acq.elevation_slab_m * PUSH_M
    expected = homogeneous.scatterers.density_per_m3 * slab_volume
    assert abs(_top_slab_count(homogeneous, pose, expanded, PUSH_M) - expected) < 4 * np.sqrt(expected)
    assert _top_slab_count(homogeneous, pose, ablated, PUSH_M) == 0
    full_view = homogeneous.scatterers.density_per_m3 * slab_volume * (acq.crop_z_m[1] / PUSH_M)
    assert abs(len(expanded) - full_view) < 4 * np.sqrt(full_view)


def test_scatterers_without_tissue_or_pushed_behind_the_face_are_dropped(homogeneous):
    pose = tilted_pose_mm([0, 0, -5])

    def void_left_half_and_lift(points):
        u = np.tile([0.0, 0.0, 1e-3], (len(points), 1))  # lifted 1 mm: the top layer goes behind the face
        u[points[:, 0] < 0] = np.nan
        return u

    result = deformed_field_of_view(homogeneous, pose, void_left_half_and_lift, 1e-3)
    probe_frame = pose.to_probe(result.scatterers.positions_m)
    assert np.all(result.scatterers.positions_m[:, 0] >= 0)
    assert np.all(probe_frame[:, 2] >= 0)
    assert result.dropped_outside_tissue > 0


def _in_position_order(scatterers):
    order = np.lexsort(scatterers.positions_m.T[::-1])
    return scatterers.positions_m[order], scatterers.amplitudes[order], scatterers.labels[order]


@pytest.mark.parametrize("scene_name", ["vessel_phantom.yaml", "forearm.yaml"])
def test_the_scatterer_cache_gives_what_fetching_afresh_gives(scene_path, scene_name):
    """Along a slide with a growing tilt, the cache gives exactly the scatterers drawn afresh (with a bone,
    shadowed alike), each with its own location, in an order that does not depend on what was cached."""
    from deformus_ros.deformation import ScattererCache
    from deformus_ros.mechanics.fields import PointLocation

    scene = load_scene(scene_path.parent / scene_name)

    def locate(points):  # a location that names its point, to check that each travels with its own
        return PointLocation(np.zeros(len(points), np.int64), points.copy())

    cache = ScattererCache(scene, locate, max_blocks=600)  # small: blocks are dropped along the way
    lower, upper = field_of_view_box(scene)
    grown = np.array([2e-3, 1e-3, 2.5e-3])
    poses = [tilted_pose_mm([0.3 * step, 0.8 * step, -2], tilt_about_elevation_deg=2 * step) for step in range(8)]
    for pose in poses:
        kept, location = cache.fetch(pose, lower - grown, upper + grown)
        afresh = fetch_box(scene, pose, lower - grown, upper + grown)
        assert len(afresh) > 10000
        for ours, theirs in zip(_in_position_order(kept), _in_position_order(afresh)):
            np.testing.assert_array_equal(ours, theirs)
        np.testing.assert_array_equal(location.shape_values, kept.positions_m)
    drawn = cache.blocks_drawn
    alone, _ = ScattererCache(scene, locate).fetch(poses[-1], lower - grown, upper + grown)
    np.testing.assert_array_equal(alone.positions_m, kept.positions_m)  # the same order, whatever was cached
    np.testing.assert_array_equal(alone.amplitudes, kept.amplitudes)
    if scene_name == "forearm.yaml":  # the bone's shadow is in what was compared
        anechoic = np.count_nonzero(scene.echogenicity_by_label[afresh.labels] == 0)
        assert np.count_nonzero(afresh.amplitudes == 0) > anechoic + 100
    cache.fetch(poses[-1], lower - grown, upper + grown)
    assert cache.blocks_drawn == drawn  # the last view again: nothing drawn


def test_the_cached_path_moves_and_crops_as_the_direct_one(homogeneous):
    from deformus_ros.deformation import ScattererCache
    from deformus_ros.mechanics.fields import PointLocation

    def locate(points):
        return PointLocation(np.zeros(len(points), np.int64), points.copy())

    cache = ScattererCache(homogeneous, locate)
    for x_mm in (0.0, 0.5, 6.0):
        pose = tilted_pose_mm([x_mm, 0, -5])
        direct = deformed_field_of_view(homogeneous, pose, downward, PUSH_M)
        cached = deformed_field_of_view(homogeneous, pose, lambda points, location: downward(points), PUSH_M,
                                        cache=cache)
        assert direct.fetched == cached.fetched and direct.dropped_outside_tissue == cached.dropped_outside_tissue
        for ours, theirs in zip(_in_position_order(cached.scatterers), _in_position_order(direct.scatterers)):
            np.testing.assert_array_equal(ours, theirs)


def test_the_view_grown_by_each_faces_inflow_misses_no_scatterer(scene_path):
    """On the real mesh, a tilted press and a slide along the elevation (friction drags the tissue in through
    one side): the view grown by each face's inflow holds the same deformed scatterers as a view grown by
    5 mm on every side, and tissue flows in mostly under the probe."""
    from deformus_ros.pipeline import Simulator

    simulator = Simulator(load_scene(scene_path, ["mesh.level=coarse"]), "preview")
    for pose in (tilted_pose_mm([0, 0, -1.5], tilt_about_elevation_deg=8), tilted_pose_mm([0, 0, -3]),
                 tilted_pose_mm([0, 1.5, -3])):
        deformation = simulator.deform(pose)
        inflow = deformation.inflow_m
        assert inflow[0, 2] > 1e-3 and inflow[1, 2] < 0.2e-3  # in under the probe, not through the deep face
        grown = deformed_field_of_view(simulator.scene, pose, deformation.displacement_at, inflow)
        generous = deformed_field_of_view(simulator.scene, pose, deformation.displacement_at, 5e-3)
        assert generous.fetched > 1.3 * grown.fetched
        for ours, theirs in zip(_in_position_order(grown.scatterers), _in_position_order(generous.scatterers)):
            np.testing.assert_array_equal(ours, theirs)
