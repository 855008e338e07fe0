"""The README's main job, reduced: launch_scripts/demo.py against the installed refiner over DDS."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
from ros_helpers import ros_env

from dsmnet_ros.eval.compare import fused_map, score_map
from dsmnet_ros.io.ply import read_ply
from dsmnet_ros.io.trajectory import read_tum

from conftest import REPO


def test_reduced_demo_refines_the_map_and_writes_its_files(tmp_path):
    out = tmp_path / "demo"
    results = tmp_path / "docs" / "RESULTS.md"
    proc = subprocess.run(
        [sys.executable, str(REPO / "launch_scripts" / "demo.py"), "--out", str(out), "--rate", "4",
         "--timeout", "150", "--results", str(results)],
        env=ros_env(), capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    for name in ("capture.mcap", "capture_gt_surface.ply", "demo_maps.png", "summary.json", "refiner.log",
                 "refined/map.ply", "refined/trajectory.tum"):
        assert (out / name).is_file(), name
    assert (out / "demo_maps.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    summary = json.loads((out / "summary.json").read_text())
    raw, refined = summary["scores"]
    # refine, never harm: the node's map is the raw keyframes under the graph's poses, and at
    # object scale the graph keeps KISS-ICP's poses where registrations cannot beat them
    assert refined["fscore"] >= raw["fscore"] - 0.01, summary["scores"]
    assert refined["ate_mm"] <= 1.02 * raw["ate_mm"], summary["scores"]
    assert refined["E_R_deg"] <= 1.02 * raw["E_R_deg"], summary["scores"]
    assert summary["received"]["odometry"] == summary["capture"]["n_frames"] == 30
    assert summary["received"]["cloud"] >= 1 and summary["received"]["map"] >= 1
    assert summary["output_frame_ids"] == ["map"]
    # the defaults: KISS-ICP priors, and the shipped DSMNet weights picked by --backend auto
    assert summary["backend"] == "dsmnet", summary["backend_choice"]
    assert "| raw (kiss odometry) |" in proc.stdout and "| refined (dsmnet) |" in proc.stdout
    # the saved files read back and re-score to the printed figures
    stamps, poses = read_tum(out / "refined" / "trajectory.tum")
    assert len(stamps) == 30 and np.all(np.isfinite(poses))
    gt = read_ply(out / "capture_gt_surface.ply")["points"]
    refined_points = read_ply(out / "refined" / "map.ply")["points"]
    gt_stamps, gt_poses = read_tum(out / "capture_gt.tum")
    again = score_map("refined", refined_points, gt, stamps, poses, gt_stamps, gt_poses)
    assert abs(again.fscore - refined["fscore"]) < 1e-9
    assert "<!-- demo:begin -->" in results.read_text() and (results.parent / "demo_maps.png").is_file()


def test_fused_map_averages_per_voxel():
    points = [np.array([[0.001, 0.001, 0.001], [0.003, 0.003, 0.003], [1.0, 1.0, 1.0]])]
    fused = fused_map(points, np.eye(4)[None], voxel_size_m=0.01)
    assert len(fused) == 2
    assert np.any(np.all(np.isclose(fused, [0.002, 0.002, 0.002], atol=1e-6), axis=1))
