"""The ROS 2 node `deformus_node`: probe poses in; B-mode images, probe wrench, markers, diagnostics out.

A thin adapter: `acceptance.PoseAcceptance` decides which poses are simulated, `scheduling.FrameScheduler`
runs them (off the executor: a first contact in a new area can take seconds), `markers` and `recording`
build the messages. This module holds the parameters, their runtime changes, the publishers, the scene
reload service, the diagnostics and the logs.
"""
from __future__ import annotations

import argparse
import contextlib
import copy
import difflib
import importlib
import json
import sys
import threading
import time
from typing import Callable

import numpy as np
import rclpy
import rclpy.utilities
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseStamped, WrenchStamped
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType,
                                SetParametersResult)
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

from .acceptance import PoseAcceptance, PoseRejected, transform_from_values
from .markers import frame_markers
from .paths import default_scene_path
from .pose import PoseError
from .recording import (McapRecorder, diagnostics_message, frame_diagnostics, geometry_values, image_geometry,
                        image_message, qos_yaml, recording_metadata, stamp_to_ns, wrench_message)
from .scene import PRESETS, Scene, SceneError, load_scene
from .scheduling import MODES, PREPARATION_STAGES, FrameScheduler, Job, Listener, period_status

POSE_QOS = ("auto", "sensor_data", "reliable")
IMAGE_QOS = ("reliable", "sensor_data")
EFFECT_CHOICES = ("auto", "on", "off")
# Images per second a 2-core machine serves in realtime mode (docs/bench-report.md), for the start-up log.
EXPECTED_RATE_HZ = {"preview": 13.0, "fast": 1.0, "reference": 0.25}
# Node parameters that set a scene value: name -> (scene section, key). Declared when the scene has the key.
SCENE_VALUES = {"dynamic_range_db": ("acquisition", "dynamic_range_dB"), "gain_db": ("acquisition", "gain_dB")}

SimulatorFactory = Callable[[Scene, str], object]

_S, _D, _I, _B = (ParameterType.PARAMETER_STRING, ParameterType.PARAMETER_DOUBLE,
                  ParameterType.PARAMETER_INTEGER, ParameterType.PARAMETER_BOOL)
_SA, _DA = ParameterType.PARAMETER_STRING_ARRAY, ParameterType.PARAMETER_DOUBLE_ARRAY


def _descriptor(description: str, kind: int, *, read_only: bool = True, low=None, high=None) -> ParameterDescriptor:
    d = ParameterDescriptor(description=description, type=kind, read_only=read_only)
    if kind == _D and low is not None:
        d.floating_point_range = [FloatingPointRange(from_value=float(low), to_value=float(high), step=0.0)]
    if kind == _I and low is not None:
        d.integer_range = [IntegerRange(from_value=int(low), to_value=int(high), step=1)]
    return d


