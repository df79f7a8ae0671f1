"""Stage B: the rigid probe's geometry and the back-projection to the pose of first contact.

The undeformed surface is the scene's skin (`Scene.skin`): the flat top of a box phantom, or a segmented
body's curved skin; both give the distance along a beam to the surface (`beam_depth`) and its normal.

The probe body is a rounded rectangular cuboid in the probe frame: x in +-face_length/2, y in
+-face_width/2, z in [-body_height, 0] (the face at z = 0, the body above it), every edge and corner rounded
with the fillet radius. Its lower surface, seen along the beam (+z), is a height field z = h(x, y): flat
(h = 0) over the face shrunk by the fillet, a quarter circle over the fillet. Contact uses that height
field; `probe_signed_distance` is the exact distance to the same body.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba
import numpy as np

from .pose import Pose
from .scene import Probe

# A probe whose beam is within this of horizontal cannot be moved back along it to first contact.
MIN_BEAM_DOWNWARD = 1e-6
# The reference contact point is searched on a grid when the probe hangs over the phantom's edge;
# the grid is refined until its spacing is below this.
EDGE_SEARCH_RESOLUTION_M = 1e-8


@dataclass(frozen=True)
class BackProjection:
    pose: Pose  # the current pose (P, R)
    reference_pose: Pose  # (P', R): moved back along the beam to first contact
    indentation_m: float  # |P - P'|; 0 when not in contact
    in_contact: bool
    contact_point_m: np.ndarray  # first-contact point on the undeformed skin (phantom frame)
    surface_normal: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))  # skin's, there

    def rigid_displacement(self, points_m: np.ndarray) -> np.ndarray:
        """u(x) = P + R R'^T (x - P') - x for points x (N x 3) rigidly attached to the probe at P'."""
        x = np.asarray(points_m, dtype=float).reshape(-1, 3)
        r, r_ref = self.pose.rotation, self.reference_pose.rotation
        return self.pose.position_m + (x - self.reference_pose.position_m) @ (r @ r_ref.T).T - x


def probe_signed_distance(probe: Probe, pose: Pose, points_m: np.ndarray) -> np.ndarray:
    """Signed distance (m) from phantom-frame points (N x 3) to the probe body: negative inside."""
    return probe_surface_projection(probe, pose, points_m)[0]


def probe_surface_projection(probe: Probe, pose: Pose, points_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Signed distance (m, negative inside) from phantom-frame points (N x 3) to the probe body, and the
    body's outward unit normal at each point's closest surface point (N x 3, phantom frame): the closest
    surface point is `points - distance * normal`."""
    points = np.ascontiguousarray(np.asarray(points_m, dtype=float).reshape(-1, 3))
    half = np.array([probe.face_length_m / 2, probe.face_width_m / 2, probe.body_height_m / 2])
    distance, normal = np.empty(len(points)), np.empty((len(points), 3))
    _rounded_box_projection(points, pose.position_m, np.ascontiguousarray(pose.rotation), half,
                            probe.fillet_radius_m, distance, normal)
    return distance, normal


@numba.njit(cache=True)
def _rounded_box_projection(points, position, rotation, half, radius, distance, normal):
    """probe_surface_projection's kernel (it runs every contact iteration). The body is the core box (half
    extents half - radius, centred half[2] above the face) grown by the radius: outside the core the normal
    points from the core's nearest point; inside it, along the axis whose face is nearest."""
    centred = np.empty(3)
    d = np.empty(3)
    direction = np.empty(3)
    for i in range(points.shape[0]):
        for a in range(3):
            q = 0.0
            for k in range(3):
                q += (points[i, k] - position[k]) * rotation[k, a]
            centred[a] = q + half[2] if a == 2 else q
            d[a] = abs(centred[a]) - (half[a] - radius)
        outside = math.sqrt(max(d[0], 0.0) ** 2 + max(d[1], 0.0) ** 2 + max(d[2], 0.0) ** 2)
        nearest = 0
        for a in range(1, 3):
            if d[a] > d[nearest]:
                nearest = a
        distance[i] = outside + min(d[nearest], 0.0) - radius
        for a in range(3):
            if outside > 0:
                direction[a] = max(d[a], 0.0) / outside
            else:
                direction[a] = 1.0 if a == nearest else 0.0
            if centred[a] < 0:
                direction[a] = -direction[a]
        for k in range(3):
            normal[i, k] = (direction[0] * rotation[k, 0] + direction[1] * rotation[k, 1]
                            + direction[2] * rotation[k, 2])


