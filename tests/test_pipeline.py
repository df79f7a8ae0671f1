"""Per-pose pipeline: effect selection ("simulate only what the scene calls for"), determinism, bad poses."""
import numpy as np
import pytest

import deformus_ros.mechanics.assembly as fem_module
import deformus_ros.mechanics.contact as contact_module
from deformus_ros.coupling import _closed_below_resolution, coupled_elements
from deformus_ros.pipeline import Simulator, resolve_effects
from deformus_ros.pose import PoseError, parse_pose_mm, tilted_pose_mm
from deformus_ros.scene import load_scene

PRESET = "preview"


@pytest.fixture(scope="module")
def simulator(scene):
    sim = Simulator(scene, PRESET)
    sim.prepare()
    return sim


def _forbid(monkeypatch, module, name):
    def fail(*args, **kwargs):
        raise AssertionError(f"{module.__name__}.{name} was called but the frame needs no such work")
    monkeypatch.setattr(module, name, fail)


def test_probe_above_the_tissue_builds_and_solves_nothing(scene_path, monkeypatch):
    _forbid(monkeypatch, fem_module, "precompute")
    _forbid(monkeypatch, contact_module, "solve_contact")
    sim = Simulator(load_scene(scene_path), PRESET)
    frame = sim.simulate(tilted_pose_mm([0, 0, 3]))
    assert "contact" not in frame.stages and "fem_precompute" not in frame.stages
    assert frame.indentation_m == 0 and frame.contact_force_n is None and frame.max_displacement_m == 0
    # 3 mm of air between probe and skin, beyond the 1 mm gel layer: nothing couples, nothing echoes.
    assert "scatterers" not in frame.stages and len(frame.amplitudes) == 0
    assert not frame.envelope.any() and not frame.bmode.any()


def test_probe_above_the_skin_images_through_the_gel_layer(scene_path):
    pose = parse_pose_mm("0 0 0.5 0 1 0 0")  # 0.5 mm above the skin, within the default 1 mm of gel
    frame = Simulator(load_scene(scene_path), PRESET).simulate(pose)
    assert "scatterers" in frame.stages and frame.envelope.max() > 0
    # Nothing lies between the face and the skin; the tissue starts 0.5 mm down.
    assert frame.scatterers_probe_m[:, 2].min() >= 0.5e-3 - 1e-12
    without_gel = Simulator(load_scene(scene_path, ["coupling.gel_thickness_mm=0"]), PRESET).simulate(pose)
    assert not without_gel.envelope.any()


def test_a_tilted_probe_couples_only_where_it_touches(simulator):
    scene = simulator.scene
    pose = tilted_pose_mm([0, 0, -1], 10)  # one end of the face is in the skin, the other in the air
    deformation = simulator.deform(pose)
    gel = coupled_elements(scene, pose, deformation.displacement_at)
    no_gel = coupled_elements(load_scene(scene.source, ["coupling.gel_thickness_mm=0"]), pose,
                              deformation.displacement_at)
    assert 0 < no_gel.sum() < gel.sum() < scene.probe.n_elements
    for mask in (gel, no_gel):  # one contiguous run of elements at one end of the array
        run = np.flatnonzero(mask)
        assert np.array_equal(run, np.arange(run[0], run[-1] + 1))
        assert run[0] == 0 or run[-1] == scene.probe.n_elements - 1
    assert np.all(gel[no_gel])
    # The image shows tissue under the coupled end only.
    frame = simulator.render(deformation)
    shallow = frame.z_m < 5e-3
    coupled_x = scene.probe.element_x_m[gel]
    under_coupled = (frame.x_m >= coupled_x.min()) & (frame.x_m <= coupled_x.max())
    far_end = np.abs(frame.x_m - scene.probe.element_x_m[~gel].mean()) < 1.5e-3
    assert frame.envelope[np.ix_(shallow, far_end)].mean() < 0.1 * frame.envelope[np.ix_(shallow, under_coupled)].mean()


