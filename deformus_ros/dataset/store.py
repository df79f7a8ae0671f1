"""A dataset directory on disk: manifest, one MCAP and one record per trajectory, the frame index.

    OUT/dataset.json                 what made the dataset (scene hash, preset, version) and, after a run,
                                     every trajectory's status
    OUT/trajectories/<name>.mcap     the recording `deformus simulate` would write for that trajectory
    OUT/records/<name>.json          the trajectory's outcome: status, reason, checksums, its frame rows
    OUT/index.parquet                one row per frame of every finished trajectory

Every file is written to a temporary name in its directory, synced and renamed, so a file that exists is
complete. A trajectory counts as done only when its record says so, its input is unchanged (SHA-256) and
its MCAP still has the SHA-256 the record holds.
"""
from __future__ import annotations

import hashlib
import json
import os
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import __version__

FORMAT = "deformus-dataset/1"
MANIFEST, INDEX = "dataset.json", "index.parquet"
STATUSES = ("ok", "partial", "failed")  # partial: some poses were rejected (kept in the MCAP, as simulate does)


class DatasetError(ValueError):
    """Input or an output directory the dataset command cannot use; the message names what and why."""


# --------------------------------------------------------------------------------------------- files
def atomic_write(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    directory = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(directory)  # the rename itself survives a crash
    finally:
        os.close(directory)


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def mcap_path(root: Path, name: str) -> Path:
    return root / "trajectories" / f"{name}.mcap"


def record_path(root: Path, name: str) -> Path:
    return root / "records" / f"{name}.json"


# --------------------------------------------------------------------------------------------- manifest
def identity(scene, preset: str) -> dict:
    """What must match for a run to continue a dataset: the same frames would come out."""
    return {"format": FORMAT, "scene_hash": scene.content_hash, "scene_name": scene.name, "seed": scene.seed,
            "preset": preset, "deformus_ros_version": __version__}


def check_output(root: Path, ident: dict, resume: bool) -> None:
    """Refuse a directory holding another dataset unless resuming it, and refuse to resume a dataset made
    from a different scene, preset or version. Writes nothing."""
    manifest = root / MANIFEST
    if not manifest.is_file():
        if (root / INDEX).is_file():
            raise DatasetError(f"{root}: holds a frame index ({INDEX}) but no {MANIFEST}: another tool's "
                               "dataset? choose another --out")
        return
    try:
        existing = json.loads(manifest.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise DatasetError(f"{manifest}: unreadable dataset manifest ({e}); remove it or choose another --out")
    if not resume:
        raise DatasetError(f"{root}: already holds a dataset ({MANIFEST}: scene {existing.get('scene_name')!r} "
                           f"{existing.get('scene_hash')}, preset {existing.get('preset')}); pass --resume to "
                           "continue it, or choose another --out")
    differing = [k for k in ident if existing.get(k) != ident[k]]
    if differing:
        k = differing[0]
        raise DatasetError(f"{root}: --resume: the dataset there was made with {k} {existing.get(k)!r}, this "
                           f"run has {ident[k]!r}; choose another --out for a different dataset")


def claim_output(root: Path, ident: dict) -> None:
    """Mark `root` as this dataset's directory (after `check_output` allowed it)."""
    root.mkdir(parents=True, exist_ok=True)
    if not (root / MANIFEST).is_file():
        atomic_write(root / MANIFEST, json.dumps({**ident, "trajectories": {}}, indent=1).encode())


def write_manifest(root: Path, ident: dict, records: dict[str, dict], run: dict) -> None:
    summary = {name: {k: r.get(k) for k in ("status", "reason", "frames", "poses", "attempts", "source")}
               for name, r in sorted(records.items())}
    atomic_write(root / MANIFEST, json.dumps({**ident, "last_run": run, "trajectories": summary},
                                             indent=1).encode())


# --------------------------------------------------------------------------------------------- records
@dataclass(frozen=True)
class Job:
    name: str
    source: str
    source_sha256: str
    poses: tuple  # StampedPose, read by the driver
    attempts: int = 0


def failed_record(job: Job, reason: str, attempts: int, worker: str = "") -> dict:
    return {"trajectory": job.name, "source": job.source, "source_sha256": job.source_sha256, "status": "failed",
            "reason": reason, "file": None, "sha256": None, "poses": len(job.poses), "frames": 0, "rejected": [],
            "attempts": attempts, "worker": worker, "rows": []}


def load_done(root: Path, name: str, source_sha256: str) -> dict | None:
    """The trajectory's record if it finished (ok or partial) from this very input and its MCAP is intact."""
    path = record_path(root, name)
    if not path.is_file():
        return None
    try:
        record = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None  # a record is written atomically: unreadable means damaged afterwards; redo it
    if record.get("status") not in ("ok", "partial") or record.get("source_sha256") != source_sha256:
        return None
    mcap = root / record["file"]
    if not mcap.is_file() or sha256_file(mcap) != record.get("sha256"):
        return None
    return record


def save_result(root: Path, name: str, mcap_bytes: bytes | None, record: dict) -> dict:
    """Write the trajectory's MCAP (when it has one), then its record: a record only ever describes a
    complete file."""
    if mcap_bytes is not None:
        if sha256_bytes(mcap_bytes) != record["sha256"]:
            raise DatasetError(f"{name}: the MCAP received from the worker does not match its checksum")
        atomic_write(root / record["file"], mcap_bytes)
    atomic_write(record_path(root, name), json.dumps(record, indent=1).encode())
    return record


# --------------------------------------------------------------------------------------------- MCAP offsets
@dataclass(frozen=True)
class MessageLocation:
    log_time_ns: int
    record_offset: int  # byte offset of the MCAP Message record (its opcode) in the file
    data_offset: int  # byte offset of the message's CDR payload
    data_length: int


def message_locations(data: bytes, topic: str) -> list[MessageLocation]:
    """Where each message of `topic` lies in an MCAP file written with uncompressed chunks (as McapRecorder
    writes): a reader can seek there without scanning the file."""
    magic = b"\x89MCAP0\r\n"
    if not data.startswith(magic):
        raise DatasetError("not an MCAP file")
    channels: dict[int, str] = {}
    found: list[MessageLocation] = []

    def records(start: int, end: int):
        pos = start
        while pos + 9 <= end:
            opcode, length = struct.unpack_from("<BQ", data, pos)
            yield opcode, pos, pos + 9, length
            pos += 9 + length

    def visit(opcode: int, at: int, body: int, length: int):
        if opcode == 0x04:  # Channel: id u16, schema u16, topic string
            channel_id, _, topic_length = struct.unpack_from("<HHI", data, body)
            channels[channel_id] = data[body + 8: body + 8 + topic_length].decode()
        elif opcode == 0x05:  # Message: channel u16, sequence u32, log_time u64, publish_time u64, data
            channel_id, _, log_time, _ = struct.unpack_from("<HIQQ", data, body)
            if channels.get(channel_id) == topic:
                found.append(MessageLocation(log_time, at, body + 22, length - 22))

    for opcode, at, body, length in records(len(magic), len(data)):
        if opcode == 0x06:  # Chunk: start u64, end u64, size u64, crc u32, compression string, records
            compression_length = struct.unpack_from("<I", data, body + 28)[0]
            compression = data[body + 32: body + 32 + compression_length].decode()
            if compression:
                raise DatasetError(f"compressed chunk ({compression}): message offsets need uncompressed chunks")
            inner = body + 32 + compression_length + 8
            records_length = struct.unpack_from("<Q", data, inner - 8)[0]
            for item in records(inner, inner + records_length):
                visit(*item)
        elif opcode == 0x0F:  # DataEnd: the summary section follows
            break
        else:
            visit(opcode, at, body, length)
    return found


def image_pixels_offset(cdr: bytes, rows: int, step: int, pixels: bytes) -> int:
    """Offset of a sensor_msgs/Image's pixel bytes inside its CDR payload: `data` is the last field, so
    they end the payload. Checked against the pixels themselves."""
    offset = len(cdr) - rows * step
    if cdr[offset:] != pixels:
        raise DatasetError("image pixels are not the tail of the CDR payload; cannot index them")
    return offset


# --------------------------------------------------------------------------------------------- index
INDEX_COLUMNS = (
    ("trajectory", "string"), ("frame", "int32"), ("stamp_ns", "int64"),
    ("x_m", "float64"), ("y_m", "float64"), ("z_m", "float64"),
    ("qw", "float64"), ("qx", "float64"), ("qy", "float64"), ("qz", "float64"),
    ("force_x_n", "float64"), ("force_y_n", "float64"), ("force_z_n", "float64"), ("in_contact", "bool"),
    ("indentation_m", "float64"), ("contact_area_m2", "float64"), ("max_displacement_m", "float64"),
    ("file", "string"), ("message_offset", "int64"), ("pixels_offset", "int64"),
    ("image_rows", "int32"), ("image_columns", "int32"), ("image_step", "int32"),
    ("pixel_size_m", "float64"), ("image_x0_m", "float64"), ("image_z0_m", "float64"),
)


def frame_rows(name: str, file: str, frames, stamps_ns: list[int], mcap_bytes: bytes,
               image_topic: str) -> list[dict]:
    """One index row per frame: what a training loader needs, with where its image lies in the MCAP."""
    from ..pose import quaternion_from_rotation
    locations = message_locations(mcap_bytes, image_topic)
    if len(locations) != len(frames):
        raise DatasetError(f"{name}: {len(locations)} images in the MCAP for {len(frames)} frames")
    rows = []
    for i, (frame, stamp, where) in enumerate(zip(frames, stamps_ns, locations)):
        bmode = np.ascontiguousarray(frame.bmode, dtype=np.uint8)
        cdr = mcap_bytes[where.data_offset: where.data_offset + where.data_length]
        pixels = where.data_offset + image_pixels_offset(cdr, bmode.shape[0], bmode.shape[1], bmode.tobytes())
        force = np.zeros(3) if frame.contact_force_n is None else np.asarray(frame.contact_force_n, dtype=float)
        q = quaternion_from_rotation(frame.pose.rotation)
        p = frame.pose.position_m
        rows.append({
            "trajectory": name, "frame": i, "stamp_ns": int(stamp),
            "x_m": float(p[0]), "y_m": float(p[1]), "z_m": float(p[2]),
            "qw": float(q[0]), "qx": float(q[1]), "qy": float(q[2]), "qz": float(q[3]),
            "force_x_n": float(force[0]), "force_y_n": float(force[1]), "force_z_n": float(force[2]),
            "in_contact": frame.contact_force_n is not None, "indentation_m": float(frame.indentation_m),
            "contact_area_m2": float(frame.contact_area_m2), "max_displacement_m": float(frame.max_displacement_m),
            "file": file, "message_offset": where.record_offset, "pixels_offset": int(pixels),
            "image_rows": int(bmode.shape[0]), "image_columns": int(bmode.shape[1]),
            "image_step": int(bmode.shape[1]),
            "pixel_size_m": float(frame.x_m[1] - frame.x_m[0]) if len(frame.x_m) > 1 else 0.0,
            "image_x0_m": float(frame.x_m[0]), "image_z0_m": float(frame.z_m[0]),
        })
    return rows


def write_index(root: Path, records: dict[str, dict]) -> int:
    """index.parquet from the finished trajectories' rows, sorted by trajectory then frame. Returns rows."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    rows = [row for name in sorted(records) for row in records[name].get("rows", [])]
    types = {"string": pa.string(), "int32": pa.int32(), "int64": pa.int64(), "float64": pa.float64(),
             "bool": pa.bool_()}
    schema = pa.schema([(name, types[kind]) for name, kind in INDEX_COLUMNS])
    table = pa.Table.from_pylist(rows, schema=schema)
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink, compression="zstd")
    atomic_write(root / INDEX, sink.getvalue().to_pybytes())
    return table.num_rows
