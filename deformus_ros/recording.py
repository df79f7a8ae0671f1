"""rosbag2-compatible MCAP recording and reading (poses in, images out, diagnostics).

What makes a file `ros2 bag play`-, Foxglove-, rosbags- and mcap_ros2-readable: profile `ros2`, schema
names `pkg/msg/Type` with encoding `ros2msg` (the .msg text followed by every dependency under
`MSG: pkg/Type` separators), message encoding `cdr`, `offered_qos_profiles` channel metadata, a
Statistics record in the summary and a `rosbag2` metadata record that says which metadata version the QoS
YAML follows (rosbag2 falls back to version 8, integer enums, without it).

Crash safety: chunks are closed after `chunk_size` bytes or `flush_interval_s`, and every closed chunk is
handed to the OS at once, so after SIGKILL the file holds a valid prefix of everything up to the last flush.
Such a file has no summary or footer; `read_recording` recovers that prefix, `recover` rewrites it as a
complete MCAP.
"""
from __future__ import annotations

import importlib
import io
import os
import struct
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, NamedTuple

import numpy as np
import yaml
from mcap.exceptions import EndOfFile, McapError
from mcap.records import Channel, Chunk, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer
from rclpy.serialization import deserialize_message, serialize_message

from deformus_ros import __version__

MCAP_MAGIC = b"\x89MCAP0\r\n"
SEPARATOR = "=" * 80
_PRIMITIVES = {"bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16", "int32",
               "uint32", "int64", "uint64", "string", "wstring"}
_INFINITE = {"sec": 9223372036, "nsec": 854775807}  # RMW_DURATION_INFINITE as rosbag2 writes it


class RecordingError(ValueError):
    """An MCAP file that cannot be read as a deformus/rosbag2 recording; the message names the file."""


# --------------------------------------------------------------------------------------------- schemas
def type_name(msg_or_type) -> str:
    """'sensor_msgs/msg/Image' for an rclpy message instance or class."""
    cls = msg_or_type if isinstance(msg_or_type, type) else type(msg_or_type)
    package = cls.__module__.split(".")[0]
    return f"{package}/msg/{cls.__name__}"


def _msg_file(package: str, name: str) -> Path:
    prefixes = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p] + [sys.prefix]
    for prefix in prefixes:
        candidate = Path(prefix) / "share" / package / "msg" / f"{name}.msg"
        if candidate.is_file():
            return candidate
    raise RecordingError(f"message definition {package}/msg/{name}.msg not found under share/ of "
                         f"{prefixes} (is AMENT_PREFIX_PATH set?)")


def _dependencies(package: str, text: str) -> list[tuple[str, str]]:
    deps = []
    for line in text.splitlines():
        tokens = line.split("#", 1)[0].split()
        if len(tokens) < 2 or "=" in tokens[1]:  # blank, comment or constant (`int32 CUBE=1`)
            continue
        base = tokens[0].split("[", 1)[0].split("<=", 1)[0]
        if base in _PRIMITIVES:
            continue
        parts = base.split("/")
        if len(parts) == 1:
            deps.append(("std_msgs", "Header") if base == "Header" else (package, base))
        else:
            deps.append((parts[0], parts[-1]))
    return deps


def message_definition(msg_type) -> str:
    """The ros2msg schema text rosbag2 stores: the type's .msg file, then each dependency once (depth
    first), each after a line of '=' and `MSG: pkg/Type`."""
    package, _, name = type_name(msg_type).split("/")
    main = _msg_file(package, name).read_text()
    seen: set[tuple[str, str]] = set()
    parts = [main.rstrip("\n")]

    def visit(pkg: str, text: str):
        for dep in _dependencies(pkg, text):
            if dep in seen:
                continue
            seen.add(dep)
            dep_text = _msg_file(*dep).read_text()
            parts.append(f"{SEPARATOR}\nMSG: {dep[0]}/{dep[1]}\n{dep_text.rstrip()}")
            visit(dep[0], dep_text)

    visit(package, main)
    return "\n".join(parts) + "\n"


