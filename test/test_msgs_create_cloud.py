"""Writing PointCloud2: create_cloud / create_cloud_xyz32 / create_cloud_structured, both flavours."""
from __future__ import annotations

import numpy as np
import pytest
from test_msgs_reference import FLAVOURS, TYPESTORE

import msgs_adapters as ma


def cloud_cls(flavour: str) -> type:
    if flavour == "rclpy":
        from sensor_msgs.msg import PointCloud2

        return PointCloud2
    return TYPESTORE.types["sensor_msgs/msg/PointCloud2"]


def xyzirt_points(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    points = np.zeros(n, dtype=ma.XYZIRT_DTYPE)
    for axis in "xyz":
        points[axis] = rng.uniform(-30, 30, n)
    points["intensity"] = rng.uniform(0, 255, n)
    points["ring"] = np.arange(n) % 16
    points["time"] = np.linspace(0.0, 0.1, n)
    return points


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_create_cloud_structured_xyzirt_round_trip(flavour):
    points = xyzirt_points(100)
    cloud = ma.create_cloud_structured(points, frame_id="velodyne", stamp_ns=1_700_000_000_000_000_001,
                                       msg_cls=cloud_cls(flavour))
    assert type(cloud) is cloud_cls(flavour)
    assert (cloud.height, cloud.width, cloud.point_step, cloud.row_step) == (1, 100, 24, 2400)
    assert [(f.name, f.offset, f.datatype) for f in cloud.fields] == [
        ("x", 0, ma.FLOAT32), ("y", 4, ma.FLOAT32), ("z", 8, ma.FLOAT32), ("intensity", 12, ma.FLOAT32),
        ("ring", 16, ma.UINT16), ("time", 20, ma.FLOAT32)]
    assert cloud.header.frame_id == "velodyne" and cloud.header.stamp.nanosec == 1
    assert cloud.is_dense and not cloud.is_bigendian
    decoded = ma.read_points(cloud)
    assert decoded.tobytes() == points.tobytes()
    for name in ma.XYZIRT_DTYPE.names:
        np.testing.assert_array_equal(decoded[name], points[name])
    np.testing.assert_allclose(ma.read_point_times(cloud), points["time"].astype(np.float64))
    # The message owns its bytes: changing the input afterwards does not change it.
    points["x"] += 1.0
    assert not np.array_equal(ma.read_points(cloud)["x"], points["x"])


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_organized_big_endian_and_subarray_structured(flavour):
    dtype = np.dtype([("x", ">f4"), ("y", ">f4"), ("z", ">f4"), ("rgb", "u1", (3,)), ("range", ">u4")])
    grid = np.zeros((2, 3), dtype=dtype)
    grid["x"] = np.arange(6).reshape(2, 3)
    grid["rgb"] = [[[1, 2, 3]] * 3] * 2
    grid["range"] = 4_000_000_000
    grid["z"][1, 2] = np.nan
    cloud = ma.create_cloud_structured(grid, frame_id="os", stamp_ns=5, msg_cls=cloud_cls(flavour))
    assert (cloud.height, cloud.width) == (2, 3) and cloud.is_bigendian and not cloud.is_dense
    assert [(f.name, f.count) for f in cloud.fields] == [("x", 1), ("y", 1), ("z", 1), ("rgb", 3), ("range", 1)]
    back = ma.read_points(cloud, reshape_organized_cloud=True)
    assert back.shape == (2, 3)
    np.testing.assert_array_equal(back["x"], grid["x"])
    np.testing.assert_array_equal(back["rgb_2"], 3)
    np.testing.assert_array_equal(back["range"], 4_000_000_000)
    assert ma.read_xyz(cloud).shape == (5, 3)


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_create_cloud_takes_the_header_flavour_and_converts_fields(flavour):
    header = ma.header_from("lidar", 1_000, cloud_cls(flavour))
    # Fields from the *other* flavour are copied into the header's flavour.
    other = cloud_cls("rosbags" if flavour == "rclpy" else "rclpy")
    fields = [ma.point_field("x", 0, ma.FLOAT32, msg_cls=other), ma.point_field("y", 4, ma.FLOAT32, msg_cls=other),
              ma.point_field("z", 8, ma.FLOAT32, msg_cls=other), ma.point_field("ring", 12, ma.UINT16, msg_cls=other)]
    cloud = ma.create_cloud(header, fields, [(1.0, 2.0, 3.0, 7), (4.0, 5.0, 6.0, 8)], point_step=16)
    assert type(cloud) is cloud_cls(flavour)
    assert all(type(f).__name__.endswith("PointField") and type(f).__module__ == type(cloud).__module__.replace(
        "_point_cloud2", "_point_field") for f in cloud.fields)
    assert cloud.point_step == 16 and cloud.row_step == 32
    # mixed float32/uint16 fields: read_points_numpy needs dtype= (it refuses, as sensor_msgs_py)
    np.testing.assert_array_equal(ma.read_points_numpy(cloud, dtype=np.float64), [[1, 2, 3, 7], [4, 5, 6, 8]])
    plain = ma.create_cloud(header, fields, np.array([[1.0, 2.0, 3.0, 9.0]]))
    assert plain.point_step == 14 and ma.read_points(plain)["ring"][0] == 9
    organized = ma.create_cloud(header, fields, np.arange(24.0).reshape(2, 3, 4), is_dense=False)
    assert (organized.height, organized.width, organized.row_step, organized.is_dense) == (2, 3, 42, False)
    np.testing.assert_array_equal(ma.read_points_numpy(organized, reshape_organized_cloud=True, dtype=np.float64),
                                  np.arange(24.0).reshape(2, 3, 4))


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_create_cloud_xyz32(flavour):
    header = ma.header_from("base", 2_000_000_001, cloud_cls(flavour))
    xyz = np.array([[1.0, 2.0, 3.0], [np.nan, 0.0, 0.0]])
    cloud = ma.create_cloud_xyz32(header, xyz)
    assert cloud.point_step == 12 and cloud.width == 2 and not cloud.is_dense
    assert ma.stamp_ns_from_header(cloud.header) == 2_000_000_001
    np.testing.assert_array_equal(ma.read_xyz(cloud), [[1.0, 2.0, 3.0]])
    xyz32 = np.ones((3, 3), dtype=np.float32)
    aliased = ma.create_cloud_xyz32(header, xyz32)
    xyz32[:] = 5.0
    np.testing.assert_array_equal(ma.read_xyz(aliased), np.ones((3, 3)))
    assert ma.create_cloud_xyz32(header, np.zeros((0, 3))).width == 0


def test_write_errors_name_the_field():
    header = ma.header_from("lidar", 0, TYPESTORE)
    fields = [ma.point_field("x", 0, ma.FLOAT32, msg_cls=TYPESTORE), ma.point_field("ring", 4, ma.UINT8,
                                                                                    msg_cls=TYPESTORE)]
    with pytest.raises(ma.PointCloudLayoutError,
                       match=r"field 'ring' \(uint8\) cannot hold the given values \(range \[0.0, 300.0\]\)"):
        ma.create_cloud(header, fields, [(0.0, 0), (1.0, 300)])
    with pytest.raises(ma.PointCloudLayoutError, match=r"points have shape \(2, 3\); expected \(\.\.\., 2\)"):
        ma.create_cloud(header, fields, np.zeros((2, 3)))
    with pytest.raises(ma.PointCloudLayoutError, match=r"points lack field\(s\) \['ring'\]"):
        ma.create_cloud(header, fields, np.zeros(2, dtype=[("x", "<f4")]))
    with pytest.raises(ma.PointCloudLayoutError, match="expected \\(N, 3\\)"):
        ma.create_cloud_xyz32(header, np.zeros((4, 2)))
    with pytest.raises(ma.PointCloudLayoutError, match="mixes byte orders"):
        ma.create_cloud_structured(np.zeros(1, dtype=[("x", "<f4"), ("y", ">f4")]), frame_id="a", stamp_ns=0,
                                   msg_cls=TYPESTORE)
    with pytest.raises(ma.PointCloudLayoutError, match="no PointField datatype"):
        ma.create_cloud_structured(np.zeros(1, dtype=[("x", "<i8")]), frame_id="a", stamp_ns=0, msg_cls=TYPESTORE)
    with pytest.raises(ma.PointCloudLayoutError, match="expected a structured numpy array"):
        ma.create_cloud_structured(np.zeros((2, 3)), frame_id="a", stamp_ns=0, msg_cls=TYPESTORE)
    with pytest.raises(ma.HeaderStampError, match="stamp_ns=1.5"):
        ma.create_cloud_structured(np.zeros(1, dtype=ma.XYZIRT_DTYPE), frame_id="a", stamp_ns=1.5, msg_cls=TYPESTORE)


def test_message_class_resolution():
    rosbags_cloud = cloud_cls("rosbags")
    header_cls = TYPESTORE.types["std_msgs/msg/Header"]
    # Nested classes are found beside the outer class, or in the typestore when given.
    assert type(ma.header_from("a", 1, rosbags_cloud)) is header_cls
    assert type(ma.header_from("a", 1, TYPESTORE)) is header_cls
    assert type(ma.header_from("a", 1, rosbags_cloud, typestore=TYPESTORE)) is header_cls
    from std_msgs.msg import Header

    assert type(ma.header_from("a", 1, cloud_cls("rclpy"))) is Header
    with pytest.raises(ma.MessageClassError, match="neither an rclpy message class"):
        ma.header_from("a", 1, dict)
    with pytest.raises(ma.MessageClassError, match="not found beside msg_cls"):
        ma.message_classes.ClassResolver(rosbags_cloud).get("my_pkg/msg/Thing")
