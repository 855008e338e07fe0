"""Property-based round trips over random PointCloud2 layouts (hypothesis).

Random datatypes, counts, gaps inside the point, trailing and row-end padding, endianness and
organized shapes; decoding must agree with the struct reference scalar by scalar, and encoding the
decoded points must give back the same values."""
from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_msgs_reference import (
    FLAVOURS,
    SIZES,
    TYPESTORE,
    Layout,
    assert_matches_reference,
    make_cloud,
    pack_points,
    reference_decode,
)

import msgs_adapters as ma

INT_RANGES = {1: (-(2**7), 2**7 - 1), 2: (0, 2**8 - 1), 3: (-(2**15), 2**15 - 1), 4: (0, 2**16 - 1),
              5: (-(2**31), 2**31 - 1), 6: (0, 2**32 - 1)}


@st.composite
def layouts(draw: st.DrawFn) -> Layout:
    fields, offset = [], 0
    for index in range(draw(st.integers(1, 5))):
        datatype = draw(st.integers(1, 8))
        count = draw(st.integers(1, 3))
        offset += draw(st.integers(0, 3))
        fields.append((f"f{index}", offset, datatype, count))
        offset += SIZES[datatype] * count
    point_step = offset + draw(st.integers(0, 4))
    return Layout(fields=fields, point_step=point_step, height=draw(st.integers(1, 3)),
                  width=draw(st.integers(0, 4)), row_padding=draw(st.integers(0, 5)),
                  is_bigendian=draw(st.booleans()))


def scalar(datatype: int) -> st.SearchStrategy:
    if datatype in INT_RANGES:
        return st.integers(*INT_RANGES[datatype])
    return st.floats(width=32 if datatype == 7 else 64, allow_nan=True, allow_infinity=True)


@st.composite
def clouds(draw: st.DrawFn) -> tuple[Layout, list[dict]]:
    layout = draw(layouts())
    points = [{name: [draw(scalar(datatype)) for _ in range(count)] for name, _o, datatype, count in layout.fields}
              for _ in range(layout.height * layout.width)]
    return layout, points


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(case=clouds(), flavour=st.sampled_from(FLAVOURS))
def test_random_layout_decodes_like_reference_and_round_trips(case, flavour):
    layout, points = case
    data = pack_points(layout, points)
    cloud = make_cloud(flavour, layout, data)
    reference = reference_decode(data, layout)

    grid = ma.read_points(cloud, reshape_organized_cloud=True)
    assert grid.shape == (layout.height, layout.width)
    assert_matches_reference(grid, reference, layout)

    # Re-encode the decoded grid: same fields, same point_step, same values, no row padding.
    rebuilt = ma.create_cloud_structured(grid, frame_id=layout.frame_id, stamp_ns=layout.stamp_ns,
                                         msg_cls=type(cloud))
    assert type(rebuilt) is type(cloud)
    assert (rebuilt.height, rebuilt.width, rebuilt.point_step) == (layout.height, layout.width, layout.point_step)
    assert rebuilt.row_step == layout.width * layout.point_step
    assert bool(rebuilt.is_bigendian) == (layout.is_bigendian and any(
        SIZES[d] > 1 for _n, _o, d, _c in layout.fields))
    assert [(f.name, f.offset, f.datatype, f.count) for f in rebuilt.fields] == layout.fields
    rebuilt_layout = Layout(fields=layout.fields, point_step=layout.point_step, height=layout.height,
                            width=layout.width, is_bigendian=bool(rebuilt.is_bigendian))
    assert reference_decode(bytes(rebuilt.data), rebuilt_layout) == reference or _nan_equal(
        reference_decode(bytes(rebuilt.data), rebuilt_layout), reference)
    assert ma.stamp_ns_from_header(rebuilt.header) == layout.stamp_ns


def _nan_equal(a: list[dict], b: list[dict]) -> bool:
    """Point lists equal when NaN == NaN."""
    flat_a = [v for point in a for values in point.values() for v in values]
    flat_b = [v for point in b for values in point.values() for v in values]
    return len(flat_a) == len(flat_b) and all(x == y or (x != x and y != y) for x, y in zip(flat_a, flat_b))


