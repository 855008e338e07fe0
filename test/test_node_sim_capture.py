"""A simulated HPMB capture (dsmnet_ros.sim), as XYZIRT PointCloud2, through the installed node."""
from __future__ import annotations

import numpy as np
from node_harness import Driver, odometry
from ros_helpers import interrupt, start_refiner
from sensor_msgs.msg import PointCloud2

import msgs_adapters as ma
from dsmnet_ros.config import RefinerConfig
from dsmnet_ros.pipeline.core import RefinerCore
from dsmnet_ros.sim.capture import simulate_hpmb

PARAMS = {"keyframes.min_translation_m": 0.04, "keyframes.min_rotation_deg": 4.0,
          "keyframes.voxel_size_m": 0.01, "window.size": 3, "window.stride": 1,
          "backend.name": "passthrough", "map.voxel_size_m": 0.01, "input.deskew": True,
          "output.diagnostics_period_s": 0.2}


def test_simulated_capture_comes_back_with_the_right_frames_and_stamps(tmp_path):
    capture = simulate_hpmb("chair", n_groups=2, odometry="gt+drift", gt_max_views=2)
    config = RefinerConfig()
    for key, value in PARAMS.items():
        section, name = key.split(".")
        setattr(getattr(config, section), name, value)
    offline = RefinerCore(config)
    offline_outputs = []
    for i in range(capture.n_frames):
        offline_outputs += offline.add_odometry(capture.stamps_ns[i], capture.T_world_sensor_odom[i])
        offline_outputs += offline.add_cloud(capture.stamps_ns[i], capture.frames_xyz()[i].astype(np.float32),
                                             point_times_s=capture.points[i]["time"].astype(np.float64))
    assert len(offline_outputs) >= 3
    assert offline.counters.deskewed >= len(offline_outputs)  # the per-point times were used

    args = ["-p", "input.reliability:=reliable", "-p", "input.qos_depth:=100", "-p", "input.cloud_queue_size:=100"]
    for key, value in PARAMS.items():
        args += ["-p", f"{key}:={str(value).lower() if isinstance(value, bool) else value}"]
    log_path = tmp_path / "refiner.log"
    proc = start_refiner(*args, log_path=log_path)
    driver = Driver()
    try:
        assert driver.wait_connected()
        for i in range(capture.n_frames):
            stamp = int(capture.stamps_ns[i])
            driver.pub_odom.publish(odometry(capture.T_world_sensor_odom[i], stamp))
            driver.pub_points.publish(ma.create_cloud_structured(capture.points[i], frame_id="lidar",
                                                                 stamp_ns=stamp, msg_cls=PointCloud2))
            driver.pace(0.03)
        got = driver.received
        assert driver.wait(lambda: len(got["cloud"]) == len(offline_outputs)
                           and len(got["path"]) == len(offline_outputs)
                           and len(got["odometry"]) == capture.n_frames, 20.0), \
            {k: len(v) for k, v in got.items()}
        assert [ma.stamp_ns_from_header(m.header) for m in got["cloud"]] == [o.stamp_ns for o in offline_outputs]
        assert all(m.header.frame_id == "map" for m in got["cloud"] + got["path"])
        assert [ma.stamp_ns_from_header(m.header) for m in got["odometry"]] == capture.stamps_ns.tolist()
        path = ma.poses_from_path(got["path"][-1])
        assert {s for s, _ in path} <= set(capture.stamps_ns.tolist())
        offline_stamps, offline_T = offline.trajectory()
        assert [s for s, _ in path] == offline_stamps.tolist()
        assert np.max(np.abs(np.array([T for _, T in path]) - offline_T)) < 1e-6
        maps = driver.subscribe_map()
        assert driver.wait(lambda: len(maps) > 0 and maps[-1].width == len(offline.map_points()), 10.0)
        points_map = ma.read_xyz(maps[-1])
        # the node read the XYZIRT time field and deskewed exactly the clouds the core did
        assert driver.wait(lambda: driver.diagnostics().get("deskewed") == str(offline.counters.deskewed), 5.0)
        assert maps[-1].header.frame_id == "map"
        # the map is the object: inside the ground-truth surface's bounding box, give or take noise
        lo, hi = capture.gt_surface.min(axis=0) - 0.1, capture.gt_surface.max(axis=0) + 0.1
        assert np.mean(np.all((points_map >= lo) & (points_map <= hi), axis=1)) > 0.95
    finally:
        driver.close()
        rc, _ = interrupt(proc, timeout_s=10.0)
        proc.communicate()
    assert rc == 0, log_path.read_text(errors="replace")
