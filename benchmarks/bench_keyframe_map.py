"""Benchmark the keyframe map's per-keyframe cost at 0.1M, 1M and 2M voxels (a script, not a test).

What a window costs the map in the refiner core (:class:`dsmnet_ros.pipeline.keyframe_map.KeyframeMap`):

- **fuse**: a new 20k-point keyframe goes in (``add_keyframe`` + ``update``: one insert);
- **re-fuse**: a keyframe whose optimised pose moved by 5 cm / 0.3 deg comes out at its old pose
  and goes in at its new one (``update``: one remove + one insert);

on a map already holding N voxels (a two-layer terrain, ``bench_voxel_map.block_points``; the
keyframe half on the mapped terrain, half beyond it), with the map as the core builds it
(``keyframe_map.make_voxel_map``: VoxelHashMap sized ahead) and, side by side, with the old
sort-based ``pipeline.map_fusion.VoxelMap`` in its place. Also the node's map read-out (what
``~/map`` and ``~/save_map`` now do once per publish period, not per window). Medians of
``--repeats`` keyframes; the machine is shared, so absolute figures vary with its load.

    . launch_scripts/env.sh && python benchmarks/bench_keyframe_map.py
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from bench_voxel_map import block_points, fill  # noqa: E402

from dsmnet_ros.geometry.se3 import exp_se3  # noqa: E402
from dsmnet_ros.io.atomic import atomic_write_text  # noqa: E402
from dsmnet_ros.pipeline.keyframe_map import KeyframeMap  # noqa: E402
from dsmnet_ros.pipeline.map_fusion import VoxelMap  # noqa: E402

VOXEL_M = 0.1
KEYFRAME_POINTS = 20_000
MAX_VOXELS = 4_000_000  # above every size measured: no eviction inside the timings


def keyframe_cloud(rng: np.random.Generator, side_m: float, r: int) -> np.ndarray:
    """A 20k-point sensor-frame cloud: half over the mapped terrain, half beyond it (pose: identity)."""
    x0, y0 = rng.uniform(0, max(side_m - 20.0, 0.0), 2)
    old = rng.uniform([x0, y0, 0], [x0 + 20, y0 + 20, 2 * VOXEL_M], (KEYFRAME_POINTS // 2, 3))
    x1 = side_m + 1 + 21 * r
    fresh = rng.uniform([x1, 0, 0], [x1 + 20, 20, 2 * VOXEL_M], (KEYFRAME_POINTS // 2, 3))
    return np.concatenate([old, fresh]).astype(np.float32)


def bench(n_voxels: int, repeats: int, which: str) -> dict:
    points, side = block_points(n_voxels)
    kmap = KeyframeMap(VOXEL_M, MAX_VOXELS, refuse_translation_m=0.02, refuse_rotation_deg=0.2)
    if which == "old":
        kmap.voxels = VoxelMap(VOXEL_M, MAX_VOXELS)
    else:  # sized ahead as for a bounded map, so that no doubling falls inside the timings
        from dsmnet_ros.geometry.voxels import VoxelHashMap

        kmap.voxels = VoxelHashMap(VOXEL_M, MAX_VOXELS, initial_capacity=2 * (n_voxels + 2 * repeats * KEYFRAME_POINTS))
    fill(kmap.voxels, points)
    rng = np.random.default_rng(0)
    fuse, refuse, fuse_cpu, refuse_cpu = [], [], [], []
    poses = []
    for r in range(repeats):
        kmap.add_keyframe(keyframe_cloud(rng, side, r))
        poses.append(np.eye(4))
        t0, c0 = time.perf_counter(), time.thread_time()
        kmap.update(np.stack(poses))
        fuse.append(1e3 * (time.perf_counter() - t0))
        fuse_cpu.append(1e3 * (time.thread_time() - c0))
    for r in range(repeats):
        poses[r] = exp_se3(np.array([0.0, 0.0, np.radians(0.3), 0.05, 0.0, 0.0])) @ poses[r]
        t0, c0 = time.perf_counter(), time.thread_time()
        assert kmap.update(np.stack(poses)) == 1
        refuse.append(1e3 * (time.perf_counter() - t0))
        refuse_cpu.append(1e3 * (time.thread_time() - c0))
    t0 = time.perf_counter()
    kmap.voxels.points(), kmap.voxels.counts()
    readout = 1e3 * (time.perf_counter() - t0)
    return {"voxels": n_voxels, "map": which, "fuse_ms": round(statistics.median(fuse), 2),
            "refuse_ms": round(statistics.median(refuse), 2), "fuse_cpu_ms": round(statistics.median(fuse_cpu), 2),
            "refuse_cpu_ms": round(statistics.median(refuse_cpu), 2), "readout_ms": round(readout, 1),
            "voxels_after": len(kmap)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=9)
    parser.add_argument("--sizes", type=int, nargs="+", default=[100_000, 1_000_000, 2_000_000])
    parser.add_argument("--runs", type=int, default=3, help="whole runs; the table gives the median of their medians")
    parser.add_argument("--no-old", action="store_true", help="skip the old sort-based map")
    parser.add_argument("--out", default=str(REPO / "docs" / "bench_keyframe_map"), help="path stem for .md/.json")
    args = parser.parse_args()
    from dsmnet_ros.threads import limit_blas_threads

    limit_blas_threads()  # as the refiner and dsmnet entry points do
    rows = []
    for n in args.sizes:
        for which in ("new",) if args.no_old else ("new", "old"):
            runs = [bench(n, args.repeats, which) for _ in range(args.runs)]
            row = dict(runs[0])
            for key in ("fuse_ms", "refuse_ms", "fuse_cpu_ms", "refuse_cpu_ms", "readout_ms"):
                row[key] = round(statistics.median(r[key] for r in runs), 2)
            rows.append(row)
            print(json.dumps(row), flush=True)
    new = {r["voxels"]: r for r in rows if r["map"] == "new"}
    old = {r["voxels"]: r for r in rows if r["map"] == "old"}
    lo, hi = min(new), max(new)
    command = "python benchmarks/bench_keyframe_map.py " + " ".join(sys.argv[1:])
    lines = ["# Keyframe map: cost per keyframe against the size of the map", "",
             f"Command: `{command}` (after `. launch_scripts/env.sh`); {KEYFRAME_POINTS}-point keyframes, "
             f"{VOXEL_M} m voxels, median of {args.repeats} keyframes per run, median of {args.runs} runs; "
             f"{os.cpu_count()} cores shared with other work (load {os.getloadavg()[0]:.1f} at the end).", "",
             "Wall time (thread CPU time in brackets: less sensitive to the other work on the machine):", "",
             "| voxels in the map | fuse a keyframe (VoxelHashMap) | re-fuse a moved keyframe (VoxelHashMap) "
             "| fuse, old VoxelMap | re-fuse, old VoxelMap | map read-out (sorted points + counts) |",
             "|---|---|---|---|---|---|"]
    for n in sorted(new):
        o = old.get(n, {})
        lines.append(f"| {n:,} | {new[n]['fuse_ms']:.2f} ms ({new[n]['fuse_cpu_ms']:.2f}) | {new[n]['refuse_ms']:.2f} ms "
                     f"({new[n]['refuse_cpu_ms']:.2f}) | {o.get('fuse_ms', '-')} ms ({o.get('fuse_cpu_ms', '-')}) | "
                     f"{o.get('refuse_ms', '-')} ms ({o.get('refuse_cpu_ms', '-')}) | {new[n]['readout_ms']:.0f} ms |")
    ratio_fuse = new[hi]["fuse_ms"] / new[lo]["fuse_ms"]
    ratio_refuse = new[hi]["refuse_ms"] / new[lo]["refuse_ms"]
    lines += ["", f"Ratio {hi:,} / {lo:,} voxels: fuse {ratio_fuse:.2f}, re-fuse {ratio_refuse:.2f} "
              "(target: <= 5 ms and a ratio <= 1.5).", "",
              "The read-out is what the node pays once per `map.publish_period_s` when the map changed "
              "(and on `~/save_map`), no longer after every window.", ""]
    md = "\n".join(lines)
    atomic_write_text(Path(args.out).with_suffix(".md"), md)
    atomic_write_text(Path(args.out).with_suffix(".json"), json.dumps(
        {"command": command, "rows": rows, "ratio_fuse": ratio_fuse, "ratio_refuse": ratio_refuse}, indent=2) + "\n")
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
