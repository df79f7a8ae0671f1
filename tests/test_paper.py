"""The paper's results, reproduced where cheap (the bench prints the full versions)."""
import numpy as np
import pytest

from deformus_ros import experiments
from deformus_ros.pipeline import Simulator
from deformus_ros.pose import tilted_pose_mm
from deformus_ros.scene import load_scene


@pytest.fixture(scope="module")
def simulator(scene):
    sim = Simulator(scene, "preview")
    sim.mechanics()
    return sim


def _sharing(simulator, scene_path, overrides, preset="preview"):
    """A simulator of a variant of the scene with the same geometry (fem.precompute's memory cache hands
    it the same precompute)."""
    other = Simulator(load_scene(scene_path, overrides), preset)
    assert other.mechanics() is simulator.mechanics()
    return other


def test_fig2_vessel_moves_up_and_flattens_only_when_tissue_deforms(simulator):
    series = experiments.indentation_series(simulator, depths_mm=(1, 2, 4))
    deformed = series["deformed"]
    depth = [s.centre_depth_m for s in deformed]
    flattening = [s.flattening for s in deformed]
    assert np.all(np.diff(depth) < 0), depth  # towards the probe as it indents
    assert np.all(np.diff(flattening) > 0) and flattening[-1] > 1.08, flattening
    for s in deformed:  # the vessel is pushed down too: it rises in the image by less than the indentation
        assert 12e-3 - s.indentation_m < s.centre_depth_m < 12e-3
    # Back-projection only (rigid, imaged at the reference pose): the vessel neither moves nor flattens.
    for s in series["back-projection only"]:
        assert s.centre_depth_m == pytest.approx(12e-3, abs=1e-9) and s.flattening == pytest.approx(1, abs=1e-9)
    # SCUS-style rigid map at the pose: it rises by exactly the indentation (the probe penetrates), undeformed.
    for s in series["rigid at pose (SCUS)"]:
        assert s.centre_depth_m == pytest.approx(12e-3 - s.indentation_m, abs=1e-9)
        assert s.flattening == pytest.approx(1, abs=1e-9)


def test_fig4_friction_shifts_the_vessel_along_the_probe_motion(simulator, scene_path):
    frictionless = _sharing(simulator, scene_path, ["effects.friction=off"])
    shift = experiments.friction_shift(simulator, frictionless)
    motion = shift["probe tangential motion x"]
    assert np.sign(shift["with friction"]) == np.sign(motion)
    # Friction drags the tissue along the probe's motion, by more than the tilted indentation alone moves it
    # (frictionless, on the true surface, it is squeezed a little the other way), and less than the probe moved.
    drag = (shift["with friction"] - shift["frictionless"]) * np.sign(motion)
    assert drag > abs(shift["frictionless"])
    assert abs(shift["with friction"]) < abs(motion)


@pytest.mark.parametrize("density", [5, 20])
def test_table2_expansion_keeps_the_map_uniform_and_its_ablation_leaves_a_void(simulator, scene_path, density):
    sim = _sharing(simulator, scene_path, [f"scatterers.density_per_mm3={density}", "acquisition.elevation_slab_mm=1"])
    row = experiments.uniformity(sim, experiments.poses_along_vessel(3.0))
    assert row.deformed / row.undeformed <= 1.3
    assert row.deformed_without_expansion / row.undeformed > 1.8
    # The void sits under the probe face and is about as deep as the tissue was pushed (3 mm indentation).
    assert 1.5e-3 < row.void_depth_m < 3.5e-3


def test_fig3_speckle_decorrelates_with_elevational_offset_and_reseeding_kills_it(simulator, scene_path):
    reseeded = _sharing(simulator, scene_path, [f"seed={simulator.scene.seed + 1}"])
    pose = tilted_pose_mm([0, 0, -3])
    result = experiments.elevational_correlation(simulator, pose, offsets_mm=(0, 0.2, 0.5, 1.0, 2.0),
                                                 reseeded=reseeded)
    correlation = result["correlation"]
    assert correlation[0] == pytest.approx(1.0)
    assert all(a > b for a, b in zip(correlation, correlation[1:])), correlation
    assert correlation[-1] < 0.3
    assert abs(result["re-seeded control"]) < 0.1
    half = experiments.half_correlation_offset_mm(result["offset mm"], correlation)
    assert 0.1 < half < 2.0
