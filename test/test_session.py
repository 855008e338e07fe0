"""RefinerSession, the one ingestion object: frame rule, deskew policy, drops and outputs in one
place, for messages of either flavour (rclpy classes and rosbags classes, decoded by
dsmnet_ros.pipeline.records). Real message objects; no ROS graph needed."""
from __future__ import annotations

import threading

import numpy as np
import pytest
from pipeline_scene import make_capture

import msgs_adapters as ma
from dsmnet_ros.config import RefinerConfig, apply_flat
from dsmnet_ros.geometry.se3 import transform_points
from dsmnet_ros.io.bags import default_typestore
from dsmnet_ros.pipeline.core import RefinerCore
from dsmnet_ros.pipeline.records import (
    CloudRecord,
    MalformedMessageError,
    OdometryRecord,
    cloud_record,
    odometry_record,
)
from dsmnet_ros.pipeline.session import NOTE, RefinerSession

TS = default_typestore()
#: a time field with count 2: msgs_adapters refuses it (PointCloudLayoutError)
BAD_TIME_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("time", "<f4", (2,))])


def _config(**flat) -> RefinerConfig:
    return apply_flat(RefinerConfig(), {"backend.name": "gicp", "keyframes.min_translation_m": 0.3,
                                        **flat}).validate()


def _cloud_msg(points: np.ndarray, stamp_ns: int, frame_id: str, cls, *, times: np.ndarray | None = None,
               bad_times: bool = False):
    if bad_times:
        data = np.zeros(len(points), dtype=BAD_TIME_DTYPE)
    elif times is not None:
        data = np.zeros(len(points), dtype=ma.XYZIRT_DTYPE)
        data["time"] = times
    else:
        header = ma.header_from(frame_id, int(stamp_ns), cls)
        return ma.create_cloud_xyz32(header, points, msg_cls=cls)
    data["x"], data["y"], data["z"] = points.T
    return ma.create_cloud_structured(data, frame_id=frame_id, stamp_ns=int(stamp_ns), msg_cls=cls)


def _odom_msg(T: np.ndarray, stamp_ns: int, cls, frame_id: str = "camera_init", child: str = "body"):
    return ma.odometry_from_T(T, stamp_ns=int(stamp_ns), frame_id=frame_id, child_frame_id=child, msg_cls=cls)


def _classes(flavour: str):
    if flavour == "rclpy":
        from nav_msgs.msg import Odometry
        from sensor_msgs.msg import PointCloud2

        return PointCloud2, Odometry
    return TS.types["sensor_msgs/msg/PointCloud2"], TS.types["nav_msgs/msg/Odometry"]


def test_fast_lio_camera_init_clouds_are_read_in_the_odometry_frame():
    """FAST-LIO publishes registered clouds in its odometry frame 'camera_init' (not the
    configured 'odom'): the session reads them as odom-frame clouds, the first one held until the
    first odometry names that frame."""
    capture = make_capture(16, seed=3)
    cloud_cls, odom_cls = _classes("rosbags")
    session = RefinerSession(_config())
    direct = RefinerCore(_config())
    clouds_odom = [transform_points(capture.T_odom_sensor[i], c.astype(np.float64)).astype(np.float32)
                   for i, c in enumerate(capture.clouds_sensor)]
    # the first cloud comes before any odometry: it must wait for it, not be read as sensor-frame
    session.add_cloud(cloud_record(_cloud_msg(clouds_odom[0], capture.stamps_ns[0], "camera_init", cloud_cls),
                                   point_times=False))
    assert session.pending_clouds == 1
    direct.add_cloud(capture.stamps_ns[0], clouds_odom[0], frame="odom")
    for i in range(len(capture.stamps_ns)):
        session.add_odometry(odometry_record(_odom_msg(capture.T_odom_sensor[i], capture.stamps_ns[i], odom_cls)))
        direct.add_odometry(capture.stamps_ns[i], capture.T_odom_sensor[i])
        if i:
            msg = _cloud_msg(clouds_odom[i], capture.stamps_ns[i], "camera_init", cloud_cls)
            session.add_cloud(cloud_record(msg, point_times=False))
            direct.add_cloud(capture.stamps_ns[i], clouds_odom[i], frame="odom")
    session.flush()
    direct.flush()
    stamps, poses = session.trajectory()
    want_stamps, want_poses = direct.trajectory()
    assert len(stamps) >= 5
    np.testing.assert_array_equal(stamps, want_stamps)
    assert np.abs(poses - want_poses).max() < 1e-6
    assert session.counters().dropped == 0
    notes = [m for k, m in session.drain_events() if k == NOTE]
    assert any("camera_init" in m for m in notes), notes  # the odom_frame mismatch is named once

    # read as sensor-frame clouds instead, the same points give another map: the rule matters
    wrong = RefinerCore(_config())
    for i in range(len(capture.stamps_ns)):
        wrong.add_odometry(capture.stamps_ns[i], capture.T_odom_sensor[i])
        wrong.add_cloud(capture.stamps_ns[i], clouds_odom[i], frame="sensor")
    wrong.flush()
    assert len(wrong.map_points()) != len(session.map_points()) or \
        np.abs(wrong.map_points() - session.map_points()).max() > 0.1


