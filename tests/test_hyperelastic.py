"""Large strain: the neo-Hookean element against closed forms, its contact against the linear model."""
import numpy as np
import pytest
import scipy.optimize
import scipy.spatial
import scipy.sparse.linalg as spla

from deformus_ros.backprojection import back_project
from deformus_ros.mechanics import assembly as fem
from deformus_ros.mechanics import contact, large_contact
from deformus_ros.mechanics.fields import averaged_deformation
from deformus_ros.mechanics.hyperelastic import neo_hookean
from deformus_ros.mechanics.mesh import tet_faces
from deformus_ros.mechanics.volume_patches import volume_patches
from deformus_ros.pipeline import Simulator
from deformus_ros.pose import tilted_pose_mm
from deformus_ros.scene import load_scene
from deformus_ros.trajectory import paper_indentation_sequence

YOUNG_PA, POISSON = 20e3, 0.45
MU = YOUNG_PA / (2 * (1 + POISSON))
LAMBDA = YOUNG_PA * POISSON / ((1 + POISSON) * (1 - 2 * POISSON))
SIDE_M = 10e-3

pytestmark = pytest.mark.usefixtures("isolated_fem_cache")


def cube(order=1, n=3, elements_per_patch=1):
    """A SIDE_M cube of tetrahedra (scikit-fem), its points and each point's DOFs."""
    from skfem import MeshTet
    mesh = MeshTet.init_tensor(*[np.linspace(0, SIDE_M, n + 1)] * 3)
    points, elements = mesh.p.T, mesh.t.T
    if order == 2:
        points = np.vstack([points, mesh.p[:, mesh.edges].mean(axis=1).T])
        elements = np.hstack([elements, mesh.nvertices + mesh.t2e.T])
    point_dofs = np.arange(3 * len(points)).reshape(-1, 3)
    patch = volume_patches(elements, np.zeros(len(elements), int), elements_per_patch)
    assert patch.max() + 1 < len(elements) or elements_per_patch == 1  # real patches where asked for
    model = neo_hookean(points, elements, point_dofs, order, np.full(len(elements), YOUNG_PA),
                        np.full(len(elements), POISSON), patch if order == 1 else None)
    return model, points, point_dofs


def solve_prescribed(model, prescribed_dofs, values, start):
    """Newton with a direct solve: the given DOFs held at `values`, the others in equilibrium."""
    u = start.copy()
    u[prescribed_dofs] = values
    free = np.setdiff1d(np.arange(model.n_dofs), prescribed_dofs)
    for _ in range(30):
        force, tangent, _, min_j = model.evaluate(u)
        assert min_j > 0
        if np.linalg.norm(force[free]) < 1e-13 * max(np.linalg.norm(force), 1e-300):
            return u, force
        u[free] -= spla.spsolve(tangent[free][:, free].tocsc(), force[free])
    raise AssertionError("Newton did not converge")


# A homogeneous state gives every element and volume patch the same J: patches must not change it.
@pytest.mark.parametrize("order, elements_per_patch", [(1, 1), (1, 4), (2, 1)])
@pytest.mark.parametrize("strain", [0.2, 0.4])
def test_uniaxial_compression_matches_the_closed_form(order, elements_per_patch, strain):
    model, points, dofs = cube(order, elements_per_patch=elements_per_patch)
    stretch = 1 - strain

    def lateral_stress(lateral):  # P_xx of F = diag(lateral, lateral, stretch): zero on the free sides
        return MU * (lateral - 1 / lateral) + LAMBDA * np.log(stretch * lateral ** 2) / lateral

    lateral = scipy.optimize.brentq(lateral_stress, 0.5, 2.0, xtol=1e-15)
    axial_stress = MU * (stretch - 1 / stretch) + LAMBDA * np.log(stretch * lateral ** 2) / stretch
    # Symmetry planes x = 0, y = 0, z = 0 (rollers) and the top pressed down: a homogeneous uniaxial state.
    on = {axis: np.isclose(points[:, axis], 0) for axis in range(3)}
    top = np.isclose(points[:, 2], SIDE_M)
    held = np.concatenate([dofs[on[0], 0], dofs[on[1], 1], dofs[on[2], 2], dofs[top, 2]])
    values = np.concatenate([np.zeros(on[0].sum() + on[1].sum() + on[2].sum()), np.full(top.sum(), -strain * SIDE_M)])
    start = np.zeros(model.n_dofs)
    start[dofs[:, 2]] = -strain * points[:, 2]  # the axial part; the sides must find their own expansion
    u, force = solve_prescribed(model, held, values, start)
    far = np.isclose(points[:, 0], SIDE_M)
    np.testing.assert_allclose(u[dofs[far, 0]], (lateral - 1) * SIDE_M, rtol=1e-10)
    # The top's nodal reactions add up to the first Piola-Kirchhoff stress times the reference area.
    np.testing.assert_allclose(force[dofs[top, 2]].sum(), axial_stress * SIDE_M ** 2, rtol=1e-10)
    assert abs(axial_stress) > 0.2 * YOUNG_PA * strain  # a real load, not a vacuous comparison


