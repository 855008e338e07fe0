"""The installed refiner over real DDS with the pose graph: a loop closure moves old keyframes,
and the node republishes the whole corrected path and the re-fused map; node and core agree."""
from __future__ import annotations

import numpy as np
from node_harness import Driver, cloud_xyz, odometry
from pipeline_scene import ate_m, make_loop_capture
from ros_helpers import interrupt, start_refiner

import msgs_adapters as ma
from dsmnet_ros.config import RefinerConfig, apply_flat
from dsmnet_ros.pipeline.core import RefinerCore

N_FRAMES = 90
# a 1 mm re-fusion threshold, so that keyframes the loop moves are re-fused into the map
PARAMS = {"keyframes.min_translation_m": 0.3, "backend.name": "gicp", "profile": "vehicle",
          "graph.refuse_translation_m": 0.001}


def _offline(capture):
    core = RefinerCore(apply_flat(RefinerConfig(), PARAMS).validate())
    outputs = []
    for i in range(len(capture.stamps_ns)):
        outputs += core.add_odometry(capture.stamps_ns[i], capture.T_odom_sensor[i])
        outputs += core.add_cloud(capture.stamps_ns[i], capture.clouds_sensor[i])
    return core, outputs


def test_loop_closure_republishes_a_corrected_path_and_map(tmp_path):
    capture = make_loop_capture(N_FRAMES)
    offline, offline_outputs = _offline(capture)
    assert offline.counters.loop_closures >= 1, "the lap should close a loop offline"
    log_path = tmp_path / "refiner.log"
    args = []
    for key, value in PARAMS.items():
        args += ["-p", f"{key}:={value}"]
    proc = start_refiner(*args, "-p", "input.qos_depth:=200", "-p", "input.cloud_queue_size:=200",
                         "-p", "map.publish_period_s:=0.3", "-p", "output.diagnostics_period_s:=0.2",
                         log_path=log_path)
    driver = Driver()
    try:
        assert driver.wait_connected(), "refiner never connected"
        maps = driver.subscribe_map()
        for i in range(N_FRAMES):
            driver.pub_odom.publish(odometry(capture.T_odom_sensor[i], capture.stamps_ns[i]))
            driver.pub_points.publish(cloud_xyz(capture.clouds_sensor[i], capture.stamps_ns[i]))
            driver.pace(0.03)
        got = driver.received
        assert driver.wait(lambda: len(got["path"]) >= len(offline_outputs), 60.0), \
            f"{len(got['path'])} paths of {len(offline_outputs)}"
        assert driver.wait(lambda: driver.diagnostics().get("windows") == str(len(offline_outputs))
                           and driver.diagnostics().get("frames_processed") == str(N_FRAMES), 20.0), \
            driver.diagnostics()
        diag = driver.diagnostics()
        assert int(diag["graph.loop_closures"]) >= 1
        assert diag["graph.loop_closures"] == str(offline.counters.loop_closures)

        # every ~/path is the whole trajectory; an early keyframe moved after its own window
        first_stamp = ma.poses_from_path(got["path"][0])[0][0]
        early = [dict(ma.poses_from_path(p)) for p in got["path"]]
        T_first = early[0][first_stamp]
        stamp_5 = sorted(early[-1])[5]
        first_with_5 = next(p for p in early if stamp_5 in p)[stamp_5]
        moved = np.linalg.norm(early[-1][stamp_5][:3, 3] - first_with_5[:3, 3])
        assert moved > 1e-4, "old keyframes never move: the path is not re-optimised"
        assert np.allclose(early[-1][first_stamp], T_first, atol=1e-3), "the first keyframe is the map's anchor"

        # node == core: the same optimised trajectory and map for the same stream
        path = ma.poses_from_path(got["path"][-1])
        stamps = np.array([s for s, _ in path])
        T_path = np.array([T for _, T in path])
        offline_stamps, offline_T = offline.trajectory()
        assert np.array_equal(stamps, offline_stamps)
        assert np.max(np.abs(T_path[:, :3, 3] - offline_T[:, :3, 3])) < 1e-6
        idx = np.searchsorted(capture.stamps_ns, stamps)
        ate_refined = ate_m(T_path, capture.T_world_sensor_gt[idx])
        ate_odom = ate_m(capture.T_odom_sensor[idx], capture.T_world_sensor_gt[idx])
        assert ate_refined < 0.5 * ate_odom, (ate_refined, ate_odom)
        n_map = len(offline.map_points())
        assert driver.wait(lambda: maps and maps[-1].width * maps[-1].height == n_map, 10.0)
        # the same voxels (a read-out comes in the map's own order, not sorted by key)
        published, expected = ma.read_xyz(maps[-1]), offline.map_points()
        np.testing.assert_allclose(published[np.lexsort(published.T)], expected[np.lexsort(expected.T)], atol=1e-5)
        assert int(diag["graph.refused_keyframes"]) > 0, "a keyframe that moved was never re-fused"
        assert diag["graph.refused_keyframes"] == str(offline.counters.refused_keyframes)
    finally:
        driver.close()
        rc, _ = interrupt(proc, timeout_s=10.0)
        proc.communicate()
        assert rc == 0, log_path.read_text(errors="replace")
