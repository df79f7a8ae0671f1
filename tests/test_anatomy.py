"""Anatomy scenes: label volumes (NIfTI, .npy) as the body, closed surface meshes as inclusions, the curved
skin (back-projection, contact, coupling), and each bad input's error."""
import copy
import math

import meshio
import nibabel
import numpy as np
import pytest
import yaml

from deformus_ros.backprojection import back_project
from deformus_ros.coupling import coupled_elements
from deformus_ros.mechanics import assembly as fem
from deformus_ros.mechanics import contact
from deformus_ros.mechanics.fields import displacement_at
from deformus_ros.pose import Pose, tilted_pose_mm
from deformus_ros.scene import SceneError, load_scene, scene_from_dict, tissue_labels

pytestmark = pytest.mark.usefixtures("isolated_fem_cache")

VOXEL_MM = 0.5
MATERIALS = {"soft": {"youngs_modulus_kPa": 20, "poisson_ratio": 0.45, "echogenicity": 1.0},
             "stiff": {"youngs_modulus_kPa": 200, "poisson_ratio": 0.45, "echogenicity": 2.0},
             "lumen": {"void": True, "echogenicity": 0.0}}


@pytest.fixture(scope="module")
def base_raw(scene_path):
    with open(scene_path) as f:
        raw = yaml.safe_load(f)
    with open(scene_path.parent / raw["probe"]) as f:
        raw["probe"] = yaml.safe_load(f)
    raw["materials"] = copy.deepcopy(MATERIALS)
    raw["mesh"] = {"level": "coarse"}
    raw["inclusions"] = []
    raw["phantom"] = {"size_x_mm": 40, "size_y_mm": 40, "depth_mm": 30, "tissue": "soft"}
    return raw


def analytic(base_raw, inclusions, **phantom):
    raw = copy.deepcopy(base_raw)
    raw["inclusions"] = inclusions
    raw["phantom"].update(phantom)
    return scene_from_dict(raw)


def voxelise(scene, air_above_mm=2.0):
    """The scene's labels at voxel centres as a file-label volume (0 = air above the box, material i -> i + 1)."""
    box = scene.box
    n = [int(round(v / (VOXEL_MM * 1e-3))) for v in (box.size_x_m, box.size_y_m, box.depth_m + air_above_mm * 1e-3)]
    centres = [box.lower_m[k] + (np.arange(n[k]) + 0.5) * VOXEL_MM * 1e-3 for k in range(3)]
    grid = np.stack(np.meshgrid(*centres, indexing="ij"), axis=-1).reshape(-1, 3)
    return (tissue_labels(scene, grid) + 1).reshape(n).astype(np.int16)


def volume_scene(base_raw, file, labels=None, **volume):
    raw = copy.deepcopy(base_raw)
    raw["phantom"] = {"label_volume": {"file": str(file), **volume,
                                       "labels": labels or {0: "air", 1: "soft", 2: "stiff", 3: "lumen"}}}
    return scene_from_dict(raw)


def write_nifti(path, data, affine=None):
    image = nibabel.Nifti1Image(np.asarray(data), np.diag([VOXEL_MM] * 3 + [1.0]) if affine is None else affine)
    image.header.set_xyzt_units("mm")
    nibabel.save(image, str(path))
    return path


SPHERE_AND_TUBE = [
    {"type": "sphere", "name": "lesion", "center_mm": [3, -2, -12], "diameter_mm": 10, "tissue": "stiff"},
    {"type": "hollow_cylinder", "name": "vessel", "center_mm": [-8, 0, -9], "axis": [0, 1, 0],
     "outer_diameter_mm": 6, "inner_diameter_mm": 4, "tissue": "stiff", "lumen_tissue": "lumen"}]


def distance_to_boundaries(points_m):
    """Distance (m) of each point to the nearest surface of SPHERE_AND_TUBE or the box's top."""
    sphere = np.abs(np.linalg.norm(points_m - [3e-3, -2e-3, -12e-3], axis=1) - 5e-3)
    radial = np.hypot(points_m[:, 0] + 8e-3, points_m[:, 2] + 9e-3)
    tube = np.minimum(np.abs(radial - 3e-3), np.abs(radial - 2e-3))
    return np.minimum.reduce([sphere, tube, -points_m[:, 2]])


