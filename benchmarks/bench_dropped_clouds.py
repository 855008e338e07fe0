"""The refiner offline on the revisiting street drive with clouds dropped, as a node that falls
behind its input drops them (a script, not a test).

The long run (``bench_long_run.py``) showed the node's trajectory far worse than ``refine-bag``'s
on the same stream once its worker fell behind at 10 Hz and dropped clouds: the keyframes then
come irregularly. This script reproduces that without a node and without timing: the street drive
of ``street_drive.py`` (KISS-ICP odometry, laps streamed one after another) through
:class:`~dsmnet_ros.pipeline.session.RefinerSession`, every odometry message kept and each cloud
dropped with probability ``--drop`` (seeded), or in bursts (``--burst N``: the first N clouds of
every 50). It reports the ATE of the input and of the refined keyframe poses against the
simulator's truth, over all and lap by lap, and whether the graph refuted a drift-free input
(``graph.drift_refuted``).

    . launch_scripts/env.sh && python benchmarks/bench_dropped_clouds.py --out docs/bench_dropped_clouds
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))
sys.path.insert(0, str(REPO))

from street_drive import load_drive  # noqa: E402


def run(laps: int, drop: float, burst: int, seed: int, params: dict[str, object]) -> dict[str, object]:
    """One offline run; returns its figures."""
    from dsmnet_ros.config import RefinerConfig, apply_flat
    from dsmnet_ros.pipeline.records import CloudRecord, OdometryRecord
    from dsmnet_ros.pipeline.session import RefinerSession

    config = RefinerConfig()
    config.profile = "vehicle"
    config.backend.name = "gicp"
    apply_flat(config, params)
    session = RefinerSession(config.validate())
    drive = load_drive()
    D = drive.lap_motion()
    rng = np.random.default_rng(seed)
    dropped = 0
    t0 = time.perf_counter()
    for k in range(laps * drive.n):
        stamp, cloud, T = drive.frame(k, D)
        session.add_odometry(OdometryRecord(stamp, T, frame_id="odom", child_frame_id="velodyne"))
        # the first lap's first 50 clouds are never dropped in bursts: the graph's start
        if rng.random() < drop or (burst and k >= 50 and k % 50 < burst):
            dropped += 1
            continue
        session.add_cloud(CloudRecord(stamp, cloud, frame_id="velodyne"))
    session.flush()
    wall_s = time.perf_counter() - t0
    stamps, refined = session.trajectory()
    c = session.counters()
    return {"drop": drop, "burst": burst, "seed": seed, "clouds": laps * drive.n, "dropped": dropped,
            **drive.score_trajectory(stamps, refined, D),
            "loop_closures": c.loop_closures, "drift_refuted": c.drift_refuted, "wall_s": round(wall_s, 1)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--laps", type=int, default=3)
    parser.add_argument("--cases", nargs="*", default=["0:0:0", "0.3:0:0", "0.3:0:1", "0.5:0:0", "0:10:0"],
                        help="DROP:BURST:SEED per run (drop probability, burst length per 50 clouds, seed)")
    parser.add_argument("--param", action="append", default=[], help="name=value (JSON value), e.g. "
                        "graph.anchor_white_refute_loops=0")
    parser.add_argument("--out", default="/tmp/bench_dropped_clouds", help="path stem for .md/.json")
    args = parser.parse_args()
    from dsmnet_ros.io.atomic import atomic_write_text
    from dsmnet_ros.threads import limit_blas_threads

    limit_blas_threads()
    params: dict[str, object] = {"keyframes.min_translation_m": 2.0}
    for item in args.param:
        name, _, value = item.partition("=")
        if not value:
            parser.error(f"--param {item!r}: expected name=value")
        params[name] = json.loads(value)
    rows = []
    for case in args.cases:
        try:
            drop, burst, seed = case.split(":")
            row = run(args.laps, float(drop), int(burst), int(seed), params)
        except ValueError as err:
            parser.error(f"case {case!r}: expected DROP:BURST:SEED ({err})")
        rows.append(row)
        print(json.dumps(row), flush=True)
    command = "python benchmarks/bench_dropped_clouds.py " + " ".join(sys.argv[1:])
    lines = ["# The street drive with clouds dropped (offline, RefinerSession)", "",
             f"Command: `{command.strip()}` (after `. launch_scripts/env.sh`); {args.laps} laps of the street drive "
             f"(benchmarks/street_drive.py: simulated VLP-16, KISS-ICP odometry), backend `gicp`, profile `vehicle`, "
             f"parameters {params}. ATE against the simulator's truth, no alignment.", "",
             "| drop | burst | seed | clouds dropped | keyframes | ATE input (m) | ATE refined (m) | per lap in / out (m) "
             "| loops | drift refuted |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        laps = ", ".join(f"{a} / {b}" for _, a, b in r["by_lap_input_refined_m"])
        lines.append(f"| {r['drop']} | {r['burst']} | {r['seed']} | {r['dropped']} of {r['clouds']} | {r['keyframes']} | "
                     f"{r['ate_input_m']} | {r['ate_refined_m']} | {laps} | {r['loop_closures']} | {r['drift_refuted']} |")
    out = Path(args.out)
    atomic_write_text(out.with_suffix(".md"), "\n".join(lines) + "\n")
    atomic_write_text(out.with_suffix(".json"), json.dumps({"command": command.strip(), "params": params,
                                                            "rows": rows}, indent=2) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
