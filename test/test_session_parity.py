"""Node and refine-bag share one ingestion object (RefinerSession), so they agree on the hard
cases too. One bag holds them all: FAST-LIO-style odometry in 'camera_init' (not the configured
'odom'), registered clouds in 'camera_init' beside body-frame clouds with per-point times, two
clouds whose time field cannot be used, one cloud in 'map' (no link: dropped), and two clouds
before the first odometry (held until it names the frames). The node fed by ``dsmnet replay``
over loopback DDS and ``refine-bag`` must give the same poses (1e-6 m), map, drops, deskew count
and bad-time count."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
from pipeline_scene import make_capture
from ros_helpers import interrupt, ros_env, start_refiner, wait_for
from test_parity import DiagnosticsProbe
from test_session import BAD_TIME_DTYPE

import msgs_adapters as ma
from dsmnet_ros.config import apply_flat, load_config
from dsmnet_ros.geometry.se3 import transform_points
from dsmnet_ros.io.bags import BagWriter, default_typestore
from dsmnet_ros.io.ply import read_ply
from dsmnet_ros.io.trajectory import read_tum
from dsmnet_ros.tools.refine_bag import refine_bag

TS = default_typestore()
N_FRAMES = 24
CAMERA_INIT = {4, 5, 10, 15, 16, 20}  # registered clouds (odometry frame)
BAD_TIMES = {7, 13}                   # body-frame clouds with a count=2 time field
EARLY = 2                              # clouds recorded before the first odometry

PARAMS = """\
refiner:
  ros__parameters:
    input:
      reliability: "reliable"
      qos_depth: 200
      cloud_queue_size: 200
      deskew: true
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


def _cloud(points: np.ndarray, stamp_ns: int, frame_id: str, *, times: bool, bad: bool):
    cls = TS.types["sensor_msgs/msg/PointCloud2"]
    if not times:
        return ma.create_cloud_xyz32(ma.header_from(frame_id, int(stamp_ns), cls), points, msg_cls=cls)
    data = np.zeros(len(points), dtype=BAD_TIME_DTYPE if bad else ma.XYZIRT_DTYPE)
    data["x"], data["y"], data["z"] = points.T
    if not bad:
        data["time"] = np.linspace(0.0, 0.09, len(points))
    return ma.create_cloud_structured(data, frame_id=frame_id, stamp_ns=int(stamp_ns), msg_cls=cls)


def write_fast_lio_bag(path: Path) -> int:
    """The bag of the module docstring; returns the number of clouds in it."""
    capture = make_capture(N_FRAMES, seed=8)
    odom_cls = TS.types["nav_msgs/msg/Odometry"]
    stamps = capture.stamps_ns
    events = []
    for i, s in enumerate(stamps):
        events.append((int(s), "odom", i))
        record_ns = int(stamps[0]) - 100_000_000 + i if i < EARLY else int(s) + 1_000_000
        events.append((record_ns, "cloud", i))
    events.append((int(stamps[9]) + 2_000_000, "map", 9))
    with BagWriter(path, storage="mcap") as bag:
        bag.add_topic("/points", "sensor_msgs/msg/PointCloud2")
        bag.add_topic("/odom", "nav_msgs/msg/Odometry")
        for record_ns, kind, i in sorted(events, key=lambda e: e[0]):
            if kind == "odom":
                bag.write("/odom", record_ns, ma.odometry_from_T(
                    capture.T_odom_sensor[i], stamp_ns=int(stamps[i]), frame_id="camera_init",
                    child_frame_id="body", msg_cls=odom_cls))
            elif kind == "map":
                bag.write("/points", record_ns, _cloud(capture.clouds_sensor[i], int(stamps[i]) + 500, "map",
                                                       times=False, bad=False))
            elif i in CAMERA_INIT:
                points = transform_points(capture.T_odom_sensor[i], capture.clouds_sensor[i].astype(np.float64))
                bag.write("/points", record_ns, _cloud(points.astype(np.float32), stamps[i], "camera_init",
                                                       times=False, bad=False))
            else:
                bag.write("/points", record_ns, _cloud(capture.clouds_sensor[i], stamps[i], "body", times=True,
                                                       bad=i in BAD_TIMES))
    return N_FRAMES + 1


def test_node_and_refine_bag_agree_on_frames_time_fields_and_drops(tmp_path: Path) -> None:
    bag = tmp_path / "fast_lio.mcap"
    n_clouds = write_fast_lio_bag(bag)
    node_out = tmp_path / "node_out"
    params = tmp_path / "params.yaml"
    params.write_text(PARAMS.format(out_dir=node_out))

    summary = refine_bag(bag, tmp_path / "offline.mcap", config=load_config(params))
    assert summary.drops == {"frame": 1}, summary.drops
    assert summary.bad_point_times == len(BAD_TIMES)
    assert summary.deskewed > 0
    assert any("camera_init" in note for note in summary.notes), summary.notes
    # the registered clouds were read in the odometry frame: fed as sensor-frame clouds, the
    # same bag maps elsewhere (the rule is what the parity below compares)
    forced = apply_flat(load_config(params), {"frames.cloud_frame": "sensor"}).validate()
    wrong = refine_bag(bag, tmp_path / "forced.mcap", config=forced)
    assert wrong.map_points != summary.map_points

    probe = DiagnosticsProbe()
    node = start_refiner("--params-file", str(params), log_path=tmp_path / "refiner.log")
    try:
        assert wait_for(lambda: probe.get("backend") == "gicp", 60), "refiner /diagnostics never seen"
        replay = subprocess.run([sys.executable, "-m", "dsmnet_ros.tools.cli", "replay", str(bag),
                                 "--wait-for-subscribers", "1", "-q"],
                                env=ros_env(), capture_output=True, text=True, timeout=120)
        assert replay.returncode == 0, replay.stderr
        assert wait_for(lambda: probe.get("frames_in") == str(n_clouds)
                        and probe.get("frames_processed") == str(n_clouds - 1)
                        and probe.get("queue_depth_clouds") == "0", 60), probe.values
        assert probe.get("drops.frame") == "1" and probe.get("dropped") == "1", probe.values
        assert probe.get("bad_point_times") == str(len(BAD_TIMES)), probe.values
        assert probe.get("deskewed") == str(summary.deskewed), probe.values
    finally:
        rc, _ = interrupt(node, timeout_s=30)
        probe.close()
    log = (tmp_path / "refiner.log").read_text(errors="replace")
    assert rc == 0, log[-3000:]
    assert "unusable per-point times" in log and "camera_init" in log, log[-3000:]

    online_stamps, online_poses = read_tum(node_out / "trajectory.tum")
    offline_stamps, offline_poses = read_tum(tmp_path / "offline_trajectory.tum")
    assert len(offline_stamps) >= 6
    np.testing.assert_array_equal(online_stamps, offline_stamps)
    assert np.abs(online_poses[:, :3, 3] - offline_poses[:, :3, 3]).max() < 1e-6
    assert np.abs(online_poses[:, :3, :3] - offline_poses[:, :3, :3]).max() < 1e-6
    online_map, offline_map = read_ply(node_out / "map.ply"), read_ply(tmp_path / "offline_map.ply")
    assert len(offline_map["points"]) == summary.map_points > 500
    order_on, order_off = np.lexsort(online_map["points"].T), np.lexsort(offline_map["points"].T)
    np.testing.assert_allclose(online_map["points"][order_on], offline_map["points"][order_off], atol=1e-6)
    np.testing.assert_array_equal(online_map["count"][order_on], offline_map["count"][order_off])
