"""Benchmark the map's voxel insert: the sort-based ``pipeline.map_fusion.VoxelMap`` against the
hash map ``geometry.voxels.VoxelHashMap``, side by side, at 0.1M, 1M and 2M voxels (not a test).

Each map is first filled to the size with the voxels of a two-layer terrain (0.1 m voxels,
inserted row after row, 200k at a time). Then ``--repeats`` windows of 20k points are inserted
one after the other, each half on a 20 x 20 m patch of the terrain at a seeded place (voxels
already in the map) and half on a fresh 20 x 20 m patch beside it (new voxels), as a keyframe
overlaps the map; the figure is the median time of one window's insert. Both maps get the same windows. ``max_voxels`` is 4M (no eviction) except
in the "at the cap" row, where the hash map is bounded at the fill size so that every window
evicts as many voxels as it adds. The hash map's remove of a window and its read-out
(``points()``, on publish/save only) are timed too.

Usage::

    . launch_scripts/env.sh
    python benchmarks/bench_voxel_map.py [--repeats 7] [--sizes 100000 1000000 2000000] [--out docs/bench_voxel_map.md]
"""
from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import statistics
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from dsmnet_ros.geometry.voxels import VoxelHashMap  # noqa: E402
from dsmnet_ros.io.atomic import atomic_write_text  # noqa: E402
from dsmnet_ros.pipeline.map_fusion import VoxelMap  # noqa: E402

VOXEL_M = 0.1
WINDOW_POINTS = 20_000
LAYERS = 2
PATCH_M = 20.0


