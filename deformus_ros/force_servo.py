"""`deformus force-servo`: a closed force loop through the node's topics only, as a robot arm would run it.

The probe, untilted, is lowered at (x, y) into the phantom: each step publishes a pose on `/probe/pose`
(frame `phantom`) and waits for the `/probe/wrench` with that pose's stamp. The normal force is the
compression the wrist sensor reads, -force.z in `us_probe` (the tissue pushes the probe back against its
beam). The next depth is a secant step on the measured force-depth curve (soft tissue stiffens with depth),
no longer than `max_step_mm`, until the force is within `tolerance_n` of the target.

Exit status 0 when the target was reached, 1 when not (steps or time ran out), 2 for a bad option.
"""
from __future__ import annotations

import argparse
import sys
import threading
import time
from dataclasses import dataclass, field

from .recording import pose_message, stamp_to_ns

DOWN = (0.0, 1.0, 0.0, 0.0)  # untilted probe, beam along -z of the phantom


@dataclass
class ServoResult:
    reached: bool
    depth_mm: float
    force_n: float
    steps: list[tuple[float, float]] = field(default_factory=list)  # (depth mm, normal force N) per step


def next_depth_mm(steps: list[tuple[float, float]], target_n: float, first_step_mm: float,
                  max_step_mm: float) -> float:
    """Secant step towards the target force from the last two (depth, force) samples; the first move, and
    any step through a flat stretch (no contact yet), is `first_step_mm` deeper."""
    depth, force = steps[-1]
    if len(steps) < 2 or steps[-1][1] <= steps[-2][1]:
        step = first_step_mm if force < target_n else -first_step_mm
    else:
        (d0, f0), (d1, f1) = steps[-2], steps[-1]
        step = (target_n - f1) * (d1 - d0) / (f1 - f0)
    return depth + max(-max_step_mm, min(max_step_mm, step))


class ForceServo:
    """Publishes poses and listens to wrenches on `node` (which some executor must spin)."""

    def __init__(self, node, pose_topic: str = "/probe/pose", wrench_topic: str = "/probe/wrench"):
        from geometry_msgs.msg import PoseStamped, WrenchStamped
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self.node = node
        self._pub = node.create_publisher(PoseStamped, pose_topic, qos)
        self._sub = node.create_subscription(WrenchStamped, wrench_topic, self._on_wrench, qos)
        self._wrenches: dict[int, float] = {}  # stamp -> normal force (N)
        self._arrived = threading.Condition()

    def _on_wrench(self, msg) -> None:
        with self._arrived:
            self._wrenches[stamp_to_ns(msg.header.stamp)] = 0.0 - msg.wrench.force.z  # no -0.0
            self._arrived.notify_all()

    def wait_for_node(self, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self._pub.get_subscription_count() and self._sub.get_publisher_count():
                return True
            time.sleep(0.05)
        return False

    def measure(self, x_mm: float, y_mm: float, depth_mm: float, timeout_s: float) -> float | None:
        """Publish the pose `depth_mm` deep; the normal force of its wrench, or None on timeout."""
        stamp = self.node.get_clock().now().nanoseconds
        self._pub.publish(pose_message(stamp, "phantom", (x_mm * 1e-3, y_mm * 1e-3, -depth_mm * 1e-3), DOWN))
        deadline = time.monotonic() + timeout_s
        with self._arrived:
            while stamp not in self._wrenches:
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._arrived.wait(left)
            return self._wrenches.pop(stamp)

    def run(self, target_n: float, x_mm: float = 0.0, y_mm: float = 0.0, tolerance_n: float = 0.05,
            first_step_mm: float = 1.0, max_step_mm: float = 1.5, max_steps: int = 15,
            step_timeout_s: float = 60.0) -> ServoResult:
        steps = []
        depth = 0.0
        for _ in range(max_steps):
            force = self.measure(x_mm, y_mm, depth, step_timeout_s)
            if force is None:
                break
            steps.append((depth, force))
            if abs(force - target_n) <= tolerance_n:
                return ServoResult(True, depth, force, steps)
            depth = max(0.0, next_depth_mm(steps, target_n, first_step_mm, max_step_mm))
        last_depth, last_force = steps[-1] if steps else (0.0, float("nan"))
        return ServoResult(False, last_depth, last_force, steps)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="deformus force-servo", description=__doc__.splitlines()[0])
    parser.add_argument("--target-n", type=float, default=2.0, help="normal force to reach (N)")
    parser.add_argument("--x-mm", type=float, default=0.0)
    parser.add_argument("--y-mm", type=float, default=0.0)
    parser.add_argument("--tolerance-n", type=float, default=0.05)
    parser.add_argument("--max-step-mm", type=float, default=1.5)
    parser.add_argument("--max-steps", type=int, default=15)
    parser.add_argument("--wait-s", type=float, default=30.0, help="wait this long for the node")
    import rclpy
    import rclpy.utilities
    from rclpy.executors import SingleThreadedExecutor
    argv = sys.argv[1:] if argv is None else list(argv)
    rclpy.init(args=["deformus_force_servo", *argv])
    try:
        args = parser.parse_args(rclpy.utilities.remove_ros_args(["deformus_force_servo", *argv])[1:])
        for name in ("target_n", "tolerance_n", "max_step_mm"):
            if not getattr(args, name) > 0:
                parser.error(f"--{name.replace('_', '-')}: got {getattr(args, name)}, expected a positive number")
        node = rclpy.create_node("deformus_force_servo")
        servo = ForceServo(node)
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        threading.Thread(target=executor.spin, daemon=True).start()
        if not servo.wait_for_node(args.wait_s):
            print(f"deformus force-servo: no node on /probe/pose and /probe/wrench after {args.wait_s:g} s",
                  file=sys.stderr)
            return 1
        result = servo.run(args.target_n, args.x_mm, args.y_mm, args.tolerance_n, max_step_mm=args.max_step_mm,
                           max_steps=args.max_steps)
        for depth, force in result.steps:
            print(f"depth {depth:7.3f} mm  force {force:7.3f} N")
        print(f"{'reached' if result.reached else 'did not reach'} {args.target_n:g} N: "
              f"{result.force_n:.3f} N at {result.depth_mm:.3f} mm after {len(result.steps)} steps")
        executor.shutdown()
        return 0 if result.reached else 1
    except KeyboardInterrupt:
        print("deformus force-servo: interrupted", file=sys.stderr)
        return 130
    finally:
        rclpy.try_shutdown()