@pytest.mark.parametrize("order, elements_per_patch", [(1, 1), (1, 4), (2, 1)])
@pytest.mark.parametrize("shear", [0.2, 0.4])
def test_simple_shear_matches_the_closed_form(order, elements_per_patch, shear):
    model, points, dofs = cube(order, elements_per_patch=elements_per_patch)
    boundary = np.any(np.isclose(points, 0) | np.isclose(points, SIDE_M), axis=1)
    held = dofs[boundary].ravel()
    affine = np.zeros_like(points)
    affine[:, 0] = shear * points[:, 1]
    start = affine.ravel() + 0.02 * SIDE_M * np.sin(1e3 * points).ravel()  # the interior must find it
    u, force = solve_prescribed(model, held, affine[boundary].ravel(), start)
    np.testing.assert_allclose(u[dofs].reshape(-1, 3), affine, atol=1e-12 * SIDE_M)
    volume = SIDE_M ** 3
    # Virtual work of the nodal forces on d u / d gamma = y e_x is P_xy V; closed form P_xy = mu gamma.
    np.testing.assert_allclose(force[dofs[:, 0]] @ points[:, 1], MU * shear * volume, rtol=1e-10)
    # Energy mu gamma^2 / 2 per volume (J = 1).
    np.testing.assert_allclose(model.evaluate(u, tangent=False)[2], MU * shear ** 2 / 2 * volume, rtol=1e-10)


@pytest.mark.parametrize("elements_per_patch", [1, 4])
def test_tangent_at_rest_is_the_linear_stiffness_and_consistent_away_from_it(scene_path, elements_per_patch):
    scene = load_scene(scene_path, ["mesh.level=coarse", f"mesh.elements_per_volume_patch={elements_per_patch}"])
    mechanics = fem.precompute(scene)
    from deformus_ros.mechanics.hyperelastic import model_for
    model = model_for(mechanics, scene)
    _, tangent, energy, _ = model.evaluate(np.zeros(model.n_dofs))
    assert energy == 0.0
    assert abs(tangent - mechanics.stiffness).max() <= 1e-12 * abs(mechanics.stiffness).max()
    rng = np.random.default_rng(0)
    u, du = rng.normal(size=(2, model.n_dofs)) * [[1e-5], [1e-9]]
    force, tangent, _, _ = model.evaluate(u)
    difference = (model.evaluate(u + du, False)[0] - model.evaluate(u - du, False)[0]) / 2
    assert np.linalg.norm(difference - tangent @ du) <= 1e-6 * np.linalg.norm(difference)


@pytest.mark.parametrize("elements_per_patch", [1, 4])
def test_the_parallel_assembly_is_the_serial_one_and_repeats_bit_for_bit(scene_path, elements_per_patch):
    # The patches are assembled in parts at once, each into its own arrays: every patch exactly once.
    from deformus_ros.mechanics.hyperelastic import _assemble_range, model_for
    scene = load_scene(scene_path, ["mesh.level=coarse", f"mesh.elements_per_volume_patch={elements_per_patch}"])
    model = model_for(fem.precompute(scene), scene)
    u = np.random.default_rng(1).normal(size=model.n_dofs) * 1e-4
    force, tangent, energy, min_j = model.evaluate(u)
    serial_force, serial_data = np.zeros(model.n_dofs), np.zeros(len(model.indices))
    serial_energy, serial_min_j = _assemble_range(0, len(model.patch_first) - 1, u, serial_force, serial_data,
                                                  True, model.kernel_arguments())
    assert np.allclose(force, serial_force, rtol=0, atol=1e-12 * np.abs(serial_force).max())
    assert np.allclose(tangent.data, serial_data, rtol=0, atol=1e-12 * np.abs(serial_data).max())
    assert energy == pytest.approx(serial_energy, rel=1e-12) and min_j == serial_min_j
    again = model.evaluate(u)
    assert np.array_equal(again[0], force) and np.array_equal(again[1].data, tangent.data)
    assert again[2] == energy


