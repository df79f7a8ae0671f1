"""The ROS 2 node `deformus_node`: probe poses in, B-mode images (plus diagnostics and markers) out.

Threads: the executor thread only validates, records and hands over poses; one worker thread owns the
simulator (built there, so a slow mesh/FEM precompute does not block the node) and publishes results. In
`realtime` mode the hand-over slot holds only the newest pose and every pose it replaces is counted as
dropped; in `replay` mode poses wait in an unbounded FIFO so that every one is simulated, in order.
"""
from __future__ import annotations

import argparse
import importlib
import math
import sys
import threading
import time
import traceback
from collections import Counter, deque
from dataclasses import dataclass
from typing import Callable

import numpy as np
import rclpy
import rclpy.duration
import rclpy.utilities
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import Point, PoseStamped
from sensor_msgs.msg import Image
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType)
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import (HistoryPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data)
from visualization_msgs.msg import Marker, MarkerArray

from deformus_ros import __version__
from deformus_ros.paths import default_scene_path
from deformus_ros.pipeline import check_pose_near_phantom
from deformus_ros.pose import Pose, PoseError, apply_transform, pose_from_values, quaternion_from_rotation
from deformus_ros.recording import (McapRecorder, diagnostics_message, frame_diagnostics, image_message, qos_yaml,
                                    stamp_to_ns)
from deformus_ros.scene import PRESETS, Scene, SceneError, load_scene

MODES = ("realtime", "replay")
POSE_QOS = ("auto", "sensor_data", "reliable")
IMAGE_QOS = ("reliable", "sensor_data")

SimulatorFactory = Callable[[Scene, "str | None"], object]


def load_factory(spec: str) -> SimulatorFactory:
    """'package.module:callable' -> the callable (called as factory(scene, preset) in the worker)."""
    module, _, attr = spec.partition(":")
    if not module or not attr:
        raise ValueError(f"parameter simulator: got {spec!r}, expected 'package.module:callable'")
    try:
        return getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as e:
        raise ValueError(f"parameter simulator: {spec!r} cannot be loaded: {e}") from None


class _Rejected(ValueError):
    def __init__(self, reason: str, text: str):
        super().__init__(text)
        self.reason = reason


@dataclass
class _Job:
    pose: Pose  # phantom frame
    stamp: object  # builtin_interfaces/Time of the pose message
    received_ns: int  # monotonic, for the latency


def _descriptor(description: str, kind: int, *, low=None, high=None, step=None) -> ParameterDescriptor:
    d = ParameterDescriptor(description=description, type=kind, read_only=True)
    if kind == ParameterType.PARAMETER_DOUBLE and low is not None:
        d.floating_point_range = [FloatingPointRange(from_value=float(low), to_value=float(high), step=0.0)]
    if kind == ParameterType.PARAMETER_INTEGER and low is not None:
        d.integer_range = [IntegerRange(from_value=int(low), to_value=int(high), step=int(step or 1))]
    return d


_S, _D, _I, _B = (ParameterType.PARAMETER_STRING, ParameterType.PARAMETER_DOUBLE,
                  ParameterType.PARAMETER_INTEGER, ParameterType.PARAMETER_BOOL)