# name -> (default, descriptor). Read-only ones shape what is built once (the subscription, the recording);
# the others can be changed at runtime (`ros2 param set`), validated, applied from the next frame.
PARAMETERS = {
    "scene": ("", _descriptor("scene YAML file ('' = the packaged vessel_phantom.yaml); a change rebuilds "
                              "the simulator", _S, read_only=False)),
    "scene_overrides": ([], _descriptor("key.path=value overrides applied to the scene; a change rebuilds",
                                        _SA, read_only=False)),
    "simulator": ("deformus_ros.pipeline:Simulator", _descriptor(
        "'module:callable' building the simulator as callable(scene, preset); replaceable for tests", _S)),
    "preset": ("", _descriptor(f"imaging preset {PRESETS}; '' = preview in realtime mode, the scene's in replay",
                               _S, read_only=False)),
    "tracker_to_phantom": ([], _descriptor("tracker->phantom transform [tx ty tz qw qx qy qz] (metres, unit "
                                           "quaternion); [] = the scene's", _DA, read_only=False)),
    "tracker_frame": ("tracker", _descriptor("frame_id of poses to transform with tracker_to_phantom", _S)),
    "phantom_frame": ("phantom", _descriptor("frame_id of poses already in the phantom frame; markers use it", _S)),
    "image_frame": ("us_probe", _descriptor("frame_id of images and of the wrench (the probe frame)", _S)),
    "mode": ("realtime", _descriptor("realtime: simulate the newest pose, drop (and count) the rest; "
                                     "replay: every pose, in order", _S)),
    "record": ("", _descriptor("MCAP file to record poses, images, wrench and diagnostics to ('' = off)", _S)),
    "pose_topic": ("/probe/pose", _descriptor("geometry_msgs/PoseStamped input", _S)),
    "image_topic": ("/us/bmode", _descriptor("sensor_msgs/Image (mono8) output", _S, read_only=False)),
    "wrench_topic": ("/probe/wrench", _descriptor("geometry_msgs/WrenchStamped: tissue on probe, probe frame",
                                                  _S, read_only=False)),
    "diagnostics_topic": ("/diagnostics", _descriptor("diagnostic_msgs/DiagnosticArray output", _S,
                                                      read_only=False)),
    "marker_topic": ("/us/markers", _descriptor("visualization_msgs/MarkerArray: probe and deformed vessel", _S,
                                                read_only=False)),
    "pose_qos": ("auto", _descriptor(f"pose subscription QoS {POSE_QOS}; auto = sensor_data (best effort, "
                                     "accepts any publisher) in realtime, reliable in replay", _S)),
    "image_qos": ("reliable", _descriptor(f"image/marker/wrench publisher QoS {IMAGE_QOS}", _S)),
    "pose_qos_depth": (1000, _descriptor("history depth of the pose subscription (a 1000-pose burst fits)", _I,
                                         low=1, high=100000)),
    "image_qos_depth": (10, _descriptor("history depth of the image, marker and wrench publishers", _I,
                                        low=1, high=1000)),
    "max_distance_m": (0.05, _descriptor("reject poses whose probe-face centre is farther than this from the "
                                         "phantom box", _D, read_only=False, low=0.0, high=10.0)),
    "diagnostics_period_s": (1.0, _descriptor("diagnostics and log-throttling period; also the recording's "
                                              "flush period", _D, read_only=False, low=0.05, high=3600.0)),
    "markers": (True, _descriptor("publish the probe and deformed-vessel markers", _B, read_only=False)),
    "pipeline": (True, _descriptor("two stages: the next pose's mechanics and scatterer motion overlap this "
                                   "pose's imaging", _B)),
    "live_view": (False, _descriptor("serve image, markers and wrench to Foxglove over a WebSocket (no ROS "
                                     "needed on the viewer's side; needs foxglove-sdk)", _B)),
    "live_view_host": ("127.0.0.1", _descriptor("address the live view listens on (localhost only by default)",
                                                _S)),
    "live_view_port": (8765, _descriptor("port of the live view (0 = any free port, see the start-up log)", _I,
                                         low=0, high=65535)),
}
OUTPUT_TOPICS = {"image_topic": Image, "marker_topic": MarkerArray, "wrench_topic": WrenchStamped,
                 "diagnostics_topic": DiagnosticArray}
# Runtime parameters whose change needs a new simulator (built while the current one keeps serving).
REBUILD = {"scene", "scene_overrides", "preset", *SCENE_VALUES, *(f"effects.{e}" for e in (
    "deformation", "friction", "fov_expansion", "elevation", "attenuation", "compounding"))}


def load_factory(spec: str) -> SimulatorFactory:
    """'package.module:callable' -> the callable (called as factory(scene, preset) off the executor)."""
    module, _, attr = spec.partition(":")
    if not module or not attr:
        raise ValueError(f"parameter simulator: got {spec!r}, expected 'package.module:callable'")
    try:
        return getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as e:
        raise ValueError(f"parameter simulator: {spec!r} cannot be loaded: {e}") from None


def _check_choice(name, value, choices):
    if value not in choices:
        raise ValueError(f"parameter {name}: got {value!r}, expected one of {list(choices)}")


