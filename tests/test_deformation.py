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
    assert result.expansion_m == pytest.approx([PUSH_M + 0.5e-3] * 3)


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
