"""The installed refiner over real DDS (issue 12): shutdown drains the queue before saving, a
failed save exits non-zero, stamps that loop / are zero / go back / skip, /diagnostics levels,
an unusable backend rejected live, and no half-written file when killed during ~/save_map."""
from __future__ import annotations

import signal
import time

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticStatus
from node_harness import Driver, cloud_xyz, odometry
from pipeline_scene import make_capture
from rcl_interfaces.srv import SetParameters
from rclpy.parameter import Parameter
from ros_helpers import interrupt, start_refiner

import msgs_adapters as ma
from dsmnet_ros.config import RefinerConfig, apply_flat
from dsmnet_ros.io.trajectory import read_tum
from dsmnet_ros.pipeline.core import RefinerCore

NS = 1_000_000_000
PERIOD_NS = 100_000_000


def _level(driver: Driver) -> tuple[int, str]:
    for msg in reversed(driver.received["diagnostics"]):
        for status in msg.status:
            if status.name.startswith("refiner"):
                return status.level[0] if isinstance(status.level, bytes) else int(status.level), status.message
    return -1, ""


def _byte(level: bytes) -> int:
    return level[0] if isinstance(level, bytes) else int(level)


def _publish_burst(driver: Driver, capture, frames: range) -> None:
    for i in frames:
        driver.pub_odom.publish(odometry(capture.T_odom_sensor[i], capture.stamps_ns[i]))
        driver.pub_points.publish(cloud_xyz(capture.clouds_sensor[i], capture.stamps_ns[i]))
    driver.pace(0.05)


def test_sigint_drains_the_queue_before_saving_and_a_failed_save_exits_non_zero(tmp_path):
    n = 60
    capture = make_capture(n, points_per_frame=4000)
    flat = {"backend.name": "gicp", "keyframes.min_translation_m": 0.05, "window.size": 3, "window.stride": 1}
    config = apply_flat(RefinerConfig(), flat).validate()
    offline = RefinerCore(config)
    for i in range(n):
        offline.add_odometry(capture.stamps_ns[i], capture.T_odom_sensor[i])
        offline.add_cloud(capture.stamps_ns[i], capture.clouds_sensor[i])
    offline.flush()
    expected_poses = len(offline.trajectory()[0])
    out_dir = tmp_path / "out"
    log_path = tmp_path / "refiner.log"
    params = [x for k, v in flat.items() for x in ("-p", f"{k}:={v}")]
    proc = start_refiner(*params, "-p", "input.qos_depth:=100", "-p", "input.cloud_queue_size:=100",
                         "-p", "output.save_on_shutdown:=true", "-p", f"output.output_dir:={out_dir}",
                         "-p", "output.diagnostics_period_s:=0.05", log_path=log_path)
    driver = Driver()
    try:
        assert driver.wait_connected()
        _publish_burst(driver, capture, range(n))
        # interrupt as soon as the node has every cloud and every odometry message in its queue
        # (under load the odometry can trail the clouds on the wire), long before it is done
        assert driver.wait(lambda: driver.diagnostics().get("frames_in") == str(n)
                           and driver.diagnostics().get("odom_received") == str(n), 20.0), driver.diagnostics()
        queued_at_signal = int(driver.diagnostics().get("queue_depth_clouds", 0))
    finally:
        driver.close()
        rc, _ = interrupt(proc, timeout_s=30.0)
        proc.communicate()
    log = log_path.read_text(errors="replace")
    assert rc == 0, log
    assert "shutdown: processed" in log and "dropped" not in log.split("shutdown: processed")[1].splitlines()[0], log
    stamps, _ = read_tum(out_dir / "trajectory.tum")
    assert len(stamps) == expected_poses, (len(stamps), expected_poses, queued_at_signal, log)

    # the drain is bounded: with 0 s nothing queued is processed, and the log says what was dropped
    bounded_log = tmp_path / "bounded.log"
    proc = start_refiner(*params, "-p", "input.qos_depth:=100", "-p", "input.cloud_queue_size:=100",
                         "-p", "output.save_on_shutdown:=true", "-p", f"output.output_dir:={tmp_path / 'b'}",
                         "-p", "output.shutdown_drain_s:=0.0", "-p", "output.diagnostics_period_s:=0.05",
                         log_path=bounded_log)
    driver = Driver()
    try:
        assert driver.wait_connected()
        _publish_burst(driver, capture, range(n))
        assert driver.wait(lambda: driver.diagnostics().get("frames_in") == str(n)
                           and int(driver.diagnostics().get("queue_depth_clouds", 0)) > 0, 20.0), driver.diagnostics()
    finally:
        driver.close()
        rc, _ = interrupt(proc, timeout_s=30.0)
        proc.communicate()
    log = bounded_log.read_text(errors="replace")
    assert rc == 0, log
    assert "still queued" in log, log

    # save_on_shutdown into a place that cannot hold a folder: the failure is the exit status
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    failed_log = tmp_path / "failed.log"
    proc = start_refiner("-p", "output.save_on_shutdown:=true", "-p", f"output.output_dir:={blocker / 'out'}",
                         log_path=failed_log)
    driver = Driver()
    try:
        assert driver.wait_connected()
    finally:
        driver.close()
        rc, _ = interrupt(proc, timeout_s=30.0)
        proc.communicate()
    log = failed_log.read_text(errors="replace")
    assert rc == 1 and "save_on_shutdown failed" in log, (rc, log)


