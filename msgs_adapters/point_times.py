"""Per-point time of a PointCloud2, as float64 seconds relative to the header stamp (for deskewing).

Drivers name and encode per-point time differently; :func:`detect_time_encoding` finds the field
and its unit, :func:`read_point_times` converts it.

==========================  ============  ========  =========================================
driver / layout             field         type      encoding
==========================  ============  ========  =========================================
Velodyne (velodyne_driver)  ``time``      FLOAT32   seconds relative to the stamp
Ouster (ouster-ros)         ``t``         UINT32    nanoseconds relative to the stamp
Hesai (HesaiLidar_ROS_2.0)  ``timestamp`` FLOAT64   absolute seconds
Livox (livox_ros_driver2)   ``timestamp`` FLOAT64   absolute nanoseconds
Livox (converted, FAST-LIO) ``offset_time`` UINT32  nanoseconds relative to the stamp
KITTI-converted             (none)        -         no per-point time: returns ``None``
==========================  ============  ========  =========================================

Detection rules (``unit=None``):

* the field is the first present of :data:`TIME_FIELD_NAMES` (exact, case-insensitive);
* integer datatypes: nanoseconds relative to the stamp;
* FLOAT64 whose values all lie within ``max_offset_s`` of the stamp read as seconds: absolute
  seconds; within ``max_offset_s`` of the stamp read as nanoseconds: absolute nanoseconds
  (only when the stamp is more than ``2 * max_offset_s`` from zero, else the two readings
  overlap and the values are taken as relative);
* otherwise (and always for FLOAT32, which cannot hold an absolute time to better than minutes):
  relative seconds when ``max |value| <= max_offset_s``, else relative nanoseconds.

Whatever the unit, every finite result must lie within ``max_offset_s`` of the stamp, or
:class:`PointCloudLayoutError` is raised: a cloud whose header stamp is unset (0) while its
points carry absolute times, say, is reported rather than turned into garbage. NaN times stay NaN.
"""
from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np

from msgs_adapters.errors import PointCloudLayoutError
from msgs_adapters.header import NS_PER_S, stamp_ns_from_header
from msgs_adapters.point_cloud2_read import cloud_layout, finite_xyz_mask, read_points
from msgs_adapters.point_fields import DATATYPE_NAMES, FLOAT32, FLOAT64, FieldSpec

#: Candidate names of a per-point time field, in priority order (matched case-insensitively).
TIME_FIELD_NAMES: tuple[str, ...] = (
    "t", "time", "timestamp", "time_stamp", "offset_time", "time_offset", "ts", "stamp")

#: Units :func:`read_point_times` understands (``unit=``).
TIME_UNITS: tuple[str, ...] = ("relative_s", "relative_ns", "relative_us", "absolute_s", "absolute_ns")


class TimeEncoding(NamedTuple):
    """Which field holds per-point time and how it is encoded."""

    field: FieldSpec
    unit: str  # one of TIME_UNITS


def find_time_field(cloud: Any) -> FieldSpec | None:
    """The per-point time field of ``cloud`` (see :data:`TIME_FIELD_NAMES`), or None."""
    by_lower = {spec.name.lower(): spec for spec in cloud_layout(cloud).specs}
    for candidate in TIME_FIELD_NAMES:
        if candidate in by_lower:
            return by_lower[candidate]
    return None


def _raw_times(cloud: Any, field: FieldSpec) -> np.ndarray:
    grid = read_points(cloud, [field.name], reshape_organized_cloud=True)
    return grid[field.name].reshape(-1).astype(np.float64)


def _finite_range(values: np.ndarray) -> tuple[float, float] | None:
    """(min, max) of the finite values, or None when there are none. One min and one max pass
    over the array in the usual all-finite case."""
    if values.size == 0:
        return None
    low, high = float(values.min()), float(values.max())
    if math.isfinite(low) and math.isfinite(high):
        return low, high
    finite = values[np.isfinite(values)]
    return (float(finite.min()), float(finite.max())) if finite.size else None


