"""Scene loading: SI conversion, validation messages, overrides, tissue labels."""
import subprocess
import sys

import numpy as np
import pytest

from deformus_ros.scene import SceneError, load_scene, tissue_labels


def test_default_scene_is_the_papers_phantom_in_si(scene):
    assert (scene.box.size_x_m, scene.box.size_y_m, scene.box.depth_m) == pytest.approx((0.06, 0.06, 0.06))
    vessel = scene.inclusions[0]
    assert vessel.kind == "hollow_cylinder"
    assert vessel.outer_radius_m == pytest.approx(3e-3) and vessel.inner_radius_m == pytest.approx(2e-3)
    assert vessel.center_m == pytest.approx((0, 0, -12e-3))
    assert scene.probe.n_elements == 128 and scene.probe.pitch_m == pytest.approx(0.3e-3)
    assert scene.probe.center_frequency_hz == pytest.approx(7.6e6)
    acq = scene.acquisition
    assert acq.n_plane_waves == 21
    assert np.degrees(acq.steering_angles_rad[[0, -1]]) == pytest.approx([-10, 10])
    assert acq.x_m[0] > -15e-3 and acq.x_m[-1] < 15e-3 and acq.z_m[0] > 0 and acq.z_m[-1] < 20e-3
    assert len(acq.x_m) == 300 and len(acq.z_m) == 200


def test_tissue_labels_at_known_points(scene):
    points = np.array([[0, 0, -12e-3],  # vessel axis: lumen
                       [0, 5e-3, -14.5e-3],  # 2.5 mm below the axis: wall
                       [2.5e-3, -20e-3, -12e-3],  # 2.5 mm beside the axis: wall
                       [0, 0, -5e-3],  # above the vessel: tissue
                       [0, 0, 1e-3],  # above the surface: outside
                       [0, 0, -61e-3]])  # below the bottom: outside
    names = [scene.materials[i].name if i >= 0 else None for i in tissue_labels(scene, points)]
    assert names == ["lumen", "vessel_wall", "vessel_wall", "soft_tissue", None, None]
    assert scene.echogenicity_by_label[scene.label_of("lumen")] == 0.0


@pytest.mark.parametrize("override, key, fragment", [
    ("materials.soft_tissue.poisson_ratio=0.5", "materials.soft_tissue.poisson_ratio", "0.5"),
    ("materials.soft_tissue.youngs_modulus_kPa=0", "materials.soft_tissue.youngs_modulus_kPa", "> 0 kPa"),
    ("inclusions.0.inner_diameter_mm=6", "inclusions.0.inner_diameter_mm", "less than outer"),
    ("inclusions.0.center_mm=[0, 0, -80]", "inclusions.0.center_mm", "inside the phantom"),
    ("acquisition.plane_waves=0", "acquisition.plane_waves", "1..256"),
    ("acquisition.crop_z_mm=[0, 45]", "acquisition.crop_z_mm", "imaging depth"),
    ("scatterers.density_per_mm3=-1", "scatterers.density_per_mm3", "> 0"),
    ("phantom.colour=red", "phantom.colour", "unknown key"),
    ("probe.elements=many", "probe.elements", "an integer"),
    ("effects.friction=maybe", "effects.friction", "auto"),
])
def test_invalid_values_name_file_key_value_and_expectation(scene_path, override, key, fragment):
    with pytest.raises(SceneError) as err:
        load_scene(scene_path, [override])
    message = str(err.value)
    assert str(scene_path) in message and key in message and fragment in message


def test_missing_required_key_and_bad_override_syntax(tmp_path, scene_path):
    text = scene_path.read_text().replace("  depth_mm: 60\n", "")
    broken = tmp_path / "broken.yaml"
    broken.write_text(text.replace("../probes/L11-5v.yaml", str(scene_path.parent.parent / "probes/L11-5v.yaml")))
    with pytest.raises(SceneError, match="phantom.depth_mm: missing required key"):
        load_scene(broken)
    with pytest.raises(SceneError, match="expected key.path=value"):
        load_scene(scene_path, ["acquisition.plane_waves"])
    with pytest.raises(SceneError, match="nonsense: unknown key"):
        load_scene(scene_path, ["nonsense.value=1"])
    # A section the file leaves out takes overrides; its values are validated like the file's.
    assert load_scene(scene_path, ["mechanics.model=linear"]).mechanics.model == "linear"
    with pytest.raises(SceneError, match=r"mechanics.linear_strain_limit: got 2"):
        load_scene(scene_path, ["mechanics.linear_strain_limit=2"])


def test_overrides_are_applied_and_change_the_hash(scene_path, scene):
    other = load_scene(scene_path, ["acquisition.plane_waves=3", "friction.tau0_kPa=0", "friction.alpha=0"])
    assert other.acquisition.n_plane_waves == 3 and other.friction.frictionless
    assert other.content_hash != scene.content_hash
    assert other.section_hash("phantom", "inclusions") == scene.section_hash("phantom", "inclusions")


def test_near_incompressible_tissue_selects_quadratic_elements(scene_path):
    s = load_scene(scene_path, ["materials.soft_tissue.poisson_ratio=0.499"])
    assert s.mesh.element_order == 2
    with pytest.raises(SceneError, match="lock"):
        load_scene(scene_path, ["materials.soft_tissue.poisson_ratio=0.499", "mesh.element_order=1"])