def test_stamps_loops_gaps_and_diagnostics_levels(tmp_path):
    capture = make_capture(40, points_per_frame=1500)
    s, T, clouds = capture.stamps_ns, capture.T_odom_sensor, capture.clouds_sensor
    log_path = tmp_path / "refiner.log"
    proc = start_refiner("-p", "backend.name:=passthrough", "-p", "keyframes.min_translation_m:=0.05",
                         "-p", "window.size:=2", "-p", "window.stride:=1",
                         "-p", "output.diagnostics_period_s:=0.05", "-p", "output.diagnostics_window:=20",
                         "-p", "output.log_throttle_s:=0.0", "-p", "input.cloud_queue_size:=100",
                         log_path=log_path)
    driver = Driver()
    set_client = driver.node.create_client(SetParameters, "/refiner/set_parameters")
    try:
        assert driver.wait_connected()

        def frame(i: int, stamp_ns: int | None = None) -> None:
            stamp = int(s[i]) if stamp_ns is None else stamp_ns
            driver.pub_odom.publish(odometry(T[i], stamp))
            driver.pub_points.publish(cloud_xyz(clouds[i], stamp))
            driver.pace(0.01)

        def diag_int(key: str) -> int:
            return int(driver.diagnostics().get(key, -1))

        # 1. a clean stream: OK
        for i in range(20):
            frame(i)
        assert driver.wait(lambda: diag_int("frames_processed") == 20 and _level(driver)[0] == 0, 10.0), \
            (driver.diagnostics(), _level(driver))

        # 2. a transport gap: frames 20..22 never arrive (clouds and odometry)
        for i in range(23, 30):
            frame(i)
        assert driver.wait(lambda: diag_int("drops.transport_gap") == 6, 10.0), driver.diagnostics()

        # 3. stamp 0 and an odometry 50 ms behind the newest: dropped, never republished
        driver.pub_odom.publish(odometry(T[29], 0))
        driver.pub_points.publish(cloud_xyz(clouds[29], 0))
        late_ns = int(s[29]) - PERIOD_NS // 2
        driver.pub_odom.publish(odometry(T[29], late_ns))
        assert driver.wait(lambda: diag_int("drops.bad_stamp") == 2 and diag_int("drops.out_of_order") == 1, 10.0), \
            driver.diagnostics()
        republished = [ma.stamp_ns_from_header(m.header) for m in driver.received["odometry"]]
        assert 0 not in republished and late_ns not in republished
        assert all(b > a for a, b in zip(republished, republished[1:])), "~/odometry went back in time"

        # 4. a loop shorter than sync.time_jump_back_s (0.8 s of stream, replayed): reset, go on
        windows_before = diag_int("windows")
        clouds_before, odom_before = diag_int("frames_processed"), diag_int("odom_in")
        for i in range(8):
            frame(i)
        # the node has the first pass before the second starts: pass 1's late odometry must not
        # cross pass 2's first clouds on the wire (clouds and odometry are two topics; under
        # load the cloud stream then loops first, the odometry second, and the state resets
        # twice: the path began at the fifth frame, as CI saw once)
        assert driver.wait(lambda: diag_int("frames_processed") >= clouds_before + 8
                           and diag_int("odom_in") >= odom_before + 8 and diag_int("resets") >= 1, 20.0), \
            driver.diagnostics()
        for i in range(8):
            frame(i)
        assert driver.wait(lambda: diag_int("resets") >= 2 and diag_int("windows") >= windows_before + 8, 30.0), \
            (diag_int("resets"), diag_int("windows"), windows_before, driver.diagnostics())
        assert ma.stamp_ns_from_header(driver.received["path"][-1].poses[0].header) == s[0]

        # 5. most input malformed: WARN, naming the reason
        for i in range(30):
            bad = cloud_xyz(clouds[0], int(s[8]) + i + 1)
            bad.data = bad.data[:-5]
            driver.pub_points.publish(bad)
        assert driver.wait(lambda: _level(driver)[0] == _byte(DiagnosticStatus.WARN)
                           and "malformed" in _level(driver)[1], 10.0), _level(driver)

        # 6. a backend change that cannot run is rejected; the node keeps its backend
        for name, value in (("backend.dsmnet.weights", str(tmp_path / "missing.pt")),):
            request = SetParameters.Request()
            request.parameters = [Parameter("backend.name", value="dsmnet").to_parameter_msg(),
                                  Parameter(name, value=value).to_parameter_msg()]
            future = set_client.call_async(request)
            assert driver.wait(future.done, 30.0)
            results = future.result().results
            assert not all(r.successful for r in results), results
            assert any("cannot run" in r.reason and "missing.pt" in r.reason for r in results), results
        assert driver.diagnostics().get("backend") == "passthrough"
    finally:
        driver.close()
        rc, _ = interrupt(proc, timeout_s=20.0)
        proc.communicate()
    log = log_path.read_text(errors="replace")
    assert rc == 0, log
    assert "lost in transport" in log and "a loop" in log, log


