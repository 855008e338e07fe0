"""Encoding numpy points into sensor_msgs/PointCloud2 (rclpy or rosbags flavour).

``create_cloud`` and ``create_cloud_xyz32`` follow ``sensor_msgs_py.point_cloud2``;
``create_cloud_structured`` takes a structured array, a frame id and an integer-nanosecond
stamp. Decoding the result with :func:`msgs_adapters.read_points` gives the input back exactly
(same field names, datatypes, offsets, point_step and values).
"""
from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from msgs_adapters.errors import PointCloudLayoutError
from msgs_adapters.header import header_from
from msgs_adapters.message_classes import ClassResolver
from msgs_adapters.point_fields import (
    FLOAT32,
    FieldSpec,
    dtype_from_fields,
    field_specs,
    specs_from_dtype,
)

#: Velodyne-like per-point layout the simulator writes: x, y, z, intensity (float32, metres and
#: raw intensity), ring (uint16 beam index), 2 bytes padding, time (float32 seconds relative to
#: the header stamp). point_step 24, every field naturally aligned.
XYZIRT_DTYPE = np.dtype({
    "names": ["x", "y", "z", "intensity", "ring", "time"],
    "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f4"],
    "offsets": [0, 4, 8, 12, 16, 20],
    "itemsize": 24,
})

#: The same fields packed as velodyne_pointcloud (ROS 2) publishes them: point_step 22.
VELODYNE_PACKED_DTYPE = np.dtype({
    "names": ["x", "y", "z", "intensity", "ring", "time"],
    "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f4"],
    "offsets": [0, 4, 8, 12, 16, 18],
    "itemsize": 22,
})

_XYZ32_SPECS = [FieldSpec("x", 0, FLOAT32), FieldSpec("y", 4, FLOAT32), FieldSpec("z", 8, FLOAT32)]


def point_field(name: str, offset: int, datatype: int, count: int = 1, *, msg_cls: Any,
                typestore: Any = None) -> Any:
    """A ``sensor_msgs/PointField`` of the flavour of ``msg_cls`` (any message class or typestore)."""
    return ClassResolver(msg_cls, typestore).make(
        "sensor_msgs/msg/PointField", name=name, offset=int(offset), datatype=int(datatype), count=int(count))


def _fields_for(resolver: ClassResolver, specs: Sequence[FieldSpec]) -> list[Any]:
    cls = resolver.get("sensor_msgs/msg/PointField")
    return [cls(name=s.name, offset=s.offset, datatype=s.datatype, count=s.count) for s in specs]


def fields_from_dtype(dtype: np.dtype, *, msg_cls: Any, typestore: Any = None) -> list[Any]:
    """PointField messages describing a structured dtype (sub-arrays become ``count``)."""
    specs, _is_bigendian = specs_from_dtype(np.dtype(dtype))
    return _fields_for(ClassResolver(msg_cls, typestore), specs)


def _to_structured(points: Any, dtype: np.dtype) -> np.ndarray:
    """Points (structured array, (..., F) plain array or sequence of tuples) as ``dtype``, a new
    C-contiguous array. Integer fields are checked for values that do not fit."""
    if isinstance(points, np.ndarray) and points.dtype.names is not None:
        missing = [name for name in dtype.names if name not in points.dtype.names]
        if missing:
            raise PointCloudLayoutError(
                f"points lack field(s) {missing} named by the PointFields (points have {points.dtype.names})")
        out = np.zeros(points.shape, dtype=dtype)
        columns = {name: points[name] for name in dtype.names}
    else:
        plain = np.asarray(points if isinstance(points, np.ndarray) else list(points))
        if plain.size == 0:
            plain = plain.reshape(0, len(dtype.names))
        if plain.ndim < 2 or plain.shape[-1] != len(dtype.names):
            raise PointCloudLayoutError(
                f"points have shape {plain.shape}; expected (..., {len(dtype.names)}) for fields {dtype.names}")
        out = np.zeros(plain.shape[:-1], dtype=dtype)
        columns = {name: plain[..., k] for k, name in enumerate(dtype.names)}
    for name, column in columns.items():
        target = out.dtype.fields[name][0]
        out[name] = column
        if target.kind in "iu" and not np.array_equal(out[name], column):
            raise PointCloudLayoutError(
                f"field {name!r} ({target}) cannot hold the given values (range "
                f"[{np.min(column)}, {np.max(column)}])")
    return out


def _is_dense(points: np.ndarray) -> bool:
    for name in points.dtype.names:
        if points.dtype.fields[name][0].kind == "f" and not np.isfinite(points[name]).all():
            return False
    return True


def _cloud_from_array(resolver: ClassResolver, header: Any, specs: Sequence[FieldSpec],
                      points: np.ndarray, *, is_bigendian: bool, owned: bool,
                      is_dense: bool | None) -> Any:
    if points.ndim > 2:
        raise PointCloudLayoutError(f"points have shape {points.shape}; expected (N,) or (height, width)")
    height, width = (1, points.shape[0]) if points.ndim == 1 else points.shape
    point_step = points.dtype.itemsize
    contiguous = np.ascontiguousarray(points)
    owned = owned or contiguous is not points
    flat_bytes = contiguous.reshape(-1).view(np.uint8)
    return resolver.make(
        "sensor_msgs/msg/PointCloud2", uint8_fields={"data": flat_bytes}, owned=owned,
        header=header, height=int(height), width=int(width), fields=_fields_for(resolver, specs),
        is_bigendian=bool(is_bigendian), point_step=int(point_step), row_step=int(point_step * width),
        is_dense=bool(_is_dense(contiguous) if is_dense is None else is_dense))


