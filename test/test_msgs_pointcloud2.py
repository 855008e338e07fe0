"""Decoding hand-built PointCloud2 messages of real driver layouts, compared with a struct decoder."""
from __future__ import annotations

import math

import numpy as np
import pytest
from test_msgs_reference import (
    FLAVOURS,
    Layout,
    assert_matches_reference,
    make_cloud,
    pack_points,
    reference_decode,
)

import msgs_adapters as ma

F32, F64, U8, U16, U32, I8, I16, I32 = 7, 8, 2, 4, 6, 1, 3, 5

DRIVER_LAYOUTS = {
    # velodyne_pointcloud (ROS 2): packed, point_step 22, time = float32 s relative to stamp.
    "velodyne_packed": Layout(fields=[("x", 0, F32, 1), ("y", 4, F32, 1), ("z", 8, F32, 1),
                                      ("intensity", 12, F32, 1), ("ring", 16, U16, 1), ("time", 18, F32, 1)],
                              point_step=22, width=40),
    # PCL-aligned PointXYZIRT (LIO-SAM style): 4 bytes after z, point_step 32.
    "velodyne_aligned": Layout(fields=[("x", 0, F32, 1), ("y", 4, F32, 1), ("z", 8, F32, 1),
                                       ("intensity", 16, F32, 1), ("ring", 20, U16, 1), ("time", 24, F32, 1)],
                               point_step=32, width=40),
    # ouster-ros: organized (rows = beams), t = uint32 ns relative to stamp, point_step 48.
    "ouster": Layout(fields=[("x", 0, F32, 1), ("y", 4, F32, 1), ("z", 8, F32, 1), ("intensity", 16, F32, 1),
                             ("t", 20, U32, 1), ("reflectivity", 24, U16, 1), ("ring", 26, U16, 1),
                             ("ambient", 28, U16, 1), ("range", 32, U32, 1)],
                     point_step=48, height=8, width=16),
    # HesaiLidar_ROS_2.0: timestamp = float64 absolute seconds, point_step 26.
    "hesai": Layout(fields=[("x", 0, F32, 1), ("y", 4, F32, 1), ("z", 8, F32, 1), ("intensity", 12, F32, 1),
                            ("ring", 16, U16, 1), ("timestamp", 18, F64, 1)], point_step=26, width=40),
    # livox_ros_driver2 (xfer_format 0): timestamp = float64 absolute nanoseconds, point_step 26.
    "livox": Layout(fields=[("x", 0, F32, 1), ("y", 4, F32, 1), ("z", 8, F32, 1), ("intensity", 12, F32, 1),
                            ("tag", 16, U8, 1), ("line", 17, U8, 1), ("timestamp", 18, F64, 1)],
                    point_step=26, width=40),
    # Livox converted for FAST-LIO style pipelines: offset_time = uint32 ns relative to stamp.
    "livox_offset_time": Layout(fields=[("x", 0, F32, 1), ("y", 4, F32, 1), ("z", 8, F32, 1),
                                        ("intensity", 12, F32, 1), ("offset_time", 16, U32, 1)],
                                point_step=20, width=40),
    # KITTI .bin converted: x, y, z, intensity float32, no per-point time.
    "kitti": Layout(fields=[("x", 0, F32, 1), ("y", 4, F32, 1), ("z", 8, F32, 1), ("intensity", 12, F32, 1)],
                    point_step=16, width=40),
}


