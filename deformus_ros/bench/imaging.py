"""Stage D benchmark: what each imaging preset costs and how close it stays to the reference.

    .venv/bin/python -m deformus_ros.bench.imaging [--quick]   (also a section of `deformus bench`)

Paper configuration: L11-5v, 21 plane waves over +-10 deg, 40 dB, the 30 x 20 mm crop at 0.1 mm, 12.9k
scatterers uniform over the crop and a 1 mm elevation slab (the paper's count is 20 / mm^3 over ~1 mm),
N(0, 1) amplitudes. Per preset:
median time per frame (JIT compile and per-run tables excluded, reported apart as warm-up), envelope
correlation to `reference`, mean envelope against `reference`'s (raw, in each preset's own units) and
against its calibrated 0 dB, and the speckle metrics (KL to the fitted Rayleigh law, envelope SNR) over
x in +-12 mm, z in 9..11 mm (a band: the envelope's mean varies with depth). Then pymust side by
side on a reduced configuration (SIMUS + rf2iq + DASMTX per transmit, compounded) against our `reference`
on the same scatterers, with the envelope correlation.
Set OPENBLAS_NUM_THREADS=1 (done here unless already set): pymust's timings depend on it.
"""
from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from deformus_ros import imaging  # noqa: E402
from deformus_ros.imaging.pymust_chain import pymust_image  # noqa: E402
from deformus_ros.metrics import envelope_snr, image_correlation, rayleigh_kl_divergence  # noqa: E402
from deformus_ros.paths import default_scene_path  # noqa: E402
from deformus_ros.scene import load_scene  # noqa: E402

SCENE = default_scene_path()
PAPER_SCATTERERS = 12900
MM = 1e-3
PAPER_SLAB_M = 1e-3


def scatterers(acquisition, n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    half_slab = PAPER_SLAB_M / 2
    pos = np.stack([rng.uniform(*acquisition.crop_x_m, n), rng.uniform(-half_slab, half_slab, n),
                    rng.uniform(*acquisition.crop_z_m, n)], axis=1)
    return pos, rng.standard_normal(n)


def _speckle_region(acquisition, envelope):
    rows = (acquisition.z_m >= 9 * MM) & (acquisition.z_m <= 11 * MM)
    cols = np.abs(acquisition.x_m) <= 12 * MM
    return envelope[np.ix_(rows, cols)]


def _timed(fn, repeats: int):
    times, result = [], None
    for _ in range(repeats):
        t = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times), times, result


def presets_on_paper_configuration(quick: bool) -> dict:
    scene = load_scene(SCENE)
    probe, acq = scene.probe, scene.acquisition
    pos, rc = scatterers(acq, PAPER_SCATTERERS)
    repeats = {"reference": 1 if quick else 3, "fast": 3 if quick else 7, "preview": 5 if quick else 15}
    rows, reference_env = {}, None
    for preset in ("reference", "fast", "preview"):
        warm = imaging.warm_up(probe, acq, preset)
        median, times, image = _timed(lambda: imaging.simulate_image(pos, rc, probe, acq, preset), repeats[preset])
        if preset == "reference":
            reference_env = image.envelope
        region = _speckle_region(acq, image.envelope)
        if preset == "reference":
            reference_mean = float(np.mean(image.envelope))
        rows[preset] = {"seconds_per_frame": median, "runs": times, "warm_up_seconds": warm,
                        "stage_seconds": image.stage_seconds,
                        # mean envelope against reference's: raw (each preset's own units) and calibrated
                        "raw_level_db": 20 * np.log10(np.mean(image.envelope) / reference_mean),
                        "calibrated_level_db": 20 * np.log10(np.mean(image.envelope) / image.reference_level),
                        "correlation_to_reference": image_correlation(image.envelope, reference_env),
                        "rayleigh_kl": rayleigh_kl_divergence(region), "envelope_snr": envelope_snr(region)}
    return {"scatterers": PAPER_SCATTERERS, "plane_waves": acq.n_plane_waves, "presets": rows}


