"""What mechanical accuracy costs in time: mesh levels and element orders of the default phantom.

    .venv/bin/python -m deformus_ros.bench.fem [--quick]   (also a section of `deformus bench`)

Per level: cold precompute (mesh, assembly, factorisation), warm start (new process: read the
cache, factorise), a frame's contact + friction solve with its field recovery and checks (the first frame
also condenses its tile), displacement at 1e5 points (point location, interpolation), and the error of each
accuracy quantity against the most accurate configuration (a convergence study). Timings are medians;
the machine is shared, so expect noise. Run with OPENBLAS_NUM_THREADS=1 (set here when run as a script):
threaded BLAS on small dense blocks is slower and erratic on two busy cores.
"""
from __future__ import annotations

import os
import sys

if __name__ == "__main__":
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import statistics
import tempfile
import time

import numpy as np


def _poses():
    from deformus_ros.pose import tilted_pose_mm
    return [tilted_pose_mm((0, 0, -3)), tilted_pose_mm((2, 1, -2), 10), tilted_pose_mm((-3, 0, -2), -5),
            tilted_pose_mm((0, 0, -6))]


def _vessel_points(scene) -> np.ndarray:
    """Points in the middle of the vessel wall under the probe (reference positions)."""
    vessel = next(inc for inc in scene.inclusions if inc.name == "vessel")
    radius = (vessel.inner_radius_m + vessel.outer_radius_m) / 2
    angle, y = np.meshgrid(np.linspace(0, 2 * np.pi, 48, endpoint=False), np.linspace(-2e-3, 2e-3, 9))
    c = np.asarray(vessel.center_m)
    return np.stack([c[0] + radius * np.cos(angle.ravel()), y.ravel(), c[2] + radius * np.sin(angle.ravel())], 1)


def _lumen_points(scene) -> np.ndarray:
    """The lumen's boundary in the plane y = 0 (reference positions)."""
    from deformus_ros.lumen import lumen_ring
    vessel = next(inc for inc in scene.inclusions if inc.name == "vessel")
    return lumen_ring(vessel, np.zeros(3), n_points=72)[0]


# The accuracy case: the untilted probe pressed 2 mm straight down over the vessel, frictionless (as an
# independent solver would be set up), where force, vessel and lumen are compared between meshes.
ACCURACY_INDENTATION_MM = 2.0
ACCURACY_QUANTITIES = ("force_n", "vessel_uz_m", "lumen_squeeze", "contact_area_m2")


def _accuracy(scene, mechanics) -> dict:
    from deformus_ros.backprojection import back_project
    from deformus_ros.mechanics import contact, fields
    from deformus_ros.pose import tilted_pose_mm
    pose = tilted_pose_mm((0, 0, -ACCURACY_INDENTATION_MM))
    result = contact.solve_contact(mechanics, scene.probe, pose, back_project(scene.probe, scene.skin, pose), None)
    result.require_sound()
    ring, lumen = _vessel_points(scene), _lumen_points(scene)
    moved = lumen + fields.displacement_at(mechanics, result.point_displacement_m, lumen)
    return dict(force_n=result.normal_force_n,
                vessel_uz_m=float(np.nanmean(fields.displacement_at(mechanics, result.point_displacement_m,
                                                                     ring)[:, 2])),
                lumen_squeeze=float(1 - np.ptp(moved[:, 2]) / np.ptp(lumen[:, 2])),
                contact_area_m2=result.contact_area_m2)


def configurations(quick: bool) -> list[tuple[str, int, int, int]]:
    """(mesh level, element order, elements across the vessel wall, linear elements per volume patch), the
    last the reference the others are compared with (0 across: the level's sizes only, about one element
    across the wall). Quadratic elements bend well with one across the wall, linear ones do not (default P1
    with 0 shows what the default's two buy), and linear ones lock unless they share their volume change over
    patches (default P1 with 1 a patch shows what the default's four buy)."""
    if quick:
        return [("coarse", 1, 0, 4), ("default", 1, 2, 4), ("coarse", 2, 0, 1)]
    return [("coarse", 1, 0, 4), ("default", 1, 0, 4), ("default", 1, 2, 1), ("default", 1, 2, 4),
            ("fine", 1, 2, 4), ("coarse", 2, 0, 1), ("default", 2, 0, 1)]


def _name(level: str, order: int, across: int, patch: int) -> str:
    return (f"{level} P{order}" + (f", {across} across wall" if across else "")
            + (f", {patch} a volume patch" if order == 1 else ""))


