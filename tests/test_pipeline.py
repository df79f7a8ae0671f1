"""Per-pose pipeline: effect selection ("simulate only what the scene calls for"), determinism, bad poses."""
import numpy as np
import pytest

import deformus_ros.contact as contact_module
import deformus_ros.fem as fem_module
from deformus_ros.pipeline import Simulator, resolve_effects
from deformus_ros.pose import PoseError, tilted_pose_mm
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
    # The first 3 mm of the image are the gap between probe and skin: no echo there.
    assert frame.envelope[frame.z_m < 2.5e-3].max() < 1e-3 * frame.envelope.max()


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
    poses = [tilted_pose_mm([0, 0, -1]), tilted_pose_mm([2, 0, -2.5], 10)]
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
