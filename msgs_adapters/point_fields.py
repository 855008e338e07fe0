"""PointField datatypes and the structured numpy dtype that describes a PointCloud2 point.

A PointCloud2 point is ``point_step`` bytes; each PointField names a scalar (or ``count``
consecutive scalars) of one of 8 datatypes at a byte ``offset``. :func:`dtype_from_fields`
turns that into a numpy structured dtype with ``itemsize == point_step``, so ``np.frombuffer``
can view the message buffer without copying. Names follow ``sensor_msgs_py.point_cloud2``: a
field with ``count > 1`` becomes ``name_0 .. name_{count-1}``; an unnamed field becomes
``unnamed_field_<index>``.
"""
from __future__ import annotations

import functools
from collections.abc import Iterable, Sequence
from typing import Any, NamedTuple

import numpy as np

from msgs_adapters.errors import PointCloudLayoutError

# sensor_msgs/msg/PointField constants.
INT8, UINT8, INT16, UINT16, INT32, UINT32, FLOAT32, FLOAT64 = 1, 2, 3, 4, 5, 6, 7, 8

#: PointField datatype -> little-endian numpy dtype.
DATATYPE_TO_DTYPE: dict[int, np.dtype] = {
    INT8: np.dtype("i1"), UINT8: np.dtype("u1"), INT16: np.dtype("<i2"), UINT16: np.dtype("<u2"),
    INT32: np.dtype("<i4"), UINT32: np.dtype("<u4"), FLOAT32: np.dtype("<f4"), FLOAT64: np.dtype("<f8"),
}
_KIND_SIZE_TO_DATATYPE: dict[tuple[str, int], int] = {
    (dt.kind, dt.itemsize): code for code, dt in DATATYPE_TO_DTYPE.items()}
DATATYPE_NAMES = {INT8: "INT8", UINT8: "UINT8", INT16: "INT16", UINT16: "UINT16", INT32: "INT32",
                  UINT32: "UINT32", FLOAT32: "FLOAT32", FLOAT64: "FLOAT64"}


#: ``dtype.metadata`` key under which :func:`dtype_from_fields` records the source PointFields.
FIELDS_METADATA_KEY = "msgs_adapters.point_fields"


class FieldSpec(NamedTuple):
    """A PointField as plain values (flavour-free)."""

    name: str
    offset: int
    datatype: int
    count: int = 1


def field_specs(fields: Iterable[Any]) -> list[FieldSpec]:
    """Read PointField-like objects (rclpy, rosbags, :class:`FieldSpec`) into FieldSpecs."""
    specs = []
    for index, field in enumerate(fields):
        try:
            specs.append(FieldSpec(str(field.name), int(field.offset), int(field.datatype), int(field.count)))
        except (AttributeError, TypeError, ValueError) as err:
            raise PointCloudLayoutError(
                f"fields[{index}]={field!r} lacks name/offset/datatype/count") from err
    return specs


def validate_fields(specs: Sequence[FieldSpec], point_step: int) -> None:
    """Check datatypes, counts, bounds and overlaps of ``specs`` within ``point_step`` bytes.

    Raises:
        PointCloudLayoutError: naming the field and the offending values.
    """
    if point_step < 0:
        raise PointCloudLayoutError(f"point_step={point_step} is negative")
    seen: dict[str, int] = {}
    extents = []
    for index, spec in enumerate(specs):
        if spec.datatype not in DATATYPE_TO_DTYPE:
            raise PointCloudLayoutError(
                f"field {spec.name!r} (fields[{index}]) has unknown datatype={spec.datatype}; "
                "expected 1..8 (INT8..FLOAT64)")
        if spec.count < 1:
            raise PointCloudLayoutError(f"field {spec.name!r} has count={spec.count}; expected >= 1")
        if spec.offset < 0:
            raise PointCloudLayoutError(f"field {spec.name!r} has negative offset={spec.offset}")
        end = spec.offset + DATATYPE_TO_DTYPE[spec.datatype].itemsize * spec.count
        if end > point_step:
            raise PointCloudLayoutError(
                f"field {spec.name!r} (offset={spec.offset}, datatype={DATATYPE_NAMES[spec.datatype]}, "
                f"count={spec.count}) ends at byte {end}, past point_step={point_step}")
        if spec.name and spec.name in seen:
            raise PointCloudLayoutError(
                f"field name {spec.name!r} appears twice (fields[{seen[spec.name]}] and fields[{index}])")
        seen[spec.name] = index
        extents.append((spec.offset, end, spec.name))
    extents.sort()
    for (start_a, end_a, name_a), (start_b, end_b, name_b) in zip(extents, extents[1:], strict=False):
        if start_b < end_a:
            raise PointCloudLayoutError(
                f"fields {name_a!r} (bytes {start_a}..{end_a}) and {name_b!r} (bytes {start_b}..{end_b}) overlap")


def expanded_names(specs: Sequence[FieldSpec]) -> dict[str, list[str]]:
    """Field name -> the dtype names it expands to (``[name]`` or ``name_0..name_{count-1}``)."""
    names: dict[str, list[str]] = {}
    for index, spec in enumerate(specs):
        base = spec.name or f"unnamed_field_{index}"
        names[base] = [base] if spec.count == 1 else [f"{base}_{k}" for k in range(spec.count)]
    return names


