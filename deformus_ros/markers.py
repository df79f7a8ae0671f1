"""visualization_msgs markers of a frame, in the phantom frame: the probe body and the deformed vessels.

`deformus/probe` (id 0): a cube of the probe body (face x body height), rising from the face against the
beam. `deformus/<inclusion>`: rings round each cylindrical inclusion near the probe (id 0 outer wall, id 1
lumen), moved by the frame's displacement field (undeformed when not in contact).
"""
from __future__ import annotations

import math

import numpy as np
from geometry_msgs.msg import Point
from visualization_msgs.msg import Marker, MarkerArray

from .pose import quaternion_from_rotation

WALL_RGBA, LUMEN_RGBA, PROBE_RGBA = (0.9, 0.2, 0.2, 1.0), (0.3, 0.3, 1.0, 1.0), (0.7, 0.7, 0.75, 0.6)


def probe_body_centre(scene, frame) -> np.ndarray:
    """Centre of the probe body (phantom frame): it rises from the face against the beam."""
    return frame.pose.position_m - frame.pose.beam_direction * scene.probe.body_height_m / 2


def deformed_vessel_rings(scene, frame):
    """(inclusion, ring index: 0 outer wall, 1 lumen, points (N x 3, phantom frame) as LINE_LIST pairs) for each
    cylindrical inclusion near the probe, moved by the frame's displacement field."""
    displacement_at = getattr(frame, "displacement_at", None)
    for inc in scene.inclusions:
        if inc.kind not in ("cylinder", "hollow_cylinder"):
            continue
        for j, radius in enumerate([inc.outer_radius_m] + ([inc.inner_radius_m] if inc.inner_radius_m else [])):
            points = vessel_rings(scene, inc, radius, frame.pose.position_m)
            if displacement_at is not None:
                points = points + np.asarray(displacement_at(points), dtype=float)
            yield inc, j, points


def frame_markers(scene, frame, stamp, frame_id: str = "phantom") -> MarkerArray:
    pose, probe = frame.pose, scene.probe
    body = Marker(ns="deformus/probe", id=0, type=Marker.CUBE, action=Marker.ADD)
    centre = probe_body_centre(scene, frame)
    body.pose.position = Point(x=float(centre[0]), y=float(centre[1]), z=float(centre[2]))
    o = body.pose.orientation
    o.w, o.x, o.y, o.z = (float(v) for v in quaternion_from_rotation(pose.rotation))
    body.scale.x, body.scale.y, body.scale.z = probe.face_length_m, probe.face_width_m, probe.body_height_m
    body.color.r, body.color.g, body.color.b, body.color.a = PROBE_RGBA
    out = [body]
    for inc, j, points in deformed_vessel_rings(scene, frame):
        ring = Marker(ns=f"deformus/{inc.name}", id=j, type=Marker.LINE_LIST, action=Marker.ADD)
        ring.pose.orientation.w = 1.0
        ring.scale.x = 2e-4
        ring.color.r, ring.color.g, ring.color.b, ring.color.a = WALL_RGBA if j == 0 else LUMEN_RGBA
        ring.points = [Point(x=float(a), y=float(b), z=float(c)) for a, b, c in points]
        out.append(ring)
    for m in out:
        m.header.frame_id, m.header.stamp = frame_id, stamp
    return MarkerArray(markers=out)


def vessel_rings(scene, inc, radius: float, near_m: np.ndarray, n_rings: int = 5, n_points: int = 36) -> np.ndarray:
    """Segment end points (pairs) of rings round a cylinder's axis, around the point nearest the probe."""
    a, c = np.asarray(inc.axis), np.asarray(inc.center_m)
    half = min(inc.length_m / 2, float(np.max(scene.box.upper_m - scene.box.lower_m)))
    s0 = float(np.clip((near_m - c) @ a, -half, half))
    along = np.clip(s0 + np.linspace(-0.01, 0.01, n_rings), -half, half)
    u = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(a, u)
    theta = np.linspace(0.0, 2 * math.pi, n_points + 1)
    circle = radius * (np.cos(theta)[:, None] * u + np.sin(theta)[:, None] * v)
    rings = c + along[:, None, None] * a + circle[None]  # (rings, points + 1, 3)
    return np.concatenate([np.stack([r[:-1], r[1:]], axis=1).reshape(-1, 3) for r in rings])
