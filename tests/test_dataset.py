"""`deformus dataset`: bit-identical to serial `deformus simulate`, resumable, failures isolated, a SIGKILLed
worker's trajectory redone, a frame index a loader reads directly.

One Ray head (`ray start --head`, as on a cluster) serves the whole module, so each dataset run only
attaches to it; the runs use the `preview` preset, 3 plane waves and the coarse mesh to stay short.
"""
import json
import os
import shutil
import signal
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from deformus_ros.dataset.loader import UltrasoundFrames
from deformus_ros.dataset.store import DatasetError, mcap_path, record_path
from deformus_ros.recording import image_array, read_recording
from deformus_ros.scene import load_scene
from deformus_ros.trajectory_generator import load_distribution, write_trajectories

REPO = Path(__file__).resolve().parent.parent
SCENE_SET = ["--set", "mesh.level=coarse", "--set", "acquisition.plane_waves=3"]
PRESET = "preview"
# Diagnostics values that say how long a stage took, and which stages ran: a warm worker has cached what a
# fresh `deformus simulate` process still builds or loads (the mechanics, a contact tile).
RUN_DEPENDENT_KEYS = ("stage_s.", "total_s", "stages")
RUN_DEPENDENT_METADATA = {"started_unix_ns"}
# A private head on the loopback interface: no token authentication between these processes.
ENV = {**os.environ, "RAY_AUTH_MODE": "disabled", "PYTHONPATH": str(REPO)}
RAY = str(Path(sys.executable).parent / "ray")


def _cli(*args, timeout=600):
    return subprocess.run([sys.executable, "-m", "deformus_ros.cli", *map(str, args)], capture_output=True,
                          text=True, timeout=timeout, cwd=REPO, env=ENV)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def ray_head(tmp_path_factory):
    """`ray start --head --block` on a free port; the workers import this checkout. The mesh/FEM cache
    starts empty, so that the first run's two workers build it side by side."""
    ENV["DEFORMUS_CACHE"] = str(tmp_path_factory.mktemp("cache"))
    port = _free_port()
    log = open(tmp_path_factory.mktemp("ray") / "head.log", "w")
    head = subprocess.Popen([RAY, "start", "--head", "--block", f"--port={port}", "--node-ip-address=127.0.0.1",
                             "--num-cpus=2", "--include-dashboard=false", "--disable-usage-stats"],
                            cwd=REPO, env=ENV, stdout=log, stderr=log)
    address = f"127.0.0.1:{port}"
    deadline = time.monotonic() + 120
    while subprocess.run([RAY, "status", f"--address={address}"], capture_output=True, env=ENV).returncode != 0:
        assert head.poll() is None and time.monotonic() < deadline, "the Ray head did not come up"
        time.sleep(1)
    yield address
    head.send_signal(signal.SIGTERM)  # --block: the head takes its raylet, GCS and workers down with it
    head.wait(timeout=60)
    log.close()


def _trajectories(scene, directory: Path, specs: dict[str, tuple]) -> Path:
    """Named short generated trajectories: {name: (kind, seed, [--param overrides])}."""
    directory.mkdir(parents=True)
    for name, (kind, seed, overrides) in specs.items():
        path, = write_trajectories(scene, kind, 1, seed, directory / "tmp", load_distribution(overrides=overrides))
        path.rename(directory / f"{name}.yaml")
    (directory / "tmp").rmdir()
    return directory


SHORT = ["path_length_mm=[3,4]", "speed_mm_s=[10,10]", "frame_rate_Hz=[6,6]", "indentation_mm=[0.5,1.5]"]


@pytest.fixture(scope="module")
def scene():
    return load_scene(REPO / "config" / "scenes" / "vessel_phantom.yaml", [s for s in SCENE_SET if s != "--set"])


@pytest.fixture(scope="module")
def built(tmp_path_factory, ray_head, scene):
    """Two good trajectories, one with a NaN pose, one unreadable file, on two workers."""
    root = tmp_path_factory.mktemp("dataset")
    trajectories = _trajectories(scene, root / "in", {"a_sweep": ("sweep", 1, SHORT),
                                                      "b_press": ("press", 2, SHORT + ["indentation_mm=[1,1.5]"])})
    bad = yaml.safe_load((trajectories / "a_sweep.yaml").read_text())
    bad["poses"][1]["orientation_wxyz"] = [float("nan"), 1.0, 0.0, 0.0]
    (trajectories / "c_badpose.yaml").write_text(yaml.safe_dump(bad))
    (trajectories / "d_broken.yaml").write_text("poses: [1, 2\n")
    out = root / "out"
    run = _cli("dataset", "--trajectories", trajectories / "*.yaml", "--out", out, "--preset", PRESET,
               "--workers", 2, "--address", ray_head, *SCENE_SET)
    return trajectories, out, run