def test_a_gap_in_the_coupling_narrower_than_a_skin_element_is_closed():
    """Inside a contact patch a single mesh node can come loose by tens of micrometres, a gap the
    mechanics does not resolve: a run of uncoupled elements narrower than one skin element between coupled
    ones is closed; a wider one, or one at an end of the array (the face off the skin), is not."""
    coupled = np.array([0, 1, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 1, 0], bool)  # gaps 1.2 and 1.8 mm
    closed = _closed_below_resolution(coupled, pitch_m=0.3e-3, skin_element_m=1.5e-3)
    np.testing.assert_array_equal(closed, np.array([0, 1, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0, 0, 1, 0], bool))


def test_a_non_finite_image_is_refused_not_shown_black(simulator, monkeypatch):
    from deformus_ros import imaging

    def non_finite(*args, **kwargs):
        raise imaging.ImagingError("envelope: 3 of 60000 values are not finite")

    monkeypatch.setattr(imaging, "simulate_image", non_finite)
    with pytest.raises(PoseError, match="imaging: envelope: 3 of 60000 values are not finite"):
        simulator.simulate(tilted_pose_mm([0, 0, -1]))


def test_rigid_scene_never_meshes_even_when_indented(scene_path, monkeypatch):
    _forbid(monkeypatch, fem_module, "precompute")
    sim = Simulator(load_scene(scene_path, ["effects.deformation=off"]), PRESET)
    frame = sim.simulate(tilted_pose_mm([0, 0, -2]))
    assert frame.indentation_m == pytest.approx(2e-3)
    assert not frame.effects.deformation and "contact" not in frame.stages


def test_frictionless_scene_skips_friction_work(scene_path, monkeypatch, simulator):
    frictionless = Simulator(load_scene(scene_path, ["friction.tau0_kPa=0", "friction.alpha=0"]), PRESET)
    assert frictionless.mechanics() is simulator.mechanics()  # same geometry: one precompute in memory
    seen = {}
    real = contact_module.solve_contact

    def spy(*args, **kwargs):
        seen["friction"] = args[4] if len(args) > 4 else kwargs.get("friction")
        return real(*args, **kwargs)

    monkeypatch.setattr(contact_module, "solve_contact", spy)
    frame = frictionless.simulate(tilted_pose_mm([0, 0, -2]))
    assert seen["friction"] is None and "friction" not in frame.stages and "contact" in frame.stages
    assert not resolve_effects(frictionless.scene, True).friction
    assert resolve_effects(simulator.scene, True).friction


def test_unchanged_pose_reuses_the_deformation(simulator):
    pose = tilted_pose_mm([1, 0, -2])
    first = simulator.simulate(pose)
    second = simulator.simulate(pose)
    assert "contact" in first.stages and "contact_reused" in second.stages and "contact" not in second.stages
    np.testing.assert_array_equal(first.bmode, second.bmode)


def test_same_scene_seed_and_poses_give_bit_identical_frames(scene):
    # Within the small-strain model: a 10 deg probe end 5.6 mm deep inverts elements under its rounded corner.
    poses = [tilted_pose_mm([0, 0, -1]), tilted_pose_mm([2, 0, -1.5], 5)]
    runs = []
    for _ in range(2):
        sim = Simulator(scene, PRESET)
        runs.append([sim.simulate(p) for p in poses])
    for a, b in zip(*runs):
        np.testing.assert_array_equal(a.bmode, b.bmode)
        np.testing.assert_array_equal(a.envelope, b.envelope)
        np.testing.assert_array_equal(a.scatterers_probe_m, b.scatterers_probe_m)


def test_indentation_deforms_and_reports_contact(simulator):
    frame = simulator.simulate(tilted_pose_mm([0, 0, -2]))
    assert frame.effects.deformation and frame.effects.friction and frame.effects.fov_expansion
    assert frame.indentation_m == pytest.approx(2e-3, abs=1e-9)
    assert frame.contact_force_n[2] < 0  # the probe pushes the tissue down
    assert 0 < frame.contact_area_m2 < 38.4e-3 * 5e-3 * 1.05
    assert 1e-3 < frame.max_displacement_m < 4e-3
    assert np.isfinite(frame.envelope).all()
    # No scatterer is imaged inside the probe, i.e. above the face.
    assert frame.scatterers_probe_m[:, 2].min() >= 0


