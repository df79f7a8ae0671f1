"""Bench section "Sweep": contact anywhere on the skin, what it costs along a freehand sweep.

Three measurements on the default phantom, `preview` imaging:
- first contact in an area not yet prepared: each tile's condensation, built cold (an empty tile cache);
- per-frame cost along the freehand sweep (`config/trajectories/freehand_sweep.yaml`'s motion), once every
  tile it needs exists: contact + friction, field recovery and checks, scatterers, imaging, end to end;
- force continuity: a slide along the vessel at a constant 3 mm, 0.5 mm steps, across tile boundaries:
  the largest change of force between neighbouring poses (target: below 2 %) away from the phantom's side
  faces, the same beside the force's smooth trend, and over the whole slide.
"""
from __future__ import annotations

import os
import statistics
import tempfile
import time

import numpy as np
import scipy.signal

# The target holds away from the phantom's edges: within about this distance of a free side face the tissue
# under the probe is measurably softer (on the default phantom the force falls from 1.22 N mid-slide to 0.84 N
# with the face 2.5 mm from the side), a smooth physical trend of up to 2-3 % per 0.5 mm step by itself.
EDGE_CLEARANCE_M = 10e-3


def sweep_rows(quick: bool):
    from ..mechanics.condensation import TILE_PITCH_M
    from ..paths import default_scene_path
    from ..pipeline import Simulator
    from ..pose import PoseError, parse_pose_mm
    from ..scene import load_scene
    from ..sweep import freehand_sweep

    scene = load_scene(default_scene_path())
    simulator = Simulator(scene, "preview")
    frictionless = Simulator(load_scene(default_scene_path(), ["effects.friction=off"]), "preview")
    simulator.prepare()
    length_mm = 6.0 if quick else 50.0
    poses = [p.to_pose() for p in freehand_sweep(scene, length_mm=length_mm)]
    slide_mm = np.arange(-length_mm / 2, length_mm / 2 + 1e-9, 0.5)

    previous = os.environ.get("DEFORMUS_CACHE")
    prepare_s, forces = [], []
    with tempfile.TemporaryDirectory() as cold:
        os.environ["DEFORMUS_CACHE"] = cold  # the stiffness is in memory; tiles are built from nothing
        simulator.mechanics()._runtime.pop("tiles", None)
        try:
            for y in slide_mm:  # frictionless: the force's continuity across tiles, not friction's drag
                deformation = frictionless.deform(parse_pose_mm(f"0 {y:.3f} -3 0 1 0 0"))
                if "contact_prepare" in deformation.stage_seconds:
                    prepare_s.append(deformation.stage_seconds["contact_prepare"])
                forces.append(float(np.linalg.norm(deformation.contact.contact_force_n)))
            for pose in poses:  # the sweep's own tiles, so that the timed pass below prepares nothing
                try:
                    simulator.deform(pose)
                except PoseError:
                    pass  # counted in the timed pass
            simulator.forget_contact()
            frames, refused = [], []
            for pose in poses:
                start = time.perf_counter()
                try:
                    frame = simulator.simulate(pose)
                except PoseError as e:  # reported, like `demo --sweep` reports it
                    refused.append(str(e))
                    continue
                frames.append((frame, time.perf_counter() - start))
        finally:
            if previous is None:
                os.environ.pop("DEFORMUS_CACHE", None)
            else:
                os.environ["DEFORMUS_CACHE"] = previous
    jumps = np.abs(np.diff(forces)) / np.array(forces[:-1])
    # What the jumps are made of: the force's smooth trend (softer tissue towards a free side) and what is
    # left beside it (a local quadratic over +-2 mm taken out): internal boundaries, or nodes entering
    # contact, would show in the second.
    window = min(9, len(forces) if len(forces) % 2 else len(forces) - 1)  # odd, as Savitzky-Golay needs
    trend = scipy.signal.savgol_filter(forces, window, 2) if window > 2 else np.asarray(forces)
    beside_trend = np.abs(np.diff(np.asarray(forces) - trend)) / np.array(forces[:-1])
    clearance = scene.box.upper_m[1] - np.abs(slide_mm) * 1e-3 - scene.probe.face_width_m / 2
    inner = (clearance[:-1] >= EDGE_CLEARANCE_M - 1e-9) & (clearance[1:] >= EDGE_CLEARANCE_M - 1e-9)
    # a slide with no step that far from the sides has no number to put beside the target: not 0 %
    inner_jumps = jumps[inner] if inner.any() else np.full(1, np.nan)
    inner_beside_trend = beside_trend[inner] if inner.any() else np.full(1, np.nan)
    flagged = sum(f.friction_incomplete for f, _ in frames)
    stage_ms = {name: statistics.median(1e3 * f.stage_seconds.get(name, 0.0) for f, _ in frames)
                for name in ("contact", "friction", "displacement_field", "scatterers_deformed", "imaging")}
    rows = [{"measure": "first contact in a new area (tile condensation, cold), s",
             "median": statistics.median(prepare_s) if prepare_s else 0.0,
             "max": max(prepare_s, default=0.0), "count": len(prepare_s), "target": "<= 15"},
            {"measure": "sweep frame end to end, ms", "median": statistics.median(1e3 * t for _, t in frames),
             "max": max(1e3 * t for _, t in frames), "count": len(frames), "target": ""},
            {"measure": "sweep frame contact + friction, ms",
             "median": stage_ms["contact"] + stage_ms["friction"],
             "max": max(1e3 * (f.stage_seconds.get("contact", 0) + f.stage_seconds.get("friction", 0))
                        for f, _ in frames), "count": len(frames), "target": "<= 30"},
            {"measure": "sweep frame field recovery + checks, ms", "median": stage_ms["displacement_field"],
             "max": max(1e3 * f.stage_seconds.get("displacement_field", 0) for f, _ in frames),
             "count": len(frames), "target": ""},
            {"measure": "sweep frame deformed scatterers, ms", "median": stage_ms["scatterers_deformed"],
             "max": max(1e3 * f.stage_seconds.get("scatterers_deformed", 0) for f, _ in frames),
             "count": len(frames), "target": ""},
            {"measure": "sweep frame imaging (preview), ms", "median": stage_ms["imaging"],
             "max": max(1e3 * f.stage_seconds.get("imaging", 0) for f, _ in frames), "count": len(frames),
             "target": ""},
            {"measure": "sweep frames refused (with their reason, below)", "median": len(refused),
             "max": len(refused), "count": len(poses), "target": "0"},
            {"measure": "sweep frames flagged friction incomplete (drag not trustworthy)", "median": flagged,
             "max": flagged, "count": len(frames), "target": "0"},
            {"measure": f"force change between poses 0.5 mm apart at 3 mm, frictionless, face >= "
                        f"{EDGE_CLEARANCE_M * 1e3:g} mm from the phantom's sides, %",
             "median": 100 * float(np.median(inner_jumps)), "max": 100 * float(inner_jumps.max()),
             "count": int(inner.sum()), "target": "< 2"},
            {"measure": "the same, the smooth trend (a quadratic over +-2 mm) taken out, %",
             "median": 100 * float(np.median(inner_beside_trend)), "max": 100 * float(inner_beside_trend.max()),
             "count": int(inner.sum()), "target": ""},
            {"measure": "the same over the whole slide (up to 2.5 mm from the sides), %",
             "median": 100 * float(np.median(jumps)), "max": 100 * float(jumps.max()), "count": len(jumps),
             "target": ""}]
    notes = [f"Slide {slide_mm[0]:g}..{slide_mm[-1]:g} mm along the vessel; tiles change every "
             f"{TILE_PITCH_M * 1e3:g} mm; force {min(forces):.3f}..{max(forces):.3f} N.",
             f"Sweep: {len(frames)} frames over {length_mm:g} mm with hand variability, preview preset, friction "
             "carried from frame to frame."] + [f"Refused: {reason}" for reason in sorted(set(refused))]
    return rows, notes
