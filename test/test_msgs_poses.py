"""Pose / PoseStamped / PoseWithCovarianceStamped / TransformStamped / Odometry / Path / Header
<-> float64 4x4, for rclpy and rosbags messages."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_msgs_reference import FLAVOURS, TYPESTORE

import msgs_adapters as ma


def msg_class(flavour: str, type_name: str) -> type:
    if flavour == "rosbags":
        return TYPESTORE.types[type_name]
    import importlib

    pkg, _, name = type_name.partition("/msg/")
    return getattr(importlib.import_module(f"{pkg}.msg"), name)


def rotation_about(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues' formula, written out independently of msgs_adapters.quaternion."""
    axis = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k


def transform(axis=(0.3, -0.5, 0.8), angle=1.1, translation=(1.0, -2.0, 0.5)) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = rotation_about(np.array(axis), angle)
    T[:3, 3] = translation
    return T


def rotation_error_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    return math.degrees(math.acos(np.clip((np.trace(R_a.T @ R_b) - 1) / 2, -1, 1)))


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_pose_quaternion_matches_axis_angle(flavour):
    T = transform(axis=(0, 0, 1), angle=math.pi / 2, translation=(1, 2, 3))
    pose = ma.pose_from_T(T, msg_class(flavour, "geometry_msgs/msg/Pose"))
    q = pose.orientation
    # 90 degrees about z: (0, 0, sin 45, cos 45).
    np.testing.assert_allclose([q.x, q.y, q.z, q.w], [0, 0, math.sqrt(0.5), math.sqrt(0.5)], atol=1e-12)
    assert (pose.position.x, pose.position.y, pose.position.z) == (1.0, 2.0, 3.0)
    np.testing.assert_allclose(ma.T_from_pose(pose), T, atol=1e-12)


@settings(max_examples=80, deadline=None)
@given(axis=st.tuples(*[st.floats(-1, 1)] * 3).filter(lambda a: np.linalg.norm(a) > 1e-3),
       angle=st.floats(0, math.pi), translation=st.tuples(*[st.floats(-1e4, 1e4)] * 3),
       flavour=st.sampled_from(FLAVOURS))
def test_pose_round_trip_within_1e_9(axis, angle, translation, flavour):
    T = transform(axis, angle, translation)
    pose = ma.pose_from_T(T, msg_class(flavour, "geometry_msgs/msg/Pose"))
    assert pose.orientation.w >= 0.0
    back = ma.T_from_pose(pose)
    # arccos is ill-conditioned near 0, so compare matrices: 1e-12 per entry is ~6e-11 degrees.
    np.testing.assert_allclose(back[:3, :3], T[:3, :3], rtol=0, atol=1e-12)
    assert rotation_error_deg(back[:3, :3], T[:3, :3]) < 1e-5  # degrees
    np.testing.assert_allclose(back[:3, 3], T[:3, 3], rtol=0, atol=1e-9)  # metres
    np.testing.assert_array_equal(back[3], [0, 0, 0, 1])


