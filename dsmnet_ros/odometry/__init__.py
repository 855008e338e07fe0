"""LiDAR odometry runners over a list of frames: point-to-point ICP and GICP (small_gicp), KISS-ICP.

``run_odometry(frames_points_sensor, stamps_ns, method)`` returns one ``T_world_sensor`` per
frame. The world frame is the first frame's sensor frame, or ``initial`` (the first frame's
pose) when given. These stand in for the users' odometry stacks when the simulator, the KITTI
converter and the benchmark need realistic prior poses. The synthetic 'gt+drift' source, which
needs the ground truth, lives in :mod:`dsmnet_ros.odometry.drift`.
"""
from __future__ import annotations

from dsmnet_ros.odometry.drift import DriftModel, drift_poses
from dsmnet_ros.odometry.runner import ODOMETRY_METHODS, OdometryConfig, auto_config, run_odometry

__all__ = ["ODOMETRY_METHODS", "DriftModel", "OdometryConfig", "auto_config", "drift_poses", "run_odometry"]