def test_stalled_worker_is_an_error_in_diagnostics(tmp_path):
    """A window that takes seconds (a huge cloud, GICP at 1 cm) while odometry keeps coming."""
    rng = np.random.default_rng(0)
    log_path = tmp_path / "refiner.log"
    proc = start_refiner("-p", "backend.name:=gicp", "-p", "backend.gicp.downsampling_m:=0.01",
                         "-p", "window.size:=1", "-p", "window.stride:=1", "-p", "keyframes.voxel_size_m:=0.0",
                         "-p", "keyframes.max_points:=2000000", "-p", "output.diagnostics_period_s:=0.05",
                         "-p", "output.stall_timeout_s:=0.5", log_path=log_path)
    driver = Driver()
    try:
        assert driver.wait_connected()
        t0 = NS
        driver.pub_odom.publish(odometry(np.eye(4), t0))
        driver.pub_odom.publish(odometry(np.eye(4), t0 + PERIOD_NS))
        huge = rng.uniform(-20, 20, size=(400_000, 3)).astype(np.float32)
        driver.pub_points.publish(cloud_xyz(huge, t0 + PERIOD_NS // 2))
        seen = []

        def keep_feeding() -> bool:
            k = len(seen) + 2
            driver.pub_odom.publish(odometry(np.eye(4), t0 + k * PERIOD_NS))
            seen.append(_level(driver))
            driver.pace(0.05)
            return _level(driver)[0] == _byte(DiagnosticStatus.ERROR)

        assert driver.wait(keep_feeding, 30.0), seen[-5:]
        assert "stalled" in _level(driver)[1], _level(driver)
    finally:
        driver.close()
        interrupt(proc, timeout_s=60.0)
        proc.communicate()


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGHUP])
def test_signal_during_save_map_leaves_no_partial_file(tmp_path, signum):
    capture = make_capture(30, points_per_frame=4000)
    out_dir = tmp_path / "out"
    log_path = tmp_path / "refiner.log"
    proc = start_refiner("-p", "backend.name:=passthrough", "-p", "keyframes.min_translation_m:=0.05",
                         "-p", "keyframes.voxel_size_m:=0.0", "-p", "map.voxel_size_m:=0.001",
                         "-p", "input.cloud_queue_size:=100", "-p", f"output.output_dir:={out_dir}",
                         "-p", "output.diagnostics_period_s:=0.05", log_path=log_path)
    driver = Driver()
    try:
        assert driver.wait_connected()
        _publish_burst(driver, capture, range(30))
        assert driver.wait(lambda: driver.diagnostics().get("frames_processed") == "30", 20.0), driver.diagnostics()
        assert driver.save_client.wait_for_service(timeout_sec=10.0)
        driver.save_client.call_async(__import__("std_srvs.srv", fromlist=["Trigger"]).Trigger.Request())
        driver.spin(0.0)
        proc.send_signal(signum)
        rc = proc.wait(timeout=30.0)
    finally:
        driver.close()
        if proc.poll() is None:
            proc.kill()
        proc.communicate()
    log = log_path.read_text(errors="replace")
    assert rc == 0 and "shutdown: processed" in log, log
    leftovers = [p.name for p in out_dir.iterdir() if "partial" in p.name] if out_dir.exists() else []
    assert leftovers == [], (leftovers, log)


