"""~/surface over real DDS (issue 17): the backends' fused window surfaces as a second output,
beside the raw map; sent with ~/map only when it changed; written by ~/save_map as surface.ply."""
from __future__ import annotations

import numpy as np
from node_harness import LATCHED, Driver, cloud_xyz, odometry
from pipeline_scene import make_capture
from ros_helpers import interrupt, start_refiner
from sensor_msgs.msg import PointCloud2

import msgs_adapters as ma
from dsmnet_ros.config import RefinerConfig
from dsmnet_ros.io.ply import read_ply
from dsmnet_ros.pipeline.core import RefinerCore

N_FRAMES = 30


def _offline_mls(capture) -> RefinerCore:
    """The same stream through the core directly (no flush: the node has not flushed either)."""
    config = RefinerConfig()
    config.backend.name = "mls"
    config.keyframes.min_translation_m = 0.3
    core = RefinerCore(config)
    for i in range(len(capture.stamps_ns)):
        core.add_odometry(capture.stamps_ns[i], capture.T_odom_sensor[i])
        core.add_cloud(capture.stamps_ns[i], capture.clouds_sensor[i])
    return core


def test_surface_topic_carries_the_backend_surface_and_save_map_writes_it(tmp_path):
    capture = make_capture(N_FRAMES, seed=5)
    offline = _offline_mls(capture)
    windows = offline.counters.windows
    assert windows >= 3, "the stream must run several windows"
    log_path = tmp_path / "refiner.log"
    proc = start_refiner("-p", "input.reliability:=reliable", "-p", "input.qos_depth:=100",
                         "-p", "input.cloud_queue_size:=100", "-p", "keyframes.min_translation_m:=0.3",
                         "-p", "backend.name:=mls", "-p", "map.publish_period_s:=0.2",
                         "-p", "output.diagnostics_period_s:=0.2",
                         "-p", f"output.output_dir:={tmp_path / 'out'}", log_path=log_path)
    driver = Driver()
    surfaces: list[PointCloud2] = []
    maps: list[PointCloud2] = []
    try:
        driver.node.create_subscription(PointCloud2, "/refiner/surface", surfaces.append, LATCHED)
        driver.node.create_subscription(PointCloud2, "/refiner/map", maps.append, LATCHED)
        assert driver.wait_connected(), "refiner never connected"
        assert driver.wait(lambda: driver.node.count_publishers("/refiner/surface") > 0, 10.0)
        for i in range(N_FRAMES):
            driver.pub_odom.publish(odometry(capture.T_odom_sensor[i], capture.stamps_ns[i]))
            driver.pub_points.publish(cloud_xyz(capture.clouds_sensor[i], capture.stamps_ns[i]))
            driver.pace(0.03)
        assert driver.wait(lambda: driver.diagnostics().get("windows") == str(windows)
                           and driver.diagnostics().get("frames_processed") == str(N_FRAMES), 30.0), \
            driver.diagnostics()
        expected = offline.surface_points()
        assert len(expected) > 100
        assert driver.wait(lambda: surfaces and surfaces[-1].width * surfaces[-1].height == len(expected), 10.0), \
            [m.width for m in surfaces]

        # the surface: map frame, the core's fused backend outputs (parity to 1e-6 m), not the map
        last = surfaces[-1]
        assert last.header.frame_id == "map"
        got = ma.read_xyz(last)

        def by_xyz(points: np.ndarray) -> np.ndarray:  # a read-out comes in the map's own order
            return points[np.lexsort(points.T)]

        np.testing.assert_allclose(by_xyz(got), by_xyz(expected), atol=1e-6)
        raw_map = offline.map_points()
        assert driver.wait(lambda: maps and maps[-1].width == len(raw_map), 5.0)
        assert not (len(got) == len(raw_map) and np.allclose(np.sort(got, axis=0), np.sort(raw_map, axis=0),
                                                             atol=1e-4)), "~/surface is a copy of ~/map"

        # only when it changed: the map keeps coming on its period, the unchanged surface does not
        n_surface, n_map = len(surfaces), len(maps)
        driver.pace(1.5)
        assert len(maps) >= n_map + 3, "~/map is not periodic"
        assert len(surfaces) == n_surface, "~/surface was re-sent although it did not change"
        assert len(surfaces) <= windows + 1  # at most once per window (+ the empty one at start)

        # ~/save_map writes surface.ply beside map.ply
        response = driver.call(driver.save_client)
        assert response.success, response.message
        assert "surface.ply" in response.message
        saved = read_ply(tmp_path / "out" / "surface.ply")
        np.testing.assert_allclose(by_xyz(saved["points"]), by_xyz(expected), atol=1e-6)
        assert saved["count"].min() >= 1
        assert len(read_ply(tmp_path / "out" / "map.ply")["points"]) == len(raw_map)
    finally:
        driver.close()
        rc, _ = interrupt(proc, timeout_s=10.0)
        proc.communicate()
        log = log_path.read_text(errors="replace")
    assert rc == 0, f"refiner exit status {rc} after SIGINT; log:\n{log}"
