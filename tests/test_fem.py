"""Stage A mechanics against outside truth: uniaxial compression, Sneddon's flat punch, a full solve."""
import copy
import math
import subprocess
import sys

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import yaml

from deformus_ros.backprojection import back_project
from deformus_ros.mechanics import assembly as fem
from deformus_ros.mechanics import condensation, contact, solver
from deformus_ros.mechanics.fields import displacement_at
from deformus_ros.mechanics.mesh import build_mesh
from deformus_ros.pose import tilted_pose_mm
from deformus_ros.scene import load_scene, scene_from_dict


pytestmark = pytest.mark.usefixtures("isolated_fem_cache")


def raw_scene(scene_path):
    with open(scene_path) as f:
        raw = yaml.safe_load(f)
    with open(scene_path.parent / raw["probe"]) as f:
        raw["probe"] = yaml.safe_load(f)
    return raw


def block_scene(scene_path, size_mm, depth_mm, poisson, order, level="default", elements_per_patch=1):
    raw = copy.deepcopy(raw_scene(scene_path))
    raw["phantom"].update(size_x_mm=size_mm, size_y_mm=size_mm, depth_mm=depth_mm)
    raw["inclusions"] = []
    raw["materials"] = {"soft_tissue": {"youngs_modulus_kPa": 20, "poisson_ratio": poisson}}
    raw["mesh"] = {"level": level, "element_order": order, "elements_per_volume_patch": elements_per_patch}
    return scene_from_dict(raw)


class FlatPunch:
    """A rigid frictionless flat circular punch (or, with a huge radius, a plate) pressed `depth_m` into
    the surface z = 0 along -z."""

    def __init__(self, radius_m, depth_m):
        self.radius, self.depth = radius_m, depth_m
        self.beam = np.array([0.0, 0.0, -1.0])

    def rigid_displacement(self, points):
        return np.tile([0.0, 0.0, -self.depth], (len(points), 1))

    def project(self, points):
        r = np.hypot(points[:, 0], points[:, 1])
        overlap = np.where(r <= self.radius * (1 + 1e-9), points[:, 2] + self.depth, -np.inf)
        return overlap, np.broadcast_to(self.beam, points.shape).copy()

    def closest(self, points):
        """Signed distance and the outward normal of the punch's surface nearest each point."""
        radial = np.hypot(points[:, 0], points[:, 1]) - self.radius
        below = -(points[:, 2] + self.depth)
        corner = (radial > 0) & (below > 0)
        length = np.hypot(radial, below)
        towards_side = np.where(corner, radial / np.where(corner, length, 1), (radial >= below) * 1.0)
        towards_face = np.where(corner, below / np.where(corner, length, 1), (radial < below) * 1.0)
        rho = np.maximum(np.hypot(points[:, 0], points[:, 1]), 1e-300)
        outward = np.stack([points[:, 0] / rho, points[:, 1] / rho, np.zeros(len(points))], axis=1)
        normal = towards_side[:, None] * outward + towards_face[:, None] * self.beam
        return self.signed_distance(points), normal

    def signed_distance(self, points):
        radial = np.hypot(points[:, 0], points[:, 1]) - self.radius
        below = -(points[:, 2] + self.depth)
        inside = (radial < 0) & (below < 0)
        return np.where(inside, np.maximum(radial, below),
                        np.hypot(np.maximum(radial, 0), np.maximum(below, 0)))


# ------------------------------------------------------------------------------------------- mesh
def test_mesh_conforms_to_the_vessel_and_is_cached(scene):
    mesh = build_mesh(scene)
    wall = scene.label_of("vessel_wall")
    lumen = scene.label_of("lumen")
    assert lumen not in set(mesh.labels.tolist())
    a, b, c, d = (mesh.nodes_m[mesh.tets[:, k]] for k in range(4))
    volume = np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a) / 6
    assert volume.min() > 0
    exact_wall = math.pi * (3e-3 ** 2 - 2e-3 ** 2) * scene.box.size_y_m
    assert abs(volume[mesh.labels == wall].sum() / exact_wall - 1) < 0.03  # conforming, not staircased
    assert abs(volume.sum() / (0.06 ** 3 - math.pi * 2e-3 ** 2 * 0.06) - 1) < 0.01
    assert mesh.quality.min_gamma > 0.1 and mesh.quality.n_poor == 0
    # at least scene.mesh.elements_across_wall (2) elements across the 1 mm wall, so that linear tetrahedra
    # do not bend too stiffly: a wall element spans about half the wall radially, not the whole of it
    corners = mesh.nodes_m[mesh.tets[mesh.labels == wall]]
    radius = np.hypot(corners[..., 0], corners[..., 2] + 12e-3)
    radial_span = radius.max(axis=1) - radius.min(axis=1)
    assert scene.mesh.elements_across_wall == 2
    assert np.median(radial_span) < 0.6e-3
    again = build_mesh(scene)
    assert np.array_equal(again.nodes_m, mesh.nodes_m) and np.array_equal(again.tets, mesh.tets)


