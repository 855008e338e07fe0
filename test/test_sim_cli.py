"""`dsmnet simulate` end to end: hpmb / vehicle / trainset through the CLI entry point."""
from __future__ import annotations

import json

import numpy as np

from dsmnet_ros.io.bags import open_bag
from dsmnet_ros.tools.cli import main


def test_simulate_hpmb_writes_bag_ground_truth_and_metadata(tmp_path, capsys):
    out = tmp_path / "capture.mcap"
    rc = main(["simulate", "hpmb", "--object", "lamp", "--sensor", "xt32", "--odometry", "gicp", "--seed", "4",
               "--groups", "2", "--out", str(out)])
    assert rc == 0
    printed = capsys.readouterr()
    assert "wrote" in printed.out and "10 frames of xt32" in printed.out
    assert "odometry gicp: 10/10" in printed.err  # progress lines when stderr is not a terminal
    with open_bag(out) as bag:
        assert {t: s.count for t, s in bag.topics.items()} == {"/points": 10, "/odom": 10, "/gt/odom": 10}
    meta = json.loads((tmp_path / "capture_meta.json").read_text())
    assert meta["object"] == "lamp" and meta["sensor"]["name"] == "xt32" and meta["odometry"]["source"] == "gicp"
    assert meta["protocol"]["n_groups"] == 2 and meta["seed"] == 4
    for suffix in ("_gt_surface.ply", "_gt.tum", "_odom.tum"):
        assert (tmp_path / f"capture{suffix}").stat().st_size > 0
    # a second run refuses to overwrite, with a one-line error and exit status 2
    assert main(["simulate", "hpmb", "--groups", "1", "--out", str(out)]) == 2
    assert "exists already" in capsys.readouterr().err
    assert main(["simulate", "hpmb", "--groups", "1", "--out", str(out), "--overwrite", "--quiet"]) == 0


def test_simulate_with_a_user_mesh_and_sqlite3(tmp_path):
    import trimesh

    mesh_path = tmp_path / "part.stl"
    trimesh.creation.annulus(r_min=0.2, r_max=0.35, height=0.8).export(mesh_path)
    out = tmp_path / "bagdir"
    assert main(["simulate", "hpmb", "--mesh", str(mesh_path), "--groups", "1", "--storage", "sqlite3",
                 "--odometry", "gt+drift", "--out", str(out), "--quiet"]) == 0
    assert (out / "metadata.yaml").is_file() and list(out.glob("*.db3"))
    meta = json.loads((tmp_path / "bagdir_meta.json").read_text())
    assert meta["object"] == str(mesh_path) and meta["bag"]["storage"] == "sqlite3"


def test_simulate_errors_are_one_line(tmp_path, capsys):
    assert main(["simulate", "hpmb", "--mesh", str(tmp_path / "none.ply"), "--out", str(tmp_path / "x.mcap")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["simulate", "hpmb", "--groups", "0", "--out", str(tmp_path / "y.mcap")]) == 2
    assert "n_groups=0" in capsys.readouterr().err


def test_simulate_vehicle(tmp_path):
    out = tmp_path / "drive.mcap"
    assert main(["simulate", "vehicle", "--sensor", "vlp16", "--frames", "3", "--out", str(out), "--quiet"]) == 0
    meta = json.loads((tmp_path / "drive_meta.json").read_text())
    assert meta["kind"] == "vehicle" and meta["n_frames"] == 3 and meta["points_per_frame"]["min"] > 5000


def test_simulate_trainsets(tmp_path):
    assert main(["simulate", "trainset", "--kind", "registration", "--regime", "large", "--count", "5",
                 "--n-points", "128", "--out", str(tmp_path / "reg"), "--quiet"]) == 0
    pairs = np.load(tmp_path / "reg" / "pairs.npz")
    assert pairs["source"].shape == (5, 128, 3)
    assert json.loads((tmp_path / "reg" / "manifest.json").read_text())["args"]["regime"] == "large"
    assert main(["simulate", "trainset", "--kind", "sampling", "--count", "3", "--n-input", "256",
                 "--n-target", "128", "--split", "eval", "--out", str(tmp_path / "smp"), "--quiet"]) == 0
    sets = np.load(tmp_path / "smp" / "sampling.npz")
    assert sets["input"].shape == (3, 256, 3) and sets["target"].shape == (3, 128, 3)
    assert json.loads((tmp_path / "smp" / "manifest.json").read_text())["split"] == "eval"