# name -> (default, descriptor). All read-only: they shape publishers, the simulator and the recording,
# which are built once; restart the node to change them.
PARAMETERS = {
    "scene": ("", _descriptor("scene YAML file ('' = the packaged vessel_phantom.yaml)", _S)),
    "scene_overrides": ([], _descriptor("key.path=value overrides applied to the scene",
                                        ParameterType.PARAMETER_STRING_ARRAY)),
    "simulator": ("deformus_ros.pipeline:Simulator", _descriptor(
        "'module:callable' building the simulator as callable(scene, preset); replaceable for tests", _S)),
    "preset": ("", _descriptor(f"imaging preset, one of {PRESETS} ('' = the scene's)", _S)),
    "tracker_to_phantom": ([], _descriptor(
        "tracker->phantom transform [tx ty tz qw qx qy qz] (metres, unit quaternion); [] = the scene's",
        ParameterType.PARAMETER_DOUBLE_ARRAY)),
    "tracker_frame": ("tracker", _descriptor("frame_id of incoming poses to transform with tracker_to_phantom", _S)),
    "phantom_frame": ("phantom", _descriptor("frame_id of poses already in the phantom frame; markers use it", _S)),
    "image_frame": ("us_probe", _descriptor("frame_id of published images", _S)),
    "mode": ("realtime", _descriptor("realtime: simulate the newest pose, drop (and count) the rest; "
                                     "replay: every pose, in order", _S)),
    "record": ("", _descriptor("MCAP file to record poses, images and diagnostics to ('' = off)", _S)),
    "pose_topic": ("/probe/pose", _descriptor("geometry_msgs/PoseStamped input", _S)),
    "image_topic": ("/us/bmode", _descriptor("sensor_msgs/Image (mono8) output", _S)),
    "diagnostics_topic": ("/diagnostics", _descriptor("diagnostic_msgs/DiagnosticArray output", _S)),
    "marker_topic": ("/us/markers", _descriptor("visualization_msgs/MarkerArray: probe and deformed vessel", _S)),
    "pose_qos": ("auto", _descriptor(f"pose subscription QoS {POSE_QOS}; auto = sensor_data (best effort, "
                                     "accepts any publisher) in realtime, reliable in replay", _S)),
    "image_qos": ("reliable", _descriptor(f"image/marker publisher QoS {IMAGE_QOS}", _S)),
    "pose_qos_depth": (1000, _descriptor("history depth of the pose subscription (a 1000-pose burst fits)", _I,
                                         low=1, high=100000)),
    "image_qos_depth": (10, _descriptor("history depth of the image and marker publishers", _I, low=1, high=1000)),
    "max_distance_m": (0.05, _descriptor("reject poses whose probe-face centre is farther than this from the "
                                         "phantom box", _D, low=0.0, high=10.0)),
    "diagnostics_period_s": (1.0, _descriptor("period of the diagnostics published between frames", _D,
                                              low=0.05, high=3600.0)),
    "markers": (True, _descriptor("publish the probe and deformed-vessel markers", _B)),
    "pipeline": (True, _descriptor("overlap the next pose's mechanics with this pose's imaging (two threads): "
                                   "more frames per second, a little more latency per frame", _B)),
}


