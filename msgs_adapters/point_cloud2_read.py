"""Decoding sensor_msgs/PointCloud2 into numpy, zero-copy where the buffer allows.

Names and signatures follow ``sensor_msgs_py.point_cloud2`` (``read_points``,
``read_points_numpy``, ``read_points_list``), with its two faults fixed: inputs are checked with typed errors instead
of ``assert``, and organized clouds reshape to ``(height, width)``. Works on rclpy messages and
rosbags dataclasses alike (duck typing on ``fields``, ``point_step``, ``row_step``, ``data``...).

Point order is row-major: index ``v * width + u`` for row ``v`` and column ``u``.
"""
from __future__ import annotations

import collections
import functools
from collections.abc import Iterable, Sequence
from typing import Any, NamedTuple

import numpy as np

from msgs_adapters.errors import MixedFieldTypesError, PointCloudLayoutError
from msgs_adapters.point_fields import (
    DATATYPE_TO_DTYPE,
    FIELDS_METADATA_KEY,
    FieldSpec,
    dtype_from_fields,
    expanded_names,
    field_specs,
)


class CloudLayout(NamedTuple):
    """The validated geometry of a PointCloud2 (plain values)."""

    height: int
    width: int
    point_step: int
    row_step: int
    is_bigendian: bool
    specs: list[FieldSpec]
    dtype: np.dtype  # all fields, cloud byte order, itemsize == point_step


def cloud_layout(cloud: Any) -> CloudLayout:
    """Validate a PointCloud2's steps and fields against its data length.

    Raises:
        PointCloudLayoutError: bad steps, data length != row_step * height, bad fields.
    """
    try:
        height, width = int(cloud.height), int(cloud.width)
        point_step, row_step = int(cloud.point_step), int(cloud.row_step)
        is_bigendian = bool(cloud.is_bigendian)
        fields = cloud.fields
    except (AttributeError, TypeError, ValueError) as err:
        raise PointCloudLayoutError(f"cloud={type(cloud).__name__} is not a PointCloud2 ({err})") from err
    if height < 0 or width < 0:
        raise PointCloudLayoutError(f"height={height}, width={width}: negative size")
    if width > 0 and point_step == 0:
        raise PointCloudLayoutError(f"point_step=0 with width={width}")
    if row_step < width * point_step:
        raise PointCloudLayoutError(
            f"row_step={row_step} < width * point_step = {width} * {point_step} = {width * point_step}")
    length = _data_bytes(cloud.data).size
    if length != row_step * height:
        raise PointCloudLayoutError(
            f"len(data)={length} != row_step * height = {row_step} * {height} = {row_step * height}")
    specs = field_specs(fields)
    dtype = dtype_from_fields(specs, point_step, is_bigendian=is_bigendian)  # validates the fields
    return CloudLayout(height, width, point_step, row_step, is_bigendian, specs, dtype)


def _data_bytes(data: Any) -> np.ndarray:
    """The data field as a flat uint8 array: zero-copy over a byte buffer (rclpy's
    ``array.array('B')``, rosbags' uint8 ndarray, ``bytes``), else converted from a sequence of
    ints (a hand-built message)."""
    try:
        view = memoryview(data)
    except TypeError:
        view = None
    if view is not None and view.itemsize == 1 and view.format in ("B", "b", "c") and view.c_contiguous:
        return np.frombuffer(view if view.ndim == 1 and view.format == "B" else view.cast("B"), dtype=np.uint8)
    try:
        values = np.asarray(data)
        if values.dtype.kind not in "iub" or (values.size and (values.min() < 0 or values.max() > 255)):
            raise PointCloudLayoutError(
                f"data has dtype {values.dtype} / values outside 0..255; expected bytes (uint8)")
        return values.astype(np.uint8).reshape(-1)
    except (TypeError, ValueError, OverflowError) as err:
        if isinstance(err, PointCloudLayoutError):
            raise
        raise PointCloudLayoutError(f"data of type {type(data).__name__} is not a byte buffer ({err})") from err