def test_backend_that_fails_every_window_is_an_error():
    """In-process node (the DDS-free part of the same code): a backend that raises on every window
    keeps the priors (drops.backend_error) and turns /diagnostics to ERROR naming the backend."""
    import rclpy

    from dsmnet_ros.nodes.refiner import RefinerNode

    class Failing:
        name = "failing"
        device = "cpu"

        def refine(self, window):
            raise RuntimeError("no solution")

        def reset(self):
            pass

    context = rclpy.Context()
    rclpy.init(context=context)
    overrides = [Parameter("backend.name", value="passthrough"), Parameter("window.size", value=2),
                 Parameter("window.stride", value=1), Parameter("keyframes.min_translation_m", value=0.05),
                 Parameter("output.diagnostics_period_s", value=0.0), Parameter("map.publish_period_s", value=0.0)]
    node = RefinerNode(context=context, namespace="failing", parameter_overrides=overrides)
    try:
        capture = make_capture(12, points_per_frame=500)
        node._on_odom(odometry(capture.T_odom_sensor[0], capture.stamps_ns[0]))
        node._on_points(cloud_xyz(capture.clouds_sensor[0], capture.stamps_ns[0]))
        deadline = time.monotonic() + 20.0
        while node.counters()["frames_processed"] < 1 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert _byte(node.health(node.counters())[0]) == _byte(DiagnosticStatus.OK)
        with node._core_lock:  # after the first cloud: profile 'auto' has built its backend by then
            node.session.backend = Failing()
        for i in range(1, 12):
            node._on_odom(odometry(capture.T_odom_sensor[i], capture.stamps_ns[i]))
            node._on_points(cloud_xyz(capture.clouds_sensor[i], capture.stamps_ns[i]))
        deadline = time.monotonic() + 20.0
        while node.counters()["frames_processed"] < 12 and time.monotonic() < deadline:
            time.sleep(0.01)
        counts = node.counters()
        assert counts["drops"]["backend_error"] >= 5, {k: v for k, v in counts.items() if not isinstance(v, float)}
        level, message = node.health(counts)
        assert _byte(level) == _byte(DiagnosticStatus.ERROR) and "'passthrough' failed" in message, message
    finally:
        node.stop_worker()
        node.destroy_node()
        rclpy.try_shutdown(context=context)


