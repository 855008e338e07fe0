"""Map upkeep while the node's worker is behind (graph.refuse_max_keyframes_behind): windows
defer re-fusing moved keyframes, the poses do not change, and the map catches up when idle."""
from __future__ import annotations

import numpy as np
from node_harness import Driver
from pipeline_scene import make_capture
from ros_helpers import start_refiner, stop_refiner
from scipy.spatial import cKDTree

from dsmnet_ros.config import RefinerConfig, apply_flat
from dsmnet_ros.pipeline.core import RefinerCore

FLAT = {"backend.name": "gicp", "keyframes.min_translation_m": 0.1, "graph.refuse_translation_m": 0.002,
        "graph.refuse_max_keyframes": 4}


def _core() -> RefinerCore:
    return RefinerCore(apply_flat(RefinerConfig(), FLAT).validate())


def test_behind_defers_refusion_only_and_idle_catch_up_settles_the_map():
    capture = make_capture(50, seed=4)
    normal, behind = _core(), _core()
    behind.behind = True
    for core in (normal, behind):
        for i in range(len(capture.stamps_ns)):
            core.add_odometry(capture.stamps_ns[i], capture.T_odom_sensor[i])
            core.add_cloud(capture.stamps_ns[i], capture.clouds_sensor[i])
    # the poses, the loops and the windows are the same: only the map's upkeep waited
    s_a, T_a = normal.trajectory()
    s_b, T_b = behind.trajectory()
    assert np.array_equal(s_a, s_b) and np.array_equal(T_a, T_b)
    assert behind.counters.refuse_deferred_windows > 0, "nothing was deferred: the test is vacuous"
    assert behind.counters.refused_keyframes < normal.counters.refused_keyframes
    assert normal.counters.refuse_deferred_windows == 0 and normal.catch_up_map() == 0
    # idle: catch up in steps of graph.refuse_max_keyframes until nothing is left
    behind.behind = False
    steps = []
    while (done := behind.catch_up_map()) > 0:
        assert done <= FLAT["graph.refuse_max_keyframes"]
        steps.append(done)
        assert len(steps) < 100
    assert steps and behind.counters.refused_when_idle == sum(steps)
    assert behind.map.pending_refuse == 0
    # settled, both maps are the keyframe clouds under the same optimised poses, each keyframe
    # fused at a pose within graph.refuse_translation_m of its final one: the two got there
    # through different intermediate poses, so points near voxel boundaries fell into other
    # voxels and some voxel means moved, by less than a voxel
    normal.settle_map()  # the caught-up map needs no settling: it is settled already
    a, b = normal.map_points(), behind.map_points()
    assert abs(len(a) - len(b)) <= 0.01 * len(a), (len(a), len(b))
    tol = 0.5 * normal.config.map.voxel_size_m
    assert np.percentile(cKDTree(a).query(b)[0], 99) < tol
    assert np.percentile(cKDTree(b).query(a)[0], 99) < tol


def test_the_node_defers_map_upkeep_under_a_burst_and_catches_up_when_idle(tmp_path):
    n = 60
    capture = make_capture(n, seed=4)
    log_path = tmp_path / "refiner.log"
    params = [x for k, v in FLAT.items() for x in ("-p", f"{k}:={v}")]
    proc = start_refiner(*params, "-p", "input.reliability:=reliable", "-p", "input.qos_depth:=200",
                         "-p", "input.cloud_queue_size:=60", "-p", "output.diagnostics_period_s:=0.1",
                         log_path=log_path)
    driver = Driver()
    try:
        assert driver.wait_connected()
        driver.odometry_then_cloud_burst(capture, n)  # the worker is behind by 30 clouds and more

        def caught_up() -> bool:
            diag = driver.diagnostics()
            return (int(diag.get("frames_processed", 0)) == n and diag.get("queue_depth_clouds") == "0"
                    and int(diag.get("graph.refused_when_idle", 0)) > 0)

        assert driver.wait(caught_up, 40.0), driver.diagnostics()
        diag = driver.diagnostics()
        assert int(diag["graph.refuse_deferred_windows"]) > 0, diag
        assert diag["drops.queue_full"] == "0", diag
    finally:
        driver.close()
        rc, log = stop_refiner(proc, log_path)
    assert rc == 0, log