def _select_dtype(full_dtype: np.dtype, layout: CloudLayout, field_names: Iterable[str] | None) -> np.dtype:
    if field_names is None:
        return full_dtype
    if isinstance(field_names, str):
        field_names = [field_names]
    return _selected_dtype(full_dtype, tuple(layout.specs), tuple(field_names))


@functools.lru_cache(maxsize=256)
def _selected_dtype(full_dtype: np.dtype, specs: tuple[FieldSpec, ...], field_names: tuple[str, ...]) -> np.dtype:
    """``full_dtype`` restricted to ``field_names`` (same offsets and itemsize); cached per layout."""
    expansion = expanded_names(specs)
    selected: list[str] = []
    for name in field_names:
        if name in selected or (name in expansion and expansion[name][0] in selected):
            raise PointCloudLayoutError(f"field_names={list(field_names)} lists {name!r} twice")
        if name in expansion:
            selected.extend(expansion[name])
        elif name in full_dtype.names:
            selected.append(name)
        else:
            raise PointCloudLayoutError(
                f"field_names contains {name!r}, not a field of the cloud (fields: {list(expansion)})")
    chosen = set(selected)
    kept_specs = tuple(spec for spec, sub_names in zip(specs, expansion.values(), strict=True)
                       if chosen.issuperset(sub_names))
    return np.dtype({"names": selected,
                     "formats": [full_dtype.fields[n][0] for n in selected],
                     "offsets": [full_dtype.fields[n][1] for n in selected],
                     "itemsize": full_dtype.itemsize},
                    metadata={FIELDS_METADATA_KEY: kept_specs})


def _grid_view(cloud: Any, layout: CloudLayout, dtype: np.dtype) -> np.ndarray:
    """(height, width) array of ``dtype`` over the message buffer (a view; no copy)."""
    raw = _data_bytes(cloud.data)
    if layout.height * layout.width == 0:
        return np.zeros((layout.height, layout.width), dtype=dtype)
    return np.ndarray(shape=(layout.height, layout.width), dtype=dtype, buffer=raw,
                      offset=0, strides=(layout.row_step, layout.point_step))


def _finite_mask(points: np.ndarray) -> np.ndarray:
    """True where every floating-point field of a structured array is finite."""
    mask = np.ones(points.shape, dtype=bool)
    for name in points.dtype.names:
        if points.dtype.fields[name][0].kind == "f":
            mask &= np.isfinite(points[name])
    return mask


def read_points(cloud: Any, field_names: Iterable[str] | None = None, skip_nans: bool = False,
                uvs: Sequence[tuple[int, int]] | np.ndarray | None = None,
                reshape_organized_cloud: bool = False) -> np.ndarray:
    """Points of a PointCloud2 as a structured numpy array.

    Args:
        cloud: sensor_msgs/PointCloud2 (rclpy or rosbags).
        field_names: fields to keep (a ``count > 1`` field name selects all its ``name_<k>``);
            default all. The dtype keeps the message's offsets and ``itemsize == point_step``.
        skip_nans: drop points where a selected floating-point field is NaN or +-inf.
        uvs: only these points, in this order: (K, 2) (u, v) = (column, row) pairs, or (K,)
            flat row-major indices (sensor_msgs_py's actual behaviour).
        reshape_organized_cloud: return shape ``(height, width)`` instead of ``(height * width,)``.

    Returns:
        Structured array, fields in the cloud's byte order. A zero-copy view of ``cloud.data``
        when the rows are unpadded (``row_step == width * point_step``) or reshaped, no points are
        skipped and no uvs are given; otherwise a copy.

    Raises:
        PointCloudLayoutError: invalid layout (see :func:`cloud_layout`), unknown field name,
            or skip_nans/uvs combined with reshape_organized_cloud.
    """
    layout = cloud_layout(cloud)
    dtype = _select_dtype(layout.dtype, layout, field_names)
    grid = _grid_view(cloud, layout, dtype)
    if reshape_organized_cloud:
        if skip_nans or uvs is not None:
            raise PointCloudLayoutError(
                "reshape_organized_cloud=True cannot be combined with skip_nans=True or uvs "
                "(the result would no longer be a (height, width) grid)")
        return grid
    if uvs is not None:
        points = grid[_uv_rows_cols(uvs, layout)]
    else:
        points = grid.reshape(-1)  # a view when rows are unpadded, else a copy
    if skip_nans:
        points = points[_finite_mask(points)]
    return points


