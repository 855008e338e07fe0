"""Benchmark ``dsmnet replay`` throughput and ``dsmnet refine-bag`` speed (not a test).

Replay: a bag of ``--messages`` 30 000-point clouds in velodyne_pointcloud's packed layout
(x, y, z, intensity, ring, time; 22 bytes per point, 660 kB per message) is played with
``--fast`` (no timing) through :class:`dsmnet_ros.tools.replay.BagPlayer`, reliable QoS, over the
loopback DDS profile, for each bag kind (one MCAP file, rosbag2 sqlite3 directory):

* with no subscriber (read + publish cost), and
* with one subscriber in another process (a raw-bytes rclpy subscription that counts what
  arrives, so the figure is end-to-end delivery; the count is checked against what was sent).

Messages/s and MB/s are over the play loop's wall time (publisher creation and discovery
excluded). A read-only pass (iterate the bag, touch every byte) shows what the bag reader alone
costs.

refine-bag: the synthetic corridor drive of ``test/test_refine_bag.py`` (clouds of about
``--refine-points`` points, odometry at twice the cloud rate), refined end to end by
:func:`dsmnet_ros.tools.refine_bag.refine_bag` (decode, core, MCAP + PLY + TUM out) with the
``gicp`` and ``passthrough`` backends; frames/s = clouds / wall time.

Medians over ``--repeats`` runs, after one warm-up run. Usage::

    . launch_scripts/env.sh
    python benchmarks/bench_replay.py [--messages 150] [--repeats 3] [--out docs/bench_replay.md]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "test"))  # the synthetic drive generator of the refine-bag tests

from dsmnet_ros.io.atomic import atomic_write_text  # noqa: E402
from dsmnet_ros.io.bags import BagWriter, default_typestore, open_bag  # noqa: E402

POINTS = 30_000
T0_NS = 1_700_000_000_000_000_000

SUBSCRIBER = r"""
import sys, time, rclpy
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import PointCloud2
rclpy.init()
node = rclpy.create_node("bench_sink")
count = [0]
last = [time.monotonic()]
def on_msg(data):
    count[0] += 1
    last[0] = time.monotonic()
qos = QoSProfile(history=HistoryPolicy.KEEP_ALL, depth=1, reliability=ReliabilityPolicy.RELIABLE)
node.create_subscription(PointCloud2, "/points", on_msg, qos, raw=True)
expected = int(sys.argv[1])
print("ready", flush=True)
started = False
while count[0] < expected:
    rclpy.spin_once(node, timeout_sec=0.2)
    if count[0]:
        started = True
    if started and time.monotonic() - last[0] > 5.0:
        break  # nothing for 5 s: report what arrived
print(count[0], flush=True)
node.destroy_node()
rclpy.try_shutdown()
"""


def write_cloud_bag(path: Path, messages: int, storage: str) -> int:
    """A bag of ``messages`` 30k-point clouds on /points; returns the payload bytes written."""
    from msgs_adapters import VELODYNE_PACKED_DTYPE, create_cloud_structured

    rng = np.random.default_rng(0)
    types = default_typestore().types
    total = 0
    with BagWriter(path, storage=storage) as bag:
        bag.add_topic("/points", "sensor_msgs/msg/PointCloud2")
        for k in range(messages):
            points = np.zeros(POINTS, dtype=VELODYNE_PACKED_DTYPE)
            for name in ("x", "y", "z", "intensity"):
                points[name] = rng.normal(size=POINTS)
            points["ring"] = rng.integers(0, 16, POINTS)
            points["time"] = np.linspace(0, 0.1, POINTS)
            stamp = T0_NS + k * 100_000_000
            msg = create_cloud_structured(points, frame_id="lidar", stamp_ns=stamp,
                                          msg_cls=types["sensor_msgs/msg/PointCloud2"])
            data = bytes(default_typestore().serialize_cdr(msg, "sensor_msgs/msg/PointCloud2"))
            bag.write("/points", stamp, data)
            total += len(data)
    return total


def read_only(path: Path) -> tuple[float, int]:
    """Iterate the bag (opened beforehand, as replay does) and take every message's CDR bytes."""
    n = 0
    with open_bag(path) as bag:
        t0 = time.perf_counter()
        for record in bag.messages():
            n += len(record.cdr)
        return time.perf_counter() - t0, n


