"""Services and odometry re-publication do not wait for a window being refined."""
from __future__ import annotations

from node_harness import Driver, cloud_xyz, odometry
from pipeline_scene import make_capture
from ros_helpers import interrupt, start_refiner

from dsmnet_ros.io.trajectory import read_tum

K = 8


def test_save_map_and_odometry_answer_while_a_window_is_refined(tmp_path):
    # dense clouds and a fine GICP make one window of 8 keyframes take seconds on this machine
    capture = make_capture(K + 3, points_per_frame=20000, seed=7)
    out_dir = tmp_path / "out"
    log_path = tmp_path / "refiner.log"
    proc = start_refiner(
        "-p", "input.reliability:=reliable", "-p", "input.qos_depth:=100", "-p", "backend.name:=gicp",
        "-p", f"window.size:={K}", "-p", f"window.stride:={K}", "-p", "keyframes.min_translation_m:=0.0",
        "-p", "keyframes.min_rotation_deg:=0.0", "-p", "keyframes.max_interval_s:=0.05",
        "-p", "keyframes.voxel_size_m:=0.0", "-p", "backend.gicp.downsampling_m:=0.01",
        "-p", "backend.gicp.max_iterations:=200", "-p", "backend.gicp.max_correspondence_m:=2.0",
        "-p", f"output.output_dir:={out_dir}", "-p", "output.diagnostics_period_s:=0.1",
        log_path=log_path)
    driver = Driver()
    try:
        assert driver.wait_connected()
        got = driver.received
        for i in range(K):
            driver.pub_odom.publish(odometry(capture.T_odom_sensor[i], capture.stamps_ns[i]))
            driver.pub_points.publish(cloud_xyz(capture.clouds_sensor[i], capture.stamps_ns[i]))
            driver.pace(0.02)
        # the K-th keyframe starts the window; odometry keeps flowing while it runs
        assert driver.wait(lambda: len(got["odometry"]) == K, 10.0)
        driver.pace(0.3)
        response = driver.call(driver.save_client)
        assert response.success, response.message
        windows_when_answered = len(got["cloud"])
        for i in range(K, K + 3):
            driver.pub_odom.publish(odometry(capture.T_odom_sensor[i], capture.stamps_ns[i]))
        assert driver.wait(lambda: len(got["odometry"]) == K + 3, 10.0)
        odometry_before_window = len(got["cloud"]) == 0
        stamps, _ = read_tum(out_dir / "trajectory.tum")
        assert driver.wait(lambda: len(got["cloud"]) == 1, 60.0), "the window never finished"
    finally:
        driver.close()
        rc, _ = interrupt(proc, timeout_s=15.0)
        proc.communicate()
    assert rc == 0, log_path.read_text(errors="replace")
    # the save answered from the state before the window's keyframe was handled (K - 1 keyframes);
    # a save that waited for the window would have written K
    assert windows_when_answered == 0
    assert len(stamps) == K - 1
    assert odometry_before_window, "~/odometry waited for the window"