def lower_surface(probe: Probe, x_m: np.ndarray, y_m: np.ndarray):
    """The probe's lower surface over probe-frame (x, y): height h (probe z, <= 0), outward unit normal in
    the probe frame (N x 3), and whether (x, y) lies under the face at all (outside it, h is -inf)."""
    r = probe.fillet_radius_m
    qx = np.maximum(np.abs(x_m) - (probe.face_length_m / 2 - r), 0.0)
    qy = np.maximum(np.abs(y_m) - (probe.face_width_m / 2 - r), 0.0)
    rho2 = qx * qx + qy * qy
    under = (np.abs(x_m) <= probe.face_length_m / 2) & (np.abs(y_m) <= probe.face_width_m / 2) & (rho2 <= r * r)
    rise = np.sqrt(np.maximum(r * r - rho2, 0.0))
    height = np.where(under, rise - r, -np.inf)
    if r > 0:
        normal = np.stack([np.sign(x_m) * qx, np.sign(y_m) * qy, rise], axis=-1) / r
    else:
        normal = np.broadcast_to(np.array([0.0, 0.0, 1.0]), (*np.shape(x_m), 3)).copy()
    return height, normal, under


def back_project(probe: Probe, skin, pose: Pose) -> BackProjection:
    """Move the probe back along its beam until it only just touches the undeformed skin (a `Box`: its flat
    top face; or a label volume's `HeightFieldSkin`). Poses that do not reach the surface, point sideways or
    upwards, or lie entirely beside the phantom give `in_contact=False`."""
    rotation = pose.rotation
    beam = rotation[:, 2]
    no_contact = BackProjection(pose, pose, 0.0, False, np.full(3, np.nan))
    if beam[2] > -MIN_BEAM_DOWNWARD:
        return no_contact
    best = _deepest_point_on_flat_skin(probe, pose) if skin.flat else None
    if best is None or not np.isfinite(skin.height_at(best[1][:2])):
        best = _deepest_point_by_search(probe, skin, pose)
        if best is None:
            return no_contact
    indentation, contact_point = best
    if not indentation > 0.0:
        return no_contact
    reference = Pose(pose.position_m - indentation * beam, rotation)
    return BackProjection(pose, reference, float(indentation), True, contact_point,
                          skin.normal_at(contact_point[:2]))


def _overlap(probe: Probe, skin, pose: Pose, x_m: np.ndarray, y_m: np.ndarray):
    """How far the probe must move back along the beam to clear the skin under probe (x, y), and that
    skin point (phantom frame): where the beam line through the lower surface meets the skin (-inf overlap
    where it misses)."""
    height, _, under = lower_surface(probe, x_m, y_m)
    origins = pose.to_phantom(np.stack([x_m, y_m, np.zeros_like(x_m)], axis=-1))
    depth = skin.beam_depth(origins, pose.rotation[:, 2])  # probe-frame z of the skin below (x, y)
    overlap = np.where(under & np.isfinite(depth), height - depth, -np.inf)
    surface_point = pose.to_phantom(np.stack([x_m, y_m, depth], axis=-1))
    return overlap, surface_point


def _deepest_point_on_flat_skin(probe: Probe, pose: Pose):
    """The lower surface's point deepest below z = 0, in closed form: where the fillet's slope cancels
    the tilt of the plane (on the flat face when the probe is untilted: the face centre)."""
    rotation = pose.rotation
    slope = np.array([rotation[2, 0], rotation[2, 1]]) / rotation[2, 2]
    r = probe.fillet_radius_m
    rho = r * slope / np.sqrt(1.0 + slope @ slope)
    core = np.array([probe.face_length_m / 2 - r, probe.face_width_m / 2 - r])
    xy = np.where(slope != 0.0, np.sign(slope) * (core + np.abs(rho)), 0.0)
    height, _, _ = lower_surface(probe, xy[:1], xy[1:])
    # probe-frame depth of the plane z = 0 below (x, y): (R p + P)_z = 0
    z_plane = (-pose.position_m[2] - rotation[2, 0] * xy[0] - rotation[2, 1] * xy[1]) / rotation[2, 2]
    point = pose.to_phantom(np.array([[xy[0], xy[1], z_plane]]))[0]
    return float(height[0] - z_plane), point


def _deepest_point_by_search(probe: Probe, skin, pose: Pose):
    """The deepest overlap over the part of the face that lies above the skin: on a grid that is refined
    around its best point (the overlap is concave over the face for a flat or convex skin)."""
    half_x, half_y = probe.face_length_m / 2, probe.face_width_m / 2
    lo, hi = np.array([-half_x, -half_y]), np.array([half_x, half_y])
    counts = (201, 41)
    best = None
    for _ in range(40):
        gx, gy = np.meshgrid(np.linspace(lo[0], hi[0], counts[0]), np.linspace(lo[1], hi[1], counts[1]))
        overlap, points = _overlap(probe, skin, pose, gx.ravel(), gy.ravel())
        k = int(np.argmax(overlap))
        if not np.isfinite(overlap[k]):
            return best
        best = (float(overlap[k]), points[k])
        step = (hi - lo) / (np.array(counts) - 1)
        if step.max() < EDGE_SEARCH_RESOLUTION_M:
            break
        centre = np.array([gx.ravel()[k], gy.ravel()[k]])
        lo = np.maximum(centre - 4 * step, [-half_x, -half_y])
        hi = np.minimum(centre + 4 * step, [half_x, half_y])
        counts = (41, 41)
    return best
