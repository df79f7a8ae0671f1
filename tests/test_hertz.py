"""Contact against Hertz: a rigid sphere and a rigid cylinder pressed into a large block, frictionless.

Sphere: contact radius a = sqrt(R d) and force F = 4/3 E* sqrt(R) d^(3/2), E* = E / (1 - nu^2).
Cylinder (line contact, plane strain): half-width b = sqrt(4 P R / (pi E*)) for a force P per unit length;
a cylinder of finite length is checked in its middle, where the load per length is uniform.
The block stands in for a half-space as in the Sneddon test (200 contact radii wide, fixed at the bottom).
"""
import copy

import numpy as np
import pytest
import yaml

from deformus_ros.mechanics import assembly as fem
from deformus_ros.mechanics import contact
from deformus_ros.scene import scene_from_dict

pytestmark = pytest.mark.usefixtures("isolated_fem_cache")

YOUNG_PA, POISSON = 20e3, 0.45
REDUCED_MODULUS_PA = YOUNG_PA / (1 - POISSON ** 2)
REFINED_HALF_EXTENT_M = (9e-3, 9e-3)


class RigidRound:
    """A rigid sphere (axis None) or a cylinder of `length_m` along y, radius `radius_m`, its lowest point
    `depth_m` below the surface z = 0 (first contact at the origin)."""

    def __init__(self, radius_m, depth_m, length_m=None):
        self.radius, self.depth, self.length = radius_m, depth_m, length_m
        self.centre = np.array([0.0, 0.0, radius_m - depth_m])
        self.beam = np.array([0.0, 0.0, -1.0])

    def _offset(self, points):
        offset = points - self.centre
        if self.length is not None:
            offset[:, 1] = 0.0  # a cylinder: distance from its axis
        return offset

    def _alongside(self, points):  # under a cylinder's length
        return np.ones(len(points), bool) if self.length is None else np.abs(points[:, 1]) <= self.length / 2

    def rigid_displacement(self, points):
        return np.tile([0.0, 0.0, -self.depth], (len(points), 1))

    def project(self, points):
        offset = self._offset(points)
        across = np.hypot(offset[:, 0], offset[:, 1])
        under = self._alongside(points) & (across < self.radius)
        lower = self.centre[2] - np.sqrt(np.maximum(self.radius ** 2 - across ** 2, 0.0))
        overlap = np.where(under, points[:, 2] - lower, -np.inf)
        surface = offset.copy()
        surface[:, 2] = lower - self.centre[2]
        return overlap, surface / self.radius

    def signed_distance(self, points):
        distance = np.linalg.norm(self._offset(points), axis=1) - self.radius
        if self.length is None:
            return distance
        return np.maximum(distance, np.abs(points[:, 1]) - self.length / 2)  # beyond its ends: clear of it

    def closest(self, points):
        offset = self._offset(points)
        return self.signed_distance(points), offset / np.linalg.norm(offset, axis=1, keepdims=True)


@pytest.fixture(scope="module")
def block(scene_path):
    with open(scene_path) as f:
        raw = yaml.safe_load(f)
    with open(scene_path.parent / raw["probe"]) as f:
        raw["probe"] = yaml.safe_load(f)
    raw = copy.deepcopy(raw)
    raw["phantom"].update(size_x_mm=1600, size_y_mm=1600, depth_mm=800)
    raw["inclusions"] = []
    raw["materials"] = {"soft_tissue": {"youngs_modulus_kPa": YOUNG_PA / 1e3, "poisson_ratio": POISSON}}
    raw["mesh"] = {"level": "default", "element_order": 2}
    return fem.precompute(scene_from_dict(raw), refine_half_extent_m=REFINED_HALF_EXTENT_M)


def contact_edge(active, distance):
    """The contact's edge between the outermost touching node and the innermost free one beyond it, by
    `distance` (each node's from the centre); returns (estimate, half the bracket)."""
    inside = distance[active].max()
    outside = distance[~active & (distance > inside)].min()
    return (inside + outside) / 2, (outside - inside) / 2


def test_sphere_matches_hertz(block):
    radius, depth = 0.36, 1e-4  # contact radius 6 mm, strain a / R under 2 %
    result = contact.solve_indenter(block, sphere := RigidRound(radius, depth), sphere.rigid_displacement,
                                    depth, None)
    result.require_sound()
    force = 4 / 3 * REDUCED_MODULUS_PA * np.sqrt(radius) * depth ** 1.5
    contact_radius = np.sqrt(radius * depth)
    edge, bracket = contact_edge(result.active, np.hypot(*result.surface_points_m[:, :2].T))
    print(f"Hertz sphere: F {result.normal_force_n:.5g} N vs {force:.5g} N, a {edge * 1e3:.3f} "
          f"+- {bracket * 1e3:.3f} mm vs {contact_radius * 1e3:.3f} mm")
    assert result.normal_force_n == pytest.approx(force, rel=0.05)
    assert edge == pytest.approx(contact_radius, rel=0.05)
    assert abs(result.contact_force_n[:2]).max() < 1e-3 * result.normal_force_n


def test_cylinder_matches_hertz_in_its_middle(block):
    # Half-width 2.4 mm (strain b / R 2.4 %): the edge is known to the nodes' spacing along the centre line
    # (0.75 mm), and at half this depth the outermost touching node and the innermost free one beyond it
    # were 17 % of b apart on one mesh.
    radius, depth, length = 0.1, 1e-4, 16e-3
    result = contact.solve_indenter(block, cylinder := RigidRound(radius, depth, length),
                                    cylinder.rigid_displacement, depth, None)
    result.require_sound()
    y = result.surface_points_m[:, 1]
    middle = np.abs(y) <= 2e-3
    load_per_length = result.nodal_forces_n[middle, 2].sum() / -4e-3
    half_width = np.sqrt(4 * load_per_length * radius / (np.pi * REDUCED_MODULUS_PA))
    centre_line = np.abs(y) <= 0.75e-3
    edge, bracket = contact_edge(result.active[centre_line], np.abs(result.surface_points_m[centre_line, 0]))
    print(f"Hertz cylinder: P {load_per_length:.5g} N/m, b {edge * 1e3:.3f} +- {bracket * 1e3:.3f} mm vs "
          f"{half_width * 1e3:.3f} mm")
    assert edge == pytest.approx(half_width, rel=0.05)

