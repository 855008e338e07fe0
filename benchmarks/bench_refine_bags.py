"""Benchmark ``dsmnet refine-bags`` on the batch engine: 1 vs 2 workers, and its overhead (not a test).

The same ``--bags`` simulated HPMB captures (``--groups`` rail groups x 5 turntable steps each,
GICP odometry priors, objects and seeds cycled) are refined

* serially in this process with :func:`dsmnet_ros.tools.refine_bag.refine_bag` (the baseline; one
  warm-up bag first, so imports are not counted),
* with :func:`dsmnet_ros.tools.refine_bags.refine_bags` on a local Ray with 1 worker, then 2.

Per engine run: wall time of the batch (first submission to last result), Ray's start-up
(``ray.init``) apart, and the sum of the per-bag times measured inside the workers. The engine's
overhead per bag is ``(1-worker batch wall - sum of the per-bag times measured in the worker) /
bags`` (both from one run, so the machine's load cancels); ``(1-worker batch wall - serial wall)
/ bags`` is listed beside it. The speed-up is 1-worker wall over
2-worker wall. The batch outputs are checked byte for byte against the serial ones. Medians over
``--repeats``. Usage::

    . launch_scripts/env.sh
    python benchmarks/bench_refine_bags.py [--bags 8] [--groups 8] [--repeats 3] [--out docs/bench_refine_bags.md]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import shutil
import statistics
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def freeze_code(folder: Path) -> None:
    """Run this process and every Ray worker on a copy of the package taken now: the workers
    import it when they start, and a working tree that others edit meanwhile would give them
    other code than the serial baseline's (it did, before this)."""
    for name in ("dsmnet_ros", "msgs_adapters", "config"):
        shutil.copytree(REPO / name, folder / name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    sys.path.insert(0, str(folder))
    os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (str(folder), os.environ.get("PYTHONPATH")) if p)

OBJECTS = ("chair", "lamp", "quadruped", "bicycle")


_SPIN = ("import time\nt = time.perf_counter()\nx = 0\nfor i in range(8_000_000):\n    x += i\n"
         "print(time.perf_counter() - t)\n")


def cpu_capacity() -> float:
    """How many cores this machine gives two CPU-bound processes right now: 2 x (time of one
    pure-Python loop alone) / (time of the same loop with a twin beside it). 2.0 on two idle cores;
    about 1 or less when other jobs already keep both busy, and then no worker count helps."""
    import subprocess

    def spin(n: int) -> float:
        procs = [subprocess.Popen([sys.executable, "-c", _SPIN], stdout=subprocess.PIPE, text=True) for _ in range(n)]
        return max(float(p.communicate()[0]) for p in procs)

    return 2.0 * spin(1) / spin(2)


def make_bags(folder: Path, n_bags: int, n_groups: int) -> list[Path]:
    from dsmnet_ros.sim.bagout import write_capture
    from dsmnet_ros.sim.capture import simulate_hpmb

    paths = []
    for i in range(n_bags):
        name = OBJECTS[i % len(OBJECTS)]
        capture = simulate_hpmb(name, sensor="vlp16", seed=100 + i, odometry="gicp", n_groups=n_groups)
        path = folder / f"{i:02d}_{name}.mcap"
        write_capture(capture, path)
        paths.append(path)
    return paths


def serial_run(bags: list[Path], out: Path) -> tuple[float, list[float]]:
    from dsmnet_ros.tools.refine_bag import refine_bag

    walls = []
    t0 = time.perf_counter()
    for bag in bags:
        (out / bag.stem).mkdir(parents=True, exist_ok=True)
        walls.append(refine_bag(bag, out / bag.stem / "refined.mcap", overwrite=True).wall_s)
    return time.perf_counter() - t0, walls