@pytest.mark.parametrize("angle", [math.pi, math.pi - 1e-9])
def test_half_turn_rotations_are_exact(angle):
    for axis in ([1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [1, -2, 3]):
        T = transform(axis, angle, (0, 0, 0))
        back = ma.T_from_pose(ma.pose_from_T(T, TYPESTORE))
        np.testing.assert_allclose(back, T, atol=1e-9)


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_stamped_messages_round_trip(flavour):
    T = transform()
    stamp_ns = 1_700_000_123_000_000_456
    cls = msg_class(flavour, "geometry_msgs/msg/PoseStamped")
    pose_stamped = ma.pose_stamped_from_T(T, stamp_ns=stamp_ns, frame_id="map", msg_cls=cls)
    assert type(pose_stamped) is cls and pose_stamped.header.frame_id == "map"
    assert ma.stamp_ns_from_header(pose_stamped.header) == stamp_ns
    np.testing.assert_allclose(ma.T_from_pose_stamped(pose_stamped), T, atol=1e-12)

    cls = msg_class(flavour, "geometry_msgs/msg/TransformStamped")
    tf = ma.transform_stamped_from_T(T, stamp_ns=stamp_ns, frame_id="odom", child_frame_id="base_link", msg_cls=cls)
    assert (tf.header.frame_id, tf.child_frame_id) == ("odom", "base_link")
    np.testing.assert_allclose(ma.T_from_transform_stamped(tf), T, atol=1e-12)

    cls = msg_class(flavour, "geometry_msgs/msg/PoseWithCovarianceStamped")
    covariance = np.diag([0.01, 0.02, 0.03, 0.001, 0.002, 0.003])
    covariance[0, 5] = covariance[5, 0] = 1e-4
    pwc = ma.pose_with_covariance_stamped_from_T(T, stamp_ns=stamp_ns, frame_id="map", msg_cls=cls,
                                                 covariance=covariance)
    np.testing.assert_allclose(ma.T_from_pose_with_covariance_stamped(pwc), T, atol=1e-12)
    np.testing.assert_array_equal(ma.covariance6x6(pwc), covariance)
    assert ma.covariance6x6(pwc)[0, 5] == 1e-4  # row-major: index 5 of the flat array
    assert np.asarray(pwc.pose.covariance)[5] == 1e-4


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_odometry_round_trip(flavour):
    T = transform(angle=0.3)
    cls = msg_class(flavour, "nav_msgs/msg/Odometry")
    cov = np.arange(36, dtype=float).reshape(6, 6)
    odom = ma.odometry_from_T(T, stamp_ns=42, frame_id="odom", child_frame_id="velodyne", msg_cls=cls,
                              covariance=cov, twist=[1, 2, 3, 0.1, 0.2, 0.3], twist_covariance=np.eye(6))
    assert type(odom) is cls and odom.child_frame_id == "velodyne"
    np.testing.assert_allclose(ma.T_from_odometry(odom), T, atol=1e-12)
    np.testing.assert_array_equal(ma.covariance6x6(odom), cov)
    np.testing.assert_array_equal(ma.covariance6x6(odom, which="twist"), np.eye(6))
    np.testing.assert_array_equal(ma.twist_from_odometry(odom), [1, 2, 3, 0.1, 0.2, 0.3])
    bare = ma.odometry_from_T(np.eye(4), stamp_ns=0, frame_id="o", child_frame_id="c", msg_cls=cls)
    np.testing.assert_array_equal(ma.covariance6x6(bare), np.zeros((6, 6)))


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_path_round_trip(flavour):
    poses = [(1_000 * k, transform(angle=0.1 * k, translation=(k, 0, 0))) for k in range(5)]
    cls = msg_class(flavour, "nav_msgs/msg/Path")
    path = ma.path_from_poses(poses, frame_id="map", msg_cls=cls)
    assert type(path) is cls and len(path.poses) == 5
    assert ma.stamp_ns_from_header(path.header) == 4_000
    assert all(p.header.frame_id == "map" for p in path.poses)
    for (stamp_ns, T), (back_ns, back_T) in zip(poses, ma.poses_from_path(path), strict=True):
        assert back_ns == stamp_ns
        np.testing.assert_allclose(back_T, T, atol=1e-12)
    empty = ma.path_from_poses([], frame_id="map", msg_cls=cls, stamp_ns=9)
    assert len(empty.poses) == 0 and ma.stamp_ns_from_header(empty.header) == 9


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_non_unit_quaternion_is_normalized_and_zero_or_nan_raises(flavour):
    pose = ma.pose_from_T(np.eye(4), msg_class(flavour, "geometry_msgs/msg/Pose"))
    pose.orientation.z, pose.orientation.w = 2.0, 2.0  # 90 deg about z, norm 2*sqrt(2)
    np.testing.assert_allclose(ma.T_from_pose(pose)[:3, :3], rotation_about([0, 0, 1], math.pi / 2), atol=1e-12)
    pose.orientation.z, pose.orientation.w = 0.0, 0.0
    with pytest.raises(ma.PoseMessageError,
                       match=r"pose.orientation=\(x, y, z, w\)=\(0.0, 0.0, 0.0, 0.0\) has zero norm"):
        ma.T_from_pose(pose)
    pose.orientation.w = math.nan
    with pytest.raises(ma.PoseMessageError, match="is not finite"):
        ma.T_from_pose(pose)
    pose.orientation.w = 1.0
    pose.position.y = math.inf
    with pytest.raises(ma.PoseMessageError, match=r"pose.position=\(x, y, z\)=\(0.0, inf, 0.0\) is not finite"):
        ma.T_from_pose(pose)


def test_bad_matrices_and_covariances_raise():
    with pytest.raises(ma.PoseMessageError, match=r"T has shape \(3, 3\)"):
        ma.pose_from_T(np.eye(3), TYPESTORE)
    scaled = np.eye(4)
    scaled[:3, :3] *= 1.1
    with pytest.raises(ma.PoseMessageError, match=r"T\[:3, :3\] is not a rotation"):
        ma.pose_from_T(scaled, TYPESTORE)
    mirrored = np.diag([1.0, 1.0, -1.0, 1.0])
    with pytest.raises(ma.PoseMessageError, match="det = -1"):
        ma.pose_from_T(mirrored, TYPESTORE)
    bottom = np.eye(4)
    bottom[3, 0] = 0.5
    with pytest.raises(ma.PoseMessageError, match=r"T\[3\]=\[0.5, 0.0, 0.0, 1.0\]"):
        ma.pose_from_T(bottom, TYPESTORE)
    nan = np.eye(4)
    nan[0, 3] = np.nan
    with pytest.raises(ma.PoseMessageError, match="non-finite"):
        ma.transform_stamped_from_T(nan, stamp_ns=0, frame_id="a", child_frame_id="b", msg_cls=TYPESTORE)
    with pytest.raises(ma.PoseMessageError, match="covariance has 35 values"):
        ma.pose_with_covariance_stamped_from_T(np.eye(4), stamp_ns=0, frame_id="a", msg_cls=TYPESTORE,
                                               covariance=np.zeros(35))
    with pytest.raises(ma.PoseMessageError, match="twist="):
        ma.odometry_from_T(np.eye(4), stamp_ns=0, frame_id="a", child_frame_id="b", msg_cls=TYPESTORE, twist=[1, 2])
    with pytest.raises(ma.PoseMessageError, match="which='accel'"):
        ma.covariance6x6(object(), which="accel")


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_header_stamps(flavour):
    header = ma.header_from("lidar", -1, msg_class(flavour, "std_msgs/msg/Header"))
    assert (header.stamp.sec, header.stamp.nanosec) == (-1, 999_999_999)
    assert ma.stamp_ns_from_header(header) == -1
    ma.set_header_stamp(header, 1_700_000_000_999_999_999)
    assert (header.stamp.sec, header.stamp.nanosec) == (1_700_000_000, 999_999_999)
    assert ma.stamp_ns_from_header(header.stamp) == 1_700_000_000_999_999_999
    ma.set_header_stamp(header, np.int64(5))
    assert ma.stamp_ns_from_header(header) == 5
    with pytest.raises(ma.HeaderStampError, match="outside int32"):
        ma.set_header_stamp(header, 2**31 * 1_000_000_000)
    with pytest.raises(ma.HeaderStampError, match=r"stamp_ns=1.0 is not an integer"):
        ma.header_from("a", 1.0, TYPESTORE)
    bad = ma.header_from("a", 0, TYPESTORE)
    bad.stamp.nanosec = 1_000_000_000
    with pytest.raises(ma.HeaderStampError, match=r"stamp.nanosec=1000000000 is outside \[0, 1e9\)"):
        ma.stamp_ns_from_header(bad)


def test_batched_quaternions_and_pose_stamped_list_equal_the_one_by_one_ones():
    from geometry_msgs.msg import PoseStamped

    from msgs_adapters.errors import PoseMessageError
    from msgs_adapters.quaternion import quaternion_from_rotation, quaternions_from_rotations

    rng = np.random.default_rng(7)
    rotations = [rotation_about(rng.normal(size=3), rng.uniform(0.0, math.pi)) for _ in range(200)]
    rotations += [np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0]), np.eye(3)]
    R = np.stack(rotations)
    one_by_one = np.stack([quaternion_from_rotation(r) for r in R])
    assert np.array_equal(quaternions_from_rotations(R), one_by_one)  # bit for bit, 180 deg included
    T = np.tile(np.eye(4), (len(R), 1, 1))
    T[:, :3, :3], T[:, :3, 3] = R, rng.normal(size=(len(R), 3))
    stamps = 10**18 + 123 + np.arange(len(T), dtype=np.int64) * 10**8
    batch = ma.pose_stamped_list_from_T(T, stamps, frame_id="map", msg_cls=PoseStamped)
    assert batch == [ma.pose_stamped_from_T(t, stamp_ns=int(s), frame_id="map", msg_cls=PoseStamped)
                     for t, s in zip(T, stamps)]
    assert ma.pose_stamped_list_from_T(T[:0], stamps[:0], frame_id="map", msg_cls=PoseStamped) == []
    bad = T.copy()
    bad[3, :3, :3] *= 1.1  # not a rotation: the one-by-one error, naming the pose
    with pytest.raises(PoseMessageError, match="is not a rotation"):
        ma.pose_stamped_list_from_T(bad, stamps, frame_id="map", msg_cls=PoseStamped)
    with pytest.raises(PoseMessageError, match="shape"):
        ma.pose_stamped_list_from_T(T[:, :3], stamps, frame_id="map", msg_cls=PoseStamped)