@pytest.mark.parametrize("flavour", ["rclpy", "rosbags"])
def test_a_bad_time_field_costs_only_the_deskew(flavour):
    capture = make_capture(12, seed=5)
    cloud_cls, odom_cls = _classes(flavour)
    config = _config(**{"input.deskew": True})
    session = RefinerSession(config)
    direct = RefinerCore(config)
    bad = {3, 7}
    for i, stamp in enumerate(capture.stamps_ns):
        points = capture.clouds_sensor[i]
        times = np.linspace(0.0, 0.09, len(points))
        msg = _cloud_msg(points, stamp, "body", cloud_cls, times=times, bad_times=i in bad)
        record = cloud_record(msg, point_times=session.wants_point_times)
        assert (record.times_error is not None) == (i in bad)
        assert record.point_times_s is None if i in bad else np.allclose(record.point_times_s, times, atol=1e-6)
        session.add_odometry(odometry_record(_odom_msg(capture.T_odom_sensor[i], stamp, odom_cls)))
        session.add_cloud(record)
        direct.add_odometry(stamp, capture.T_odom_sensor[i])
        direct.add_cloud(stamp, points, point_times_s=None if i in bad else record.point_times_s)
    session.flush()
    direct.flush()
    counters = session.counters()
    assert session.bad_point_times == len(bad)
    assert counters.dropped == 0, counters.drops  # kept, not dropped as malformed
    assert counters.deskewed == direct.counters.deskewed > 0
    deskew_events = [m for k, m in session.drain_events() if k == "deskew" and "unusable" in m]
    assert len(deskew_events) == len(bad) and "count=2" in deskew_events[0]
    np.testing.assert_array_equal(session.trajectory()[0], direct.trajectory()[0])
    assert np.abs(session.trajectory()[1] - direct.trajectory()[1]).max() < 1e-9


def test_both_message_flavours_give_the_same_records():
    capture = make_capture(2, seed=1)
    records = {}
    for flavour in ("rclpy", "rosbags"):
        cloud_cls, odom_cls = _classes(flavour)
        times = np.linspace(0.0, 0.09, len(capture.clouds_sensor[0]))
        cloud = cloud_record(_cloud_msg(capture.clouds_sensor[0], capture.stamps_ns[0], "body", cloud_cls,
                                        times=times), point_times=True)
        cov = np.diag([0.01, 0.02, 0.03, 0.001, 0.002, 0.003])
        odom_msg = ma.odometry_from_T(capture.T_odom_sensor[0], stamp_ns=int(capture.stamps_ns[0]),
                                      frame_id="camera_init", child_frame_id="body", msg_cls=odom_cls,
                                      covariance=cov)
        records[flavour] = (cloud, odometry_record(odom_msg))
    (c1, o1), (c2, o2) = records["rclpy"], records["rosbags"]
    assert (c1.stamp_ns, c1.frame_id) == (c2.stamp_ns, c2.frame_id) == (int(capture.stamps_ns[0]), "body")
    np.testing.assert_array_equal(c1.points, c2.points)
    np.testing.assert_array_equal(c1.point_times_s, c2.point_times_s)
    assert (o1.frame_id, o1.child_frame_id) == (o2.frame_id, o2.child_frame_id) == ("camera_init", "body")
    np.testing.assert_array_equal(o1.T_odom_sensor, o2.T_odom_sensor)
    np.testing.assert_array_equal(o1.covariance, o2.covariance)
    assert o1.covariance[2, 2] == pytest.approx(0.03)


