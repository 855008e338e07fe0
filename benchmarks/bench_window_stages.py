"""Per-stage cost of the refiner core's graph path at street scale (a script, not a test).

Feeds the street drive of ``benchmarks/street_drive.py`` (simulated VLP-16, about 25k points per
cloud, KISS-ICP odometry; at 7 m/s every cloud is a keyframe with the vehicle profile, K = 5,
stride 2) through :class:`~dsmnet_ros.pipeline.core.RefinerCore` offline, one backend after the
other, and times each stage of every window, exclusive of the stages nested in it:

- ``intake``: a keyframe's preprocessing, graph and map bookkeeping (``_process`` less the window);
- ``backend``: ``backend.refine``;
- ``gate``: the registration factors' point-to-plane information and the quality gate;
- ``isam2``: ``PoseGraph.update`` (also the ones after loop closures);
- ``relocate``: the re-localisation test of each new keyframe, and its wide search when it
  fires (``_relocate_jumps``, with the iSAM2 update of a re-localisation);
- ``loops``: loop search, registration and verification (``_close_loops`` less its updates);
- ``map``: the keyframe map's fusion / re-fusion (``KeyframeMap.update``);
- ``surface``: the window surface's fusion;
- ``snapshot``: what the node reads per item (``core.trajectory()`` and the counters);
- ``other``: the rest of ``_run_window``.

Window latency at 10 Hz is then computed as a single worker would see it (clouds arrive every
100 ms; each waits for the previous items): p50 / p95. The timers only wrap methods: results are
those of an untimed run. Also writes KISS-ICP's per-frame cost on the same frames, and the ratio.

    . launch_scripts/env.sh && python benchmarks/bench_window_stages.py --backends gicp dsmnet
    python benchmarks/bench_window_stages.py --frames 100 --repeats 1 --out /tmp/stages   # quicker
"""
from __future__ import annotations

import argparse
import contextlib
import functools
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))
sys.path.insert(0, str(REPO))

from street_drive import load_drive  # noqa: E402

STAGES = ("intake", "backend", "gate", "isam2", "relocate", "loops", "map", "surface", "snapshot", "other")


class StageTimer:
    """Exclusive time per stage (a stage's time excludes the stages that run inside it), on the
    clock ``clock``: thread CPU time by default (everything here runs on this one thread: torch
    on 1 thread, small_gicp on 1), which the other work on a shared machine disturbs far less
    than wall time."""

    def __init__(self, clock=time.thread_time) -> None:
        self.clock = clock
        self.stack: list[list] = []  # [name, start, nested]
        self.totals: dict[str, float] = {}

    def reset(self) -> dict[str, float]:
        out, self.totals = self.totals, {}
        return out

    @contextlib.contextmanager
    def stage(self, name: str):
        frame = [name, self.clock(), 0.0]
        self.stack.append(frame)
        try:
            yield
        finally:
            self.stack.pop()
            elapsed = self.clock() - frame[1]
            self.totals[name] = self.totals.get(name, 0.0) + elapsed - frame[2]
            if self.stack:
                self.stack[-1][2] += elapsed

    def wrap(self, owner: type, method: str, name: str, *, skip_inside: str | None = None) -> None:
        original = getattr(owner, method)

        @functools.wraps(original)
        def timed(*args, **kwargs):
            if skip_inside is not None and self.stack and self.stack[-1][0] == skip_inside:
                return original(*args, **kwargs)
            with self.stage(name):
                return original(*args, **kwargs)

        setattr(owner, method, timed)


