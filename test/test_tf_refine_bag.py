"""refine-bag reads /tf_static from the bag and applies the node's cloud-frame rule
(dsmnet_ros.pipeline.frames): real bags written with rosbags into tmp_path."""
from __future__ import annotations

from pathlib import Path

import numpy as np
from pipeline_scene import make_capture
from scipy.spatial.transform import Rotation

from dsmnet_ros.config import RefinerConfig, apply_flat
from dsmnet_ros.errors import DsmnetError
from dsmnet_ros.geometry.se3 import invert, make_T, transform_points
from dsmnet_ros.io.bags import BagWriter, default_typestore
from dsmnet_ros.io.ply import read_ply
from dsmnet_ros.io.trajectory import read_tum
from dsmnet_ros.pipeline.core import RefinerCore
from dsmnet_ros.tools.refine_bag import refine_bag

TS = default_typestore()
N_FRAMES = 24
T_BASE_VELO = make_T(Rotation.from_euler("xyz", [0.02, 0.0, -np.pi / 2]).as_matrix(), np.array([0.4, 0.1, 0.9]))


def _config() -> RefinerConfig:
    config = RefinerConfig()
    apply_flat(config, {"backend.name": "gicp", "keyframes.min_translation_m": 0.3})
    return config.validate()


def _write(path: Path, capture, *, cloud_frame: str, clouds, odom_frame: str = "odom",
           child: str = "base_link", statics=(), static_after: int = 0, clouds_first: int = 0,
           extra_clouds=(), static_at_start: bool = False) -> None:
    """Odometry and clouds at the capture's stamps (clouds 1 ms after their odometry, the first
    ``clouds_first`` clouds before any odometry), /tf_static after ``static_after`` clouds (or
    0.2 s before everything with ``static_at_start``)."""
    from msgs_adapters import create_cloud_xyz32, header_from, odometry_from_T, transform_stamped_from_T

    types = TS.types
    cloud_cls, odom_cls, tf_cls = (types["sensor_msgs/msg/PointCloud2"], types["nav_msgs/msg/Odometry"],
                                   types["tf2_msgs/msg/TFMessage"])
    stamps = capture.stamps_ns
    events = []
    for i, s in enumerate(stamps):
        events.append((int(s), "odom", i))
        events.append((int(stamps[0]) - 100_000_000 + i if i < clouds_first else int(s) + 1_000_000, "cloud", i))
    for s, frame_id, points in extra_clouds:
        events.append((int(s) + 2_000_000, "extra", (s, frame_id, points)))
    if statics:  # as a recorder gets it from a transient-local publisher: first, or late
        events.append((int(stamps[0]) - 200_000_000 if static_at_start else int(stamps[static_after]) + 1_500_000,
                       "static", None))
    with BagWriter(path, storage="mcap") as bag:
        bag.add_topic("/points", "sensor_msgs/msg/PointCloud2")
        bag.add_topic("/odom", "nav_msgs/msg/Odometry")
        if statics:
            bag.add_topic("/tf_static", "tf2_msgs/msg/TFMessage")
        for record_ns, kind, k in sorted(events, key=lambda e: e[0]):
            if kind == "odom":
                bag.write("/odom", record_ns, odometry_from_T(
                    capture.T_odom_sensor[k], stamp_ns=int(stamps[k]), frame_id=odom_frame, child_frame_id=child,
                    msg_cls=odom_cls))
            elif kind == "cloud":
                header = header_from(cloud_frame, int(stamps[k]), cloud_cls)
                bag.write("/points", record_ns, create_cloud_xyz32(header, clouds[k], msg_cls=cloud_cls))
            elif kind == "extra":
                s, frame_id, points = k
                bag.write("/points", record_ns, create_cloud_xyz32(header_from(frame_id, int(s), cloud_cls),
                                                                  points, msg_cls=cloud_cls))
            else:
                transforms = [transform_stamped_from_T(T, stamp_ns=int(stamps[0]), frame_id=parent,
                                                       child_frame_id=child_id, msg_cls=tf_cls)
                              for parent, child_id, T in statics]
                bag.write("/tf_static", record_ns, tf_cls(transforms=transforms))


def _run(tmp_path: Path, name: str, bag: Path):
    out = tmp_path / f"{name}.mcap"
    summary = refine_bag(bag, out, config=_config())
    stamps, poses = read_tum(tmp_path / f"{name}_trajectory.tum")
    return summary, stamps, poses, read_ply(tmp_path / f"{name}_map.ply")["points"]


