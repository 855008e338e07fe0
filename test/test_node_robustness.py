"""Bad input never stops the refiner: malformed messages, out-of-order stamps, a bag loop; plus
parameters (descriptors, range checks, live backend switch) and use_sim_time with /clock."""
from __future__ import annotations

import numpy as np
from node_harness import Driver, cloud_xyz, odometry
from pipeline_scene import make_capture
from rcl_interfaces.srv import DescribeParameters, SetParameters
from rclpy.parameter import Parameter
from ros_helpers import interrupt, start_refiner, stop_refiner

import msgs_adapters as ma

NS = 1_000_000_000


def _set(driver: Driver, client, name: str, value) -> tuple[bool, str]:
    request = SetParameters.Request()
    request.parameters = [Parameter(name, value=value).to_parameter_msg()]
    future = client.call_async(request)
    assert driver.wait(future.done, 10.0), f"set_parameters({name}) did not answer"
    result = future.result().results[0]
    return result.successful, result.reason


# Once flaky: the diagnostics timer ran on ROS time and stalled around the /clock jumps of this
# test. The node's timers now run on a steady clock (issue 12), so no rerun marker.
def test_malformed_input_is_dropped_counted_and_outputs_continue(tmp_path):
    capture = make_capture(30, seed=5)
    log_path = tmp_path / "refiner.log"
    proc = start_refiner("-p", "input.reliability:=reliable", "-p", "input.qos_depth:=100",
                         "-p", "input.cloud_queue_size:=100", "-p", "backend.name:=passthrough",
                         "-p", "keyframes.min_translation_m:=0.3", "-p", "use_sim_time:=true",
                         "-p", "output.diagnostics_period_s:=0.1", "-p", "output.log_throttle_s:=0.0",
                         log_path=log_path)
    driver = Driver()
    set_client = driver.node.create_client(SetParameters, "/refiner/set_parameters")
    describe_client = driver.node.create_client(DescribeParameters, "/refiner/describe_parameters")
    try:
        assert driver.wait_connected()
        s, T, clouds = capture.stamps_ns, capture.T_odom_sensor, capture.clouds_sensor
        n_injected = {"malformed": 0, "empty": 0}
        for i in range(len(s)):
            driver.publish_clock(s[i])
            driver.pub_odom.publish(odometry(T[i], s[i]))
            driver.pub_points.publish(cloud_xyz(clouds[i], s[i]))
            if i % 5 == 2:  # between good frames: the whole zoo
                truncated = cloud_xyz(clouds[i], s[i] + 1)
                truncated.data = truncated.data[:-7]
                no_z = cloud_xyz(clouds[i], s[i] + 2)
                no_z.fields = no_z.fields[:2]
                bad_quaternion = odometry(T[i], s[i] + 3)
                q = bad_quaternion.pose.pose.orientation
                q.x = q.y = q.z = q.w = 0.0
                for msg in (truncated, no_z):
                    driver.pub_points.publish(msg)
                driver.pub_odom.publish(bad_quaternion)
                n_injected["malformed"] += 3
                driver.pub_points.publish(cloud_xyz(np.full((100, 3), np.nan, np.float32), s[i] + 4))
                driver.pub_points.publish(cloud_xyz(np.zeros((0, 3), np.float32), s[i] + 5))
                n_injected["empty"] += 2
            driver.pace(0.02)
        # out of order by 50 ms, then the capture again from its start (a bag loop)
        driver.pub_points.publish(cloud_xyz(clouds[-1], s[-1] - NS // 20))
        for i in range(20):
            driver.publish_clock(s[i])
            driver.pub_odom.publish(odometry(T[i], s[i]))
            driver.pub_points.publish(cloud_xyz(clouds[i], s[i]))
            driver.pace(0.02)
        # /clock stays frozen from here on: the diagnostics timer runs on a steady clock, so the
        # snapshots keep coming under use_sim_time (on ROS time they stopped: the old flaky test)
        n_core_clouds = 30 + 20 + 1 + 24 - 12  # truncated and no-z clouds never reach the core
        n_core_odom = 30 + 20

        def settled() -> bool:
            diag = driver.diagnostics()
            return (diag.get("resets") == "1" and int(diag.get("frames_in", 0)) == 30 + 20 + 1 + 24
                    and int(diag.get("frames_processed", 0)) == n_core_clouds
                    and int(diag.get("odom_in", 0)) == n_core_odom and diag.get("queue_depth_clouds") == "0")

        assert driver.wait(settled, 20.0), " ".join(f"{k}={v}" for k, v in driver.diagnostics().items())
        diag = driver.diagnostics()
        assert int(diag["drops.malformed"]) == n_injected["malformed"]
        assert int(diag["drops.empty"]) == n_injected["empty"]
        assert int(diag["drops.out_of_order"]) >= 1
        # 3 windows in the first pass and 1-2 in the second: how many keyframes the second pass
        # keeps depends on whether its first clouds beat the old pass's late odometry (those
        # are dropped after the loop), which DDS under load does not fix
        assert int(diag["windows"]) >= 4 and len(driver.received["cloud"]) >= 4, diag
        # outputs kept coming after the loop: a path restarted at the first stamp
        last_path = driver.received["path"][-1]
        assert ma.stamp_ns_from_header(last_path.poses[0].header) == s[0]
        assert len(driver.received["odometry"]) == 30 + 20  # the zero-quaternion ones are dropped
        # use_sim_time: diagnostics are stamped with /clock, not with the wall clock
        diag_stamp = ma.stamp_ns_from_header(driver.received["diagnostics"][-1].header)
        assert s[0] <= diag_stamp <= s[-1], diag_stamp

        # parameters: descriptors with ranges, range checks, read-only, cross-field checks, live switch
        assert set_client.wait_for_service(timeout_sec=10.0)
        future = describe_client.call_async(DescribeParameters.Request(names=["keyframes.min_translation_m",
                                                                              "backend.gicp.max_iterations"]))
        assert driver.wait(future.done, 10.0)
        translation, gicp_iterations = future.result().descriptors
        assert "moved" in translation.description and translation.floating_point_range[0].to_value == 1000.0
        assert "gicp" in gicp_iterations.description
        ok, reason = _set(driver, set_client, "window.size", 0)
        assert not ok and "window.size" in reason
        ok, reason = _set(driver, set_client, "window.stride", 9)
        assert not ok and "window.stride=9" in reason
        ok, reason = _set(driver, set_client, "input.reliability", "best_effort")
        assert not ok
        ok, reason = _set(driver, set_client, "backend.name", "nonexistent")
        assert not ok and "nonexistent" in reason
        ok, reason = _set(driver, set_client, "backend.name", "gicp")
        assert ok, reason
        assert driver.wait(lambda: driver.diagnostics().get("backend") == "gicp", 10.0)
    finally:
        driver.close()
        rc, _ = interrupt(proc, timeout_s=10.0)
        proc.communicate()
    log = log_path.read_text(errors="replace")
    assert rc == 0, log
    assert "malformed PointCloud2" in log and "state reset" in log


def test_a_full_queue_counts_its_drops_once_not_again_as_transport_gaps(tmp_path):
    """Clouds in a burst overflow a one-cloud queue: each dropped cloud is a queue_full drop,
    and the gap it leaves in the stamps is not a transport loss too (it was, counted twice)."""
    n, paced = 60, 15
    capture = make_capture(n, seed=3)
    log_path = tmp_path / "refiner.log"
    proc = start_refiner("-p", "input.reliability:=reliable", "-p", "input.qos_depth:=200",
                         "-p", "input.cloud_queue_size:=1", "-p", "backend.name:=gicp",
                         "-p", "keyframes.min_translation_m:=0.05", "-p", "output.diagnostics_period_s:=0.1",
                         log_path=log_path)
    driver = Driver()
    try:
        assert driver.wait_connected()
        driver.odometry_then_cloud_burst(capture, n, paced=paced)

        def settled() -> bool:
            diag = driver.diagnostics()
            return (int(diag.get("frames_in", 0)) == n and diag.get("queue_depth_clouds") == "0"
                    and int(diag.get("frames_processed", 0)) + int(diag.get("drops.queue_full", 0)) == n)

        assert driver.wait(settled, 30.0), driver.diagnostics()
        diag = driver.diagnostics()
        assert int(diag["drops.queue_full"]) >= 5, diag  # the burst did overflow the queue
        assert diag["drops.transport_gap"] == "0", diag
    finally:
        driver.close()
        rc, log = stop_refiner(proc, log_path)
    assert rc == 0, log
    # the warning says what to change: the keyframe spacing, with its current value
    assert "worker is behind: dropped the oldest queued cloud" in log, log
    assert "keyframes.min_translation_m=0.05" in log, log


def test_a_malformed_cloud_in_its_slot_is_counted_once_not_also_as_a_transport_gap(tmp_path):
    n, bad = 30, {12, 20}
    capture = make_capture(n, seed=6)
    log_path = tmp_path / "refiner.log"
    proc = start_refiner("-p", "input.reliability:=reliable", "-p", "input.qos_depth:=100",
                         "-p", "input.cloud_queue_size:=100", "-p", "backend.name:=passthrough",
                         "-p", "output.diagnostics_period_s:=0.1", log_path=log_path)
    driver = Driver()
    try:
        assert driver.wait_connected()
        s, T, clouds = capture.stamps_ns, capture.T_odom_sensor, capture.clouds_sensor
        for i in range(n):
            driver.pub_odom.publish(odometry(T[i], s[i]))
            msg = cloud_xyz(clouds[i], s[i])
            if i in bad:  # the driver sent a broken cloud in this slot
                msg.data = msg.data[:-7]
            driver.pub_points.publish(msg)
            driver.pace(0.02)
        assert driver.wait(lambda: driver.diagnostics().get("frames_processed") == str(n - len(bad))
                           and driver.diagnostics().get("queue_depth_clouds") == "0", 20.0), driver.diagnostics()
        diag = driver.diagnostics()
        assert diag["drops.malformed"] == str(len(bad)), diag
        assert diag["drops.transport_gap"] == "0", diag
    finally:
        driver.close()
        rc, log = stop_refiner(proc, log_path)
    assert rc == 0, log
