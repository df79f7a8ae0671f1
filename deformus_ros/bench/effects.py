"""The cost of each effect: the paper's §3.2 trajectory with one effect switched off at a time."""
from __future__ import annotations

import numpy as np

from ..paths import default_scene_path
from ..pipeline import Simulator
from ..scene import load_scene
from ..trajectory import paper_indentation_sequence

VARIANTS = [("all (auto)", []), ("deformation off", ["effects.deformation=off"]),
            ("friction off", ["effects.friction=off"]), ("fov_expansion off", ["effects.fov_expansion=off"]),
            ("elevation off", ["effects.elevation=off"]), ("attenuation off", ["effects.attenuation=off"]),
            ("compounding off", ["effects.compounding=off"])]


def effect_rows(quick: bool):
    frames = 2 if quick else 5
    preset = "preview" if quick else "fast"
    base = load_scene(default_scene_path())
    poses = [p.to_pose() for p in paper_indentation_sequence(base, frames=frames)]
    rows = []
    for name, overrides in VARIANTS:
        simulator = Simulator(load_scene(default_scene_path(), overrides), preset)
        simulator.prepare()
        # An untimed frame at a nearby pose warms every cache without letting the timed frames reuse it.
        simulator.simulate(poses[0].moved_to(poses[0].position_m + [1e-4, 0, 0]))
        per_frame = [simulator.simulate(pose) for pose in poses]
        totals = [sum(v for k, v in f.stage_seconds.items() if "." not in k) for f in per_frame]
        stage = lambda key: float(np.median([f.stage_seconds.get(key, 0.0) for f in per_frame])) * 1e3
        rows.append({"variant": name, "frame ms": float(np.median(totals)) * 1e3,
                     "contact ms": stage("contact"),
                     "scatterers ms": stage("scatterers_deformed") + stage("scatterers"),
                     "imaging ms": stage("imaging"),
                     "scatterers imaged": int(np.median([len(f.amplitudes) for f in per_frame])),
                     "stages": " ".join(s for s in per_frame[-1].stages)})
    return rows, [f"Preset {preset}, {frames} frames of the paper's sec. 3.2 sequence, medians per frame."]
