"""Adhesion friction with memory: bounds, sliding drag and hysteresis, and the history across frames."""
import numpy as np
import pytest

from deformus_ros.backprojection import back_project
from deformus_ros.experiments import vessel_ring
from deformus_ros.mechanics import assembly, contact
from deformus_ros.mechanics.fields import displacement_at
from deformus_ros import pipeline
from deformus_ros.pipeline import Simulator
from deformus_ros.pose import tilted_pose_mm
from deformus_ros.scene import Friction, load_scene

FULLY_STUCK = Friction(tau0_pa=1e12, alpha=0.0)  # a limit no contact node reaches


@pytest.fixture(scope="module")
def coarse(scene_path):
    scene = load_scene(scene_path, ["mesh.level=coarse"])
    return scene, assembly.precompute(scene)


def along_normal(scene, x_mm, tilt_deg, indentation_mm):
    """The probe tilted about its elevation axis, pressed `indentation_mm` along its beam from first contact."""
    pressed = tilted_pose_mm([x_mm, 0, -5], tilt_about_elevation_deg=tilt_deg)
    reference = back_project(scene.probe, scene.box, pressed).reference_pose
    return reference.moved_to(reference.position_m + reference.beam_direction * indentation_mm * 1e-3)


def solve(scene, mechanics, pose, friction, history=None):
    result = contact.solve_contact(mechanics, scene.probe, pose, back_project(scene.probe, scene.box, pose),
                                   friction, history)
    result.require_sound()
    return result


def vessel_shift(scene, mechanics, result):
    return displacement_at(mechanics, result.point_displacement_m, vessel_ring(scene)).mean(axis=0)


@pytest.mark.parametrize("tilt_deg, indentation_mm", [(0, 2), (20, 3)])
def test_adhesion_lies_between_frictionless_and_fully_stuck(coarse, tilt_deg, indentation_mm):
    scene, mechanics = coarse
    pose = along_normal(scene, 0, tilt_deg, indentation_mm)
    results = {name: solve(scene, mechanics, pose, friction)
               for name, friction in (("frictionless", None), ("adhesion", scene.friction),
                                      ("stuck", FULLY_STUCK))}
    # The friction stage runs whenever the law and the contact call for it, straight-down indentation too.
    assert results["adhesion"].stages == ("contact", "friction")
    # The scene is symmetric about y = 0, and about x = 0 for the untilted probe: those components are zero
    # but for the mesh's asymmetry, whose sign is arbitrary (frictionless, the skin slides freely, and on the
    # coarse mesh they reach 10 % of the vector's size). Adhesion's lie within the largest of the two limits';
    # every other component lies between the limits.
    symmetric = np.array([tilt_deg == 0, True, False])
    for quantity in (lambda r: r.contact_force_n, lambda r: vessel_shift(scene, mechanics, r)):
        free, adhesion, stuck = (quantity(results[name]) for name in ("frictionless", "adhesion", "stuck"))
        noise = 0.02 * np.linalg.norm(adhesion)
        envelope = np.maximum(np.abs(free), np.abs(stuck))
        lower = np.where(symmetric, -envelope, np.minimum(free, stuck)) - noise
        upper = np.where(symmetric, envelope, np.maximum(free, stuck)) + noise
        assert np.all((lower <= adhesion) & (adhesion <= upper)), (free, adhesion, stuck)
    # Holding the skin makes the tissue stiffer under the probe.
    normal = {name: r.normal_force_n for name, r in results.items()}
    assert normal["frictionless"] < normal["adhesion"] < normal["stuck"]


@pytest.fixture(scope="module")
def coarse_patched(scene_path):
    scene = load_scene(scene_path, ["mesh.level=coarse", "mesh.elements_per_volume_patch=4"])
    return scene, assembly.precompute(scene)