class DeformusNode(Node):
    """`simulator_factory(scene, preset)` builds the object whose `.simulate(pose) -> Frame` is called;
    in-process tests pass a fake, otherwise the `simulator` parameter names it (`pipeline.Simulator`)."""

    def __init__(self, *, simulator_factory: SimulatorFactory | None = None, node_name: str = "deformus",
                 **node_kwargs):
        super().__init__(node_name, **node_kwargs)
        p = {}
        for name, (default, descriptor) in PARAMETERS.items():
            # an empty list cannot carry its element type: declare those by type (value None until set)
            declared = self.declare_parameter(name, Parameter.Type(descriptor.type) if default == [] else default,
                                              descriptor)
            p[name] = default if declared.value is None else declared.value
        self._check_choice("mode", p["mode"], MODES)
        self._check_choice("pose_qos", p["pose_qos"], POSE_QOS)
        self._check_choice("image_qos", p["image_qos"], IMAGE_QOS)
        if p["preset"]:
            self._check_choice("preset", p["preset"], PRESETS)
        self.mode, self.preset = p["mode"], p["preset"] or None
        self.scene = load_scene(p["scene"] or default_scene_path(), [o for o in p["scene_overrides"] if o])
        self._transform = self._tracker_transform(p["tracker_to_phantom"])
        self._frames = {"tracker": p["tracker_frame"], "phantom": p["phantom_frame"], "image": p["image_frame"]}
        self._max_distance_m = p["max_distance_m"]
        self._markers_on = p["markers"]
        self._pipeline_on = p["pipeline"]
        self._topics = {k: p[f"{k}_topic"] for k in ("pose", "image", "diagnostics", "marker")}

        depth = p["image_qos_depth"]
        reliable = (p["pose_qos"] == "reliable") or (p["pose_qos"] == "auto" and self.mode == "replay")
        pose_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=p["pose_qos_depth"],
                              reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT)
        out_qos = (QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=ReliabilityPolicy.RELIABLE)
                   if p["image_qos"] == "reliable" else
                   QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                              reliability=qos_profile_sensor_data.reliability))
        self._image_pub = self.create_publisher(Image, self._topics["image"], out_qos)
        self._marker_pub = self.create_publisher(MarkerArray, self._topics["marker"], out_qos)
        self._diag_pub = self.create_publisher(DiagnosticArray, self._topics["diagnostics"], 10)

        self._lock = threading.Condition()
        self._latest: _Job | None = None
        self._queue: deque[_Job] = deque()
        self._busy = False
        self._handoff: tuple | None = None  # (job, deformation, start time) between the pipeline stages
        self._imaging = False
        self._imaging_worker: threading.Thread | None = None
        self._stop = False
        self._counts = Counter()  # received, accepted, dropped, rejected, published, failed
        self._reasons = Counter()
        self._last_problem = ""
        self._last_stamp_ns: int | None = None
        self._last_frame: dict[str, str] = {}
        self._latencies = deque(maxlen=200)
        self._state = "starting"
        self._geometry: dict | None = None

        self.recorder = None
        if p["record"]:
            self.recorder = McapRecorder(p["record"], self._recording_metadata(p), qos={
                self._topics["pose"]: qos_yaml("reliable", p["pose_qos_depth"]),
                self._topics["image"]: qos_yaml("reliable" if p["image_qos"] == "reliable" else "best_effort", depth),
                self._topics["marker"]: qos_yaml("reliable" if p["image_qos"] == "reliable" else "best_effort", depth),
                self._topics["diagnostics"]: qos_yaml("reliable", 10)})
        self._factory = simulator_factory or load_factory(p["simulator"])
        self._pose_sub = self.create_subscription(PoseStamped, self._topics["pose"], self._on_pose, pose_qos)
        self._timer = self.create_timer(p["diagnostics_period_s"], self._on_timer)
        self._worker = threading.Thread(target=self._run, name="deformus-simulation", daemon=True)
        self._worker.start()
        self.get_logger().info(f"scene {self.scene.source} ({self.scene.content_hash}), mode {self.mode}, "
                               f"poses from {self._topics['pose']} in frame {self._frames['tracker']!r} or "
                               f"{self._frames['phantom']!r}, images on {self._topics['image']}"
                               + (f", recording to {p['record']}" if self.recorder else ""))

    # ----------------------------------------------------------------------------------------- set-up
    def _check_choice(self, name, value, choices):
        if value not in choices:
            raise ValueError(f"parameter {name}: got {value!r}, expected one of {list(choices)}")

    def _tracker_transform(self, values) -> tuple[np.ndarray, np.ndarray]:
        if not len(values):
            t = self.scene.tracker_to_phantom
            return np.asarray(t.translation_m), np.asarray(t.rotation_wxyz)
        v = np.asarray(values, dtype=float)
        if v.shape != (7,) or not np.all(np.isfinite(v)):
            raise ValueError(f"parameter tracker_to_phantom: got {list(values)}, expected 7 finite numbers "
                             "[tx ty tz qw qx qy qz] (metres, unit quaternion)")
        try:
            pose_from_values(v[:3], v[3:], "parameter tracker_to_phantom")
        except PoseError as e:
            raise ValueError(str(e)) from None
        return v[:3], v[3:] / np.linalg.norm(v[3:])

    def _recording_metadata(self, p: dict) -> dict:
        return {"deformus_ros_version": __version__, "scene_file": self.scene.source,
                "scene_name": self.scene.name, "scene_hash": self.scene.content_hash,
                "scene_resolved_json": self.scene.resolved, "seed": self.scene.seed,
                "preset": self.preset or self.scene.acquisition.preset, "mode": self.mode,
                "tracker_to_phantom": " ".join(f"{x:.9g}" for x in np.concatenate(self._transform)),
                "tracker_frame": self._frames["tracker"], "image_frame": self._frames["image"],
                "started_unix_ns": time.time_ns()}

    # ----------------------------------------------------------------------------------------- input
    def _on_pose(self, msg: PoseStamped) -> None:
        received = time.monotonic_ns()
        self._counts["received"] += 1
        if self.recorder is not None:
            self._record(self._topics["pose"], msg)
        try:
            job = _Job(self._validate(msg), msg.header.stamp, received)
        except _Rejected as e:
            self._reject(e.reason, str(e))
            return
        with self._lock:
            self._counts["accepted"] += 1
            if self.mode == "realtime":
                if self._latest is not None:
                    self._counts["dropped"] += 1
                self._latest = job
            else:
                self._queue.append(job)
            self._lock.notify_all()

    def _validate(self, msg: PoseStamped) -> Pose:
        """Pose in the phantom frame, or _Rejected with a message naming the field and the value."""
        frame_id = msg.header.frame_id
        if frame_id not in (self._frames["tracker"], self._frames["phantom"]):
            raise _Rejected("frame_id", f"header.frame_id: got {frame_id!r}, expected "
                                        f"{self._frames['tracker']!r} or {self._frames['phantom']!r}")
        stamp = stamp_to_ns(msg.header.stamp)
        if self._last_stamp_ns is not None and stamp < self._last_stamp_ns:
            raise _Rejected("stamp_backwards", f"header.stamp: got {stamp * 1e-9:.9f} s, earlier than the "
                                               f"previous pose's {self._last_stamp_ns * 1e-9:.9f} s")
        p, q = msg.pose.position, msg.pose.orientation
        try:
            with np.errstate(all="ignore"):  # an overflowing norm (|q| ~ 1e308) is rejected all the same
                pose = pose_from_values((p.x, p.y, p.z), (q.w, q.x, q.y, q.z), "pose")
        except PoseError as e:
            raise _Rejected("position" if "position" in str(e).split(":")[0] else "orientation", str(e)) from None
        if frame_id == self._frames["tracker"]:
            pose = apply_transform(*self._transform, pose)
        try:
            check_pose_near_phantom(self.scene, pose, self._max_distance_m)
        except PoseError as e:
            raise _Rejected("outside_phantom", f"{e} (parameter max_distance_m)") from None
        self._last_stamp_ns = stamp
        return pose

    def _reject(self, reason: str, text: str) -> None:
        with self._lock:
            self._counts["rejected"] += 1
            self._reasons[reason] += 1
            self._last_problem = f"{reason}: {text}"
        self.get_logger().warning(f"pose rejected ({reason}): {text}")

    def _record(self, topic: str, msg) -> None:
        try:
            self.recorder.write(topic, msg, self.get_clock().now().nanoseconds)
        except Exception as e:  # a full disk must not stop the simulation; say so once per kind
            self._counts["record_errors"] += 1
            self.get_logger().error(f"recording {topic} to {self.recorder.path} failed: {e}",
                                    throttle_duration_sec=5.0)

    # ----------------------------------------------------------------------------------------- worker
    def _run(self) -> None:
        try:
            simulator = self._factory(self.scene, self.preset)
            prepare = getattr(simulator, "prepare", None)
            if prepare is not None:  # JIT and FEM precompute now, so that no frame pays for them
                self.get_logger().info(f"simulator prepared: {prepare()}")
        except Exception as e:
            self._state = "failed"
            self._last_problem = f"simulator could not be built: {e}"
            self.get_logger().error(f"{self._last_problem}\n{traceback.format_exc()}")
            return
        self._state = "running"
        self.get_logger().info("simulator ready")
        # A simulator that splits a frame into mechanics (deform) and imaging (render) runs as a two-stage
        # pipeline: the next pose's contact solve overlaps this pose's image, on the machine's second core.
        pipelined = (self._pipeline_on and callable(getattr(simulator, "deform", None))
                     and callable(getattr(simulator, "render", None)))
        if pipelined:
            self._imaging_worker = threading.Thread(target=self._run_imaging, args=(simulator,),
                                                    name="deformus-imaging", daemon=True)
            self._imaging_worker.start()
        while True:
            with self._lock:
                # Take the next pose only once imaging has taken the last deformation: a deformation never
                # waits behind another, so realtime frames stay as fresh as the two stages allow.
                while not self._stop and (self._handoff is not None or (self._latest is None and not self._queue)):
                    self._lock.wait()
                if self._stop:
                    return
                if self._latest is not None:
                    job, self._latest = self._latest, None
                else:
                    job = self._queue.popleft()
                self._busy = True
            try:
                if pipelined:
                    started = time.perf_counter()
                    deformation = self._guarded(lambda: simulator.deform(job.pose))
                    if deformation is not None:
                        with self._lock:  # one frame waits for imaging at most: realtime stays fresh
                            while self._handoff is not None:
                                self._lock.wait()
                            self._handoff = (job, deformation, started)
                            self._lock.notify_all()
                else:
                    started = time.perf_counter()
                    frame = self._guarded(lambda: simulator.simulate(job.pose))
                    if frame is not None:
                        self._publish_frame(frame, job, started)
            finally:
                with self._lock:
                    self._busy = False

    def _run_imaging(self, simulator) -> None:
        """Second pipeline stage: image each deformation handed over, in order, then publish it."""
        while True:
            with self._lock:
                while self._handoff is None and not self._stop:
                    self._lock.wait()
                if self._handoff is None:
                    return
                (job, deformation, started), self._handoff = self._handoff, None
                self._imaging = True
                self._lock.notify_all()
            try:
                frame = self._guarded(lambda: simulator.render(deformation))
                if frame is not None:
                    self._publish_frame(frame, job, started)
            finally:
                with self._lock:
                    self._imaging = False

    def _guarded(self, compute):
        """Run one simulation step; a pose it cannot simulate is rejected, any other error counted as a
        failed frame. Returns None then. An envelope with NaN/Inf pixels is never published."""
        try:
            result = compute()
            envelope = getattr(result, "envelope", None)
            if envelope is not None and not np.all(np.isfinite(envelope)):
                raise FloatingPointError("the simulated envelope has NaN/Inf pixels")
            return result
        except PoseError as e:
            self._reject("simulator", str(e))
        except Exception as e:
            with self._lock:
                self._counts["failed"] += 1
                self._last_problem = f"simulation failed: {type(e).__name__}: {e}"
            self.get_logger().error(f"{self._last_problem}\n{traceback.format_exc()}")
        return None

    def _publish_frame(self, frame, job: _Job, started: float) -> None:
        compute_s = time.perf_counter() - started
        if self._geometry is None:
            self._declare_geometry(frame)
        image = image_message(frame, job.stamp, self._frames["image"])
        markers = self._markers(frame, job) if self._markers_on else None
        if self.recorder is not None:
            self._record(self._topics["image"], image)  # before publishing: what anyone received is on disk
            if markers is not None:
                self._record(self._topics["marker"], markers)
        try:
            self._image_pub.publish(image)
            if markers is not None:
                self._marker_pub.publish(markers)
        except Exception as e:  # the context went away under us (shutdown)
            self.get_logger().warning(f"publishing failed: {e}")
            return
        latency_s = (time.monotonic_ns() - job.received_ns) * 1e-9
        with self._lock:
            self._counts["published"] += 1
            self._latencies.append(latency_s)
            self._last_frame = self._frame_values(frame, compute_s, latency_s)
        self._publish_diagnostics()

    def _declare_geometry(self, frame) -> None:
        """Pixel grid as read-only parameters `image.*` (declared before the first image goes out)."""
        x, z = np.asarray(frame.x_m, dtype=float), np.asarray(frame.z_m, dtype=float)
        dx = float((x[-1] - x[0]) / (len(x) - 1)) if len(x) > 1 else 0.0
        dz = float((z[-1] - z[0]) / (len(z) - 1)) if len(z) > 1 else 0.0
        self._geometry = {"image.width": len(x), "image.height": len(z),
                          "image.pixel_spacing_m": [dx, dz], "image.origin_m": [float(x[0]), float(z[0])]}
        doc = {"image.width": "columns (lateral, probe x)", "image.height": "rows (depth, probe z)",
               "image.pixel_spacing_m": "[lateral, depth] distance between pixel centres, metres",
               "image.origin_m": f"[x, z] of the centre of pixel (row 0, column 0) in {self._frames['image']}, "
                                 "metres; x grows with the column, z (depth) with the row"}
        for name, value in self._geometry.items():
            kind = ParameterType.PARAMETER_INTEGER if isinstance(value, int) else ParameterType.PARAMETER_DOUBLE_ARRAY
            self.declare_parameter(name, value, ParameterDescriptor(description=doc[name], type=kind, read_only=True))
        if self.recorder is not None:
            self.recorder.add_metadata("image_geometry", {**self._geometry, "frame_id": self._frames["image"]})

    def _frame_values(self, frame, compute_s: float, latency_s: float) -> dict[str, str]:
        effects = getattr(frame, "effects", None)
        extra = {"compute_s": f"{compute_s:.6f}", "latency_s": f"{latency_s:.6f}"}
        if effects is not None:
            extra["effects"] = ",".join(k for k, v in vars(effects).items() if v)
        return {**frame_diagnostics(frame), **extra}

    # ----------------------------------------------------------------------------------------- output
    def _markers(self, frame, job: _Job) -> MarkerArray:
        header_frame, stamp = self._frames["phantom"], job.stamp
        probe = self.scene.probe
        pose = job.pose
        body = Marker(ns="deformus/probe", id=0, type=Marker.CUBE, action=Marker.ADD)
        centre = pose.position_m - pose.beam_direction * probe.body_height_m / 2  # body rises against the beam
        body.pose.position = Point(x=float(centre[0]), y=float(centre[1]), z=float(centre[2]))
        w, qx, qy, qz = quaternion_from_rotation(pose.rotation)
        body.pose.orientation.w, body.pose.orientation.x = float(w), float(qx)
        body.pose.orientation.y, body.pose.orientation.z = float(qy), float(qz)
        body.scale.x, body.scale.y, body.scale.z = probe.face_length_m, probe.face_width_m, probe.body_height_m
        body.color.r, body.color.g, body.color.b, body.color.a = 0.7, 0.7, 0.75, 0.6
        out = [body]
        displacement_at = getattr(frame, "displacement_at", None)
        for i, inc in enumerate(self.scene.inclusions):
            if inc.kind not in ("cylinder", "hollow_cylinder"):
                continue
            for j, radius in enumerate([inc.outer_radius_m] + ([inc.inner_radius_m] if inc.inner_radius_m else [])):
                points = self._vessel_rings(inc, radius, pose.position_m)
                if displacement_at is not None:
                    points = points + np.asarray(displacement_at(points), dtype=float)
                ring = Marker(ns=f"deformus/{inc.name}", id=j, type=Marker.LINE_LIST, action=Marker.ADD)
                ring.pose.orientation.w = 1.0
                ring.scale.x = 2e-4
                wall, lumen = (0.9, 0.2, 0.2, 1.0), (0.3, 0.3, 1.0, 1.0)
                ring.color.r, ring.color.g, ring.color.b, ring.color.a = wall if j == 0 else lumen
                ring.points = [Point(x=float(a), y=float(b), z=float(c)) for a, b, c in points]
                out.append(ring)
        for m in out:
            m.header.frame_id, m.header.stamp = header_frame, stamp
        return MarkerArray(markers=out)

    def _vessel_rings(self, inc, radius: float, near_m: np.ndarray, n_rings: int = 5, n_points: int = 36) -> np.ndarray:
        """Segment end points (pairs) of rings round a cylinder's axis, around the point nearest the probe."""
        a, c = np.asarray(inc.axis), np.asarray(inc.center_m)
        half = min(inc.length_m / 2, float(np.max(self.scene.box.upper_m - self.scene.box.lower_m)))
        s0 = float(np.clip((near_m - c) @ a, -half, half))
        along = np.clip(s0 + np.linspace(-0.01, 0.01, n_rings), -half, half)
        u = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        u /= np.linalg.norm(u)
        v = np.cross(a, u)
        theta = np.linspace(0.0, 2 * math.pi, n_points + 1)
        circle = radius * (np.cos(theta)[:, None] * u + np.sin(theta)[:, None] * v)
        rings = c + along[:, None, None] * a + circle[None]  # (rings, points + 1, 3)
        return np.concatenate([np.stack([r[:-1], r[1:]], axis=1).reshape(-1, 3) for r in rings])

    def _on_timer(self) -> None:
        self._publish_diagnostics()
        if self.recorder is not None:
            self.recorder.flush()  # bounds what a SIGKILL can lose to one timer period

    def diagnostics(self) -> DiagnosticArray:
        with self._lock:
            counts, reasons = dict(self._counts), dict(self._reasons)
            frame_values, problem = dict(self._last_frame), self._last_problem
            latencies = np.asarray(self._latencies)
            queued = len(self._queue) + (self._latest is not None)
            busy = self._busy or self._imaging or self._handoff is not None
        received = counts.get("received", 0)
        values = {"state": self._state, "mode": self.mode, "preset": self.preset or self.scene.acquisition.preset,
                  "busy": str(busy).lower(), "queued": str(queued)}
        for key in ("received", "accepted", "dropped"):
            values[f"poses_{key}"] = str(counts.get(key, 0))
        for key in ("published", "failed"):
            values[f"frames_{key}"] = str(counts.get(key, 0))
        values["record_errors"] = str(counts.get("record_errors", 0))
        values["drop_rate"] = f"{counts.get('dropped', 0) / received:.4f}" if received else "0"
        for reason, n in sorted(reasons.items()):
            values[f"rejected.{reason}"] = str(n)
        if len(latencies):
            values["latency_p50_s"] = f"{np.percentile(latencies, 50):.6f}"
            values["latency_p95_s"] = f"{np.percentile(latencies, 95):.6f}"
        values.update(frame_values)
        if self._geometry is not None:
            for name, value in self._geometry.items():
                values[name] = " ".join(f"{v:.9g}" for v in value) if isinstance(value, list) else str(value)
        if self._state == "failed" or counts.get("failed"):
            level = DiagnosticStatus.ERROR
        elif self._state != "running" or counts.get("rejected") or counts.get("dropped"):
            level = DiagnosticStatus.WARN
        else:
            level = DiagnosticStatus.OK
        if self._state == "starting" and not problem:
            problem = "building the simulator"
        return diagnostics_message(self.get_clock().now().to_msg(), None, rejected=counts.get("rejected", 0),
                                   error=problem, values=values, level=level,
                                   name=f"{self.get_name()}: ultrasound simulation")

    def _publish_diagnostics(self) -> None:
        msg = self.diagnostics()
        if self.recorder is not None:
            self._record(self._topics["diagnostics"], msg)
        try:
            self._diag_pub.publish(msg)
        except Exception as e:
            self.get_logger().warning(f"publishing diagnostics failed: {e}")

    # ----------------------------------------------------------------------------------------- shutdown
    def close(self, timeout_s: float = 30.0) -> None:
        """Stop the worker (it finishes the frame in flight), then close the recording. Idempotent."""
        with self._lock:
            self._stop = True
            self._lock.notify_all()
        for worker in (self._worker, self._imaging_worker):  # mechanics first: it hands its last frame over
            if worker is not None and worker.is_alive() and threading.current_thread() is not worker:
                worker.join(timeout_s)
                if worker.is_alive():
                    self.get_logger().warning(f"the frame in flight did not finish within {timeout_s:g} s")
        if self.recorder is not None:
            self.recorder.close()

    def destroy_node(self):
        self.close()
        return super().destroy_node()


