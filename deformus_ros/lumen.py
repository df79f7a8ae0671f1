"""Vessel lumens under the probe: the cross-section a hollow vessel's lumen keeps as the tissue deforms.

A lumen's boundary (the inner face of its wall) is sampled on a ring perpendicular to the vessel's axis,
where the axis passes closest to the probe's face centre (the image plane of a probe held across the
vessel). Each ring point is moved by the frame's displacement and the area it encloses is measured in the
ring's own plane. This is what compression ultrasound reads: a healthy vein's lumen closes under the probe,
an artery's stays open. A deformed ring that crosses itself (walls passed partly through each other) or
turned inside out (wholly through) is reported, never measured as an area.
"""
from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .scene import Scene
from .scene.inclusions import HollowCylinder, axis_basis

RING_POINTS = 96  # 0.2 mm apart round a 6 mm lumen


def hollow_vessels(scene: Scene) -> list[HollowCylinder]:
    return [inc for inc in scene.inclusions if isinstance(inc, HollowCylinder)]


def lumen_ring(vessel: HollowCylinder, near_m, n_points: int = RING_POINTS):
    """(points (n, 3), u, v): the lumen's boundary round the axis point nearest `near_m` (phantom frame), and
    the unit vectors of the ring's plane, point k at angle 2 pi k / n from u towards v."""
    axis, centre = np.asarray(vessel.axis, dtype=float), np.asarray(vessel.center_m, dtype=float)
    half = vessel.length_m / 2
    along = float(np.clip((np.asarray(near_m, dtype=float) - centre) @ axis, -half, half))
    u, v = axis_basis(axis)
    angle = 2 * np.pi * np.arange(n_points) / n_points
    points = (centre + along * axis + vessel.inner_radius_m * (np.cos(angle)[:, None] * u
                                                               + np.sin(angle)[:, None] * v))
    return points, u, v


def _cross(p, q):
    return p[..., 0] * q[..., 1] - p[..., 1] * q[..., 0]


def polygon_crosses_itself(xy: np.ndarray) -> bool:
    """True when two non-adjacent edges of the closed polygon xy (n, 2) intersect."""
    a, b = xy, np.roll(xy, -1, axis=0)
    d = b - a
    n = len(xy)
    for i in range(n):
        # edges cross where each one's ends lie on opposite sides of the other
        side_1 = _cross(d[i], a - a[i]) * _cross(d[i], b - a[i])
        side_2 = _cross(d, a[i] - a) * _cross(d, b[i] - a)
        hits = (side_1 < 0) & (side_2 < 0)
        hits[[i, (i - 1) % n, (i + 1) % n]] = False  # an edge meets its neighbours at their shared corner
        if hits.any():
            return True
    return False


@dataclass(frozen=True)
class LumenSection:
    area_m2: float  # NaN where the walls crossed or the boundary lay outside the mesh
    reference_area_m2: float  # the undeformed ring's (the polygon of a circle of the inner radius)
    walls_crossed: bool  # the boundary crosses itself or turned inside out
    outside_mesh: bool = False  # part of the boundary lies where the field is not known: not measured

    @property
    def area_fraction(self) -> float:
        return self.area_m2 / self.reference_area_m2


def _signed_area(xy: np.ndarray) -> float:
    x, y = xy[:, 0], xy[:, 1]
    return 0.5 * float(x @ np.roll(y, -1) - y @ np.roll(x, -1))


def lumen_section(vessel: HollowCylinder, near_m, displacement_at) -> LumenSection:
    """The lumen's cross-section round the axis point nearest `near_m`, moved by `displacement_at`
    (reference points -> displacement, phantom frame; None: undeformed)."""
    ring, u, v = lumen_ring(vessel, near_m)
    plane = np.stack([u, v], axis=1)
    reference = _signed_area(ring @ plane)  # > 0: the ring runs from u towards v
    moved = ring if displacement_at is None else ring + displacement_at(ring)
    xy = moved @ plane
    if not np.all(np.isfinite(xy)):
        return LumenSection(float("nan"), reference, False, outside_mesh=True)
    area = _signed_area(xy)
    crossed = area <= 0 or polygon_crosses_itself(xy)
    return LumenSection(float("nan") if crossed else area, reference, crossed)


def lumen_series(scene: Scene, frames: list) -> dict[str, list[LumenSection]]:
    """Each hollow vessel's lumen section in each frame, under the frame's probe face centre."""
    return {vessel.name: [lumen_section(vessel, frame.pose.position_m, frame.displacement_at) for frame in frames]
            for vessel in hollow_vessels(scene)}


def write_lumen_csv(path: str | Path, indices: list[int], frames: list, series: dict[str, list[LumenSection]]):
    with open(path, "w", newline="") as f:
        out = csv.writer(f)
        out.writerow(["frame", "indentation_mm", "force_n"]
                     + [f"{name}_{column}" for name in series
                        for column in ("area_mm2", "area_fraction", "crossed", "outside_mesh")])
        for k, (index, frame) in enumerate(zip(indices, frames)):
            row = [index, f"{frame.indentation_m * 1e3:.4f}", f"{frame.contact_force_norm_n:.5f}"]
            for sections in series.values():
                s = sections[k]
                row += [f"{s.area_m2 * 1e6:.4f}", f"{s.area_fraction:.5f}", int(s.walls_crossed), int(s.outside_mesh)]
            out.writerow(row)


def save_lumen_plot(path: str | Path, frames: list, series: dict[str, list[LumenSection]]) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    force = [f.contact_force_norm_n for f in frames]
    figure, axes = plt.subplots(figsize=(6, 4))
    for name, sections in series.items():
        axes.plot(force, [100 * s.area_fraction for s in sections], "o-", ms=4, label=name)
    axes.set_xlabel("contact force (N)")
    axes.set_ylabel("lumen area (% of undeformed)")
    axes.set_ylim(0, 105)
    axes.grid(alpha=0.3)
    axes.legend()
    axes.set_title("lumen area under the probe against contact force")
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)