@pytest.mark.parametrize("phantom", ["coarse", "coarse_patched"])
def test_a_node_stuck_on_the_rounded_edge_is_held_where_its_anchor_meets_the_probe(phantom, request):
    """A first frame anchors the skin where the probe, moved rigidly, carries it: on a tilted probe's rounded
    edge that can be millimetres outside the probe. A sticking node is held at the probe point closest to its
    anchor. Re-projected instead onto the tangent plane at its own closest point, a node anchored d outside a
    fillet of radius r moves by a gain of -d / r an iteration: beyond one fillet radius it jumped between two
    planes for ever, and this frame was refused as not converged. On the patched mesh a node begins to stick
    in what was the last iteration: the iterations go on until it is at its point (it was 7 um off)."""
    scene, mechanics = request.getfixturevalue(phantom)
    pose = tilted_pose_mm((3, 4, -2), 12)
    back_projection = back_project(scene.probe, scene.box, pose)
    result = solve(scene, mechanics, pose, scene.friction)
    stuck = result.stick & result.active
    points = result.surface_points_m[stuck]
    anchors = points + back_projection.rigid_displacement(points)
    distance, normal = contact.ProbeIndenter(scene.probe, pose).closest(anchors)
    assert (distance > scene.probe.fillet_radius_m).any()  # the case that cycled
    held = points + result.surface_displacement_m[stuck]
    assert np.abs(held - (anchors - distance[:, None] * normal)).max() < 1e-12


def test_sliding_drags_the_vessel_until_it_slips_and_reversing_shows_hysteresis(coarse):
    scene, mechanics = coarse
    forward = np.arange(0.0, 3.01, 0.5)
    path = np.concatenate([forward, forward[-2::-1]])

    def slide(friction):
        history, rows = None, []
        for x_mm in path:
            result = solve(scene, mechanics, tilted_pose_mm((x_mm, 0, -2)), friction, history)
            history = result.history
            rows.append((result.contact_force_n[0], vessel_shift(scene, mechanics, result)[0]))
        return np.array(rows)

    adhesion, frictionless = slide(scene.friction), slide(None)
    n = len(forward)
    lateral_force, vessel_x = adhesion[:n, 0], adhesion[:n, 1]
    # Dragged along with the probe, by less than the probe moved.
    drag = vessel_x - frictionless[:n, 1]
    assert np.all(np.diff(drag[:4]) > 0)
    assert 0 < drag[-1] < forward[-1] * 1e-3
    # The lateral force rises while the skin sticks, then plateaus once it slips.
    steps = np.diff(lateral_force)
    assert steps[0] > 0 and abs(steps[-1]) < 0.5 * steps[0]
    assert lateral_force[-1] > 0.2 * abs(frictionless[:n, 0]).max() + 0.1
    # Back along the same path the force and the vessel lag behind: hysteresis.
    back_force, back_x = adhesion[n - 1:, 0][::-1], adhesion[n - 1:, 1][::-1]
    # The first step back the skin sticks again and the force falls by what the first stuck step forward
    # raised it; further back the skin slips the other way, and the force lags by most of its range.
    assert abs((lateral_force[-1] - back_force[-2]) - steps[0]) < 0.2 * steps[0]
    assert np.all(back_force[:-2] < lateral_force[:-2] - 0.25 * lateral_force[-1])
    assert np.all(back_x[:-1] < vessel_x[:-1])
    # Frictionless, the solution depends on the pose alone: no drag, no hysteresis.
    assert np.array_equal(frictionless[:n], frictionless[n - 1:][::-1])


def test_history_is_kept_along_a_sequence_forgotten_after_a_jump_and_repeatable(coarse):
    scene, mechanics = coarse
    first, second = tilted_pose_mm((0, 0, -2)), tilted_pose_mm((1, 0, -2))
    carried = solve(scene, mechanics, second, scene.friction, solve(scene, mechanics, first, scene.friction).history)
    fresh = solve(scene, mechanics, second, scene.friction)
    assert carried.contact_force_n[0] > fresh.contact_force_n[0] + 0.02  # dragged from where it stuck
    again = solve(scene, mechanics, second, scene.friction, solve(scene, mechanics, first, scene.friction).history)
    assert np.array_equal(again.point_displacement_m, carried.point_displacement_m)
    # A jump beyond friction.history_reset_mm starts afresh.
    far = tilted_pose_mm((1 + scene.friction.history_reset_m * 1e3 + 0.5, 0, -2))
    jumped = solve(scene, mechanics, far, scene.friction, carried.history)
    assert np.array_equal(jumped.point_displacement_m, solve(scene, mechanics, far, scene.friction).point_displacement_m)