# ------------------------------------------------------------------------------------------- truth
@pytest.mark.parametrize("order, elements_per_patch", [(1, 1), (1, 4), (2, 1)])
def test_uniaxial_compression_is_exact(scene_path, order, elements_per_patch):
    """Roller bottom, a rigid plate pushing the whole top down by d: u_z = -d (z + H) / H and lateral
    expansion nu d / H exactly, so linear (with or without volume patches) and quadratic elements reproduce
    it to solver precision."""
    size, depth, poisson, young = 20e-3, 10e-3, 0.3, 20e3
    scene = block_scene(scene_path, 20, 10, poisson, order, level="coarse", elements_per_patch=elements_per_patch)
    mechanics = fem.precompute(scene, bottom_support="roller")
    d = 1e-4
    result = contact.solve_indenter(mechanics, punch := FlatPunch(1.0, d), punch.rigid_displacement, d, None)
    assert result.converged and result.active.all() and len(result.active) == len(mechanics.top_points)
    u = result.point_displacement_m
    x = mechanics.points_m
    strain = d / depth
    exact = np.stack([poisson * strain * (x[:, 0] + size / 2), poisson * strain * (x[:, 1] + size / 2),
                      -strain * (x[:, 2] + depth)], axis=1)
    # The contact nodes are exact (the tile's compliance); the rest carry the single-precision recovery's
    # error, bounded by its residual tolerance (measured 3e-5 of d with P1, 2e-4 with P2).
    top = mechanics.top_points
    assert np.abs(u[top] - exact[top]).max() < 1e-9 * d
    assert np.abs(u - exact).max() < fem.RECOVERY_RESIDUAL_TOLERANCE * d
    force = young * strain * size * size
    assert result.normal_force_n == pytest.approx(force, rel=1e-9)
    if order == 1:  # P2's nodal forces under a uniform pressure are not area-proportional (vertices: 0)
        assert np.allclose(result.contact_pressure_pa, young * strain, rtol=1e-7)


@pytest.mark.parametrize("poisson", [0.45, 0.499])
def test_flat_punch_matches_sneddon(scene_path, poisson):
    """F = 2 E a d / (1 - nu^2) on a half-space; a block 200 radii wide and 100 deep, fixed at the bottom,
    stands in for it (its finite size alone adds about 1 %). Default level, P2, punch rim embedded."""
    radius, d, young = 8e-3, 1e-4, 20e3
    scene = block_scene(scene_path, 1600, 800, poisson, 2)
    mechanics = fem.precompute(scene, embed_circles_m=((0.0, 0.0, radius),), refine_half_extent_m=(9e-3, 9e-3))
    result = contact.solve_indenter(mechanics, punch := FlatPunch(radius, d), punch.rigid_displacement, d, None)
    sneddon = 2 * young * radius * d / (1 - poisson ** 2)
    error = result.normal_force_n / sneddon - 1
    print(f"Sneddon nu={poisson}: FEM {result.normal_force_n:.6g} N, exact {sneddon:.6g} N, {error:+.2%}")
    assert result.converged and result.min_contact_pressure_pa >= 0
    assert abs(error) < 0.05


# ------------------------------------------------------------------------------------------- solver
@pytest.fixture(scope="module")
def coarse_phantom(scene_path):
    from deformus_ros.scene import load_scene
    scene = load_scene(scene_path, ["mesh.level=coarse"])
    return scene, fem.precompute(scene)