def qos_yaml(reliability: str = "reliable", depth: int = 10, durability: str = "volatile") -> str:
    """`offered_qos_profiles` channel metadata in rosbag2's metadata-version-9 form (policy names)."""
    profile = {"history": "keep_last", "depth": depth, "reliability": reliability, "durability": durability,
               "deadline": dict(_INFINITE), "lifespan": dict(_INFINITE), "liveliness": "automatic",
               "liveliness_lease_duration": dict(_INFINITE), "avoid_ros_namespace_conventions": False}
    return yaml.safe_dump([profile], sort_keys=False)


# --------------------------------------------------------------------------------------------- writer
@dataclass
class _ChannelInfo:
    channel_id: int
    type_name: str
    qos: str
    count: int = 0


class McapRecorder:
    """Thread-safe rosbag2-compatible MCAP writer. Schemas and channels are registered lazily from the
    first message written on a topic.

    `metadata`: plain values go into a `deformus` metadata record (with the package version); a value that
    is itself a dict becomes a metadata record of that name. Values are written as strings. `qos` maps a
    topic to the QoS YAML stored as its `offered_qos_profiles` (default: reliable, keep_last 10).
    """

    def __init__(self, path: str | Path, metadata: dict | None = None, *, qos: dict[str, str] | None = None,
                 chunk_size: int = 256 * 1024, flush_interval_s: float = 0.5):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.NONE)
        self._writer.start(profile="ros2", library=f"deformus_ros {__version__}")
        flat = {k: v for k, v in (metadata or {}).items() if not isinstance(v, dict)}
        self._writer.add_metadata("deformus", {"deformus_ros_version": __version__,
                                               **{str(k): str(v) for k, v in flat.items()}})
        for name, record in (metadata or {}).items():
            if isinstance(record, dict):
                self._writer.add_metadata(str(name), {str(k): str(v) for k, v in record.items()})
        self._file.flush()
        self._qos = dict(qos or {})
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, _ChannelInfo] = {}
        self._lock = threading.Lock()
        self._flush_interval_s = flush_interval_s
        self._last_flush = time.monotonic()
        self._dirty = False
        self._first_ns: int | None = None
        self._last_ns = 0
        self.closed = False

    def __enter__(self) -> "McapRecorder":
        return self

    def __exit__(self, *exc):
        self.close()

    def set_qos(self, topic: str, qos: str) -> None:
        """QoS YAML to store for `topic` when its channel is registered (its first message)."""
        with self._lock:
            self._qos[topic] = qos

    def write(self, topic: str, msg: Any, log_time_ns: int, publish_time_ns: int | None = None) -> None:
        self.write_serialized(topic, type_name(msg), serialize_message(msg), log_time_ns, publish_time_ns,
                              schema=lambda: message_definition(type(msg)))

    def write_serialized(self, topic: str, msg_type: str, data: bytes, log_time_ns: int,
                         publish_time_ns: int | None = None, *, schema=None, qos: str | None = None) -> None:
        """Write CDR bytes; `schema` (text or a callable giving it) is needed the first time a type is seen."""
        with self._lock:
            if self.closed:
                raise RecordingError(f"{self.path}: write to {topic} after close")
            info = self._channels.get(topic) or self._register(topic, msg_type, schema, qos)
            if info.type_name != msg_type:
                raise RecordingError(f"{self.path}: topic {topic} was recorded as {info.type_name}, "
                                     f"got a {msg_type}")
            self._writer.add_message(info.channel_id, log_time=int(log_time_ns), data=data,
                                     publish_time=int(publish_time_ns if publish_time_ns is not None
                                                      else log_time_ns), sequence=info.count)
            info.count += 1
            self._first_ns = log_time_ns if self._first_ns is None else min(self._first_ns, log_time_ns)
            self._last_ns = max(self._last_ns, log_time_ns)
            self._dirty = True
            if time.monotonic() - self._last_flush >= self._flush_interval_s:
                self._flush_locked()

    def add_metadata(self, name: str, data: dict) -> None:
        with self._lock:
            if not self.closed:
                self._writer.add_metadata(name, {str(k): str(v) for k, v in data.items()})
                self._file.flush()

    def flush(self) -> None:
        """Close the open chunk and hand it to the OS (a SIGKILL after this loses nothing written)."""
        with self._lock:
            if not self.closed and self._dirty:
                self._flush_locked()

    def _flush_locked(self):
        # mcap's Writer only closes a chunk when it is full or at finish(); its chunk finaliser is private
        # (name-mangled) in mcap 1.6, which requirements.txt pins.
        self._writer._Writer__finalize_chunk()
        self._file.flush()
        self._last_flush = time.monotonic()
        self._dirty = False

    def _register(self, topic: str, msg_type: str, schema, qos: str | None) -> _ChannelInfo:
        if msg_type not in self._schemas:
            if schema is None:
                raise RecordingError(f"{self.path}: no schema given for the first {msg_type} ({topic})")
            text = schema() if callable(schema) else schema
            self._schemas[msg_type] = self._writer.register_schema(
                name=msg_type, encoding="ros2msg", data=text.encode() if isinstance(text, str) else text)
        qos = qos or self._qos.get(topic) or qos_yaml()
        channel_id = self._writer.register_channel(topic=topic, message_encoding="cdr",
                                                   schema_id=self._schemas[msg_type],
                                                   metadata={"offered_qos_profiles": qos})
        info = self._channels[topic] = _ChannelInfo(channel_id, msg_type, qos)
        return info

    def close(self) -> None:
        with self._lock:
            if self.closed:
                return
            self.closed = True
            self._writer.add_metadata("rosbag2", {"serialized_metadata": self._bag_metadata(),
                                                  "ROS_DISTRO": "jazzy"})
            self._writer.finish()
            self._file.close()

    def _bag_metadata(self) -> str:
        start = self._first_ns or 0
        duration = max(0, self._last_ns - start)
        count = sum(c.count for c in self._channels.values())
        info = {
            "version": 9, "storage_identifier": "mcap", "relative_file_paths": [self.path.name],
            "duration": {"nanoseconds": duration}, "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": count,
            "topics_with_message_count": [
                {"topic_metadata": {"name": topic, "type": c.type_name, "serialization_format": "cdr",
                                    "offered_qos_profiles": yaml.safe_load(c.qos), "type_description_hash": ""},
                 "message_count": c.count} for topic, c in self._channels.items()],
            "compression_format": "", "compression_mode": "",
            "files": [{"path": self.path.name, "starting_time": {"nanoseconds_since_epoch": start},
                       "duration": {"nanoseconds": duration}, "message_count": count}],
            "custom_data": None, "ros_distro": "jazzy",
        }
        return yaml.safe_dump(info, sort_keys=False)


