"""Stage C hard cases: each must stay numerically sound, not just finish."""
import copy

import numpy as np
import pytest
import yaml

from deformus_ros.backprojection import back_project
from deformus_ros.mechanics import assembly as fem
from deformus_ros.mechanics import contact
from deformus_ros.mechanics.fields import displacement_at, displacement_bounds_in_box
from deformus_ros.pose import Pose, tilted_pose_mm
from deformus_ros.scene import Friction, scene_from_dict

# Stated limit per stage (contact, friction) for these cases (the solver's own cap is MAX_ACTIVE_SET_ITERATIONS,
# per stage): re-projection onto the curved fillet converges linearly, about four iterations per decade of
# PENETRATION_TOLERANCE_M, and so do the slip directions.
ITERATION_LIMIT = 60


pytestmark = pytest.mark.usefixtures("isolated_fem_cache")


def phantom(scene_path, **changes):
    """The vessel phantom at the coarse level, with materials or mesh changed by `changes` (dotted keys)."""
    with open(scene_path) as f:
        raw = yaml.safe_load(f)
    with open(scene_path.parent / raw["probe"]) as f:
        raw["probe"] = yaml.safe_load(f)
    raw = copy.deepcopy(raw)
    raw["mesh"].update(level="coarse")
    for key, value in changes.items():
        node = raw
        *parents, last = key.split(".")
        for part in parents:
            node = node[part]
        node[last] = value
    return scene_from_dict(raw)


@pytest.fixture(scope="module")
def soft(scene_path):
    scene = phantom(scene_path)
    return scene, fem.precompute(scene)


def solve(scene, mechanics, pose, friction="scene"):
    bp = back_project(scene.probe, scene.box, pose)
    result = contact.solve_contact(mechanics, scene.probe, pose, bp, scene.friction if friction == "scene"
                                   else friction)
    return bp, result


def assert_sound(scene, mechanics, bp, result):
    assert result.converged and 1 <= result.iterations <= ITERATION_LIMIT * len(result.stages)
    assert not result.problems
    u = result.point_displacement_m
    assert np.all(np.isfinite(u))
    assert result.max_penetration_m <= contact.PENETRATION_TOLERANCE_M
    assert np.all(result.contact_pressure_pa >= 0) and result.min_contact_pressure_pa >= 0
    assert contact.element_det_f(mechanics, result).min() > 0
    # The field is recovered to a relative residual of RECOVERY_RESIDUAL_TOLERANCE, and the imbalance is that
    # residual's sum (1-8e-6 of the force measured here; 1e-8 with a double-precision recovery).
    balance = mechanics.support_reaction_n(u) + result.contact_force_n
    assert np.abs(balance).max() <= fem.RECOVERY_RESIDUAL_TOLERANCE * max(np.linalg.norm(result.contact_force_n), 1e-30)
    # Every top-surface node, inside the solved tile or not, stays out of the probe.
    deformed = mechanics.top_points_m + u[mechanics.top_points]
    assert contact.ProbeIndenter(scene.probe, bp.pose).signed_distance(deformed).min() \
        >= -contact.PENETRATION_TOLERANCE_M


def contact_pose(scene, pose_deep: Pose, indentation_m: float) -> Pose:
    """The pose `indentation_m` beyond first contact, along the beam of `pose_deep`."""
    reference = back_project(scene.probe, scene.box, pose_deep).reference_pose
    return reference.moved_to(reference.position_m + indentation_m * reference.beam_direction)


def test_30_degree_tilt_touches_only_the_fillet(soft):
    scene, mechanics = soft
    pose = contact_pose(scene, tilted_pose_mm((0, 0, -5), 30), 1e-3)
    bp, result = solve(scene, mechanics, pose)
    assert bp.indentation_m == pytest.approx(1e-3)
    assert_sound(scene, mechanics, bp, result)
    assert result.stages == ("contact", "friction")
    # Only the low end touches: the contact reaches no further along the face than the undeformed skin
    # overlaps the probe (outside the contact the skin sinks), 1.2 mm past the fillet at 30 deg and 1 mm.
    # Whether a node lands on the face itself depends on the mesh: the default mesh's contact goes 0.45 mm
    # onto it, carrying half the force.
    q = pose.to_probe(result.surface_points_m[result.active])
    line = np.stack([np.linspace(-30e-3, 30e-3, 60001), np.zeros(60001), np.zeros(60001)], axis=1)
    overlap = pose.to_probe(line[contact.ProbeIndenter(scene.probe, pose).signed_distance(line) < 0])
    assert np.abs(overlap[:, 0]).min() > scene.probe.face_length_m / 2 - scene.probe.fillet_radius_m - 1.5e-3
    assert np.all(np.abs(q[:, 0]) >= np.abs(overlap[:, 0]).min())
    # friction: no node is dragged further than the probe slid
    slide = np.linalg.norm(bp.rigid_displacement(bp.contact_point_m[None])[0][:2])
    direction = np.append(pose.beam_direction[:2], 0) / np.linalg.norm(pose.beam_direction[:2])
    along = result.surface_displacement_m @ direction
    assert along.max() <= slide * (1 + 1e-6)