def test_condensed_solve_equals_full_solve(coarse_phantom):
    """The same active set on the full sparse system (Lagrange multipliers for u . nu = g on the active
    nodes) gives the same displacements and contact forces as the condensed compliance."""
    scene, mechanics = coarse_phantom
    pose = tilted_pose_mm((1, 0, -3), 8)
    bp = back_project(scene.probe, scene.box, pose)
    result = contact.solve_contact(mechanics, scene.probe, pose, bp, None)
    active = np.flatnonzero(result.active)
    # The converged constraints: each contact node on the probe's tangent plane at its closest point.
    normal = result.contact_normals[active]
    required = np.einsum("ij,ij->i", result.surface_displacement_m[active], normal)
    n = mechanics.stiffness.shape[0]
    free = np.setdiff1d(np.arange(n), mechanics.fixed_dofs)
    dofs = mechanics.point_dofs[result.tile.points[active]]  # (A, 3)
    position = np.full(n, -1)
    position[free] = np.arange(len(free))
    rows = np.repeat(np.arange(len(active)), 3)
    constraint = sp.csr_matrix((normal.ravel(), (rows, position[dofs.ravel()])), shape=(len(active), len(free)))
    k_ff = mechanics.stiffness[free][:, free]
    system = sp.bmat([[k_ff, constraint.T], [constraint, None]], format="csc")
    solution = spla.spsolve(system, np.concatenate([np.zeros(len(free)), required]))
    u = np.zeros(n)
    u[free] = solution[:len(free)]
    full = u[mechanics.point_dofs]
    condensed = result.point_displacement_m
    scale, tile = np.abs(condensed).max(), result.tile.points
    assert np.abs(full[tile] - condensed[tile]).max() < 1e-10 * scale
    # Off the tile, the single-precision recovery's error (5e-6 of the largest displacement measured here).
    assert np.abs(full - condensed).max() < fem.RECOVERY_RESIDUAL_TOLERANCE * scale
    normal_force = np.einsum("ij,ij->i", result.nodal_forces_n[active], normal)
    assert np.abs(-solution[len(free):] - normal_force).max() < 1e-8 * np.abs(normal_force).max()


def test_the_field_is_recovered_in_the_precision_that_resolves_the_stiffness(coarse_phantom, scene_path,
                                                                           monkeypatch):
    """Single precision where it resolves the stiffness, double for tissue bonded to a bone-stiff vessel wall
    (18 GPa, nearly a million times the tissue), whose single-precision solves miss the residual tolerance
    however often refined: either way one solve a frame, within the tolerance."""
    _, soft = coarse_phantom
    stiff = fem.precompute(load_scene(scene_path, ["mesh.level=coarse",
                                                   "materials.vessel_wall.youngs_modulus_kPa=18000000"]))
    top = soft.top_points_m
    pressed = np.linalg.norm(top[:, :2] - [6e-3, 0.0], axis=1) < 5e-3  # off the centre the factor was chosen at
    points, forces = soft.top_points[pressed], np.outer(soft.top_load_area_m2[pressed], [0.0, 0.0, -1e3])
    load = np.zeros(soft.stiffness.shape[0])
    load[soft.point_dofs[points].ravel()] = forces.ravel()
    single = solver.Factorisation(stiff.free_stiffness, single_precision=True)
    assert fem._refined_solve(stiff.free_stiffness, single, load[stiff.free_dofs]) is None
    del single
    for mechanics, single_precision in ((soft, True), (stiff, False)):
        factor = mechanics.recovery_factor()
        assert factor.single_precision == single_precision
        solves = []
        real_solve = factor.solve
        monkeypatch.setattr(factor, "solve", lambda rhs: solves.append(1) or real_solve(rhs))
        u = np.zeros(mechanics.stiffness.shape[0])
        u[mechanics.point_dofs] = mechanics.displacement_from_forces(points, forces)
        free = mechanics.free_dofs
        residual = load[free] - mechanics.free_stiffness @ u[free]
        assert len(solves) == 1
        assert np.linalg.norm(residual) <= fem.RECOVERY_RESIDUAL_TOLERANCE * np.linalg.norm(load[free])


def test_a_field_that_no_solve_recovers_refuses_the_frame(coarse_phantom, monkeypatch):
    """Where neither the recovery factor nor the double-precision one reaches the residual tolerance, the
    contact solve is refused with the reason, never returned with that field."""
    import types
    scene, mechanics = coarse_phantom
    useless = types.SimpleNamespace(solve=np.zeros_like, single_precision=True)
    monkeypatch.setitem(mechanics._runtime, "recovery", useless)
    monkeypatch.setitem(mechanics._runtime, "double", useless)
    pose = tilted_pose_mm((0, 0, -2))
    with pytest.raises(contact.ContactError, match="relative residual tolerance"):
        contact.solve_contact(mechanics, scene.probe, pose, back_project(scene.probe, scene.box, pose), None)