def engine_run(pattern: str, out: Path, workers: int) -> dict:
    from dsmnet_ros.tools.refine_bags import refine_bags

    t0 = time.perf_counter()
    summary = refine_bags(pattern, out, workers=workers)
    end_to_end = time.perf_counter() - t0
    assert all(r.status == "ok" for r in summary.results), [r.error for r in summary.results]
    per_bag = [r.wall_s for r in summary.results]
    return {"workers": workers, "wall_s": summary.wall_s, "startup_s": summary.startup_s,
            "end_to_end_s": end_to_end, "sum_per_bag_s": sum(per_bag),
            "scheduling_per_bag_s": (summary.wall_s - sum(per_bag)) / len(per_bag)}


def differing_outputs(a: Path, b: Path, stems: list[str]) -> list[str]:
    names = ("refined.mcap", "refined_map.ply", "refined_trajectory.tum")
    return [f"{s}/{n}" for s in stems for n in names if (a / s / n).read_bytes() != (b / s / n).read_bytes()]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bags", type=int, default=8)
    parser.add_argument("--groups", type=int, default=8, help="rail groups per capture (5 frames each)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "bench_refine_bags.md")
    args = parser.parse_args()
    args.out = args.out.resolve()
    command = "python benchmarks/bench_refine_bags.py " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="bench_refine_bags_") as tmp:
        tmp_path = Path(tmp)
        freeze_code(tmp_path / "code")
        import dsmnet_ros
        from dsmnet_ros.io.atomic import atomic_write_text

        assert Path(dsmnet_ros.__file__).is_relative_to(tmp_path), dsmnet_ros.__file__
        os.chdir(tmp_path)  # Ray puts the driver's working directory on its workers' sys.path
        bag_dir = tmp_path / "bags"
        bag_dir.mkdir()
        t0 = time.perf_counter()
        bags = make_bags(bag_dir, args.bags, args.groups)
        print(f"simulated {len(bags)} bags in {time.perf_counter() - t0:.1f} s", flush=True)
        stems = [b.stem for b in bags]
        serial_run(bags[:1], tmp_path / "warmup")  # imports, first-call caches
        serial, engine = [], {1: [], 2: []}
        capacity = [cpu_capacity()]
        identical = True
        for repeat in range(args.repeats):
            wall, walls = serial_run(bags, tmp_path / f"serial{repeat}")
            serial.append({"wall_s": wall, "sum_per_bag_s": sum(walls)})
            print(f"serial: {wall:.1f} s", flush=True)
            for workers in (1, 2):
                out = tmp_path / f"engine{workers}_{repeat}"
                run = engine_run(str(bag_dir / "*.mcap"), out, workers)
                engine[workers].append(run)
                run["differing_outputs"] = differing_outputs(out, tmp_path / f"serial{repeat}", stems)
                identical &= not run["differing_outputs"]
                print(f"{workers} worker(s): {run['wall_s']:.1f} s + {run['startup_s']:.1f} s start-up", flush=True)
            capacity.append(cpu_capacity())
            print(f"cores available to two processes: {capacity[-1]:.2f}", flush=True)
        frames = 5 * args.groups
    med = statistics.median

    def m(rows: list[dict], key: str) -> float:
        return med([r[key] for r in rows])

    w1, w2 = m(engine[1], "wall_s"), m(engine[2], "wall_s")
    e1, e2 = m(engine[1], "end_to_end_s"), m(engine[2], "end_to_end_s")
    results = {
        "date_utc": datetime.now(UTC).strftime("%Y-%m-%d %H:%M"),
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, {platform.platform()}; Python "
                   f"{platform.python_version()}; load average before {load_before[0]:.2f}",
        "bags": args.bags, "frames_per_bag": frames, "repeats": args.repeats,
        "serial_wall_s": m(serial, "wall_s"),
        "workers_1": {k: m(engine[1], k) for k in engine[1][0] if k != "differing_outputs"},
        "workers_2": {k: m(engine[2], k) for k in engine[2][0] if k != "differing_outputs"},
        "speedup_2_over_1": w1 / w2, "speedup_2_over_1_end_to_end": e1 / e2,
        "speedup_2_over_1_per_repeat": [a["wall_s"] / b["wall_s"] for a, b in zip(engine[1], engine[2])],
        "speedup_2_over_1_best": min(r["wall_s"] for r in engine[1]) / min(r["wall_s"] for r in engine[2]),
        "overhead_per_bag_s": med([(e["wall_s"] - s["wall_s"]) / args.bags for e, s in zip(engine[1], serial)]),
        "scheduling_per_bag_s": m(engine[1], "scheduling_per_bag_s"),
        "identical_to_serial": identical,
        "cores_available_to_two_processes": capacity,
        "runs": {"serial": serial, "workers_1": engine[1], "workers_2": engine[2]},
    }
    r1, r2 = results["workers_1"], results["workers_2"]
    differ = sorted({f"{w} worker(s): {d}" for w in (1, 2) for run in engine[w] for d in run["differing_outputs"]})
    differ_note = "" if identical else (" (" + "; ".join(differ) + "; the code changed under a run? "
                                        "workers import the working tree when they start)")
    text = f"""# refine-bags on the batch engine: 1 vs 2 workers

Written by `benchmarks/bench_refine_bags.py` (do not edit by hand). Medians of {args.repeats} runs.

- command: `. launch_scripts/env.sh && {command.strip()}`
- date (UTC): {results['date_utc']}
- machine: {results['machine']}; shared with other jobs, so expect spread
- bags: {args.bags} simulated HPMB captures (VLP-16, {frames} frames each, GICP priors, default refine-bag settings)
- engine: local Ray, one CPU per worker, `refine_bag` per bag exactly as `dsmnet refine-bag`;
  outputs byte-identical to the serial runs: **{'yes' if identical else 'NO'}**{differ_note}

| run | batch wall (s) | Ray start-up (s) | end to end (s) | sum of per-bag times (s) |
|---|---:|---:|---:|---:|
| serial, in process | {results['serial_wall_s']:.2f} | - | {results['serial_wall_s']:.2f} | {m(serial, 'sum_per_bag_s'):.2f} |
| engine, 1 worker | {r1['wall_s']:.2f} | {r1['startup_s']:.2f} | {r1['end_to_end_s']:.2f} | {r1['sum_per_bag_s']:.2f} |
| engine, 2 workers | {r2['wall_s']:.2f} | {r2['startup_s']:.2f} | {r2['end_to_end_s']:.2f} | {r2['sum_per_bag_s']:.2f} |

- cores this machine gave two CPU-bound processes (2 x one loop alone / the loop beside a twin),
  before and after each repeat: {', '.join(f'{c:.2f}' for c in capacity)} (2.0 = two idle cores)
- **speed-up, 2 workers over 1:** {results['speedup_2_over_1']:.2f}x on the median batch wall time
  ({results['speedup_2_over_1_best']:.2f}x best over best; per repeat
  {', '.join(f'{x:.2f}' for x in results['speedup_2_over_1_per_repeat'])}),
  {results['speedup_2_over_1_end_to_end']:.2f}x end to end (Ray start-up included). The per-bag
  times inside the workers add up to about twice the 1-worker ones whenever the cores above are
  near 1: the second worker then only shares the core the first one had.
- **engine overhead:** {results['scheduling_per_bag_s']:.3f} s per bag (1 worker: batch wall minus the
  time spent inside `refine_bag` and the ATE, both from the same run: scheduling, argument and
  result transfer), plus {r1['startup_s']:.1f} s of Ray start-up per run; against the serial
  in-process run the 1-worker batch differs by {results['overhead_per_bag_s']:+.3f} s per bag
  (that difference also holds the worker's first imports, and this machine's noise)
- end to end = `refine_bags(...)` as the CLI calls it: Ray start-up, the batch, shutdown,
  summary.json
"""
    atomic_write_text(args.out, text)
    atomic_write_text(args.out.with_suffix(".json"),
                      json.dumps({"command": f". launch_scripts/env.sh && {command.strip()}", **results},
                                 indent=2) + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