@pytest.fixture(scope="module")
def coarse(scene_path):
    scene = load_scene(scene_path, ["mesh.level=coarse"])
    return scene, fem.precompute(scene)


def test_agrees_with_the_linear_model_at_small_indentation(coarse):
    scene, mechanics = coarse
    pose = tilted_pose_mm([0, 0, -0.2], 0.0)
    bp = back_project(scene.probe, scene.box, pose)
    linear = contact.solve_contact(mechanics, scene.probe, pose, bp, None)
    large, _ = large_contact.solve_large_contact(mechanics, scene, pose, bp)
    assert not large.problems
    assert abs(large.normal_force_n / linear.normal_force_n - 1) < 0.01
    vessel_top = np.array([[0.0, 0.0, -9e-3]])
    from deformus_ros.mechanics.fields import displacement_at
    shift = [displacement_at(mechanics, r.point_displacement_m, vessel_top)[0, 2] for r in (linear, large)]
    assert abs(shift[1] / shift[0] - 1) < 0.01


def test_a_deeper_frame_passes_every_check_and_a_warm_start_gives_the_same_solution(coarse):
    scene, mechanics = coarse
    pose = tilted_pose_mm([0, 0, -2.5], 0.0)
    bp = back_project(scene.probe, scene.box, pose)
    result, equilibrium = large_contact.solve_large_contact(mechanics, scene, pose, bp)
    _every_check_holds(result, mechanics, scene, pose)
    assert large_contact.STAGE in result.stages and "friction" not in result.stages
    linear = contact.solve_contact(mechanics, scene.probe, pose, bp, None)
    assert result.normal_force_n > linear.normal_force_n  # neo-Hookean stiffens in compression
    again, _ = large_contact.solve_large_contact(mechanics, scene, pose, bp, equilibrium)
    # Each loaded node ends within PENETRATION_TOLERANCE_M (0.1 um) of the probe, not on it exactly: at this
    # frame's contact stiffness (about 0.5 N/mm) that alone allows 5e-5 of the force. Measured: 2e-6.
    assert abs(again.normal_force_n / result.normal_force_n - 1) < 1e-5


def test_a_frame_carries_the_penalty_its_gaps_closed_with(coarse, monkeypatch):
    """The next frame one load step away starts from the penalty the last one's gaps closed with: not one
    raised after they had closed. With every multiplier update after the first raising it (trigger 0), the
    rule before raised it once more on the settled pass, tenfold."""
    scene, mechanics = coarse
    monkeypatch.setattr(large_contact, "PENALTY_GROWTH_TRIGGER", 0.0)
    penalties = []
    minimise = large_contact._TileSolver._minimise

    def recorded(self, *args):
        penalties.append((self.penalty_n_m, self.max_penalty_n_m))
        return minimise(self, *args)
    monkeypatch.setattr(large_contact._TileSolver, "_minimise", recorded)
    pose = tilted_pose_mm([0, 0, -1.0], 0.0)
    result, equilibrium = large_contact.solve_large_contact(mechanics, scene, pose,
                                                            back_project(scene.probe, scene.box, pose))
    _every_check_holds(result, mechanics, scene, pose)
    last_penalty, max_penalty = penalties[-1]
    assert last_penalty < max_penalty  # it could still be raised
    assert equilibrium.penalty_n_m == last_penalty