def test_precompute_is_cached_and_frames_are_deterministic(coarse_phantom, scene_path):
    scene, mechanics = coarse_phantom
    fem._MEMORY.clear()
    code = ("import time; from deformus_ros.scene import load_scene; from deformus_ros.mechanics import assembly as fem; "
            f"s = load_scene({str(scene_path)!r}, ['mesh.level=coarse']); t = time.perf_counter(); "
            "m = fem.precompute(s); print(m.loaded_from_cache, time.perf_counter() - t)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out[0] == "True" and float(out[1]) < 10
    reloaded = fem.precompute(scene)
    assert reloaded.loaded_from_cache and np.array_equal(reloaded.stiffness.data, mechanics.stiffness.data)
    pose = tilted_pose_mm((2, 1, -4), 10)
    bp = back_project(scene.probe, scene.box, pose)
    points = np.random.default_rng(0).uniform([-0.015, -0.0025, -0.02], [0.015, 0.0025, 0], (5000, 3))
    runs, results = [], []
    for m in (mechanics, reloaded, reloaded):
        results.append(contact.solve_contact(m, scene.probe, pose, bp, scene.friction))
        runs.append((results[-1].nodal_forces_n, displacement_at(m, results[-1].point_displacement_m, points)))
    # The fresh process state read the tile from the disk cache once, then kept it in memory.
    assert results[1].tile.loaded_from_cache and "contact_prepare" in results[1].stage_seconds
    assert "contact_prepare" not in results[2].stage_seconds
    for forces, u in runs[1:]:
        assert np.array_equal(forces, runs[0][0]) and np.array_equal(u, runs[0][1], equal_nan=True)


def test_tiles_do_not_show_in_the_solution(coarse_phantom):
    """Condensation onto any tile that covers the contact is exact: two different tiles give the same
    solution to round-off, so a probe moving from one tile to the next sees no boundary; and so does a solve
    that follows only the tile's points near the probe."""
    scene, mechanics = coarse_phantom
    pose = tilted_pose_mm((3, 4, -2), 12)
    bp = back_project(scene.probe, scene.box, pose)
    result = contact.solve_contact(mechanics, scene.probe, pose, bp, scene.friction)
    lower, upper = result.tile.lower_m, result.tile.upper_m
    # The tile asked to cover its own region reaches further on every side: another condensation of the body.
    wider, _ = condensation.contact_tile(mechanics, lower, upper)
    assert wider.index != result.tile.index and len(wider.points) > len(result.tile.points)
    timings = {}
    # ... and on all of its points, where the frame's own solve followed only those near the probe
    other, _, _ = contact._solve_on_tile(mechanics, wider, contact.ProbeIndenter(scene.probe, pose),
                                         bp.rigid_displacement, bp.indentation_m, scene.friction, None, timings,
                                         True)
    assert other.converged and result.converged
    scale, tile = np.abs(result.point_displacement_m).max(), result.tile.points
    difference = np.abs(other.point_displacement_m - result.point_displacement_m)
    assert difference[tile].max() < 1e-9 * scale
    # Off the tiles, each field carries the single-precision recovery's error (3e-6 of the scale measured).
    assert difference.max() < fem.RECOVERY_RESIDUAL_TOLERANCE * scale
    assert np.allclose(other.contact_force_n, result.contact_force_n, rtol=1e-9, atol=1e-12)


def test_a_point_left_out_of_the_solve_that_goes_through_the_probe_brings_the_whole_tile_in(coarse_phantom,
                                                                                            monkeypatch):
    """The iterations follow only the tile's points near the probe; if any other point ends up inside the
    probe, the frame is solved again on the whole tile, to the same solution as when nothing is left out."""
    scene, mechanics = coarse_phantom
    pose = tilted_pose_mm((3, 4, -2), 12)
    bp = back_project(scene.probe, scene.box, pose)
    expected = contact.solve_contact(mechanics, scene.probe, pose, bp, None)
    calls = []

    def deepest_only(indenter, tile, history):  # follows one point: its neighbours then go through the probe
        calls.append(len(tile.points))
        overlap = indenter.project(tile.points_m)[0]
        return overlap == overlap.max()

    solves = []
    solve_on_tile = contact._solve_on_tile

    def recorded(*args):
        solves.append(args[-1])  # whole_tile
        return solve_on_tile(*args)

    monkeypatch.setattr(contact, "_near_probe", deepest_only)
    monkeypatch.setattr(contact, "_solve_on_tile", recorded)
    result = contact.solve_contact(mechanics, scene.probe, pose, bp, None)
    assert solves == [False, True] and len(calls) == 1
    assert not result.problems, result.problems
    assert expected.converged and result.tile.index == expected.tile.index
    assert np.allclose(result.contact_force_n, expected.contact_force_n, rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(result.active, expected.active)


def test_scipy_fallback_gives_the_pardiso_numbers(scene_path, monkeypatch):
    """Without MKL PARDISO, the SuperLU fallback condenses and solves to the same numbers (round-off)."""
    if solver.backend() != "pardiso":
        pytest.skip("PARDISO is not available here: the fallback is what every other test runs")
    mechanics = fem.precompute(block_scene(scene_path, 20, 10, 0.3, 1, level="coarse"))
    free = mechanics.free_dofs
    matrix = mechanics.stiffness[free][:, free].tocsr()
    size = 60
    pardiso_schur = solver.schur_complement(matrix, np.arange(matrix.shape[0]), size)
    rhs = np.random.default_rng(3).normal(size=matrix.shape[0])
    pardiso_u = solver.Factorisation(matrix).solve(rhs)
    monkeypatch.setattr(solver, "_PARDISO", None)
    assert solver.backend() == "superlu"
    fallback_schur = solver.schur_complement(matrix, np.arange(matrix.shape[0]), size)
    assert np.abs(fallback_schur - pardiso_schur).max() < 1e-8 * np.abs(pardiso_schur).max()
    fallback_u = solver.Factorisation(matrix).solve(rhs)
    assert np.abs(fallback_u - pardiso_u).max() < 1e-8 * np.abs(pardiso_u).max()


def test_a_tile_condensed_through_the_patches_pressures_is_the_patched_stiffness_own(scene_path, monkeypatch):
    """With volume patches a tile is condensed from the mixed form, one pressure a patch eliminated with the
    interior: the same Schur complement as the patched stiffness's own, with PARDISO and with SuperLU."""
    mechanics = fem.precompute(load_scene(scene_path, ["mesh.level=coarse", "mesh.elements_per_volume_patch=4"]))
    assert len(mechanics.patch_lame_lambda_pa) == mechanics.element_patch.max() + 1
    top = mechanics.top_points_m
    points = mechanics.top_points[np.linalg.norm(top[:, :2], axis=1) < 4e-3]
    tile_dofs = mechanics.point_dofs[points].ravel()
    interior = np.setdiff1d(mechanics.free_dofs, tile_dofs)
    patched = solver.spd_inverse(solver.schur_complement(mechanics.stiffness, np.concatenate([interior, tile_dofs]),
                                                         len(tile_dofs)))
    scale = np.abs(patched).max()
    assert np.abs(condensation._condense(mechanics, points) - patched).max() < 1e-10 * scale
    monkeypatch.setattr(solver, "_PARDISO", None)
    assert np.abs(condensation._condense(mechanics, points) - patched).max() < 1e-8 * scale


def test_volume_patches_are_small_connected_groups_of_one_material(coarse_phantom):
    from deformus_ros.mechanics.volume_patches import _face_neighbours, volume_patches
    _, mechanics = coarse_phantom
    tets, labels = mechanics.mesh.tets, mechanics.mesh.labels
    assert np.array_equal(mechanics.element_patch, np.arange(len(tets)))  # the default: each its own
    patch = volume_patches(tets, labels, 4)
    assert np.array_equal(patch, volume_patches(tets, labels, 4))  # a pure function of the mesh
    sizes = np.bincount(patch)
    assert np.median(sizes) == 4 and sizes.max() <= 8 and (sizes == 1).mean() < 0.01
    assert np.all(labels == labels[np.argsort(patch)][np.searchsorted(np.sort(patch), patch)])  # one material
    # Every element of a larger patch shares a face with another element of it.
    neighbours = _face_neighbours(tets)
    same = (neighbours >= 0) & (patch[np.maximum(neighbours, 0)] == patch[:, None])
    assert np.all(same.any(axis=1) | (sizes[patch] == 1))