def create_cloud(header: Any, fields: Iterable[Any], points: Any, *, point_step: int | None = None,
                 msg_cls: Any = None, typestore: Any = None, is_dense: bool | None = None) -> Any:
    """A PointCloud2 from a header, PointFields and points (as in sensor_msgs_py).

    Args:
        header: std_msgs/Header of either flavour; the cloud takes its flavour unless ``msg_cls``
            (a PointCloud2 class or any class of the wanted flavour) is given.
        fields: PointField-like objects (any flavour); copied into the cloud's flavour.
        points: structured array (fields matched by name), a plain ``(N, F)`` or
            ``(height, width, F)`` array (columns in the order of the scalar fields), or a sequence
            of tuples. ``(height, width)``-shaped input gives an organized cloud.
        point_step: bytes per point; default: the end of the last field.
        is_dense: default: True iff every floating-point value is finite.

    Returns:
        A little-endian PointCloud2 with ``row_step == width * point_step``.
    """
    specs = field_specs(fields)
    dtype = dtype_from_fields(specs, point_step)
    resolver = ClassResolver(msg_cls if msg_cls is not None else header, typestore)
    structured = _to_structured(points, dtype)
    if structured.ndim > 2:
        raise PointCloudLayoutError(f"points have shape {structured.shape}; expected (N,) or (height, width)")
    return _cloud_from_array(resolver, header, specs, structured, is_bigendian=False, owned=True,
                             is_dense=is_dense)


def create_cloud_xyz32(header: Any, points: Any, *, msg_cls: Any = None, typestore: Any = None) -> Any:
    """A PointCloud2 with float32 x, y, z (point_step 12), as in sensor_msgs_py.

    ``points``: ``(N, 3)`` (or a sequence of 3-tuples) gives ``height=1, width=N``; an organized
    ``(H, W, 3)`` array gives ``height=H, width=W``, row-major, which is where sensor_msgs_py
    declares ``height=W, width=H`` (docs/MSGS_ADAPTERS.md).
    """
    xyz = np.asarray(points, dtype=np.float32)
    if xyz.ndim not in (2, 3) or xyz.shape[-1] != 3:
        if xyz.size == 0:
            xyz = xyz.reshape(0, 3)
        else:
            raise PointCloudLayoutError(f"points have shape {xyz.shape}; expected (N, 3) or (H, W, 3)")
    contiguous = np.ascontiguousarray(xyz)
    owned = not (isinstance(points, np.ndarray) and np.may_share_memory(contiguous, points))
    structured = contiguous.view(dtype_from_fields(_XYZ32_SPECS, 12)).reshape(contiguous.shape[:-1])
    resolver = ClassResolver(msg_cls if msg_cls is not None else header, typestore)
    return _cloud_from_array(resolver, header, _XYZ32_SPECS, structured, is_bigendian=False,
                             owned=owned, is_dense=None)


def create_cloud_structured(structured: np.ndarray, *, frame_id: str, stamp_ns: int, msg_cls: Any,
                            typestore: Any = None, is_dense: bool | None = None) -> Any:
    """A PointCloud2 whose points are exactly the bytes of ``structured``.

    Args:
        structured: ``(N,)`` or ``(height, width)`` structured array; its dtype's names, offsets,
            itemsize (point_step, padding included) and byte order define the PointFields.
            Sub-array fields (``('ring', '<u2', (2,))``) become ``count > 1`` fields.
        frame_id: the cloud's frame.
        stamp_ns: header stamp, integer nanoseconds.
        msg_cls: ``sensor_msgs.msg.PointCloud2`` (rclpy) or a rosbags PointCloud2 class, e.g.
            ``typestore.types['sensor_msgs/msg/PointCloud2']``; nested classes are resolved as in
            :mod:`msgs_adapters.message_classes` (pass ``typestore=`` for custom typestores).
        is_dense: default: True iff every floating-point value is finite.

    Returns:
        The message; the data is a copy, never a view of ``structured``.
    """
    if not isinstance(structured, np.ndarray) or structured.dtype.names is None:
        raise PointCloudLayoutError(
            f"structured has type {type(structured).__name__} / dtype "
            f"{getattr(structured, 'dtype', None)}; expected a structured numpy array")
    specs, is_bigendian = specs_from_dtype(structured.dtype)
    dtype_from_fields(specs, structured.dtype.itemsize)  # validates overlaps and bounds
    resolver = ClassResolver(msg_cls, typestore)
    header = header_from(frame_id, stamp_ns, msg_cls, typestore=typestore)
    return _cloud_from_array(resolver, header, specs, structured, is_bigendian=is_bigendian,
                             owned=False, is_dense=is_dense)