# --------------------------------------------------------------------------------------------- messages
def stamp_message(stamp_ns: int):
    """builtin_interfaces/Time of an integer time in ns."""
    from builtin_interfaces.msg import Time
    return Time(sec=int(stamp_ns // 1_000_000_000), nanosec=int(stamp_ns % 1_000_000_000))


def stamp_to_ns(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def image_message(frame, stamp, frame_id: str = "us_probe"):
    """sensor_msgs/Image (mono8) of a Frame's B-mode; `stamp` is a builtin_interfaces/Time or int ns."""
    from sensor_msgs.msg import Image
    bmode = np.ascontiguousarray(frame.bmode, dtype=np.uint8)
    if bmode.ndim != 2:
        raise ValueError(f"frame.bmode: got shape {bmode.shape}, expected (rows, columns)")
    msg = Image()
    msg.header.stamp = stamp_message(stamp) if isinstance(stamp, (int, np.integer)) else stamp
    msg.header.frame_id = frame_id
    msg.height, msg.width = (int(n) for n in bmode.shape)
    msg.encoding = "mono8"
    msg.is_bigendian = 0
    msg.step = msg.width
    msg.data = bmode.tobytes()  # assigning the array itself is ~500x slower
    return msg


def probe_wrench(frame) -> tuple[np.ndarray, np.ndarray]:
    """(force N, torque N m) that the tissue exerts on the probe, in the probe frame, the torque about the
    probe-face centre: what a wrist force/torque sensor at the face would read. Zero out of contact.

    The frame holds the probe's force on the tissue and its torque about the face centre, in the phantom
    frame; the tissue's reaction is their negative, and R^T (R's columns = probe axes) expresses it in the
    probe frame."""
    rotation = np.asarray(frame.pose.rotation, dtype=float)
    force = frame.contact_force_n
    torque = getattr(frame, "contact_torque_n_m", None)
    force_probe = np.zeros(3) if force is None else -(rotation.T @ np.asarray(force, dtype=float))
    torque_probe = np.zeros(3) if torque is None else -(rotation.T @ np.asarray(torque, dtype=float))
    return force_probe + 0.0, torque_probe + 0.0  # + 0.0: no negative zeros in what is published


def wrench_message(frame, stamp, frame_id: str = "us_probe"):
    """geometry_msgs/WrenchStamped of `probe_wrench(frame)`; `stamp` is a builtin_interfaces/Time or int ns."""
    from geometry_msgs.msg import WrenchStamped
    force, torque = probe_wrench(frame)
    msg = WrenchStamped()
    msg.header.stamp = stamp_message(stamp) if isinstance(stamp, (int, np.integer)) else stamp
    msg.header.frame_id = frame_id
    msg.wrench.force.x, msg.wrench.force.y, msg.wrench.force.z = (float(v) for v in force)
    msg.wrench.torque.x, msg.wrench.torque.y, msg.wrench.torque.z = (float(v) for v in torque)
    return msg


def image_geometry(frame) -> dict:
    """The pixel grid of a frame's image: size, spacing of pixel centres and centre of pixel (0, 0) in the
    probe frame (x lateral grows with the column, z depth with the row), metres."""
    x, z = np.asarray(frame.x_m, dtype=float), np.asarray(frame.z_m, dtype=float)
    dx = float((x[-1] - x[0]) / (len(x) - 1)) if len(x) > 1 else 0.0
    dz = float((z[-1] - z[0]) / (len(z) - 1)) if len(z) > 1 else 0.0
    return {"image.width": len(x), "image.height": len(z), "image.pixel_spacing_m": [dx, dz],
            "image.origin_m": [float(x[0]), float(z[0])]}


def geometry_values(geometry: dict) -> dict[str, str]:
    """`image_geometry` as diagnostic strings ('0.0001 0.0001')."""
    return {k: " ".join(f"{v:.9g}" for v in value) if isinstance(value, list) else str(value)
            for k, value in geometry.items()}


def recording_metadata(scene, preset: str, mode: str, tracker_to_phantom, tracker_frame: str,
                       phantom_frame: str, image_frame: str) -> dict:
    """The `deformus` metadata record, the same for the node's recordings and offline ones."""
    transform = tuple(tracker_to_phantom.translation_m) + tuple(tracker_to_phantom.rotation_wxyz)
    return {"deformus_ros_version": __version__, "scene_file": scene.source, "scene_name": scene.name,
            "scene_hash": scene.content_hash, "scene_resolved_json": scene.resolved, "seed": scene.seed,
            "preset": preset, "mode": mode, "tracker_to_phantom": " ".join(f"{x:.9g}" for x in transform),
            "tracker_frame": tracker_frame, "phantom_frame": phantom_frame, "image_frame": image_frame,
            "started_unix_ns": time.time_ns()}


DIAGNOSTIC_NAME = "deformus: ultrasound simulation"


def frame_diagnostics(frame) -> dict[str, str]:
    """Diagnostic key/values of one Frame: stages that ran, seconds per stage, contact and deformation."""
    values = {"stages": ",".join(frame.stages),
              "indentation_mm": f"{(frame.indentation_m or 0.0) * 1e3:.4f}",
              "max_displacement_mm": f"{(frame.max_displacement_m or 0.0) * 1e3:.4f}",
              "contact_area_mm2": f"{(frame.contact_area_m2 or 0.0) * 1e6:.4f}",
              # Which mechanics model ran, the strain it reached, and whether a linear frame went beyond the
              # scene's mechanics.linear_strain_limit (flagged here, where the user sees it).
              "mechanics_model": "neo_hookean" if "contact_neo_hookean" in frame.stages else "linear",
              "strain": f"{getattr(frame, 'strain', 0.0):.4f}",
              "beyond_linear_strain_limit": str(bool(getattr(frame, "beyond_linear_limit", False))).lower(),
              # too many contact nodes carried without friction for the frame's drag to be trusted
              "friction_incomplete": str(bool(getattr(frame, "friction_incomplete", False))).lower(),
              # how far the skin between contact nodes cuts into the probe (the linear model holds the nodes)
              "skin_facet_penetration_mm": f"{getattr(frame, 'facet_penetration_m', 0.0) * 1e3:.4f}",
              # elements the linear model turned inside out (det F <= 0), which it is not refused for (contact.py),
              # and det F averaged over 3 mm cubes, which it is refused for at or below 0
              "inverted_elements": str(int(getattr(frame, "inverted_elements", 0))),
              "averaged_det_f_min": f"{getattr(frame, 'averaged_min_det_f', 1.0):.4f}"}
    if frame.contact_force_n is None:
        values["contact_force_n"] = "none"
    else:
        force = np.asarray(frame.contact_force_n, dtype=float)
        values["contact_force_n"] = " ".join(f"{v:.6g}" for v in force)
        values["contact_force_norm_n"] = f"{float(np.linalg.norm(force)):.6g}"
    force_probe, torque_probe = probe_wrench(frame)
    values["wrench.force_n"] = " ".join(f"{v:.6g}" for v in force_probe)
    values["wrench.torque_n_m"] = " ".join(f"{v:.6g}" for v in torque_probe)
    for stage, seconds in frame.stage_seconds.items():
        values[f"stage_s.{stage}"] = f"{seconds:.6f}"
    values["total_s"] = f"{sum(v for k, v in frame.stage_seconds.items() if '.' not in k):.6f}"
    return values


def diagnostics_message(stamp, frame=None, *, rejected: int = 0, error: str = "", values: dict | None = None,
                        level: int | None = None, name: str = DIAGNOSTIC_NAME):
    """diagnostic_msgs/DiagnosticArray with one status: the frame's diagnostics (if any), `rejected` (poses
    rejected so far), `error` (why the last pose was rejected or failed) and any extra `values`.
    Level: WARN when there is an error, else OK, unless given."""
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    kv = dict(frame_diagnostics(frame)) if frame is not None else {}
    kv["poses_rejected"] = str(rejected)
    kv.update({str(k): str(v) for k, v in (values or {}).items()})
    if error:
        kv["last_problem"] = error
    status = DiagnosticStatus(name=name, hardware_id="deformus_ros",
                              level=DiagnosticStatus.WARN if level is None and error else
                              DiagnosticStatus.OK if level is None else level,
                              message=error or "ok", values=[KeyValue(key=k, value=v) for k, v in kv.items()])
    msg = DiagnosticArray(status=[status])
    msg.header.stamp = stamp_message(stamp) if isinstance(stamp, (int, np.integer)) else stamp
    return msg


def pose_message(stamp_ns: int, frame_id: str, position_m, orientation_wxyz):
    """geometry_msgs/PoseStamped from a position (m) and a (w, x, y, z) quaternion."""
    from geometry_msgs.msg import PoseStamped
    msg = PoseStamped()
    msg.header.stamp = stamp_message(stamp_ns)
    msg.header.frame_id = frame_id
    p, q = msg.pose.position, msg.pose.orientation
    p.x, p.y, p.z = (float(v) for v in position_m)
    q.w, q.x, q.y, q.z = (float(v) for v in orientation_wxyz)
    return msg


def image_array(msg) -> np.ndarray:
    """A received mono8 sensor_msgs/Image as a (rows, columns) uint8 array (no copy)."""
    return np.frombuffer(msg.data, dtype=np.uint8).reshape(msg.height, msg.step)[:, :msg.width]


# --------------------------------------------------------------------------------------------- reading
class RecordedMessage(NamedTuple):
    topic: str
    log_time_ns: int
    msg: Any


class RecordedPose(NamedTuple):
    stamp_ns: int
    frame_id: str
    values: tuple  # (x, y, z, qw, qx, qy, qz), metres; not validated: the consumer checks it like live input


@dataclass
class Recording:
    path: Path
    profile: str
    messages: list[RecordedMessage]
    metadata: dict[str, dict[str, str]]
    topics: dict[str, str]  # topic -> schema name
    truncated: bool = False
    problem: str = ""  # what stopped the reading of a truncated/damaged file, and where
    raw: list = field(default_factory=list, repr=False)  # Schema/Channel/Message/Metadata records, in order


def _scan(path: Path) -> tuple[list, str]:
    """Every record readable from the start of the file, then what stopped the scan ('' at a clean end)."""
    try:
        data = path.read_bytes()
    except OSError as e:
        raise RecordingError(f"{path}: cannot read: {e.strerror}") from None
    if not data.startswith(MCAP_MAGIC):
        raise RecordingError(f"{path}: not an MCAP file (starts with {data[:8]!r}, expected the MCAP magic "
                             f"{MCAP_MAGIC!r})")
    records: list = []
    stream = io.BytesIO(data)
    reader = StreamReader(stream, skip_magic=False, emit_chunks=True, validate_crcs=True)
    complete = 0  # end of the last whole record
    try:
        for record in reader.records:
            if isinstance(record, Chunk):
                records.extend(breakup_chunk(record, validate_crc=True))
            else:
                records.append(record)
            complete = stream.tell()
    except EndOfFile:
        if complete == len(data):
            return records, "no footer: the writer never finished the file (killed?)"
        # a record cut short (SIGKILL, interrupted copy): keep what precedes it
        return records, (f"the file ends inside a record: {len(data) - complete} bytes after the last whole "
                         f"record at byte {complete} are lost; no summary or footer")
    except (McapError, EOFError, struct.error, ValueError, KeyError) as e:
        return records, f"damaged record before byte {stream.tell()} of {len(data)}: {type(e).__name__}: {e}"
    if not any(isinstance(r, Footer) for r in records):
        return records, "no footer: the writer never finished the file (killed?)"
    return records, ""


def _message_class(schema_name: str, path: Path):
    parts = schema_name.split("/")
    if len(parts) != 3 or parts[1] != "msg":
        raise RecordingError(f"{path}: schema {schema_name!r} is not a ROS 2 message type (pkg/msg/Type)")
    try:
        return getattr(importlib.import_module(f"{parts[0]}.msg"), parts[2])
    except (ImportError, AttributeError):
        raise RecordingError(f"{path}: message type {schema_name} is not installed") from None


def read_recording(path: str | Path, topics: Iterable[str] | None = None) -> Recording:
    """Read (and decode with rclpy) the messages of `topics` (all when None), in file order.

    A file cut short is read up to the last complete record: `truncated` is set and `problem` says where.
    Raises RecordingError for a file that is not MCAP, not profile ros2/cdr, or has nothing readable.
    """
    path = Path(path)
    records, problem = _scan(path)
    header = next((r for r in records if isinstance(r, Header)), None)
    if header is None:
        raise RecordingError(f"{path}: no MCAP header record could be read ({problem or 'empty file'})")
    if header.profile != "ros2":
        raise RecordingError(f"{path}: MCAP profile is {header.profile!r}, expected 'ros2' (a rosbag2 "
                             f"recording); written by {header.library!r}")
    wanted = set(topics) if topics is not None else None
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    classes: dict[int, Any] = {}
    messages, metadata, raw = [], {}, []
    for record in records:
        if isinstance(record, Schema):
            schemas[record.id] = record
            raw.append(record)
        elif isinstance(record, Channel):
            channels[record.id] = record
            raw.append(record)
        elif isinstance(record, Metadata):
            metadata[record.name] = dict(record.metadata)
            raw.append(record)
        elif isinstance(record, Message):
            raw.append(record)
            channel = channels.get(record.channel_id)
            if channel is None:
                raise RecordingError(f"{path}: message on unknown channel id {record.channel_id}")
            if wanted is not None and channel.topic not in wanted:
                continue
            if record.channel_id not in classes:
                if channel.message_encoding != "cdr":
                    raise RecordingError(f"{path}: topic {channel.topic} has message encoding "
                                         f"{channel.message_encoding!r}, expected 'cdr'")
                classes[record.channel_id] = _message_class(schemas[channel.schema_id].name, path)
            try:
                msg = deserialize_message(record.data, classes[record.channel_id])
            except Exception as e:  # rclpy raises bare exceptions for malformed CDR
                raise RecordingError(f"{path}: message {channel.topic} at log time {record.log_time} "
                                     f"does not decode as {schemas[channel.schema_id].name}: {e}") from None
            messages.append(RecordedMessage(channel.topic, record.log_time, msg))
    topic_types = {c.topic: schemas[c.schema_id].name if c.schema_id in schemas else "" for c in channels.values()}
    return Recording(path, header.profile, messages, metadata, topic_types, bool(problem), problem, raw)


def read_poses(path: str | Path, topic: str = "/probe/pose") -> list[RecordedPose]:
    """The geometry_msgs/PoseStamped messages of `topic`, in recorded order.

    Recovers what it can from a truncated file (with a warning on stderr); raises RecordingError naming the
    file for a foreign MCAP (other profile, no such topic, wrong type) or one with nothing readable.
    """
    rec = read_recording(path, [topic])
    if topic not in rec.topics:
        listed = ", ".join(f"{t} ({n})" for t, n in sorted(rec.topics.items())) or "none"
        extra = f"; the file is truncated ({rec.problem})" if rec.truncated else ""
        raise RecordingError(f"{path}: no topic {topic} in the recording (topics: {listed}){extra}")
    if rec.topics[topic] != "geometry_msgs/msg/PoseStamped":
        raise RecordingError(f"{path}: topic {topic} has type {rec.topics[topic]}, "
                             "expected geometry_msgs/msg/PoseStamped")
    if rec.truncated:
        print(f"warning: {path}: truncated MCAP ({rec.problem}); recovered {len(rec.messages)} poses "
              "written before the cut", file=sys.stderr)
    return [RecordedPose(stamp_to_ns(m.msg.header.stamp), m.msg.header.frame_id, pose_values(m.msg))
            for m in rec.messages]


def pose_values(msg) -> tuple:
    p, q = msg.pose.position, msg.pose.orientation
    return (p.x, p.y, p.z, q.w, q.x, q.y, q.z)


def recover(src: str | Path, dst: str | Path) -> Recording:
    """Rewrite the readable prefix of a damaged recording (e.g. after SIGKILL) as a complete MCAP with
    summary, statistics, footer and rosbag2 metadata. Returns what was read from `src`."""
    rec = read_recording(src, topics=())
    schemas = {r.id: r for r in rec.raw if isinstance(r, Schema)}
    channels: dict[int, Channel] = {}
    with McapRecorder(dst, rec.metadata.get("deformus", {})) as out:
        for r in rec.raw:
            if isinstance(r, Channel):
                channels[r.id] = r
            elif isinstance(r, Metadata) and r.name not in ("deformus", "rosbag2"):
                out.add_metadata(r.name, r.metadata)
            elif isinstance(r, Message):
                channel = channels[r.channel_id]
                schema = schemas[channel.schema_id]
                out.write_serialized(channel.topic, schema.name, r.data, r.log_time, r.publish_time,
                                     schema=schema.data, qos=channel.metadata.get("offered_qos_profiles"))
        out.add_metadata("recovery", {"source": str(src), "truncated": str(rec.truncated),
                                      "problem": rec.problem})
    return rec


def main(argv: list[str] | None = None) -> int:
    """`python -m deformus_ros.recording recover BROKEN.mcap FIXED.mcap`."""
    import argparse
    parser = argparse.ArgumentParser(prog="python -m deformus_ros.recording")
    sub = parser.add_subparsers(dest="command", required=True)
    rp = sub.add_parser("recover", help="rewrite what is readable of a truncated MCAP as a complete file")
    rp.add_argument("src")
    rp.add_argument("dst")
    args = parser.parse_args(argv)
    try:
        rec = recover(args.src, args.dst)
    except RecordingError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    n = sum(isinstance(r, Message) for r in rec.raw)
    state = f"truncated ({rec.problem})" if rec.truncated else "complete"
    print(f"{args.src}: {state}; wrote {n} messages to {args.dst}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
