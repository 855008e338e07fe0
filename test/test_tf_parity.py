"""The cloud-frame rule online and offline: one bag (velodyne clouds, base_link odometry,
base_link -> velodyne on /tf_static, one cloud in 'map') through the node fed by ``dsmnet replay``
and through ``dsmnet refine-bag`` gives the same poses, the same map and the same drops.

Both call :mod:`dsmnet_ros.pipeline.frames`; this checks that the transports feed it alike
(issue 11: one cloud-frame rule)."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
from pipeline_scene import make_capture
from ros_helpers import interrupt, ros_env, start_refiner, wait_for
from test_parity import DiagnosticsProbe
from test_tf_refine_bag import T_BASE_VELO, _write

from dsmnet_ros.geometry.se3 import invert, make_T, transform_points
from dsmnet_ros.io.ply import read_ply
from dsmnet_ros.io.trajectory import read_tum

PARAMS = """\
refiner:
  ros__parameters:
    input:
      reliability: "reliable"
      qos_depth: 200
      cloud_queue_size: 200
    keyframes:
      min_translation_m: 0.3
    backend:
      name: "gicp"
    output:
      output_dir: "{out_dir}"
      save_on_shutdown: true
      diagnostics_period_s: 0.2
      publish_tf: false
"""


def test_node_fed_by_replay_and_refine_bag_read_frames_alike(tmp_path: Path) -> None:
    capture = make_capture(20, seed=21)
    clouds_velo = [transform_points(invert(T_BASE_VELO), c.astype(np.float64)).astype(np.float32)
                   for c in capture.clouds_sensor]
    T_base_mount = make_T(translation=np.array([0.1, 0.0, 0.5]))
    statics = [("base_link", "mount", T_base_mount), ("mount", "velodyne", invert(T_base_mount) @ T_BASE_VELO)]
    bag = tmp_path / "velo.mcap"
    _write(bag, capture, cloud_frame="velodyne", clouds=clouds_velo, statics=statics, static_at_start=True,
           extra_clouds=[(capture.stamps_ns[6] + 500, "map", capture.clouds_sensor[6])])
    node_out = tmp_path / "node_out"
    params = tmp_path / "params.yaml"
    params.write_text(PARAMS.format(out_dir=node_out))

    offline = subprocess.run([sys.executable, "-m", "dsmnet_ros.tools.cli", "refine-bag", str(bag),
                              "--out", str(tmp_path / "offline.mcap"), "--config", str(params), "-q"],
                             env=ros_env(), capture_output=True, text=True, timeout=120)
    assert offline.returncode == 0, offline.stderr
    assert "dropped by policy: frame 1" in offline.stdout, offline.stdout

    probe = DiagnosticsProbe()
    node = start_refiner("--params-file", str(params), log_path=tmp_path / "refiner.log")
    try:
        assert wait_for(lambda: probe.get("backend") == "gicp", 60), "refiner /diagnostics never seen"
        replay = subprocess.run([sys.executable, "-m", "dsmnet_ros.tools.cli", "replay", str(bag),
                                 "--wait-for-subscribers", "1", "-q"],
                                env=ros_env(), capture_output=True, text=True, timeout=120)
        assert replay.returncode == 0, replay.stderr
        n_clouds = len(capture.stamps_ns) + 1
        assert wait_for(lambda: probe.get("frames_in") == str(n_clouds)
                        and probe.get("frames_processed") == str(n_clouds - 1)
                        and probe.get("queue_depth_clouds") == "0", 60), probe.values
        assert probe.get("drops.frame") == "1" and probe.get("dropped") == "1", probe.values
    finally:
        rc, _ = interrupt(node, timeout_s=30)
        probe.close()
    log = (tmp_path / "refiner.log").read_text(errors="replace")
    assert rc == 0, log[-3000:]
    assert "extrinsic mount -> velodyne from /tf_static" in log

    online_stamps, online_poses = read_tum(node_out / "trajectory.tum")
    offline_stamps, offline_poses = read_tum(tmp_path / "offline_trajectory.tum")
    assert len(offline_stamps) >= 6
    np.testing.assert_array_equal(online_stamps, offline_stamps)
    assert np.abs(online_poses - offline_poses).max() < 1e-6
    online_map, offline_map = read_ply(node_out / "map.ply"), read_ply(tmp_path / "offline_map.ply")
    order_on, order_off = np.lexsort(online_map["points"].T), np.lexsort(offline_map["points"].T)
    np.testing.assert_allclose(online_map["points"][order_on], offline_map["points"][order_off], atol=1e-6)
    np.testing.assert_array_equal(online_map["count"][order_on], offline_map["count"][order_off])
