"""``dsmnet convert-kitti``: a tiny KITTI-layout sequence generated in tmp_path, converted and read back."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from ros_helpers import ros_env
from test_refine_bag import synthetic_drive

from dsmnet_ros.geometry.se3 import invert
from dsmnet_ros.io.bags import open_bag
from dsmnet_ros.io.trajectory import read_tum
from dsmnet_ros.tools import cli
from msgs_adapters import T_from_odometry, read_points, read_xyz, stamp_ns_from_header

# KITTI's velodyne -> camera 0 convention: x_cam = -y_velo, y_cam = -z_velo, z_cam = x_velo (+ offset)
T_CAM0_VELO = np.array([[0.0, -1.0, 0.0, 0.01], [0.0, 0.0, -1.0, -0.07], [1.0, 0.0, 0.0, -0.27], [0, 0, 0, 1]])


def write_kitti_sequence(root: Path, frames: int = 6, with_poses: bool = True) -> dict:
    """sequences/07/{velodyne/*.bin, times.txt, calib.txt} (+ poses/07.txt) from a synthetic drive."""
    seq = root / "sequences" / "07"
    (seq / "velodyne").mkdir(parents=True)
    _, gt_velo, clouds, _, _ = synthetic_drive(frames, seed=1, points_per_frame=2000)
    rng = np.random.default_rng(5)
    reflectance = []
    for k, pts in enumerate(clouds):
        r = rng.uniform(0, 1, len(pts)).astype(np.float32)
        reflectance.append(r)
        np.column_stack([pts, r]).astype("<f4").tofile(seq / "velodyne" / f"{k:06d}.bin")
    times_s = [f"{0.1037 * k:.6e}" for k in range(frames)]  # KITTI writes times like 1.037359e-01
    (seq / "times.txt").write_text("\n".join(times_s) + "\n")
    P = " ".join(["7.0e+02", "0", "6.0e+02", "0", "0", "7.0e+02", "1.8e+02", "0", "0", "0", "1", "0"])
    tr = " ".join(f"{v:.12e}" for v in T_CAM0_VELO[:3].reshape(-1))
    (seq / "calib.txt").write_text(f"P0: {P}\nP1: {P}\nP2: {P}\nP3: {P}\nTr: {tr}\n")
    gt_rel = invert(gt_velo[0])[None] @ gt_velo          # KITTI poses start at identity
    if with_poses:
        (seq / "poses").mkdir()
        cam = T_CAM0_VELO[None] @ gt_rel @ invert(T_CAM0_VELO)[None]
        (seq / "poses" / "07.txt").write_text(
            "\n".join(" ".join(f"{v:.12e}" for v in T[:3].reshape(-1)) for T in cam) + "\n")
    return {"seq": seq, "clouds": clouds, "reflectance": reflectance, "gt": gt_rel,
            "times_ns": np.array([int(round(0.1037 * k * 1e9)) for k in range(frames)])}


def test_convert_kitti_with_ground_truth_odometry(tmp_path: Path) -> None:
    data = write_kitti_sequence(tmp_path)
    out = tmp_path / "kitti07.mcap"
    assert cli.main(["convert-kitti", str(data["seq"]), "--out", str(out), "--odometry", "gt", "-q",
                     "--start-time", "100"]) == 0
    base_ns = 100_000_000_000
    with open_bag(out) as bag:
        assert bag.topics["/velodyne_points"].count == 6
        assert bag.topics["/odom"].count == 6
        clouds = [r for r in bag.messages(topics=["/velodyne_points"])]
        odoms = [r.message for r in bag.messages(topics=["/odom"])]
    for k, record in enumerate(clouds):
        msg = record.message
        assert record.stamp_ns == base_ns + data["times_ns"][k]
        assert stamp_ns_from_header(msg.header) == base_ns + data["times_ns"][k]
        assert msg.header.frame_id == "velodyne"
        assert [f.name for f in msg.fields] == ["x", "y", "z", "intensity", "ring", "time"]
        assert msg.point_step == 22  # velodyne_pointcloud's packed layout
        np.testing.assert_array_equal(read_xyz(msg), data["clouds"][k])
        table = read_points(msg)
        np.testing.assert_array_equal(table["intensity"], data["reflectance"][k])
        assert table["ring"].max() <= 63
        assert np.abs(table["time"]).max() <= 0.05 + 1e-6
    for k, odom in enumerate(odoms):
        assert odom.header.frame_id == "odom" and odom.child_frame_id == "velodyne"
        np.testing.assert_allclose(T_from_odometry(odom), data["gt"][k], atol=1e-6)
    stamps, gt = read_tum(tmp_path / "kitti07_gt.tum")
    np.testing.assert_array_equal(stamps, base_ns + data["times_ns"])
    np.testing.assert_allclose(gt, data["gt"], atol=1e-6)


def test_convert_kitti_drift_and_frame_range(tmp_path: Path) -> None:
    data = write_kitti_sequence(tmp_path)
    out = tmp_path / "d"
    # default source with poses: gt+drift; --first/--last/--stride pick scans 1, 3, 5
    assert cli.main(["convert-kitti", str(data["seq"]), "--out", str(out), "--first", "1", "--stride", "2",
                     "-q", "--layout", "xyzi"]) == 0
    with open_bag(out) as bag:
        odoms = [T_from_odometry(r.message) for r in bag.messages(topics=["/odom"])]
        cloud = next(bag.messages(topics=["/velodyne_points"])).message
    assert [f.name for f in cloud.fields] == ["x", "y", "z", "intensity"]
    gt = data["gt"][[1, 3, 5]]
    np.testing.assert_allclose(odoms[0], gt[0], atol=1e-9)  # drift starts at the first pose
    errors = [np.linalg.norm(o[:3, 3] - g[:3, 3]) for o, g in zip(odoms, gt)]
    assert errors[-1] > 1e-5, "gt+drift must differ from the ground truth"
    assert max(errors) < 0.5
    stamps, _ = read_tum(tmp_path / "d_gt.tum")
    assert len(stamps) == 3


def test_convert_kitti_computed_odometry_tracks_the_motion(tmp_path: Path) -> None:
    pytest.importorskip("dsmnet_ros.odometry")
    data = write_kitti_sequence(tmp_path, with_poses=False)
    out = tmp_path / "g.mcap"
    assert cli.main(["convert-kitti", str(data["seq"]), "--out", str(out), "--odometry", "gicp", "-q"]) == 0
    assert not (tmp_path / "g_gt.tum").exists()
    with open_bag(out) as bag:
        odoms = np.array([T_from_odometry(r.message) for r in bag.messages(topics=["/odom"])])
    # relative motion scan 0 -> 5 against the ground truth: 3 m forward
    est = invert(odoms[0]) @ odoms[-1]
    true = invert(data["gt"][0]) @ data["gt"][-1]
    assert np.linalg.norm(est[:3, 3] - true[:3, 3]) < 0.05


@pytest.mark.parametrize("case", ["no_dir", "no_times", "bad_calib", "gt_without_poses", "count_mismatch"])
def test_convert_kitti_errors(tmp_path: Path, case: str) -> None:
    data = write_kitti_sequence(tmp_path, with_poses=case != "gt_without_poses")
    seq = data["seq"]
    args = [str(seq)]
    expected = ""
    if case == "no_dir":
        args, expected = [str(tmp_path / "nope")], "does not exist"
    elif case == "no_times":
        (seq / "times.txt").unlink()
        expected = "times file"
    elif case == "bad_calib":
        (seq / "calib.txt").write_text("P0: 1 2 3\n")
        expected = "has 3 numbers, expected 12"
    elif case == "gt_without_poses":
        args += ["--odometry", "gt"]
        expected = "needs ground-truth poses"
    elif case == "count_mismatch":
        (seq / "velodyne" / "000005.bin").unlink()
        expected = "6 times for 5 scans"
    out = tmp_path / "out.mcap"
    done = subprocess.run([sys.executable, "-m", "dsmnet_ros.tools.cli", "convert-kitti", *args, "--out", str(out),
                           "-q"],
                          env=ros_env(), capture_output=True, text=True, timeout=60)
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2
    assert len(lines) == 1 and expected in lines[0], done.stderr
    assert not out.exists()


def test_velodyne_ring_and_time_estimates() -> None:
    from dsmnet_ros.tools.convert_frames import velodyne_rings_and_times

    pts = np.array([[10.0, 0.0, 10.0 * np.tan(np.radians(2.0))],     # top beam, straight ahead
                    [10.0, 0.0, -10.0 * np.tan(np.radians(24.9))],   # bottom beam
                    [0.0, 10.0, 0.0],                                # left: before the stamp
                    [0.0, -10.0, 0.0]])                              # right: after it
    ring, time_s = velodyne_rings_and_times(pts)
    assert ring[0] == 63 and ring[1] == 0
    np.testing.assert_allclose(time_s, [0.0, 0.0, -0.025, 0.025], atol=1e-7)