def test_the_simulator_carries_friction_through_a_sequence(scene_path, coarse):
    scene, _ = coarse
    simulator = Simulator(scene, "preview")
    first, second = tilted_pose_mm((0, 0, -2)), tilted_pose_mm((1, 0, -2))
    simulator.deform(first)
    carried = simulator.deform(second).contact.contact_force_n
    simulator.forget_contact()
    fresh = simulator.deform(second).contact.contact_force_n
    assert carried[0] > fresh[0] + 0.02
    # Losing contact forgets where the skin stuck.
    simulator.deform(first)
    simulator.deform(tilted_pose_mm((0, 0, 3)))
    assert np.array_equal(simulator.deform(second).contact.contact_force_n, fresh)



@pytest.fixture(scope="module")
def default_simulator(scene_path):
    return Simulator(load_scene(scene_path), "preview")


@pytest.fixture(scope="module")
def one_across_simulator(scene_path):
    """The default level with one element across the vessel wall (the default mesh before the wall had two),
    where the long elevation slide below lost its drag every few millimetres."""
    return Simulator(load_scene(scene_path, ["mesh.elements_across_wall=0"]), "preview")


def _slide_along_elevation(simulator, stop_mm):
    """Untilted at 2 mm, 0.5 mm steps along y: each frame's Deformation."""
    simulator.forget_contact()
    return [simulator.deform(tilted_pose_mm((0, y_mm, -2)))  # refused: PoseError
            for y_mm in np.arange(0.0, stop_mm + 1e-9, 0.5)]


def _lateral_force(frames):
    return np.array([f.contact.contact_force_n[1] for f in frames])


def test_a_slide_along_the_elevation_converges_through_full_slip_and_keeps_its_drag(default_simulator):
    """Along the 5 mm elevation the contact comes to slip within a few steps (all but a few low-pressure
    rim nodes). Nothing then holds it sideways but the probe's end fillets, and the slip directions' fixed
    point is unstable (they flipped for ever between two sides before their turns were relaxed): every frame
    must converge. The frame after full slip continues from the dragged skin, not from the undeformed skin's
    contact (which let it go)."""
    frames = _slide_along_elevation(default_simulator, 3.0)
    forces = _lateral_force(frames)
    # By the last steps only low-pressure rim nodes still stick: a few per cent of the load.
    stuck_load = [np.abs(f.contact.nodal_forces_n[f.contact.stick & f.contact.active, 2]).sum()
                  / np.abs(f.contact.nodal_forces_n[f.contact.active, 2]).sum() for f in frames]
    assert stuck_load[-2] <= 0.05, stuck_load
    assert np.all(np.diff(forces[:-1]) > 0) and forces[-2] > 0.25, forces
    assert forces[-1] > 0.8 * forces[-2], forces


@pytest.mark.parametrize("simulator", ["default_simulator", "one_across_simulator"])
def test_the_drag_along_the_elevation_holds_in_a_long_slide(simulator, request):
    """In full slip the drag holds its plateau (it collapsed every few millimetres while nodes entering
    contact during a frame were anchored where the undragged skin would be, and while rows of pulling nodes
    were released all at once)."""
    frames = _slide_along_elevation(request.getfixturevalue(simulator), 8.0)
    forces = _lateral_force(frames)
    slipping = np.flatnonzero(forces >= 0.9 * forces.max())[0]
    assert slipping <= 8, forces
    assert np.all(forces[slipping:] > 0.5 * forces.max()), forces  # a collapse fell to a tenth
    assert not any(f.friction_incomplete for f in frames)


def test_a_frame_whose_friction_is_incomplete_is_flagged(one_across_simulator, monkeypatch):
    """A frame whose friction stage carried some of its contact nodes without friction (nodes that cycled
    between states) says so once their share passes MAX_FRICTIONLESS_SHARE: with that share set to zero,
    exactly the frames with any such node are flagged (this slide has a few)."""
    monkeypatch.setattr(pipeline, "MAX_FRICTIONLESS_SHARE", 0.0)
    frames = _slide_along_elevation(one_across_simulator, 8.0)
    carried = [f.contact.frictionless_nodes > 0 for f in frames]
    assert any(carried) and not all(carried), carried
    assert [f.friction_incomplete for f in frames] == carried