def test_volume_patches_are_for_linear_tetrahedra_and_bounded(scene_path):
    # on by default for linear tetrahedra, but for the coarse level (speed over accuracy)
    assert load_scene(scene_path).mesh.elements_per_volume_patch == 4
    assert load_scene(scene_path, ["mesh.level=fine"]).mesh.elements_per_volume_patch == 4
    assert load_scene(scene_path, ["mesh.level=coarse"]).mesh.elements_per_volume_patch == 1
    assert load_scene(scene_path, ["mesh.element_order=2"]).mesh.elements_per_volume_patch == 1
    assert load_scene(scene_path, ["mesh.elements_per_volume_patch=1"]).mesh.elements_per_volume_patch == 1
    assert load_scene(scene_path, ["mesh.level=coarse", "mesh.elements_per_volume_patch=4"]
                      ).mesh.elements_per_volume_patch == 4
    with pytest.raises(SceneError, match="elements_per_volume_patch: got 4 with element_order 2"):
        load_scene(scene_path, ["mesh.element_order=2", "mesh.elements_per_volume_patch=4"])
    with pytest.raises(SceneError, match="elements_per_volume_patch"):
        load_scene(scene_path, ["mesh.elements_per_volume_patch=0"])


def test_check_scene_command(scene_path):
    ok = subprocess.run([sys.executable, "-m", "deformus_ros.cli", "check-scene", str(scene_path)],
                        capture_output=True, text=True)
    assert ok.returncode == 0, ok.stderr
    assert "vessel_wall" in ok.stdout and "scatterers in the field of view" in ok.stdout
    bad = subprocess.run([sys.executable, "-m", "deformus_ros.cli", "check-scene", str(scene_path),
                          "--set", "materials.lumen.echogenicity=-2"], capture_output=True, text=True)
    assert bad.returncode == 2 and "materials.lumen.echogenicity" in bad.stderr and "-2" in bad.stderr


def test_exponent_numbers_without_a_dot_are_numbers(scene_path):
    """YAML 1.1 reads `1e6` as a string; scene values and overrides follow YAML 1.2, where it is a number."""
    s = load_scene(scene_path, ["friction.tau0_kPa=1e6", "coupling.gel_thickness_mm=5E-1"])
    assert s.friction.tau0_pa == 1e9 and s.coupling.gel_thickness_m == 0.5e-3


def test_retired_reach_window_is_a_clear_error(scene_path):
    with pytest.raises(SceneError, match="mesh.reach_x_mm: no longer a setting"):
        load_scene(scene_path, ["mesh.reach_x_mm=25"])


def test_each_inclusion_kind_is_one_object_with_lookup_geometry_volume_and_outlines(scene_path):
    from deformus_ros.scene import Box, Ellipsoid, HollowCylinder, Layer, Sphere
    scene = load_scene(scene_path, ["inclusions=[{type: hollow_cylinder, name: v, center_mm: [0, 0, -12], "
                                    "outer_diameter_mm: 6, inner_diameter_mm: 4, tissue: vessel_wall, "
                                    "lumen_tissue: lumen}, {type: sphere, center_mm: [10, 0, -20], diameter_mm: 4, "
                                    "tissue: vessel_wall}, {type: ellipsoid, center_mm: [-10, 0, -20], "
                                    "semi_axes_mm: [2, 3, 4], tissue: vessel_wall}, {type: layer, top_z_mm: -50, "
                                    "bottom_z_mm: -60, tissue: vessel_wall}]"])
    kinds = [type(inc) for inc in scene.inclusions]
    assert kinds == [HollowCylinder, Sphere, Ellipsoid, Layer]
    assert [inc.kind for inc in scene.inclusions] == ["hollow_cylinder", "sphere", "ellipsoid", "layer"]
    box = scene.box
    assert isinstance(box, Box)
    volumes = [inc.volume_m3(box) for inc in scene.inclusions]
    assert volumes == pytest.approx([np.pi * 9e-6 * 0.06, 4 / 3 * np.pi * 8e-9, 4 / 3 * np.pi * 24e-9,
                                     0.06 * 0.06 * 0.01])
    outlines = scene.inclusions[0].outlines(box, np.zeros(3))
    assert len(outlines) == 2  # wall and lumen rings
    assert np.hypot(outlines[1][:, 0], outlines[1][:, 2] + 12e-3) == pytest.approx(2e-3)
    assert scene.inclusions[3].outlines(box, np.zeros(3)) == []
    labels = tissue_labels(scene, np.array([[10e-3, 0, -20e-3], [-10e-3, 0, -23.5e-3], [0, 0, -55e-3]]))
    assert [scene.materials[i].name for i in labels] == ["vessel_wall"] * 3


def test_check_scene_describes_a_label_volume(scene_path):
    ok = subprocess.run([sys.executable, "-m", "deformus_ros.cli", "check-scene",
                         str(scene_path.parent / "forearm.yaml")], capture_output=True, text=True)
    assert ok.returncode == 0, ok.stderr
    assert "label volume" in ok.stdout and "cortical_bone" in ok.stdout and "skin from 0 down to" in ok.stdout
