"""msgs_adapters as a drop-in for ``sensor_msgs_py.point_cloud2`` (issue 16).

sensor_msgs_py is not installable here, so its documented behaviour is checked by hand-built
messages (our own tests, not upstream's): ``read_points_list``, ``create_cloud_xyz32`` on an
organized ``(H, W, 3)`` array, ``read_points_numpy`` refusing mixed datatypes; and the deliberate
differences of docs/MSGS_ADAPTERS.md: ``(height, width)`` reshape, typed errors.
"""
from __future__ import annotations

import array
import struct

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header

import msgs_adapters as point_cloud2  # the import a port swaps in for sensor_msgs_py's

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)


def _mixed_cloud(flavour: str = "rclpy"):
    """3 points of x, y, z float32 + ring uint16 (+ 2 bytes padding), point_step 16, packed by hand."""
    rows = [(1.0, 2.0, 3.0, 7), (4.0, 5.0, 6.0, 8), (float("nan"), 0.5, 0.25, 9)]
    data = b"".join(struct.pack("<fffHxx", *row) for row in rows)
    specs = [("x", 0, PointField.FLOAT32), ("y", 4, PointField.FLOAT32), ("z", 8, PointField.FLOAT32),
             ("ring", 12, PointField.UINT16)]
    if flavour == "rclpy":
        fields = [PointField(name=n, offset=o, datatype=d, count=1) for n, o, d in specs]
        return PointCloud2(header=Header(frame_id="lidar"), height=1, width=3, fields=fields, is_bigendian=False,
                           point_step=16, row_step=48, data=array.array("B", data), is_dense=False), rows
    types = TYPESTORE.types
    fields = [types["sensor_msgs/msg/PointField"](name=n, offset=o, datatype=d, count=1) for n, o, d in specs]
    header = types["std_msgs/msg/Header"](stamp=types["builtin_interfaces/msg/Time"](sec=0, nanosec=0),
                                          frame_id="lidar")
    return types["sensor_msgs/msg/PointCloud2"](header=header, height=1, width=3, fields=fields,
                                                 is_bigendian=False, point_step=16, row_step=48,
                                                 data=np.frombuffer(data, np.uint8).copy(), is_dense=False), rows


# ---- read_points_list ------------------------------------------------------------------------------
@pytest.mark.parametrize("flavour", ["rclpy", "rosbags"])
def test_read_points_list_gives_named_tuples_of_every_field(flavour):
    cloud, rows = _mixed_cloud(flavour)
    points = point_cloud2.read_points_list(cloud)
    assert len(points) == 3
    assert type(points[0]).__name__ == "Point" and points[0]._fields == ("x", "y", "z", "ring")
    assert points[1] == (4.0, 5.0, 6.0, 8) and points[1].ring == 8 and points[1].y == 5.0
    assert np.isnan(points[2].x)


def test_read_points_list_options_select_skip_and_index():
    cloud, _ = _mixed_cloud()
    assert point_cloud2.read_points_list(cloud, field_names=["z", "x"], skip_nans=True) == [(3.0, 1.0), (6.0, 4.0)]
    assert point_cloud2.read_points_list(cloud, field_names=["ring"], uvs=[2, 0]) == [(9,), (7,)]
    empty = point_cloud2.create_cloud_xyz32(Header(), np.zeros((0, 3), np.float32))
    assert point_cloud2.read_points_list(empty) == []


# ---- read_points_numpy: one datatype, as sensor_msgs_py ----------------------------------------------
def test_read_points_numpy_refuses_mixed_datatypes_like_sensor_msgs_py():
    cloud, _ = _mixed_cloud()
    with pytest.raises(point_cloud2.MixedFieldTypesError, match=r"ring \(uint16\)"):
        point_cloud2.read_points_numpy(cloud)
    # ported code that expects sensor_msgs_py's AssertionError still catches it; ours is typed too
    with pytest.raises(AssertionError):
        point_cloud2.read_points_numpy(cloud, field_names=["x", "ring"])
    with pytest.raises(ValueError):
        point_cloud2.read_points_numpy(cloud)


def test_read_points_numpy_on_one_datatype_or_with_an_explicit_cast():
    cloud, rows = _mixed_cloud()
    xyz = point_cloud2.read_points_numpy(cloud, field_names=["x", "y", "z"], skip_nans=True)
    assert xyz.dtype == np.float32 and xyz.shape == (2, 3)
    np.testing.assert_array_equal(xyz, [r[:3] for r in rows[:2]])
    as_double = point_cloud2.read_points_numpy(cloud, dtype=np.float64)  # our extension: explicit cast
    assert as_double.shape == (3, 4) and as_double[2, 3] == 9.0


# ---- create_cloud_xyz32 on organized input -------------------------------------------------------
def test_create_cloud_xyz32_takes_an_organized_array_as_height_by_width():
    grid = np.arange(2 * 3 * 3, dtype=np.float32).reshape(2, 3, 3)  # H=2 rows of W=3 points
    cloud = point_cloud2.create_cloud_xyz32(Header(frame_id="cam"), grid)
    assert (cloud.height, cloud.width, cloud.point_step, cloud.row_step) == (2, 3, 12, 36)
    assert [f.name for f in cloud.fields] == ["x", "y", "z"]
    # row-major: point (u=2, v=1) is point 1 * width + 2 and its bytes are grid[1, 2]
    assert struct.unpack_from("<fff", bytes(cloud.data), (1 * 3 + 2) * 12) == tuple(grid[1, 2])
    back = point_cloud2.read_points_numpy(cloud, reshape_organized_cloud=True)
    assert back.shape == (2, 3, 3)
    np.testing.assert_array_equal(back, grid)


def test_create_cloud_xyz32_from_a_list_of_tuples_and_bad_shapes():
    cloud = point_cloud2.create_cloud_xyz32(Header(), [(1.0, 2.0, 3.0), (4.0, 5.0, 6.0)])
    assert (cloud.height, cloud.width) == (1, 2)
    assert point_cloud2.read_points_list(cloud)[1] == (4.0, 5.0, 6.0)
    with pytest.raises(point_cloud2.PointCloudLayoutError, match=r"\(H, W, 3\)"):
        point_cloud2.create_cloud_xyz32(Header(), np.zeros((2, 3, 4), np.float32))


# ---- the deliberate difference: (height, width) ---------------------------------------------------
def test_organized_clouds_reshape_to_height_by_width():
    """sensor_msgs_py reshapes to (width, height), which puts point v * width + u at the wrong
    place for every organized cloud with height > 1; we keep ROS's row-major (height, width)."""
    rng = np.random.default_rng(3)
    grid = rng.normal(size=(4, 5, 3)).astype(np.float32)
    cloud = point_cloud2.create_cloud_xyz32(Header(), grid)
    points = point_cloud2.read_points(cloud, reshape_organized_cloud=True)
    assert points.shape == (cloud.height, cloud.width) == (4, 5)
    v, u = 3, 1
    flat = point_cloud2.read_points(cloud)
    assert points[v, u] == flat[v * cloud.width + u]
    assert points["x"][v, u] == grid[v, u, 0]