def test_a_pose_far_from_the_phantom_is_rejected_with_its_value(simulator):
    with pytest.raises(PoseError, match=r"pose.position: got \[0.0, 0.0, 500.0\] mm"):
        simulator.simulate(tilted_pose_mm([0, 0, 500]))


def test_another_process_gives_bit_identical_frames(scene_path, scene):
    import hashlib
    import subprocess
    import sys
    code = ("import hashlib; from deformus_ros.scene import load_scene; from deformus_ros.pipeline import Simulator;"
            "from deformus_ros.pose import tilted_pose_mm;"
            f"sim = Simulator(load_scene({str(scene_path)!r}), {PRESET!r});"
            "h = hashlib.sha256();"
            "[h.update(f.envelope.tobytes() + f.scatterers_probe_m.tobytes()) for f in"
            " (sim.simulate(tilted_pose_mm([0, 0, -1])), sim.simulate(tilted_pose_mm([2, 0, -0.5], 10)))];"
            "print(h.hexdigest())")
    other = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    sim = Simulator(scene, PRESET)
    here = hashlib.sha256()
    for frame in (sim.simulate(tilted_pose_mm([0, 0, -1])), sim.simulate(tilted_pose_mm([2, 0, -0.5], 10))):
        here.update(frame.envelope.tobytes() + frame.scatterers_probe_m.tobytes())
    assert other == here.hexdigest()


@pytest.mark.parametrize("pose_text", ["10 0 -2 0 1 0 0", "0 20 -2 0 1 0 0"])
def test_contact_is_solved_anywhere_on_the_skin(simulator, pose_text):
    """Off the centre of the phantom (once outside the old fixed window), the probe still pushes the tissue
    with about the force it needs at the centre."""
    centre = simulator.simulate(parse_pose_mm("0 0 -2 0 1 0 0"))
    frame = simulator.simulate(parse_pose_mm(pose_text))
    assert "contact" in frame.stages and frame.contact_force_n[2] < 0 and frame.max_displacement_m > 1.5e-3
    assert abs(frame.contact_force_n[2] / centre.contact_force_n[2] - 1) < 0.2
    # The face pushed the skin down by the indentation, and nothing moved further down than the face.
    sinking = -simulator.deform(parse_pose_mm(pose_text)).contact.point_displacement_m[:, 2]
    assert 2e-3 * (1 - 1e-6) <= sinking.max() <= 2e-3 * (1 + 1e-6)


def test_force_is_continuous_across_tiles(scene_path):
    """Sliding along the vessel at constant indentation over a tile boundary (y = 15 mm): the force changes
    smoothly; the change of tile does not show. Frictionless: with friction the first steps of a slide build
    up the drag (several per cent a step, test_friction), which is the physics, not a boundary."""
    frictionless = Simulator(load_scene(scene_path, ["effects.friction=off"]), PRESET)
    forces, tiles = [], []
    for y_mm in (13.5, 14.0, 14.5, 15.0, 15.5, 16.0):
        deformation = frictionless.deform(parse_pose_mm(f"0 {y_mm} -2 0 1 0 0"))
        forces.append(np.linalg.norm(deformation.contact.contact_force_n))
        tiles.append(deformation.contact.tile.index)
    assert len(set(tiles)) == 2
    jumps = np.abs(np.diff(forces)) / np.array(forces[:-1])
    assert jumps.max() < 0.02


@pytest.mark.parametrize("orientation, tilt", [("1 0 0 0", "180.0"), ("0.7071068 0.7071068 0 0", "90.0")])
def test_a_beam_that_does_not_look_into_the_tissue_is_refused(simulator, orientation, tilt):
    with pytest.raises(PoseError, match=f"pose.orientation: the beam points {tilt} deg from straight down"):
        simulator.simulate(parse_pose_mm(f"0 0 -2 {orientation}"))


def test_an_unconverged_contact_is_refused_not_imaged(simulator, monkeypatch):
    monkeypatch.setattr(contact_module, "MAX_ACTIVE_SET_ITERATIONS", 1)
    with pytest.raises(PoseError, match="contact: the contact active set did not converge in 1 iterations"):
        simulator.simulate(tilted_pose_mm([0, 0.5, -2.5], 10))