def test_label_volume_matches_the_analytic_scene_away_from_boundaries(base_raw, tmp_path):
    reference = analytic(base_raw, SPHERE_AND_TUBE)
    volume = volume_scene(base_raw, write_nifti(tmp_path / "shapes.nii.gz", voxelise(reference)))
    assert volume.box.size_x_m == pytest.approx(0.04) and volume.box.depth_m == pytest.approx(0.03, abs=1e-9)
    assert volume.skin.height_at(np.array([[0.0, 0.0], [19e-3, -19e-3]])) == pytest.approx([0, 0], abs=1e-9)
    points = np.random.default_rng(1).uniform(reference.box.lower_m, reference.box.upper_m, (100_000, 3))
    away = distance_to_boundaries(points) > VOXEL_MM * 1e-3 * math.sqrt(3) / 2
    agree = tissue_labels(volume, points[away]) == tissue_labels(reference, points[away])
    assert away.sum() > 80_000 and agree.mean() >= 0.995
    assert tissue_labels(volume, np.array([[0, 0, 1e-3], [0, 0, -31e-3]])).tolist() == [-1, -1]


def test_npy_volume_with_spacing_and_a_flipped_nifti_affine_give_the_same_body(base_raw, tmp_path):
    reference = analytic(base_raw, SPHERE_AND_TUBE)
    data = voxelise(reference)
    np.save(tmp_path / "shapes.npy", data)
    from_npy = volume_scene(base_raw, tmp_path / "shapes.npy", spacing_mm=[VOXEL_MM] * 3)
    # The same voxels stored with x reversed and the axes in z, x, y order: the affine says so.
    stored = np.transpose(data[::-1], (2, 0, 1))
    affine = np.zeros((4, 4))
    affine[0, 1], affine[1, 2], affine[2, 0], affine[3, 3] = -VOXEL_MM, VOXEL_MM, VOXEL_MM, 1.0
    from_nifti = volume_scene(base_raw, write_nifti(tmp_path / "permuted.nii", stored, affine))
    points = np.random.default_rng(2).uniform(reference.box.lower_m, reference.box.upper_m, (20_000, 3))
    assert np.array_equal(tissue_labels(from_npy, points), tissue_labels(from_nifti, points))
    with pytest.raises(SceneError, match="spacing_mm: missing required key"):
        volume_scene(base_raw, tmp_path / "shapes.npy")


def indent(scene, mechanics, depth_m=2e-3):
    pose = tilted_pose_mm((0, 0, -depth_m * 1e3), 0)
    bp = back_project(scene.probe, scene.skin, pose)
    result = contact.solve_contact(mechanics, scene.probe, pose, bp, None)
    result.require_sound()
    return bp, result


def test_contact_force_of_a_flat_skinned_volume_matches_the_analytic_box(base_raw, tmp_path):
    inclusions = [{"type": "sphere", "name": "lesion", "center_mm": [0, 0, -9], "diameter_mm": 10, "tissue": "stiff"}]
    reference = analytic(base_raw, inclusions)
    volume = volume_scene(base_raw, write_nifti(tmp_path / "lesion.nii.gz", voxelise(reference)))
    bp_ref, ref = indent(reference, fem.precompute(reference))
    bp_vol, vol = indent(volume, fem.precompute(volume))
    assert bp_vol.indentation_m == pytest.approx(bp_ref.indentation_m, abs=1e-9)
    assert vol.normal_force_n == pytest.approx(ref.normal_force_n, rel=0.05)
    # The stiff lesion matters: the homogeneous box gives a clearly smaller force.
    homogeneous = analytic(base_raw, [])
    assert indent(homogeneous, fem.precompute(homogeneous))[1].normal_force_n < 0.9 * ref.normal_force_n


def icosphere(radius_m, subdivisions):
    t = (1 + 5 ** 0.5) / 2
    vertices = [(-1, t, 0), (1, t, 0), (-1, -t, 0), (1, -t, 0), (0, -1, t), (0, 1, t), (0, -1, -t), (0, 1, -t),
                (t, 0, -1), (t, 0, 1), (-t, 0, -1), (-t, 0, 1)]
    faces = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4), (11, 10, 2),
             (10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8), (3, 8, 9), (4, 9, 5), (2, 4, 11),
             (6, 2, 10), (8, 6, 7), (9, 8, 1)]
    vertices = [np.array(v) / np.linalg.norm(v) for v in vertices]
    for _ in range(subdivisions):
        midpoint, refined = {}, []

        def middle(a, b):
            key = (min(a, b), max(a, b))
            if key not in midpoint:
                v = vertices[a] + vertices[b]
                vertices.append(v / np.linalg.norm(v))
                midpoint[key] = len(vertices) - 1
            return midpoint[key]

        for a, b, c in faces:
            ab, bc, ca = middle(a, b), middle(b, c), middle(c, a)
            refined += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
        faces = refined
    return np.array(vertices) * radius_m, np.array(faces)