def test_friction_drags_along_the_tilt_and_frictionless_skips_it(soft):
    scene, mechanics = soft
    pose = contact_pose(scene, tilted_pose_mm((0, 0, -5), 10), 2e-3)
    _, with_friction = solve(scene, mechanics, pose)
    _, frictionless = solve(scene, mechanics, pose, Friction(0.0, 0.0))
    _, none = solve(scene, mechanics, pose, None)
    assert frictionless.stages == none.stages == ("contact",)
    assert with_friction.stages == ("contact", "friction")
    assert np.array_equal(frictionless.contact_force_n, none.contact_force_n)
    drag = np.append(pose.beam_direction[:2], 0) / np.linalg.norm(pose.beam_direction[:2])
    assert with_friction.contact_force_n @ drag > frictionless.contact_force_n @ drag + 1e-4


def test_6_mm_indentation(soft):
    scene, mechanics = soft
    bp, result = solve(scene, mechanics, tilted_pose_mm((0, 0, -6)))
    assert bp.indentation_m == pytest.approx(6e-3)
    assert_sound(scene, mechanics, bp, result)
    assert result.normal_force_n > 0


def test_nearly_incompressible_tissue(scene_path):
    scene = phantom(scene_path, **{"materials.soft_tissue.poisson_ratio": 0.499,
                                   "materials.vessel_wall.poisson_ratio": 0.499})
    assert scene.mesh.element_order == 2
    mechanics = fem.precompute(scene, refine_half_extent_m=(21e-3, 4e-3))
    bp, result = solve(scene, mechanics, tilted_pose_mm((0, 0, -3)))
    assert_sound(scene, mechanics, bp, result)


def test_vessel_wall_1000_times_stiffer(scene_path):
    scene = phantom(scene_path, **{"materials.vessel_wall.youngs_modulus_kPa": 20000})
    mechanics = fem.precompute(scene)
    bp, result = solve(scene, mechanics, tilted_pose_mm((0, 0, -4), 5))
    assert_sound(scene, mechanics, bp, result)


def test_grazing_contact(soft):
    """The probe's low end only just in the skin: the first skin nodes it reaches carry a small force.
    Contact is resolved at the mesh's nodes, so the graze is the shallowest press (in 0.05 mm steps) that
    puts a node 20 um inside the probe; on the coarse mesh's 2.5 mm spacing that is still under half a mm."""
    scene, mechanics = soft
    tilted = tilted_pose_mm((1, 0, -2), 3)
    for indentation_m in np.arange(0.05e-3, 0.5e-3 + 1e-9, 0.05e-3):
        pose = contact_pose(scene, tilted, indentation_m)
        if contact.ProbeIndenter(scene.probe, pose).signed_distance(mechanics.top_points_m).min() < -20e-6:
            break
    else:
        pytest.fail("no skin node is inside the probe within 0.5 mm of first contact")
    bp, result = solve(scene, mechanics, pose)
    assert bp.in_contact and bp.indentation_m == pytest.approx(indentation_m)
    assert 1 <= result.active.sum() <= 12
    assert_sound(scene, mechanics, bp, result)
    assert 0 < result.normal_force_n < 0.02


def test_probe_above_the_tissue_does_no_fem_work(soft, monkeypatch):
    scene, mechanics = soft
    monkeypatch.setattr(fem.Mechanics, "displacement_from_forces",
                        lambda *a: pytest.fail("FEM work for a probe that does not touch"))
    bp, result = solve(scene, mechanics, tilted_pose_mm((0, 0, 0.5)))
    assert not bp.in_contact and not result.in_contact and result.stages == () and not result.problems
    u = displacement_at(mechanics, result.point_displacement_m, np.array([[0, 0, -0.01], [0, 0, 0.01]]))
    assert np.array_equal(u[0], np.zeros(3)) and np.all(np.isnan(u[1]))
    largest, inflow = displacement_bounds_in_box(mechanics, result.point_displacement_m, bp.pose,
                                                 [-0.01] * 3, [0.01] * 3, 2e-3)
    assert largest == 0.0 and not inflow.any()