def test_velodyne_clouds_with_tf_static_give_the_map_of_base_link_clouds(tmp_path):
    capture = make_capture(N_FRAMES, seed=11)
    clouds_base = capture.clouds_sensor
    clouds_velo = [transform_points(invert(T_BASE_VELO), c.astype(np.float64)).astype(np.float32) for c in clouds_base]
    # the extrinsic is a chain (base_link -> mount -> velodyne), recorded only after 5 clouds:
    # static transforms hold for the whole bag
    T_base_mount = make_T(translation=np.array([0.1, 0.0, 0.5]))
    statics = [("base_link", "mount", T_base_mount), ("mount", "velodyne", invert(T_base_mount) @ T_BASE_VELO)]
    map_cloud = [(capture.stamps_ns[8] + 500, "map", clouds_base[8])]
    _write(tmp_path / "base.mcap", capture, cloud_frame="base_link", clouds=clouds_base)
    _write(tmp_path / "velo.mcap", capture, cloud_frame="velodyne", clouds=clouds_velo, statics=statics,
           static_after=5, extra_clouds=map_cloud)
    s_base, stamps_base, poses_base, map_base = _run(tmp_path, "base_out", tmp_path / "base.mcap")
    s_velo, stamps_velo, poses_velo, map_velo = _run(tmp_path, "velo_out", tmp_path / "velo.mcap")

    assert s_base.drops == {}
    assert s_velo.drops == {"frame": 1}, s_velo.drops  # the cloud in 'map'
    assert s_velo.clouds == N_FRAMES + 1 and s_velo.keyframes == s_base.keyframes > 4
    assert np.array_equal(stamps_velo, stamps_base)
    assert np.abs(poses_velo[:, :3, 3] - poses_base[:, :3, 3]).max() < 1e-3
    assert abs(len(map_velo) - len(map_base)) <= 0.01 * len(map_base)
    # map parity in metres: every refined-map point of one run has a neighbour in the other
    from scipy.spatial import cKDTree

    assert np.percentile(cKDTree(map_base).query(map_velo)[0], 99) < 0.02
    assert any("'velodyne'" in n and "/tf_static" in n for n in s_velo.notes), s_velo.notes

    # the same bag without /tf_static: every velodyne cloud is dropped, counted, never misread
    _write(tmp_path / "nostatic.mcap", capture, cloud_frame="velodyne", clouds=clouds_velo)
    try:  # refine-bag refuses a run that produced nothing (issue 12), naming the drops
        s_none = refine_bag(tmp_path / "nostatic.mcap", tmp_path / "none_out.mcap", config=_config())
    except DsmnetError as err:
        assert f"frame {N_FRAMES}" in str(err), err
    else:
        assert s_none.drops == {"frame": N_FRAMES} and s_none.keyframes == 0


def test_camera_init_clouds_recorded_before_the_first_odometry_are_read_in_the_odom_frame(tmp_path):
    capture = make_capture(N_FRAMES, seed=12)
    clouds_odom = [transform_points(T, c.astype(np.float64)).astype(np.float32)
                   for T, c in zip(capture.T_odom_sensor, capture.clouds_sensor)]
    early = 3
    _write(tmp_path / "fastlio.mcap", capture, cloud_frame="camera_init", clouds=clouds_odom,
           odom_frame="camera_init", child="body", clouds_first=early)
    summary, stamps, poses, _ = _run(tmp_path, "fastlio_out", tmp_path / "fastlio.mcap")
    # the reference: the core fed the same order, every cloud read as odom-frame
    core = RefinerCore(_config())
    for i in range(early):
        core.add_cloud(capture.stamps_ns[i], clouds_odom[i], frame="odom")
    for i in range(N_FRAMES):
        core.add_odometry(capture.stamps_ns[i], capture.T_odom_sensor[i])
        if i >= early:
            core.add_cloud(capture.stamps_ns[i], clouds_odom[i], frame="odom")
    core.flush()
    ref_stamps, ref_poses = core.trajectory()
    assert summary.drops == {}
    assert stamps[0] == capture.stamps_ns[0]
    assert np.array_equal(stamps, ref_stamps)
    np.testing.assert_allclose(poses, ref_poses, atol=1e-6)
    assert any("frames.odom_frame:=camera_init" in n for n in summary.notes)
