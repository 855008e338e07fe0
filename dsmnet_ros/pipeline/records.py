"""Decoded input records: what every transport hands to :class:`~dsmnet_ros.pipeline.session.RefinerSession`.

A :class:`CloudRecord` or :class:`OdometryRecord` is a message reduced to numpy and strings. The
node (rclpy messages) and ``refine-bag`` (rosbags messages) build them with the same two
functions, :func:`cloud_record` and :func:`odometry_record`, through :mod:`msgs_adapters` (numpy
only, duck-typed over both message flavours), so a message reads the same online and offline.

Errors: a message that cannot be read at all (no x/y/z, a broken layout, a bad stamp, a pose
that is not a rotation) raises :class:`MalformedMessageError`; the caller counts it with
``session.drop("malformed", ...)``. A point-time field that cannot be used is *not* an error: the
record carries ``times_error`` and the session decides (the cloud is kept, not deskewed, and the
event is reported), the same for both transports.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from dsmnet_ros.errors import DsmnetError
from msgs_adapters import MsgsAdapterError, T_from_odometry, read_point_times, read_xyz, stamp_ns_from_header

#: what a message that cannot be decoded raises inside msgs_adapters (or by a missing attribute)
DECODE_ERRORS = (MsgsAdapterError, ValueError, TypeError, AttributeError)


class MalformedMessageError(DsmnetError):
    """A message that cannot be decoded into a record (counted as ``drops.malformed``)."""


@dataclass(frozen=True)
class CloudRecord:
    """One decoded cloud.

    ``points``: (N, 3) float32 in ``frame_id`` (non-finite rows kept: the core removes and counts
    them). ``point_times_s``: (N,) float64 seconds relative to ``stamp_ns`` or None (no time field,
    or not asked for). ``times_error``: why the time field could not be used, or None.
    """

    stamp_ns: int
    points: np.ndarray
    point_times_s: np.ndarray | None = None
    frame_id: str = ""
    times_error: str | None = None


@dataclass(frozen=True)
class OdometryRecord:
    """One decoded odometry message: ``T_odom_sensor`` (4, 4) float64 of ``child_frame_id`` in
    ``frame_id``; ``covariance`` (6, 6) ROS-order pose covariance or None."""

    stamp_ns: int
    T_odom_sensor: np.ndarray
    covariance: np.ndarray | None = None
    frame_id: str = ""
    child_frame_id: str = ""


def cloud_record(msg: Any, *, point_times: bool) -> CloudRecord:
    """A sensor_msgs/PointCloud2 (rclpy or rosbags) as a :class:`CloudRecord`.

    ``point_times``: read the per-point time field (when the session deskews,
    ``session.wants_point_times``). Raises :class:`MalformedMessageError`.
    """
    try:
        stamp_ns = stamp_ns_from_header(msg.header)
        points = read_xyz(msg, skip_nans=False)
        frame_id = str(msg.header.frame_id)
    except DECODE_ERRORS as err:
        raise MalformedMessageError(f"malformed PointCloud2: {err}") from err
    times, times_error = None, None
    if point_times:
        try:
            times = read_point_times(msg)
        except DECODE_ERRORS as err:  # a bad time field only costs the deskew
            times_error = str(err)
    return CloudRecord(stamp_ns, points, times, frame_id, times_error)


def odometry_record(msg: Any) -> OdometryRecord:
    """A nav_msgs/Odometry (rclpy or rosbags) as an :class:`OdometryRecord`; raises
    :class:`MalformedMessageError`."""
    try:
        stamp_ns = stamp_ns_from_header(msg.header)
        T_odom_sensor = T_from_odometry(msg)
        covariance = np.asarray(msg.pose.covariance, dtype=np.float64)
        covariance = covariance.reshape(6, 6) if covariance.size == 36 else covariance  # the core checks it
        frame_id, child = str(msg.header.frame_id), str(msg.child_frame_id)
    except DECODE_ERRORS as err:
        raise MalformedMessageError(f"malformed Odometry: {err}") from err
    return OdometryRecord(stamp_ns, T_odom_sensor, covariance, frame_id, child)