def test_malformed_messages_raise_one_error_type():
    cloud_cls, odom_cls = _classes("rosbags")
    empty = cloud_cls(header=ma.header_from("body", 5, cloud_cls), height=1, width=3, fields=[],
                      is_bigendian=False, point_step=0, row_step=0, data=np.zeros(0, np.uint8), is_dense=True)
    with pytest.raises(MalformedMessageError, match="PointCloud2"):
        cloud_record(empty, point_times=False)
    odom = _odom_msg(np.eye(4), 5, odom_cls)
    odom.pose.pose.orientation.w = 0.0  # a zero quaternion
    with pytest.raises(MalformedMessageError, match="Odometry"):
        odometry_record(odom)


def test_drops_are_counted_in_one_place_from_any_thread():
    capture = make_capture(8, seed=2)
    session = RefinerSession(_config(**{"sync.max_pending_clouds": 3}))
    # transports count their drops from several threads at once
    threads = [threading.Thread(target=lambda: [session.drop("queue_full") for _ in range(500)]) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    session.drop("malformed", "a broken cloud")
    # five clouds before any odometry: held for their frame, the oldest two overflow the wait
    for i in range(5):
        session.add_cloud(CloudRecord(int(capture.stamps_ns[i]), capture.clouds_sensor[i], frame_id="body"))
    assert session.pending_clouds == 3
    for i in range(len(capture.stamps_ns)):
        session.add_odometry(OdometryRecord(int(capture.stamps_ns[i]), capture.T_odom_sensor[i],
                                            frame_id="odom", child_frame_id="body"))
    session.add_cloud(CloudRecord(int(capture.stamps_ns[6]) + 1, capture.clouds_sensor[6], frame_id="map"))
    session.flush()
    drops = session.counters().drops
    assert drops["queue_full"] == 2000 and drops["malformed"] == 1
    assert drops["pending_overflow"] == 2 and drops["frame"] == 1
    assert session.counters().dropped == 2004
    kinds = [k for k, _ in session.drain_events()]
    assert "malformed" in kinds and "frame:map" in kinds and "frame_wait" in kinds

    # clouds that never see an odometry message are dropped as no_odom at the end
    lonely = RefinerSession(_config())
    for i in range(3):
        lonely.add_cloud(CloudRecord(int(capture.stamps_ns[i]), capture.clouds_sensor[i], frame_id="body"))
    lonely.flush()
    assert lonely.counters().drops["no_odom"] == 3 and lonely.pending_clouds == 0


def test_snapshot_and_map_view_follow_the_state():
    capture = make_capture(12, seed=4)
    session = RefinerSession(_config())
    snap = session.snapshot()
    assert snap.map_voxels == 0 and len(snap.stamps_ns) == 0
    view0 = session.map_view()
    for i in range(len(capture.stamps_ns)):
        session.add_odometry(OdometryRecord(int(capture.stamps_ns[i]), capture.T_odom_sensor[i]))
        session.add_cloud(CloudRecord(int(capture.stamps_ns[i]), capture.clouds_sensor[i]))
        snap = session.snapshot(snap)
    session.flush()
    snap = session.snapshot(snap)
    view = session.map_view()
    assert view.version != view0.version and view.version == snap.map_version
    assert session.map_view() is view and session.last_map_view is view  # not read out again
    # the map's own order (O(voxels), no sort by key): the same voxels as the key-ordered points
    keyed = session.map_points()
    assert not np.array_equal(view.points, keyed)
    np.testing.assert_array_equal(view.points[np.lexsort(view.points.T)], keyed[np.lexsort(keyed.T)])
    assert view.counts.dtype == np.uint32 and len(view.counts) == len(view.points) == snap.map_voxels
    np.testing.assert_array_equal(snap.stamps_ns, session.trajectory()[0])
    T = capture.T_odom_sensor[-1]
    np.testing.assert_array_equal(snap.correct(T), session.correct(T))
    assert not np.allclose(snap.T_map_odom, np.eye(4))  # the refinement moved the map
    session.reset("test")
    assert session.map_version != view.version and session.counters().resets == 1