def _messages(path):
    rec = read_recording(path)
    return rec, [(m.topic, m.log_time_ns, m.msg) for m in rec.messages]


def _fields(msg):
    """A decoded message as nested plain values, floats by repr (exact, and NaN equals NaN)."""
    if hasattr(msg, "get_fields_and_field_types"):
        return {name: _fields(getattr(msg, name)) for name in msg.get_fields_and_field_types()}
    if isinstance(msg, float):
        return repr(msg)
    if isinstance(msg, (list, tuple)):
        return [_fields(v) for v in msg]
    return bytes(msg) if not isinstance(msg, (int, str, bool)) else msg


def _first_difference(topic, stamp, msg, serial_msg) -> str:
    """Where a worker's message differs from the serial one: for an image, how many pixels and by how much."""
    if topic == "/us/bmode":
        ours, theirs = (np.frombuffer(bytes(m.data), np.uint8).astype(int) for m in (msg, serial_msg))
        if ours.shape == theirs.shape:
            changed = np.flatnonzero(ours != theirs)
            return (f"{topic} at {stamp} ns: {len(changed)} of {len(ours)} pixels differ, by up to "
                    f"{np.abs(ours - theirs).max()} (first at byte {changed[:1].tolist()})")
    return f"{topic} at {stamp} ns differs"


PREPARATION_STAGES = {"fem_precompute", "contact_prepare"}  # build or load a cache entry


def _without_run_dependent(diagnostics):
    def stages(status):
        listed = {kv.key: kv.value for kv in status.values}.get("stages", "")
        return [s for s in listed.split(",") if s not in PREPARATION_STAGES]

    return [(s.name, s.level, s.message, stages(s),
             [(kv.key, kv.value) for kv in s.values if not kv.key.startswith(RUN_DEPENDENT_KEYS)])
            for s in diagnostics.status]


def test_the_run_reports_the_failure_and_indexes_the_rest(built):
    trajectories, out, run = built
    assert run.returncode == 1, run.stderr  # one trajectory failed
    assert "failed: d_broken" in run.stderr and "not valid YAML" in run.stderr
    manifest = json.loads((out / "dataset.json").read_text())
    statuses = {name: t["status"] for name, t in manifest["trajectories"].items()}
    assert statuses == {"a_sweep": "ok", "b_press": "ok", "c_badpose": "partial", "d_broken": "failed"}
    bad = json.loads(record_path(out, "c_badpose").read_text())
    assert "poses.1.orientation" in bad["reason"] and "NaN" in bad["reason"] and bad["frames"] == bad["poses"] - 1
    assert not mcap_path(out, "d_broken").exists()
    assert "frames/s" in run.stderr and "ETA" in run.stderr  # the progress line
    # Two workers built the same cache entries at once: one complete file each, no temporary left behind.
    cached = [p.name.split("-")[0] for p in Path(ENV["DEFORMUS_CACHE"]).iterdir()]
    assert cached.count("fem") == 1 and cached.count("mesh") == 1 and not any(n.startswith("tmp") for n in cached)


@pytest.mark.parametrize("name", ["a_sweep", "c_badpose"])
def test_each_mcap_is_what_a_serial_simulate_writes(built, name, tmp_path):
    trajectories, out, _ = built
    serial = tmp_path / f"{name}.mcap"
    run = _cli("simulate", "--trajectory", trajectories / f"{name}.yaml", "--out", serial, "--preset", PRESET,
               *SCENE_SET)
    # simulate reports refused poses on stderr (and may exit 2 for them); it writes every other frame
    assert run.returncode in ((0, 2) if name == "c_badpose" else (0,)), run.stderr
    ours, mine = _messages(mcap_path(out, name))
    theirs, serial_messages = _messages(serial)
    assert len(mine) == len(serial_messages) and any(t == "/us/bmode" for t, _, _ in mine)
    for (topic, stamp, msg), (serial_topic, serial_stamp, serial_msg) in zip(mine, serial_messages):
        assert (topic, stamp) == (serial_topic, serial_stamp)
        if topic == "/diagnostics":
            assert _without_run_dependent(msg) == _without_run_dependent(serial_msg)
        else:  # poses and images: every field, every pixel
            assert _fields(msg) == _fields(serial_msg), _first_difference(topic, stamp, msg, serial_msg)
    assert ours.metadata.keys() == theirs.metadata.keys()
    for record in ours.metadata:  # scene, software, ...: all alike but the wall-clock start of the recording
        assert ({k: v for k, v in ours.metadata[record].items() if k not in RUN_DEPENDENT_METADATA}
                == {k: v for k, v in theirs.metadata[record].items() if k not in RUN_DEPENDENT_METADATA})