def pymust_side_by_side(quick: bool) -> dict:
    scene = load_scene(SCENE)
    probe = scene.probe
    n_scat, n_angles = (500, 2) if quick else (2000, 3)
    acq = dataclasses.replace(scene.acquisition, n_plane_waves=n_angles)
    pos, rc = scatterers(acq, n_scat, seed=1)
    theirs = pymust_image(pos, rc, acq)
    imaging.warm_up(probe, acq, "reference")
    ours_s, _, image = _timed(lambda: imaging.simulate_image(pos, rc, probe, acq, "reference"), 1 if quick else 3)
    fast_s, _, fast = _timed(lambda: imaging.simulate_image(pos, rc, probe, acq, "fast"), 3)
    simus_s, das_s = theirs.simus_seconds, theirs.beamform_seconds
    return {"scatterers": n_scat, "plane_waves": n_angles, "pymust_simus_seconds": simus_s,
            "pymust_beamform_seconds": das_s, "reference_seconds": ours_s,
            "reference_rf_seconds": image.stage_seconds["rf"], "fast_seconds": fast_s,
            "ratio_pymust_to_reference": (simus_s + das_s) / ours_s,
            "ratio_simus_to_reference_rf": simus_s / image.stage_seconds["rf"],
            "ratio_pymust_to_fast": (simus_s + das_s) / fast_s,
            "envelope_correlation_reference_pymust": image_correlation(image.envelope, theirs.envelope),
            "envelope_correlation_fast_pymust": image_correlation(fast.envelope, theirs.envelope)}


def run(quick: bool = False) -> dict:
    """Both parts of the benchmark; the dict `deformus bench` reports (seconds, correlations, metrics)."""
    return {"openblas_threads": os.environ.get("OPENBLAS_NUM_THREADS"), "cpu_count": os.cpu_count(),
            "paper": presets_on_paper_configuration(quick), "pymust": pymust_side_by_side(quick)}


def print_report(result: dict) -> None:
    paper = result["paper"]
    print(f"Paper configuration: {paper['scatterers']} scatterers, {paper['plane_waves']} plane waves, "
          f"OPENBLAS_NUM_THREADS={result['openblas_threads']}, {result['cpu_count']} CPUs")
    print(f"{'preset':<10} {'s/frame':>9} {'warm-up s':>10} {'corr ref':>9} {'dB raw':>7} {'dB cal':>7} {'KL':>7} "
          f"{'SNR':>6}   runs (s)")
    for name, row in paper["presets"].items():
        runs = " ".join(f"{t:.3f}" for t in row["runs"])
        print(f"{name:<10} {row['seconds_per_frame']:>9.3f} {row['warm_up_seconds']:>10.2f} "
              f"{row['correlation_to_reference']:>9.4f} {row['raw_level_db']:>7.2f} {row['calibrated_level_db']:>7.2f} "
              f"{row['rayleigh_kl']:>7.4f} "
              f"{row['envelope_snr']:>6.3f}   {runs}")
    pm = result["pymust"]
    print(f"\npymust side by side: {pm['scatterers']} scatterers, {pm['plane_waves']} plane waves")
    print(f"  pymust simus {pm['pymust_simus_seconds']:.2f} s + rf2iq/dasmtx {pm['pymust_beamform_seconds']:.2f} s"
          f" | ours reference {pm['reference_seconds']:.3f} s (RF {pm['reference_rf_seconds']:.3f} s),"
          f" fast {pm['fast_seconds']:.3f} s")
    print(f"  speed-up: reference x{pm['ratio_pymust_to_reference']:.0f} (simus vs our RF "
          f"x{pm['ratio_simus_to_reference_rf']:.0f}), fast x{pm['ratio_pymust_to_fast']:.0f}")
    print(f"  envelope correlation to pymust: reference {pm['envelope_correlation_reference_pymust']:.4f}, "
          f"fast {pm['envelope_correlation_fast_pymust']:.4f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats and a smaller pymust comparison")
    print_report(run(parser.parse_args().quick))


if __name__ == "__main__":
    main()


def preset_rows(quick: bool):
    """`deformus bench` section: presets on the paper configuration."""
    paper = presets_on_paper_configuration(quick)
    rows = [{"preset": name, "scatterers": paper["scatterers"], "plane waves": paper["plane_waves"],
             "s/frame": row["seconds_per_frame"], "warm-up s": row["warm_up_seconds"],
             "envelope corr. to reference": row["correlation_to_reference"],
             "mean level re reference dB (raw)": row["raw_level_db"],
             "mean level dB re 0 dB calibration": row["calibrated_level_db"], "KL": row["rayleigh_kl"],
             "SNR": row["envelope_snr"]} for name, row in paper["presets"].items()]
    return rows, ["The paper's configuration: L11-5v, 21 plane waves over +-10 deg, 40 dB, 12.9k scatterers over "
                  "the 30 x 20 mm crop and a 1 mm slab; speckle band x +-12 mm, depth 9..11 mm."]


