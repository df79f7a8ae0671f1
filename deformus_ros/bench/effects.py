"""The cost of each effect: the paper's §3.2 trajectory with one effect switched off at a time."""
from __future__ import annotations

import numpy as np

from ..paths import default_scene_path
from ..pipeline import Simulator
from ..pose import PoseError
from ..scene import load_scene
from ..trajectory import paper_indentation_sequence

VARIANTS = [("all (auto)", []), ("deformation off", ["effects.deformation=off"]),
            ("friction off", ["effects.friction=off"]), ("fov_expansion off", ["effects.fov_expansion=off"]),
            ("elevation off", ["effects.elevation=off"]), ("attenuation off", ["effects.attenuation=off"]),
            ("compounding off", ["effects.compounding=off"])]


def warm_frames(scene, preset: str, poses) -> tuple[list, list[str]]:
    """The frames of `poses` from a fresh simulator, with compilation, the FEM precompute and every cache
    warmed first (by an untimed frame at a nearby pose, which the timed frames cannot reuse), and the
    reasons of the poses it refused (a bench reports them, as `simulate` counts them)."""
    simulator = Simulator(scene, preset)
    simulator.prepare()
    simulator.simulate(poses[0].moved_to(poses[0].position_m + [1e-4, 0, 0]))
    frames, refused = [], []
    for pose in poses:
        try:
            frames.append(simulator.simulate(pose))
        except PoseError as e:
            refused.append(str(e))
    return frames, refused


def refusal_note(refused: list[str]) -> list[str]:
    """One note line per distinct reason a bench's frames were refused."""
    return [f"{refused.count(reason)} frame(s) refused: {reason}" for reason in dict.fromkeys(refused)]


def effect_rows(quick: bool):
    frames = 2 if quick else 5
    preset = "preview" if quick else "fast"
    base = load_scene(default_scene_path())
    poses = [p.to_pose() for p in paper_indentation_sequence(base, frames=frames)]
    rows, refused = [], []
    for name, overrides in VARIANTS:
        per_frame, variant_refused = warm_frames(load_scene(default_scene_path(), overrides), preset, poses)
        refused += [f"{name}: {reason}" for reason in variant_refused]
        stage = lambda key: float(np.median([f.stage_seconds.get(key, 0.0) for f in per_frame])) * 1e3
        rows.append({"variant": name, "frame ms": float(np.median([f.total_seconds for f in per_frame])) * 1e3,
                     "contact ms": stage("contact"),
                     "scatterers ms": stage("scatterers_deformed") + stage("scatterers"),
                     "imaging ms": stage("imaging"),
                     "scatterers imaged": int(np.median([len(f.amplitudes) for f in per_frame])),
                     "stages": " ".join(s for s in per_frame[-1].stages)})
    return rows, [f"Preset {preset}, {frames} frames of the paper's sec. 3.2 sequence, medians per frame "
                  "over the frames simulated."] + refusal_note(refused)
