"""The ``refiner`` node (minimal foundation version; the pipeline issue fills in the work).

Subscribes to ``points`` (sensor_msgs/PointCloud2) and ``odom`` (nav_msgs/Odometry), both
remappable, and follows the Jazzy ``main()`` idiom so that SIGINT exits cleanly with status 0.
"""
from __future__ import annotations

import sys

import rclpy
from nav_msgs.msg import Odometry
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import PointCloud2


class RefinerNode(Node):
    def __init__(self) -> None:
        super().__init__("refiner")
        self.frames_in = 0
        self.odom_in = 0
        self.create_subscription(PointCloud2, "points", self._on_points, qos_profile_sensor_data)
        self.create_subscription(Odometry, "odom", self._on_odom, qos_profile_sensor_data)
        self.get_logger().info("refiner ready: listening on 'points' and 'odom'")

    def _on_points(self, msg: PointCloud2) -> None:
        self.frames_in += 1

    def _on_odom(self, msg: Odometry) -> None:
        self.odom_in += 1


def main(argv: list[str] | None = None) -> int:
    rclpy.init(args=argv if argv is not None else sys.argv)
    node = RefinerNode()
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