def pymust_rows(quick: bool):
    """`deformus bench` section: pymust's SIMUS + DAS against ours on the same scatterers."""
    pm = pymust_side_by_side(quick)
    rows = [{"implementation": "pymust simus + rf2iq + dasmtx",
             "s/frame": pm["pymust_simus_seconds"] + pm["pymust_beamform_seconds"],
             "speed-up": 1.0, "envelope corr. to pymust": 1.0},
            {"implementation": "ours, reference", "s/frame": pm["reference_seconds"],
             "speed-up": pm["ratio_pymust_to_reference"],
             "envelope corr. to pymust": pm["envelope_correlation_reference_pymust"]},
            {"implementation": "ours, fast", "s/frame": pm["fast_seconds"], "speed-up": pm["ratio_pymust_to_fast"],
             "envelope corr. to pymust": pm["envelope_correlation_fast_pymust"]}]
    return rows, [f"{pm['scatterers']} scatterers, {pm['plane_waves']} plane waves, OPENBLAS_NUM_THREADS="
                  f"{os.environ.get('OPENBLAS_NUM_THREADS')}; run side by side in one process."]


def fitted_exponent(sizes, seconds) -> float:
    """Slope of log(seconds) against log(size), least squares."""
    return float(np.polyfit(np.log(sizes), np.log(seconds), 1)[0])


def scaling_rows(quick: bool):
    """`deformus bench` section: how each preset's cost grows with scatterer count, plane waves and image
    size (pixels), one axis at a time from a base configuration, with the fitted log-log exponent."""
    scene = load_scene(SCENE)
    probe, base = scene.probe, dataclasses.replace(scene.acquisition, n_plane_waves=7)
    base_scatterers = 2000 if quick else 4000
    axes = {"scatterers": (1000, 2000, 4000) if quick else (2000, 4000, 8000, 16000),
            "plane waves": (3, 7) if quick else (3, 7, 11, 21),
            "image width mm": (10, 20) if quick else (10, 15, 20, 30)}
    presets = ("preview", "fast", "reference")
    rows = []
    for preset in presets:
        for axis, values in axes.items():
            sizes, times = [], []
            for value in values:
                acq, n = base, base_scatterers
                if axis == "scatterers":
                    n = value
                elif axis == "plane waves":
                    acq = dataclasses.replace(base, n_plane_waves=value)
                else:
                    acq = dataclasses.replace(base, crop_x_m=(-value * MM / 2, value * MM / 2))
                pos, rc = scatterers(acq, n, seed=2)
                imaging.warm_up(probe, acq, preset)
                repeats = 1 if preset == "reference" or quick else 3
                seconds, _, _ = _timed(lambda: imaging.simulate_image(pos, rc, probe, acq, preset), repeats)
                size = value if axis != "image width mm" else len(acq.x_m) * len(acq.z_m)
                sizes.append(size)
                times.append(seconds)
            rows.append({"preset": preset, "axis": axis if axis != "image width mm" else "pixels",
                         "sizes": " ".join(f"{s:g}" for s in sizes), "s/frame": " ".join(f"{t:.3g}" for t in times),
                         "fitted exponent": fitted_exponent(sizes, times)})
    return rows, [f"Base: {base_scatterers} scatterers (1 mm slab over the crop), 7 plane waves, the 30 x 20 mm crop "
                  "at 0.1 mm (image size: crop width 10..30 mm); one axis varied at a time; medians, JIT and "
                  "per-run tables excluded. Exponent: slope of log time against log size."]


def plot_scaling(rows: list[dict], path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    axes_names = list(dict.fromkeys(r["axis"] for r in rows))
    fig, axes = plt.subplots(1, len(axes_names), figsize=(4.2 * len(axes_names), 3.6), dpi=110)
    for ax, name in zip(np.atleast_1d(axes), axes_names):
        for r in (r for r in rows if r["axis"] == name):
            sizes = [float(v) for v in r["sizes"].split()]
            times = [float(v) for v in r["s/frame"].split()]
            ax.loglog(sizes, times, "o-", label=f"{r['preset']} (exponent {r['fitted exponent']:.2f})")
        ax.set(title=f"cost against {name}", xlabel=name, ylabel="seconds per frame")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
