"""Decoding messages read back from real rosbag2 files (sqlite3 and MCAP) written with rosbags in
tmp_path, and real rclpy messages through rclpy's own CDR serialization (no DDS needed)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import StoragePlugin, Writer
from test_msgs_reference import TYPESTORE, Layout, make_cloud, pack_points, reference_decode

import msgs_adapters as ma

CLOUD = "sensor_msgs/msg/PointCloud2"
ODOM = "nav_msgs/msg/Odometry"
PATH = "nav_msgs/msg/Path"
STAMP_NS = 1_700_000_000_100_000_000


def xyzirt(n: int) -> np.ndarray:
    rng = np.random.default_rng(n)
    points = np.zeros(n, dtype=ma.XYZIRT_DTYPE)
    for axis in "xyz":
        points[axis] = rng.uniform(-20, 20, n)
    points["x"][::11] = np.nan
    points["ring"] = np.arange(n) % 16
    points["time"] = np.linspace(0.0, 0.099, n)
    return points


def ouster_layout() -> Layout:
    return Layout(fields=[("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1), ("intensity", 16, 7, 1), ("t", 20, 6, 1),
                          ("ring", 26, 4, 1)], point_step=48, height=4, width=8, row_padding=16, stamp_ns=STAMP_NS)


def ouster_points(layout: Layout) -> list[dict]:
    return [{"x": [float(i)], "y": [1.0], "z": [-1.0], "intensity": [5.0], "t": [i * 1_000_000],
             "ring": [i // layout.width]} for i in range(layout.height * layout.width)]


def assert_same_points(a: np.ndarray, b: np.ndarray) -> None:
    """Field-by-field equality (NaN == NaN); padding bytes are not compared (numpy copies of
    padded structured arrays leave them undefined)."""
    assert a.dtype.names == b.dtype.names and a.shape == b.shape
    for name in a.dtype.names:
        np.testing.assert_array_equal(a[name], b[name])


def pose_at(k: int) -> np.ndarray:
    T = np.eye(4)
    c, s = np.cos(0.1 * k), np.sin(0.1 * k)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = [k, 0.5 * k, 0.0]
    return T


def write_bag(path: Path, storage: StoragePlugin) -> dict:
    """A bag with PointCloud2 (rosbags-built, hand-built organized+padded, rclpy-serialized),
    Odometry and Path messages. Returns what was written."""
    from sensor_msgs.msg import PointCloud2

    points = xyzirt(300)
    rosbags_cloud = ma.create_cloud_structured(points, frame_id="velodyne", stamp_ns=STAMP_NS,
                                               msg_cls=TYPESTORE.types[CLOUD])
    layout = ouster_layout()
    ouster_bytes = pack_points(layout, ouster_points(layout))
    ouster_cloud = make_cloud("rosbags", layout, ouster_bytes)
    rclpy_cloud = ma.create_cloud_structured(points[::-1].copy(), frame_id="velodyne", stamp_ns=STAMP_NS + 1,
                                             msg_cls=PointCloud2)
    odometry = [ma.odometry_from_T(pose_at(k), stamp_ns=STAMP_NS + k, frame_id="odom", child_frame_id="velodyne",
                                   msg_cls=TYPESTORE.types[ODOM], covariance=np.eye(6) * k) for k in range(3)]
    path_msg = ma.path_from_poses([(STAMP_NS + k, pose_at(k)) for k in range(3)], frame_id="odom",
                                  msg_cls=TYPESTORE.types[PATH])
    with Writer(path, version=9, storage_plugin=storage) as writer:
        cloud_conn = writer.add_connection("/points", CLOUD, typestore=TYPESTORE)
        ouster_conn = writer.add_connection("/ouster/points", CLOUD, typestore=TYPESTORE)
        rclpy_conn = writer.add_connection("/rclpy/points", CLOUD, typestore=TYPESTORE)
        odom_conn = writer.add_connection("/odom", ODOM, typestore=TYPESTORE)
        path_conn = writer.add_connection("/path", PATH, typestore=TYPESTORE)
        writer.write(cloud_conn, STAMP_NS, TYPESTORE.serialize_cdr(rosbags_cloud, CLOUD))
        writer.write(ouster_conn, STAMP_NS, TYPESTORE.serialize_cdr(ouster_cloud, CLOUD))
        writer.write(rclpy_conn, STAMP_NS + 1, serialize_message(rclpy_cloud))
        for k, odom in enumerate(odometry):
            writer.write(odom_conn, STAMP_NS + k, TYPESTORE.serialize_cdr(odom, ODOM))
        writer.write(path_conn, STAMP_NS + 3, TYPESTORE.serialize_cdr(path_msg, PATH))
    return {"points": points, "layout": layout, "ouster_bytes": ouster_bytes}


def read_bag(path: Path) -> dict[str, list]:
    messages: dict[str, list] = {}
    with AnyReader([path], default_typestore=TYPESTORE) as reader:
        for connection, _timestamp, raw in reader.messages():
            messages.setdefault(connection.topic, []).append((raw, reader.deserialize(raw, connection.msgtype)))
    return messages


@pytest.mark.parametrize("storage", [StoragePlugin.SQLITE3, StoragePlugin.MCAP], ids=["sqlite3", "mcap"])
def test_clouds_and_poses_read_back_from_a_rosbag2(tmp_path, storage):
    bag = tmp_path / f"bag_{storage.name.lower()}"
    written = write_bag(bag, storage)
    assert any(bag.glob("*.mcap" if storage == StoragePlugin.MCAP else "*.db3"))
    messages = read_bag(bag)
    points = written["points"]
    finite = np.isfinite(points["x"])

    (_raw, cloud), = messages["/points"]
    assert ma.read_points(cloud).tobytes() == points.tobytes()
    np.testing.assert_array_equal(ma.read_xyz(cloud), np.stack([points[a] for a in "xyz"], axis=1)[finite])
    np.testing.assert_allclose(ma.read_point_times(cloud, skip_nans=True),
                               points["time"][finite].astype(np.float64))
    assert ma.stamp_ns_from_header(cloud.header) == STAMP_NS and cloud.header.frame_id == "velodyne"

    (_raw, ouster), = messages["/ouster/points"]
    layout = written["layout"]
    assert ouster.row_step == layout.row_step  # row padding survived the bag
    grid = ma.read_points(ouster, reshape_organized_cloud=True)
    assert grid.shape == (4, 8)
    reference = reference_decode(written["ouster_bytes"], layout)
    np.testing.assert_array_equal(grid["t"].reshape(-1), [p["t"][0] for p in reference])
    np.testing.assert_array_equal(grid["ring"][:, 0], np.arange(4))
    np.testing.assert_allclose(ma.read_point_times(ouster), np.arange(32) * 1e-3)

    # Written by rclpy's serializer, read by rosbags: the same points, reversed.
    (_raw, from_rclpy), = messages["/rclpy/points"]
    assert_same_points(ma.read_points(from_rclpy), points[::-1])

    odometry = [msg for _raw, msg in messages["/odom"]]
    for k, odom in enumerate(odometry):
        np.testing.assert_allclose(ma.T_from_odometry(odom), pose_at(k), atol=1e-12)
        np.testing.assert_array_equal(ma.covariance6x6(odom), np.eye(6) * k)
        assert ma.stamp_ns_from_header(odom.header) == STAMP_NS + k
    (_raw, path_msg), = messages["/path"]
    assert [stamp for stamp, _T in ma.poses_from_path(path_msg)] == [STAMP_NS + k for k in range(3)]


def test_rclpy_messages_deserialized_from_bag_bytes(tmp_path):
    """The same bag bytes deserialized into real rclpy messages decode identically."""
    from nav_msgs.msg import Odometry, Path
    from sensor_msgs.msg import PointCloud2

    bag = tmp_path / "bag"
    written = write_bag(bag, StoragePlugin.SQLITE3)
    messages = read_bag(bag)
    for topic in ("/points", "/ouster/points", "/rclpy/points"):
        (raw, rosbags_msg), = messages[topic]
        rclpy_msg = deserialize_message(raw, PointCloud2)
        assert type(rclpy_msg).__module__.startswith("sensor_msgs.msg")
        assert_same_points(ma.read_points(rclpy_msg), ma.read_points(rosbags_msg))
        np.testing.assert_array_equal(ma.read_xyz(rclpy_msg), ma.read_xyz(rosbags_msg))
    (raw, _msg), = messages["/points"]
    np.testing.assert_allclose(ma.read_point_times(deserialize_message(raw, PointCloud2)),
                               written["points"]["time"].astype(np.float64))
    for k, (raw, _msg) in enumerate(messages["/odom"]):
        np.testing.assert_allclose(ma.T_from_odometry(deserialize_message(raw, Odometry)), pose_at(k), atol=1e-12)
    (raw, _msg), = messages["/path"]
    assert len(ma.poses_from_path(deserialize_message(raw, Path))) == 3


def test_rclpy_built_messages_serialize_and_match_rosbags_built_ones():
    """Messages built by msgs_adapters for rclpy pass rclpy's serializer, and rosbags reads the
    bytes back as the same message its own flavour builds. (The CDR bytes themselves may differ:
    rclpy leaves alignment padding uninitialized.)"""
    from nav_msgs.msg import Odometry
    from sensor_msgs.msg import PointCloud2

    points = xyzirt(64)
    rclpy_cloud = ma.create_cloud_structured(points, frame_id="v", stamp_ns=STAMP_NS, msg_cls=PointCloud2)
    rosbags_cloud = ma.create_cloud_structured(points, frame_id="v", stamp_ns=STAMP_NS, msg_cls=TYPESTORE.types[CLOUD])
    back = TYPESTORE.deserialize_cdr(bytes(serialize_message(rclpy_cloud)), CLOUD)
    for name in ("height", "width", "point_step", "row_step", "is_bigendian", "is_dense"):
        assert getattr(back, name) == getattr(rosbags_cloud, name), name
    assert back.fields == rosbags_cloud.fields and back.header == rosbags_cloud.header
    assert bytes(back.data) == bytes(rosbags_cloud.data)

    odom_args = {"stamp_ns": 7, "frame_id": "odom", "child_frame_id": "base", "covariance": np.eye(6)}
    rclpy_odom = ma.odometry_from_T(pose_at(2), msg_cls=Odometry, **odom_args)
    rosbags_odom = ma.odometry_from_T(pose_at(2), msg_cls=TYPESTORE.types[ODOM], **odom_args)
    back = TYPESTORE.deserialize_cdr(bytes(serialize_message(rclpy_odom)), ODOM)
    assert back.header == rosbags_odom.header and back.child_frame_id == "base"
    assert back.pose.pose == rosbags_odom.pose.pose
    np.testing.assert_array_equal(back.pose.covariance, rosbags_odom.pose.covariance)


def test_mcap_ros2_dynamic_messages_decode_by_duck_typing(tmp_path):
    """A third flavour: mcap_ros2's dynamically generated classes (``data`` is ``bytes``)."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    bag = tmp_path / "bag"
    written = write_bag(bag, StoragePlugin.MCAP)
    points = written["points"]
    finite = np.isfinite(points["x"])
    seen = set()
    with next(bag.glob("*.mcap")).open("rb") as stream:
        decoded = list(make_reader(stream, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
            topics=["/points", "/odom"]))
    for _schema, channel, _message, msg in decoded:
        seen.add(channel.topic)
        if channel.topic == "/points":
            assert isinstance(msg.data, bytes)
            np.testing.assert_array_equal(ma.read_xyz(msg), np.stack([points[a] for a in "xyz"], axis=1)[finite])
            np.testing.assert_allclose(ma.read_point_times(msg), points["time"].astype(np.float64))
        else:
            k = ma.stamp_ns_from_header(msg.header) - STAMP_NS
            np.testing.assert_allclose(ma.T_from_odometry(msg), pose_at(k), atol=1e-12)
    assert seen == {"/points", "/odom"}
