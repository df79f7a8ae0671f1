"""`deformus replay BAG.mcap`: publish the poses of a recording on /probe/pose with their original timing.

Before publishing, the poses go through the node's own acceptance rule (`acceptance.PoseAcceptance`, with
the recording's scene and frames when it names them), so a recording the node would partly refuse (stamps
going backwards, another frame_id) is reported up front, with the reason and the fix (`--restamp`).

Exit status: 0 when every pose was published, 2 for an unreadable or foreign file or a bad option, 130 when
interrupted.
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from collections import Counter
from pathlib import Path

import rclpy
import rclpy.duration
import rclpy.utilities
from geometry_msgs.msg import PoseStamped
from rclpy.executors import ExternalShutdownException
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data

from .acceptance import PoseAcceptance, PoseRejected
from .paths import default_scene_path
from .recording import RecordingError, pose_values, read_recording, stamp_to_ns
from .scene import SceneError, load_scene


def main(argv: list[str] | None = None) -> int:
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
        for line in would_be_rejected(poses, rec.metadata.get("deformus", {}), args.restamp):
            print(f"deformus replay: warning: {args.bag}: {line}", file=sys.stderr)
        return _publish(poses, args)
    finally:
        rclpy.try_shutdown()


def would_be_rejected(poses, metadata: dict, restamp: bool) -> list[str]:
    """What a node with the recording's scene and frames would refuse of these poses, by reason."""
    scene_file = metadata.get("scene_file", "")
    try:
        scene = load_scene(scene_file if scene_file and Path(scene_file).is_file() else default_scene_path())
    except SceneError as e:
        return [f"cannot check the poses against the recording's scene: {e}"]
    acceptance = PoseAcceptance(scene, metadata.get("tracker_frame", "tracker"),
                                metadata.get("phantom_frame", "phantom"))
    reasons, first = Counter(), {}
    for i, item in enumerate(poses):
        values = pose_values(item.msg)
        stamp = i if restamp else stamp_to_ns(item.msg.header.stamp)  # restamped: increasing
        try:
            acceptance.accept(stamp, item.msg.header.frame_id, values[:3], values[3:], f"message {i}")
        except PoseRejected as e:
            reasons[e.reason] += 1
            first.setdefault(e.reason, str(e))
    lines = [f"{n} of {len(poses)} poses would be rejected ({reason}); first: {first[reason]}"
             for reason, n in sorted(reasons.items())]
    if reasons.get("stamp_backwards"):
        lines.append("stamps go backwards: use --restamp")
    return lines


def _publish(poses, args) -> int:
    node = rclpy.create_node("deformus_replay")
    qos = (QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE)
           if args.qos == "reliable" else qos_profile_sensor_data)
    pub = node.create_publisher(PoseStamped, args.topic, qos)
    log = node.get_logger()
    published = 0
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
                raise KeyboardInterrupt
            if args.restamp:
                item.msg.header.stamp = node.get_clock().now().to_msg()
            pub.publish(item.msg)
            published += 1
        if args.qos == "reliable":
            pub.wait_for_all_acked(rclpy.duration.Duration(seconds=5.0))
        log.info(f"published {published} poses")
        return 0
    except (KeyboardInterrupt, ExternalShutdownException):
        print(f"deformus replay: interrupted after {published} of {len(poses)} poses", file=sys.stderr)
        return 130
    finally:
        node.destroy_node()
