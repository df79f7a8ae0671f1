"""Opt-in live view for Foxglove without a ROS install: a WebSocket server (the Foxglove SDK) on localhost.

Open Foxglove, *Open connection -> Foxglove WebSocket -> ws://127.0.0.1:8765*. Topics:

* `/us/bmode`: `foxglove.RawImage` (mono8, frame `us_probe`, timestamp = the pose's stamp);
* `/us/markers`: `foxglove.SceneUpdate` in frame `phantom`: the probe body (cube) and the rings of each
  cylindrical inclusion, moved by the frame's displacement field;
* `/probe/wrench`: JSON `{timestamp, frame_id, force_n: {x,y,z}, torque_n_m: {x,y,z}}`, the tissue on the
  probe in `us_probe` (as on the ROS topic).

Needs `foxglove-sdk` (requirements.txt); nothing here imports ROS.
"""
from __future__ import annotations

import numpy as np

from .markers import LUMEN_RGBA, PROBE_RGBA, WALL_RGBA, deformed_inclusion_outlines, probe_body_centre
from .pose import quaternion_from_rotation
from .recording import probe_wrench

WRENCH_SCHEMA = {"type": "object", "properties": {
    "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
    "frame_id": {"type": "string"},
    "force_n": {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}},
    "torque_n_m": {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}}}}


class LiveView:
    """One WebSocket server with its own Foxglove context (so two views in a process do not share channels)."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8765, image_frame: str = "us_probe",
                 phantom_frame: str = "phantom"):
        import foxglove
        from foxglove.channels import RawImageChannel, SceneUpdateChannel
        self._foxglove = foxglove
        self._context = foxglove.Context()
        self._server = foxglove.start_server(name="deformus_ros", host=host, port=port, context=self._context)
        self._image = RawImageChannel("/us/bmode", context=self._context)
        self._scene = SceneUpdateChannel("/us/markers", context=self._context)
        self._wrench = foxglove.Channel("/probe/wrench", schema=WRENCH_SCHEMA, context=self._context)
        self.host, self.image_frame, self.phantom_frame = host, image_frame, phantom_frame

    @property
    def port(self) -> int:
        return self._server.port

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def publish(self, scene, frame, stamp_ns: int) -> None:
        from foxglove.messages import RawImage, Timestamp
        t = Timestamp(sec=int(stamp_ns // 1_000_000_000), nsec=int(stamp_ns % 1_000_000_000))
        bmode = np.ascontiguousarray(frame.bmode, dtype=np.uint8)
        height, width = bmode.shape
        self._image.log(RawImage(timestamp=t, frame_id=self.image_frame, width=width, height=height,
                                 encoding="mono8", step=width, data=bmode.tobytes()), log_time=stamp_ns)
        self._scene.log(self._scene_update(scene, frame, t), log_time=stamp_ns)
        force, torque = probe_wrench(frame)
        self._wrench.log({"timestamp": {"sec": t.sec, "nsec": t.nsec}, "frame_id": self.image_frame,
                          "force_n": dict(zip("xyz", map(float, force))),
                          "torque_n_m": dict(zip("xyz", map(float, torque)))}, log_time=stamp_ns)

    def _scene_update(self, scene, frame, t):
        from foxglove.messages import (Color, CubePrimitive, LinePrimitive, LinePrimitiveLineType, Point3, Pose,
                                       Quaternion, SceneEntity, SceneUpdate, Vector3)
        pose, probe = frame.pose, scene.probe
        centre = probe_body_centre(scene, frame)
        w, x, y, z = (float(v) for v in quaternion_from_rotation(pose.rotation))
        body = CubePrimitive(pose=Pose(position=Vector3(x=float(centre[0]), y=float(centre[1]), z=float(centre[2])),
                                       orientation=Quaternion(x=x, y=y, z=z, w=w)),
                             size=Vector3(x=probe.face_length_m, y=probe.face_width_m, z=probe.body_height_m),
                             color=Color(**dict(zip("rgba", PROBE_RGBA))))
        identity = Pose(position=Vector3(x=0.0, y=0.0, z=0.0), orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))
        lines = [LinePrimitive(type=LinePrimitiveLineType.LineList, pose=identity, thickness=2e-4,
                               scale_invariant=False,
                               points=[Point3(x=float(a), y=float(b), z=float(c)) for a, b, c in points],
                               color=Color(**dict(zip("rgba", WALL_RGBA if j == 0 else LUMEN_RGBA))))
                 for _, j, points in deformed_inclusion_outlines(scene, frame)]
        entity = SceneEntity(timestamp=t, frame_id=self.phantom_frame, id="deformus", cubes=[body], lines=lines)
        return SceneUpdate(entities=[entity])

    def close(self) -> None:
        self._server.stop()