def _uv_rows_cols(uvs: Any, layout: CloudLayout) -> tuple[np.ndarray, np.ndarray]:
    """(rows, cols) index arrays for ``uvs``: (K, 2) (u, v) = (column, row) pairs, or a 1-D
    sequence of flat row-major indices (what sensor_msgs_py actually does with ``uvs``)."""
    try:
        indices = np.asarray(uvs if isinstance(uvs, np.ndarray) else list(uvs), dtype=np.int64)
    except (TypeError, ValueError) as err:
        raise PointCloudLayoutError(f"uvs={uvs!r} is not integer (u, v) pairs or flat indices") from err
    if indices.ndim == 1:
        n_points = layout.height * layout.width
        bad = (indices < 0) | (indices >= n_points)
        if bad.any():
            raise PointCloudLayoutError(
                f"uvs[{int(np.argmax(bad))}]={int(indices[np.argmax(bad)])} outside 0..{n_points - 1} "
                f"(height={layout.height}, width={layout.width})")
        return np.divmod(indices, max(layout.width, 1))
    if indices.ndim != 2 or indices.shape[1] != 2:
        raise PointCloudLayoutError(f"uvs has shape {indices.shape}; expected (K, 2) (u, v) pairs or (K,) indices")
    bad = (indices[:, 0] < 0) | (indices[:, 0] >= layout.width) | (indices[:, 1] < 0) | (indices[:, 1] >= layout.height)
    if bad.any():
        raise PointCloudLayoutError(
            f"uvs[{int(np.argmax(bad))}]={tuple(indices[np.argmax(bad)].tolist())} outside width={layout.width}, "
            f"height={layout.height}")
    return indices[:, 1], indices[:, 0]


def structured_to_plain(points: np.ndarray, dtype: np.dtype | type | None = None) -> np.ndarray:
    """(..., F) plain array from a structured array of F scalar fields (native byte order).

    ``dtype`` defaults to the common type of the fields (``np.result_type``).
    """
    names = points.dtype.names
    if not names:
        raise PointCloudLayoutError(f"dtype={points.dtype} has no fields")
    out_dtype = np.dtype(dtype) if dtype is not None else np.result_type(
        *[points.dtype.fields[n][0].newbyteorder("=") for n in names])
    out = np.empty(points.shape + (len(names),), dtype=out_dtype)
    for column, name in enumerate(names):
        out[..., column] = points[name]
    return out


def read_points_numpy(cloud: Any, field_names: Iterable[str] | None = None, skip_nans: bool = False,
                      uvs: Sequence[tuple[int, int]] | np.ndarray | None = None,
                      reshape_organized_cloud: bool = False, *,
                      dtype: np.dtype | type | None = None) -> np.ndarray:
    """Points as a plain 2-D array ``(N, F)`` (or ``(height, width, F)`` when reshaped).

    As in sensor_msgs_py, the selected fields must share one datatype: otherwise
    :class:`~msgs_adapters.errors.MixedFieldTypesError` (a ``PointCloudLayoutError`` and an
    ``AssertionError``) is raised; use :func:`read_points` for a structured array. Our extension:
    with ``dtype`` given, the fields are cast to it whatever their datatypes. Other arguments as
    in :func:`read_points`.
    """
    points = read_points(cloud, field_names, skip_nans, uvs, reshape_organized_cloud)
    if dtype is None:
        types = {name: points.dtype.fields[name][0].newbyteorder("=") for name in points.dtype.names}
        if len(set(types.values())) > 1:
            listing = ", ".join(f"{name} ({t})" for name, t in types.items())
            raise MixedFieldTypesError(
                f"fields {listing} have different datatypes: read_points_numpy needs one datatype "
                "(as sensor_msgs_py); pass dtype= to cast them, or use read_points() for a "
                "structured array")
    return structured_to_plain(points, dtype)


