"""Command-line errors: one line, exit status 2, and nothing of the user's replaced or left behind.

Real files in ``tmp_path``: bags written with the project's BagWriter, user folders holding a
"photo", read-only folders, broken YAML.
"""
from __future__ import annotations

from pathlib import Path

import pytest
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
