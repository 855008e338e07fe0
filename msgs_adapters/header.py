"""std_msgs/Header and builtin_interfaces/Time <-> integer nanoseconds, for both flavours."""
from __future__ import annotations

import operator
from typing import Any

from msgs_adapters.errors import HeaderStampError
from msgs_adapters.message_classes import ClassResolver

NS_PER_S = 1_000_000_000
_INT32_MIN, _INT32_MAX = -(2**31), 2**31 - 1


def stamp_ns_from_time(stamp: Any) -> int:
    """Integer nanoseconds of a ``builtin_interfaces/Time`` (``sec``, ``nanosec``) of either flavour."""
    try:
        sec, nanosec = int(stamp.sec), int(stamp.nanosec)
    except (AttributeError, TypeError) as err:
        raise HeaderStampError(f"stamp={stamp!r} has no integer sec/nanosec fields") from err
    if not 0 <= nanosec < NS_PER_S:
        raise HeaderStampError(f"stamp.nanosec={nanosec} is outside [0, 1e9)")
    return sec * NS_PER_S + nanosec


def stamp_ns_from_header(header: Any) -> int:
    """Integer nanoseconds of ``header.stamp`` (a Header; a bare Time is accepted too)."""
    return stamp_ns_from_time(header.stamp if hasattr(header, "stamp") else header)


def split_stamp_ns(stamp_ns: int) -> tuple[int, int]:
    """Split integer nanoseconds into ``(sec, nanosec)`` with ``0 <= nanosec < 1e9`` (floor division,
    so negative stamps keep a non-negative nanosec); sec must fit the message's int32."""
    if isinstance(stamp_ns, bool) or not hasattr(stamp_ns, "__index__"):
        raise HeaderStampError(f"stamp_ns={stamp_ns!r} is not an integer number of nanoseconds")
    stamp_ns = operator.index(stamp_ns)
    sec, nanosec = divmod(stamp_ns, NS_PER_S)
    if not _INT32_MIN <= sec <= _INT32_MAX:
        raise HeaderStampError(f"stamp_ns={stamp_ns} gives sec={sec}, outside int32")
    return sec, nanosec


def set_header_stamp(header: Any, stamp_ns: int) -> None:
    """Set ``header.stamp`` (in place) to integer nanoseconds ``stamp_ns``."""
    sec, nanosec = split_stamp_ns(stamp_ns)
    header.stamp.sec = sec
    header.stamp.nanosec = nanosec


def time_from_ns(stamp_ns: int, msg_cls_or_typestore: Any, *, typestore: Any = None) -> Any:
    """A ``builtin_interfaces/Time`` of the flavour of ``msg_cls_or_typestore``."""
    sec, nanosec = split_stamp_ns(stamp_ns)
    return ClassResolver(msg_cls_or_typestore, typestore).make(
        "builtin_interfaces/msg/Time", sec=sec, nanosec=nanosec)


def header_from(frame_id: str, stamp_ns: int, msg_cls_or_typestore: Any, *, typestore: Any = None) -> Any:
    """A ``std_msgs/Header`` of the flavour of ``msg_cls_or_typestore``.

    Args:
        frame_id: the header's frame id.
        stamp_ns: integer nanoseconds.
        msg_cls_or_typestore: a Header class, any other message class of the wanted flavour
            (e.g. PointCloud2), or a rosbags typestore (see :mod:`msgs_adapters.message_classes`).
    """
    if not isinstance(frame_id, str):
        raise HeaderStampError(f"frame_id={frame_id!r} is not a str")
    resolver = ClassResolver(msg_cls_or_typestore, typestore)
    sec, nanosec = split_stamp_ns(stamp_ns)
    stamp = resolver.make("builtin_interfaces/msg/Time", sec=sec, nanosec=nanosec)
    return resolver.make("std_msgs/msg/Header", stamp=stamp, frame_id=frame_id)
