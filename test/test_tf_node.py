"""TF over real DDS (loopback): the refiner publishes map->odom on /tf and takes extrinsics from
/tf_static; clouds in other frames are brought in, waited for, or dropped (pipeline/frames.py)."""
from __future__ import annotations

import numpy as np
from geometry_msgs.msg import TransformStamped
from node_harness import Driver, cloud_xyz, odometry
from pipeline_scene import make_capture
from rclpy.duration import Duration
from ros_helpers import interrupt, start_refiner
from scipy.spatial.transform import Rotation
from tf2_msgs.msg import TFMessage

import msgs_adapters as ma
from dsmnet_ros.config import RefinerConfig
from dsmnet_ros.geometry.se3 import invert, make_T, transform_points
from dsmnet_ros.nodes.tf import TF_QOS, TF_STATIC_QOS, fill_transform
from dsmnet_ros.pipeline.core import RefinerCore

N_FRAMES = 30
#: base_link -> velodyne: 30 cm ahead, 80 cm up, turned 90 deg and pitched 3 deg
T_BASE_VELO = make_T(Rotation.from_euler("xyz", [0.0, np.radians(3.0), np.pi / 2]).as_matrix(),
                     np.array([0.3, -0.1, 0.8]))
COMMON = ("-p", "input.reliability:=reliable", "-p", "input.qos_depth:=100", "-p", "input.cloud_queue_size:=100",
          "-p", "keyframes.min_translation_m:=0.3", "-p", "backend.name:=gicp",
          "-p", "output.diagnostics_period_s:=0.2")


def _offline(capture, *, frame: str = "sensor", clouds=None, clouds_first: int = 0):
    """The reference: the core fed directly, base_link (or odom) clouds, the node's settings."""
    config = RefinerConfig()
    config.backend.name = "gicp"
    config.keyframes.min_translation_m = 0.3
    core = RefinerCore(config)
    clouds = capture.clouds_sensor if clouds is None else clouds
    outputs = []
    for i in range(clouds_first):
        outputs += core.add_cloud(capture.stamps_ns[i], clouds[i], frame=frame)
    for i in range(len(capture.stamps_ns)):
        outputs += core.add_odometry(capture.stamps_ns[i], capture.T_odom_sensor[i])
        if i >= clouds_first:
            outputs += core.add_cloud(capture.stamps_ns[i], clouds[i], frame=frame)
    return core, outputs


def _stop(proc, log_path) -> str:
    rc, _ = interrupt(proc, timeout_s=10.0)
    proc.communicate()
    log = log_path.read_text(errors="replace")
    assert rc == 0, f"refiner exit status {rc}; log:\n{log}"
    return log


def _assert_same_cloud(points: np.ndarray, reference: np.ndarray, tol_m: float = 2e-3) -> None:
    """Equal up to the float32 round trip of a frame change: a point or two may cross a voxel
    boundary, so compare sizes within 1% and nearest neighbours both ways."""
    from scipy.spatial import cKDTree

    assert abs(len(points) - len(reference)) <= max(2, 0.01 * len(reference)), (len(points), len(reference))
    assert np.percentile(cKDTree(reference).query(points)[0], 99) < tol_m
    assert np.percentile(cKDTree(points).query(reference)[0], 99) < tol_m


def _path(driver) -> tuple[np.ndarray, np.ndarray]:
    poses = ma.poses_from_path(driver.received["path"][-1])
    return np.array([s for s, _ in poses]), np.array([T for _, T in poses])


