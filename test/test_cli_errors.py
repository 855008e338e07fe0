"""Command-line errors: one line, exit status 2, and nothing of the user's replaced or left behind.

Real files in ``tmp_path``: bags written with the project's BagWriter, user folders holding a
"photo", read-only folders, broken YAML.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from ros_helpers import ros_env
from test_convert_frames import make_capture
from test_refine_bag import write_drive_bag

from dsmnet_ros.tools import cli


def _user_folder(path: Path) -> Path:
    path.mkdir()
    (path / "photo.jpg").write_bytes(b"\xff\xd8\xff\xe0 a photo")
    return path


def _one_line_error(capsys, *needles: str) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert "Traceback" not in err
    for needle in needles:
        assert needle in err, err
    return err


@pytest.fixture(scope="module")
def drive_bag(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("bag") / "drive.mcap"
    write_drive_bag(path, frames=8, points_per_frame=800)
    return path


def _refine(bag: Path, *args: str) -> int:
    return cli.main(["refine-bag", str(bag), "--backend", "passthrough", "-q", *args])


@pytest.mark.parametrize("option", ["--out", "--map", "--trajectory"])
def test_refine_bag_overwrite_never_replaces_a_user_folder(tmp_path, capsys, drive_bag, option):
    user = _user_folder(tmp_path / "holiday")
    args = {"--out": str(tmp_path / "refined.mcap"), "--map": str(tmp_path / "map.ply"),
            "--trajectory": str(tmp_path / "traj.tum")}
    args[option] = str(user)
    flat = [x for kv in args.items() for x in kv]
    assert _refine(drive_bag, *flat, "--overwrite") == 2
    _one_line_error(capsys, str(user), option, "refusing")
    assert (user / "photo.jpg").read_bytes().startswith(b"\xff\xd8")
    assert not any(p.name.endswith((".partial", ".staging")) for p in tmp_path.iterdir())


def test_refine_bag_overwrite_refuses_a_user_file_and_replaces_its_own(tmp_path, capsys, drive_bag):
    out, ply, tum = tmp_path / "bagdir", tmp_path / "map.ply", tmp_path / "traj.tum"
    args = ["--out", str(out), "--map", str(ply), "--trajectory", str(tum)]
    assert _refine(drive_bag, *args) == 0
    capsys.readouterr()
    assert (out / "metadata.yaml").is_file()
    # its own outputs are replaced
    assert _refine(drive_bag, *args, "--overwrite") == 0
    capsys.readouterr()
    # a user's text file given as --trajectory is not
    notes = tmp_path / "notes.txt"
    notes.write_text("my notes\n")
    assert _refine(drive_bag, "--out", str(out), "--map", str(ply), "--trajectory", str(notes), "--overwrite") == 2
    _one_line_error(capsys, str(notes), "--trajectory")
    assert notes.read_text() == "my notes\n"
    # a folder with a photo beside a bag's metadata.yaml is not a bag either
    (out / "photo.jpg").write_bytes(b"\xff\xd8")
    assert _refine(drive_bag, *args, "--overwrite") == 2
    _one_line_error(capsys, str(out), "--out")
    assert (out / "photo.jpg").is_file()


def test_convert_frames_overwrite_never_replaces_a_user_folder(tmp_path, capsys):
    make_capture(tmp_path / "capture", "npy", frames=4)
    user = _user_folder(tmp_path / "holiday")
    assert cli.main(["convert-frames", str(tmp_path / "capture"), "--out", str(user), "--overwrite", "-q"]) == 2
    _one_line_error(capsys, str(user), "refusing")
    assert (user / "photo.jpg").is_file()
    own = tmp_path / "frames.mcap"
    assert cli.main(["convert-frames", str(tmp_path / "capture"), "--out", str(own), "-q"]) == 0
    assert cli.main(["convert-frames", str(tmp_path / "capture"), "--out", str(own), "--overwrite", "-q"]) == 0


def test_simulate_overwrite_never_replaces_a_user_folder(tmp_path, capsys):
    user = _user_folder(tmp_path / "holiday")
    assert cli.main(["simulate", "vehicle", "--frames", "2", "--out", str(user), "--overwrite", "--quiet"]) == 2
    _one_line_error(capsys, str(user), "refusing")
    assert (user / "photo.jpg").is_file()


# ---- one line, exit status 2 -------------------------------------------------------------------

def test_converter_nan_poses_parent_file_and_extra_argument_are_one_line(tmp_path, capsys):
    make_capture(tmp_path / "capture", "npy", frames=4)
    poses = tmp_path / "capture" / "poses.tum"
    good = poses.read_text()
    lines = good.splitlines()
    cols = lines[2].split()
    cols[1] = "nan"
    lines[2] = " ".join(cols)
    poses.write_text("\n".join(lines) + "\n")
    assert cli.main(["convert-frames", str(tmp_path / "capture"), "--out", str(tmp_path / "a.mcap"), "-q"]) == 2
    _one_line_error(capsys, "poses.tum", "pose 3", "non-finite")
    poses.write_text(good)
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    assert cli.main(["convert-frames", str(tmp_path / "capture"), "--out", str(blocker / "o.mcap"), "-q"]) == 2
    _one_line_error(capsys, str(blocker))
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["convert-frames", str(tmp_path / "capture"), "surplus", "--out", str(tmp_path / "b.mcap")])
    assert exit_info.value.code == 2
    _one_line_error(capsys, "unrecognized arguments: surplus")
    assert not list(tmp_path.glob("*.mcap"))


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_read_only_output_folder_is_one_line(tmp_path, capsys):
    make_capture(tmp_path / "capture", "npy", frames=4)
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o555)
    try:
        assert cli.main(["convert-frames", str(tmp_path / "capture"), "--out", str(locked / "o.mcap"), "-q"]) == 2
        _one_line_error(capsys, str(locked), "not writable")
    finally:
        locked.chmod(0o755)


def test_refine_bag_that_produces_nothing_fails_naming_why(tmp_path, capsys):
    from test_refine_bag import TS, synthetic_drive

    from dsmnet_ros.io.bags import BagWriter
    from msgs_adapters import create_cloud_xyz32, header_from, odometry_from_T

    cloud_stamps, _, clouds, odom_stamps, odom = synthetic_drive(6, 0, 500)
    bag = tmp_path / "apart.mcap"
    shift = 3_600_000_000_000  # odometry an hour after the clouds: the streams never overlap
    with BagWriter(bag) as writer:
        writer.add_topic("/points", "sensor_msgs/msg/PointCloud2")
        writer.add_topic("/odom", "nav_msgs/msg/Odometry")
        for k, stamp in enumerate(cloud_stamps):
            header = header_from("lidar", int(stamp), TS.types["sensor_msgs/msg/PointCloud2"])
            writer.write("/points", int(stamp), create_cloud_xyz32(header, clouds[k],
                                                                   msg_cls=TS.types["sensor_msgs/msg/PointCloud2"]))
        for k, stamp in enumerate(odom_stamps):
            writer.write("/odom", int(stamp) + shift, odometry_from_T(
                odom[k], stamp_ns=int(stamp) + shift, frame_id="odom", child_frame_id="lidar",
                msg_cls=TS.types["nav_msgs/msg/Odometry"]))
    out = tmp_path / "refined.mcap"
    assert _refine(bag, "--out", str(out)) == 2
    _one_line_error(capsys, "produced nothing", "never overlap", "/points", "/odom")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["apart.mcap"]


# ---- signals leave no partial file ------------------------------------------------------------

@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGHUP])
def test_refine_bag_signal_leaves_no_partial_output(tmp_path, signum):
    bag = tmp_path / "long.mcap"
    write_drive_bag(bag, frames=30, points_per_frame=3000)
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    # gicp + a window per keyframe: slow enough (seconds) to be signalled while writing
    proc = subprocess.Popen([sys.executable, "-m", "dsmnet_ros.tools.cli", "refine-bag", str(bag),
                             "--out", str(out_dir / "refined"), "--backend", "gicp", "--set", "window.stride=1",
                             "--set", "keyframes.min_translation_m=0.0", "--copy-input", "-q"],
                            env=ros_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 60.0
    while time.monotonic() < deadline and proc.poll() is None:
        if any(p.name.endswith((".partial", ".staging")) for p in out_dir.iterdir()):
            break
        time.sleep(0.005)
    assert proc.poll() is None, proc.communicate()
    proc.send_signal(signum)  # the handlers are in place: the outputs are opened inside run()
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 128 + signum, err.decode()
    assert list(out_dir.iterdir()) == [], sorted(p.name for p in out_dir.iterdir())
    assert len(err.decode().strip().splitlines()) == 1 and "partial outputs removed" in err.decode()


# ---- the node's start-up errors ---------------------------------------------------------------

@pytest.mark.parametrize("case", ["missing_params_file", "broken_params_file", "extra_argument",
                                  "misspelled_parameter", "missing_weights", "corrupt_weights", "cuda_without_gpu",
                                  "bad_blas_threads"])
def test_refiner_start_errors_are_one_line_exit_2(tmp_path, case):
    from ros_helpers import refiner_executable

    if case == "cuda_without_gpu":
        import torch

        if torch.cuda.is_available():
            pytest.skip("this machine has a GPU")
    broken = tmp_path / "broken.yaml"
    broken.write_text("refiner:\n  ros__parameters: [window\n")
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"not a torch file" * 100)
    dsmnet = ["--ros-args", "-p", "backend.name:=dsmnet"]
    args = {"missing_params_file": ["--ros-args", "--params-file", str(tmp_path / "none.yaml")],
            "broken_params_file": ["--ros-args", "--params-file", str(broken)],
            "extra_argument": ["surplus"],
            "misspelled_parameter": ["--ros-args", "-p", "window.sise:=3"],
            "missing_weights": [*dsmnet, "-p", f"backend.dsmnet.weights:={tmp_path / 'none.pt'}"],
            "corrupt_weights": [*dsmnet, "-p", f"backend.dsmnet.weights:={corrupt}"],
            "cuda_without_gpu": [*dsmnet, "-p", "backend.dsmnet.device:=cuda"], "bad_blas_threads": []}[case]
    env = ros_env()
    if case == "bad_blas_threads":
        env["DSMNET_BLAS_THREADS"] = "two"
    done = subprocess.run([str(refiner_executable()), *args], env=env, capture_output=True, timeout=120)
    err = done.stderr.decode()
    assert done.returncode == 2, err
    lines = [line for line in err.splitlines() if line.strip() and "tf2_ros" not in line]
    assert len(lines) == 1 and "Traceback" not in err, err
    expected = {"missing_params_file": "does not exist", "broken_params_file": "not valid YAML",
                "extra_argument": "surplus", "misspelled_parameter": "did you mean 'window.size'",
                "missing_weights": "none.pt", "corrupt_weights": "corrupt.pt", "cuda_without_gpu": "cuda",
                "bad_blas_threads": "DSMNET_BLAS_THREADS='two'"}[case]
    assert expected in lines[0], err


# ---- typed errors out of io/ply and io/trajectory ---------------------------------------------

def test_ply_and_tum_writers_raise_typed_errors(tmp_path):
    import numpy as np

    from dsmnet_ros.errors import InputFileError, OutputFileError
    from dsmnet_ros.io.ply import read_ply, write_ply
    from dsmnet_ros.io.trajectory import write_tum

    with pytest.raises(OutputFileError, match="points must be"):
        write_ply(tmp_path / "a.ply", np.zeros((4, 2)))
    with pytest.raises(OutputFileError, match="field 'count'"):
        write_ply(tmp_path / "a.ply", np.zeros((4, 3)), count=np.zeros(3))
    poses = np.tile(np.eye(4), (2, 1, 1))
    with pytest.raises(OutputFileError, match="2 stamps for 1 poses"):
        write_tum(tmp_path / "a.tum", np.array([1, 2]), poses[:1])
    poses[1, 0, 3] = np.nan
    with pytest.raises(OutputFileError, match="non-finite"):
        write_tum(tmp_path / "a.tum", np.array([1, 2]), poses)
    # an empty trajectory (a node stopped before its first keyframe) is an empty file, not a crash
    empty = write_tum(tmp_path / "empty.tum", np.zeros(0, dtype=np.int64), np.zeros((0, 4, 4)))
    assert empty.read_text() == ""
    (tmp_path / "b.ply").write_text("ply\nformat ascii 1.0\nelement vertex many\nend_header\n")
    with pytest.raises(InputFileError, match="malformed PLY"):
        read_ply(tmp_path / "b.ply")
    assert not list(tmp_path.glob("*.partial")) and not list(tmp_path.glob(".*partial"))


def test_unknown_subcommand_is_one_line(capsys):
    assert cli.main(["refine-bagz", "x"]) == 2
    _one_line_error(capsys, "unknown command 'refine-bagz'", "refine-bag")