# --------------------------------------------------------------------------------------------- entry points
def _node_arguments(argv: list[str]) -> tuple[argparse.Namespace, list[Parameter]]:
    parser = argparse.ArgumentParser(
        prog="deformus_node", description="Ultrasound simulation node: /probe/pose in, /us/bmode out. "
        "Every parameter can also be set with --ros-args -p name:=value.")
    parser.add_argument("--scene", help="scene YAML file")
    parser.add_argument("--preset", choices=PRESETS)
    parser.add_argument("--mode", choices=MODES)
    parser.add_argument("--record", metavar="OUT.mcap", help="record poses, images and diagnostics")
    args = parser.parse_args(argv)
    overrides = [Parameter(name, value=getattr(args, name)) for name in ("scene", "preset", "mode", "record")
                 if getattr(args, name) is not None]
    return args, overrides


def main(argv: list[str] | None = None) -> int:
    """`deformus_node [--scene S] [--preset P] [--mode M] [--record F] [--ros-args ...]`."""
    argv = sys.argv[1:] if argv is None else list(argv)
    rclpy.init(args=["deformus_node", *argv])  # installs SIGINT/SIGTERM handlers that shut the context down
    try:
        _, overrides = _node_arguments(rclpy.utilities.remove_ros_args(["deformus_node", *argv])[1:])
        try:
            node = DeformusNode(parameter_overrides=overrides)
        except (ValueError, SceneError, OSError, ParameterException) as e:  # bad parameter, scene, record path
            print(f"deformus_node: error: {e}", file=sys.stderr)
            return 2
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        try:
            executor.spin()
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        finally:
            node.get_logger().info("shutting down")
            executor.remove_node(node)
            node.destroy_node()
        return 0
    finally:
        rclpy.try_shutdown()