def test_a_tangent_is_assembled_only_where_a_newton_step_starts(coarse, monkeypatch):
    """Not at a point that already meets its tolerance: a line search's accepted trial, or where the next
    multiplier update's minimisation starts (a tangent takes about 60 ms on the default mesh)."""
    from deformus_ros.mechanics.hyperelastic import NeoHookean
    scene, mechanics = coarse
    tangents = []
    evaluate = NeoHookean.evaluate

    def counted(self, displacement, tangent=True):
        tangents.append(tangent)
        return evaluate(self, displacement, tangent)
    monkeypatch.setattr(NeoHookean, "evaluate", counted)
    pose = tilted_pose_mm([0, 0, -2.0], 0.0)
    result, _ = large_contact.solve_large_contact(mechanics, scene, pose, back_project(scene.probe, scene.box, pose))
    assert not result.problems and result.iterations > 3
    assert sum(tangents) == result.iterations



@pytest.mark.parametrize("order", [1, 2])
def test_contact_points_that_all_press_read_as_pressure_at_every_node(order):
    """One skin facet at the edge of the contact: its corners touch the probe unloaded, its centroid (and for
    P2 its edges' midpoints) press with 1 N along -z. The consistent nodal forces pull at a quadratic facet's
    corners (they weigh -1/9 at the centroid); the pressure reading shares each point's force by its weights'
    magnitudes, so it pushes at every node and keeps the total. A linear facet's forces read as they are."""
    import scipy.sparse as sp
    n_nodes = 3 if order == 1 else 6
    centroid = np.full(3, 1 / 3) if order == 1 else np.r_[np.full(3, -1 / 9), np.full(3, 4 / 9)]
    weights = sp.csr_matrix(np.vstack([np.eye(n_nodes), centroid[None]]))
    forces = np.tile([0.0, 0.0, -1.0], (n_nodes + 1, 1))
    forces[:3] = 0.0  # the corners
    consistent = weights.T @ forces
    read = large_contact._pressure_forces(weights, forces)
    assert np.allclose(read.sum(axis=0), forces.sum(axis=0), rtol=1e-14)
    assert np.all(read[:, 2] < 0)  # every node pushed into the tissue
    if order == 2:
        assert np.any(consistent[:3, 2] > 0)  # what the reading mends: a corner pulled out
    else:
        assert np.array_equal(read, consistent)

def _every_check_holds(result, mechanics, scene, pose):
    """The hard-case checks (load balance and convergence are enforced inside the solver), and the skin
    between the nodes out of the probe too: every skin facet's centroid, found here from the mesh's own
    boundary, outside the probe but for the depth a flat facet with its corners on the fillet cannot avoid
    (a quadratic facet bends with the fillet: none)."""
    assert result.problems == [] and result.converged
    assert result.min_det_f > 0 and result.max_penetration_m <= contact.PENETRATION_TOLERANCE_M
    assert result.min_contact_pressure_pa >= 0 and np.all(np.isfinite(result.point_displacement_m))
    faces, count = np.unique(tet_faces(mechanics.mesh.tets), axis=0, return_counts=True)
    skin = faces[(count == 1) & np.all(mechanics.points_m[faces, 2] > -1e-9, axis=1)]
    corners = mechanics.points_m[skin]
    moved_corners = corners + result.point_displacement_m[skin]
    if mechanics.order == 1:
        offsets = corners - corners.mean(axis=1, keepdims=True)
        unavoidable = np.linalg.eigvalsh(np.einsum("fia,fib->fab", offsets, offsets) / 3)[:, -1] / (
            2 * scene.probe.fillet_radius_m)
        deformed = moved_corners.mean(axis=1)
    else:  # the 6-node triangle's centroid: -1/9 at each corner, 4/9 at each edge's middle node
        gap_to_node, middles = scipy.spatial.cKDTree(mechanics.points_m).query(
            (corners + np.roll(corners, -1, axis=1)) / 2)
        assert gap_to_node.max() < 1e-9  # the middle nodes of straight edges, found by position
        moved_middles = mechanics.points_m[middles] + result.point_displacement_m[middles]
        unavoidable = 0.0
        deformed = (4 * moved_middles.sum(axis=1) - moved_corners.sum(axis=1)) / 9
    distance, _ = contact.ProbeIndenter(scene.probe, pose).closest(deformed)
    assert np.all(distance >= -unavoidable - contact.PENETRATION_TOLERANCE_M), (-distance - unavoidable).max()
    # what the frame reports of it (the facets wholly in the contact tile: those the probe can reach)
    assert result.max_facet_penetration_m == pytest.approx(max(0.0, (-distance - unavoidable).max()), abs=1e-12)