def test_a_non_finite_field_is_refused(simulator, monkeypatch):
    real = fem_module.Mechanics.displacement_from_forces

    def poisoned(self, points, forces):
        u = real(self, points, forces)
        u[0] = np.nan
        return u

    monkeypatch.setattr(fem_module.Mechanics, "displacement_from_forces", poisoned)
    with pytest.raises(PoseError, match="displacement field is not finite at 1 nodes"):
        simulator.simulate(tilted_pose_mm([0, -0.5, -2.5]))


def test_penetration_outside_the_solved_tile_is_caught(simulator, monkeypatch):
    """A tile chosen too small (only the deepest nodes counted, no second attempt) lets nodes outside it
    pass into the probe: the frame check sees it and refuses the frame."""
    monkeypatch.setattr(contact_module, "CANDIDATE_GAP_M", -1.5e-3)
    monkeypatch.setattr(contact_module, "MAX_TILE_ATTEMPTS", 1)
    monkeypatch.setattr("deformus_ros.mechanics.condensation.TILE_MARGIN_M", 0.0)
    with pytest.raises(PoseError, match="the tissue penetrates the probe by"):
        simulator.simulate(tilted_pose_mm([0, 0, -2], 5))
    # With the retries it may take, the same pose is solved soundly on a tile that covers the contact.
    monkeypatch.setattr(contact_module, "MAX_TILE_ATTEMPTS", 3)
    frame = simulator.simulate(tilted_pose_mm([0, 0, -2.001], 5))
    assert frame.contact_force_n[2] < 0


def test_frame_command_refuses_a_beam_pointing_up(tmp_path):
    import subprocess
    import sys
    out = tmp_path / "frame.npz"
    run = subprocess.run([sys.executable, "-m", "deformus_ros.cli", "frame", "--pose", "0 0 -2 1 0 0 0",
                          "--preset", PRESET, "--out", str(out)], capture_output=True, text=True)
    assert run.returncode == 2 and "pose.orientation: the beam points 180.0 deg" in run.stderr
    assert not out.exists()


@pytest.mark.parametrize("indentation_m", [1e-3, 2e-3])
def test_a_frictionless_tilted_edge_pushes_straight_down(scene_path, simulator, indentation_m):
    """Contact on the true surface: a frictionless rounded edge of a 15 deg tilted probe, pressed along its
    tilted beam, pushes the skin along its normal, which sums to a vertical force; the old constraint planes
    frozen at the undeformed projection pushed sideways by about 20 % of the total."""
    from deformus_ros.backprojection import back_project
    frictionless = Simulator(load_scene(scene_path, ["friction.tau0_kPa=0", "friction.alpha=0"]), PRESET)
    assert frictionless.mechanics() is simulator.mechanics()
    scene = frictionless.scene
    reference = back_project(scene.probe, scene.box, tilted_pose_mm((-4.5, 0, -5), 15)).reference_pose
    pose = reference.moved_to(reference.position_m + indentation_m * reference.beam_direction)
    force = frictionless.deform(pose).contact.contact_force_n
    assert force[2] < 0 and abs(force[0]) < 0.05 * np.linalg.norm(force)


def test_a_linear_frame_reports_how_far_the_skin_between_its_contact_nodes_cuts_into_the_probe(simulator):
    """The linear contact holds the skin's nodes out of the probe, not the facets between them (README, "A
    limit of the linear contact"). Each frame reports the deepest facet centroid inside the probe beyond the
    depth a flat facet with its corners on the fillet cannot avoid: recomputed here from the mesh's own
    boundary and the frame's displacement at the facets' corners."""
    from deformus_ros.mechanics.mesh import tet_faces
    from deformus_ros.recording import frame_diagnostics
    simulator.forget_contact()
    pose = tilted_pose_mm([0, 0, -2])
    frame = simulator.simulate(pose)
    mechanics, probe = simulator.mechanics(), simulator.scene.probe
    faces, count = np.unique(tet_faces(mechanics.mesh.tets), axis=0, return_counts=True)
    skin = faces[(count == 1) & np.all(mechanics.points_m[faces, 2] > -1e-9, axis=1)]
    corners = mechanics.points_m[skin]
    offsets = corners - corners.mean(axis=1, keepdims=True)
    unavoidable = np.linalg.eigvalsh(np.einsum("fia,fib->fab", offsets, offsets) / 3)[:, -1] / (
        2 * probe.fillet_radius_m)
    moved = corners + frame.displacement_at(corners.reshape(-1, 3)).reshape(corners.shape)
    distance, _ = contact_module.ProbeIndenter(probe, pose).closest(moved.mean(axis=1))
    deepest = max(0.0, float((-distance - unavoidable).max()))
    assert frame.facet_penetration_m == pytest.approx(deepest, rel=1e-9)
    assert frame.facet_penetration_m > 0.05e-3  # 0.10 mm: the limit README states, reported, not hidden
    values = frame_diagnostics(frame)
    assert float(values["skin_facet_penetration_mm"]) == pytest.approx(frame.facet_penetration_m * 1e3, abs=1e-4)


