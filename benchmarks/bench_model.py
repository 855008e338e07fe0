"""Speed of one DSMNet PCR+PCS cycle (T = 1, forward only) over a window of 5 frames x 2048
points, on this CPU. Prints the median of several runs with a per-stage breakdown and writes
docs/bench_model.md and docs/bench_model.json.

    python benchmarks/bench_model.py [--runs 7] [--threads 1] [--weights PATH]

Frames: 2048 surface points of a procedural object (dsmnet_ros.sim.objects, EVAL seed), each
seen with 1.5 cm noise and a small pose perturbation, so RANSAC and the refinement do real work.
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


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=7)
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--weights", default=None)
    parser.add_argument("--no-write", action="store_true")
    args = parser.parse_args()
    weights = args.weights or (str(SHIPPED_WEIGHTS) if SHIPPED_WEIGHTS.is_file() else None)
    points, poses = make_window()
    results = {}
    for threads in args.threads:
        if weights:
            model = DSMNetInference.from_weights(weights, iterations=1, num_threads=threads)
        else:
            torch.manual_seed(0)
            model = DSMNetInference(DSMNet(), iterations=1, num_threads=threads)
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
        atomic_write_text(DOCS / "bench_model.md", "\n".join(lines))
        atomic_write_text(DOCS / "bench_model.json", json.dumps({"meta": meta, "median_s": results}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
