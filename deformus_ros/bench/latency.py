"""Pose-to-image latency of the live node: `realtime` mode, `preview` preset, a 30 Hz pose stream.

The node runs as its own process (the console script), the tracker/viewer in this one, as a user would run
them. Latency = arrival of the image here - the pose's header.stamp (set from the system clock when the pose
is published). Drop rate = poses the node dropped (realtime: replaced before simulated) / poses received.

    .venv/bin/python -m deformus_ros.bench.latency [--quick] [--seconds S] [--simulator module:callable]
        [--set mesh.level=coarse ...]
"""
from __future__ import annotations

import argparse
import json
import os
import random
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

POSE_HZ = 30.0
TARGET_HZ = 10.0


def run(quick: bool = False, seconds: float | None = None, simulator: str = "deformus_ros.pipeline:Simulator",
        preset: str = "preview", startup_timeout_s: float = 600.0, pipeline: bool = True,
        scene_overrides: tuple[str, ...] = ()) -> dict:
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseStamped
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image

    from deformus_ros.pose import quaternion_from_rotation, tilted_pose_mm
    from deformus_ros.recording import pose_message, stamp_to_ns

    seconds = seconds or (8.0 if quick else 30.0)
    domain = str(random.randint(101, 200))
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=domain,
               OPENBLAS_NUM_THREADS="1")
    log_dir = tempfile.mkdtemp(prefix="deformus-bench-")
    node_cmd = [str(Path(sys.executable).parent / "deformus_node"), "--mode", "realtime", "--preset", preset,
                "--ros-args", "-p", f"simulator:={simulator}", "-p", "markers:=false",
                "-p", f"pipeline:={'true' if pipeline else 'false'}"]
    if scene_overrides:
        node_cmd[-2:-2] = ["-p", "scene_overrides:=[" + ", ".join(f"'{o}'" for o in scene_overrides) + "]"]
    node = subprocess.Popen(node_cmd, env=dict(env, ROS_LOG_DIR=log_dir), stdout=subprocess.DEVNULL,
                            stderr=open(Path(log_dir) / "node.log", "w"))
    saved = {k: os.environ.get(k) for k in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_DOMAIN_ID")}
    os.environ.update(ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=domain)  # read by rclpy.init
    ctx = Context()
    rclpy.init(context=ctx)
    for key, value in saved.items():
        if value is None:
            os.environ.pop(key)
        else:
            os.environ[key] = value
    executor = SingleThreadedExecutor(context=ctx)
    tracker = rclpy.create_node("bench_tracker", context=ctx)
    qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
    arrivals: list[tuple[int, int]] = []  # (pose stamp ns, arrival ns)
    diagnostics: list[dict] = []
    tracker.create_subscription(Image, "/us/bmode",
                                lambda m: arrivals.append((stamp_to_ns(m.header.stamp), time.time_ns())), qos)
    tracker.create_subscription(DiagnosticArray, "/diagnostics",
                                lambda m: diagnostics.append({**{kv.key: kv.value for kv in m.status[0].values},
                                                              "message": m.status[0].message}), 100)
    pub = tracker.create_publisher(PoseStamped, "/probe/pose", qos)
    executor.add_node(tracker)

    def spin_until(done, timeout_s):
        deadline = time.monotonic() + timeout_s
        while not done() and time.monotonic() < deadline and node.poll() is None:
            executor.spin_once(timeout_sec=0.02)
        return done()

    try:
        if not spin_until(lambda: diagnostics and diagnostics[-1].get("state") != "starting", startup_timeout_s):
            raise RuntimeError(f"the node did not get ready (see {log_dir}/node.log)")
        if diagnostics[-1]["state"] == "failed":
            raise RuntimeError(f"the simulator failed to build: {diagnostics[-1]['message']}")

        def pose(t_s):  # a slow sweep with 0-3 mm of indentation, as a hand would scan
            x_mm = 8.0 * np.sin(2 * np.pi * t_s / 6.0)
            depth_mm = 1.5 + 1.5 * np.sin(2 * np.pi * t_s / 4.0)
            p = tilted_pose_mm((x_mm, 0.0, -depth_mm), tilt_about_elevation_deg=5 * np.sin(t_s))
            return p.position_m, quaternion_from_rotation(p.rotation)

        warm_up_s = 2.0
        start = time.monotonic()
        sent = 0
        while (elapsed := time.monotonic() - start) < warm_up_s + seconds:
            due = start + sent / POSE_HZ
            spin_until(lambda: time.monotonic() >= due, max(0.0, due - time.monotonic()) + 0.001)
            position, q = pose(elapsed)
            pub.publish(pose_message(time.time_ns(), "tracker", position, q))
            sent += 1
            if sent == int(warm_up_s * POSE_HZ):
                measure_from_ns, counts_at_start = time.time_ns(), dict(diagnostics[-1]) if diagnostics else {}
        spin_until(lambda: False, 1.0)  # let the last frame arrive
        final = diagnostics[-1]
    finally:
        executor.shutdown()
        tracker.destroy_node()
        rclpy.shutdown(context=ctx)
        node.terminate()
        node.wait(30)

    measured = [(s, a) for s, a in arrivals if s >= measure_from_ns]
    latency_ms = np.array([(a - s) * 1e-6 for s, a in measured])
    received = int(final["poses_received"]) - int(counts_at_start.get("poses_received", 0))
    dropped = int(final["poses_dropped"]) - int(counts_at_start.get("poses_dropped", 0))
    rate_hz = len(measured) / seconds
    return {
        "preset": preset, "scene_overrides": " ".join(scene_overrides) or "-", "mode": "realtime",
        "pipeline": pipeline, "pose_rate_hz": POSE_HZ, "seconds": seconds,
        "cpu_count": os.cpu_count(), "images": len(measured), "image_rate_hz": round(rate_hz, 2),
        "latency_p50_ms": round(float(np.percentile(latency_ms, 50)), 1) if len(latency_ms) else None,
        "latency_p95_ms": round(float(np.percentile(latency_ms, 95)), 1) if len(latency_ms) else None,
        "poses_received": received, "poses_dropped": dropped,
        "drop_rate": round(dropped / received, 3) if received else None,
        "node_compute_s_last": final.get("compute_s"), "target_hz": TARGET_HZ,
        "meets_target": rate_hz >= TARGET_HZ,
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="8 s of streaming instead of 30 s")
    parser.add_argument("--seconds", type=float)
    parser.add_argument("--preset", default="preview")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="scene override for the node (its scene_overrides), e.g. mesh.level=coarse")
    parser.add_argument("--simulator", default="deformus_ros.pipeline:Simulator",
                        help="module:callable building the simulator (e.g. a fake, to time the ROS path alone)")
    args = parser.parse_args(argv)
    result = run(args.quick, args.seconds, args.simulator, args.preset, scene_overrides=tuple(args.set))
    print(json.dumps(result, indent=2))
    return 0 if result["meets_target"] else 1


if __name__ == "__main__":
    sys.exit(main())