def test_every_frame_reports_its_strain_and_flags_a_linear_one_beyond_the_limit(simulator):
    from deformus_ros.recording import frame_diagnostics
    gentle, firm = (simulator.simulate(tilted_pose_mm([0, 0, -depth])) for depth in (1, 3))
    limit = simulator.scene.mechanics.linear_strain_limit
    assert 0 < gentle.strain < limit < firm.strain  # about 0.08 and 0.24 on the default mesh
    assert not gentle.beyond_linear_limit and firm.beyond_linear_limit
    assert "strain" in firm.stages
    values = frame_diagnostics(firm)
    assert values["mechanics_model"] == "linear" and values["beyond_linear_strain_limit"] == "true"
    assert float(values["strain"]) == pytest.approx(firm.strain, abs=1e-4)



def test_the_linear_model_is_refused_where_it_folds_the_tissue_whatever_the_mesh(scene, scene_path):
    """Sec. 3.2 with friction carried from frame to frame, and untilted presses, at the coarse and default
    levels, both with the default level's volume patches (so that only the mesh differs: the coarse level's
    own plain P1 presses 10 % harder). Elements under the touching end invert at 3.9 mm on the default mesh
    and not there on the coarse one (where that happens depends on where the nodes fall); averaged over 3 mm
    cubes the strain agrees between the two, and the refusal follows det F averaged the same way: both serve
    the whole sequence (strained beyond the limit, flagged; the inverted elements reported) and 8 mm
    untilted, and both refuse 14 mm, where the linear solution folds the tissue over."""
    from deformus_ros.recording import frame_diagnostics
    from deformus_ros.trajectory import paper_indentation_sequence
    strains, inverted = {}, {}
    for level in ("coarse", "default"):
        level_scene = load_scene(scene_path, [f"mesh.level={level}", "mesh.elements_per_volume_patch=4"])
        sim = Simulator(level_scene, PRESET)
        sequence = [sim.deform(p.to_pose()) for p in paper_indentation_sequence(level_scene, frames=6)[1:]]
        strains[level] = np.array([d.strain for d in sequence])
        inverted[level] = [d.inverted_elements for d in sequence]
        assert all(d.beyond_linear_limit for d in sequence[1:]) and strains[level][-1] > 0.6
        sim.forget_contact()
        pressed = sim.deform(tilted_pose_mm([0, 0, -8]))
        assert pressed.inverted_elements > 0 and pressed.contact.averaged_min_det_f > 0
        sim.forget_contact()
        with pytest.raises(PoseError, match=r"contact: the deformation folds the tissue over \(det F averaged "
                                            r"over 3 mm cubes -0\.\d+"):
            sim.deform(tilted_pose_mm([0, 0, -14]))
    assert inverted["coarse"][3] == 0 < inverted["default"][3]  # the 3.9 mm frame
    assert np.all(np.abs(strains["coarse"][2:] / strains["default"][2:] - 1) < 0.1)  # 3, 3.9 and 5 mm
    frame = sim.render(sequence[3])  # the default mesh's 3.9 mm frame
    assert frame.inverted_elements == inverted["default"][3]
    values = frame_diagnostics(frame)
    assert values["inverted_elements"] == str(inverted["default"][3])
    assert float(values["averaged_det_f_min"]) == pytest.approx(sequence[3].averaged_min_det_f, abs=1e-4)
    assert 0 < sequence[3].averaged_min_det_f < 0.8  # 0.70 measured
