"""Bench section: a segmented body (label volume) -- loading, first-contact preparation, frames against the box.

Full: a 100 x 80 x 60 mm forearm-like volume at 0.5 mm voxels (3.8 M voxels); quick: the shipped forearm
(54 x 60 x 44 mm) at the coarse mesh level, frames in the preview preset. Preparation is timed cold (empty
mesh/FEM/tile caches) and cached (a fresh simulator reading the disk caches), each in the bench's process:
label loading (NIfTI read, reorientation, mapping, skin extraction), the FEM precompute (mesh, assembly,
factorisation) and the first contact frame's tile.
"""
from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import numpy as np

from ..anatomy import ForearmShape, forearm_labels, write_label_nifti
from ..paths import default_scene_path
from ..pose import Pose, tilted_pose_mm
from ..scene import load_scene

LARGE_SHAPE = ForearmShape(half_width_mm=55.0, volume_half_width_mm=50.0, dome_height_mm=25.0,
                           block_height_mm=30.0)
PRESS_DEPTHS_MM = (1.0, 2.0, 3.0)


def _forearm_scene(directory: Path, quick: bool, overrides: list[str]):
    scene_file = default_scene_path().parent / "forearm.yaml"
    if quick:
        return load_scene(scene_file, overrides)
    volume = directory / "forearm-100x80x60.nii.gz"
    write_label_nifti(volume, forearm_labels(0.5, 80.0, 5.0, LARGE_SHAPE), 0.5)
    return load_scene(scene_file, [f"phantom.label_volume.file={volume}", *overrides])


def _press_poses(scene):
    top = float(scene.skin.height_at(np.zeros((1, 2)))[0])
    down = tilted_pose_mm((0, 0, 0), 0)
    return [Pose(np.array([0.0, 0.0, top - d * 1e-3]), down.rotation) for d in PRESS_DEPTHS_MM]


def _frames(scene, preset: str) -> dict:
    """Median seconds per stage (and per frame) over the presses, once their tiles are built (a first pass:
    on a curved skin a deeper press can reach a wider tile)."""
    from ..pipeline import Simulator
    simulator = Simulator(scene, preset)
    simulator.prepare()
    poses = _press_poses(scene)
    for pose in poses:
        simulator.simulate(pose)
    seconds = {}
    for pose in poses[1:] + poses[:1]:
        frame = simulator.simulate(pose)
        for stage, value in frame.stage_seconds.items():
            if "." not in stage:
                seconds.setdefault(stage, []).append(value)
        seconds.setdefault("whole frame", []).append(frame.total_seconds)
    return {stage: float(np.median(values)) for stage, values in seconds.items()}


def _preparation(load, run: str) -> dict:
    """Seconds to load the scene, build the FEM precompute and prepare the first contact's tile."""
    from ..mechanics import assembly
    from ..pipeline import Simulator
    assembly._MEMORY.clear()
    start = time.perf_counter()
    scene = load()
    loaded = time.perf_counter() - start
    simulator = Simulator(scene, "preview")
    start = time.perf_counter()
    quality = simulator.mechanics().mesh.quality
    precompute = time.perf_counter() - start
    first_tile = simulator.simulate(_press_poses(scene)[0]).stage_seconds.get("contact_prepare", 0.0)
    return {f"load s ({run})": loaded, f"FEM precompute s ({run})": precompute,
            f"first contact tile s ({run})": first_tile,
            f"load + first-contact preparation s ({run})": loaded + precompute + first_tile,
            "mesh nodes": quality.n_nodes, "mesh gamma min / median": f"{quality.min_gamma:.3f} / "
            f"{quality.median_gamma:.3f}", "mesh skin error mm": quality.skin_error_m * 1e3}


def anatomy(quick: bool):
    from ..mechanics import assembly
    overrides = ["mesh.level=coarse"] if quick else []
    previous_cache = os.environ.get("DEFORMUS_CACHE")
    with tempfile.TemporaryDirectory() as directory:
        os.environ["DEFORMUS_CACHE"] = str(Path(directory) / "cache")
        try:
            def anatomy_scene():
                return _forearm_scene(Path(directory), quick, overrides)

            def box_scene():
                return load_scene(default_scene_path(), overrides)

            volume = anatomy_scene()
            columns = {"label volume": {"size": f"{volume.box.size_x_m * 1e3:.0f} x {volume.box.size_y_m * 1e3:.0f}"
                                                f" x {volume.box.depth_m * 1e3:.0f} mm, "
                                                f"{' x '.join(map(str, volume.label_volume.labels.shape))} voxels"},
                       "box phantom": {"size": "60 x 60 x 60 mm"}}
            for name, load in (("label volume", anatomy_scene), ("box phantom", box_scene)):
                for run in ("cold", "cached"):
                    columns[name].update(_preparation(load, run))
                frames = _frames(load(), "preview" if quick else "fast")
                columns[name].update({f"{stage} ms (median)": seconds * 1e3 for stage, seconds in frames.items()})
        finally:
            assembly._MEMORY.clear()
            if previous_cache is None:
                os.environ.pop("DEFORMUS_CACHE", None)
            else:
                os.environ["DEFORMUS_CACHE"] = previous_cache
    anatomy_column, box_column = columns["label volume"], columns["box phantom"]
    rows = []
    for measure in dict.fromkeys([*anatomy_column, *box_column]):
        a, b = anatomy_column.get(measure, ""), box_column.get(measure, "")
        ratio = a / b if isinstance(a, float) and isinstance(b, float) and b > 0 else ""
        rows.append({"measure": measure, "label volume": a, "box phantom": b, "ratio": ratio})
    return rows, ["Untilted presses of 1, 2, 3 mm at the top of the skin; frames with preset fast (quick: preview). "
                  "Cold: empty mesh/FEM/tile caches; cached: a fresh simulator reading them from disk. Frames are "
                  "timed on a second pass over the presses: on a curved skin a deeper press brings more skin "
                  "within reach and can need a wider tile (once per tile, cached on disk)."]