def block_points(n_voxels: int) -> tuple[np.ndarray, float]:
    """Centres of ``n_voxels`` voxels of a two-layer terrain (a ground-like surface), row after row
    as a drive would add them, and the terrain's side in metres."""
    side = int(np.ceil(np.sqrt(n_voxels / LAYERS)))
    i = np.arange(n_voxels)
    cells = np.stack([i // (side * LAYERS), (i // LAYERS) % side, i % LAYERS], axis=1)
    return (cells + 0.5) * VOXEL_M, side * VOXEL_M


def windows(side_m: float, repeats: int, seed: int = 0) -> list[np.ndarray]:
    """Windows of WINDOW_POINTS points: half on a PATCH_M square of the terrain (seeded place),
    half on a PATCH_M square beyond it, a new one each window."""
    rng = np.random.default_rng(seed)
    out = []
    height = LAYERS * VOXEL_M
    for r in range(repeats):
        x0, y0 = rng.uniform(0, max(side_m - PATCH_M, 0.0), 2)
        old = rng.uniform([x0, y0, 0], [x0 + PATCH_M, y0 + PATCH_M, height], (WINDOW_POINTS // 2, 3))
        x1 = side_m + 1 + (PATCH_M + 1) * r
        fresh = rng.uniform([x1, 0, 0], [x1 + PATCH_M, PATCH_M, height], (WINDOW_POINTS // 2, 3))
        out.append(np.concatenate([old, fresh]))
    return out


def fill(voxel_map, points: np.ndarray) -> None:
    for start in range(0, len(points), 200_000):
        voxel_map.insert(points[start:start + 200_000])


def timed(fn, *args) -> float:
    """Wall time of one call, in seconds (and its thread CPU time into ``CPU_TIMES``)."""
    t, c = time.perf_counter(), time.thread_time()
    fn(*args)
    CPU_TIMES.append(time.thread_time() - c)
    return time.perf_counter() - t


CPU_TIMES: list[float] = []


def timed_many(fn, batches) -> tuple[list[float], list[float]]:
    """(wall ms, CPU ms) of ``fn(batch)`` for each batch."""
    CPU_TIMES.clear()
    wall = [1e3 * timed(fn, b) for b in batches]
    return wall, [1e3 * c for c in CPU_TIMES]


def bench_size(n_voxels: int, repeats: int) -> dict:
    points, side = block_points(n_voxels)
    batch = windows(side, repeats)
    row: dict = {"voxels": n_voxels}
    old = VoxelMap(VOXEL_M, 4_000_000)
    fill(old, points)
    row["old_insert_ms"], row["old_insert_cpu_ms"] = timed_many(old.insert, batch)
    row["old_voxels_after"] = len(old)
    del old
    # sized ahead for the fill and the timed windows, so no doubling falls inside them (growth is timed below)
    sized = 2 * (n_voxels + repeats * WINDOW_POINTS)
    new = VoxelHashMap(VOXEL_M, 4_000_000, initial_capacity=sized)
    fill(new, points)
    row["new_insert_ms"], row["new_insert_cpu_ms"] = timed_many(new.insert, batch)
    row["new_voxels_after"] = len(new)
    row["new_capacity"] = new.capacity
    row["new_nbytes_mb"] = new.nbytes / 1e6
    row["new_remove_ms"], row["new_remove_cpu_ms"] = timed_many(new.remove, batch)
    row["new_points_ms"] = 1e3 * timed(new.points)
    row["new_read_unsorted_ms"] = 1e3 * timed(functools.partial(new.read, by_key=False))
    del new
    capped = VoxelHashMap(VOXEL_M, n_voxels, initial_capacity=sized)
    fill(capped, points)
    row["capped_insert_ms"], row["capped_insert_cpu_ms"] = timed_many(capped.insert, windows(side, repeats, seed=1))
    row["capped_voxels"] = len(capped)
    row["capped_evicted"] = capped.evicted
    # growth: the doubling rehash that an unsized map pays once per doubling (here at the fill size)
    grower = VoxelHashMap(VOXEL_M, None)
    fill(grower, points[: n_voxels // 2 + 1])
    t0 = time.perf_counter()
    grower._rehash(grower.capacity * 2)
    row["rehash_ms"] = 1e3 * (time.perf_counter() - t0)
    row["rehash_voxels"] = len(grower)
    return row


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--sizes", type=int, nargs="+", default=[100_000, 1_000_000, 2_000_000])
    parser.add_argument("--out", default=str(REPO / "docs" / "bench_voxel_map.md"))
    args = parser.parse_args()
    rows = []
    for n in args.sizes:
        rows.append(bench_size(n, args.repeats))
        r = rows[-1]
        print(f"{n:>9,} voxels: old {statistics.median(r['old_insert_ms']):8.2f} ms  "
              f"new {statistics.median(r['new_insert_ms']):6.2f} ms  "
              f"at cap {statistics.median(r['capped_insert_ms']):6.2f} ms", flush=True)
    keys = ("old_insert_ms", "new_insert_ms", "capped_insert_ms", "new_remove_ms")
    med = {key: [statistics.median(r[key]) for r in rows] for key in keys}
    cpu = {key: [statistics.median(r[key.replace("_ms", "_cpu_ms")]) for r in rows] for key in keys}
    lines = [
        "# Voxel map insert: sort-based VoxelMap vs VoxelHashMap",
        "",
        f"`python benchmarks/bench_voxel_map.py --repeats {args.repeats}` on {platform.machine()}, "
        f"{os.cpu_count()} CPUs shared with other jobs (load average {os.getloadavg()[0]:.1f} at the end), "
        f"numpy {np.__version__}, {datetime.now(UTC).strftime('%Y-%m-%d %H:%M UTC')}.",
        "",
        f"Median of {args.repeats} windows of {WINDOW_POINTS:,} points (half on a 20 x 20 m patch of voxels already "
        "in the map, half on a new patch), 0.1 m voxels. Each cell: wall time, and in brackets the thread's CPU "
        "time, which other jobs on the machine inflate less. The new maps are built with "
        "`initial_capacity=2 * (voxels + windows x 20k)`, so that the timed windows measure the steady state; "
        "the cost of growing is given below.",
        "",
        "| voxels in the map | old `VoxelMap.insert` | new `VoxelHashMap.insert` | new, at its `max_voxels` cap "
        "(evicting) | new `remove` | new `points()` (sorted) / `read(by_key=False)` | new memory (table slots, "
        "`nbytes`) |",
        "|---|---|---|---|---|---|---|",
    ]
    for i, r in enumerate(rows):
        cells = [f"{med[k][i]:.2f} ms ({cpu[k][i]:.2f})" for k in keys]
        lines.append(f"| {r['voxels']:,} | " + " | ".join(cells)
                     + f" | {r['new_points_ms']:.0f} / {r['new_read_unsorted_ms']:.0f} ms | "
                       f"{r['new_capacity']:,}, {r['new_nbytes_mb']:.0f} MB |")
    worst = max(max(r["new_insert_ms"]) for r in rows)
    lines += [
        "",
        "Ratio {} / {} voxels (wall): old {:.1f}x, new {:.2f}x, new at the cap {:.2f}x (issue 13 target: <= 5 ms "
        "at every size, ratio <= 1.5).".format(
            f"{rows[-1]['voxels']:,}", f"{rows[0]['voxels']:,}", med["old_insert_ms"][-1] / med["old_insert_ms"][0],
            med["new_insert_ms"][-1] / med["new_insert_ms"][0],
            med["capped_insert_ms"][-1] / med["capped_insert_ms"][0]),
        "",
        f"Worst single window of the new map: {worst:.1f} ms. "
        "A map that is not sized ahead doubles its table when half full, a rehash of every voxel: "
        + ", ".join(f"{r['rehash_ms']:.0f} ms at {r['rehash_voxels']:,} voxels" for r in rows)
        + ". It happens once per doubling (log2 of the final size times in a run); "
          "`VoxelHashMap(..., initial_capacity=4 * max_voxels)` sizes the table up front so that it never doubles. "
          "At the cap, tombstones left by evictions trigger a same-size rehash now and then (one window in 150, "
          "0.3 s, in a separate run of 150 windows at a 2M cap with the default capacity).",
        "",
    ]
    text = "\n".join(lines)
    print(text)
    out = Path(args.out)
    atomic_write_text(out, text)
    atomic_write_text(out.with_suffix(".json"), json.dumps({"command": f"python benchmarks/bench_voxel_map.py "
                                                             f"--repeats {args.repeats}", "rows": rows}, indent=1)
                      + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
