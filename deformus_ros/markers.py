"""visualization_msgs markers of a frame, in the phantom frame: the probe body and the deformed vessels.

`deformus/probe` (id 0): a cube of the probe body (face x body height), rising from the face against the
beam. `deformus/<inclusion>`: the outlines each inclusion kind draws (`Inclusion.outlines`: rings round a
cylinder near the probe, id 0 outer wall, id 1 lumen; a sphere's great circles; a surface mesh's edges),
moved by the frame's displacement field (undeformed when not in contact).
"""
from __future__ import annotations

import numpy as np
from geometry_msgs.msg import Point
from visualization_msgs.msg import Marker, MarkerArray

from .pose import quaternion_from_rotation

WALL_RGBA, LUMEN_RGBA, PROBE_RGBA = (0.9, 0.2, 0.2, 1.0), (0.3, 0.3, 1.0, 1.0), (0.7, 0.7, 0.75, 0.6)


def probe_body_centre(scene, frame) -> np.ndarray:
    """Centre of the probe body (phantom frame): it rises from the face against the beam."""
    return frame.pose.position_m - frame.pose.beam_direction * scene.probe.body_height_m / 2


def deformed_inclusion_outlines(scene, frame):
    """(inclusion, outline index: 0 outer surface, 1 lumen, points (N x 3, phantom frame) as LINE_LIST pairs)
    for each inclusion, moved by the frame's displacement field (points outside the tissue keep their place)."""
    displacement_at = getattr(frame, "displacement_at", None)
    for inc in scene.inclusions:
        for j, points in enumerate(inc.outlines(scene.box, frame.pose.position_m)):
            if displacement_at is not None:
                moved = np.asarray(displacement_at(points), dtype=float)
                points = points + np.where(np.isfinite(moved), moved, 0.0)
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
    for inc, j, points in deformed_inclusion_outlines(scene, frame):
        ring = Marker(ns=f"deformus/{inc.name}", id=j, type=Marker.LINE_LIST, action=Marker.ADD)
        ring.pose.orientation.w = 1.0
        ring.scale.x = 2e-4
        ring.color.r, ring.color.g, ring.color.b, ring.color.a = WALL_RGBA if j == 0 else LUMEN_RGBA
        ring.points = [Point(x=float(a), y=float(b), z=float(c)) for a, b, c in points]
        out.append(ring)
    for m in out:
        m.header.frame_id, m.header.stamp = frame_id, stamp
    return MarkerArray(markers=out)