def write_surface(path, vertices_m, faces):
    # Files in mm; STL binary (meshio's ASCII-STL detection warns on overflow).
    meshio.write(str(path), meshio.Mesh(vertices_m * 1e3, [("triangle", faces)]),
                 **({"binary": True} if path.suffix == ".stl" else {}))
    return path


def test_sphere_mesh_inclusion_matches_the_analytic_sphere(base_raw, tmp_path):
    radius, centre = 5e-3, np.array([2e-3, 1e-3, -12e-3])
    vertices, faces = icosphere(radius, 3)
    # Written inside-out: loading orients it outward.
    path = write_surface(tmp_path / "lesion.stl", vertices, faces[:, ::-1])
    mesh_scene = analytic(base_raw, [{"type": "surface_mesh", "name": "lesion", "file": str(path),
                                      "translation_mm": (centre * 1e3).tolist(), "tissue": "stiff"}])
    sphere_scene = analytic(base_raw, [{"type": "sphere", "name": "lesion", "center_mm": (centre * 1e3).tolist(),
                                        "diameter_mm": 10, "tissue": "stiff"}])
    lesion = mesh_scene.inclusions[0]
    assert lesion.volume_m3(mesh_scene.box) == pytest.approx(4 / 3 * math.pi * radius ** 3, rel=0.02)
    points = np.random.default_rng(3).uniform(centre - 6e-3, centre + 6e-3, (50_000, 3))
    # Farther from the sphere than its 1280 flat faces' largest sag (0.3 % of the radius), they must agree.
    away = np.abs(np.linalg.norm(points - centre, axis=1) - radius) > 0.004 * radius
    assert np.array_equal(tissue_labels(mesh_scene, points[away]), tissue_labels(sphere_scene, points[away]))
    # Points exactly above a vertex and on the axis, where a ray-parity test miscounts.
    assert tissue_labels(mesh_scene, np.array([centre, centre + [0, 0, 0.9 * radius]])).tolist() == [1, 1]


def test_sphere_mesh_inclusion_is_meshed_conforming(base_raw, tmp_path):
    radius, centre = 5e-3, np.array([0.0, 0.0, -12e-3])
    vertices, faces = icosphere(radius, 2)
    path = write_surface(tmp_path / "lesion.obj", vertices + centre, faces)
    scene = analytic(base_raw, [{"type": "surface_mesh", "name": "lesion", "file": str(path), "tissue": "stiff"}])
    mechanics = fem.precompute(scene)
    mesh = mechanics.mesh
    from deformus_ros.mechanics.skin_mesh import signed_volumes
    stiff = mesh.labels == scene.label_of("stiff")
    meshed = signed_volumes(mesh.nodes_m, mesh.tets[stiff]).sum()
    assert meshed == pytest.approx(scene.inclusions[0].volume_m3(scene.box), rel=1e-6)
    assert mesh.quality.min_gamma > 0.05


# ----------------------------------------------------------------------------------------- curved skin
RADIUS_MM = 40.0


@pytest.fixture(scope="module")
def cylinder_body(base_raw, tmp_path_factory):
    """A body whose skin is a cylinder of radius 40 mm along y (|x| <= 15 mm), 25 mm deep at the top."""
    shape = (60, 50, 56)  # 30 x 25 x 28 mm at 0.5 mm
    x = (np.arange(shape[0]) + 0.5) * VOXEL_MM - 15
    z = (np.arange(shape[2]) + 0.5) * VOXEL_MM
    skin = 25 - RADIUS_MM + np.sqrt(RADIUS_MM ** 2 - x ** 2)
    data = np.broadcast_to((z[None, :] <= skin[:, None])[:, None, :], shape).astype(np.uint8)
    path = write_nifti(tmp_path_factory.mktemp("cylinder") / "cylinder.nii.gz", data)
    raw = copy.deepcopy(base_raw)
    raw["mesh"] = {"level": "default"}  # 4.5k nodes: fine enough for the symmetry checks
    scene = volume_scene(raw, path, labels={0: "air", 1: "soft"})
    return scene, fem.precompute(scene)