def test_the_index_has_a_row_per_frame_pointing_at_its_image(built):
    import pyarrow.parquet as pq
    _, out, _ = built
    table = pq.read_table(out / "index.parquet").to_pylist()
    records = {n: json.loads(record_path(out, n).read_text()) for n in ("a_sweep", "b_press", "c_badpose")}
    assert len(table) == sum(r["frames"] for r in records.values())
    assert [r["trajectory"] for r in table] == sorted(r["trajectory"] for r in table)
    for name, record in records.items():
        rows = [r for r in table if r["trajectory"] == name]
        data = (out / record["file"]).read_bytes()
        rec = read_recording(out / record["file"])
        images = [m.msg for m in rec.messages if m.topic == "/us/bmode"]
        diagnostics = [m.msg for m in rec.messages if m.topic == "/diagnostics"
                       and any(kv.key == "stages" for kv in m.msg.status[0].values)]
        assert [r["frame"] for r in rows] == list(range(len(images)))
        for row, image, diag in zip(rows, images, diagnostics):
            opcode, _ = struct.unpack_from("<BQ", data, row["message_offset"])
            assert opcode == 0x05  # an MCAP Message record starts there
            assert row["stamp_ns"] == image.header.stamp.sec * 10**9 + image.header.stamp.nanosec
            start = row["pixels_offset"]
            pixels = np.frombuffer(data, np.uint8, row["image_rows"] * row["image_step"], start)
            np.testing.assert_array_equal(pixels.reshape(row["image_rows"], -1), image_array(image))
            values = {kv.key: kv.value for kv in diag.status[0].values}
            assert row["indentation_m"] * 1e3 == pytest.approx(float(values["indentation_mm"]), abs=1e-4)
            if values["contact_force_n"] != "none":
                force = [float(v) for v in values["contact_force_n"].split()]
                ours = [row["force_x_n"], row["force_y_n"], row["force_z_n"]]
                np.testing.assert_allclose(ours, force, rtol=1e-5)
    assert any(r["in_contact"] and r["force_z_n"] != 0 for r in table)


def test_the_loader_yields_image_pose_force_without_torch(built):
    _, out, _ = built
    frames = UltrasoundFrames(out)
    rows = [frames.row(i) for i in range(len(frames))]
    image, pose, force = frames[0]
    assert image.dtype == np.uint8 and image.shape == (rows[0]["image_rows"], rows[0]["image_columns"])
    assert pose.shape == (7,) and force.shape == (3,) and np.linalg.norm(pose[3:]) == pytest.approx(1.0)
    rec = read_recording(out / rows[-1]["file"], ["/us/bmode"])
    np.testing.assert_array_equal(frames[-1][0], image_array(rec.messages[-1].msg))
    assert rows[-1]["frame"] == len(rec.messages) - 1
    with pytest.raises(IndexError):
        frames[len(frames)]
    with pytest.raises(TypeError):
        frames[0.5]
    mean = UltrasoundFrames(out, transform=lambda im, p, f: (im.mean(), p[:3], f[2]))
    assert mean[1][0] == pytest.approx(frames[1][0].mean())
    only = UltrasoundFrames(out, trajectories=["b_press"])
    assert 0 < len(only) < len(frames) and {only.row(i)["trajectory"] for i in range(len(only))} == {"b_press"}
    with pytest.raises(DatasetError, match="'zzz' is not in"):
        UltrasoundFrames(out, trajectories=["zzz"])
    assert "torch" not in sys.modules  # duck-typed: nothing above needed it


