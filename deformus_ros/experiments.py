"""The paper's validations as functions returning numbers: tests assert on them, the bench prints them.

- Table 2: uniformity (L2-star discrepancy) of the imaged scatterers: deformed with and without field-of-view
  expansion against the undeformed (SCUS-style) map.
- Fig. 2: the vessel's centre depth and flattening in the image against indentation.
- Fig. 3: envelope correlation against elevational offset, with a re-seeded map as the control.
- Fig. 4: the vessel's lateral shift under an oblique indentation, and under a sideways slide, with and
  without friction.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .deformation import deformed_field_of_view
from .metrics import image_correlation, unit_cube_discrepancy
from .pipeline import Simulator
from .pose import Pose, tilted_pose_mm
from .scatterers import fetch_field_of_view, field_of_view_box

# Speckle beside the vessel and below the surface layer, probe frame (x, z) in metres.
SPECKLE_REGION_M = ((-14e-3, -5e-3), (4e-3, 19e-3))
# Uniformity is measured where the map should be homogeneous: either side of the vessel, whole depth.
UNIFORMITY_WINDOWS_LATERAL_M = ((-15e-3, -5e-3), (5e-3, 15e-3))


def _window_points(scene, pose: Pose, positions_m, lateral_m):
    lower, upper = field_of_view_box(scene)
    lower, upper = lower.copy(), upper.copy()
    lower[0], upper[0] = lateral_m
    probe = pose.to_probe(positions_m)
    return probe[np.all((probe >= lower) & (probe <= upper), axis=1)], lower, upper


@dataclass(frozen=True)
class UniformityRow:
    density_per_mm3: float
    undeformed: float  # SCUS-style: the map fetched at the pose, nothing moved
    deformed: float  # ours: deformed, with field-of-view expansion
    deformed_without_expansion: float
    void_depth_m: float  # depth below the probe face down to which the ablation left no scatterer


def uniformity(simulator: Simulator, poses: list[Pose]) -> UniformityRow:
    """Table 2 at one density: discrepancy of the scatterers in the homogeneous parts of the view, as the
    root mean square over windows and poses. One window's squared discrepancy scatters about as widely as
    its mean, so a comparison needs many independent stretches of the map (poses along the vessel)."""
    scene = simulator.scene
    squares: dict[str, list[float]] = {"undeformed": [], "deformed": [], "ablated": []}
    void_depths = []
    for pose in poses:
        simulator.forget_contact()  # each pose its own press, not a slide from the previous one
        deformation = simulator.deform(pose)
        if deformation.displacement_at is None:
            raise ValueError("uniformity needs poses in contact with the tissue")

        def deformed(expand: bool):
            return deformed_field_of_view(
                scene, pose, deformation.displacement_at, deformation.inflow_m,
                expand=expand).scatterers.positions_m

        for name, positions in (("undeformed", fetch_field_of_view(scene, pose).positions_m),
                                ("deformed", deformed(True)), ("ablated", deformed(False))):
            for lateral in UNIFORMITY_WINDOWS_LATERAL_M:
                points, lower, upper = _window_points(scene, pose, positions, lateral)
                squares[name].append(unit_cube_discrepancy(points, lower, upper) ** 2)
                if name == "ablated":
                    void_depths.append(float(points[:, 2].min() - lower[2]) if len(points)
                                       else float(upper[2] - lower[2]))
    rms = {k: float(np.sqrt(np.mean(v))) for k, v in squares.items()}
    return UniformityRow(scene.scatterers.density_per_m3 * 1e-9, rms["undeformed"], rms["deformed"],
                         rms["ablated"], float(np.mean(void_depths)))


def poses_along_vessel(depth_mm: float, offsets_mm=(-14, -10, -6, -2, 2, 6, 10, 14)) -> list[Pose]:
    """Untilted probes indented `depth_mm`, centred over the vessel at several positions along it (y)."""
    return [tilted_pose_mm([0, y, -depth_mm]) for y in offsets_mm]


@dataclass(frozen=True)
class VesselSection:
    indentation_m: float
    centre_depth_m: float  # depth of the vessel's centre below the probe face (image row)
    width_m: float  # lateral extent of the wall's mid-line ring
    height_m: float  # axial extent

    @property
    def flattening(self) -> float:
        return self.width_m / self.height_m


def vessel_ring(scene, points: int = 120) -> np.ndarray:
    """Points on the mid-line of the vessel wall in the plane y = 0 (reference configuration)."""
    vessel = next(inc for inc in scene.inclusions if inc.kind == "hollow_cylinder")
    radius = (vessel.inner_radius_m + vessel.outer_radius_m) / 2
    angle = np.linspace(0, 2 * np.pi, points, endpoint=False)
    axis = np.asarray(vessel.axis)
    across = np.cross(axis, [0.0, 0.0, 1.0]) if abs(axis[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    across /= np.linalg.norm(across)
    up = np.cross(across, axis)
    return np.asarray(vessel.center_m) + radius * (np.outer(np.cos(angle), across) + np.outer(np.sin(angle), up))


def vessel_section(simulator: Simulator, pose: Pose, *, deform: bool = True, image_pose: Pose | None = None
                   ) -> VesselSection:
    """Where the vessel appears in the image at `image_pose` (default: `pose`), after the tissue deforms
    under the probe at `pose` (or stays rigid with `deform=False`)."""
    ring = vessel_ring(simulator.scene)
    deformation = simulator.deform(pose)
    moved = ring + deformation.displacement_at(ring) if deform and deformation.displacement_at else ring
    probe = (image_pose or pose).to_probe(moved)
    return VesselSection(deformation.projection.indentation_m, float(probe[:, 2].mean()),
                         float(np.ptp(probe[:, 0])), float(np.ptp(probe[:, 2])))


def indentation_series(simulator: Simulator, depths_mm=(0.5, 1, 2, 3, 4)) -> dict[str, list[VesselSection]]:
    """Fig. 2 over an untilted probe centred above the vessel: ours, SCUS-style rigid at the pose, and
    back-projection only (rigid, imaged at the reference pose)."""
    centre = np.asarray(simulator.scene.inclusions[0].center_m)
    series = {"deformed": [], "rigid at pose (SCUS)": [], "back-projection only": []}
    for depth in depths_mm:
        pose = tilted_pose_mm([centre[0] * 1e3, centre[1] * 1e3, -depth])
        series["deformed"].append(vessel_section(simulator, pose))
        series["rigid at pose (SCUS)"].append(vessel_section(simulator, pose, deform=False))
        reference = simulator.deform(pose).projection.reference_pose
        series["back-projection only"].append(vessel_section(simulator, pose, deform=False, image_pose=reference))
    return series


def friction_shift(simulator: Simulator, frictionless: Simulator, tilt_deg: float = 20.0,
                   indentation_mm: float = 3.0) -> dict[str, float]:
    """Fig. 4: the vessel's lateral (phantom x) shift under an oblique indentation along the probe's
    normal, with the scene's friction and without. Both simulators must share one scene geometry."""
    centre = np.asarray(simulator.scene.inclusions[0].center_m)
    touching = tilted_pose_mm([centre[0] * 1e3, 0, 5], tilt_about_elevation_deg=tilt_deg)
    from .backprojection import back_project
    reference = back_project(simulator.scene.probe, simulator.scene.skin, touching).reference_pose
    pose = reference.moved_to(reference.position_m + reference.beam_direction * indentation_mm * 1e-3)
    ring = vessel_ring(simulator.scene)
    shifts = {}
    for name, sim in (("with friction", simulator), ("frictionless", frictionless)):
        sim.forget_contact()  # one press from first contact
        u = sim.deform(pose).displacement_at(ring)
        shifts[name] = float(np.mean(u[:, 0]))
    shifts["probe tangential motion x"] = float(pose.position_m[0] - reference.position_m[0])
    return shifts


