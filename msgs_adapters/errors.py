"""Typed errors of msgs_adapters.

msgs_adapters is usable without dsmnet_ros, so it defines its own base class. Every error is a
``ValueError`` whose message names the offending message field and its value(s); a caller (a ROS
node, a bag tool) logs it, counts the message as bad and skips it.
"""
from __future__ import annotations


class MsgsAdapterError(ValueError):
    """Base class of every error raised by msgs_adapters."""


class PointCloudLayoutError(MsgsAdapterError):
    """A PointCloud2's layout (fields, steps, data length, dtype) is invalid or unsupported."""


class MixedFieldTypesError(PointCloudLayoutError, AssertionError):
    """``read_points_numpy`` without ``dtype=`` on fields of different datatypes.

    Also an ``AssertionError``: sensor_msgs_py refuses the same input with an ``assert``, so code
    ported from it that catches ``AssertionError`` keeps working (docs/MSGS_ADAPTERS.md).
    """


class PoseMessageError(MsgsAdapterError):
    """A pose, transform, covariance or 4x4 matrix is invalid (zero quaternion, NaN, bad shape)."""


class HeaderStampError(MsgsAdapterError):
    """A header stamp is out of range (nanosec >= 1e9, seconds outside int32) or not an integer."""


class MessageClassError(MsgsAdapterError):
    """A message class (or a nested one, e.g. the Header inside it) cannot be resolved or used."""
