"""A test-side rclpy driver for the refiner node: publishes inputs, collects every output.

Real DDS (the loopback profile from conftest), real messages built with msgs_adapters.
"""
from __future__ import annotations

import time
from typing import Any

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry, Path
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from ros_helpers import wait_for
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Header
from std_srvs.srv import Trigger

import msgs_adapters as ma

RELIABLE = QoSProfile(depth=200, reliability=ReliabilityPolicy.RELIABLE)
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)


def cloud_xyz(points: np.ndarray, stamp_ns: int, frame_id: str = "lidar") -> PointCloud2:
    header = Header()
    header.frame_id = frame_id
    ma.set_header_stamp(header, int(stamp_ns))
    return ma.create_cloud_xyz32(header, np.asarray(points, dtype=np.float32), msg_cls=PointCloud2)


def odometry(T_odom_sensor: np.ndarray, stamp_ns: int, frame_id: str = "odom", child: str = "lidar") -> Odometry:
    return ma.odometry_from_T(T_odom_sensor, stamp_ns=int(stamp_ns), frame_id=frame_id,
                              child_frame_id=child, msg_cls=Odometry)


class Driver:
    """Publishers on /points, /odom, /clock; subscribers on every refiner output; service clients."""

    def __init__(self, name: str = "refiner_test_driver", node_ns: str = "/refiner") -> None:
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = Node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.pub_points = self.node.create_publisher(PointCloud2, "/points", RELIABLE)
        self.pub_odom = self.node.create_publisher(Odometry, "/odom", RELIABLE)
        self.pub_clock = self.node.create_publisher(Clock, "/clock", 10)
        self.received: dict[str, list[Any]] = {"cloud": [], "odometry": [], "path": [], "diagnostics": [], "map": []}
        self.node.create_subscription(PointCloud2, f"{node_ns}/cloud", self.received["cloud"].append, RELIABLE)
        self.node.create_subscription(Odometry, f"{node_ns}/odometry", self.received["odometry"].append, RELIABLE)
        self.node.create_subscription(Path, f"{node_ns}/path", self.received["path"].append, RELIABLE)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self.received["diagnostics"].append, RELIABLE)
        self.save_client = self.node.create_client(Trigger, f"{node_ns}/save_map")
        self.reset_client = self.node.create_client(Trigger, f"{node_ns}/reset")
        self.node_ns = node_ns

    def spin(self, timeout_s: float = 0.01) -> None:
        self.executor.spin_once(timeout_sec=timeout_s)

    def wait(self, predicate, timeout_s: float) -> bool:
        return wait_for(predicate, timeout_s, spin=self.spin, period_s=0.0)

    def wait_connected(self, timeout_s: float = 30.0) -> bool:
        return self.wait(lambda: self.pub_points.get_subscription_count() > 0
                         and self.pub_odom.get_subscription_count() > 0
                         and self.node.count_publishers(f"{self.node_ns}/cloud") > 0
                         and self.node.count_publishers(f"{self.node_ns}/path") > 0
                         and self.node.count_publishers(f"{self.node_ns}/odometry") > 0, timeout_s)

    def publish_clock(self, stamp_ns: int) -> None:
        msg = Clock()
        msg.clock.sec, msg.clock.nanosec = divmod(int(stamp_ns), 1_000_000_000)
        self.pub_clock.publish(msg)

    def pace(self, seconds: float) -> None:
        """Spin for ``seconds`` (keeps the outputs flowing in while we publish)."""
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self.spin(0.002)

    def odometry_then_cloud_burst(self, capture, n: int, *, paced: int = 0) -> None:
        """All ``n`` odometry messages of a capture, then its clouds at once (the first ``paced``
        at 10 Hz, so that the node learns the stream's period): the worker falls behind."""
        for i in range(n):
            self.pub_odom.publish(odometry(capture.T_odom_sensor[i], capture.stamps_ns[i]))
        self.pace(0.3)
        for i in range(n):
            self.pub_points.publish(cloud_xyz(capture.clouds_sensor[i], capture.stamps_ns[i]))
            if i < paced:
                self.pace(0.1)

    def call(self, client, timeout_s: float = 10.0) -> Trigger.Response:
        if not client.wait_for_service(timeout_sec=timeout_s):
            raise TimeoutError(f"service {client.srv_name} not available")
        future = client.call_async(Trigger.Request())
        if not self.wait(future.done, timeout_s):
            raise TimeoutError(f"service {client.srv_name} did not answer")
        return future.result()

    def diagnostics(self) -> dict[str, str]:
        """Key/values of the newest refiner diagnostics status ({} if none yet)."""
        for msg in reversed(self.received["diagnostics"]):
            for status in msg.status:
                if status.name.startswith("refiner"):
                    return {kv.key: kv.value for kv in status.values}
        return {}

    def subscribe_map(self) -> list[PointCloud2]:
        """A late-joining transient-local subscription to ~/map."""
        self.node.create_subscription(PointCloud2, f"{self.node_ns}/map", self.received["map"].append, LATCHED)
        return self.received["map"]

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)
