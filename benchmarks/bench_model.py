"""Speed of one DSMNet PCR+PCS cycle (T = 1, forward only) over a window of 5 frames x 2048
points, on this CPU. Prints the median of several runs with a per-stage breakdown and writes
docs/bench_model.md and docs/bench_model.json.

    python benchmarks/bench_model.py [--runs 7] [--threads 1] [--weights PATH]

Frames: 2048 surface points of a procedural object (dsmnet_ros.sim.objects, EVAL seed), each
seen with 1.5 cm noise and a small pose perturbation, so RANSAC and the refinement do real work.

It also times one vehicle-scale window through ``make_backend('dsmnet')`` (the refiner's path):
5 keyframes 0.5 s apart of benchmarks/bench_node.py's 30k-point street-like stream, priors
perturbed by 1 deg / 10 cm (3 draws), with the backend defaults and with the pre-downsampling
switched off (max_frame_points 10^6, T = 2, 4096-point PCS patches: the behaviour before),
and reports the per-stage medians, the median pose errors against the stream's true poses and
the median distance of the refined points to the hall's analytic surfaces.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from dsmnet_ros.geometry.se3 import exp_se3, invert
from dsmnet_ros.io.atomic import atomic_write_text
from dsmnet_ros.model.inference import DSMNetInference
from dsmnet_ros.model.network import DSMNet
from dsmnet_ros.model.options import DsmnetOptions
from dsmnet_ros.model.weights import SHIPPED_WEIGHTS
from dsmnet_ros.sim.objects import make_object

DOCS = Path(__file__).resolve().parents[1] / "docs"


def make_window(n_frames: int = 5, n_points: int = 2048, seed: int = 0):
    rng = np.random.default_rng(seed)
    mesh = make_object("chair", 10_000)
    points_sensor, poses = [], []
    for k in range(n_frames):
        surface, _ = mesh.sample(n_points, return_index=True) if hasattr(mesh, "sample") else (None, None)
        world = np.asarray(surface) + rng.normal(0, 0.015, (n_points, 3))
        T_world_sensor = exp_se3(np.r_[rng.normal(0, 0.01, 3), [2.0 + 0.05 * k, 0.0, 0.5]])
        prior = exp_se3(np.r_[rng.normal(0, np.radians(1.0), 3), rng.normal(0, 0.02, 3)]) @ T_world_sensor
        inv = invert(T_world_sensor)
        points_sensor.append((world @ inv[:3, :3].T + inv[:3, 3]).astype(np.float32))
        poses.append(prior)
    return points_sensor, np.stack(poses)


def vehicle_windows(n_draws: int = 3):
    """K=5 keyframes of bench_node's stream (sensor-frame clouds (30000, 3)), true poses
    (5, 4, 4) and ``n_draws`` perturbed prior sets (frame 0 exact: the anchor)."""
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import bench_node  # noqa: E402  (a sibling script)

    clouds, poses = bench_node._frames(21)
    pick = [0, 5, 10, 15, 20]
    clouds, poses = [clouds[i] for i in pick], poses[pick]
    priors = []
    for draw in range(n_draws):
        rng = np.random.default_rng(100 + draw)
        prior = poses.copy()
        for k in range(1, len(pick)):
            xi = np.concatenate([rng.normal(0, np.radians(1.0), 3), rng.normal(0, 0.1, 3)])
            prior[k] = exp_se3(xi) @ poses[k]
        priors.append(prior)
    return clouds, poses, priors


def hall_distance(points_world: np.ndarray) -> np.ndarray:
    """(M, 3) world points -> (M,) distance to bench_node's hall (its walls, floor, ceiling and
    pillars, analytically)."""
    p = np.asarray(points_world, dtype=np.float64)
    walls = np.min(np.abs(np.stack([p[:, 0] + 15, p[:, 0] - 15, p[:, 1] + 8, p[:, 1] - 8,
                                    p[:, 2], p[:, 2] - 4], 1)), axis=1)
    centres = np.array([(x, y) for x in np.arange(-12.0, 13.0, 4.0) for y in (-4.0, 4.0)])
    pillars = np.abs(np.linalg.norm(p[:, None, :2] - centres[None], axis=2) - 0.3).min(1)
    return np.minimum(walls, pillars)


def bench_vehicle(runs: int, weights: str | None) -> dict[str, dict]:
    """Per-stage medians and pose errors of the dsmnet backend on a vehicle-scale window."""
    from dsmnet_ros.pipeline.backend import Window, make_backend

    clouds, truth, priors = vehicle_windows()
    variants = {"default (voxel <= 2048/frame, 512-point PCS patches, T = 1)": {},
                "no pre-downsampling (T = 2, before)": {"max_frame_points": 10 ** 6, "vehicle_iterations": 0,
                                                        "patch_points": 0}}
    out = {}
    for name, overrides in variants.items():
        backend = make_backend("dsmnet")
        backend.options.weights = weights or ""
        for key, value in overrides.items():
            setattr(backend.options, key, value)
        timings, e_t, e_r, surface = [], [], [], []
        for run in range(runs + 1):
            prior = priors[run % len(priors)]
            window = Window(stamps_ns=np.arange(5, dtype=np.int64), points_sensor=clouds, T_world_sensor=prior,
                            n_fixed=1)
            cpu0 = time.process_time()
            result = backend.refine(window)
            if run == 0:
                continue  # warm-up (weights load)
            t = {k: v for k, v in result.timings_s.items() if k != "load"}
            t["cpu_total"] = time.process_time() - cpu0
            timings.append(t)
            if run <= len(priors):
                surface.append(float(np.median(hall_distance(result.points_world))))
                for k in range(1, 5):
                    e_t.append(float(np.linalg.norm(result.T_world_sensor[k, :3, 3] - truth[k, :3, 3])))
                    R = result.T_world_sensor[k, :3, :3].T @ truth[k, :3, :3]
                    e_r.append(float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))))
        stages = sorted(timings[0])
        med = {s: statistics.median(t.get(s, 0.0) for t in timings) for s in stages}
        med["E_t_cm"] = 100 * statistics.median(e_t)
        med["E_R_deg"] = statistics.median(e_r)
        med["surface_cm"] = 100 * statistics.median(surface)
        med["output_points"] = int(len(result.points_world))
        out[name] = med
        print(f"vehicle {name}: " + ", ".join(f"{s} {v:.3f}" for s, v in med.items()))
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=7)
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--weights", default=None)
    parser.add_argument("--no-write", action="store_true")
    parser.add_argument("--no-vehicle", action="store_true", help="skip the vehicle-scale window")
    args = parser.parse_args()
    weights = args.weights or (str(SHIPPED_WEIGHTS) if SHIPPED_WEIGHTS.is_file() else None)
    points, poses = make_window()
    results = {}
    for threads in args.threads:
        if weights:
            model = DSMNetInference.from_weights(weights, iterations=1, num_threads=threads)
        else:
            torch.manual_seed(0)
            model = DSMNetInference(DSMNet(), DsmnetOptions(iterations=1, num_threads=threads))
        model.refine(points, poses, n_fixed=1)  # warm-up
        runs = []
        for _ in range(args.runs):
            cpu0 = time.process_time()
            timings = dict(model.refine(points, poses, n_fixed=1).timings_s)
            timings["cpu_total"] = time.process_time() - cpu0
            runs.append(timings)
        stages = sorted(runs[0])
        results[threads] = {s: statistics.median(r[s] for r in runs) for s in stages}
        print(f"threads={threads}: " + ", ".join(f"{s} {1000 * v:.0f} ms" for s, v in results[threads].items()))
    vehicle = {} if args.no_vehicle else bench_vehicle(max(args.runs, 3), args.weights)
    load = os.getloadavg()
    meta = {"window": "5 frames x 2048 points (chair, EVAL seed 10000)", "iterations": 1, "runs": args.runs,
            "weights": weights or "untrained default config", "cpu": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(), "load_average_1_5_15": [round(x, 2) for x in load],
            "torch": torch.__version__, "date_utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime())}
    if not args.no_write:
        lines = ["# DSMNet cycle speed (benchmarks/bench_model.py)", "",
                 f"One PCR+PCS cycle (T = 1), forward only, {meta['window']}, median of {args.runs} runs after a "
                 f"warm-up; {meta['cpu_count']} CPUs, load average {meta['load_average_1_5_15']} while measuring "
                 f"(the machine is shared), torch {meta['torch']}, {meta['date_utc']} UTC.", "",
                 "| torch threads | PCR (features, RANSAC, refinement) | maps (R, D, S) | PCS | total (wall) | "
                 "process CPU time |",
                 "|---|---|---|---|---|---|"]
        for threads, r in results.items():
            lines.append(f"| {threads} | {1000 * r['pcr']:.0f} ms | {1000 * r['maps']:.0f} ms | "
                         f"{1000 * r['pcs']:.0f} ms | {1000 * r['total']:.0f} ms | {1000 * r['cpu_total']:.0f} ms |")
        lines += ["", "Stage times are wall-clock medians; with other jobs on the machine the wall time exceeds "
                  "the process CPU time (for 1 thread, CPU time is the figure an idle core would give).", "",
                  "Command: `python benchmarks/bench_model.py`", ""]
        if vehicle:
            lines += ["## Vehicle-scale window (the refiner's dsmnet backend)", "",
                      "5 keyframes (0.5 s apart) of benchmarks/bench_node.py's 30k-point street-like stream, priors "
                      "perturbed by 1 deg / 10 cm (3 draws; median prior error 18.0 cm / 1.94 deg; n_fixed = 1, "
                      "4 frames to register), "
                      f"`make_backend('dsmnet')`, 1 thread, median of {max(args.runs, 3)} runs after a warm-up; "
                      "pose errors against the stream's true poses (frames 1-4); the raw scans lie 2 cm "
                      "(their noise) from the hall's analytic surfaces.", "",
                      "| variant | voxel | PCR | maps | PCS | total (wall) | process CPU | median E_t | median E_R | "
                      "refined points | their median distance to the hall |",
                      "|---|---|---|---|---|---|---|---|---|---|---|"]
            for name, r in vehicle.items():
                lines.append(f"| {name} | {1000 * r.get('voxel', 0.0):.0f} ms | {1000 * r['pcr']:.0f} ms | "
                             f"{1000 * r['maps']:.0f} ms | {1000 * r['pcs']:.0f} ms | {1000 * r['total']:.0f} ms | "
                             f"{1000 * r['cpu_total']:.0f} ms | {r['E_t_cm']:.1f} cm | {r['E_R_deg']:.2f} deg | "
                             f"{r['output_points']} | {r['surface_cm']:.1f} cm |")
            lines.append("")
        atomic_write_text(DOCS / "bench_model.md", "\n".join(lines))
        atomic_write_text(DOCS / "bench_model.json", json.dumps({"meta": meta, "median_s": results,
                                                                   "vehicle_window": vehicle}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
