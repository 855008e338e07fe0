"""rclpy nodes: the only modules of dsmnet_ros that import rclpy."""
