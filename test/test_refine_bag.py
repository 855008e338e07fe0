"""``dsmnet refine-bag``: a synthetic drive written as a real bag, refined offline with the real core."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from ros_helpers import ros_env

from dsmnet_ros.config import RefinerConfig, apply_flat
from dsmnet_ros.geometry.se3 import exp_se3, invert, transform_points
from dsmnet_ros.io.bags import BagWriter, default_typestore, open_bag
from dsmnet_ros.io.ply import read_ply
from dsmnet_ros.io.trajectory import read_tum
from dsmnet_ros.tools import cli

TS = default_typestore()
T0_NS = 1_700_000_000_000_000_000
CLOUD_PERIOD_NS = 100_000_000
ODOM_PERIOD_NS = 50_000_000


def scene_world(rng: np.random.Generator) -> np.ndarray:
    """(M, 3) points on a corridor: ground, two walls and a few boxes, in the world frame."""
    n = 30000
    ground = np.column_stack([rng.uniform(-10, 30, n), rng.uniform(-6, 6, n), rng.normal(0, 0.005, n)])
    wall_l = np.column_stack([rng.uniform(-10, 30, n // 2), np.full(n // 2, 6.0), rng.uniform(0, 3, n // 2)])
    wall_r = np.column_stack([rng.uniform(-10, 30, n // 2), np.full(n // 2, -6.0), rng.uniform(0, 3, n // 2)])
    boxes = []
    for cx in (2.0, 9.0, 15.0, 22.0):
        face = np.column_stack([np.full(2000, cx), rng.uniform(-2, 1, 2000), rng.uniform(0, 1.5, 2000)])
        top = np.column_stack([rng.uniform(cx, cx + 1, 2000), rng.uniform(-2, 1, 2000), np.full(2000, 1.5)])
        boxes += [face, top]
    return np.concatenate([ground, wall_l, wall_r, *boxes])


def synthetic_drive(frames: int = 14, seed: int = 0, points_per_frame: int = 3000):
    """Ground-truth poses, drifted odometry and sensor-frame clouds of a straight 0.6 m/frame drive.

    Returns (cloud_stamps_ns (F,), T_world_sensor_gt (F, 4, 4), clouds_sensor [F x (N, 3) float32],
    odom_stamps_ns (O,), T_odom_sensor (O, 4, 4)); odometry runs at twice the cloud rate.
    """
    rng = np.random.default_rng(seed)
    world = scene_world(rng)
    gt = []
    for i in range(frames):
        T = exp_se3(np.array([0.0, 0.0, 0.01 * np.sin(i / 3.0), 0.6 * i, 0.1 * np.sin(i / 4.0), 1.2]))
        gt.append(T)
    gt = np.array(gt)
    cloud_stamps = T0_NS + np.arange(frames, dtype=np.int64) * CLOUD_PERIOD_NS
    clouds = []
    for T in gt:
        local = transform_points(invert(T), world)
        near = local[np.linalg.norm(local, axis=1) < 15.0]
        pick = near[rng.choice(len(near), size=min(points_per_frame, len(near)), replace=False)]
        clouds.append((pick + rng.normal(0, 0.01, pick.shape)).astype(np.float32))
    odom_stamps = T0_NS + np.arange(2 * frames - 1, dtype=np.int64) * ODOM_PERIOD_NS
    odom = []
    for j, _ in enumerate(odom_stamps):
        i, half = divmod(j, 2)
        T = gt[i] if not half else _midpose(gt[i], gt[i + 1])
        drift = exp_se3(np.array([0.0, 0.0, 0.002 * j, 0.01 * j, 0.004 * j, 0.0]))
        odom.append(T @ drift)
    return cloud_stamps, gt, clouds, odom_stamps, np.array(odom)


def _midpose(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    from dsmnet_ros.geometry.se3 import interpolate

    return interpolate(np.array([0, 2]), np.stack([A, B]), np.array([1]))[0]


def write_drive_bag(path: Path, *, frames: int = 14, extra_cloud_topic: bool = False, seed: int = 0,
                    storage: str = "mcap", points_per_frame: int = 3000) -> dict:
    """Write ``synthetic_drive`` as /velodyne_points (sensor frame) + /odom; returns the arrays."""
    from msgs_adapters import create_cloud_xyz32, header_from, odometry_from_T

    cloud_stamps, gt, clouds, odom_stamps, odom = synthetic_drive(frames, seed, points_per_frame)
    types = TS.types
    with BagWriter(path, storage=storage) as bag:
        bag.add_topic("/velodyne_points", "sensor_msgs/msg/PointCloud2")
        bag.add_topic("/odom", "nav_msgs/msg/Odometry")
        if extra_cloud_topic:
            bag.add_topic("/other_points", "sensor_msgs/msg/PointCloud2")
        events = [(int(s), 0, k) for k, s in enumerate(odom_stamps)] + \
                 [(int(s) + 1_000_000, 1, k) for k, s in enumerate(cloud_stamps)]  # clouds arrive 1 ms late
        for record_ns, kind, k in sorted(events):
            if kind == 0:
                msg = odometry_from_T(odom[k], stamp_ns=int(odom_stamps[k]), frame_id="odom",
                                      child_frame_id="velodyne", msg_cls=types["nav_msgs/msg/Odometry"])
                bag.write("/odom", record_ns, msg)
            else:
                header = header_from("velodyne", int(cloud_stamps[k]), types["sensor_msgs/msg/PointCloud2"])
                msg = create_cloud_xyz32(header, clouds[k], msg_cls=types["sensor_msgs/msg/PointCloud2"])
                bag.write("/velodyne_points", record_ns, msg)
                if extra_cloud_topic:
                    bag.write("/other_points", record_ns, msg)
    return {"cloud_stamps": cloud_stamps, "gt": gt, "clouds": clouds, "odom_stamps": odom_stamps, "odom": odom}


def small_config(**flat) -> RefinerConfig:
    config = RefinerConfig()
    apply_flat(config, {"window.size": 4, "window.stride": 2, "backend.name": "gicp", **flat})
    return config.validate()


def test_refine_bag_writes_the_surface_ply_beside_the_map(tmp_path: Path) -> None:
    """refine-bag's surface.ply (issue 17): a valid PLY with points, the core's surface (the MLS
    backend's window outputs, fused), not the raw map."""
    import torch

    torch.set_num_threads(1)
    from dsmnet_ros.pipeline.core import RefinerCore

    bag_path = tmp_path / "drive.mcap"
    data = write_drive_bag(bag_path, frames=10)
    out = tmp_path / "refined.mcap"
    rc = cli.main(["refine-bag", str(bag_path), "--out", str(out), "--set", "window.size=4",
                   "--set", "window.stride=2", "--backend", "mls", "-q"])
    assert rc == 0
    surface_path, map_path = tmp_path / "refined_surface.ply", tmp_path / "refined_map.ply"
    assert surface_path.read_bytes().startswith(b"ply\n")
    surface, raw_map = read_ply(surface_path), read_ply(map_path)
    assert len(surface["points"]) > 100 and np.isfinite(surface["points"]).all()
    assert "count" in surface and surface["count"].min() >= 1
    assert not list(tmp_path.glob("*partial*"))
    with open_bag(out) as bag:  # the node's ~/surface, once, in the output bag too
        (surface_record,) = list(bag.messages(topics=["/refiner/surface"]))
        assert surface_record.message.header.frame_id == "map"
        assert surface_record.message.width == len(surface["points"])

    core = RefinerCore(small_config(**{"backend.name": "mls"}))
    events = [(int(s), 0, k) for k, s in enumerate(data["odom_stamps"])] + \
             [(int(s) + 1_000_000, 1, k) for k, s in enumerate(data["cloud_stamps"])]
    for _, kind, k in sorted(events):
        if kind == 0:
            core.add_odometry(int(data["odom_stamps"][k]), data["odom"][k])
        else:
            core.add_cloud(int(data["cloud_stamps"][k]), data["clouds"][k])
    core.flush()
    assert core.counters.windows >= 2
    ref = core.surface_points()
    assert surface["points"].shape == ref.shape
    got = surface["points"]  # in the surface map's own order (a read-out does not sort by key)
    np.testing.assert_allclose(got[np.lexsort(got.T)], ref[np.lexsort(ref.T)], atol=1e-6)
    # a second output, not a copy of the map: MLS moved the points (or the sets differ in size)
    same_size = len(surface["points"]) == len(raw_map["points"])
    assert not (same_size and np.allclose(np.sort(surface["points"], axis=0), np.sort(raw_map["points"], axis=0),
                                          atol=1e-4))


def test_refine_bag_outputs_match_the_core_fed_directly(tmp_path: Path) -> None:
    import torch

    torch.set_num_threads(1)
    from dsmnet_ros.pipeline.core import RefinerCore

    bag_path = tmp_path / "drive.mcap"
    data = write_drive_bag(bag_path)
    out = tmp_path / "refined.mcap"
    rc = cli.main(["refine-bag", str(bag_path), "--out", str(out), "--set", "window.size=4",
                   "--set", "window.stride=2", "--backend", "gicp", "-q"])
    assert rc == 0
    ply_path, tum_path = tmp_path / "refined_map.ply", tmp_path / "refined_trajectory.tum"
    assert out.is_file() and ply_path.is_file() and tum_path.is_file()

    # reference: the same core fed the same arrays directly, in stamp order
    core = RefinerCore(small_config())
    events = [(int(s), 0, k) for k, s in enumerate(data["odom_stamps"])] + \
             [(int(s) + 1_000_000, 1, k) for k, s in enumerate(data["cloud_stamps"])]
    for _, kind, k in sorted(events):
        if kind == 0:
            core.add_odometry(int(data["odom_stamps"][k]), data["odom"][k])
        else:
            core.add_cloud(int(data["cloud_stamps"][k]), data["clouds"][k])
    core.flush()
    ref_stamps, ref_poses = core.trajectory()
    assert core.counters.windows >= 3, "the synthetic drive must exercise several windows"

    stamps, poses = read_tum(tum_path)
    np.testing.assert_array_equal(stamps, ref_stamps)
    assert np.abs(poses[:, :3, 3] - ref_poses[:, :3, 3]).max() < 1e-6
    ply = read_ply(ply_path)
    ref_map = core.map_points()
    assert ply["points"].shape == ref_map.shape
    np.testing.assert_allclose(np.sort(ply["points"], axis=0), np.sort(ref_map, axis=0), atol=1e-6)
    assert "count" in ply

    with open_bag(out) as bag:
        topics = bag.topics
        assert topics["/refiner/odometry"].count == len(data["odom_stamps"])
        assert topics["/refiner/cloud"].count == core.counters.windows
        assert topics["/refiner/path"].count == core.counters.windows
        assert topics["/refiner/map"].count == 1
        (map_record,) = list(bag.messages(topics=["/refiner/map"]))
        assert map_record.message.width == len(ref_map)
        assert map_record.message.header.frame_id == "map"
        last_path = list(bag.messages(topics=["/refiner/path"]))[-1].message
        assert len(last_path.poses) == len(ref_stamps)
        stamps_out = [r.stamp_ns for r in bag.messages()]
        assert stamps_out == sorted(stamps_out)

    # the mcap library (what Foxglove uses) decodes it as well
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with open(out, "rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        odom_msgs = [msg for *_, msg in reader.iter_decoded_messages(topics=["/refiner/odometry"])]
    assert len(odom_msgs) == len(data["odom_stamps"])
    assert odom_msgs[0].header.frame_id == "map" and odom_msgs[0].child_frame_id == "velodyne"


def test_refine_bag_lists_candidates_when_ambiguous(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    bag_path = tmp_path / "two"
    write_drive_bag(bag_path, frames=4, extra_cloud_topic=True, storage="sqlite3")
    out = tmp_path / "o.mcap"
    # issue 16: without --strict-topics refine-bag takes one and says why (test_refine_bag_topics)
    rc = cli.main(["refine-bag", str(bag_path), "--out", str(out), "-q", "--strict-topics"])
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert "2 sensor_msgs/msg/PointCloud2 topics: /other_points (4 msgs), /velodyne_points (4 msgs)" in err
    assert "--points-topic" in err
    assert not out.exists()
    rc = cli.main(["refine-bag", str(bag_path), "--out", str(out), "--points-topic", "/other_points",
                   "--backend", "passthrough", "-q", "--copy-input"])
    assert rc == 0
    with open_bag(out) as bag:
        assert {"/other_points", "/velodyne_points", "/odom", "/refiner/map"} <= set(bag.topics)
        assert bag.topics["/velodyne_points"].count == 4


def test_refine_bag_errors_leave_no_output(tmp_path: Path) -> None:
    bag_path = tmp_path / "drive"
    write_drive_bag(bag_path, frames=30)
    storage = bag_path / "drive.mcap"
    data = storage.read_bytes()
    truncated = tmp_path / "cut"
    truncated.mkdir()
    (truncated / "metadata.yaml").write_text((bag_path / "metadata.yaml").read_text())
    (truncated / "drive.mcap").write_bytes(data[: int(len(data) * 0.6)])
    cases = [
        ([str(tmp_path / "missing.mcap")], "does not exist"),
        ([str(truncated)], "corrupt or truncated"),
        ([str(bag_path), "--points-topic", "/odom"], "is a nav_msgs/msg/Odometry topic"),
        ([str(bag_path), "--set", "window.size=0"], "window.size"),
        ([str(bag_path), "--set", "nosuch.key=1"], "unknown config key"),
    ]
    for args, expected in cases:
        out = tmp_path / "out.mcap"
        done = subprocess.run([sys.executable, "-m", "dsmnet_ros.tools.cli", "refine-bag", *args,
                               "--out", str(out), "-q"], env=ros_env(), capture_output=True, text=True,
                              timeout=120)
        lines = done.stderr.strip().splitlines()
        assert done.returncode == 2, (args, done.stderr)
        assert len(lines) == 1 and expected in lines[0], (args, done.stderr)
        leftovers = sorted(p.name for p in tmp_path.iterdir() if p.name not in ("drive", "cut"))
        assert leftovers == [], (args, leftovers)


def test_refine_bag_refuses_to_overwrite(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    bag_path = tmp_path / "drive.mcap"
    write_drive_bag(bag_path, frames=4)
    out = tmp_path / "r.mcap"
    (tmp_path / "r_map.ply").write_text("keep me")
    assert cli.main(["refine-bag", str(bag_path), "--out", str(out), "--backend", "passthrough", "-q"]) == 2
    assert "r_map.ply" in capsys.readouterr().err
    assert (tmp_path / "r_map.ply").read_text() == "keep me" and not out.exists()
    # --overwrite replaces only what refine-bag writes: a text file named r_map.ply is not a PLY
    assert cli.main(["refine-bag", str(bag_path), "--out", str(out), "--backend", "passthrough", "-q",
                     "--overwrite"]) == 2
    assert "r_map.ply" in capsys.readouterr().err and (tmp_path / "r_map.ply").read_text() == "keep me"
    (tmp_path / "r_map.ply").unlink()
    assert cli.main(["refine-bag", str(bag_path), "--out", str(out), "--backend", "passthrough", "-q"]) == 0
    assert cli.main(["refine-bag", str(bag_path), "--out", str(out), "--backend", "passthrough", "-q",
                     "--overwrite"]) == 0
    assert read_ply(tmp_path / "r_map.ply")["points"].shape[0] > 0


def test_ros1_bag_refines_like_its_rosbag2_original(tmp_path: Path) -> None:
    from rosbags.convert import convert
    from rosbags.typesys import Stores, get_typestore

    original = tmp_path / "drive2"
    write_drive_bag(original, frames=8)
    ros1_bag = tmp_path / "drive1.bag"
    convert(srcs=[original], dst=ros1_bag, dst_storage="sqlite3", dst_version=None, compress=None,
            compress_mode="file", default_typestore=None, typestore=get_typestore(Stores.ROS1_NOETIC),
            exclude_topics=(), include_topics=(), exclude_msgtypes=(), include_msgtypes=())
    with open_bag(ros1_bag) as bag:
        assert bag.is_ros1
    for name, source in (("from2", original), ("from1", ros1_bag)):
        assert cli.main(["refine-bag", str(source), "--out", str(tmp_path / f"{name}.mcap"),
                         "--backend", "passthrough", "-q"]) == 0
    stamps2, poses2 = read_tum(tmp_path / "from2_trajectory.tum")
    stamps1, poses1 = read_tum(tmp_path / "from1_trajectory.tum")
    assert len(stamps2) >= 6
    np.testing.assert_array_equal(stamps1, stamps2)
    np.testing.assert_allclose(poses1, poses2, atol=1e-9)