def replay_main(argv: list[str] | None = None) -> int:
    """`deformus replay BAG.mcap [--rate R]`: publish recorded poses with their original timing."""
    from deformus_ros.recording import RecordingError, read_recording
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = argparse.ArgumentParser(prog="deformus replay", description="Publish the poses of a recording "
                                     "on /probe/pose with their original timing (log times), for the live node.")
    parser.add_argument("bag", help="MCAP recording (deformus or any rosbag2 MCAP with PoseStamped)")
    parser.add_argument("--rate", type=float, default=1.0, help="speed factor (2 = twice as fast)")
    parser.add_argument("--topic", default="/probe/pose", help="topic to publish on")
    parser.add_argument("--bag-topic", default=None, help="topic to read from the bag (default: --topic)")
    parser.add_argument("--restamp", action="store_true",
                        help="set header.stamp to the publish time (for a node that saw later stamps)")
    parser.add_argument("--qos", choices=("reliable", "sensor_data"), default="reliable")
    parser.add_argument("--wait", type=float, default=10.0, metavar="S",
                        help="wait up to S seconds for a subscriber before starting")
    rclpy.init(args=["deformus_replay", *argv])
    try:
        args = parser.parse_args(rclpy.utilities.remove_ros_args(["deformus_replay", *argv])[1:])
        if not (args.rate > 0 and math.isfinite(args.rate)):
            parser.error(f"--rate: got {args.rate}, expected a positive number")
        bag_topic = args.bag_topic or args.topic
        try:
            rec = read_recording(args.bag, [bag_topic])
        except RecordingError as e:
            print(f"deformus replay: error: {e}", file=sys.stderr)
            return 2
        poses = [m for m in rec.messages if isinstance(m.msg, PoseStamped)]
        if not poses:
            print(f"deformus replay: error: {args.bag}: no geometry_msgs/PoseStamped on {bag_topic} "
                  f"(topics: {', '.join(sorted(rec.topics)) or 'none'})", file=sys.stderr)
            return 2
        if rec.truncated:
            print(f"deformus replay: warning: {args.bag}: {rec.problem}; replaying the {len(poses)} poses "
                  "before the cut", file=sys.stderr)
        return _replay(poses, args)
    finally:
        rclpy.try_shutdown()