def _detect_unit(value_range: tuple[float, float] | None, field: FieldSpec, stamp_ns: int,
                 max_offset_s: float) -> str:
    if field.datatype not in (FLOAT32, FLOAT64):  # integer offsets
        return "relative_ns"
    if value_range is None:
        return "relative_s"
    low, high = value_range
    # Absolute and relative readings are told apart by the stamp; within 2 * max_offset_s of
    # time zero (simulation time) the two windows overlap and relative wins.
    if field.datatype == FLOAT64 and abs(stamp_ns) > 2 * max_offset_s * NS_PER_S:
        stamp_s = stamp_ns / NS_PER_S
        if low - stamp_s >= -max_offset_s and high - stamp_s <= max_offset_s:
            return "absolute_s"
        max_offset_ns = max_offset_s * NS_PER_S
        if low - stamp_ns >= -max_offset_ns and high - stamp_ns <= max_offset_ns:
            return "absolute_ns"
    return "relative_s" if max(abs(low), abs(high)) <= max_offset_s else "relative_ns"


def _to_seconds(values: np.ndarray | float, unit: str, stamp_ns: int) -> np.ndarray | float:
    """Raw time values in ``unit`` -> float64 seconds relative to ``stamp_ns`` (an increasing
    affine map, so it maps the range of the values onto the range of the result)."""
    if unit == "relative_s":
        return values
    if unit == "relative_ns":
        return values * 1e-9
    if unit == "relative_us":
        return values * 1e-6
    if unit == "absolute_s":
        sec, nanosec = divmod(stamp_ns, NS_PER_S)
        return (values - sec) - nanosec * 1e-9
    return (values - float(stamp_ns)) * 1e-9  # absolute_ns


def detect_time_encoding(cloud: Any, *, max_offset_s: float = 1.0) -> TimeEncoding | None:
    """Find the per-point time field and its unit (rules in the module docstring), or None."""
    field = find_time_field(cloud)
    if field is None:
        return None
    _check_time_field(field)
    value_range = _finite_range(_raw_times(cloud, field))
    return TimeEncoding(field, _detect_unit(value_range, field, stamp_ns_from_header(cloud.header), max_offset_s))


def _check_time_field(field: FieldSpec) -> None:
    if field.count != 1:
        raise PointCloudLayoutError(f"time field {field.name!r} has count={field.count}; expected 1")


def read_point_times(cloud: Any, *, skip_nans: bool = False, unit: str | None = None,
                     max_offset_s: float = 1.0) -> np.ndarray | None:
    """Per-point time in float64 seconds relative to ``cloud.header.stamp``.

    Args:
        cloud: sensor_msgs/PointCloud2 (rclpy or rosbags).
        skip_nans: keep only points with finite x, y, z, so the result lines up row for row with
            ``read_xyz(cloud, skip_nans=True)``.
        unit: force one of :data:`TIME_UNITS` instead of detecting it.
        max_offset_s: the largest plausible |time - stamp| in seconds (detection and check).

    Returns:
        ``(N,)`` float64 seconds (N = height * width, or the finite-xyz count), point order as in
        :func:`read_points`; ``None`` when the cloud has no time field.

    Raises:
        PointCloudLayoutError: time field with count > 1, unknown ``unit``, or times further than
            ``max_offset_s`` from the stamp.
    """
    field = find_time_field(cloud)
    if field is None:
        return None
    _check_time_field(field)
    if unit is not None and unit not in TIME_UNITS:
        raise PointCloudLayoutError(f"unit={unit!r} is not one of {TIME_UNITS}")
    stamp_ns = stamp_ns_from_header(cloud.header)
    values = _raw_times(cloud, field)
    value_range = _finite_range(values)
    unit = unit or _detect_unit(value_range, field, stamp_ns, max_offset_s)
    seconds = _to_seconds(values, unit, stamp_ns)
    if value_range is not None:
        low_s, high_s = (_to_seconds(v, unit, stamp_ns) for v in value_range)
        if max(abs(low_s), abs(high_s)) > max_offset_s:
            raise PointCloudLayoutError(
                f"time field {field.name!r} ({DATATYPE_NAMES[field.datatype]}, read as {unit}) spans "
                f"[{value_range[0]!r}, {value_range[1]!r}], i.e. [{low_s:.6g}, {high_s:.6g}] s, more than "
                f"max_offset_s={max_offset_s} from header stamp {stamp_ns} ns; pass unit= or "
                "max_offset_s= if that is intended")
    if skip_nans:
        seconds = seconds[finite_xyz_mask(cloud)]
    return seconds