def test_map_odom_on_tf_and_velodyne_clouds_through_tf_static(tmp_path):
    capture = make_capture(N_FRAMES, seed=5)
    offline, offline_outputs = _offline(capture)  # the same clouds, already in base_link
    clouds_velo = [transform_points(invert(T_BASE_VELO), c.astype(np.float64)).astype(np.float32)
                   for c in capture.clouds_sensor]
    log_path = tmp_path / "refiner.log"
    proc = start_refiner(*COMMON, log_path=log_path)
    driver = Driver("tf_test_driver")
    tf_msgs: list[TFMessage] = []
    try:
        node = driver.node
        node.create_subscription(TFMessage, "/tf", tf_msgs.append, TF_QOS)
        pub_static = node.create_publisher(TFMessage, "/tf_static", TF_STATIC_QOS)
        static = TransformStamped()
        static.header.frame_id, static.child_frame_id = "base_link", "velodyne"
        fill_transform(static.transform, T_BASE_VELO)
        pub_static.publish(TFMessage(transforms=[static]))  # transient local: the node gets it late too
        assert driver.wait_connected(), "refiner never connected"
        assert driver.wait(lambda: pub_static.get_subscription_count() > 0
                           and node.count_publishers("/tf") > 0, 20.0), "no /tf_static reader or /tf writer"
        driver.pace(0.5)
        for i in range(N_FRAMES):
            stamp = capture.stamps_ns[i]
            driver.pub_odom.publish(odometry(capture.T_odom_sensor[i], stamp, child="base_link"))
            driver.pub_points.publish(cloud_xyz(clouds_velo[i], stamp, frame_id="velodyne"))
            if i == 10:  # a cloud in 'map': neither the odometry frame nor its child, no static link
                driver.pub_points.publish(cloud_xyz(capture.clouds_sensor[i], stamp + 1000, frame_id="map"))
            driver.pace(0.03)
        got = driver.received
        assert driver.wait(lambda: len(got["odometry"]) >= N_FRAMES and len(tf_msgs) >= N_FRAMES
                           and len(got["path"]) >= len(offline_outputs)
                           and driver.diagnostics().get("frames_processed") == str(N_FRAMES), 30.0), \
            (len(got["odometry"]), len(tf_msgs), len(got["path"]), driver.diagnostics())
        diag = driver.diagnostics()
        assert diag["drops.frame"] == "1" and diag["frames_in"] == str(N_FRAMES + 1), diag
        # one more odometry message once every window is done: its /tf must carry the last
        # window's correction (during the drive the worker may still lag, so the messages above
        # may all carry identity on a slow machine)
        extra_stamp = int(capture.stamps_ns[-1]) + 1_000_000
        driver.pub_odom.publish(odometry(capture.T_odom_sensor[-1], extra_stamp, child="base_link"))
        assert driver.wait(lambda: len(tf_msgs) >= N_FRAMES + 1 and len(got["odometry"]) >= N_FRAMES + 1, 10.0), \
            (len(tf_msgs), len(got["odometry"]))

        # /tf: one map->odom per odometry message, stamped with it, equal to the node's T_map_odom
        # (what ~/odometry applied to that same input message)
        transforms = [t for m in tf_msgs for t in m.transforms]
        assert {(t.header.frame_id, t.child_frame_id) for t in transforms} == {("map", "odom")}
        tf_stamps = [ma.stamp_ns_from_header(t.header) for t in transforms]
        assert tf_stamps == capture.stamps_ns.tolist() + [extra_stamp]
        T_odom_inputs = list(capture.T_odom_sensor) + [capture.T_odom_sensor[-1]]
        for t, out, T_odom_base in zip(transforms, got["odometry"], T_odom_inputs):
            T_map_odom_tf = ma.T_from_transform(t.transform)
            T_map_odom_odometry = ma.T_from_odometry(out) @ invert(T_odom_base)
            np.testing.assert_allclose(T_map_odom_tf, T_map_odom_odometry, atol=1e-6)
        corrections = [np.eye(4)] + [o.T_map_odom for o in offline_outputs]
        for t in transforms[:-1]:  # each carries the correction of some window so far (or none yet)
            assert min(np.abs(ma.T_from_transform(t.transform) - C).max() for C in corrections) < 1e-3
        last = ma.T_from_transform(transforms[-1].transform)
        assert np.abs(last - offline_outputs[-1].T_map_odom).max() < 1e-3
        assert np.abs(last - np.eye(4)).max() > 1e-4, "the correction never left identity"

        # velodyne clouds + base_link->velodyne give the map of base_link clouds (float32 round trip)
        stamps, T_path = _path(driver)
        ref_stamps, ref_T = offline.trajectory()
        windowed = ref_stamps <= offline_outputs[-1].stamp_ns
        assert np.array_equal(stamps, ref_stamps[windowed])
        assert np.abs(T_path[:, :3, 3] - ref_T[windowed, :3, 3]).max() < 1e-3
        _assert_same_cloud(ma.read_xyz(got["cloud"][-1]), offline_outputs[-1].points_map)
    finally:
        driver.close()
        log = _stop(proc, log_path)
    assert "extrinsic base_link -> velodyne from /tf_static" in log
    assert "dropped a cloud in frame 'map'" in log and "'base_link'" in log
    assert log.count("brought into the odometry child frame 'base_link'") == 1  # one mismatch note