@pytest.mark.parametrize("elements_per_patch", [1, 4])
def test_the_penalty_is_scaled_by_the_stiffness_with_its_volumetric_modulus_capped(scene_path, elements_per_patch):
    """Above nu 0.45 the penalty's stiffness diagonal is that of the same tissue at nu 0.45 with the same shear
    modulus (an independent assembly of that scene); at or below it, the stiffness's own diagonal."""
    common = ["mesh.level=coarse", "mesh.element_order=1", f"mesh.elements_per_volume_patch={elements_per_patch}"]
    plain = load_scene(scene_path, common)
    mechanics = fem.precompute(plain)
    assert np.array_equal(large_contact._penalty_stiffness_diagonal(mechanics, plain), mechanics.stiffness.diagonal())
    nu = 0.47
    stiff = load_scene(scene_path, common + [f"materials.soft_tissue.poisson_ratio={nu}",
                                             f"materials.vessel_wall.poisson_ratio={nu}"])
    capped = load_scene(scene_path, common + [
        f"materials.soft_tissue.youngs_modulus_kPa={20 * 1.45 / (1 + nu)}",
        f"materials.vessel_wall.youngs_modulus_kPa={100 * 1.45 / (1 + nu)}"])
    stiff_mechanics, capped_mechanics = fem.precompute(stiff), fem.precompute(capped)
    assert np.array_equal(stiff_mechanics.points_m, capped_mechanics.points_m)
    diagonal = large_contact._penalty_stiffness_diagonal(stiff_mechanics, stiff)
    expected = capped_mechanics.stiffness.diagonal()
    assert np.abs(diagonal - expected).max() <= 1e-10 * expected.max()
    assert (stiff_mechanics.stiffness.diagonal() > 1.1 * diagonal).mean() > 0.5  # the cap changes it


def test_the_papers_sequence_runs_to_its_5_mm_frame(coarse):
    """Sec. 3.2: 30 deg tilt, 1 mm deeper each frame; the linear model refuses the last frame (det F < 0).
    Each frame starts from the previous one's equilibrium, as in the node."""
    scene, mechanics = coarse
    start, forces = None, []
    for stamped in paper_indentation_sequence(scene, frames=6):
        pose = stamped.to_pose()
        result, start = large_contact.solve_large_contact(mechanics, scene, pose,
                                                          back_project(scene.probe, scene.box, pose), start)
        _every_check_holds(result, mechanics, scene, pose)
        forces.append(result.normal_force_n)
    assert result.indentation_m > 4.9e-3
    assert np.all(np.diff(forces) > 0)  # deeper presses harder


def test_untilted_indentation_to_12_mm_passes_every_check(coarse):
    """Skin pressed round the probe's 2 mm fillets, where the earlier active-set Newton stalled from 4 mm and
    contact at the nodes alone stalled at 12 mm (skin folding round the fillet between nodes)."""
    scene, mechanics = coarse
    start, forces = None, []
    for depth_mm in (4.0, 8.0, 12.0):
        pose = tilted_pose_mm([0, 0, -depth_mm], 0.0)
        result, start = large_contact.solve_large_contact(mechanics, scene, pose,
                                                          back_project(scene.probe, scene.box, pose), start)
        _every_check_holds(result, mechanics, scene, pose)
        forces.append(result.normal_force_n)
    linear = contact.solve_contact(mechanics, scene.probe, pose, back_project(scene.probe, scene.box, pose), None)
    assert linear.min_det_f < 0 or linear.problems  # beyond the linear model's reach
    assert forces[1] > 2 * forces[0] and forces[2] > 1.5 * forces[1]  # neo-Hookean stiffens in compression


