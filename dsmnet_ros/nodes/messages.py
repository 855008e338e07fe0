"""Message <-> numpy conversions used by the refiner node, all through :mod:`msgs_adapters`.

The node never decodes or encodes point clouds, stamps or poses itself; this module only names
the few msgs_adapters calls it uses and adds in-place helpers for the hot path (filling the
pose of a re-published Odometry without building a new message).
"""
from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from dsmnet_ros.geometry.se3 import xyz_quat_from_T
from msgs_adapters import (T_from_odometry, create_cloud_xyz32, path_from_poses, read_point_times,
                           read_xyz, set_header_stamp, stamp_ns_from_header)

__all__ = ["read_xyz", "read_point_times", "stamp_ns_from_header", "set_header_stamp",
           "T_from_odometry", "fill_pose", "path_message", "cloud_message"]


def fill_pose(pose: Any, T_parent_child: np.ndarray) -> None:
    """Write a (4, 4) transform into a geometry_msgs/Pose in place."""
    xyz, q = xyz_quat_from_T(np.asarray(T_parent_child, dtype=np.float64))
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in xyz)
    pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = (float(v) for v in q)


def path_message(path_cls: Any, frame_id: str, stamp_ns: int, stamps_ns: Sequence[int],
                 poses: np.ndarray) -> Any:
    """nav_msgs/Path in ``frame_id`` from stamps (N,) and poses (N, 4, 4) ``T_frame_sensor``."""
    return path_from_poses(zip((int(s) for s in stamps_ns), poses), frame_id=frame_id,
                           msg_cls=path_cls, stamp_ns=int(stamp_ns))


def cloud_message(cloud_cls: Any, header_cls: Any, frame_id: str, stamp_ns: int, points: np.ndarray) -> Any:
    """sensor_msgs/PointCloud2 (float32 x, y, z) of (N, 3) points in ``frame_id``."""
    header = header_cls()
    header.frame_id = frame_id
    set_header_stamp(header, int(stamp_ns))
    return create_cloud_xyz32(header, np.asarray(points, dtype=np.float32), msg_cls=cloud_cls)