def test_fast_lio_camera_init_clouds_before_the_first_odometry_are_read_in_the_odom_frame(tmp_path):
    """FAST-LIO publishes registered clouds in camera_init, its odometry frame, which is not
    frames.odom_frame ('odom'). Clouds that arrive before any odometry must wait for it, not be
    taken as sensor-frame clouds. Also: output.publish_tf:=false publishes no /tf."""
    capture = make_capture(N_FRAMES, seed=6)
    clouds_odom = [transform_points(T, c.astype(np.float64)).astype(np.float32)
                   for T, c in zip(capture.T_odom_sensor, capture.clouds_sensor)]
    early = 3
    offline, offline_outputs = _offline(capture, frame="odom", clouds=clouds_odom, clouds_first=early)
    log_path = tmp_path / "refiner.log"
    proc = start_refiner(*COMMON, "-p", "output.publish_tf:=false", log_path=log_path)
    driver = Driver("fastlio_test_driver")
    try:
        assert driver.wait_connected(), "refiner never connected"
        for i in range(early):
            driver.pub_points.publish(cloud_xyz(clouds_odom[i], capture.stamps_ns[i], frame_id="camera_init"))
            driver.pace(0.03)
        # the node has them (a reliable writer's first samples can come late): before any odometry
        assert driver.pub_points.wait_for_all_acked(Duration(seconds=10))
        driver.pace(0.3)
        for i in range(N_FRAMES):
            driver.pub_odom.publish(odometry(capture.T_odom_sensor[i], capture.stamps_ns[i],
                                             frame_id="camera_init", child="body"))
            if i >= early:
                driver.pub_points.publish(cloud_xyz(clouds_odom[i], capture.stamps_ns[i], frame_id="camera_init"))
            driver.pace(0.03)
        got = driver.received
        assert driver.wait(lambda: len(got["path"]) >= len(offline_outputs)
                           and driver.diagnostics().get("frames_processed") == str(N_FRAMES), 30.0), \
            driver.diagnostics()
        assert driver.diagnostics()["dropped"] == "0", driver.diagnostics()
        stamps, T_path = _path(driver)
        ref_stamps, ref_T = offline.trajectory()
        windowed = ref_stamps <= offline_outputs[-1].stamp_ns
        assert stamps[0] == capture.stamps_ns[0]  # the first, early cloud became the first keyframe
        assert np.array_equal(stamps, ref_stamps[windowed])
        assert np.abs(T_path[:, :3, 3] - ref_T[windowed, :3, 3]).max() < 1e-3
        # the first window holds the early clouds: misread as sensor-frame they land metres away
        _assert_same_cloud(ma.read_xyz(got["cloud"][0]), offline_outputs[0].points_map)
        assert driver.node.count_publishers("/tf") == 0
    finally:
        driver.close()
        log = _stop(proc, log_path)
    assert "frames.odom_frame:=camera_init" in log  # the odometry-frame mismatch: one warning
