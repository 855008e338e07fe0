"""``dsmnet convert-frames`` and the frame readers of dsmnet_ros.io.frames, on frames built in tmp_path."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from ros_helpers import ros_env
from test_refine_bag import synthetic_drive

from dsmnet_ros.errors import InputFileError
from dsmnet_ros.geometry.se3 import transform_points
from dsmnet_ros.io.bags import open_bag
from dsmnet_ros.io.frames import lzf_decompress, read_frame, read_poses
from dsmnet_ros.io.ply import write_ply
from dsmnet_ros.io.trajectory import read_tum, write_tum
from dsmnet_ros.tools import cli
from msgs_adapters import T_from_odometry, read_points, read_xyz, stamp_ns_from_header


def lzf_compress(raw: bytes) -> bytes:
    """A small valid LZF encoder: runs of one repeated byte become overlapping back references,
    everything else literal runs (enough to exercise both decoder paths)."""
    out = bytearray()
    literal = bytearray()

    def flush() -> None:
        while literal:
            chunk = literal[:32]
            out.append(len(chunk) - 1)
            out.extend(chunk)
            del literal[:32]

    i = 0
    while i < len(raw):
        run = 1
        while i + run < len(raw) and raw[i + run] == raw[i] and run < 264:
            run += 1
        if run >= 4:
            literal.append(raw[i])            # the byte once, then copy it (offset 1) run-1 times
            flush()
            length = run - 1                  # bytes produced by the back reference, >= 3
            code = length - 2
            if code < 7:
                out.append(code << 5)
            else:
                out.append(7 << 5)
                out.append(code - 7)
            out.append(0)                     # offset - 1 = 0
            i += run
        else:
            literal.append(raw[i])
            i += 1
    flush()
    return bytes(out)


def write_pcd(path: Path, points: np.ndarray, intensity: np.ndarray, encoding: str) -> None:
    n = len(points)
    header = ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z intensity\n"
              "SIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\n"
              f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {encoding}\n")
    table = np.column_stack([points, intensity]).astype("<f4")
    if encoding == "ascii":
        body = "\n".join(" ".join(repr(float(v)) for v in row) for row in table).encode() + b"\n"
    elif encoding == "binary":
        body = table.tobytes()
    else:  # column-major, LZF
        raw = np.ascontiguousarray(table.T).tobytes()
        packed = lzf_compress(raw)
        body = np.array([len(packed), len(raw)], dtype="<u4").tobytes() + packed
    path.write_bytes(header.encode() + body)


def test_lzf_roundtrip_with_back_references() -> None:
    raw = b"abc" + b"\x00" * 300 + bytes(range(70)) + b"zzzzz"
    packed = lzf_compress(raw)
    assert len(packed) < len(raw)
    assert lzf_decompress(packed, len(raw)) == raw
    with pytest.raises(InputFileError, match="corrupt LZF"):
        lzf_decompress(packed[:-3], len(raw))


@pytest.mark.parametrize("encoding", ["ascii", "binary", "binary_compressed"])
def test_pcd_reader(tmp_path: Path, encoding: str) -> None:
    rng = np.random.default_rng(2)
    points = rng.normal(size=(40, 3)).astype(np.float32)
    points[5] = np.nan                            # PCL's padding of organized clouds is skipped
    points[6:30, 2] = 0.0                         # long zero runs make LZF back references
    intensity = rng.uniform(0, 255, 40).astype(np.float32)
    path = tmp_path / f"f.{encoding}.pcd"
    write_pcd(path, points, intensity, encoding)
    frame = read_frame(path)
    keep = np.isfinite(points).all(axis=1)
    np.testing.assert_array_equal(frame.points, points[keep])
    np.testing.assert_array_equal(frame.fields["intensity"], intensity[keep])


def test_npy_and_ply_readers(tmp_path: Path) -> None:
    pts = np.arange(30, dtype=np.float32).reshape(10, 3)
    np.save(tmp_path / "plain.npy", np.column_stack([pts, np.full(10, 7.0)]))
    frame = read_frame(tmp_path / "plain.npy")
    np.testing.assert_array_equal(frame.points, pts)
    assert frame.fields["intensity"].tolist() == [7.0] * 10
    structured = np.zeros(10, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("reflectance", "f4")])
    structured["x"], structured["y"], structured["z"] = pts.T
    np.save(tmp_path / "structured.npy", structured)
    assert "intensity" in read_frame(tmp_path / "structured.npy").fields
    write_ply(tmp_path / "f.ply", pts, intensity=np.ones(10, np.float32))
    np.testing.assert_array_equal(read_frame(tmp_path / "f.ply").points, pts)
    np.save(tmp_path / "bad.npy", np.zeros((4, 2)))
    with pytest.raises(InputFileError, match=r"\(N, 3\+\)"):
        read_frame(tmp_path / "bad.npy")
    (tmp_path / "cut.pcd").write_bytes(b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 5\n"
                                       b"POINTS 5\nDATA binary\n" + b"\0" * 20)
    with pytest.raises(InputFileError, match="truncated binary data"):
        read_frame(tmp_path / "cut.pcd")


def test_pose_file_formats(tmp_path: Path) -> None:
    _, gt, _, _, _ = synthetic_drive(frames=3, points_per_frame=10)
    write_tum(tmp_path / "p.tum", np.array([1, 2, 3]) * 1_000_000_000, gt)
    stamps, poses = read_poses(tmp_path / "p.tum")
    assert stamps.tolist() == [1_000_000_000, 2_000_000_000, 3_000_000_000]
    np.testing.assert_allclose(poses, gt, atol=1e-8)
    (tmp_path / "p.kitti").write_text("\n".join(" ".join(f"{v:.15e}" for v in T[:3].reshape(-1)) for T in gt))
    stamps, poses = read_poses(tmp_path / "p.kitti")
    assert stamps is None
    np.testing.assert_allclose(poses, gt, atol=1e-12)
    (tmp_path / "bad.txt").write_text("1 2 3 4 5\n")
    with pytest.raises(InputFileError, match="5 columns; expected 8 or 12"):
        read_poses(tmp_path / "bad.txt")


def make_capture(directory: Path, kind: str, frames: int = 12, world_frame: bool = False) -> dict:
    """frame_0 .. frame_{F-1} in ``kind`` (natural order differs from lexical past 10) + poses.tum."""
    directory.mkdir()
    cloud_stamps, gt, clouds, _, _ = synthetic_drive(frames, seed=3, points_per_frame=800)
    rng = np.random.default_rng(0)
    intensities = []
    for k, pts in enumerate(clouds):
        stored = transform_points(gt[k], pts).astype(np.float32) if world_frame else pts
        intensity = rng.uniform(0, 100, len(pts)).astype(np.float32)
        intensities.append(intensity)
        path = directory / f"frame_{k}.{kind}"
        if kind == "pcd":
            write_pcd(path, stored, intensity, "binary")
        elif kind == "ply":
            write_ply(path, stored, intensity=intensity)
        else:
            np.save(path, np.column_stack([stored, intensity]))
    write_tum(directory / "poses.tum", cloud_stamps, gt)
    return {"stamps": cloud_stamps, "gt": gt, "clouds": clouds, "intensity": intensities}


@pytest.mark.parametrize("kind", ["pcd", "ply", "npy"])
def test_convert_frames_with_poses_as_odometry(tmp_path: Path, kind: str) -> None:
    data = make_capture(tmp_path / "capture", kind)
    out = tmp_path / "capture.mcap"
    assert cli.main(["convert-frames", str(tmp_path / "capture"), "--out", str(out), "-q"]) == 0
    with open_bag(out) as bag:
        clouds = [r.message for r in bag.messages(topics=["/points"])]
        odoms = [r.message for r in bag.messages(topics=["/odom"])]
    assert len(clouds) == len(odoms) == 12
    for k, msg in enumerate(clouds):   # frame_10 and frame_11 come last: natural order
        assert stamp_ns_from_header(msg.header) == data["stamps"][k]
        assert msg.header.frame_id == "lidar"
        np.testing.assert_allclose(read_xyz(msg), data["clouds"][k], atol=1e-6)
        np.testing.assert_array_equal(read_points(msg)["intensity"], data["intensity"][k])
        np.testing.assert_allclose(T_from_odometry(odoms[k]), data["gt"][k], atol=1e-8)
    assert not (tmp_path / "capture_gt.tum").exists(), "the poses are the odometry here, not a ground truth"


def test_convert_frames_world_frame_kitti_poses_and_drift(tmp_path: Path) -> None:
    data = make_capture(tmp_path / "cap", "npy", frames=5, world_frame=True)
    (tmp_path / "cap" / "poses.tum").unlink()
    kitti = tmp_path / "poses_kitti.txt"
    kitti.write_text("\n".join(" ".join(f"{v:.15e}" for v in T[:3].reshape(-1)) for T in data["gt"]))
    out = tmp_path / "w.mcap"
    assert cli.main(["convert-frames", str(tmp_path / "cap"), "--poses", str(kitti), "--frames-in", "world",
                     "--rate", "5", "--start-time", "10", "--odometry", "gt+drift", "--out", str(out), "-q"]) == 0
    with open_bag(out) as bag:
        records = list(bag.messages(topics=["/points"]))
        odoms = [T_from_odometry(r.message) for r in bag.messages(topics=["/odom"])]
    assert [r.stamp_ns for r in records] == [10_000_000_000 + k * 200_000_000 for k in range(5)]
    for k, record in enumerate(records):   # back in the sensor frame
        np.testing.assert_allclose(read_xyz(record.message), data["clouds"][k], atol=1e-4)
    np.testing.assert_allclose(odoms[0], data["gt"][0], atol=1e-9)
    assert np.linalg.norm(odoms[-1][:3, 3] - data["gt"][-1][:3, 3]) > 1e-6
    stamps, gt = read_tum(tmp_path / "w_gt.tum")
    np.testing.assert_allclose(gt, data["gt"], atol=1e-8)


def test_converted_capture_refines(tmp_path: Path) -> None:
    make_capture(tmp_path / "c", "npy")
    bag = tmp_path / "c.mcap"
    assert cli.main(["convert-frames", str(tmp_path / "c"), "--out", str(bag), "-q"]) == 0
    out = tmp_path / "r.mcap"
    assert cli.main(["refine-bag", str(bag), "--out", str(out), "--backend", "passthrough", "-q"]) == 0
    stamps, poses = read_tum(tmp_path / "r_trajectory.tum")
    assert len(stamps) >= 10


@pytest.mark.parametrize("case", ["mixed", "count", "no_poses", "empty"])
def test_convert_frames_errors(tmp_path: Path, case: str) -> None:
    directory = tmp_path / "d"
    make_capture(directory, "npy", frames=3)
    expected = {"mixed": "mixes .npy, .ply files", "count": "3 poses for 4 frames",
                "no_poses": "no poses file", "empty": "holds no"}[case]
    if case == "mixed":
        write_ply(directory / "extra.ply", np.zeros((3, 3), np.float32))
    elif case == "count":
        np.save(directory / "frame_3.npy", np.zeros((5, 3)))
    elif case == "no_poses":
        (directory / "poses.tum").unlink()
    else:
        for p in directory.glob("*.npy"):
            p.unlink()
    out = tmp_path / "o.mcap"
    done = subprocess.run([sys.executable, "-m", "dsmnet_ros.tools.cli", "convert-frames", str(directory),
                           "--out", str(out), "-q"], env=ros_env(), capture_output=True, text=True, timeout=60)
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2
    assert len(lines) == 1 and expected in lines[0], done.stderr
    assert not out.exists()