class DeformusNode(Node):
    """`simulator_factory(scene, preset)` builds an object with `deform(pose)` and `render(deformation)`
    (and optionally `prepare()`); in-process tests pass a fake, otherwise the `simulator` parameter names it."""

    def __init__(self, *, simulator_factory: SimulatorFactory | None = None, node_name: str = "deformus",
                 **node_kwargs):
        super().__init__(node_name, **node_kwargs)
        p = {name: self._declare(name, default, descriptor) for name, (default, descriptor) in PARAMETERS.items()}
        _check_choice("mode", p["mode"], MODES)
        _check_choice("pose_qos", p["pose_qos"], POSE_QOS)
        _check_choice("image_qos", p["image_qos"], IMAGE_QOS)
        if p["preset"]:
            _check_choice("preset", p["preset"], PRESETS)
        self.mode = p["mode"]
        base = self._build_scene(p["scene"], p["scene_overrides"], {})
        self._scene_values: dict[str, object] = {}  # scene-value parameters the user set
        self._internal_writer: int | None = None  # the thread writing node-owned parameter values now
        self._declare_scene_values(base)
        self._check_unknown_overrides()
        scene = self._build_scene(p["scene"], p["scene_overrides"], self._scene_values) if self._scene_values else base
        self._frames = {"tracker": p["tracker_frame"], "phantom": p["phantom_frame"], "image": p["image_frame"]}
        transform = self._transform_parameter(p["tracker_to_phantom"])
        self._acceptance = PoseAcceptance(scene, p["tracker_frame"], p["phantom_frame"], transform,
                                          p["max_distance_m"])
        self._accept_lock = threading.Lock()
        self._markers_on = p["markers"]
        self._period_s = p["diagnostics_period_s"]

        depth = p["image_qos_depth"]
        reliable_in = p["pose_qos"] == "reliable" or (p["pose_qos"] == "auto" and self.mode == "replay")
        self._out_reliable = p["image_qos"] == "reliable"
        self._out_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=(
            ReliabilityPolicy.RELIABLE if self._out_reliable else ReliabilityPolicy.BEST_EFFORT))
        self._pub_lock = threading.Lock()
        self._topics = {name: p[name] for name in OUTPUT_TOPICS}
        self._publishers_by_name = {name: self._make_publisher(name, p[name]) for name in OUTPUT_TOPICS}

        self._lock = threading.Lock()
        self._internal_lock = threading.Lock()
        self._last_parameter_change = ""
        self._problems: dict[str, str] = {}  # reason (or 'failed') -> latest message
        self._logged: set[str] = set()  # reasons already logged this period
        self._suppressed: dict[str, int] = {}  # reason -> rejections not logged this period
        self._received = 0
        self._record_errors = 0
        self._closing = False
        self._last_frame: dict[str, str] = {}
        self._last_preparation = ""
        self._geometry: dict | None = None
        self._parameter_changes = 0
        self._period_counts: dict = {}
        self._period_start = time.monotonic()

        self.live_view = self._start_live_view(p) if p["live_view"] else None
        self.recorder = None
        if p["record"]:
            try:
                self.recorder = McapRecorder(p["record"], recording_metadata(
                    scene, self._preset_for(p["preset"], scene), self.mode, self._acceptance.tracker_to_phantom,
                    *self._frames.values()), flush_interval_s=self._period_s)
            except OSError as e:
                raise ValueError(f"parameter record: cannot write {p['record']!r}: {e.strerror or e}") from None
            self.recorder.set_qos(p["pose_topic"], qos_yaml("reliable", p["pose_qos_depth"]))
            for name in ("image_topic", "marker_topic", "wrench_topic"):
                self.recorder.set_qos(p[name], qos_yaml("reliable" if self._out_reliable else "best_effort", depth))
        self._factory = simulator_factory or load_factory(p["simulator"])
        self._preset_parameter = p["preset"]
        self._scheduler = FrameScheduler(Listener(self._on_frame, self._on_rejected, self._on_failed,
                                                  self._on_ready), mode=self.mode, two_stage=p["pipeline"])
        self._rebuild(scene, p["preset"])
        pose_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=p["pose_qos_depth"], reliability=(
            ReliabilityPolicy.RELIABLE if reliable_in else ReliabilityPolicy.BEST_EFFORT))
        self._pose_topic = p["pose_topic"]
        self._pose_sub = self.create_subscription(PoseStamped, p["pose_topic"], self._on_pose, pose_qos)
        self._timer = self.create_timer(self._period_s, self._on_timer)
        self._reload_service = self.create_service(Trigger, "~/reload_scene", self._on_reload)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        preset = self._preset_for(p["preset"], scene)
        self.get_logger().info(
            f"preset {preset}{' (realtime default)' if not p['preset'] and self.mode == 'realtime' else ''}, "
            f"mode {self.mode}, scene {scene.name} ({scene.source}, {scene.content_hash}); expected "
            f"{self._expected_rate(preset)}; poses from {p['pose_topic']} in frame {p['tracker_frame']!r} "
            f"or {p['phantom_frame']!r}, images on {self._topics['image_topic']}, wrench on "
            f"{self._topics['wrench_topic']}" + (f", recording to {p['record']}" if self.recorder else "")
            + (f", live view on {self.live_view.url} (Foxglove: Open connection -> Foxglove WebSocket)"
               if self.live_view else ""))

    # ----------------------------------------------------------------------------------------- set-up
    def _declare(self, name: str, default, descriptor: ParameterDescriptor):
        descriptor = copy.deepcopy(descriptor)  # rclpy keeps (and fills in) the object it is given
        if default == []:
            # An empty list carries no element type, and a parameter declared by type alone has no value,
            # which empties every GetParameters reply that names it (full dumps): give it a typed [].
            value = self.declare_parameter(name, Parameter.Type(descriptor.type), descriptor).value
            if value is None:
                self.set_parameters([Parameter(name, Parameter.Type(descriptor.type), [])])
                value = []
            return list(value)
        return self.declare_parameter(name, default, descriptor).value

    def _declare_scene_values(self, scene: Scene) -> None:
        resolved = json.loads(scene.resolved)
        for name, (section, key) in SCENE_VALUES.items():
            if key in resolved.get(section, {}):
                self._declare_scene_value(name, float(resolved[section][key]), _D,
                                          f"{section}.{key} of the scene; a change rebuilds the simulator")
        for effect, choice in scene.effects.items():
            self._declare_scene_value(f"effects.{effect}", choice, _S,
                                      f"effect {effect}: {'|'.join(EFFECT_CHOICES)} (overrides the scene's)")

    def _declare_scene_value(self, name: str, scene_value, kind: int, description: str) -> None:
        overridden = name in self._parameter_overrides
        value = self.declare_parameter(name, scene_value, _descriptor(description, kind, read_only=False)).value
        if overridden:
            self._scene_values[name] = value

    def _show_scene_values(self, scene: Scene) -> None:
        """Scene-value parameters the user did not set show the serving scene's values (after a reload)."""
        resolved = json.loads(scene.resolved)
        current = {name: float(resolved[section][key]) for name, (section, key) in SCENE_VALUES.items()
                   if key in resolved.get(section, {})}
        current.update({f"effects.{effect}": choice for effect, choice in scene.effects.items()})
        stale = [Parameter(name, value=value) for name, value in current.items()
                 if name not in self._scene_values and self.has_parameter(name)
                 and self.get_parameter(name).value != value]
        if stale:
            with self._internal_writes():
                self.set_parameters(stale)

    def _check_unknown_overrides(self) -> None:
        """rclpy ignores an override of a parameter that is never declared: a typo would go unnoticed."""
        declared = set(self._parameters)
        unknown = sorted(n for n in self._parameter_overrides
                         if n not in declared and not n.startswith("qos_overrides."))
        if unknown:
            hints = [f"{n!r}" + (f" (did you mean {close[0]!r}?)" if (close := difflib.get_close_matches(
                n, declared, 1)) else "") for n in unknown]
            raise ValueError(f"unknown parameter {', '.join(hints)}; parameters: {', '.join(sorted(declared))}")

    @staticmethod
    def _build_scene(path: str, overrides, scene_values: dict) -> Scene:
        """The scene file with `scene_overrides`, then the scene-value parameters the user set."""
        values = [f"{'.'.join(SCENE_VALUES[k])}={v}" if k in SCENE_VALUES else f"{k}={v}"
                  for k, v in scene_values.items()]
        return load_scene(path or default_scene_path(), [*(o for o in overrides if o), *values])

    def _transform_parameter(self, values):
        if not len(values):
            return None
        try:
            return transform_from_values(values, "parameter tracker_to_phantom")
        except PoseError as e:
            raise ValueError(str(e)) from None

    def _start_live_view(self, p: dict):
        try:
            from .live_view import LiveView
        except ImportError as e:
            raise ValueError(f"parameter live_view: needs the Foxglove SDK (pip install foxglove-sdk): {e}") from None
        try:
            return LiveView(p["live_view_host"], p["live_view_port"], p["image_frame"], p["phantom_frame"])
        except (RuntimeError, OSError, ValueError) as e:
            raise ValueError(f"parameter live_view_port: cannot serve on {p['live_view_host']}:"
                             f"{p['live_view_port']}: {e}") from None

    def _preset_for(self, parameter: str, scene: Scene) -> str:
        return parameter or ("preview" if self.mode == "realtime" else scene.acquisition.preset)

    def _expected_rate(self, preset: str) -> str:
        if self.mode == "replay":
            return f"every pose, about {1 / EXPECTED_RATE_HZ[preset]:.2g} s each ({preset}, 2 cores)"
        return f"about {EXPECTED_RATE_HZ[preset]:g} images/s ({preset}, 2 cores), the newest pose each"

    def _make_publisher(self, name: str, topic: str):
        qos = 10 if name == "diagnostics_topic" else self._out_qos
        return self.create_publisher(OUTPUT_TOPICS[name], topic, qos)

    def _rebuild(self, scene: Scene, preset_parameter: str) -> None:
        preset = self._preset_for(preset_parameter, scene)
        factory = self._factory
        self._scheduler.replace_simulator(lambda: factory(scene, preset), {"scene": scene, "preset": preset})

    # ----------------------------------------------------------------------------------------- parameters
    def _on_set_parameters(self, params: list[Parameter]) -> SetParametersResult:
        """Validate every change first; apply them only if all are valid."""
        values = {p.name: p.value for p in params}
        if self._internal_writer == threading.get_ident():
            return SetParametersResult(successful=True)
        if any(name.startswith("image.") for name in values):
            return SetParametersResult(successful=False, reason="image.* describe the published images: read-only")
        try:
            if "preset" in values and values["preset"]:
                _check_choice("preset", values["preset"], PRESETS)
            for name, value in values.items():
                if name.startswith("effects."):
                    _check_choice(name, value, EFFECT_CHOICES)
                if name in OUTPUT_TOPICS and not value.startswith("/"):
                    raise ValueError(f"parameter {name}: got {value!r}, expected an absolute topic name")
            transform = (self._transform_parameter(values["tracker_to_phantom"])
                         if "tracker_to_phantom" in values else self._acceptance.transform)
            scene = None
            if REBUILD & set(values):
                scene = self._build_scene(values.get("scene", self.get_parameter("scene").value),
                                          values.get("scene_overrides", self.get_parameter("scene_overrides").value),
                                          {**self._scene_values, **{k: v for k, v in values.items()
                                                                    if k in SCENE_VALUES or k.startswith("effects.")}})
        except (ValueError, SceneError) as e:
            return SetParametersResult(successful=False, reason=str(e))
        for name, value in values.items():
            if name in SCENE_VALUES or name.startswith("effects."):
                self._scene_values[name] = value
            elif name in OUTPUT_TOPICS:
                self._rename_topic(name, value)
            elif name == "markers":
                self._markers_on = value
            elif name == "diagnostics_period_s":
                self._period_s = value
                self._timer.cancel()
                self.destroy_timer(self._timer)
                self._timer = self.create_timer(value, self._on_timer)
        with self._accept_lock:
            self._acceptance.transform = transform
            if "max_distance_m" in values:
                self._acceptance.max_distance_m = values["max_distance_m"]
        if scene is not None:
            self._preset_parameter = values.get("preset", self._preset_parameter)
            self._rebuild(scene, self._preset_parameter)
        self._note_parameter_change(values)
        return SetParametersResult(successful=True)

    @contextlib.contextmanager
    def _internal_writes(self):
        """Parameter writes by the node itself (this thread, while inside) skip validation and bookkeeping."""
        with self._internal_lock:
            self._internal_writer = threading.get_ident()
            try:
                yield
            finally:
                self._internal_writer = None

    def _rename_topic(self, name: str, topic: str) -> None:
        new = self._make_publisher(name, topic)
        with self._pub_lock:
            old, self._publishers_by_name[name] = self._publishers_by_name[name], new
            self._topics[name] = topic
        if self.recorder is not None and name != "diagnostics_topic":
            self.recorder.set_qos(topic, qos_yaml("reliable" if self._out_reliable else "best_effort",
                                                  self._out_qos.depth))
        self.destroy_publisher(old)

    def _note_parameter_change(self, values: dict) -> None:
        # array parameters arrive as array.array: plain lists for the log and the JSON record
        plain = {k: v if isinstance(v, (str, bool, int, float)) else list(v) for k, v in values.items()}
        text = ", ".join(f"{k}={v!r}" for k, v in plain.items())
        self._parameter_changes += 1
        self._last_parameter_change = text
        self.get_logger().info(f"parameters changed: {text} (from the next frame)")
        if self.recorder is not None:
            self.recorder.add_metadata(f"parameter_change.{self._parameter_changes}", {
                "unix_ns": time.time_ns(), **{k: json.dumps(v) for k, v in plain.items()}})

    def _on_reload(self, request, response):
        """Re-read the scene file (and the overrides); the current simulator serves until the new one is ready."""
        try:
            scene = self._build_scene(self.get_parameter("scene").value, self.get_parameter("scene_overrides").value,
                                      self._scene_values)
        except SceneError as e:
            response.success, response.message = False, str(e)
            self.get_logger().error(f"scene reload refused: {e}")
            return response
        self._rebuild(scene, self._preset_parameter)
        response.success = True
        response.message = (f"rebuilding for scene {scene.name} ({scene.content_hash}); the current simulator "
                            "serves until it is ready")
        self.get_logger().info(response.message)
        return response

    # ----------------------------------------------------------------------------------------- input
    def _on_pose(self, msg: PoseStamped) -> None:
        received = time.monotonic_ns()
        self._received += 1
        if self.recorder is not None:
            self._record(self._pose_topic, msg)
        p, q = msg.pose.position, msg.pose.orientation
        stamp = stamp_to_ns(msg.header.stamp)
        try:
            with self._accept_lock:
                pose = self._acceptance.accept(stamp, msg.header.frame_id, (p.x, p.y, p.z), (q.w, q.x, q.y, q.z))
        except PoseRejected as e:
            self._scheduler.count_rejection(e.reason)
            self._on_rejected(e.reason, str(e))
            return
        self._scheduler.submit(Job(pose, stamp, received, msg.header.stamp))

    def _on_rejected(self, reason: str, text: str) -> None:
        """One log line per reason per period; the rest are counted and summarised at the period's end."""
        with self._lock:
            self._problems[reason] = text
            first = reason not in self._logged
            if first:
                self._logged.add(reason)
            else:
                self._suppressed[reason] = self._suppressed.get(reason, 0) + 1
        if first:
            self.get_logger().warning(f"pose rejected ({reason}): {text}")

    def _on_failed(self, kind: str, message: str, trace: str) -> None:
        key = "build" if kind == "build" else "failed"
        with self._lock:
            self._problems[key] = message
            first = key not in self._logged
            self._logged.add(key)
            if not first:
                self._suppressed[key] = self._suppressed.get(key, 0) + 1
        if first:
            self.get_logger().error(f"{message}\n{trace}")

    def _on_ready(self, settings: dict, seconds: dict) -> None:
        scene = settings["scene"]
        with self._accept_lock:
            self._acceptance.scene = scene
        self._show_scene_values(scene)
        prepared = ", ".join(f"{k} {v:.2f} s" for k, v in seconds.items())
        self.get_logger().info(f"simulator ready: preset {settings['preset']}, scene {scene.name} "
                               f"({scene.content_hash})" + (f"; prepared: {prepared}" if prepared else ""))

    def _record(self, topic: str, msg) -> None:
        try:
            self.recorder.write(topic, msg, self.get_clock().now().nanoseconds)
        except Exception as e:  # a full disk must not stop the simulation
            self._problems["record"] = f"recording {topic} to {self.recorder.path} failed: {e}"
            self._record_errors += 1
            self.get_logger().error(self._problems["record"], throttle_duration_sec=5.0)

    # ----------------------------------------------------------------------------------------- output
    def _on_frame(self, job: Job, frame, compute_s: float, settings: dict) -> None:
        """Called on a scheduler thread for every frame that passed its checks."""
        geometry = image_geometry(frame)
        if geometry != self._geometry:
            self._declare_geometry(geometry)
        image = image_message(frame, job.context, self._frames["image"])
        wrench = wrench_message(frame, job.context, self._frames["image"])
        markers = frame_markers(settings["scene"], frame, job.context, self._frames["phantom"]) \
            if self._markers_on else None
        preparation = {k: v for k, v in frame.stage_seconds.items() if k in PREPARATION_STAGES}
        values = self._frame_values(frame, compute_s, job, settings)
        with self._lock:  # before publishing: a subscriber that got the image finds its diagnostics
            self._last_frame = values
            if preparation:
                self._last_preparation = ", ".join(f"{k} {v:.2f} s" for k, v in preparation.items())
        with self._pub_lock:  # a renamed topic's old publisher is destroyed only outside this lock
            if self.recorder is not None:  # before publishing: what anyone received is on disk
                self._record(self._topics["image_topic"], image)
                self._record(self._topics["wrench_topic"], wrench)
                if markers is not None:
                    self._record(self._topics["marker_topic"], markers)
            self._publish(self._publishers_by_name["image_topic"], image)
            self._publish(self._publishers_by_name["wrench_topic"], wrench)
            if markers is not None:
                self._publish(self._publishers_by_name["marker_topic"], markers)
        if self.live_view is not None:
            self.live_view.publish(settings["scene"], frame, job.stamp_ns)
        if preparation:
            self.get_logger().info(f"the frame at stamp {job.stamp_ns * 1e-9:.3f} s prepared the mechanics "
                                   f"first ({self._last_preparation})")

    def _declare_geometry(self, geometry: dict) -> None:
        """Pixel grid as read-only parameters `image.*` (declared before the first image goes out)."""
        doc = {"image.width": "columns (lateral, probe x)", "image.height": "rows (depth, probe z)",
               "image.pixel_spacing_m": "[lateral, depth] distance between pixel centres, metres",
               "image.origin_m": f"[x, z] of the centre of pixel (row 0, column 0) in {self._frames['image']}, "
                                 "metres; x grows with the column, z (depth) with the row"}
        with self._internal_writes():  # requests from outside are refused
            for name, value in geometry.items():
                if self.has_parameter(name):  # a reloaded scene with another crop or pixel size
                    self.set_parameters([Parameter(name, value=value)])
                else:
                    kind = _I if isinstance(value, int) else _DA
                    self.declare_parameter(name, value, ParameterDescriptor(description=doc[name], type=kind))
        self._geometry = geometry
        if self.recorder is not None:
            self.recorder.add_metadata("image_geometry", {**geometry, "frame_id": self._frames["image"]})

    def _frame_values(self, frame, compute_s: float, job: Job, settings: dict) -> dict[str, str]:
        scene = settings["scene"]
        values = {**frame_diagnostics(frame), "compute_s": f"{compute_s:.6f}",
                  "latency_s": f"{(time.monotonic_ns() - job.received_ns) * 1e-9:.6f}",
                  "frame_stamp_s": f"{job.stamp_ns * 1e-9:.9f}",
                  "frame.preset": settings["preset"], "frame.scene": f"{scene.name} ({scene.content_hash})",
                  "frame.dynamic_range_db": f"{scene.acquisition.dynamic_range_db:g}"}
        effects = getattr(frame, "effects", None)
        if effects is not None:
            values["effects"] = ",".join(k for k, v in vars(effects).items() if v)
        return values

    def _on_timer(self) -> None:
        msg = self.diagnostics()
        self._publish_diagnostics(msg)
        with self._lock:
            suppressed, self._suppressed = self._suppressed, {}
            self._logged = set()
            problems = dict(self._problems)
        for reason, n in sorted(suppressed.items()):
            what = {"failed": "frames failed", "build": "simulator builds failed"}.get(reason,
                                                                                  f"poses rejected ({reason})")
            log = self.get_logger().warning if reason not in ("failed", "build") else self.get_logger().error
            log(f"{n} more {what} in the last {self._period_s:g} s; latest: {problems.get(reason, '')}")
        self._period_counts = self._scheduler.snapshot()["counts"]
        self._period_start = time.monotonic()
        if self.recorder is not None:
            self.recorder.flush()  # bounds what a SIGKILL can lose to one period

    def diagnostics(self) -> DiagnosticArray:
        """The status now: levels and message from the current period, counts since the start."""
        snap = self._scheduler.snapshot()
        counts = snap["counts"]
        with self._lock:
            frame_values, problems, preparation = dict(self._last_frame), dict(self._problems), self._last_preparation
        elapsed = max(time.monotonic() - self._period_start, 1e-3)
        status = period_status(snap["state"], counts, self._period_counts, elapsed, self.mode, problems,
                               building=snap["building"], mechanics_busy_s=snap["mechanics_busy_s"])
        serving = self._scheduler.settings
        scene = serving.get("scene", self._acceptance.scene)
        period = {k: counts.get(k, 0) - self._period_counts.get(k, 0) for k in ("published", "accepted", "dropped")}
        values = {"state": snap["state"], "mode": self.mode,
                  "preset": serving.get("preset", self._preset_for(self._preset_parameter, scene)),
                  "scene": f"{scene.name} ({scene.content_hash})", "building": str(snap["building"]).lower(),
                  "queued": str(snap["queued"]), "poses_received": str(self._received)}
        for key in ("accepted", "dropped"):
            values[f"poses_{key}"] = str(counts.get(key, 0))
        for key in ("published", "failed"):
            values[f"frames_{key}"] = str(counts.get(key, 0))
        values["record_errors"] = str(self._record_errors)
        values["image_rate_hz"] = f"{period['published'] / elapsed:.3f}"
        values["drop_rate"] = f"{period['dropped'] / period['accepted']:.4f}" if period["accepted"] else "0"
        values["drop_rate_total"] = (f"{counts.get('dropped', 0) / counts['accepted']:.4f}"
                                     if counts.get("accepted") else "0")
        for key, n in sorted(counts.items()):
            if key.startswith("rejected."):
                values[key] = str(n)
        latencies = np.asarray(snap["latencies_s"])
        if len(latencies):
            values["latency_p50_s"] = f"{np.percentile(latencies, 50):.6f}"
            values["latency_p95_s"] = f"{np.percentile(latencies, 95):.6f}"
        if snap["mechanics_busy_s"] is not None:
            values["mechanics_busy_s"] = f"{snap['mechanics_busy_s']:.3f}"
        if preparation:
            values["last_preparation"] = preparation
        values["parameter_changes"] = str(self._parameter_changes)
        if self._last_parameter_change:
            values["last_parameter_change"] = self._last_parameter_change
        values.update(frame_values)
        if self._geometry is not None:
            values.update(geometry_values(self._geometry))
        level = {"OK": DiagnosticStatus.OK, "WARN": DiagnosticStatus.WARN, "ERROR": DiagnosticStatus.ERROR}
        msg = diagnostics_message(self.get_clock().now().to_msg(), None, rejected=counts.get("rejected", 0),
                                  values=values, level=level[status.level],
                                  name=f"{self.get_name()}: ultrasound simulation")
        msg.status[0].message = status.message
        return msg

    def _publish_diagnostics(self, msg: DiagnosticArray) -> None:
        with self._pub_lock:
            if self.recorder is not None:
                self._record(self._topics["diagnostics_topic"], msg)
            self._publish(self._publishers_by_name["diagnostics_topic"], msg)

    def _publish(self, publisher, msg) -> None:
        try:
            publisher.publish(msg)
        except Exception:
            if self.context.ok() and not self._closing:
                raise
            # after shutdown (SIGINT/SIGTERM) or while the node is destroyed, a message in flight (the last
            # frame, a timer's diagnostics) is recorded but cannot be published

    @property
    def state(self) -> str:
        """starting | running | failed"""
        return self._scheduler.state

    def wait_idle(self, timeout_s: float = 30.0) -> bool:
        """True once every accepted pose has been simulated or refused (nothing queued or in flight)."""
        return self._scheduler.wait_idle(timeout_s)

    # ----------------------------------------------------------------------------------------- shutdown
    def summary(self) -> str:
        counts = self._scheduler.snapshot()["counts"]
        rejected = ", ".join(f"{k.split('.', 1)[1]} {n}" for k, n in sorted(counts.items())
                             if k.startswith("rejected."))
        return (f"{self._received} poses received, {counts.get('published', 0)} frames published, "
                f"{counts.get('dropped', 0)} dropped, {counts.get('rejected', 0)} rejected"
                + (f" ({rejected})" if rejected else "") + f", {counts.get('failed', 0)} failed")

    def close(self, timeout_s: float = 30.0) -> None:
        """Stop the scheduler (the frame in flight is finished and published), then close the recording."""
        self._closing = True
        self._timer.cancel()  # no periodic diagnostics on publishers that are about to go
        for name in self._scheduler.close(timeout_s):
            self.get_logger().warning(f"{name}: the frame in flight did not finish within {timeout_s:g} s")
        if self.recorder is not None and not self.recorder.closed:
            self._publish_diagnostics(self.diagnostics())
            self.recorder.close()
        if self.live_view is not None:
            self.live_view.close()
            self.live_view = None

    def destroy_node(self):
        self.close()
        return super().destroy_node()


