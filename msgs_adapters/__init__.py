"""PointCloud2 / Odometry / Pose / Path / Header <-> numpy, for rclpy and rosbags messages.

numpy only: no rclpy import, no dsmnet_ros import. Every function works on rclpy message
objects and on rosbags message dataclasses alike, by duck typing; builders take the message
class of the wanted flavour (``msg_cls``) and, for rosbags, optionally ``typestore=`` (see
:mod:`msgs_adapters.message_classes`). See docs/MSGS_ADAPTERS.md.
"""
from __future__ import annotations

from msgs_adapters.errors import (
    HeaderStampError,
    MessageClassError,
    MixedFieldTypesError,
    MsgsAdapterError,
    PointCloudLayoutError,
    PoseMessageError,
)
from msgs_adapters.header import header_from, set_header_stamp, split_stamp_ns, stamp_ns_from_header, time_from_ns
from msgs_adapters.point_cloud2_read import (
    cloud_layout,
    finite_xyz_mask,
    read_points,
    read_points_list,
    read_points_numpy,
    read_xyz,
    structured_to_plain,
    xyz_view,
)
from msgs_adapters.point_cloud2_write import (
    VELODYNE_PACKED_DTYPE,
    XYZIRT_DTYPE,
    create_cloud,
    create_cloud_structured,
    create_cloud_xyz32,
    fields_from_dtype,
    point_field,
)
from msgs_adapters.point_fields import (
    FLOAT32,
    FLOAT64,
    INT8,
    INT16,
    INT32,
    UINT8,
    UINT16,
    UINT32,
    FieldSpec,
    dtype_from_fields,
)
from msgs_adapters.point_times import (
    TIME_FIELD_NAMES,
    TIME_UNITS,
    TimeEncoding,
    detect_time_encoding,
    find_time_field,
    read_point_times,
)
from msgs_adapters.poses import (
    T_from_odometry,
    T_from_pose,
    T_from_pose_stamped,
    T_from_pose_with_covariance_stamped,
    T_from_transform,
    T_from_transform_stamped,
    covariance6x6,
    odometry_from_T,
    path_from_poses,
    pose_from_T,
    pose_stamped_from_T,
    pose_stamped_list_from_T,
    pose_with_covariance_stamped_from_T,
    poses_from_path,
    transform_from_T,
    transform_stamped_from_T,
    twist_from_odometry,
)
from msgs_adapters.quaternion import quaternion_from_rotation, rotation_from_quaternion

__all__ = [
    "FLOAT32", "FLOAT64", "INT8", "INT16", "INT32", "UINT8", "UINT16", "UINT32",
    "TIME_FIELD_NAMES", "TIME_UNITS", "VELODYNE_PACKED_DTYPE", "XYZIRT_DTYPE",
    "FieldSpec", "HeaderStampError", "MessageClassError", "MixedFieldTypesError", "MsgsAdapterError",
    "PointCloudLayoutError",
    "PoseMessageError", "TimeEncoding",
    "T_from_odometry", "T_from_pose", "T_from_pose_stamped", "T_from_pose_with_covariance_stamped",
    "T_from_transform", "T_from_transform_stamped",
    "cloud_layout", "covariance6x6", "create_cloud", "create_cloud_structured", "create_cloud_xyz32",
    "detect_time_encoding", "dtype_from_fields", "fields_from_dtype", "find_time_field", "finite_xyz_mask",
    "header_from", "odometry_from_T", "path_from_poses", "point_field", "pose_from_T", "pose_stamped_from_T",
    "pose_stamped_list_from_T",
    "pose_with_covariance_stamped_from_T", "poses_from_path", "quaternion_from_rotation", "read_point_times",
    "read_points", "read_points_list", "read_points_numpy", "read_xyz", "rotation_from_quaternion", "set_header_stamp",
    "split_stamp_ns", "stamp_ns_from_header", "structured_to_plain", "time_from_ns", "transform_from_T",
    "transform_stamped_from_T", "twist_from_odometry", "xyz_view",
]