def test_best_effort_publisher_against_the_reliable_default_is_named_with_the_fix(tmp_path):
    """The default input QoS is reliable; a best-effort driver gets a warning naming the fix."""
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2

    log_path = tmp_path / "refiner.log"
    proc = start_refiner(log_path=log_path)
    driver = Driver()
    try:
        assert driver.wait_connected()
        best_effort = driver.node.create_publisher(PointCloud2, "/points",
                                                   QoSProfile(depth=5, reliability=ReliabilityPolicy.BEST_EFFORT))
        assert driver.wait(lambda: "offers a QoS incompatible" in log_path.read_text(errors="replace"), 20.0), \
            log_path.read_text(errors="replace")
        assert best_effort.get_subscription_count() == 0
    finally:
        driver.close()
        rc, _ = interrupt(proc, timeout_s=20.0)
        proc.communicate()
    log = log_path.read_text(errors="replace")
    assert "-p input.reliability:=best_effort" in log and "(reliable)" in log, log


def test_odometry_trailing_the_clouds_costs_no_cloud():
    """In-process node: every cloud arrives before any odometry (more of them than the core may
    hold waiting for odometry, sync.max_pending_clouds). The worker holds the rest back in its
    queue until the odometry catches up, so nothing is dropped and the poses equal the core fed
    in stamp order (under load, odometry trailing the clouds on the wire once cost 10 of 60)."""
    import rclpy

    from dsmnet_ros.nodes.refiner import RefinerNode

    n = 30
    flat = {"backend.name": "passthrough", "keyframes.min_translation_m": 0.05, "sync.max_pending_clouds": 10,
            "input.cloud_queue_size": 100}
    capture = make_capture(n, points_per_frame=500)
    offline = RefinerCore(apply_flat(RefinerConfig(), flat).validate())
    for i in range(n):
        offline.add_odometry(capture.stamps_ns[i], capture.T_odom_sensor[i])
        offline.add_cloud(capture.stamps_ns[i], capture.clouds_sensor[i])
    offline.flush()
    context = rclpy.Context()
    rclpy.init(context=context)
    overrides = [Parameter(k, value=v) for k, v in flat.items()]
    overrides += [Parameter("output.diagnostics_period_s", value=0.0), Parameter("map.publish_period_s", value=0.0)]
    node = RefinerNode(context=context, namespace="trailing", parameter_overrides=overrides)
    try:
        for i in range(n):
            node._on_points(cloud_xyz(capture.clouds_sensor[i], capture.stamps_ns[i]))
        deadline = time.monotonic() + 10.0  # the worker takes clouds until the core's wait is full
        while node.counters()["pending_clouds"] < 10 and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.3)
        assert node.counters()["pending_clouds"] == 10 and node.counters()["queue_depth_clouds"] == n - 10
        for i in range(n):
            node._on_odom(odometry(capture.T_odom_sensor[i], capture.stamps_ns[i]))
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline and not (
                node.counters()["odom_in"] == n and node.counters()["pending_clouds"] == 0):
            time.sleep(0.01)
        node.stop_worker()
        node.finish()
        counts = node.counters()
        assert counts["frames_processed"] == n and counts["dropped"] == 0, counts["drops"]
        stamps, poses = node._snapshot.stamps_ns, node._snapshot.T_map_sensor
        want_stamps, want_poses = offline.trajectory()
        np.testing.assert_array_equal(stamps, want_stamps)
        assert np.abs(poses - want_poses).max() < 1e-6
    finally:
        node.stop_worker()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