@functools.lru_cache(maxsize=64)
def _point_type(names: tuple[str, ...]) -> type:
    return collections.namedtuple("Point", names, rename=True)


def read_points_list(cloud: Any, field_names: Iterable[str] | None = None, skip_nans: bool = False,
                     uvs: Sequence[tuple[int, int]] | np.ndarray | None = None) -> list[tuple]:
    """Points as a list of namedtuples ``Point(x=..., y=..., ...)``, as in sensor_msgs_py.

    The tuple fields are the names of :func:`read_points`' dtype (a ``count > 1`` field gives
    ``name_0 .. name_{count-1}``); values are Python scalars. Arguments as in :func:`read_points`.
    Slow by nature (one object per point): prefer :func:`read_points` or :func:`read_xyz`.
    """
    points = read_points(cloud, field_names, skip_nans, uvs)
    point_type = _point_type(tuple(points.dtype.names))
    return [point_type._make(values) for values in points.tolist()]


def _xyz_specs(layout: CloudLayout) -> list[FieldSpec]:
    by_name = {spec.name: spec for spec in layout.specs}
    missing = [axis for axis in ("x", "y", "z") if axis not in by_name]
    if missing:
        raise PointCloudLayoutError(
            f"cloud has no field(s) {missing}; fields are {[s.name for s in layout.specs]}")
    xyz = [by_name[axis] for axis in ("x", "y", "z")]
    for spec in xyz:
        if spec.count != 1:
            raise PointCloudLayoutError(f"field {spec.name!r} has count={spec.count}; expected 1")
    return xyz


def xyz_view(cloud: Any, layout: CloudLayout | None = None) -> np.ndarray:
    """(H*W, 3) array of x, y, z.

    A zero-copy view (cloud byte order and datatype) when x, y, z are three equal, adjacent
    fields and rows are unpadded; otherwise a native-order copy in their common type.
    """
    layout = layout or cloud_layout(cloud)
    x, y, z = _xyz_specs(layout)
    order = ">" if layout.is_bigendian else "<"
    n_points = layout.height * layout.width
    scalar = DATATYPE_TO_DTYPE[x.datatype].newbyteorder(order)
    contiguous = (x.datatype == y.datatype == z.datatype
                  and y.offset == x.offset + scalar.itemsize and z.offset == y.offset + scalar.itemsize)
    if contiguous and n_points and layout.row_step == layout.width * layout.point_step:
        return np.ndarray(shape=(n_points, 3), dtype=scalar, buffer=_data_bytes(cloud.data),
                          offset=x.offset, strides=(layout.point_step, scalar.itemsize))
    grid = read_points(cloud, ["x", "y", "z"], reshape_organized_cloud=True).reshape(-1)
    return structured_to_plain(grid, np.result_type(*[grid.dtype.fields[a][0].newbyteorder("=")
                                                      for a in "xyz"]))