def test_a_1000_times_stiffer_vessel_wall_is_pressed_to_8_mm(scene_path):
    """A calcified wall (100 MPa) just under the probe: the skin between it and the probe is squeezed hard."""
    scene = load_scene(scene_path, ["mesh.level=coarse", "materials.vessel_wall.youngs_modulus_kPa=100000"])
    mechanics = fem.precompute(scene)
    start, forces = None, []
    for depth_mm in (4.0, 8.0):
        pose = tilted_pose_mm([0, 0, -depth_mm], 0.0)
        result, start = large_contact.solve_large_contact(mechanics, scene, pose,
                                                          back_project(scene.probe, scene.box, pose), start)
        _every_check_holds(result, mechanics, scene, pose)
        forces.append(result.normal_force_n)
    assert forces[1] > 2 * forces[0]


def test_a_load_step_newton_cannot_finish_is_halved(scene_path, monkeypatch):
    """With volume patches (a mesh that does not lock) the skin folds round the fillet between 7 and 8 mm,
    where Newton does not converge from the 7 mm equilibrium in its 40 iterations: that step is halved and
    the frame passes every check; allowed no cut, the same frame is refused."""
    scene = load_scene(scene_path, ["mesh.level=coarse", "mesh.elements_per_volume_patch=4"])
    mechanics = fem.precompute(scene)

    def press(depth_mm, start):
        pose = tilted_pose_mm([0, 0, -depth_mm], 0.0)
        return large_contact.solve_large_contact(mechanics, scene, pose, back_project(scene.probe, scene.box, pose),
                                                 start)

    _, at_4_mm = press(4.0, None)
    with monkeypatch.context() as patched:
        patched.setattr(large_contact, "MAX_LOAD_STEP_CUTS", 0)
        with pytest.raises(contact.ContactError, match="did not converge in 40 Newton iterations"):
            press(8.0, at_4_mm)
    result, _ = press(8.0, at_4_mm)
    _every_check_holds(result, mechanics, scene, tilted_pose_mm([0, 0, -8.0], 0.0))


def test_a_probe_that_only_touches_the_skin_gets_the_unloaded_tissue(coarse):
    """The paper's first frame touches the skin at 30 deg without pressing it: no force, no displacement
    (this frame used to be refused as "no node stays in contact")."""
    scene, mechanics = coarse
    pose = paper_indentation_sequence(scene, frames=1)[0].to_pose()
    bp = back_project(scene.probe, scene.box, pose)
    assert bp.in_contact and bp.indentation_m < 1e-12
    result, equilibrium = large_contact.solve_large_contact(mechanics, scene, pose, bp)
    assert result.problems == [] and result.converged
    assert result.normal_force_n == 0.0 and not result.active.any()
    assert not np.any(equilibrium.displacement)


def test_beyond_its_reach_the_model_refuses_clearly(coarse):
    scene, mechanics = coarse
    pose = tilted_pose_mm([0, 0, -30.0], 0.0)
    bp = back_project(scene.probe, scene.box, pose)
    with pytest.raises(contact.ContactError, match="indentation 30.00 mm exceeds"):
        large_contact.solve_large_contact(mechanics, scene, pose, bp)


def test_the_strain_measure_reads_a_homogeneous_strain_exactly(coarse):
    _, mechanics = coarse
    field = np.zeros_like(mechanics.points_m)
    field[:, 2] = -0.15 * mechanics.points_m[:, 2]  # 15 % compression along z everywhere
    strain, det_f = averaged_deformation(mechanics, field)
    assert strain == pytest.approx(0.15, rel=1e-9) and det_f == pytest.approx(0.85, rel=1e-9)
    assert averaged_deformation(mechanics, None) == (0.0, 1.0)
    field[0] = np.nan  # a field not known somewhere has no measure, not a small one
    assert np.isnan(averaged_deformation(mechanics, field)).all()


def test_the_pipeline_runs_the_chosen_model_and_says_so(scene_path):
    scene = load_scene(scene_path, ["mesh.level=coarse", "mechanics.model=neo_hookean"])
    simulator = Simulator(scene)
    deformation = simulator.deform(tilted_pose_mm([0, 0, -1.0], 0.0))
    assert large_contact.STAGE in deformation.stage_seconds
    assert "friction" not in deformation.stage_seconds and "contact" not in deformation.stage_seconds
    linear = Simulator(load_scene(scene_path, ["mesh.level=coarse", "mechanics.model=linear"]))
    assert large_contact.STAGE not in linear.deform(tilted_pose_mm([0, 0, -1.0], 0.0)).stage_seconds
