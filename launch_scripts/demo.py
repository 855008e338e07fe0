#!/usr/bin/env python3
"""The README's main job (foundation version): start the installed refiner, stream a generated
capture into it over loopback DDS, and report what happened. The benchmark/demo issue replaces
the generated stream with an embedded simulated capture and a before/after map comparison."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import rclpy
from ament_index_python.packages import get_package_prefix
from nav_msgs.msg import Odometry
from rclpy.node import Node
from sensor_msgs.msg import PointCloud2, PointField


def _cloud(stamp_ns: int, points: np.ndarray) -> PointCloud2:
    msg = PointCloud2()
    msg.header.frame_id = "velodyne"
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    msg.height, msg.width = 1, len(points)
    msg.fields = [PointField(name=n, offset=4 * i, datatype=PointField.FLOAT32, count=1)
                  for i, n in enumerate("xyz")]
    msg.point_step, msg.row_step = 12, 12 * len(points)
    msg.data = points.astype("<f4").tobytes()
    return msg


def main() -> int:
    exe = os.path.join(get_package_prefix("dsmnet_ros"), "lib", "dsmnet_ros", "refiner")
    print(f"[demo] starting {exe} (DDS domain {os.environ.get('ROS_DOMAIN_ID')}, loopback profile)")
    proc = subprocess.Popen([exe])
    rclpy.init()
    node = Node("dsmnet_demo")
    pub_points = node.create_publisher(PointCloud2, "points", 10)
    pub_odom = node.create_publisher(Odometry, "odom", 10)
    deadline = time.monotonic() + 30
    while pub_points.get_subscription_count() == 0 and time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.1)
    if pub_points.get_subscription_count() == 0:
        print("[demo] refiner did not subscribe within 30 s", file=sys.stderr)
        proc.kill()
        return 1
    rng = np.random.default_rng(0)
    n_frames = 20
    for k in range(n_frames):
        stamp = 1_000_000_000 + k * 100_000_000
        odom = Odometry()
        odom.header.frame_id, odom.child_frame_id = "odom", "velodyne"
        odom.header.stamp.sec, odom.header.stamp.nanosec = divmod(stamp, 1_000_000_000)
        odom.pose.pose.position.x = 0.05 * k
        odom.pose.pose.orientation.w = 1.0
        pub_odom.publish(odom)
        pub_points.publish(_cloud(stamp, rng.normal(size=(2000, 3)).astype(np.float32) * 5))
        rclpy.spin_once(node, timeout_sec=0.1)
    print(f"[demo] streamed {n_frames} clouds + odometry into the refiner")
    node.destroy_node()
    rclpy.try_shutdown()
    proc.send_signal(signal.SIGINT)
    rc = proc.wait(timeout=10)
    print(f"[demo] refiner exited with status {rc}")
    return rc


if __name__ == "__main__":
    sys.exit(main())
