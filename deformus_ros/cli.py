"""The `deformus` command: check-scene, frame, simulate, demo, bench, node, replay, trajectories, dataset, anatomy.

Exit status: 0 on success; 2 on invalid input (scene, pose, trajectory, recording), with the error on
stderr - for `simulate` and `demo` also when any pose was refused (the others are still simulated and
recorded); 130 when interrupted (Ctrl-C: a summary, and a valid MCAP of what was done).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .paths import default_scene_path
from .pose import PoseError
from .scene import SceneError

EXIT_INVALID_INPUT, EXIT_INTERRUPTED = 2, 130
# 0..3 mm; --frames 5 and 6 add the 4 and 5 mm frames, strained further beyond mechanics.linear_strain_limit
# (flagged; see trajectory.paper_indentation_sequence)
DEMO_FRAMES = 4
CONTACT_SHEET_FRAMES = 6  # a longer demo's sheet shows evenly spaced frames, the last among them


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"got {text!r}, expected a whole number >= 1")
    return value


def _input_errors() -> tuple:
    from .trajectory import TrajectoryError
    errors = [SceneError, PoseError, TrajectoryError]
    try:
        from .recording import RecordingError
        errors.append(RecordingError)
    except ImportError:  # ROS wheels absent: MCAP input is then unavailable anyway
        pass
    return tuple(errors)


def _scene_arguments(parser: argparse.ArgumentParser, positional: bool = False) -> None:
    if positional:
        parser.add_argument("scene", type=Path, help="scene YAML file")
    else:
        parser.add_argument("--scene", type=Path, default=None, help="scene YAML file (default: the vessel phantom)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY.PATH=VALUE",
                        help="override a scene value, e.g. --set acquisition.plane_waves=7 (repeatable)")


def _load(args):
    from .scene import load_scene
    return load_scene(args.scene or default_scene_path(), args.overrides)


def cmd_check_scene(args) -> int:
    import numpy as np

    from .scatterers import expected_count
    scene = _load(args)
    box, probe, acq = scene.box, scene.probe, scene.acquisition
    print(f"scene {scene.name!r} ({scene.source}), content hash {scene.content_hash}, seed {scene.seed}")
    if scene.label_volume is None:
        print(f"phantom {box.size_x_m * 1e3:g} x {box.size_y_m * 1e3:g} x {box.depth_m * 1e3:g} mm of "
              f"{scene.background}")
    else:
        volume = scene.label_volume
        lowest = float(np.nanmin(volume.skin.heights_m))
        print(f"phantom from the label volume {volume.path}: {' x '.join(map(str, volume.labels.shape))} voxels of "
              f"{' x '.join(f'{v * 1e3:g}' for v in volume.spacing_m)} mm, body {box.size_x_m * 1e3:g} x "
              f"{box.size_y_m * 1e3:g} x {box.depth_m * 1e3:.4g} mm, skin from 0 down to {lowest * 1e3:.2f} mm")
        for label, volume_m3 in volume.volume_by_label_m3().items():
            print(f"  {scene.materials[label].name:<16} {volume_m3 * 1e9:.0f} mm^3")
    print("tissues:")
    for m in scene.materials:
        mech = "void (not meshed)" if m.void else f"E {m.youngs_modulus_pa / 1e3:g} kPa, nu {m.poisson_ratio:g}"
        print(f"  {m.name:<16} {mech}, echogenicity {m.echogenicity:g}")
    print("inclusions:")
    for inc in scene.inclusions:
        print(f"  {inc.name:<16} {inc.describe()}, approx. volume {inc.volume_m3(box) * 1e9:.0f} mm^3")
    print(f"probe {probe.name}: {probe.n_elements} elements, pitch {probe.pitch_m * 1e3:g} mm, "
          f"fc {probe.center_frequency_hz / 1e6:g} MHz, bandwidth {probe.fractional_bandwidth * 100:g} %, "
          f"face {probe.face_length_m * 1e3:g} x {probe.face_width_m * 1e3:g} mm, "
          f"fillet {probe.fillet_radius_m * 1e3:g} mm")
    print(f"acquisition: {acq.n_plane_waves} plane waves over {acq.steering_min_rad * 57.29578:g}.."
          f"{acq.steering_max_rad * 57.29578:g} deg, {acq.dynamic_range_db:g} dB, crop x "
          f"{acq.crop_x_m[0] * 1e3:g}..{acq.crop_x_m[1] * 1e3:g} mm, z {acq.crop_z_m[0] * 1e3:g}.."
          f"{acq.crop_z_m[1] * 1e3:g} mm, {len(acq.z_m)} x {len(acq.x_m)} pixels, preset {acq.preset}")
    fov_volume = ((acq.crop_x_m[1] - acq.crop_x_m[0]) * (acq.crop_z_m[1] - acq.crop_z_m[0])
                  * acq.elevation_slab_m)
    print(f"friction: tau0 {scene.friction.tau0_pa / 1e3:g} kPa, alpha {scene.friction.alpha:g}; "
          f"effects: {', '.join(f'{k}={v}' for k, v in scene.effects.items())}")
    print(f"expected scatterers in the field of view: {expected_count(scene, fov_volume):.0f} "
          f"({scene.scatterers.density_per_m3 * 1e-9:g} per mm^3, {acq.elevation_slab_m * 1e3:g} mm slab)")
    print(f"mechanics: {scene.mechanics.model} model, mesh level {scene.mesh.level}, element order "
          f"{scene.mesh.element_order}; demo: "
          + (scene.demo_trajectory or "the paper's sec. 3.2 sequence"))
    return 0


def cmd_frame(args) -> int:
    from .outputs import save_frame_npz, save_png
    from .pipeline import Simulator
    from .pose import parse_pose_mm
    scene = _load_with_cli_options(args)
    pose = parse_pose_mm(args.pose)
    simulator = Simulator(scene, args.preset)
    warm = simulator.prepare(deformation=False)
    frame = simulator.simulate(pose)
    save_frame_npz(args.out, frame, scene)
    if args.png:
        save_png(args.png, frame)
    print(f"wrote {args.out}: {frame.bmode.shape[0]} x {frame.bmode.shape[1]} pixels, "
          f"{len(frame.amplitudes)} scatterers, indentation {frame.indentation_m * 1e3:.3f} mm")
    _print_stage_table([frame], warm)
    return 0


def _load_with_cli_options(args):
    overrides = list(args.overrides)
    if getattr(args, "density", None) is not None:
        overrides.append(f"scatterers.density_per_mm3={args.density}")
    if getattr(args, "angles", None) is not None:
        overrides.append(f"acquisition.plane_waves={args.angles}")
    args.overrides = overrides
    return _load(args)


def _print_stage_table(frames, warm: dict[str, float] | None = None) -> None:
    import numpy as np
    names = list(dict.fromkeys(n for f in frames for n in f.stage_seconds))
    if warm:
        print("once per run: " + ", ".join(f"{k} {v:.2f} s" for k, v in warm.items()))
    print(f"{'stage':<28}{'frames':>7}{'median ms':>11}{'max ms':>9}")
    for name in names:
        values = [f.stage_seconds[name] for f in frames if name in f.stage_seconds]
        print(f"{name:<28}{len(values):>7}{np.median(values) * 1e3:>11.1f}{max(values) * 1e3:>9.1f}")


def cmd_simulate(args) -> int:
    from .sequence import simulate_sequence
    from .trajectory import read_trajectory
    scene = _load_with_cli_options(args)
    poses = read_trajectory(args.trajectory)
    result = simulate_sequence(scene, poses, args.out, preset=args.preset, png_dir=args.png_dir,
                               gif=args.gif, progress=sys.stderr.isatty())
    if result.frames:
        _print_stage_table(result.frames, result.warm_up_seconds)
    for reason in result.rejected:
        print(f"  rejected: {reason}", file=sys.stderr)
    print(f"{len(result.frames)} frames written to {args.out}; {result.summary(len(poses))}")
    return _sequence_status(result)


def _sequence_status(result) -> int:
    """130 when interrupted, 2 when a pose was refused (everything else was still written), else 0."""
    return EXIT_INTERRUPTED if result.interrupted else EXIT_INVALID_INPUT if result.rejected else 0


def cmd_demo(args) -> int:
    if args.sweep:
        return _demo_sweep(args)
    from .lumen import hollow_vessels
    from .sequence import simulate_sequence
    from .trajectory import paper_indentation_sequence, read_trajectory, write_yaml
    scene = _load_with_cli_options(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if scene.demo_trajectory is not None:
        poses = read_trajectory(scene.demo_trajectory)
        if args.frames is not None:
            poses = poses[:args.frames]
        what = f"the scene's demo trajectory {scene.demo_trajectory}"
    else:
        poses = paper_indentation_sequence(scene, frames=DEMO_FRAMES if args.frames is None else args.frames)
        what = "the paper's sec. 3.2 sequence"
    write_yaml(out / "trajectory.yaml", poses)
    print(f"demo: {what}, {len(poses)} frames, preset {args.preset or 'fast'}, scene {scene.name} -> {out}/")
    result = simulate_sequence(scene, poses, out / "demo.mcap", preset=args.preset or "fast",
                               png_dir=out / "frames", gif=out / "demo.gif", progress=sys.stderr.isatty())
    for reason in result.rejected:  # the demo's own trajectory: a refused frame is a failure, not a gap
        print(f"deformus demo: frame refused: {reason}", file=sys.stderr)
    written = [out / "demo.mcap", out / "contact_sheet.png", out / "demo.gif"]
    if result.frames:
        _save_contact_sheet(out / "contact_sheet.png", result)
        _print_stage_table(result.frames, result.warm_up_seconds)
        if hollow_vessels(scene):
            written += _demo_lumens(scene, result, out)
    from .mechanics.contact import PENETRATION_TOLERANCE_M
    for i, f in zip(result.indices, result.frames):
        facets = f.facet_penetration_m > PENETRATION_TOLERANCE_M  # the skin between contact nodes cuts the probe
        print(f"frame {i}: indentation {f.indentation_m * 1e3:.2f} mm, contact area {f.contact_area_m2 * 1e6:.0f} "
              f"mm^2, max |u| {f.max_displacement_m * 1e3:.2f} mm, strain {f.strain:.2f}"
              f"{' (beyond mechanics.linear_strain_limit)' if f.beyond_linear_limit else ''}"
              f"{', friction incomplete (drag not trustworthy)' if f.friction_incomplete else ''}"
              f"{f', skin facets {f.facet_penetration_m * 1e3:.2f} mm inside the probe' if facets else ''}"
              f"{f', inverted elements {f.inverted_elements} (det F <= 0)' if f.inverted_elements else ''}, "
              f"stages {', '.join(f.stages)}")
    print(f"{result.summary(len(poses))}; wrote {', '.join(map(str, written))}, {out / 'frames'}/")
    return _sequence_status(result)


def _save_contact_sheet(path: Path, result) -> None:
    """At most CONTACT_SHEET_FRAMES of a sequence's frames side by side, evenly spaced, the last among them."""
    from .outputs import frame_title, save_contact_sheet
    every = max(1, -(-len(result.frames) // CONTACT_SHEET_FRAMES))
    shown = sorted(set(range(len(result.frames) - 1, -1, -every)))
    save_contact_sheet(path, [result.frames[k] for k in shown],
                       [frame_title(result.indices[k], result.frames[k]) for k in shown])


def _demo_lumens(scene, result, out: Path) -> list[Path]:
    """Each hollow vessel's lumen area under the probe, per frame: printed, `lumen_area.csv` and a plot of
    area against contact force (`lumen_area.png`)."""
    from .lumen import lumen_series, save_lumen_plot, write_lumen_csv
    series = lumen_series(scene, result.frames)
    write_lumen_csv(out / "lumen_area.csv", result.indices, result.frames, series)
    save_lumen_plot(out / "lumen_area.png", result.frames, series)
    def shown(section) -> str:  # a ring that crossed itself or left the mesh has no area: say which
        if section.walls_crossed:
            return "walls crossed"
        if section.outside_mesh:
            return "not measured (its ring lies outside the mesh)"
        return f"{100 * section.area_fraction:.0f} %"

    for i, frame in enumerate(result.frames):
        areas = ", ".join(f"{name} {shown(s[i])}" for name, s in series.items())
        print(f"frame {result.indices[i]}: force {frame.contact_force_norm_n:.2f} N, lumen area {areas}")
    return [out / "lumen_area.csv", out / "lumen_area.png"]


def _demo_sweep(args) -> int:
    """`deformus demo --sweep`: the freehand sweep along the vessel, with force and vessel depth plotted."""
    from .sequence import simulate_sequence
    from .sweep import freehand_sweep, save_sweep_plot, sweep_series
    from .trajectory import write_yaml
    import numpy as np
    scene = _load_with_cli_options(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    poses = freehand_sweep(scene)
    write_yaml(out / "trajectory.yaml", poses)
    preset = args.preset or "preview"
    print(f"demo: freehand sweep, {len(poses)} frames over 50 mm, preset {preset}, scene {scene.name} -> {out}/")
    result = simulate_sequence(scene, poses, out / "sweep.mcap", preset=preset, gif=out / "sweep.gif",
                               progress=sys.stderr.isatty())
    _save_contact_sheet(out / "contact_sheet.png", result)
    series = sweep_series(scene, result.frames)
    save_sweep_plot(out / "force_and_depth.png", series["distance_mm"], series["force_n"],
                    series["vessel_depth_mm"])
    _print_stage_table(result.frames, result.warm_up_seconds)
    print(f"{len(result.frames)} frames, {len(result.rejected)} rejected; force {series['force_n'].min():.3f}"
          f"..{series['force_n'].max():.3f} N, vessel top depth {np.nanmin(series['vessel_depth_mm']):.2f}.."
          f"{np.nanmax(series['vessel_depth_mm']):.2f} mm")
    incomplete = [i for i, f in zip(result.indices, result.frames) if f.friction_incomplete]
    if incomplete:
        print(f"  friction incomplete (drag not trustworthy) in {len(incomplete)} frames: "
              f"{', '.join(map(str, incomplete))}")
    for reason in result.rejected:
        print(f"  rejected: {reason}", file=sys.stderr)
    print(f"wrote {out / 'sweep.mcap'}, {out / 'contact_sheet.png'}, {out / 'sweep.gif'}, "
          f"{out / 'force_and_depth.png'}")
    return 2 if result.rejected else 0


def cmd_anatomy(args) -> int:
    from .anatomy import FOREARM_LABELS, forearm_labels, write_label_nifti
    for name, value, low, high in (("--voxel-mm", args.voxel_mm, 0.05, 5), ("--length-mm", args.length_mm, 5, 500)):
        if not low <= value <= high:
            print(f"deformus anatomy: {name}: got {value:g}, expected a value in [{low:g}, {high:g}] mm",
                  file=sys.stderr)
            return EXIT_INVALID_INPUT
    labels = forearm_labels(args.voxel_mm, args.length_mm)
    path = write_label_nifti(args.out, labels, args.voxel_mm)
    print(f"wrote {path}: {' x '.join(str(n) for n in labels.shape)} voxels of {args.voxel_mm:g} mm, labels "
          + ", ".join(f"{v} {name}" for name, v in FOREARM_LABELS.items()))
    return 0


def cmd_bench(args) -> int:
    from .bench import run_bench
    return run_bench(quick=args.quick, out_dir=Path(args.out))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="deformus", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("check-scene", help="validate a scene and print a summary")
    _scene_arguments(p, positional=True)
    p.set_defaults(run=cmd_check_scene)

    p = sub.add_parser("frame", help="simulate one frame at a pose and write it as .npz")
    _scene_arguments(p)
    p.add_argument("--pose", required=True, help="'x y z qw qx qy qz': probe-face centre in mm, unit quaternion")
    p.add_argument("--preset", choices=("reference", "fast", "preview"), default=None)
    p.add_argument("--density", type=float, default=None, help="scatterers per mm^3")
    p.add_argument("--angles", type=int, default=None, help="number of plane waves")
    p.add_argument("--out", type=Path, required=True, help="output .npz")
    p.add_argument("--png", type=Path, default=None, help="also write the B-mode as PNG")
    p.set_defaults(run=cmd_frame)

    p = sub.add_parser("simulate", help="simulate a trajectory (YAML, CSV or MCAP) and record it as MCAP")
    _scene_arguments(p)
    p.add_argument("--trajectory", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True, help="output .mcap")
    p.add_argument("--preset", choices=("reference", "fast", "preview"), default=None)
    p.add_argument("--png-dir", type=Path, default=None)
    p.add_argument("--gif", type=Path, default=None)
    p.set_defaults(run=cmd_simulate)

    from .dataset.engine import add_dataset_parser
    from .trajectory_generator import add_trajectories_parser
    add_trajectories_parser(sub, _scene_arguments)
    add_dataset_parser(sub, _scene_arguments)

    p = sub.add_parser("demo", help="the paper's sec. 3.2 tilted indentation sequence: MCAP, PNGs, GIF")
    _scene_arguments(p)
    p.add_argument("--out", type=Path, default=Path("out/demo"))
    p.add_argument("--preset", choices=("reference", "fast", "preview"), default=None)
    p.add_argument("--frames", type=_positive_int, default=None,
                   help=f"the paper's sequence: this many frames (default {DEMO_FRAMES}); a scene's own demo "
                        "trajectory (demo.trajectory): its first this many (default all)")
    p.add_argument("--sweep", action="store_true",
                   help="instead: the freehand sweep along the vessel (50 mm at 3 mm), force and depth plotted")
    p.set_defaults(run=cmd_demo)

    p = sub.add_parser("anatomy", help="write the sample forearm label volume (NIfTI) that forearm.yaml loads")
    p.add_argument("kind", choices=("forearm",))
    p.add_argument("--out", type=Path, required=True, help="output .nii or .nii.gz")
    p.add_argument("--voxel-mm", type=float, default=0.5)
    p.add_argument("--length-mm", type=float, default=60.0, help="extent along the arm")
    p.set_defaults(run=cmd_anatomy)

    p = sub.add_parser("bench", help="what accuracy costs in time: tables and plots")
    p.add_argument("--quick", action="store_true", help="small sizes (minutes), as run in the test suite")
    p.add_argument("--out", type=Path, default=Path("bench/results"))
    p.set_defaults(run=cmd_bench)

    for name, module, help_text in (("node", "node", "the ROS 2 simulator node"),
                                    ("replay", "replay", "publish a recording's poses to the node"),
                                    ("force-servo", "force_servo", "lower the probe to a target force through "
                                                                   "the node's topics")):
        p = sub.add_parser(name, help=help_text, add_help=False)
        p.set_defaults(ros_entry=module)

    args, rest = parser.parse_known_args(argv)
    if getattr(args, "ros_entry", None):
        import importlib
        return importlib.import_module(f".{args.ros_entry}", __package__).main(rest) or 0
    if rest:
        parser.error(f"unrecognised arguments: {' '.join(rest)}")
    try:
        return args.run(args)
    except _input_errors() as e:
        print(f"deformus {args.command}: {e}", file=sys.stderr)
        return EXIT_INVALID_INPUT
    except KeyboardInterrupt:
        print(f"deformus {args.command}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