def test_curved_skin_follows_the_segmentation(cylinder_body):
    scene, mechanics = cylinder_body
    x = np.linspace(-13e-3, 13e-3, 53)
    exact = np.sqrt((RADIUS_MM * 1e-3) ** 2 - x ** 2) - RADIUS_MM * 1e-3
    skin = scene.skin.height_at(np.stack([x, np.zeros_like(x)], axis=1))
    assert np.abs(skin - exact).max() < 0.5 * VOXEL_MM * 1e-3
    quality = mechanics.mesh.quality
    assert quality.min_gamma > 0.05 and quality.skin_error_m < 0.1e-3
    assert np.all(scene.skin.on_skin(mechanics.top_points_m))
    assert mechanics.top_points_m[:, 2].min() < -2e-3  # the skin's sides are in contact reach too


def press_along_the_normal(scene, x0, depth):
    """The probe face centred on the skin at (x0, 0), its beam along the skin's inward normal, pushed `depth`."""
    normal = scene.skin.normal_at(np.array([x0, 0.0]))
    touching = np.array([x0, 0.0, scene.skin.height_at(np.array([x0, 0.0]))])
    pose = tilted_pose_mm((0, 0, 0), -math.degrees(math.atan2(normal[0], normal[2])))
    assert pose.beam_direction == pytest.approx(-normal, abs=1e-9)
    return Pose(touching + depth * pose.beam_direction, pose.rotation), normal, touching


