"""Message <-> numpy conversions used by the refiner node, all through :mod:`msgs_adapters`.

The node never decodes or encodes messages itself: clouds, headers and point times go through
msgs_adapters. The pose helpers (Odometry / Path) are taken from msgs_adapters when it exports
them and otherwise fall back to the small equivalents below (same conventions: float64 4x4
``T_parent_child``, quaternions (x, y, z, w), non-unit ones normalized, zero/non-finite raise).
"""
from __future__ import annotations

import importlib
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from dsmnet_ros.geometry.se3 import T_from_xyz_quat, xyz_quat_from_T
from msgs_adapters.header import set_header_stamp, stamp_ns_from_header
from msgs_adapters.point_cloud2_read import read_xyz
from msgs_adapters.point_cloud2_write import create_cloud_xyz32
from msgs_adapters.point_times import read_point_times

__all__ = ["read_xyz", "read_point_times", "stamp_ns_from_header", "set_header_stamp",
           "create_cloud_xyz32", "T_from_odometry", "fill_pose", "path_message", "cloud_message"]

_POSE_MODULES = ("msgs_adapters", "msgs_adapters.pose", "msgs_adapters.poses", "msgs_adapters.odometry")


def _adapter(name: str) -> Callable[..., Any] | None:
    for module_name in _POSE_MODULES:
        try:
            module = importlib.import_module(module_name)
        except ImportError:
            continue
        fn = getattr(module, name, None)
        if callable(fn):
            return fn
    return None


def _T_from_pose_fallback(pose: Any) -> np.ndarray:
    p, q = pose.position, pose.orientation
    return T_from_xyz_quat(np.array([p.x, p.y, p.z]), np.array([q.x, q.y, q.z, q.w]))


def T_from_odometry(msg: Any) -> np.ndarray:
    """(4, 4) float64 ``T_<header.frame_id>_<child_frame_id>`` of a nav_msgs/Odometry."""
    fn = _adapter("T_from_odometry")
    if fn is not None:
        return np.asarray(fn(msg), dtype=np.float64)
    return _T_from_pose_fallback(msg.pose.pose)


def fill_pose(pose: Any, T_parent_child: np.ndarray) -> None:
    """Write a (4, 4) transform into a geometry_msgs/Pose in place."""
    xyz, q = xyz_quat_from_T(np.asarray(T_parent_child, dtype=np.float64))
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in xyz)
    pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = (float(v) for v in q)


def path_message(path_cls: Any, pose_stamped_cls: Any, frame_id: str, stamp_ns: int,
                 stamps_ns: Sequence[int], poses: np.ndarray) -> Any:
    """nav_msgs/Path in ``frame_id`` from stamps (N,) and poses (N, 4, 4)."""
    msg = path_cls()
    msg.header.frame_id = frame_id
    set_header_stamp(msg.header, int(stamp_ns))
    items = []
    for stamp, T in zip(stamps_ns, poses):
        ps = pose_stamped_cls()
        ps.header.frame_id = frame_id
        set_header_stamp(ps.header, int(stamp))
        fill_pose(ps.pose, T)
        items.append(ps)
    msg.poses = items
    return msg


def cloud_message(cloud_cls: Any, header_cls: Any, frame_id: str, stamp_ns: int, points: np.ndarray) -> Any:
    """sensor_msgs/PointCloud2 (float32 x, y, z) of (N, 3) points in ``frame_id``."""
    header = header_cls()
    header.frame_id = frame_id
    set_header_stamp(header, int(stamp_ns))
    return create_cloud_xyz32(header, np.asarray(points, dtype=np.float32), msg_cls=cloud_cls)