# --------------------------------------------------------------------------------------------- entry point
def _node_arguments(argv: list[str]) -> list[Parameter]:
    parser = argparse.ArgumentParser(
        prog="deformus_node", description="Ultrasound simulation node: /probe/pose in, /us/bmode and "
        "/probe/wrench out. Every parameter can also be set with --ros-args -p name:=value.")
    parser.add_argument("--scene", help="scene YAML file")
    parser.add_argument("--preset", choices=PRESETS)
    parser.add_argument("--mode", choices=MODES)
    parser.add_argument("--record", metavar="OUT.mcap", help="record poses, images, wrench and diagnostics")
    args = parser.parse_args(argv)
    return [Parameter(name, value=getattr(args, name)) for name in ("scene", "preset", "mode", "record")
            if getattr(args, name) is not None]


def main(argv: list[str] | None = None) -> int:
    """`deformus_node [--scene S] [--preset P] [--mode M] [--record F] [--ros-args ...]`. Exit status 0 after
    SIGINT/SIGTERM (with a summary), 2 for a bad parameter, scene file or record path."""
    argv = sys.argv[1:] if argv is None else list(argv)
    rclpy.init(args=["deformus_node", *argv])  # installs SIGINT/SIGTERM handlers that shut the context down
    try:
        overrides = _node_arguments(rclpy.utilities.remove_ros_args(["deformus_node", *argv])[1:])
        try:
            node = DeformusNode(parameter_overrides=overrides)
        except (ValueError, SceneError, OSError, ParameterException) as e:
            print(f"deformus_node: error: {e}", file=sys.stderr)
            return 2
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        try:
            executor.spin()
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        finally:
            executor.remove_node(node)
            node.close()  # the frame in flight is finished and recorded first
            node.get_logger().info(f"stopped: {node.summary()}")
            node.destroy_node()
        return 0
    finally:
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())