def play(path: Path, messages: int, with_subscriber: bool, qos_depth: int) -> tuple[float, int, int | None]:
    """One --fast replay; returns (play wall s, messages published, messages the subscriber got)."""
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    from dsmnet_ros.tools.replay import BagPlayer, ReplayOptions

    sink = None
    if with_subscriber:
        sink = subprocess.Popen([sys.executable, "-c", SUBSCRIBER, str(messages)], stdout=subprocess.PIPE,
                                text=True, env=dict(os.environ))
        assert sink.stdout is not None
        sink.stdout.readline()  # "ready"
    context = rclpy.Context()
    rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
    try:
        with open_bag(path) as bag:
            options = ReplayOptions(fast=True, wait_for_subscribers=1 if with_subscriber else 0,
                                    qos_depth=qos_depth, ack_timeout_s=30.0)
            player = BagPlayer(bag, options, context=context, progress=False)
            try:
                stats = player.play()
            finally:
                player.close()
    finally:
        rclpy.try_shutdown(context=context)
    received = None
    if sink is not None:
        out, _ = sink.communicate(timeout=300)
        received = int(out.strip().splitlines()[-1])
    return stats.wall_s, stats.messages, received


def refine_once(bag: Path, out_dir: Path, backend: str) -> tuple[float, int, dict]:
    from dsmnet_ros.config import RefinerConfig, apply_flat
    from dsmnet_ros.tools.refine_bag import refine_bag

    config = RefinerConfig()
    apply_flat(config, {"backend.name": backend})
    out = out_dir / f"refined_{backend}_{time.monotonic_ns()}.mcap"
    summary = refine_bag(bag, out, config=config.validate())
    return summary.wall_s, summary.clouds, summary.drops