def test_resume_skips_finished_work_and_redoes_a_damaged_file(built, ray_head, tmp_path):
    trajectories, out, _ = built
    copy = tmp_path / "out"
    shutil.copytree(out, copy)
    inputs = ["--trajectories", trajectories / "*.yaml", "--out", copy]
    refused = _cli("dataset", *inputs, "--preset", PRESET, *SCENE_SET)
    assert refused.returncode == 2 and "already holds a dataset" in refused.stderr and "--resume" in refused.stderr
    other = _cli("dataset", *inputs, "--preset", "fast", "--resume", *SCENE_SET)
    assert other.returncode == 2 and "made with preset 'preview', this run has 'fast'" in other.stderr
    kept = {n: record_path(copy, n).stat().st_mtime_ns for n in ("a_sweep", "c_badpose")}
    damaged = mcap_path(copy, "b_press")
    damaged.write_bytes(damaged.read_bytes()[:-1])
    again = _cli("dataset", *inputs, "--preset", PRESET, "--resume", "--address", ray_head, *SCENE_SET)
    assert again.returncode == 1, again.stderr  # d_broken is tried again and fails again
    assert "1 simulated now" in again.stdout and "2 already done" in again.stdout
    assert {n: record_path(copy, n).stat().st_mtime_ns for n in kept} == kept
    redone = json.loads(record_path(copy, "b_press").read_text())
    assert not read_recording(damaged).truncated and redone["status"] == "ok"
    assert len(UltrasoundFrames(copy)) == len(UltrasoundFrames(out))


def test_an_empty_glob_exits_2(tmp_path):
    run = _cli("dataset", "--trajectories", tmp_path / "nothing" / "*.yaml", "--out", tmp_path / "o")
    assert run.returncode == 2 and "matches no file" in run.stderr and not (tmp_path / "o").exists()


def test_an_unreachable_address_fails_clearly_within_30_s(built, tmp_path):
    trajectories, _, _ = built
    for address, message in ((f"127.0.0.1:{_free_port()}", "cannot reach a Ray head there: Connection refused"),
                             ("no-port-here", "expected HOST:PORT")):
        start = time.monotonic()
        run = _cli("dataset", "--trajectories", trajectories / "a_*.yaml", "--out", tmp_path / "o", "--address",
                   address, timeout=60)
        assert time.monotonic() - start < 30
        assert run.returncode == 2 and message in run.stderr
        assert not (tmp_path / "o" / "dataset.json").exists()


def test_a_sigkilled_worker_loses_nothing_written_and_its_trajectory_is_redone(ray_head, scene, tmp_path):
    long = ["path_length_mm=[6,6]", "speed_mm_s=[2,2]", "frame_rate_Hz=[10,10]", "indentation_mm=[0.5,1]"]
    trajectories = _trajectories(scene, tmp_path / "in", {"a": ("sweep", 4, SHORT), "b": ("sweep", 5, long),
                                                          "c": ("sweep", 6, SHORT)})
    out = tmp_path / "out"
    driver = subprocess.Popen([sys.executable, "-m", "deformus_ros.cli", "dataset", "--trajectories",
                               str(trajectories / "*.yaml"), "--out", str(out), "--preset", PRESET,
                               "--workers", "1", "--address", ray_head, *SCENE_SET],
                              cwd=REPO, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 300
    while not record_path(out, "a").is_file():
        assert driver.poll() is None and time.monotonic() < deadline
        time.sleep(0.05)
    first = json.loads(record_path(out, "a").read_text())
    written = mcap_path(out, "a").read_bytes()
    time.sleep(1.0)  # b (31 frames) is under way on the same worker
    assert not record_path(out, "b").exists()
    os.kill(int(first["worker"].rsplit(":", 1)[1]), signal.SIGKILL)
    stdout, stderr = driver.communicate(timeout=600)
    assert driver.returncode == 0, stderr
    assert "b: worker died" in stderr and "retrying on a fresh worker" in stderr
    assert mcap_path(out, "a").read_bytes() == written and json.loads(record_path(out, "a").read_text()) == first
    redone = json.loads(record_path(out, "b").read_text())
    assert redone["attempts"] == 2 and redone["status"] == "ok" and redone["worker"] != first["worker"]
    rec = read_recording(mcap_path(out, "b"))
    assert not rec.truncated and sum(m.topic == "/us/bmode" for m in rec.messages) == redone["poses"] == 31
    assert len(UltrasoundFrames(out)) == sum(json.loads(record_path(out, n).read_text())["frames"] for n in "abc")
