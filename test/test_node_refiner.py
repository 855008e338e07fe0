"""The installed refiner over real DDS: outputs, parity with the offline core, services, SIGINT."""
from __future__ import annotations

import numpy as np
import pytest
from node_harness import Driver, cloud_xyz, odometry
from pipeline_scene import ate_m, make_capture
from ros_helpers import interrupt, start_refiner

import msgs_adapters as ma
from dsmnet_ros.config import RefinerConfig
from dsmnet_ros.geometry.se3 import transform_points
from dsmnet_ros.io.ply import read_ply
from dsmnet_ros.io.trajectory import read_tum
from dsmnet_ros.pipeline.core import RefinerCore

N_FRAMES = 40


def _offline(capture, backend: str):
    """The same stream through the core directly (what dsmnet refine-bag does), without flush."""
    config = RefinerConfig()
    config.backend.name = backend
    config.keyframes.min_translation_m = 0.3
    core = RefinerCore(config)
    outputs = []
    for i in range(len(capture.stamps_ns)):
        outputs += core.add_odometry(capture.stamps_ns[i], capture.T_odom_sensor[i])
        outputs += core.add_cloud(capture.stamps_ns[i], capture.clouds_sensor[i])
    return core, outputs


def _stop(proc, log_path):
    rc, took = interrupt(proc, timeout_s=10.0)
    proc.communicate()
    log = log_path.read_text(errors="replace")
    assert rc == 0, f"refiner exit status {rc} after SIGINT; log:\n{log}"
    assert "terminate called" not in log
    return log


def test_stream_is_refined_over_dds_and_matches_the_offline_core(tmp_path):
    capture = make_capture(N_FRAMES)
    offline, offline_outputs = _offline(capture, "gicp")
    log_path = tmp_path / "refiner.log"
    proc = start_refiner("-p", "input.reliability:=reliable", "-p", "input.qos_depth:=100",
                         "-p", "input.cloud_queue_size:=100",
                         "-p", "keyframes.min_translation_m:=0.3", "-p", "backend.name:=gicp",
                         "-p", "map.publish_period_s:=0.3", "-p", "output.diagnostics_period_s:=0.2",
                         "-p", f"output.output_dir:={tmp_path / 'out'}", log_path=log_path)
    driver = Driver()
    try:
        assert driver.wait_connected(), "refiner never connected"
        for i in range(N_FRAMES):
            driver.pub_odom.publish(odometry(capture.T_odom_sensor[i], capture.stamps_ns[i]))
            driver.pub_points.publish(cloud_xyz(capture.clouds_sensor[i], capture.stamps_ns[i]))
            driver.pace(0.03)
        got = driver.received
        assert driver.wait(lambda: len(got["cloud"]) >= len(offline_outputs)
                           and len(got["odometry"]) >= N_FRAMES, 30.0), \
            f"{len(got['cloud'])} clouds, {len(got['odometry'])} odometry"
        assert driver.wait(lambda: len(got["path"]) >= len(offline_outputs), 10.0)
        assert driver.wait(lambda: driver.diagnostics().get("windows") == str(len(offline_outputs))
                           and driver.diagnostics().get("frames_processed") == str(N_FRAMES), 10.0)

        # ~/cloud: one per window, in the map frame, stamped with the window's newest keyframe
        assert [ma.stamp_ns_from_header(m.header) for m in got["cloud"]] == [o.stamp_ns for o in offline_outputs]
        assert {m.header.frame_id for m in got["cloud"]} == {"map"}
        np.testing.assert_allclose(ma.read_xyz(got["cloud"][-1]), offline_outputs[-1].points_map, atol=1e-6)

        # ~/odometry: every input message, same stamps, map frame, the input's child frame
        assert [ma.stamp_ns_from_header(m.header) for m in got["odometry"]] == capture.stamps_ns.tolist()
        assert {(m.header.frame_id, m.child_frame_id) for m in got["odometry"]} == {("map", "lidar")}
        # each carries a correction T_map_odom the pipeline had at that moment (identity first)
        corrections = [np.eye(4)] + [o.T_map_odom for o in offline_outputs]
        for msg, T_odom_sensor in zip(got["odometry"], capture.T_odom_sensor):
            T_map_sensor = ma.T_from_odometry(msg)
            errors = [np.abs(T_map_sensor - C @ T_odom_sensor).max() for C in corrections]
            assert min(errors) < 1e-6, errors

        # ~/path: the refined keyframes; parity with the offline core within 1e-6 m
        path = got["path"][-1]
        assert path.header.frame_id == "map"
        path_poses = ma.poses_from_path(path)
        stamps = np.array([s for s, _ in path_poses])
        T_path = np.array([T for _, T in path_poses])
        offline_stamps, offline_T = offline.trajectory()
        windowed = offline_stamps <= offline_outputs[-1].stamp_ns  # the path is sent per window
        assert np.array_equal(stamps, offline_stamps[windowed])
        assert np.max(np.abs(T_path[:, :3, 3] - offline_T[windowed, :3, 3])) < 1e-6
        idx = np.searchsorted(capture.stamps_ns, stamps)
        ate_refined = ate_m(T_path, capture.T_world_sensor_gt[idx])
        ate_odom = ate_m(capture.T_odom_sensor[idx], capture.T_world_sensor_gt[idx])
        assert ate_refined < 0.3 * ate_odom, (ate_refined, ate_odom)

        # ~/map: transient local, so a late subscriber gets the latest map
        maps = driver.subscribe_map()
        assert driver.wait(lambda: len(maps) > 0, 10.0), "no ~/map for a late transient-local subscriber"
        assert maps[-1].header.frame_id == "map"
        n_map = len(offline.map_points())
        assert driver.wait(lambda: maps[-1].width * maps[-1].height == n_map, 5.0), "~/map is not periodic"
        # the same voxels (a read-out comes in the map's own order, not sorted by key)
        published, expected = ma.read_xyz(maps[-1]), offline.map_points()
        np.testing.assert_allclose(published[np.lexsort(published.T)], expected[np.lexsort(expected.T)], atol=1e-6)

        diag = driver.diagnostics()
        assert diag["frames_in"] == str(N_FRAMES) and diag["dropped"] == "0"
        assert diag["backend"] == "gicp" and diag["device"] == "cpu"
        assert float(diag["window_latency_p50_s"]) > 0.0

        # ~/save_map: PLY and TUM that read back
        response = driver.call(driver.save_client)
        assert response.success, response.message
        ply = read_ply(tmp_path / "out" / "map.ply")
        assert len(ply["points"]) == len(offline.map_points()) and "count" in ply
        tum_stamps, tum_poses = read_tum(tmp_path / "out" / "trajectory.tum")
        assert np.array_equal(tum_stamps, offline_stamps)
        assert np.max(np.abs(tum_poses[:, :3, 3] - offline_T[:, :3, 3])) < 1e-6

        # ~/reset: the state goes, the counters stay
        assert driver.call(driver.reset_client).success
        assert driver.wait(lambda: driver.diagnostics().get("resets") == "1"
                           and driver.diagnostics().get("map_voxels") == "0", 10.0)
    finally:
        driver.close()
        _stop(proc, log_path)


