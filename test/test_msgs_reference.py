"""Plain struct-based PointCloud2 reference encoder/decoder, and message builders for both flavours.

The other test_msgs_* modules import this one (test/ is on sys.path, see conftest.py); it is kept
deliberately naive (one ``struct.unpack_from`` per scalar) so it shares no code and no shortcuts
with msgs_adapters. Its own tests below pin it to hand-computed bytes.
"""
from __future__ import annotations

import array
import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

STRUCT_CODES = {1: "b", 2: "B", 3: "h", 4: "H", 5: "i", 6: "I", 7: "f", 8: "d"}
SIZES = {1: 1, 2: 1, 3: 2, 4: 2, 5: 4, 6: 4, 7: 4, 8: 8}
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
FLAVOURS = ("rclpy", "rosbags")


@dataclass
class Layout:
    """A PointCloud2 layout as plain values: fields are (name, offset, datatype, count)."""

    fields: list[tuple[str, int, int, int]]
    point_step: int
    height: int = 1
    width: int = 0
    row_padding: int = 0
    is_bigendian: bool = False
    frame_id: str = "lidar"
    stamp_ns: int = 1_700_000_000_250_000_000
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def row_step(self) -> int:
        return self.width * self.point_step + self.row_padding


def pack_points(layout: Layout, points: Sequence[dict[str, Sequence[float | int]]],
                padding_byte: int = 0xAB) -> bytes:
    """Row-major points (one dict name -> values (count,) per point) into PointCloud2 bytes.

    Padding bytes (inside points and at row ends) are filled with ``padding_byte`` so a decoder
    that reads them shows garbage."""
    assert len(points) == layout.height * layout.width
    order = ">" if layout.is_bigendian else "<"
    data = bytearray([padding_byte]) * (layout.row_step * layout.height)
    for index, point in enumerate(points):
        row, col = divmod(index, layout.width)
        base = row * layout.row_step + col * layout.point_step
        for name, offset, datatype, count in layout.fields:
            values = point[name]
            for k in range(count):
                struct.pack_into(order + STRUCT_CODES[datatype], data,
                                 base + offset + k * SIZES[datatype], values[k])
    return bytes(data)


def reference_decode(data: bytes, layout: Layout) -> list[dict[str, list[float | int]]]:
    """The inverse of :func:`pack_points`, one struct.unpack_from per scalar."""
    order = ">" if layout.is_bigendian else "<"
    out = []
    for row in range(layout.height):
        for col in range(layout.width):
            base = row * layout.row_step + col * layout.point_step
            point = {}
            for name, offset, datatype, count in layout.fields:
                point[name] = [struct.unpack_from(order + STRUCT_CODES[datatype], data,
                                                  base + offset + k * SIZES[datatype])[0]
                               for k in range(count)]
            out.append(point)
    return out


def make_cloud(flavour: str, layout: Layout, data: bytes | list[int]) -> Any:
    """A PointCloud2 of ``flavour`` ('rclpy' or 'rosbags') built field by field, by hand."""
    sec, nanosec = divmod(layout.stamp_ns, 1_000_000_000)
    if flavour == "rclpy":
        from builtin_interfaces.msg import Time
        from sensor_msgs.msg import PointCloud2, PointField
        from std_msgs.msg import Header

        msg = PointCloud2()
        msg.header = Header(stamp=Time(sec=sec, nanosec=nanosec), frame_id=layout.frame_id)
        msg.fields = [PointField(name=n, offset=o, datatype=d, count=c) for n, o, d, c in layout.fields]
        msg.height, msg.width = layout.height, layout.width
        msg.point_step, msg.row_step = layout.point_step, layout.row_step
        msg.is_bigendian = layout.is_bigendian
        msg.is_dense = False
        msg.data = array.array("B", bytes(data))
        return msg
    types = TYPESTORE.types
    header = types["std_msgs/msg/Header"](
        stamp=types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec), frame_id=layout.frame_id)
    fields = [types["sensor_msgs/msg/PointField"](name=n, offset=o, datatype=d, count=c)
              for n, o, d, c in layout.fields]
    return types["sensor_msgs/msg/PointCloud2"](
        header=header, height=layout.height, width=layout.width, fields=fields,
        is_bigendian=layout.is_bigendian, point_step=layout.point_step, row_step=layout.row_step,
        data=np.frombuffer(bytes(data), dtype=np.uint8), is_dense=False)


def same_value(a: float | int, b: float | int) -> bool:
    """Equality that treats NaN == NaN (values come from identical bits)."""
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


def assert_matches_reference(decoded: np.ndarray, reference: list[dict[str, list[float | int]]],
                             layout: Layout) -> None:
    """Every scalar of a structured array from read_points equals the struct decoder's value."""
    flat = decoded.reshape(-1)
    assert flat.shape[0] == len(reference)
    for index, point in enumerate(reference):
        for name, _offset, _datatype, count in layout.fields:
            names = [name] if count == 1 else [f"{name}_{k}" for k in range(count)]
            for k, sub_name in enumerate(names):
                got = flat[sub_name][index].item()
                want = point[name][k]
                if isinstance(want, float):
                    # float32 fields come back from struct as float64 of the float32 value.
                    assert same_value(float(got), want), (index, sub_name, got, want)
                else:
                    assert got == want, (index, sub_name, got, want)


# --- tests of the reference itself ---------------------------------------------------------------

def test_pack_points_writes_the_bytes_computed_by_hand():
    layout = Layout(fields=[("x", 0, 7, 1), ("ring", 4, 4, 1)], point_step=8, width=1, row_padding=2)
    data = pack_points(layout, [{"x": [1.0], "ring": [258]}])
    assert data == bytes.fromhex("0000803f") + bytes.fromhex("0201") + b"\xab\xab" + b"\xab\xab"


def test_reference_decode_inverts_pack_points_big_endian_and_counts():
    layout = Layout(fields=[("v", 0, 5, 2), ("d", 8, 8, 1)], point_step=20, height=2, width=1,
                    is_bigendian=True, row_padding=4)
    points = [{"v": [-1, 7], "d": [2.5]}, {"v": [3, -9], "d": [-0.125]}]
    data = pack_points(layout, points)
    assert data[:4] == b"\xff\xff\xff\xff" and data[4:8] == b"\x00\x00\x00\x07"
    assert reference_decode(data, layout) == points


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_make_cloud_builds_the_requested_flavour(flavour):
    layout = Layout(fields=[("x", 0, 7, 1)], point_step=4, width=2)
    cloud = make_cloud(flavour, layout, pack_points(layout, [{"x": [1.0]}, {"x": [2.0]}]))
    assert bytes(cloud.data) == struct.pack("<2f", 1.0, 2.0)
    assert hasattr(type(cloud), "__msgtype__") == (flavour == "rosbags")