@pytest.mark.parametrize("x_mm", [0.0, 6.0])
def test_probe_pressed_along_the_skin_normal_indents_as_the_pose_implies(cylinder_body, x_mm):
    scene, mechanics = cylinder_body
    pose, normal, touching = press_along_the_normal(scene, x_mm * 1e-3, 1.5e-3)
    bp = back_project(scene.probe, scene.skin, pose)
    # A flat face on a convex skin first touches where the skin's normal is the beam: under the face centre,
    # to within the skin's sub-voxel wobble (normals within 1.4 deg: on a 40 mm radius the touching point moves
    # by up to 1 mm and the indentation by R d^2 / 2 = 0.012 mm).
    assert bp.indentation_m == pytest.approx(1.5e-3, abs=0.02e-3)
    assert bp.contact_point_m[0] == pytest.approx(x_mm * 1e-3, abs=1.5e-3)
    result = contact.solve_contact(mechanics, scene.probe, pose, bp, None)
    result.require_sound()
    force = result.contact_force_n
    tangent = np.array([normal[2], 0.0, -normal[0]])
    assert force @ pose.beam_direction > 0.1
    # The force is along the normal in the plane of curvature (across y, the fillets' node sampling leaves
    # a few per cent either way).
    assert abs(force @ tangent) < 0.03 * (force @ pose.beam_direction)
    assert coupled_elements(scene, pose, lambda p: np.zeros_like(p))[scene.probe.n_elements // 2]


def test_probe_pressed_on_the_top_of_a_cylinder_deforms_it_symmetrically(cylinder_body):
    """At the top the body is symmetric about the normal (off the top, the nearer side face makes it not)."""
    scene, mechanics = cylinder_body
    pose, normal, touching = press_along_the_normal(scene, 0.0, 1.5e-3)
    result = contact.solve_contact(mechanics, scene.probe, pose, back_project(scene.probe, scene.skin, pose), None)
    result.require_sound()
    tangent = np.array([normal[2], 0.0, -normal[0]])
    # The body is the same at every y, so each side's displacement is averaged along y across the probe's
    # footprint: a single point's carries the tetrahedra's own asymmetry, about 5 % at 8 mm (plain P1 or
    # volume patches alike), and the check would test the mesh, not the contact.
    along_y = np.linspace(-2.5e-3, 2.5e-3, 11)[:, None] * np.array([0.0, 1.0, 0.0])
    for offset, below in ((4e-3, 2e-3), (8e-3, 2e-3), (6e-3, 6e-3), (12e-3, 3e-3)):
        left, right = (displacement_at(mechanics, result.point_displacement_m,
                                       touching + side * offset * tangent - below * normal + along_y).mean(axis=0)
                       for side in (-1, 1))
        assert left @ normal == pytest.approx(right @ normal, rel=0.05)
        assert left @ tangent == pytest.approx(-(right @ tangent), rel=0.12)
        assert left @ tangent < 0  # pushed outward, away from the probe


def test_a_probe_in_the_air_above_the_curved_skin_has_no_contact(cylinder_body):
    scene, _ = cylinder_body
    bp = back_project(scene.probe, scene.skin, tilted_pose_mm((0, 0, 2), 0))
    assert not bp.in_contact
    assert not coupled_elements(scene, tilted_pose_mm((0, 0, 6), 0)).any()


# ----------------------------------------------------------------------------------------- bad inputs
def test_missing_label_volume_is_a_clear_error(base_raw, tmp_path):
    with pytest.raises(SceneError, match=r"phantom.label_volume.file: '.*absent.nii.gz' not found"):
        volume_scene(base_raw, tmp_path / "absent.nii.gz")


def test_affine_with_a_zero_axis_is_a_clear_error(base_raw, tmp_path):
    # nibabel refuses to build a qform from a singular matrix: write it as the sform alone.
    image = nibabel.Nifti1Image(np.zeros((4, 4, 4), np.uint8), None)
    image.header.set_sform(np.diag([VOXEL_MM, 0.0, VOXEL_MM, 1.0]), code=2)
    image.header.set_qform(None, code=0)
    path = tmp_path / "flat.nii.gz"
    nibabel.save(image, str(path))
    with pytest.raises(SceneError, match=r"flat.nii.gz' has an affine with a zero .*column 1"):
        volume_scene(base_raw, path)


def test_unmapped_labels_are_listed(base_raw, tmp_path):
    data = np.zeros((8, 8, 8), np.uint8)
    data[:, :, :4] = 1
    data[2, 2, 1], data[3, 3, 2] = 7, 9
    path = write_nifti(tmp_path / "extra.nii.gz", data)
    with pytest.raises(SceneError, match=r"extra.nii.gz' holds labels without a mapping: \[7, 9\]"):
        volume_scene(base_raw, path, labels={0: "air", 1: "soft"})


def test_volume_without_air_above_the_skin_is_a_clear_error(base_raw, tmp_path):
    path = write_nifti(tmp_path / "full.nii.gz", np.ones((8, 8, 8), np.uint8))
    with pytest.raises(SceneError, match=r"full.nii.gz' has no air above the skin"):
        volume_scene(base_raw, path, labels={0: "air", 1: "soft"})


def test_air_below_the_skin_is_a_clear_error(base_raw, tmp_path):
    data = np.zeros((8, 8, 8), np.uint8)
    data[:, :, :5] = 1
    data[4, 4, 2] = 0
    path = write_nifti(tmp_path / "pocket.nii.gz", data)
    with pytest.raises(SceneError, match=r"pocket.nii.gz': air below the skin in 1 columns"):
        volume_scene(base_raw, path, labels={0: "air", 1: "soft"})


def test_open_surface_mesh_is_a_clear_error(base_raw, tmp_path):
    vertices, faces = icosphere(5e-3, 1)
    path = write_surface(tmp_path / "open.stl", vertices + [0, 0, -12e-3], faces[1:])
    with pytest.raises(SceneError, match=r"open.stl' does not bound a solid: 3 edges belong to one triangle"):
        analytic(base_raw, [{"type": "surface_mesh", "file": str(path), "tissue": "stiff"}])
    flipped = faces.copy()
    flipped[0] = flipped[0, ::-1]
    path = write_surface(tmp_path / "twisted.ply", vertices + [0, 0, -12e-3], flipped)
    with pytest.raises(SceneError, match=r"twisted.ply' does not bound a solid: .*inconsistent orientation"):
        analytic(base_raw, [{"type": "surface_mesh", "file": str(path), "tissue": "stiff"}])
    # Two overlapping spheres in one file: closed and consistently oriented, but crossing each other.
    path = write_surface(tmp_path / "crossing.stl", np.vstack([vertices, vertices + [3e-3, 0.4e-3, 0.2e-3]])
                         + [0, 0, -12e-3], np.vstack([faces, faces + len(vertices)]))
    with pytest.raises(SceneError, match=r"crossing.stl' does not bound a solid: it intersects itself: \d+ edges"):
        analytic(base_raw, [{"type": "surface_mesh", "file": str(path), "tissue": "stiff"}])
    with pytest.raises(SceneError, match=r"inclusions.0.file: '.*nowhere.stl' not found"):
        analytic(base_raw, [{"type": "surface_mesh", "file": str(tmp_path / "nowhere.stl"), "tissue": "stiff"}])


def test_forearm_scene_loads_with_cited_materials(scene_path):
    scene = load_scene(scene_path.parent / "forearm.yaml")
    names = [m.name for m in scene.materials]
    assert {"skin", "fat", "muscle", "artery", "vein", "cortical_bone"} <= set(names)
    assert scene.background == "" and scene.label_volume is not None
    # The generator's dome (semi-axes 32 x 21.34 mm at y = 0, its top 0.66 mm below the highest point).
    x = np.array([0.0, 10e-3, 25e-3])
    dome = 21.34e-3 * np.sqrt(1 - (x / 32e-3) ** 2) - 22e-3
    assert scene.skin.height_at(np.stack([x, np.zeros(3)], axis=1)) == pytest.approx(dome, abs=0.2e-3)
    below_skin = np.array([0.5e-3, 3e-3, 10e-3, -0.5e-3])
    at = tissue_labels(scene, np.stack([np.zeros(4), np.zeros(4), dome[0] - below_skin], axis=1))
    assert [names[i] if i >= 0 else None for i in at] == ["skin", "fat", "muscle", None]


def test_shipped_forearm_volume_is_what_the_generator_writes(scene_path, tmp_path):
    from deformus_ros.anatomy import forearm_labels, write_label_nifti
    made = write_label_nifti(tmp_path / "forearm.nii.gz", forearm_labels(), VOXEL_MM)
    assert made.read_bytes() == (scene_path.parent / "forearm.nii.gz").read_bytes()


def test_bone_is_bright_at_its_surface_and_silent_behind_it(base_raw):
    from deformus_ros.scatterers import fetch_field_of_view
    raw = copy.deepcopy(base_raw)
    raw["materials"]["bone"] = {"youngs_modulus_kPa": 1.8e7, "poisson_ratio": 0.3, "echogenicity": 8.0,
                                "shadowing": True}
    raw["inclusions"] = [{"type": "sphere", "name": "bone", "center_mm": [0, 0, -10], "diameter_mm": 8,
                          "tissue": "bone"}]
    scene = scene_from_dict(raw)
    seen = fetch_field_of_view(scene, tilted_pose_mm((0, 0, 0), 0))
    p, echo = seen.positions_m, seen.amplitudes != 0
    r_axis = np.hypot(p[:, 0], p[:, 1])
    behind = (r_axis < 3e-3) & (p[:, 2] < -14.5e-3)  # below the sphere, within its shadow
    beside = (r_axis > 4.5e-3)
    bone = seen.labels == scene.label_of("bone")
    assert behind.sum() > 100 and not echo[behind].any()
    assert echo[beside].all()
    # Only the bone's surface layer facing the probe echoes: 0.5 mm along the beam below where the nearest
    # ray first meets it (rays 0.2 x 0.5 mm apart: on the top 2 mm of radius, within 0.2 mm of the top).
    surface = bone & echo
    assert surface.sum() > 20
    top = -10e-3 + np.sqrt(np.maximum(16e-6 - r_axis ** 2, 0.0))
    facing = bone & (r_axis < 2e-3)
    assert np.all(p[surface & facing, 2] >= top[surface & facing] - 0.7e-3)
    assert not echo[facing & (p[:, 2] < top - 0.7e-3)].any()


def test_a_tissue_of_its_own_scatterer_density_is_thinned_and_the_rest_unchanged(base_raw):
    from deformus_ros.scatterers import fetch_field_of_view
    pose = tilted_pose_mm((0, 0, 0), 0)
    plain = fetch_field_of_view(scene_from_dict(base_raw), pose)
    raw = copy.deepcopy(base_raw)
    raw["materials"]["stiff"]["scatterer_density_per_mm3"] = 5.0
    raw["inclusions"] = [{"type": "layer", "top_z_mm": -10, "bottom_z_mm": -30, "tissue": "stiff"}]
    layered = scene_from_dict(raw)
    seen = fetch_field_of_view(layered, pose)
    shallow = plain.positions_m[:, 2] > -10e-3
    # Above the layer the map is the plain one, scatterer for scatterer; in it a quarter of them remain.
    assert np.array_equal(seen.positions_m[seen.positions_m[:, 2] > -10e-3], plain.positions_m[shallow])
    deep_ratio = np.count_nonzero(seen.positions_m[:, 2] <= -10e-3) / np.count_nonzero(~shallow)
    assert deep_ratio == pytest.approx(0.25, abs=0.02)
    assert np.all(np.isin(seen.positions_m[:, 0], plain.positions_m[:, 0]))
