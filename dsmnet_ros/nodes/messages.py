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
from msgs_adapters import (
    T_from_odometry,
    create_cloud_xyz32,
    header_from,
    path_from_poses,
    pose_stamped_list_from_T,
    read_point_times,
    read_xyz,
    set_header_stamp,
    stamp_ns_from_header,
)

__all__ = ["read_xyz", "read_point_times", "stamp_ns_from_header", "set_header_stamp",
           "T_from_odometry", "fill_pose", "path_message", "cloud_message", "PathCache"]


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


class PathCache:
    """Builds the nav_msgs/Path of the whole trajectory, reusing the PoseStamped of every pose
    that did not change since the last build (same stamp, bit-identical pose).

    A Path of N poses cost about 0.3 ms per pose to build from scratch in rclpy one by one (1.7 s
    for 6,000 keyframes on this machine), and the node publishes one per window; iSAM2 leaves the
    estimates of keyframes far from the new factors untouched, so most PoseStamped are reused.
    After a loop closure nearly every pose moves: the changed ones are built in one batch
    (``msgs_adapters.pose_stamped_list_from_T``, 6-7x faster: 2,000 poses 0.50 -> 0.075 s; in a
    10-minute lapping drive the one-by-one rebuilds were 29% of the worker's samples). The
    message is the one :func:`path_message` gives for the same input.
    """

    def __init__(self) -> None:
        self._stamps = np.zeros(0, dtype=np.int64)
        self._poses = np.zeros((0, 4, 4))
        self._stamped: list[Any] = []
        self._frame_id: str | None = None

    def message(self, path_cls: Any, frame_id: str, stamp_ns: int, stamps_ns: np.ndarray,
                poses: np.ndarray) -> Any:
        """nav_msgs/Path in ``frame_id`` from stamps (N,) and poses (N, 4, 4) ``T_frame_sensor``."""
        stamps_ns = np.asarray(stamps_ns, dtype=np.int64)
        poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
        n, m = len(stamps_ns), min(len(stamps_ns), len(self._stamps))
        if frame_id != self._frame_id:
            m = 0
        same = np.zeros(n, dtype=bool)
        same[:m] = (stamps_ns[:m] == self._stamps[:m]) & np.all(poses[:m] == self._poses[:m], axis=(1, 2))
        stamped = self._stamped[:m] + [None] * (n - m)
        changed = np.flatnonzero(~same)
        for i, msg in zip(changed, pose_stamped_list_from_T(poses[changed], stamps_ns[changed], frame_id=frame_id,
                                                             msg_cls=path_cls)):
            stamped[i] = msg
        self._stamps, self._poses, self._stamped, self._frame_id = stamps_ns.copy(), poses.copy(), stamped, frame_id
        msg = path_cls()
        msg.header = header_from(frame_id, int(stamp_ns), path_cls)
        msg.poses = list(stamped)
        return msg


def cloud_message(cloud_cls: Any, header_cls: Any, frame_id: str, stamp_ns: int, points: np.ndarray) -> Any:
    """sensor_msgs/PointCloud2 (float32 x, y, z) of (N, 3) points in ``frame_id``."""
    header = header_cls()
    header.frame_id = frame_id
    set_header_stamp(header, int(stamp_ns))
    return create_cloud_xyz32(header, np.asarray(points, dtype=np.float32), msg_cls=cloud_cls)
