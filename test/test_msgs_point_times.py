"""Per-point time detection: field names, units, and the refusal to guess on implausible times."""
from __future__ import annotations

import numpy as np
import pytest
from test_msgs_reference import FLAVOURS, Layout, make_cloud, pack_points

import msgs_adapters as ma

F32, F64, U32, I32, U16 = 7, 8, 6, 5, 4
STAMP_NS = 1_700_000_000_250_000_000


def time_cloud(flavour: str, name: str, datatype: int, values: list, stamp_ns: int = STAMP_NS, count: int = 1):
    size = {F32: 4, F64: 8, U32: 4, I32: 4, U16: 2}[datatype]
    layout = Layout(fields=[("x", 0, F32, 1), ("y", 4, F32, 1), ("z", 8, F32, 1), (name, 12, datatype, count)],
                    point_step=12 + size * count, width=len(values), stamp_ns=stamp_ns)
    points = [{"x": [float(i)], "y": [0.0], "z": [0.0], name: v if count > 1 else [v]} for i, v in enumerate(values)]
    return make_cloud(flavour, layout, pack_points(layout, points))


@pytest.mark.parametrize("flavour", FLAVOURS)
@pytest.mark.parametrize(("name", "datatype", "values", "unit", "want_s"), [
    ("time", F32, [-0.05, 0.0, 0.0625], "relative_s", [-0.05, 0.0, 0.0625]),
    ("t", U32, [0, 50_000_000, 99_999_999], "relative_ns", [0.0, 0.05, 0.099999999]),
    ("offset_time", U32, [0, 1000], "relative_ns", [0.0, 1e-6]),
    ("time_offset", I32, [-20_000_000, 30_000_000], "relative_ns", [-0.02, 0.03]),
    ("timestamp", F64, [STAMP_NS / 1e9 - 0.1, STAMP_NS / 1e9 + 0.05], "absolute_s", [-0.1, 0.05]),
    ("timestamp", F64, [float(STAMP_NS + 1_000_000), float(STAMP_NS + 90_000_000)], "absolute_ns", [0.001, 0.09]),
    ("Time", F64, [0.01, 0.02], "relative_s", [0.01, 0.02]),  # names match case-insensitively
    ("ts", F32, [5.0e6, 9.0e7], "relative_ns", [0.005, 0.09]),  # float nanoseconds
])
def test_time_units_are_detected_and_converted(flavour, name, datatype, values, unit, want_s):
    cloud = time_cloud(flavour, name, datatype, values)
    encoding = ma.detect_time_encoding(cloud)
    assert encoding.field.name == name and encoding.unit == unit
    times = ma.read_point_times(cloud)
    assert times.dtype == np.float64
    np.testing.assert_allclose(times, want_s, rtol=0, atol=1e-6 if datatype == F64 else 1e-8)


def test_priority_picks_t_before_timestamp():
    layout = Layout(fields=[("x", 0, F32, 1), ("y", 4, F32, 1), ("z", 8, F32, 1), ("timestamp", 12, F64, 1),
                            ("t", 20, U32, 1)], point_step=24, width=1)
    cloud = make_cloud("rclpy", layout, pack_points(layout, [{"x": [0.0], "y": [0.0], "z": [0.0],
                                                              "timestamp": [layout.stamp_ns / 1e9], "t": [7]}]))
    assert ma.find_time_field(cloud).name == "t"
    np.testing.assert_allclose(ma.read_point_times(cloud), [7e-9])


def test_absolute_times_with_unset_stamp_raise_instead_of_guessing():
    cloud = time_cloud("rosbags", "timestamp", F64, [1.7e9, 1.7e9 + 0.1], stamp_ns=0)
    with pytest.raises(ma.PointCloudLayoutError, match=r"time field 'timestamp' \(FLOAT64, read as relative_ns\)"):
        ma.read_point_times(cloud)


def test_float64_relative_times_near_time_zero_stay_relative():
    """Simulation time: a stamp of 0.5 s must not turn relative offsets into 'absolute' ones."""
    cloud = time_cloud("rclpy", "timestamp", F64, [0.0, 0.05, 0.1], stamp_ns=500_000_000)
    assert ma.detect_time_encoding(cloud).unit == "relative_s"
    np.testing.assert_allclose(ma.read_point_times(cloud), [0.0, 0.05, 0.1])
    far = time_cloud("rclpy", "timestamp", F64, [3.0, 3.05], stamp_ns=3_000_000_000)
    assert ma.detect_time_encoding(far).unit == "absolute_s"


def test_unit_override_and_max_offset():
    cloud = time_cloud("rclpy", "t", U32, [0, 2_000_000_000])
    with pytest.raises(ma.PointCloudLayoutError, match="max_offset_s=1.0"):
        ma.read_point_times(cloud)
    np.testing.assert_allclose(ma.read_point_times(cloud, max_offset_s=5.0), [0.0, 2.0])
    np.testing.assert_allclose(ma.read_point_times(cloud, unit="relative_us", max_offset_s=1e4), [0.0, 2000.0])
    with pytest.raises(ma.PointCloudLayoutError, match="unit='hours'"):
        ma.read_point_times(cloud, unit="hours")


def test_nan_times_stay_nan_and_count_field_raises():
    cloud = time_cloud("rclpy", "time", F32, [0.01, float("nan")])
    times = ma.read_point_times(cloud)
    assert times[0] == pytest.approx(0.01) and np.isnan(times[1])
    multi = time_cloud("rosbags", "time", F32, [[0.0, 0.1]], count=2)
    with pytest.raises(ma.PointCloudLayoutError, match="time field 'time' has count=2"):
        ma.read_point_times(multi)


def test_skip_nans_aligns_times_with_read_xyz():
    layout = Layout(fields=[("x", 0, F32, 1), ("y", 4, F32, 1), ("z", 8, F32, 1), ("t", 12, U32, 1)],
                    point_step=16, height=2, width=2, row_padding=3)
    points = [{"x": [1.0], "y": [0.0], "z": [0.0], "t": [10]}, {"x": [float("nan")], "y": [0.0], "z": [0.0], "t": [20]},
              {"x": [3.0], "y": [0.0], "z": [0.0], "t": [30]}, {"x": [4.0], "y": [0.0], "z": [float("inf")], "t": [40]}]
    cloud = make_cloud("rclpy", layout, pack_points(layout, points))
    np.testing.assert_array_equal(ma.read_xyz(cloud)[:, 0], [1.0, 3.0])
    np.testing.assert_allclose(ma.read_point_times(cloud, skip_nans=True), [10e-9, 30e-9])
    np.testing.assert_allclose(ma.read_point_times(cloud), [10e-9, 20e-9, 30e-9, 40e-9])