def test_sigint_with_save_on_shutdown_writes_the_files_and_exits_0(tmp_path):
    capture = make_capture(12, seed=3)
    out_dir = tmp_path / "saved"
    log_path = tmp_path / "refiner.log"
    proc = start_refiner("-p", "input.reliability:=reliable", "-p", "input.qos_depth:=100",
                         "-p", "input.cloud_queue_size:=100", "-p", "backend.name:=passthrough",
                         "-p", "keyframes.min_translation_m:=0.3", "-p", "output.save_on_shutdown:=true",
                         "-p", f"output.output_dir:={out_dir}", "-p", "output.diagnostics_period_s:=0.2",
                         log_path=log_path)
    driver = Driver()
    try:
        assert driver.wait_connected()
        for i in range(len(capture.stamps_ns)):
            # clouds already in the odom frame (as FAST-LIO publishes them): cloud_frame 'auto'
            points_odom = transform_points(capture.T_odom_sensor[i], capture.clouds_sensor[i].astype(np.float64))
            driver.pub_odom.publish(odometry(capture.T_odom_sensor[i], capture.stamps_ns[i]))
            driver.pub_points.publish(cloud_xyz(points_odom, capture.stamps_ns[i], frame_id="odom"))
            driver.pace(0.02)
        assert driver.wait(lambda: driver.diagnostics().get("frames_processed") == "12", 20.0)
    finally:
        driver.close()
        log = _stop(proc, log_path)
    assert "save_on_shutdown: wrote" in log
    offline_config = RefinerConfig()
    offline_config.backend.name = "passthrough"
    offline_config.keyframes.min_translation_m = 0.3
    offline = RefinerCore(offline_config)
    for i in range(len(capture.stamps_ns)):
        offline.add_odometry(capture.stamps_ns[i], capture.T_odom_sensor[i])
        offline.add_cloud(capture.stamps_ns[i], capture.clouds_sensor[i])
    offline.flush()  # shutdown flushes: the trailing keyframes are in the files too
    stamps, poses = read_tum(out_dir / "trajectory.tum")
    expected_stamps, expected_poses = offline.trajectory()
    assert np.array_equal(stamps, expected_stamps)
    np.testing.assert_allclose(poses, expected_poses, atol=1e-6)
    ply = read_ply(out_dir / "map.ply")
    n_offline = len(offline.map_points())  # from sensor-frame clouds: float32 round trips differ
    assert n_offline > 0 and abs(len(ply["points"]) - n_offline) <= 0.01 * n_offline
    assert not list(out_dir.glob(".*partial")), "no temporary files left behind"


@pytest.mark.parametrize("bad", ["window.size:=0", "backend.name:=nonexistent", "input.reliability:=sometimes"])
def test_invalid_startup_parameters_exit_2_with_the_field_named(tmp_path, bad):
    log_path = tmp_path / "refiner.log"
    proc = start_refiner("-p", bad, log_path=log_path)
    rc = proc.wait(timeout=30)
    proc.communicate()
    log = log_path.read_text(errors="replace")
    assert rc == 2, log
    assert bad.split(":=")[0] in log and "Traceback" not in log