def median_runs(fn, repeats: int):
    fn()  # warm-up
    return [fn() for _ in range(repeats)]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--messages", type=int, default=150)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--refine-frames", type=int, default=40)
    parser.add_argument("--refine-points", type=int, default=20_000)
    parser.add_argument("--out", default=str(REPO / "docs" / "bench_replay.md"))
    args = parser.parse_args()

    import torch

    torch.set_num_threads(1)
    results: dict = {"replay": [], "read_only": [], "refine": []}
    with tempfile.TemporaryDirectory(prefix="bench_replay_") as tmp_name:
        tmp = Path(tmp_name)
        for kind, path, storage in (("MCAP file", tmp / "clouds.mcap", "mcap"),
                                    ("rosbag2 sqlite3 dir", tmp / "clouds_sqlite", "sqlite3")):
            payload = write_cloud_bag(path, args.messages, storage)
            mb_per_msg = payload / args.messages / 1e6
            runs = median_runs(lambda: read_only(path), args.repeats)
            wall = statistics.median(r[0] for r in runs)
            results["read_only"].append({"bag": kind, "msgs_per_s": args.messages / wall,
                                         "mb_per_s": payload / wall / 1e6})
            for with_sub, depth in ((False, 100), (True, 100), (True, 0)):
                runs = median_runs(lambda: play(path, args.messages, with_sub, depth), args.repeats)
                wall = statistics.median(r[0] for r in runs)
                delivered = [r[2] for r in runs] if with_sub else None
                row = {"bag": kind, "subscriber": with_sub, "qos_depth": depth, "messages": args.messages,
                       "mb_per_msg": mb_per_msg, "median_wall_s": wall,
                       "msgs_per_s": args.messages / wall, "mb_per_s": payload / wall / 1e6,
                       "delivered": delivered}
                results["replay"].append(row)
                print(f"replay {kind:22s} subscriber={with_sub!s:5s} depth={depth:3d} {row['msgs_per_s']:8.1f} msg/s "
                      f"{row['mb_per_s']:8.1f} MB/s delivered={delivered}", flush=True)
        from test_refine_bag import write_drive_bag

        drive = tmp / "drive.mcap"
        write_drive_bag(drive, frames=args.refine_frames, points_per_frame=args.refine_points)
        for backend in ("passthrough", "gicp", "dsmnet"):
            _, _, drops = refine_once(drive, tmp, backend)
            if drops.get("backend_error"):
                # e.g. dsmnet without trained weights: every window falls back to its priors
                results["refine"].append({"backend": backend, "skipped": f"backend_error in "
                                          f"{drops['backend_error']} windows (not measured)"})
                print(f"refine-bag {backend:12s} skipped: backend_error {drops['backend_error']}", flush=True)
                continue
            runs = median_runs(lambda: refine_once(drive, tmp, backend), args.repeats)
            wall = statistics.median(r[0] for r in runs)
            frames = runs[0][1]
            results["refine"].append({"backend": backend, "frames": frames, "median_wall_s": wall,
                                      "frames_per_s": frames / wall})
            print(f"refine-bag {backend:12s} {frames / wall:6.1f} frames/s ({wall:.2f} s for {frames})", flush=True)

    command = "python benchmarks/bench_replay.py " + " ".join(sys.argv[1:])
    lines = [
        "# Replay and refine-bag benchmark", "",
        "Written by `benchmarks/bench_replay.py` (do not edit by hand). "
        f"Medians of {args.repeats} runs after one warm-up run.", "",
        f"- command: `. launch_scripts/env.sh && {command.strip()}`",
        f"- date (UTC): {datetime.now(UTC):%Y-%m-%d %H:%M}",
        f"- machine: {platform.machine()}, {os.cpu_count()} CPUs, {platform.platform()}; Python "
        f"{platform.python_version()}; shared with other jobs, so expect some spread",
        f"- replay: {args.messages} clouds of {POINTS} points (velodyne packed layout, "
        f"{results['replay'][0]['mb_per_msg']:.3f} MB each), `--fast`, reliable QoS, loopback Fast DDS "
        "(UDP + shared memory); subscriber = a raw-bytes rclpy subscription in another process",
        "- QoS: `keep-last 100` is replay's default; `keep-all` is `--qos-depth 0` (the subscriber is keep-all "
        "too), which loses nothing when the subscriber lags",
        "", "| bag | subscriber | publisher history | msgs/s | MB/s | delivered per run |",
        "|---|---|---|---:|---:|---|",
    ]
    for row in results["replay"]:
        history = "keep-all" if row["qos_depth"] == 0 else f"keep-last {row['qos_depth']}"
        lines.append(f"| {row['bag']} | {'1 (other process)' if row['subscriber'] else 'none'} | {history} | "
                     f"{row['msgs_per_s']:.1f} | {row['mb_per_s']:.1f} | "
                     f"{row['delivered'] if row['delivered'] is not None else '-'} |")
    lines += ["", "Bag reading alone (iterate + CDR bytes, no publishing):", "",
              "| bag | msgs/s | MB/s |", "|---|---:|---:|"]
    for row in results["read_only"]:
        lines.append(f"| {row['bag']} | {row['msgs_per_s']:.1f} | {row['mb_per_s']:.1f} |")
    lines += ["", f"refine-bag on the synthetic corridor drive ({args.refine_frames} clouds of about "
              f"{args.refine_points} points, odometry at 20 Hz, default config, one torch/GICP thread):", "",
              "| backend | clouds | wall s | frames/s |", "|---|---:|---:|---:|"]
    for row in results["refine"]:
        if "skipped" in row:
            lines.append(f"| {row['backend']} | - | - | {row['skipped']} |")
            continue
        lines.append(f"| {row['backend']} | {row['frames']} | {row['median_wall_s']:.2f} | {row['frames_per_s']:.1f} |")
    text = "\n".join(lines) + "\n"
    out = Path(args.out)
    atomic_write_text(out, text)
    atomic_write_text(out.with_suffix(".json"), json.dumps({"command": command.strip(), **results}, indent=2) + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