def _xyz_block_copy(cloud: Any, layout: CloudLayout) -> np.ndarray | None:
    """Contiguous (H*W, 3) copy of x, y, z (cloud datatype and byte order) when they are three
    adjacent fields of one datatype, else None.

    Each point's 3 scalars are copied as one opaque ``void`` item through a strided
    (height, width) view, i.e. one small memcpy per point: ~3.5x faster than copying the strided
    (N, 3) numeric view (whose inner loop is only 3 long), and indifferent to alignment (the
    packed 22-byte Velodyne layout) and to row padding.
    """
    x, y, z = _xyz_specs(layout)
    size = DATATYPE_TO_DTYPE[x.datatype].itemsize
    n_points = layout.height * layout.width
    if not (x.datatype == y.datatype == z.datatype and y.offset == x.offset + size
            and z.offset == y.offset + size and n_points):
        return None
    block = np.ndarray(shape=(layout.height, layout.width), dtype=np.dtype((np.void, 3 * size)),
                       buffer=_data_bytes(cloud.data), offset=x.offset,
                       strides=(layout.row_step, layout.point_step))
    scalar = DATATYPE_TO_DTYPE[x.datatype].newbyteorder(">" if layout.is_bigendian else "<")
    return np.array(block, order="C").view(scalar).reshape(n_points, 3)


def _finite_rows(xyz: np.ndarray) -> np.ndarray | None:
    """(N,) bool, True where a row of a contiguous floating (N, 3) array is all finite; None when
    every row is (the common case, checked first).

    ``xyz @ ones(3)`` is finite exactly when x, y and z are, except that a sum can overflow to
    inf for finite coordinates near the float limit; the few rows flagged are re-checked one by
    one, so the result is exact. (This is ~10x faster than ``np.isfinite(xyz).all(axis=1)``,
    whose reduction runs over an axis of length 3.)
    """
    with np.errstate(over="ignore", invalid="ignore"):
        row_sums = xyz @ np.ones(3, dtype=xyz.dtype)
    flagged = np.flatnonzero(~np.isfinite(row_sums))
    if flagged.size == 0:
        return None
    finite = np.ones(xyz.shape[0], dtype=bool)
    finite[flagged] = np.isfinite(xyz[flagged]).all(axis=1)
    return finite


def finite_xyz_mask(cloud: Any) -> np.ndarray:
    """(H*W,) bool: True where x, y and z are all finite (the points ``read_xyz`` keeps)."""
    layout = cloud_layout(cloud)
    xyz = _xyz_block_copy(cloud, layout)
    if xyz is None:
        xyz = np.ascontiguousarray(xyz_view(cloud, layout))
    if xyz.dtype.kind != "f":
        return np.ones(xyz.shape[0], dtype=bool)
    finite = _finite_rows(xyz.astype(xyz.dtype.newbyteorder("="), copy=False))
    return np.ones(xyz.shape[0], dtype=bool) if finite is None else finite


def read_xyz(cloud: Any, skip_nans: bool = True, dtype: np.dtype | type = np.float32) -> np.ndarray:
    """(N, 3) contiguous array of x, y, z in the cloud's frame (``header.frame_id``).

    Args:
        cloud: sensor_msgs/PointCloud2 (rclpy or rosbags) with x, y, z fields of any datatype.
        skip_nans: drop points with a non-finite coordinate (then N <= height * width).
        dtype: output dtype (native byte order).

    Returns:
        A new array (never a view of the message), rows in row-major point order.
    """
    layout = cloud_layout(cloud)
    xyz = _xyz_block_copy(cloud, layout)
    if xyz is None:
        xyz = np.array(xyz_view(cloud, layout), dtype=dtype, order="C", copy=True)
    else:
        xyz = xyz.astype(dtype, copy=False)
    if skip_nans and xyz.dtype.kind == "f" and xyz.shape[0]:
        finite = _finite_rows(xyz)
        if finite is not None:
            # Select whole 3-value rows as single opaque items: far faster than 2-D boolean indexing.
            rows = xyz.view(np.dtype((np.void, 3 * xyz.dtype.itemsize))).reshape(-1)
            xyz = rows[finite].view(xyz.dtype).reshape(-1, 3)
    return xyz


__all__ = ["CloudLayout", "cloud_layout", "finite_xyz_mask", "read_points", "read_points_list",
           "read_points_numpy", "read_xyz", "structured_to_plain", "xyz_view"]