def run(quick: bool = False) -> dict:
    from deformus_ros.mechanics import assembly, contact, fields
    from deformus_ros.backprojection import back_project
    from deformus_ros.paths import default_scene_path
    from deformus_ros.scene import load_scene

    configs = configurations(quick)
    repeats = 5 if quick else 15
    rng = np.random.default_rng(0)
    points = rng.uniform([-15e-3, -2.5e-3, -20e-3], [15e-3, 2.5e-3, 0.0], (100_000, 3))
    rows, vessel_u = {}, {}
    with tempfile.TemporaryDirectory() as cache:
        previous = os.environ.get("DEFORMUS_CACHE")
        os.environ["DEFORMUS_CACHE"] = cache
        try:
            for level, order, across, patch in configs:
                name = _name(level, order, across, patch)
                scene = load_scene(default_scene_path(), [f"mesh.level={level}", f"mesh.element_order={order}",
                                                          f"mesh.elements_across_wall={across}",
                                                          f"mesh.elements_per_volume_patch={patch}"])
                assembly._MEMORY.clear()
                start = time.perf_counter()
                mechanics = assembly.precompute(scene)
                cold = time.perf_counter() - start
                assembly._MEMORY.clear()
                start = time.perf_counter()
                mechanics = assembly.precompute(scene)
                warm = time.perf_counter() - start
                frame_ms, field_ms, iterations = [], [], []
                for pose in _poses():
                    bp = back_project(scene.probe, scene.skin, pose)
                    for _ in range(repeats):
                        start = time.perf_counter()
                        result = contact.solve_contact(mechanics, scene.probe, pose, bp, scene.friction)
                        frame_ms.append(1e3 * (time.perf_counter() - start))
                        start = time.perf_counter()
                        fields.displacement_at(mechanics, result.point_displacement_m, points)
                        field_ms.append(1e3 * (time.perf_counter() - start))
                    iterations.append(result.iterations)
                pose = _poses()[1]
                result = contact.solve_contact(mechanics, scene.probe, pose,
                                               back_project(scene.probe, scene.skin, pose), scene.friction)
                vessel_u[name] = fields.displacement_at(mechanics, result.point_displacement_m,
                                                        _vessel_points(scene))
                q = mechanics.mesh.quality
                rows[name] = dict(nodes=q.n_nodes, tets=q.n_tets, order=mechanics.order,
                                  dofs=int(mechanics.stiffness.shape[0]),
                                  condensed_dofs=int(result.tile.compliance.shape[0]), min_gamma=q.min_gamma,
                                  precompute_s=cold, warm_start_s=warm, stages_s=dict(mechanics.seconds),
                                  frame_ms=statistics.median(frame_ms),
                                  frame_p90_ms=float(np.percentile(frame_ms, 90)),
                                  displacement_1e5_ms=statistics.median(field_ms),
                                  iterations=max(iterations), **_accuracy(scene, mechanics))
        finally:
            if previous is None:
                os.environ.pop("DEFORMUS_CACHE", None)
            else:
                os.environ["DEFORMUS_CACHE"] = previous
            assembly._MEMORY.clear()
    reference = _name(*configs[-1])
    finest = vessel_u[reference]
    scale = np.nanmax(np.linalg.norm(finest, axis=1))
    for name, row in rows.items():
        difference = np.linalg.norm(vessel_u[name] - finest, axis=1)
        row["vessel_max_diff_um"] = 1e6 * float(np.nanmax(difference))
        row["vessel_rel_diff"] = float(np.nanmax(difference) / scale)
        for quantity in ACCURACY_QUANTITIES:
            row[f"{quantity}_error"] = row[quantity] / rows[reference][quantity] - 1
    return {"levels": rows, "reference_level": reference, "vessel_max_displacement_um": 1e6 * float(scale)}


def mesh_level_rows(quick: bool):
    """`deformus bench` section: per mesh level and element order, precompute and frame cost, and each
    accuracy quantity's difference to the most accurate configuration (the convergence study)."""
    report = run(quick)
    rows = [{"mesh": name, "DOFs": r["dofs"], "tile DOFs": r["condensed_dofs"],
             "precompute s": r["precompute_s"], "warm start s": r["warm_start_s"], "frame ms": r["frame_ms"],
             "frame p90 ms": r["frame_p90_ms"], "u at 1e5 points ms": r["displacement_1e5_ms"],
             "force N": r["force_n"], "force err.": r["force_n_error"],
             "vessel uz err.": r["vessel_uz_m_error"], "lumen squeeze": r["lumen_squeeze"],
             "squeeze err.": r["lumen_squeeze_error"], "contact area err.": r["contact_area_m2_error"],
             "tilted vessel rel. diff.": r["vessel_rel_diff"]}
            for name, r in report["levels"].items()]
    return rows, [f"Errors against {report['reference_level']} (the most accurate configuration run), for the "
                  f"untilted probe pressed {ACCURACY_INDENTATION_MM:g} mm over the vessel, frictionless: normal "
                  "force, the vessel wall's mean vertical displacement, the lumen's vertical squeeze, contact "
                  "area. 'tilted vessel rel. diff.': largest vessel-wall displacement difference at a 10 deg "
                  f"tilt, relative to its largest displacement ({report['vessel_max_displacement_um']:.0f} um). "
                  "Frame = contact + friction solve, field recovery and checks."]