def sliding_drag(simulator: Simulator, frictionless: Simulator, indentation_mm: float = 2.0,
                 slide_mm: float = 3.0, step_mm: float = 0.5) -> dict[str, float]:
    """Fig. 4, sliding: the untilted probe pressed `indentation_mm` over the vessel, slid laterally (phantom x)
    by `slide_mm` in steps and back. The vessel ring's mean lateral shift and the lateral force at the far
    end and back at the start, with the scene's friction (carried from frame to frame) and without."""
    centre = np.asarray(simulator.scene.inclusions[0].center_m) * 1e3
    forward = np.arange(0.0, slide_mm + 1e-9, step_mm)
    path = np.concatenate([forward, forward[-2::-1]])
    ring = vessel_ring(simulator.scene)
    result = {"probe motion x": slide_mm * 1e-3}
    for name, sim in (("with friction", simulator), ("frictionless", frictionless)):
        sim.forget_contact()
        for i, x_mm in enumerate(path):
            deformation = sim.deform(tilted_pose_mm([centre[0] + x_mm, centre[1], -indentation_mm]))
            if i in (len(forward) - 1, len(path) - 1):
                where = "far end" if i == len(forward) - 1 else "back at start"
                result[f"{name} vessel shift x, {where}"] = float(np.mean(deformation.displacement_at(ring)[:, 0]))
                result[f"{name} lateral force, {where}"] = float(deformation.contact.contact_force_n[0])
    return result


def elevational_correlation(simulator: Simulator, pose: Pose, offsets_mm=(0, 0.1, 0.2, 0.3, 0.5, 1.0, 2.0),
                            reseeded: Simulator | None = None) -> dict[str, list[float]]:
    """Fig. 3: correlation of each envelope image with the one at offset 0, moving the probe along its
    elevation axis; `reseeded` (same scene, another seed) gives the control at offset 0."""
    speckle = []
    for offset in offsets_mm:
        moved = pose.moved_to(pose.position_m + pose.rotation[:, 1] * offset * 1e-3)
        simulator.forget_contact()  # each offset its own press: the speckle moves with the probe alone
        speckle.append(speckle_pattern(simulator.simulate(moved)))
    result = {"offset mm": list(offsets_mm), "correlation": [image_correlation(speckle[0], e) for e in speckle]}
    if reseeded is not None:
        result["re-seeded control"] = image_correlation(speckle[0], speckle_pattern(reseeded.simulate(pose)))
    return result


def speckle_pattern(frame, region_m=SPECKLE_REGION_M) -> np.ndarray:
    """The envelope in a homogeneous region beside the vessel, each row divided by its mean: what is left
    is speckle, without the depth profile (focusing, attenuation) that every image shares."""
    (x0, x1), (z0, z1) = region_m
    rows = (frame.z_m > z0) & (frame.z_m < z1)
    cols = (frame.x_m > x0) & (frame.x_m < x1)
    region = frame.envelope[np.ix_(rows, cols)].astype(float)
    return region / region.mean(axis=1, keepdims=True)


def half_correlation_offset_mm(offsets_mm, correlations) -> float:
    """First offset at which the correlation falls to 0.5 (linear interpolation between samples)."""
    for (o0, c0), (o1, c1) in zip(zip(offsets_mm, correlations), zip(offsets_mm[1:], correlations[1:])):
        if c0 >= 0.5 > c1:
            return float(o0 + (c0 - 0.5) / (c0 - c1) * (o1 - o0))
    return float("nan")
