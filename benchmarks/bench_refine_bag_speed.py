"""Offline speed of ``dsmnet refine-bag`` on the street drive, against real time (a script, not a test).

Writes laps of the street drive (``benchmarks/street_drive.py``: simulated VLP-16 around a city
block, KISS-ICP odometry, every cloud a keyframe with the vehicle profile) into an MCAP, then
times ``dsmnet refine-bag <bag> --profile vehicle --backend <name>`` end to end (process start,
reading, refining, writing the output bag, map and trajectory) for each backend, ``--repeats``
times. Real-time factor = recorded duration / wall time (>= 1: faster than the sensor).

    . launch_scripts/env.sh && python benchmarks/bench_refine_bag_speed.py --backends gicp dsmnet
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))
sys.path.insert(0, str(REPO))

from street_drive import PERIOD_NS, load_drive  # noqa: E402


def write_bag(path: Path, frames: int) -> float:
    """The first ``frames`` clouds of the looped drive as an MCAP (/points, /odom); duration in s."""
    from dsmnet_ros.sim.bagout import write_capture
    from dsmnet_ros.sim.capture import Capture
    from msgs_adapters import XYZIRT_DTYPE

    drive = load_drive()
    D = drive.lap_motion()
    stamps, points, poses = [], [], []
    for k in range(frames):
        stamp, cloud, T = drive.frame(k, D)
        structured = np.zeros(len(cloud), dtype=XYZIRT_DTYPE)
        structured["x"], structured["y"], structured["z"] = cloud[:, 0], cloud[:, 1], cloud[:, 2]
        stamps.append(stamp)
        points.append(structured)
        poses.append(T)
    poses = np.stack(poses)
    capture = Capture(np.array(stamps, dtype=np.int64), points, poses, poses,
                      np.zeros((1, 3), dtype=np.float32), {"sensor": "vlp16", "source": "street_drive"})
    write_capture(capture, path, overwrite=True)
    return frames * PERIOD_NS / 1e9


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--backends", nargs="+", default=["gicp", "dsmnet"])
    parser.add_argument("--frames", type=int, default=240, help="clouds in the bag (a lap is 200: the rest revisit)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", default=str(REPO / "docs" / "bench_refine_bag_speed"), help="path stem for .md/.json")
    args = parser.parse_args()
    from dsmnet_ros.io.atomic import atomic_write_text

    work = Path(tempfile.mkdtemp(prefix="bench_refine_bag_speed_"))
    bag = work / "drive.mcap"
    duration_s = write_bag(bag, args.frames)
    rows = []
    for backend in args.backends:
        walls, cpus = [], []
        for r in range(args.repeats):
            out = work / f"refined_{backend}_{r}.mcap"
            t0 = time.perf_counter()
            c0 = resource.getrusage(resource.RUSAGE_CHILDREN)
            proc = subprocess.run(["dsmnet", "refine-bag", str(bag), "--out", str(out), "--profile", "vehicle",
                                   "--backend", backend, "--overwrite", "-q"], capture_output=True, text=True)
            walls.append(time.perf_counter() - t0)
            c1 = resource.getrusage(resource.RUSAGE_CHILDREN)
            cpus.append((c1.ru_utime - c0.ru_utime) + (c1.ru_stime - c0.ru_stime))
            if proc.returncode != 0:
                print(proc.stdout[-2000:], proc.stderr[-2000:], file=sys.stderr)
                return 1
        wall, cpu = statistics.median(walls), statistics.median(cpus)
        rows.append({"backend": backend, "wall_s": [round(w, 2) for w in walls], "wall_median_s": round(wall, 2),
                     "cpu_s": [round(c, 2) for c in cpus], "cpu_median_s": round(cpu, 2),
                     "real_time_factor_wall": round(duration_s / wall, 3),
                     "real_time_factor_cpu": round(duration_s / cpu, 3)})
        print(json.dumps(rows[-1]), flush=True)
    shutil.rmtree(work, ignore_errors=True)
    targets = {"gicp": ">= 5x", "dsmnet": ">= 1x"}
    command = "python benchmarks/bench_refine_bag_speed.py " + " ".join(sys.argv[1:])
    lines = ["# refine-bag speed on the street drive", "",
             f"Command: `{command}` (after `. launch_scripts/env.sh`); a bag of {args.frames} clouds "
             f"({duration_s:.0f} s at 10 Hz, about {int(np.median([len(c) for c in load_drive().clouds]))} "
             "points each, simulated VLP-16 with KISS-ICP odometry), `--profile vehicle` (every cloud a keyframe, "
             f"K = 5, stride 2, the pose graph with loop closures), wall time of the whole command, median of "
             f"{args.repeats}; {os.cpu_count()} cores shared with other work (load {os.getloadavg()[0]:.1f}). "
             "CPU time is the command's user + system time (what it costs on one free core); on a loaded "
             "machine the wall time is longer.", "",
             "| backend | CPU time | real-time factor (CPU) | wall time | real-time factor (wall) | target |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['backend']} | {r['cpu_median_s']:.1f} s | {r['real_time_factor_cpu']:.2f}x | "
                     f"{r['wall_median_s']:.1f} s ({', '.join(f'{w:.1f}' for w in r['wall_s'])}) "
                     f"| {r['real_time_factor_wall']:.2f}x | {targets.get(r['backend'], 'report')} |")
    md = "\n".join(lines) + "\n"
    atomic_write_text(Path(args.out).with_suffix(".md"), md)
    atomic_write_text(Path(args.out).with_suffix(".json"), json.dumps(
        {"command": command, "frames": args.frames, "duration_s": duration_s, "rows": rows}, indent=2) + "\n")
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
