"""The README's main job, reduced: launch_scripts/demo.py against the installed refiner over DDS."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
from conftest import REPO
from ros_helpers import ros_env

from dsmnet_ros.eval.compare import fused_map, score_map
from dsmnet_ros.io.ply import read_ply
from dsmnet_ros.io.trajectory import read_tum


def _run_demo(out, *args, timeout_s: float = 420.0, results=None):
    cmd = [sys.executable, str(REPO / "launch_scripts" / "demo.py"), "--out", str(out), "--rate", "4",
           "--timeout", "300", *args]
    if results is not None:
        cmd += ["--results", str(results)]
    proc = subprocess.run(cmd, env=ros_env(), capture_output=True, text=True, timeout=timeout_s)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    for name in ("capture.mcap", "capture_gt_surface.ply", "demo_maps.png", "summary.json", "refiner.log",
                 "refined/map.ply", "refined/trajectory.tum"):
        assert (out / name).is_file(), name
    assert (out / "demo_maps.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    return proc, json.loads((out / "summary.json").read_text())


def test_demo_closes_the_loop_and_writes_its_files(tmp_path):
    """The default demo (at replay rate 4): a street block driven once around with drifting odometry,
    through the installed node with its default settings; the loop closes and the map sharpens."""
    out = tmp_path / "demo"
    results = tmp_path / "docs" / "RESULTS.md"
    proc, summary = _run_demo(out, results=results)
    raw, refined = summary["scores"]
    assert summary["backend"] == "gicp" and summary["params"].get("backend.name") is None  # the node's default
    assert summary["received"]["odometry"] == summary["capture"]["n_frames"] == 130
    assert summary["output_frame_ids"] == ["map"]
    assert int(summary["diagnostics"]["graph.loop_closures"]) >= 1, summary["diagnostics"]
    # the refined path is much closer to the truth, and the loop closes
    assert refined["ate_mm"] < 0.5 * raw["ate_mm"], summary["scores"]
    e2s = summary["end_to_start_m"]
    assert e2s[refined["label"]] < 0.2 * e2s[raw["label"]], e2s
    assert refined["fscore"] > raw["fscore"], summary["scores"]
    # the saved files read back and re-score to the printed figures
    stamps, poses = read_tum(out / "refined" / "trajectory.tum")
    assert np.all(np.isfinite(poses)) and len(stamps) == refined["n_poses"]
    gt = read_ply(out / "capture_gt_surface.ply")["points"]
    refined_points = read_ply(out / "refined" / "map.ply")["points"]
    gt_stamps, gt_poses = read_tum(out / "capture_gt.tum")
    again = score_map("refined", refined_points, gt, stamps, poses, gt_stamps, gt_poses, tau=0.10)
    assert abs(again.fscore - refined["fscore"]) < 1e-9
    assert "End-to-start error" in proc.stdout
    assert "<!-- demo:begin -->" in results.read_text() and (results.parent / "demo_maps.png").is_file()


def test_object_demo_never_harms(tmp_path):
    """--scene object: a 30-frame chair, KISS-ICP priors, DSMNet in the node (when its weights
    load). At object scale the graph keeps the poses where registrations cannot beat them."""
    proc, summary = _run_demo(tmp_path / "demo", "--scene", "object", timeout_s=300.0)
    raw, refined = summary["scores"]
    assert refined["fscore"] >= raw["fscore"] - 0.01, summary["scores"]
    assert refined["ate_mm"] <= 1.02 * raw["ate_mm"], summary["scores"]
    assert summary["received"]["odometry"] == summary["capture"]["n_frames"] == 30
    assert summary["backend"] == "dsmnet", summary["backend_choice"]
    assert "| raw (kiss odometry) |" in proc.stdout and "| refined (dsmnet) |" in proc.stdout


def test_fused_map_averages_per_voxel():
    points = [np.array([[0.001, 0.001, 0.001], [0.003, 0.003, 0.003], [1.0, 1.0, 1.0]])]
    fused = fused_map(points, np.eye(4)[None], voxel_size_m=0.01)
    assert len(fused) == 2
    assert np.any(np.all(np.isclose(fused, [0.002, 0.002, 0.002], atol=1e-6), axis=1))