def dtype_from_fields(fields: Iterable[Any], point_step: int | None = None, *,
                      is_bigendian: bool = False) -> np.dtype:
    """Structured dtype of one point.

    Args:
        fields: PointField-like objects (either flavour) or :class:`FieldSpec`.
        point_step: bytes per point; default: the end of the last field (no trailing padding).
        is_bigendian: the byte order of the multi-byte fields.

    Returns:
        A structured dtype with ``itemsize == point_step`` and one entry per scalar (count > 1
        fields are expanded to ``name_<k>``), at the fields' offsets. The PointFields are
        recorded in ``dtype.metadata`` (see :func:`specs_from_dtype`).

    Raises:
        PointCloudLayoutError: see :func:`validate_fields`.
    """
    specs = tuple(fields) if isinstance(fields, (list, tuple)) and all(
        type(f) is FieldSpec for f in fields) else tuple(field_specs(fields))
    if point_step is None:
        for spec in specs:
            if spec.datatype not in DATATYPE_TO_DTYPE:
                validate_fields(specs, 0)
        point_step = max((s.offset + DATATYPE_TO_DTYPE[s.datatype].itemsize * s.count for s in specs), default=0)
    return _cached_dtype(specs, int(point_step), bool(is_bigendian))


@functools.lru_cache(maxsize=256)
def _cached_dtype(specs: tuple[FieldSpec, ...], point_step: int, is_bigendian: bool) -> np.dtype:
    """Validated dtype for a layout; cached because a topic's layout repeats every message
    (validation and dtype construction cost ~20 us, a 30k-point decode ~60 us). Errors are
    not cached: lru_cache stores only returned values."""
    validate_fields(specs, point_step)
    order = ">" if is_bigendian else "<"
    names, formats, offsets = [], [], []
    for spec, sub_names in zip(specs, expanded_names(specs).values(), strict=True):
        scalar = DATATYPE_TO_DTYPE[spec.datatype].newbyteorder(order)
        for k, sub_name in enumerate(sub_names):
            names.append(sub_name)
            formats.append(scalar)
            offsets.append(spec.offset + k * scalar.itemsize)
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step},
                    metadata={FIELDS_METADATA_KEY: specs})


def _specs_from_metadata(dtype: np.dtype) -> list[FieldSpec] | None:
    """The PointFields recorded by :func:`dtype_from_fields`, if they still describe ``dtype``
    exactly (same expanded names, offsets and datatypes); else None."""
    specs = (dtype.metadata or {}).get(FIELDS_METADATA_KEY)
    if not specs:
        return None
    expected: dict[str, tuple[int, int]] = {}
    for spec, sub_names in zip(specs, expanded_names(specs).values(), strict=True):
        if spec.name == "" or spec.datatype not in DATATYPE_TO_DTYPE:
            return None
        size = DATATYPE_TO_DTYPE[spec.datatype].itemsize
        for k, sub_name in enumerate(sub_names):
            expected[sub_name] = (spec.offset + k * size, spec.datatype)
    if set(expected) != set(dtype.names):
        return None
    for name in dtype.names:
        field_dtype, offset = dtype.fields[name][:2]
        code = _KIND_SIZE_TO_DATATYPE.get((field_dtype.kind, field_dtype.itemsize))
        if field_dtype.subdtype is not None or expected[name] != (offset, code):
            return None
    return list(specs)


def specs_from_dtype(dtype: np.dtype) -> tuple[list[FieldSpec], bool]:
    """PointFields for a structured dtype, and whether its multi-byte fields are big-endian.

    Sub-array fields (``('ring', 'u2', (2,))``) become one field with ``count``. A dtype made by
    :func:`dtype_from_fields` (so any array from ``read_points``) carries its PointFields in
    ``dtype.metadata``: when they still match, a ``count > 1`` field expanded to ``name_<k>``
    comes back as the one original field, so decode -> encode is exact. Mixed byte order raises
    (convert the array first); single-byte fields take any order.

    Returns:
        ``(specs, is_bigendian)``.
    """
    if dtype.fields is None:
        raise PointCloudLayoutError(f"dtype={dtype} is not a structured dtype (no named fields)")
    specs, orders = [], set()
    for name in dtype.names:
        field_dtype, offset = dtype.fields[name][:2]
        count = 1
        if field_dtype.subdtype is not None:
            field_dtype, shape = field_dtype.subdtype
            count = int(np.prod(shape))
        code = _KIND_SIZE_TO_DATATYPE.get((field_dtype.kind, field_dtype.itemsize))
        if code is None:
            raise PointCloudLayoutError(
                f"field {name!r} has dtype {field_dtype}, which no PointField datatype represents "
                "(int8..uint32, float32, float64)")
        if field_dtype.itemsize > 1 and field_dtype.byteorder != "|":
            orders.add(field_dtype.byteorder in (">",) or (field_dtype.byteorder == "=" and np.little_endian is False))
        specs.append(FieldSpec(name, int(offset), code, count))
    if len(orders) > 1:
        raise PointCloudLayoutError(f"dtype={dtype} mixes byte orders; PointCloud2 has one is_bigendian")
    return _specs_from_metadata(dtype) or specs, bool(orders and orders.pop())
