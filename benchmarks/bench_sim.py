"""Benchmark the LiDAR simulator, its odometry runners and the training-set generators (not a test).

Speed (medians over ``--repeats`` runs, after one warm-up):

* one VLP-16 frame of an object at 2 m, one HDL-64 frame of the street scene;
* a full 90-frame HPMB capture (quadruped, VLP-16) for each odometry source, and the small
  10-frame capture other engineers use in tests;
* registration pairs/s and sampling sets/s of the generators.

Accuracy of the odometry sources against ground truth (one run each, deterministic):
90-frame HPMB captures of four held-out objects (EVAL_SEEDS) with VLP-16 and XT32, and a
vehicle drive (HDL-64). E_t / E_R are per-frame translation / rotation errors (paper
definitions, no alignment: odometry starts from the true first pose); "final" is the last frame.

Usage::

    . launch_scripts/env.sh
    python benchmarks/bench_sim.py [--repeats 3] [--vehicle-frames 60] [--out docs/bench_sim.md]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from dsmnet_ros.geometry.se3 import pose_error  # noqa: E402
from dsmnet_ros.io.atomic import atomic_write_text  # noqa: E402
from dsmnet_ros.odometry import run_odometry  # noqa: E402
from dsmnet_ros.sim.capture import simulate_hpmb, simulate_vehicle  # noqa: E402
from dsmnet_ros.sim.datasets import generate_registration_set, generate_sampling_set  # noqa: E402
from dsmnet_ros.sim.objects import make_object  # noqa: E402
from dsmnet_ros.sim.raycast import RayScene, scan  # noqa: E402
from dsmnet_ros.sim.scenes import make_street_scene  # noqa: E402
from dsmnet_ros.sim.splits import EVAL_SEEDS  # noqa: E402
from dsmnet_ros.sim.trajectories import hpmb_viewpoint  # noqa: E402

OBJECTS = [("quadruped", EVAL_SEEDS[0]), ("chair", EVAL_SEEDS[1]), ("sofa", EVAL_SEEDS[2]), ("table", EVAL_SEEDS[3])]
SOURCES = ["gt+drift", "icp", "gicp", "kiss"]


def _median_s(fn, repeats: int) -> float:
    fn()  # warm-up (ray caches, BVH, imports)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def _errors(poses: np.ndarray, gt: np.ndarray) -> dict:
    e = np.array([pose_error(a, b) for a, b in zip(poses, gt)])
    ate = float(np.sqrt(np.mean(np.sum((poses[:, :3, 3] - gt[:, :3, 3]) ** 2, axis=1))))
    return {"mean_E_t_m": float(e[:, 1].mean()), "final_E_t_m": float(e[-1, 1]),
            "mean_E_R_deg": float(e[:, 0].mean()), "final_E_R_deg": float(e[-1, 0]), "ate_rmse_m": ate}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--vehicle-frames", type=int, default=60)
    parser.add_argument("--out", default=str(REPO / "docs" / "bench_sim.md"))
    args = parser.parse_args()
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass
    speed: dict[str, float] = {}
    rng = np.random.default_rng(0)
    quadruped = RayScene(make_object("quadruped", 0))
    view = hpmb_viewpoint(turn_deg=30.0, rail_offset_m=0.0, distance_m=2.0, sensor_height_m=0.35)
    speed["vlp16 frame, object at 2 m (ms)"] = 1e3 * _median_s(lambda: scan(quadruped, "vlp16", view, rng),
                                                               max(args.repeats, 5))
    street = make_street_scene(seed=0, length_m=60.0)
    street_scene = RayScene(street.mesh, street.reflectivity)
    T_street = np.eye(4)
    T_street[:3, 3] = [20.0, street.centreline_xy[30, 1], 1.73]
    speed["hdl64 frame, street (ms)"] = 1e3 * _median_s(
        lambda: scan(street_scene, "hdl64", T_street, rng, windowed=False), max(args.repeats, 5))
    speed["hpmb capture, 10 frames (n_groups=2), gt odometry (s)"] = _median_s(
        lambda: simulate_hpmb("quadruped", n_groups=2), args.repeats)
    for source in ["gt", *SOURCES]:
        speed[f"hpmb capture, 90 frames, odometry {source} (s)"] = _median_s(
            lambda s=source: simulate_hpmb("quadruped", odometry=s), args.repeats)
    with tempfile.TemporaryDirectory() as tmp:
        n_pairs, n_sets = 400, 60
        t = _median_s(lambda: generate_registration_set(Path(tmp) / "r", n_pairs=n_pairs), 1)
        speed["registration pairs per second (vlp16, 2048 points)"] = n_pairs / t
        t = _median_s(lambda: generate_sampling_set(Path(tmp) / "s", n_sets=n_sets), 1)
        speed["sampling sets per second (vlp16, 5 frames, 4096 -> 2048)"] = n_sets / t
        from dsmnet_ros.sim.bagout import write_capture

        capture = simulate_hpmb("quadruped")
        speed["write_capture, 90 frames, single MCAP (s)"] = _median_s(
            lambda: write_capture(capture, Path(tmp) / "c.mcap", overwrite=True), args.repeats)

    accuracy: list[dict] = []
    for sensor in ("vlp16", "xt32"):
        for name, seed in OBJECTS:
            capture = simulate_hpmb(name, sensor=sensor, seed=seed, odometry="gt")
            gt = capture.T_world_sensor_gt
            for source in SOURCES:
                if source == "gt+drift":
                    poses = simulate_hpmb(name, sensor=sensor, seed=seed, odometry=source).T_world_sensor_odom
                else:
                    poses = run_odometry(capture.frames_xyz(), capture.stamps_ns, source, initial=gt[0])
                accuracy.append({"capture": f"hpmb {name}#{seed}", "sensor": sensor, "source": source,
                                 **_errors(poses, gt)})
    vehicle = simulate_vehicle(sensor="hdl64", n_frames=args.vehicle_frames, seed=EVAL_SEEDS[0], gt_max_views=1)
    for source in SOURCES:
        if source == "gt+drift":
            poses = simulate_vehicle(sensor="hdl64", n_frames=args.vehicle_frames, seed=EVAL_SEEDS[0],
                                     odometry=source, gt_max_views=1).T_world_sensor_odom
            t_odom = float("nan")
        else:
            t = time.perf_counter()
            poses = run_odometry(vehicle.frames_xyz(), vehicle.stamps_ns, source, initial=vehicle.T_world_sensor_gt[0])
            t_odom = (time.perf_counter() - t) / args.vehicle_frames
        accuracy.append({"capture": f"vehicle#{EVAL_SEEDS[0]} ({args.vehicle_frames} frames)", "sensor": "hdl64",
                         "source": source, "ms_per_frame": 1e3 * t_odom, **_errors(poses, vehicle.T_world_sensor_gt)})

    machine = f"{platform.processor() or platform.machine()}, {os.cpu_count()} logical cores, load {os.getloadavg()[0]:.1f}"
    stamp = datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC")
    lines = [f"# Simulator benchmark ({stamp})", "",
             f"Produced by `python benchmarks/bench_sim.py --repeats {args.repeats} --vehicle-frames "
             f"{args.vehicle_frames}` on {machine} (shared machine: absolute times vary with load).", "",
             "## Speed (medians)", "", "| what | value |", "|---|---|"]
    lines += [f"| {k} | {v:.3g} |" for k, v in speed.items()]
    lines += ["", "## Odometry sources against ground truth", "",
              "| capture | sensor | source | mean E_t (m) | final E_t (m) | mean E_R (deg) | final E_R (deg) | ATE RMSE (m) |",
              "|---|---|---|---|---|---|---|---|"]
    for row in accuracy:
        lines.append(f"| {row['capture']} | {row['sensor']} | {row['source']} | {row['mean_E_t_m']:.3f} | "
                     f"{row['final_E_t_m']:.3f} | {row['mean_E_R_deg']:.2f} | {row['final_E_R_deg']:.2f} | "
                     f"{row['ate_rmse_m']:.3f} |")
    summary = {}
    for sensor in ("vlp16", "xt32"):
        for source in SOURCES:
            rows = [r for r in accuracy if r["sensor"] == sensor and r["source"] == source]
            summary[f"{sensor}/{source}"] = {k: float(np.mean([r[k] for r in rows]))
                                             for k in ("mean_E_t_m", "mean_E_R_deg", "ate_rmse_m")}
    lines += ["", "Mean over the four HPMB objects:", "",
              "| sensor/source | mean E_t (m) | mean E_R (deg) | ATE RMSE (m) |",
              "|---|---|---|---|"]
    lines += [f"| {k} | {v['mean_E_t_m']:.3f} | {v['mean_E_R_deg']:.2f} | {v['ate_rmse_m']:.3f} |" for k,
              v in summary.items()]
    text = "\n".join(lines) + "\n"
    out = Path(args.out)
    atomic_write_text(out, text)
    atomic_write_text(out.with_suffix(".json"), json.dumps(
        {"stamp": stamp, "machine": machine, "speed": speed, "accuracy": accuracy, "summary": summary},
                                                           indent=2) + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