def _replay(poses, args) -> int:
    node = rclpy.create_node("deformus_replay")
    qos = (QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE)
           if args.qos == "reliable" else qos_profile_sensor_data)
    pub = node.create_publisher(PoseStamped, args.topic, qos)
    log = node.get_logger()
    try:
        deadline = time.monotonic() + args.wait
        while pub.get_subscription_count() == 0 and time.monotonic() < deadline and rclpy.ok():
            time.sleep(0.02)
        if pub.get_subscription_count() == 0:
            log.warning(f"no subscriber on {args.topic} after {args.wait:g} s; publishing anyway")
        log.info(f"replaying {len(poses)} poses at {args.rate:g}x on {args.topic}")
        t0_log, t0 = poses[0].log_time_ns, time.monotonic()
        for item in poses:
            due = t0 + (item.log_time_ns - t0_log) * 1e-9 / args.rate
            while rclpy.ok() and (wait := due - time.monotonic()) > 0:
                time.sleep(min(wait, 0.1))
            if not rclpy.ok():
                log.info("interrupted")
                return 130
            if args.restamp:
                item.msg.header.stamp = node.get_clock().now().to_msg()
            pub.publish(item.msg)
        if args.qos == "reliable":
            pub.wait_for_all_acked(rclpy.duration.Duration(seconds=5.0))
        log.info(f"published {len(poses)} poses")
        return 0
    except (KeyboardInterrupt, ExternalShutdownException):
        return 130
    finally:
        node.destroy_node()


if __name__ == "__main__":
    sys.exit(main())