def driver_points(name: str, layout: Layout, rng: np.random.Generator) -> tuple[list[dict], np.ndarray]:
    """Random points for a driver layout plus the expected relative time (s) of each point.

    Every 7th point is a no-return: NaN coordinates (Ouster uses zeros, it gets NaN here too so
    skipping is exercised on every layout)."""
    n = layout.height * layout.width
    rel_s = np.sort(rng.uniform(0.0, 0.1, n))
    stamp_s = layout.stamp_ns / 1e9
    points = []
    for i in range(n):
        xyz = rng.uniform(-50, 50, 3).astype(np.float32).astype(float)
        if i % 7 == 3:
            xyz = [math.nan, math.nan, math.nan]
        point: dict = {"x": [xyz[0]], "y": [xyz[1]], "z": [xyz[2]],
                       "intensity": [float(np.float32(rng.uniform(0, 255)))]}
        if name.startswith("velodyne"):
            point.update(ring=[i % 16], time=[float(np.float32(rel_s[i]))])
            rel_s[i] = float(np.float32(rel_s[i]))
        elif name == "ouster":
            t_ns = int(rel_s[i] * 1e9)
            rel_s[i] = t_ns * 1e-9
            point.update(t=[t_ns], reflectivity=[i % 3000], ring=[i // layout.width], ambient=[7], range=[12345])
        elif name == "hesai":
            point.update(ring=[i % 32], timestamp=[stamp_s + rel_s[i]])
        elif name == "livox":
            point.update(tag=[16], line=[i % 6], timestamp=[float(layout.stamp_ns + int(rel_s[i] * 1e9))])
        elif name == "livox_offset_time":
            t_ns = int(rel_s[i] * 1e9)
            rel_s[i] = t_ns * 1e-9
            point.update(offset_time=[t_ns])
        points.append(point)
    return points, rel_s


@pytest.mark.parametrize("flavour", FLAVOURS)
@pytest.mark.parametrize("driver", sorted(DRIVER_LAYOUTS))
def test_driver_layout_decodes_like_struct_reference(driver, flavour):
    layout = DRIVER_LAYOUTS[driver]
    points, rel_s = driver_points(driver, layout, np.random.default_rng(len(driver)))
    data = pack_points(layout, points)
    cloud = make_cloud(flavour, layout, data)

    decoded = ma.read_points(cloud)
    assert decoded.dtype.itemsize == layout.point_step
    assert_matches_reference(decoded, reference_decode(data, layout), layout)

    finite = np.array([not math.isnan(p["x"][0]) for p in points])
    xyz = ma.read_xyz(cloud)
    want_xyz = np.array([[p["x"][0], p["y"][0], p["z"][0]] for p in points], dtype=np.float32)[finite]
    assert xyz.dtype == np.float32 and xyz.flags.c_contiguous
    np.testing.assert_array_equal(xyz, want_xyz)
    assert ma.read_xyz(cloud, skip_nans=False).shape == (layout.height * layout.width, 3)

    times = ma.read_point_times(cloud, skip_nans=True)
    if driver == "kitti":
        assert times is None
    else:
        assert times.dtype == np.float64 and times.shape == (xyz.shape[0],)
        # Absolute float64 times lose < 1 us to rounding; relative ones are exact up to float32.
        np.testing.assert_allclose(times, rel_s[finite], rtol=0, atol=1e-6)


def test_ouster_organized_cloud_reshapes_to_height_width():
    layout = DRIVER_LAYOUTS["ouster"]
    points, _ = driver_points("ouster", layout, np.random.default_rng(1))
    cloud = make_cloud("rclpy", layout, pack_points(layout, points))
    grid = ma.read_points(cloud, reshape_organized_cloud=True)
    assert grid.shape == (layout.height, layout.width)  # (rows, columns), not (width, height)
    # ring is the row index in ouster-ros, so each grid row holds one beam.
    np.testing.assert_array_equal(grid["ring"], np.repeat(np.arange(layout.height), layout.width).reshape(
        layout.height, layout.width))
    plain = ma.read_points_numpy(cloud, ["x", "y", "z"], reshape_organized_cloud=True)
    assert plain.shape == (layout.height, layout.width, 3)


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_unpadded_decode_is_a_zero_copy_view(flavour):
    layout = DRIVER_LAYOUTS["velodyne_aligned"]
    points, _ = driver_points("velodyne_aligned", layout, np.random.default_rng(2))
    cloud = make_cloud(flavour, layout, pack_points(layout, points))
    decoded = ma.read_points(cloud)
    buffer = np.frombuffer(memoryview(cloud.data), dtype=np.uint8)
    assert np.shares_memory(decoded, buffer)
    assert np.shares_memory(ma.xyz_view(cloud), buffer)
    assert not np.shares_memory(ma.read_xyz(cloud, skip_nans=False), buffer)


def test_row_padding_big_endian_and_count_fields_match_reference():
    layout = Layout(fields=[("x", 0, F32, 1), ("y", 4, F32, 1), ("z", 8, F32, 1), ("normal", 12, F32, 3),
                            ("label", 24, I16, 1), ("flags", 26, U8, 1), ("score", 28, F64, 1),
                            ("offset", 36, I32, 2), ("mark", 44, I8, 1)],
                    point_step=48, height=3, width=5, row_padding=13, is_bigendian=True)
    rng = np.random.default_rng(3)
    points = [{"x": [float(np.float32(rng.normal()))], "y": [1.5], "z": [-2.25],
               "normal": [0.0, -1.0, float(np.float32(rng.normal()))], "label": [-300 + i], "flags": [255 - i],
               "score": [rng.normal()], "offset": [-(2**31), 2**31 - 1 - i], "mark": [-128 + i]}
              for i in range(15)]
    data = pack_points(layout, points)
    for flavour in FLAVOURS:
        cloud = make_cloud(flavour, layout, data)
        decoded = ma.read_points(cloud)
        assert decoded.shape == (15,)
        assert_matches_reference(decoded, reference_decode(data, layout), layout)
        assert list(ma.read_points(cloud, ["normal"]).dtype.names) == ["normal_0", "normal_1", "normal_2"]
        xyz = ma.read_xyz(cloud, dtype=np.float64)
        assert xyz.dtype == np.float64 and xyz.dtype.byteorder in "=|"
        np.testing.assert_array_equal(xyz[:, 1], 1.5)
        grid = ma.read_points(cloud, ["label"], reshape_organized_cloud=True)
        assert grid.shape == (3, 5) and grid["label"][2, 4] == -300 + 14


def test_read_points_numpy_casts_mixed_datatypes_only_when_asked():
    layout = DRIVER_LAYOUTS["velodyne_packed"]
    points, _ = driver_points("velodyne_packed", layout, np.random.default_rng(4))
    cloud = make_cloud("rosbags", layout, pack_points(layout, points))
    with pytest.raises(ma.MixedFieldTypesError):  # as sensor_msgs_py (test_msgs_sensor_msgs_py_compat)
        ma.read_points_numpy(cloud, ["x", "ring"])
    plain = ma.read_points_numpy(cloud, ["x", "ring"], dtype=np.float32)
    assert plain.dtype == np.float32 and plain.shape == (layout.width, 2)
    np.testing.assert_array_equal(plain[:, 1], [p["ring"][0] for p in points])
    as_double = ma.read_points_numpy(cloud, ["ring", "time"], dtype=np.float64)
    assert as_double.dtype == np.float64


def test_skip_nans_and_uvs():
    layout = Layout(fields=[("x", 0, F32, 1), ("y", 4, F32, 1), ("z", 8, F32, 1), ("i", 12, F32, 1)],
                    point_step=16, height=2, width=3)
    inf, nan = math.inf, math.nan
    points = [{"x": [0.0], "y": [0.0], "z": [0.0], "i": [1.0]},
              {"x": [nan], "y": [0.0], "z": [0.0], "i": [2.0]},
              {"x": [1.0], "y": [inf], "z": [0.0], "i": [3.0]},
              {"x": [2.0], "y": [0.0], "z": [-inf], "i": [4.0]},
              {"x": [3.0], "y": [0.0], "z": [0.0], "i": [nan]},
              {"x": [4.0], "y": [1.0], "z": [2.0], "i": [6.0]}]
    cloud = make_cloud("rclpy", layout, pack_points(layout, points))
    np.testing.assert_array_equal(ma.read_points(cloud, skip_nans=True)["i"], [1.0, 6.0])
    # read_xyz looks at x, y, z only: the NaN intensity point stays.
    np.testing.assert_array_equal(ma.read_xyz(cloud)[:, 0], [0.0, 3.0, 4.0])
    np.testing.assert_array_equal(ma.finite_xyz_mask(cloud), [True, False, False, False, True, True])
    picked = ma.read_points(cloud, uvs=[(2, 1), (0, 0)])
    np.testing.assert_array_equal(picked["i"], [6.0, 1.0])
    np.testing.assert_array_equal(ma.read_points(cloud, uvs=[5, 0])["i"], [6.0, 1.0])  # flat indices
    with pytest.raises(ma.PointCloudLayoutError, match=r"uvs\[0\]=\(3, 0\) outside width=3"):
        ma.read_points(cloud, uvs=[(3, 0)])
    with pytest.raises(ma.PointCloudLayoutError, match=r"uvs\[1\]=6 outside 0..5"):
        ma.read_points(cloud, uvs=[0, 6])
    with pytest.raises(ma.PointCloudLayoutError, match="reshape_organized_cloud"):
        ma.read_points(cloud, skip_nans=True, reshape_organized_cloud=True)


def test_integer_xyz_and_empty_cloud():
    layout = Layout(fields=[("x", 0, I16, 1), ("y", 2, I16, 1), ("z", 4, I16, 1)], point_step=6, width=2)
    cloud = make_cloud("rosbags", layout, pack_points(layout, [{"x": [1], "y": [-2], "z": [3]},
                                                              {"x": [-32768], "y": [0], "z": [32767]}]))
    np.testing.assert_array_equal(ma.read_xyz(cloud), [[1, -2, 3], [-32768, 0, 32767]])
    empty = make_cloud("rclpy", Layout(fields=[("x", 0, F32, 1), ("y", 4, F32, 1), ("z", 8, F32, 1)],
                                       point_step=12, width=0), b"")
    assert ma.read_xyz(empty).shape == (0, 3)
    assert ma.read_points(empty).shape == (0,)
    assert ma.read_points(empty, reshape_organized_cloud=True).shape == (1, 0)


def test_plain_list_data_is_accepted():
    layout = Layout(fields=[("x", 0, F32, 1), ("y", 4, F32, 1), ("z", 8, F32, 1)], point_step=12, width=1)
    cloud = make_cloud("rosbags", layout, b"\x00" * 12)
    cloud.data = list(pack_points(layout, [{"x": [1.0], "y": [2.0], "z": [3.0]}]))
    np.testing.assert_array_equal(ma.read_xyz(cloud), [[1.0, 2.0, 3.0]])


XYZ = [("x", 0, F32, 1), ("y", 4, F32, 1), ("z", 8, F32, 1)]


@pytest.mark.parametrize(("fields", "point_step", "width", "row_step_delta", "data_delta", "match"), [
    (XYZ, 12, 2, 0, 1, r"len\(data\)=25 != row_step \* height = 24 \* 1"),
    (XYZ, 12, 2, -1, 0, r"row_step=23 < width \* point_step = 2 \* 12 = 24"),
    (XYZ, 11, 2, 0, 0, r"field 'z' \(offset=8, datatype=FLOAT32, count=1\) ends at byte 12, past point_step=11"),
    ([*XYZ, ("i", 12, 9, 1)], 16, 2, 0, 0, r"field 'i' \(fields\[3\]\) has unknown datatype=9"),
    ([("x", 0, F32, 1), ("y", 4, F32, 1)], 8, 2, 0, 0, r"no field\(s\) \['z'\]"),
    ([("x", 0, F32, 1), ("y", 2, F32, 1), ("z", 8, F32, 1)], 12, 2, 0, 0,
     r"fields 'x' \(bytes 0..4\) and 'y' \(bytes 2..6\) overlap"),
    ([*XYZ, ("x", 12, F32, 1)], 16, 2, 0, 0, r"field name 'x' appears twice"),
    ([*XYZ, ("i", 12, F32, 0)], 16, 2, 0, 0, r"field 'i' has count=0"),
    ([("x", 0, F32, 2), ("y", 8, F32, 1), ("z", 12, F32, 1)], 16, 2, 0, 0, r"field 'x' has count=2"),
])
@pytest.mark.parametrize("flavour", FLAVOURS)
def test_invalid_layouts_raise_naming_field_and_values(flavour, fields, point_step, width, row_step_delta,
                                                       data_delta, match):
    layout = Layout(fields=fields, point_step=point_step, width=width)
    cloud = make_cloud(flavour, layout, b"\x00" * (layout.row_step + data_delta))
    cloud.row_step = layout.row_step + row_step_delta
    with pytest.raises(ma.PointCloudLayoutError, match=match):
        ma.read_xyz(cloud)
    assert issubclass(ma.PointCloudLayoutError, ValueError)


def test_unknown_field_name_is_reported():
    layout = Layout(fields=XYZ, point_step=12, width=1)
    cloud = make_cloud("rclpy", layout, b"\x00" * 12)
    with pytest.raises(ma.PointCloudLayoutError, match=r"'rgb', not a field of the cloud"):
        ma.read_points(cloud, ["x", "rgb"])
    with pytest.raises(ma.PointCloudLayoutError, match="lists 'x' twice"):
        ma.read_points(cloud, ["x", "x"])
    with pytest.raises(ma.PointCloudLayoutError, match="not a PointCloud2"):
        ma.read_points(object())
    loose = make_cloud("rosbags", layout, b"\x00" * 12)  # rosbags dataclasses take any value
    loose.data = [0] * 11 + [256]
    with pytest.raises(ma.PointCloudLayoutError, match="outside 0..255"):
        ma.read_points(loose)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_skip_nans_is_exact_near_the_float32_limit(dtype):
    """Finite coordinates whose sum overflows float32 are kept; inf/NaN anywhere are dropped."""
    big = float(np.finfo(np.float32).max)
    layout = Layout(fields=XYZ, point_step=12, width=5)
    rows = [(big, big, big), (-big, big, 0.0), (math.inf, 0.0, 0.0), (0.0, 0.0, math.nan), (1.0, 2.0, 3.0)]
    cloud = make_cloud("rosbags", layout, pack_points(layout, [{"x": [x], "y": [y], "z": [z]} for x, y, z in rows]))
    np.testing.assert_array_equal(ma.read_xyz(cloud, dtype=dtype), np.array([rows[0], rows[1], rows[4]], dtype=dtype))
    np.testing.assert_array_equal(ma.finite_xyz_mask(cloud), [True, True, False, False, True])
    all_nan = make_cloud("rclpy", layout, pack_points(layout, [{"x": [math.nan], "y": [0.0], "z": [0.0]}] * 5))
    assert ma.read_xyz(all_nan).shape == (0, 3)
