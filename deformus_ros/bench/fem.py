"""What mechanical accuracy costs in time: mesh levels of the default phantom.

    .venv/bin/python -m deformus_ros.bench.fem [--quick]   (also a section of `deformus bench`)

Per level: cold precompute (mesh, assembly, factorisation), warm start (new process: read the
cache, factorise), a frame's contact + friction solve with its field recovery and checks (the first frame
also condenses its tile), displacement at 1e5 points (point
location, interpolation), and the vessel's displacement difference to the finest level. Timings are medians;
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


def run(quick: bool = False) -> dict:
    from deformus_ros.mechanics import assembly, contact, fields
    from deformus_ros.backprojection import back_project
    from deformus_ros.paths import default_scene_path
    from deformus_ros.scene import load_scene

    levels = ("coarse", "default") if quick else ("coarse", "default", "fine")
    repeats = 5 if quick else 15
    rng = np.random.default_rng(0)
    points = rng.uniform([-15e-3, -2.5e-3, -20e-3], [15e-3, 2.5e-3, 0.0], (100_000, 3))
    rows, vessel_u = {}, {}
    with tempfile.TemporaryDirectory() as cache:
        previous = os.environ.get("DEFORMUS_CACHE")
        os.environ["DEFORMUS_CACHE"] = cache
        try:
            for level in levels:
                scene = load_scene(default_scene_path(), [f"mesh.level={level}"])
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
                vessel_u[level] = fields.displacement_at(mechanics, result.point_displacement_m,
                                                         _vessel_points(scene))
                q = mechanics.mesh.quality
                rows[level] = dict(nodes=q.n_nodes, tets=q.n_tets, order=mechanics.order,
                                   condensed_dofs=int(result.tile.compliance.shape[0]), min_gamma=q.min_gamma,
                                   precompute_s=cold, warm_start_s=warm, stages_s=dict(mechanics.seconds),
                                   frame_ms=statistics.median(frame_ms),
                                   frame_p90_ms=float(np.percentile(frame_ms, 90)),
                                   displacement_1e5_ms=statistics.median(field_ms),
                                   iterations=max(iterations))
        finally:
            if previous is None:
                os.environ.pop("DEFORMUS_CACHE", None)
            else:
                os.environ["DEFORMUS_CACHE"] = previous
            assembly._MEMORY.clear()
    finest = vessel_u[levels[-1]]
    scale = np.nanmax(np.linalg.norm(finest, axis=1))
    for level in levels:
        difference = np.linalg.norm(vessel_u[level] - finest, axis=1)
        rows[level]["vessel_max_diff_um"] = 1e6 * float(np.nanmax(difference))
        rows[level]["vessel_rel_diff"] = float(np.nanmax(difference) / scale)
    return {"levels": rows, "reference_level": levels[-1], "vessel_max_displacement_um": 1e6 * float(scale)}


def mesh_level_rows(quick: bool):
    """`deformus bench` section: precompute, frame and displacement cost per mesh level, vessel error."""
    report = run(quick)
    rows = [{"level": level, "nodes": r["nodes"], "element order": r["order"], "tile DOFs": r["condensed_dofs"],
             "precompute s": r["precompute_s"], "warm start s": r["warm_start_s"], "frame ms": r["frame_ms"],
             "frame p90 ms": r["frame_p90_ms"], "u at 1e5 points ms": r["displacement_1e5_ms"],
             "vessel diff. to finest mm": r["vessel_max_diff_um"] * 1e-3, "vessel rel. diff.": r["vessel_rel_diff"]}
            for level, r in report["levels"].items()]
    return rows, [f"Vessel displacement compared with the {report['reference_level']} level (largest vessel "
                  f"displacement {report['vessel_max_displacement_um']:.0f} um); frame = contact + friction solve, field recovery and checks."]


def _print(report: dict) -> None:
    print(f"{'level':8} {'nodes':>7} {'tets':>7} {'P':>2} {'tile DOFs':>9} {'gamma':>6} {'precomp s':>9} "
          f"{'warm s':>6} {'frame ms':>8} {'p90':>6} {'u@1e5 ms':>8} {'it':>3} "
          f"{'vessel diff um':>14} {'rel':>6}")
    for level, r in report["levels"].items():
        print(f"{level:8} {r['nodes']:7d} {r['tets']:7d} {r['order']:2d} {r['condensed_dofs']:9d} "
              f"{r['min_gamma']:6.3f} {r['precompute_s']:9.1f} {r['warm_start_s']:6.2f} {r['frame_ms']:8.1f} "
              f"{r['frame_p90_ms']:6.1f} {r['displacement_1e5_ms']:8.1f} {r['iterations']:3d} "
              f"{r['vessel_max_diff_um']:14.1f} {r['vessel_rel_diff']:6.1%}")
    print(f"vessel difference to the {report['reference_level']} level; largest vessel displacement "
          f"{report['vessel_max_displacement_um']:.0f} um. Precompute stages: "
          + "; ".join(f"{k}: " + ", ".join(f"{s} {v:.1f}" for s, v in r["stages_s"].items())
                      for k, r in report["levels"].items()))


if __name__ == "__main__":
    _print(run(quick="--quick" in sys.argv[1:]))