def run_backend(backend: str, drive, frames: int, timer: StageTimer, extra: dict[str, str]) -> dict:
    from dsmnet_ros.config import RefinerConfig
    from dsmnet_ros.pipeline.core import RefinerCore


    config = RefinerConfig()
    config.profile = "vehicle"
    config.backend.name = backend
    if extra:  # dotted keys as refine-bag --set takes them (backend options included)
        from dsmnet_ros.config import apply_flat

        apply_flat(config, {key: _parse_value(value) for key, value in extra.items()})
    core = RefinerCore(config.validate())
    D = drive.lap_motion()
    items = []  # per cloud: (service s, produced a window, stage seconds)
    for k in range(frames):
        stamp, cloud, T = drive.frame(k, D)
        timer.reset()
        t0, c0 = time.perf_counter(), time.thread_time()
        outputs = core.add_odometry(stamp, T)
        outputs += core.add_cloud(stamp, cloud)
        with timer.stage("snapshot"):
            core.counters.copy()
            core.trajectory()
        items.append((time.thread_time() - c0, len(outputs) > 0, timer.reset(), time.perf_counter() - t0))
    # a single worker on one free core, clouds every 100 ms (odometry rides along with its cloud):
    # service times are the items' CPU times (wall times, on this shared machine, in "wall_*")
    def latency(services: list[float]) -> list[float]:
        finish, out = 0.0, []
        for k, (service, (_, window, _, _)) in enumerate(zip(services, items)):
            finish = max(finish, 0.1 * k) + service
            if window:
                out.append(finish - 0.1 * k)
        return out

    latencies = latency([it[0] for it in items])
    wall_latencies = latency([it[3] for it in items])
    windows = [st for _, w, st, _ in items if w]
    per_stage = {s: [st.get(s, 0.0) for st in windows] for s in STAGES}
    window_s = [service for service, w, _, _ in items if w]
    window_wall_s = [wall for _, w, _, wall in items if w]
    stats = core.graph_stats
    return {
        "backend": backend, "frames": frames, "keyframes": core.counters.keyframes,
        "windows": core.counters.windows, "loop_closures": int(stats.loop_factors),
        "per_stage_ms_median": {s: round(1e3 * float(np.median(v)), 2) for s, v in per_stage.items()},
        "per_stage_ms_mean": {s: round(1e3 * float(np.mean(v)), 2) for s, v in per_stage.items()},
        "window_item_ms_p50": round(1e3 * float(np.median(window_s)), 1),
        "window_item_ms_p95": round(1e3 * float(np.percentile(window_s, 95)), 1),
        "latency_10hz_p50_s": round(float(np.median(latencies)), 3),
        "latency_10hz_p95_s": round(float(np.percentile(latencies, 95)), 3),
        "wall_window_item_ms_p50": round(1e3 * float(np.median(window_wall_s)), 1),
        "wall_latency_10hz_p50_s": round(float(np.median(wall_latencies)), 3),
        "wall_latency_10hz_p95_s": round(float(np.percentile(wall_latencies, 95)), 3),
        "total_s": round(sum(it[0] for it in items), 2),
        "wall_total_s": round(sum(it[3] for it in items), 2),
        "per_keyframe_ms": round(1e3 * sum(it[0] for it in items) / max(core.counters.keyframes, 1), 1),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--backends", nargs="+", default=["gicp", "dsmnet"])
    parser.add_argument("--frames", type=int, default=260, help="clouds streamed (a lap is 200: the rest revisit)")
    parser.add_argument("--repeats", type=int, default=3, help="runs per backend (medians are reported)")
    parser.add_argument("--set", action="append", default=[], help="config override section.leaf=value")
    parser.add_argument("--label", default="", help="a name for this configuration in the table")
    parser.add_argument("--out", default=str(REPO / "docs" / "bench_window_stages"), help="path stem for .md/.json")
    args = parser.parse_args()
    from dsmnet_ros.threads import limit_blas_threads

    limit_blas_threads()  # as the refiner and dsmnet entry points do
    import torch

    from dsmnet_ros.geometry.voxels import VoxelHashMap
    from dsmnet_ros.io.atomic import atomic_write_text
    from dsmnet_ros.pipeline.backend import make_backend
    from dsmnet_ros.pipeline.core import RefinerCore
    from dsmnet_ros.pipeline.graph import PoseGraph
    from dsmnet_ros.pipeline.keyframe_map import KeyframeMap

    torch.set_num_threads(1)
    extra = dict(s.split("=", 1) for s in args.set)
    drive = load_drive()
    # KISS-ICP's CPU time per frame on the same clouds (process CPU: its TBB threads included)
    from dsmnet_ros.odometry.runner import run_odometry
    stamps = np.array([drive.frame(k)[0] for k in range(drive.n)], dtype=np.int64)
    kiss_cpu = []
    for _ in range(3):
        c0 = time.process_time()
        run_odometry(drive.clouds, stamps, "kiss", initial=drive.T_odom_sensor[0])
        kiss_cpu.append((time.process_time() - c0) / drive.n)
    kiss_cpu_ms = 1e3 * float(np.median(kiss_cpu))
    timer = StageTimer()
    timer.wrap(RefinerCore, "_process", "intake")
    timer.wrap(RefinerCore, "_run_window", "other")
    timer.wrap(RefinerCore, "_add_registration_factors", "gate")
    timer.wrap(RefinerCore, "_relocate_jumps", "relocate")
    timer.wrap(RefinerCore, "_close_loops", "loops")
    timer.wrap(PoseGraph, "update", "isam2")
    timer.wrap(KeyframeMap, "update", "map")
    timer.wrap(VoxelHashMap, "insert", "surface", skip_inside="map")
    results = []
    for backend in args.backends:
        timer.wrap(type(make_backend(backend, {})), "refine", "backend")
        runs = [run_backend(backend, drive, args.frames, timer, extra) for _ in range(args.repeats)]
        med = dict(runs[0])
        for key in ("window_item_ms_p50", "window_item_ms_p95", "latency_10hz_p50_s", "latency_10hz_p95_s",
                    "total_s", "per_keyframe_ms", "wall_window_item_ms_p50", "wall_latency_10hz_p50_s",
                    "wall_latency_10hz_p95_s", "wall_total_s"):
            med[key] = float(np.median([r[key] for r in runs]))
        for key in ("per_stage_ms_median", "per_stage_ms_mean"):
            med[key] = {s: float(np.median([r[key][s] for r in runs])) for s in STAGES}
        med["runs"] = runs
        med["kiss_icp_ms_per_frame"] = round(kiss_cpu_ms, 1)
        med["kiss_icp_wall_ms_per_frame"] = round(1e3 * drive.kiss_s_per_frame, 1)
        med["per_keyframe_over_kiss"] = round(med["per_keyframe_ms"] / kiss_cpu_ms, 2)
        results.append(med)
        print(json.dumps({k: v for k, v in med.items() if k != "runs"}), flush=True)
    command = "python benchmarks/bench_window_stages.py " + " ".join(sys.argv[1:])
    lines = [f"# Per-stage cost of a window at street scale{' (' + args.label + ')' if args.label else ''}", "",
             f"Command: `{command}` (after `. launch_scripts/env.sh`); {args.frames} clouds of the street drive "
             f"(about {int(np.median([len(c) for c in drive.clouds]))} points, every cloud a keyframe, K = 5, "
             f"stride 2, vehicle profile), {args.repeats} runs per backend, medians; torch on 1 thread; "
             f"{os.cpu_count()} cores shared with other work (load {os.getloadavg()[0]:.1f}).", "",
             "CPU time of the worker thread per window, milliseconds (median over windows; exclusive of "
             "the stages nested inside). Latency at 10 Hz: a single worker on one free core, clouds every "
             "100 ms, from these CPU times (the same from wall times on this shared machine in brackets):", "",
             "| backend | " + " | ".join(STAGES) + " | window item p50 / p95 | latency at 10 Hz p50 / p95 | "
             "per keyframe (CPU) | / KISS-ICP per frame (CPU) |",
             "|---|" + "---|" * (len(STAGES) + 4)]
    for r in results:
        st = r["per_stage_ms_median"]
        lines.append(f"| {r['backend']} | " + " | ".join(f"{st[s]:.1f}" for s in STAGES)
                     + f" | {r['window_item_ms_p50']:.0f} / {r['window_item_ms_p95']:.0f} ms"
                     + f" | {r['latency_10hz_p50_s']:.2f} / {r['latency_10hz_p95_s']:.2f} s "
                     + f"({r['wall_latency_10hz_p50_s']:.2f} / {r['wall_latency_10hz_p95_s']:.2f})"
                     + f" | {r['per_keyframe_ms']:.0f} ms | {r['per_keyframe_over_kiss']:.1f}x"
                     + f" (KISS-ICP {r['kiss_icp_ms_per_frame']:.1f} ms CPU per frame) |")
    lines += ["", "Mean per window (ms), where rare expensive windows (loop closures, re-fusion) show:", "",
              "| backend | " + " | ".join(STAGES) + " |", "|---|" + "---|" * len(STAGES)]
    for r in results:
        st = r["per_stage_ms_mean"]
        lines.append(f"| {r['backend']} | " + " | ".join(f"{st[s]:.1f}" for s in STAGES) + " |")
    md = "\n".join(lines) + "\n"
    atomic_write_text(Path(args.out).with_suffix(".md"), md)
    atomic_write_text(Path(args.out).with_suffix(".json"), json.dumps(
        {"command": command, "cpu": platform.processor() or platform.machine(), "results": results}, indent=2) + "\n")
    print(md)
    return 0


def _parse_value(text: str):
    """'3' -> 3, '0.35' -> 0.35, 'true' -> True, anything else the string."""
    import json

    try:
        return json.loads(text)
    except ValueError:
        return text


if __name__ == "__main__":
    sys.exit(main())

