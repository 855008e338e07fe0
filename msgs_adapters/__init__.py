"""PointCloud2 / Odometry / Pose / Path <-> numpy for rclpy and rosbags messages (numpy only)."""