@settings(max_examples=60, deadline=None)
@given(case=clouds())
def test_create_cloud_from_fields_and_plain_columns_round_trips(case):
    layout, points = case
    if any(count > 1 for *_rest, count in layout.fields):
        layout.fields = [(n, o, d, 1) for n, o, d, _c in layout.fields]
        points = [{n: v[:1] for n, v in p.items()} for p in points]
    fields = [TYPESTORE.types["sensor_msgs/msg/PointField"](name=n, offset=o, datatype=d, count=c)
              for n, o, d, c in layout.fields]
    header = ma.header_from("lidar", 42, TYPESTORE)
    rows = [tuple(p[n][0] for n, *_rest in layout.fields) for p in points]
    cloud = ma.create_cloud(header, fields, rows, point_step=layout.point_step)
    assert cloud.width == len(rows) and cloud.height == 1 and not cloud.is_bigendian
    flat_layout = Layout(fields=layout.fields, point_step=layout.point_step, width=len(rows))
    decoded = reference_decode(bytes(cloud.data), flat_layout)
    assert decoded == points or _nan_equal(decoded, points)
    assert_matches_reference(ma.read_points(cloud), decoded, flat_layout)


@settings(max_examples=60, deadline=None)
@given(xyz=st.lists(st.tuples(*[st.floats(width=32, allow_nan=False, allow_infinity=False)] * 3), max_size=20),
       flavour=st.sampled_from(FLAVOURS))
def test_xyz32_round_trip_is_exact(xyz, flavour):
    header = ma.header_from("base", 7, TYPESTORE if flavour == "rosbags" else _rclpy_header_cls())
    points = np.array(xyz, dtype=np.float32).reshape(-1, 3)
    cloud = ma.create_cloud_xyz32(header, points)
    assert cloud.point_step == 12 and cloud.is_dense
    np.testing.assert_array_equal(ma.read_xyz(cloud), points)


def _rclpy_header_cls() -> type:
    from std_msgs.msg import Header

    return Header


@st.composite
def xyz_clouds(draw: st.DrawFn) -> tuple[Layout, list[dict]]:
    """Layouts with x, y, z of one datatype, adjacent or with gaps, after a random prefix."""
    datatype = draw(st.sampled_from([7, 8, 3, 5]))
    size = SIZES[datatype]
    offset = draw(st.sampled_from([0, size, 2 * size, 3]))
    fields = []
    for axis in "xyz":
        fields.append((axis, offset, datatype, 1))
        offset += size + draw(st.sampled_from([0, 0, 1, size]))
    layout = Layout(fields=fields, point_step=offset + draw(st.sampled_from([0, 0, size, 2, 5])),
                    height=draw(st.integers(1, 3)), width=draw(st.integers(1, 5)),
                    row_padding=draw(st.sampled_from([0, 0, 3])), is_bigendian=draw(st.booleans()))
    value = scalar(datatype) if datatype in INT_RANGES else st.floats(
        width=32 if datatype == 7 else 64, allow_nan=True, allow_infinity=True)
    points = [{axis: [draw(value)] for axis in "xyz"} for _ in range(layout.height * layout.width)]
    return layout, points


@settings(max_examples=150, deadline=None)
@given(case=xyz_clouds(), flavour=st.sampled_from(FLAVOURS), skip_nans=st.booleans())
def test_read_xyz_matches_reference_on_random_layouts(case, flavour, skip_nans):
    layout, points = case
    data = pack_points(layout, points)
    cloud = make_cloud(flavour, layout, data)
    want = np.array([[p[a][0] for a in "xyz"] for p in reference_decode(data, layout)], dtype=np.float64)
    if skip_nans:
        want = want[np.isfinite(want).all(axis=1)]
    got = ma.read_xyz(cloud, skip_nans=skip_nans, dtype=np.float64)
    assert got.shape == want.shape and got.flags.c_contiguous
    np.testing.assert_array_equal(got, want)
    assert ma.finite_xyz_mask(cloud).sum() == np.isfinite(
        np.array([[p[a][0] for a in "xyz"] for p in points], dtype=np.float64)).all(axis=1).sum()