# The cost-scaling section's mesh axis: the P1 levels, coarsest first (a quick run leaves out the fine one).
SCALING_LEVELS = ("coarse", "default", "fine")
# The 1 and 2 mm frames are simulated this many times over (each pass continuing the sequence), so that the
# median is not one frame's: a coarse preview frame is about 20 ms, and in a test run on a machine with 20 %
# of its CPU stolen by the hypervisor the median of two came out at 77 ms (its mechanics 73 % of it), level
# with the default mesh's.
SCALING_PASSES = 3


def mesh_size_scaling_rows(quick: bool):
    """How each preset's whole deforming frame grows with the mesh: the paper's sec. 3.2 frames of 1 and 2 mm
    (30 deg tilt, friction on; SCALING_PASSES times over) at each P1 mesh level, 7 plane waves and about 4000
    scatterers in a 1 mm slab (the imaging axes' base), with the fitted log-log exponent of the median seconds
    against DOFs. Compilation, precompute and each level's first tile are warmed before timing
    (`warm_frames`)."""
    from deformus_ros.bench.effects import warm_frames
    from deformus_ros.bench.imaging import fitted_exponent
    from deformus_ros.mechanics import assembly
    from deformus_ros.paths import default_scene_path
    from deformus_ros.scene import load_scene
    from deformus_ros.trajectory import paper_indentation_sequence
    levels = SCALING_LEVELS[:2] if quick else SCALING_LEVELS
    rows, mechanics_share = [], []
    for preset in ("preview", "fast", "reference"):
        dofs, seconds = [], []
        for level in levels:
            scene = load_scene(default_scene_path(), [f"mesh.level={level}", "acquisition.elevation_slab_mm=1",
                                                      "acquisition.plane_waves=7", "scatterers.density_per_mm3=6"])
            # its first frame only touches; the 1 and 2 mm frames are within the linear model's strain limit
            poses = [p.to_pose() for p in paper_indentation_sequence(scene, frames=3)[1:]] * SCALING_PASSES
            frames, refused = warm_frames(scene, preset, poses)
            if refused:
                raise RuntimeError(f"mesh size scaling, {level} mesh, {preset}: {refused[0]}")
            dofs.append(int(assembly.precompute(scene).stiffness.shape[0]))  # the simulator's, from memory
            seconds.append(float(np.median([f.total_seconds for f in frames])))
            mechanics = float(np.median([f.stage_seconds.get("contact", 0.0) + f.stage_seconds.get("friction", 0.0)
                                         + f.stage_seconds.get("displacement_field", 0.0) for f in frames]))
            mechanics_share.append(f"{preset} {level} {mechanics / seconds[-1]:.0%}")
        rows.append({"preset": preset, "axis": "mesh DOFs", "sizes": " ".join(f"{d:g}" for d in dofs),
                     "s/frame": " ".join(f"{t:.3g}" for t in seconds), "fitted exponent": fitted_exponent(dofs, seconds)})
    return rows, [f"mesh DOFs: whole frames (back-projection, contact, friction, field, deformed scatterers, image) "
                  f"at the P1 levels {', '.join(levels)}, the median of the sec. 3.2 sequence's 1 and 2 mm frames, "
                  f"{SCALING_PASSES} passes. "
                  "Share of contact, friction and field recovery in them: " + ", ".join(mechanics_share) + "."]


def _print(report: dict) -> None:
    for name, r in report["levels"].items():
        print(f"{name:27} {r['dofs']:7d} DOFs, tile {r['condensed_dofs']:5d}, precompute {r['precompute_s']:6.1f} s, "
              f"frame {r['frame_ms']:6.1f} ms, force {r['force_n']:.4f} N ({r['force_n_error']:+.1%}), vessel uz "
              f"{r['vessel_uz_m_error']:+.1%}, squeeze {r['lumen_squeeze']:.3f} ({r['lumen_squeeze_error']:+.1%}), "
              f"area {r['contact_area_m2_error']:+.1%}")
    print(f"against {report['reference_level']}")


if __name__ == "__main__":
    _print(run(quick="--quick" in sys.argv[1:]))
