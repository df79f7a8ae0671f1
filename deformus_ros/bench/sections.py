"""The bench's sections: each returns (rows, notes) for one axis of the accuracy/time trade-off."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from . import PAPER_TABLE_1, median_seconds
from .anatomy import anatomy
from ..experiments import SPECKLE_REGION_M
from .effects import refusal_note, warm_frames
from ..imaging import simulate_image, warm_up
from ..metrics import envelope_snr, rayleigh_kl_divergence
from ..paths import default_scene_path
from ..pose import tilted_pose_mm
from ..scatterers import fetch_field_of_view
from ..scene import load_scene

# The paper's Table 1 pose, in our frame: probe at the surface, tilted 10 deg about its elevation axis.
TABLE_1_POSE = dict(position_mm=[0, 0, 0], tilt_about_elevation_deg=10)


def _scene(*overrides):
    return load_scene(default_scene_path(), list(overrides))


def _region(image, region=SPECKLE_REGION_M) -> np.ndarray:
    (x0, x1), (z0, z1) = region
    cols = (image.x_m > x0) & (image.x_m < x1)
    rows = (image.z_m > z0) & (image.z_m < z1)
    return image.envelope[np.ix_(rows, cols)]


def _image(scene, scatterers, pose, preset, **effects):
    positions = pose.to_probe(scatterers.positions_m)
    return simulate_image(positions, scatterers.amplitudes, scene.probe, scene.acquisition, preset, **effects)


def scatterer_map(quick: bool):
    """Fetching the field of view from the hashed cells: count and time, untilted and tilted, with margins."""
    from ..scatterers import fetch_field_of_view
    scene = _scene()
    rows = []
    for name, pose in (("untilted", tilted_pose_mm([0, 0, 0])), ("tilted 30 deg", tilted_pose_mm([0, 0, 0], 30))):
        for margin_mm in (0.0, 3.0):
            seconds, found = median_seconds(lambda: fetch_field_of_view(scene, pose, margin_m=margin_mm * 1e-3),
                                            3 if quick else 15)
            rows.append({"pose": name, "margin mm": margin_mm, "scatterers": len(found), "ms": seconds * 1e3})
    return rows, ["Default scene: 20 /mm^3, 30 x 20 mm image plane, 5 mm elevation slab; tissue labels and "
                  "echogenicity included."]


def end_to_end(quick: bool):
    """Whole frames (back-projection, contact, deformed scatterers, image) per preset, on the paper's
    configuration (1 mm slab, 12.9k scatterers) and on the default scene (5 mm slab)."""
    from ..trajectory import paper_indentation_sequence
    rows, refused = [], []
    presets_ = ("preview", "fast") if quick else ("preview", "fast", "reference")
    for config, overrides in (("paper (1 mm slab)", ["acquisition.elevation_slab_mm=1"]), ("default (5 mm slab)", [])):
        scene = _scene(*overrides)
        poses = [p.to_pose() for p in paper_indentation_sequence(scene, frames=2 if quick else 5)]
        for preset in presets_:
            if preset == "reference" and config.startswith("default"):
                continue  # minutes per frame: the paper configuration row says enough
            frames, preset_refused = warm_frames(scene, preset, poses)
            refused += [f"{config}, {preset}: {reason}" for reason in preset_refused]
            totals = [f.total_seconds for f in frames]
            rows.append({"configuration": config, "preset": preset, "frames": len(frames),
                         "refused": len(preset_refused),
                         "s/frame (median)": float(np.median(totals)), "frames/s": 1 / float(np.median(totals)),
                         "scatterers imaged": int(np.median([len(f.amplitudes) for f in frames]))})
    return rows, ["The paper's sec. 3.2 sequence (30 deg tilt, 0..4 mm indentation, friction on): every stage "
                  "included, compilation and FEM precompute excluded; medians over the frames simulated."
                  ] + refusal_note(refused)


def density(quick: bool):
    """Paper Table 1: density -> scatterers, KL to Rayleigh, SNR, seconds per frame for each preset."""
    densities = (5, 20) if quick else (5, 15, 20, 25, 40)
    presets = ("preview", "fast") if quick else ("preview", "fast", "reference")
    angles = 3 if quick else 21
    pose = tilted_pose_mm(**TABLE_1_POSE)
    rows = []
    for d in densities:
        # The paper's counts are density x 645 mm^2: a 1 mm elevation slab over the 30 x 20 mm image.
        scene = _scene(f"scatterers.density_per_mm3={d}", "acquisition.elevation_slab_mm=1",
                       f"acquisition.plane_waves={angles}")
        scatterers = fetch_field_of_view(scene, pose)
        for preset in presets:
            warm_up(scene.probe, scene.acquisition, preset)
            repeats = 1 if preset == "reference" else 3
            seconds, image = median_seconds(lambda: _image(scene, scatterers, pose, preset), repeats)
            region = _region(image)
            paper_kl, paper_s, paper_k = PAPER_TABLE_1[d]
            rows.append({"density /mm^3": d, "scatterers": len(scatterers), "preset": preset,
                         "s/frame": seconds, "KL": rayleigh_kl_divergence(region), "SNR": envelope_snr(region),
                         "paper KL": paper_kl, "paper s/frame": paper_s, "paper scatterers": f"{paper_k}k"})
    notes = [f"{angles} plane waves, pose = paper Table 1 (10 deg tilt), speckle region x "
             f"{SPECKLE_REGION_M[0][0] * 1e3:g}..{SPECKLE_REGION_M[0][1] * 1e3:g} mm, depth "
             f"{SPECKLE_REGION_M[1][0] * 1e3:g}..{SPECKLE_REGION_M[1][1] * 1e3:g} mm; fully developed speckle "
             "has SNR 1.91.",
             "Paper times are MATLAB SIMUS on the paper's machine; ours on this one."]
    return rows, notes


def _point_image(scene, depth_m, preset):
    return simulate_image(np.array([[0.0, 0.0, depth_m]]), np.ones(1), scene.probe, scene.acquisition, preset)


def _width_6db(image, depth_m) -> float:
    row = image.envelope[int(np.argmin(np.abs(image.z_m - depth_m)))]
    above = np.flatnonzero(row >= row.max() / 2)
    return float(image.x_m[above[-1]] - image.x_m[above[0]] + (image.x_m[1] - image.x_m[0]))


def plane_waves(quick: bool):
    """Compounding: seconds against lumen contrast (CNR) and lateral resolution (-6 dB point width)."""
    counts = (1, 3, 7) if quick else (1, 3, 7, 11, 21)
    pose = tilted_pose_mm([0, 0, 0])
    rows = []
    for n in counts:
        scene = _scene(f"acquisition.plane_waves={n}", "effects.deformation=off")
        scatterers = fetch_field_of_view(scene, pose)
        warm_up(scene.probe, scene.acquisition, "fast")
        seconds, image = median_seconds(lambda: _image(scene, scatterers, pose, "fast"), 1 if quick else 3)
        vessel_depth = -scene.inclusions[0].center_m[2]
        lumen = _region(image, ((-1.2e-3, 1.2e-3), (vessel_depth - 1.2e-3, vessel_depth + 1.2e-3)))
        tissue = _region(image, ((-9e-3, -5e-3), (vessel_depth - 2e-3, vessel_depth + 2e-3)))
        cnr = abs(tissue.mean() - lumen.mean()) / np.sqrt(tissue.var() + lumen.var())
        width = _width_6db(_point_image(scene, 10e-3, "fast"), 10e-3)
        rows.append({"plane waves": n, "s/frame": seconds, "lumen CNR": float(cnr),
                     "lateral -6 dB width mm (10 mm deep)": width * 1e3})
    return rows, ["Preset fast, full 5 mm elevation slab, untilted probe over the vessel."]


def mesh_levels(quick: bool):
    from .fem import mesh_level_rows
    return mesh_level_rows(quick)


def mechanics_models(quick: bool):
    from .mechanics_models import mechanics_model_rows
    return mechanics_model_rows(quick)


def effects(quick: bool):
    from .effects import effect_rows
    return effect_rows(quick)


def presets(quick: bool):
    from .imaging import preset_rows
    return preset_rows(quick)


def cost_scaling(quick: bool):
    from .fem import mesh_size_scaling_rows
    from .imaging import scaling_rows
    rows, notes = scaling_rows(quick)
    mesh_rows, mesh_notes = mesh_size_scaling_rows(quick)
    return rows + mesh_rows, notes + mesh_notes


def pymust(quick: bool):
    from .imaging import pymust_rows
    return pymust_rows(quick)


def paper_table_2(quick: bool):
    """Uniformity of the imaged scatterers: deformed with and without expansion against undeformed."""
    from ..experiments import poses_along_vessel, uniformity
    from ..pipeline import Simulator
    rows = []
    for indentation in (1.0, 3.0):
        for d in ((5, 20) if quick else (5, 15, 20, 25, 40)):
            scene = _scene(f"scatterers.density_per_mm3={d}", "acquisition.elevation_slab_mm=1")
            r = uniformity(Simulator(scene, "preview"), poses_along_vessel(indentation, (-6, 6) if quick else
                                                                             (-14, -10, -6, -2, 2, 6, 10, 14)))
            rows.append({"indentation mm": indentation, "density /mm^3": d,
                         "undeformed (SCUS) x1e-4": r.undeformed * 1e4, "deformed x1e-4": r.deformed * 1e4,
                         "without expansion x1e-4": r.deformed_without_expansion * 1e4,
                         "deformed / undeformed": r.deformed / r.undeformed,
                         "without / undeformed": r.deformed_without_expansion / r.undeformed,
                         "void depth mm": r.void_depth_m * 1e3})
    return rows, ["L2-star discrepancy (scipy.stats.qmc, unsquared) of the scatterers beside the vessel "
                  "(x 5..15 mm either side, whole depth, 1 mm slab) scaled to the unit cube; RMS over windows "
                  "and poses along the vessel. Paper (x1e-4, 5..40 /mm^3): SCUS 7.60 5.18 4.43 4.68 2.72, "
                  "w/o expand 253.9 257.1 256.4 193.5 254.2, ours 9.48 9.79 7.93 5.83 6.18."]


def paper_fig_2(quick: bool):
    from ..experiments import indentation_series
    from ..pipeline import Simulator
    series = indentation_series(Simulator(_scene(), "preview"), (1, 3) if quick else (0.5, 1, 2, 3, 4, 5))
    rows = [{"model": name, "indentation mm": s.indentation_m * 1e3, "vessel centre depth mm": s.centre_depth_m * 1e3,
             "width / height": s.flattening} for name, sections_ in series.items() for s in sections_]
    return rows, ["Untilted probe over the vessel; the vessel wall's mid-line ring, displaced by the FEM field "
                  "(deformed) or not (rigid), located in the image of the pose (or of the reference pose)."]


def paper_fig_3(quick: bool):
    from ..experiments import elevational_correlation, half_correlation_offset_mm
    from ..pipeline import Simulator
    preset = "preview" if quick else "fast"
    scene = _scene()
    simulator, reseeded = Simulator(scene, preset), Simulator(_scene(f"seed={scene.seed + 1}"), preset)
    result = elevational_correlation(simulator, tilted_pose_mm([0, 0, -3]), reseeded=reseeded)
    rows = [{"elevational offset mm": o, "correlation": c} for o, c in zip(result["offset mm"], result["correlation"])]
    rows.append({"elevational offset mm": "re-seeded", "correlation": result["re-seeded control"]})
    half = half_correlation_offset_mm(result["offset mm"], result["correlation"])
    return rows, [f"Preset {preset}, 3 mm indentation; speckle beside the vessel with the depth profile divided "
                  f"out. Correlation falls to 0.5 at {half:.2f} mm (paper: speckle consistent within ~0.2 mm)."]


def paper_fig_4(quick: bool):
    from ..experiments import friction_shift, sliding_drag
    from ..pipeline import Simulator
    simulator = Simulator(_scene(), "preview")
    frictionless = Simulator(_scene("effects.friction=off"), "preview")
    rows = []
    for tilt in ((20,) if quick else (10, 20, 30)):
        shift = friction_shift(simulator, frictionless, tilt_deg=tilt)
        rows.append({"motion": f"press along the normal, tilt {tilt} deg",
                     "vessel shift with friction mm": shift["with friction"] * 1e3,
                     "frictionless mm": shift["frictionless"] * 1e3,
                     "probe tangential motion mm": shift["probe tangential motion x"] * 1e3})
    slide = sliding_drag(simulator, frictionless)
    for where in ("far end", "back at start"):
        rows.append({"motion": f"slide 3 mm sideways at 2 mm and back: {where}",
                     "vessel shift with friction mm": slide[f"with friction vessel shift x, {where}"] * 1e3,
                     "frictionless mm": slide[f"frictionless vessel shift x, {where}"] * 1e3,
                     "probe tangential motion mm": slide["probe motion x"] * 1e3 if where == "far end" else 0.0,
                     "lateral force with friction N": slide[f"with friction lateral force, {where}"],
                     "frictionless N": slide[f"frictionless lateral force, {where}"]})
    return rows, ["Oblique indentation of 3 mm along the probe's normal, tilted about its elevation axis, and an "
                  "untilted probe slid sideways in 0.5 mm steps with friction carried from frame to frame; the "
                  "vessel ring's mean lateral (phantom x) displacement. Back at the start, the friction case "
                  "stays dragged the other way (hysteresis); frictionless depends on the pose alone."]


def latency(quick: bool):
    from .latency import run
    keys = ("preset", "scene_overrides", "mode", "pipeline", "pose_rate_hz", "image_rate_hz", "latency_p50_ms",
            "latency_p95_ms", "drop_rate", "poses_received", "poses_dropped")
    results = [run(quick, pipeline=pipeline) for pipeline in (True, False)]
    results.append(run(quick, scene_overrides=("mesh.level=coarse",)))
    return [{k: r[k] for k in keys} for r in results], [
        "The node as its own process (console script), tracker and viewer in the bench process, "
        f"{results[0]['seconds']:g} s of a 30 Hz pose stream sweeping +-8 mm with 0-3 mm indentation; "
        "pipeline = the next pose's mechanics and scatterer motion overlap this pose's imaging. The coarse mesh "
        "trades accuracy for speed (section 'FEM mesh level' has its errors)."]


def sweep(quick: bool):
    from .sweep import sweep_rows
    return sweep_rows(quick)


def dataset_throughput(quick: bool):
    from .dataset import run
    return run(quick)


SECTIONS = [("Scatterer map", scatterer_map), ("End-to-end frames", end_to_end),
            ("Scatterer density (paper Table 1)", density), ("Imaging presets", presets),
            ("Cost scaling", cost_scaling), ("pymust side by side", pymust),
            ("Plane waves", plane_waves), ("FEM mesh level", mesh_levels),
            ("Mechanics models", mechanics_models), ("Effects", effects),
            ("Paper Table 2: uniformity", paper_table_2), ("Paper Fig. 2: vessel under indentation", paper_fig_2),
            ("Paper Fig. 3: elevational coherence", paper_fig_3), ("Paper Fig. 4: friction", paper_fig_4),
            ("Sweep: contact anywhere", sweep), ("Node latency", latency), ("Dataset on Ray", dataset_throughput),
            ("Anatomy: label volume against the box", anatomy)]


def plot_tradeoffs(results: dict, path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    s = results["sections"]
    fig, axes = plt.subplots(1, 4, figsize=(16, 3.6), dpi=110)
    dens = s["Scatterer density (paper Table 1)"]["rows"]
    for preset in dict.fromkeys(r["preset"] for r in dens):
        pts = [(r["s/frame"], r["KL"]) for r in dens if r["preset"] == preset]
        axes[0].plot(*zip(*pts), "o-", label=preset)
    axes[0].set(title="density: KL to Rayleigh (lower = better)", ylabel="KL")
    pre = s["Imaging presets"]["rows"]
    axes[1].plot([r["s/frame"] for r in pre], [r["envelope corr. to reference"] for r in pre], "o")
    for r in pre:
        axes[1].annotate(r["preset"], (r["s/frame"], r["envelope corr. to reference"]))
    axes[1].set(title="presets: correlation to reference", ylabel="correlation")
    pw = s["Plane waves"]["rows"]
    axes[2].plot([r["s/frame"] for r in pw], [r["lumen CNR"] for r in pw], "o-")
    axes[2].set(title="plane waves: lumen CNR", ylabel="CNR")
    mesh = s["FEM mesh level"]["rows"]
    if mesh and "frame ms" in mesh[0]:
        axes[3].plot([r["frame ms"] / 1e3 for r in mesh], [100 * abs(r["force err."]) for r in mesh], "o")
        for r in mesh:
            axes[3].annotate(r["mesh"], (r["frame ms"] / 1e3, 100 * abs(r["force err."])))
    axes[3].set(title="mesh: force error against the reference (%)", ylabel="%")
    for ax in axes:
        ax.set_xscale("log")
        ax.set_xlabel("seconds per frame")
        ax.grid(alpha=0.3)
    axes[0].legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    if "Cost scaling" in s:
        from .imaging import plot_scaling
        plot_scaling(s["Cost scaling"]["rows"], Path(path).with_name("cost_scaling.png"))
