"""What large-strain accuracy costs in time: the linear model against the neo-Hookean one.

    .venv/bin/python -m deformus_ros.bench.mechanics_models [--quick]   (also a section of `deformus bench`)

Frictionless indentation of the default phantom over the vessel, deeper frame by frame as in a sequence
(each neo-Hookean frame warm-started from the previous one): untilted, then the paper's sec. 3.2 sequence
(30 deg tilt, 1-5 mm) and a press at tracker rate (2-3 mm, 0.1 mm a frame; neither in --quick). Per
depth: each model's contact time (median of repeats for the linear model, whose frames are independent; the
one warm-started solve for the neo-Hookean model), the probe's force, the vessel top's displacement, and
their differences. A frame a model refuses shows the reason instead of numbers. Run with
OPENBLAS_NUM_THREADS=1 on a shared machine.
"""
from __future__ import annotations

import os
import sys

if __name__ == "__main__":
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import time

import numpy as np

FULL_DEPTHS_MM = (0.5, 1, 2, 4, 8, 12)
QUICK_DEPTHS_MM = (0.5, 2)
# 2.0-3.0 mm: the first from first contact, then 0.1 mm a frame
TRACKER_RATE_DEPTHS_MM = tuple(round(2.0 + 0.1 * k, 1) for k in range(11))


def mechanics_model_rows(quick: bool):
    from ..backprojection import back_project
    from ..mechanics import assembly, contact, large_contact
    from ..mechanics.fields import displacement_at
    from ..paths import default_scene_path
    from ..pose import tilted_pose_mm
    from ..scene import load_scene
    from ..trajectory import paper_indentation_sequence

    level = "coarse" if quick else "default"
    scene = load_scene(default_scene_path(), [f"mesh.level={level}"])
    mechanics = assembly.precompute(scene)
    vessel = next(inc for inc in scene.inclusions if inc.name == "vessel")
    vessel_top = np.array([[vessel.center_m[0], vessel.center_m[1], vessel.center_m[2] + vessel.outer_radius_m]])
    cases = [("untilted", tilted_pose_mm((0, 0, -depth_mm))) for depth_mm in
             (QUICK_DEPTHS_MM if quick else FULL_DEPTHS_MM)]
    if not quick:  # the paper's sec. 3.2 sequence: 30 deg tilt, 1-5 mm, hand jitter
        cases += [("sec. 3.2, 30 deg", p.to_pose()) for p in paper_indentation_sequence(scene, frames=6)[1:]]
        # a press at tracker rate: 3 mm/s at 30 Hz, each frame one load step from the last
        cases += [("tracker rate, 0.1 mm a frame", tilted_pose_mm((0, 0, -depth_mm)))
                  for depth_mm in TRACKER_RATE_DEPTHS_MM]
    start, rows = None, []
    for case, pose in cases:
        projection = back_project(scene.probe, scene.box, pose)
        if rows and case != rows[-1]["case"]:
            start = None  # a new sequence starts from first contact
        row = {"case": case, "indentation mm": projection.indentation_m * 1e3}
        linear = _timed(lambda: contact.solve_contact(mechanics, scene.probe, pose, projection, None),
                        repeats=3)
        if isinstance(linear[1], Exception) or linear[1].problems:
            row["linear"] = _reason(linear[1])
        else:
            result = linear[1]
            row.update({"linear s/frame": linear[0], "linear force N": result.normal_force_n,
                        "linear vessel dz mm": displacement_at(mechanics, result.point_displacement_m,
                                                               vessel_top)[0, 2] * 1e3,
                        "linear strain (3 mm avg.)": result.strain})
        large = _timed(lambda: large_contact.solve_large_contact(mechanics, scene, pose, projection, start),
                       repeats=0)
        if isinstance(large[1], Exception) or large[1][0].problems:
            row["neo-Hookean"] = _reason(large[1] if isinstance(large[1], Exception) else large[1][0])
            start = None
        else:
            result, start = large[1]
            row.update({"neo-Hookean s/frame": large[0], "Newton iterations": result.iterations,
                        "neo-Hookean force N": result.normal_force_n,
                        "neo-Hookean vessel dz mm": displacement_at(mechanics, result.point_displacement_m,
                                                                    vessel_top)[0, 2] * 1e3})
            if "linear force N" in row:
                row["force diff. %"] = 100 * (row["neo-Hookean force N"] / row["linear force N"] - 1)
                row["vessel dz diff. mm"] = row["neo-Hookean vessel dz mm"] - row["linear vessel dz mm"]
        rows.append(row)
    notes = [f"Mesh level {level}, probe over the vessel, frictionless; the neo-Hookean frames of a case are a "
             "sequence (each warm-started from the one above), so their time includes the load steps from "
             f"the previous depth ({large_contact.LOAD_STEP_M * 1e3:g} mm each). The tracker-rate case presses "
             "0.1 mm a frame (3 mm/s at 30 Hz): after its first frame, each is one load step from the last, as "
             "in a tracked sequence. Target: <= 2 s per neo-Hookean frame on the default mesh."]
    return rows, notes


def _timed(function, repeats: int):
    """(median seconds, result) of 1 + repeats calls (the first untimed when repeats > 0); a refusal
    (ContactError) is returned as the result."""
    from ..mechanics.contact import ContactError
    times, result = [], None
    for _ in range(1 + repeats):
        start = time.perf_counter()
        try:
            result = function()
        except ContactError as e:  # a refusal is a result here, shown with its reason
            return None, e
        times.append(time.perf_counter() - start)
    return float(np.median(times[1:] if repeats else times)), result


def _reason(outcome) -> str:
    text = str(outcome) if isinstance(outcome, Exception) else "; ".join(outcome.problems)
    return "refused: " + text[:120]


if __name__ == "__main__":
    from . import markdown_table
    rows, notes = mechanics_model_rows("--quick" in sys.argv)
    print(markdown_table(rows))
    print("\n".join(notes))