def test_probe_half_off_the_edge(soft):
    scene, mechanics = soft
    bp, result = solve(scene, mechanics, tilted_pose_mm((30, 0, -2), 0))
    assert bp.in_contact and bp.indentation_m == pytest.approx(2e-3)
    assert_sound(scene, mechanics, bp, result)
    bp_off, off = solve(scene, mechanics, tilted_pose_mm((60, 0, -2), 0))
    assert not bp_off.in_contact and not off.in_contact


def test_sudden_pose_jump_is_history_free(soft):
    scene, mechanics = soft
    first = tilted_pose_mm((-5, 0, -2), 5)
    jumped = tilted_pose_mm((5, 0, -2), 5)
    solve(scene, mechanics, first)
    bp, after_jump = solve(scene, mechanics, jumped)
    assert_sound(scene, mechanics, bp, after_jump)
    fem._MEMORY.clear()
    fresh_mechanics = fem.precompute(scene)
    _, fresh = solve(scene, fresh_mechanics, jumped)
    assert np.array_equal(after_jump.nodal_forces_n, fresh.nodal_forces_n)
    points = np.random.default_rng(1).uniform([-0.015, -0.003, -0.02], [0.015, 0.003, 0], (2000, 3))
    assert np.array_equal(displacement_at(mechanics, after_jump.point_displacement_m, points),
                          displacement_at(fresh_mechanics, fresh.point_displacement_m, points), equal_nan=True)


def test_too_deep_is_a_clear_error(soft):
    scene, mechanics = soft
    with pytest.raises(contact.ContactError, match="exceeds the limit"):
        solve(scene, mechanics, tilted_pose_mm((0, 0, -20)))
    # Within the depth limit, but a 30 degree probe end pressed in that far (13.7 mm) folds the tissue under it
    # over: det F averaged over 3 mm cubes about -1, strain 1.7.
    pose = tilted_pose_mm((0, 0, -3), 30)
    bp, frictionless = solve(scene, mechanics, pose, friction=None)
    assert frictionless.converged and np.all(np.isfinite(frictionless.surface_displacement_m))
    assert frictionless.averaged_min_det_f < 0 < frictionless.inverted_elements
    assert any("folds the tissue over" in p for p in frictionless.problems)
    # With friction on elements turned inside out (det F about -3) the stick-slip iterations need not settle:
    # the frame is refused all the same, naming the fold beside the iterations.
    bp, result = solve(scene, mechanics, pose)
    assert np.all(np.isfinite(result.surface_displacement_m)) and result.min_det_f < 0
    with pytest.raises(contact.ContactError, match="folds the tissue over"):
        result.require_sound()


def test_displacement_at_points_and_in_a_box(soft):
    scene, mechanics = soft
    pose = tilted_pose_mm((0, 0, -3))
    bp, result = solve(scene, mechanics, pose)
    field = result.point_displacement_m
    nodes = mechanics.points_m[:500]
    u = displacement_at(mechanics, field, nodes)
    assert np.allclose(u, field[:500], atol=1e-15)
    lumen = np.array([[0.0, 0.0, -0.012], [0.0, 5e-3, -0.0125]])
    assert np.all(np.isnan(displacement_at(mechanics, field, lumen)))
    lower, upper, reach = np.array([-0.02, -0.003, 0]), np.array([0.02, 0.003, 0.02]), 2e-3
    largest, inflow = displacement_bounds_in_box(mechanics, field, pose, lower, upper, reach)
    q = pose.to_probe(mechanics.points_m)
    near = np.all((q >= lower - reach) & (q <= upper + reach), axis=1)
    assert largest == np.linalg.norm(field[near], axis=1).max()
    assert 0.5 * bp.indentation_m < largest <= bp.indentation_m * (1 + 1e-6)  # nothing outruns the probe
    # Tissue flows in through the face under the probe, by about the indentation, and hardly through the
    # deep face, which it moves away from.
    assert 0.5 * bp.indentation_m < inflow[0, 2] <= bp.indentation_m * (1 + 1e-6) and inflow[1, 2] < 0.1e-3
    assert displacement_bounds_in_box(mechanics, field, pose, lower + 1, upper + 1, reach)[0] == 0.0
