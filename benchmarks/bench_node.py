"""Benchmark of the installed refiner node (a script, not a test).

Publishes a 10 Hz stream of VLP-16-sized clouds (30k points, XYZ float32) plus matching
odometry into the node over loopback DDS for ``--seconds`` (60 by default), then reads the
node's own figures from /diagnostics and its RSS from /proc:

- cloud callback time per message (convert + enqueue; rclpy deserialisation not included),
- keyframes processed per second, window latency p50/p95 (cloud received -> window published),
- dropped clouds by reason, RSS growth after a warm-up.

Writes docs/bench_node.md and docs/bench_node.json. Run it with the machine otherwise idle:

    . launch_scripts/env.sh && python benchmarks/bench_node.py            # 60 s, gicp, K=5
    python benchmarks/bench_node.py --seconds 20 --backend passthrough    # quicker look
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
PERIOD_S = 0.1
POINTS_PER_CLOUD = 30_000
TRAJECTORY_PERIOD_S = 20.0  # the sensor drives back and forth; frames repeat with this period


def _world(rng: np.random.Generator) -> np.ndarray:
    """A 30 x 16 x 4 m hall of planes with pillars: (M, 3) float64 world points."""
    faces = []
    lo, hi = np.array([-15.0, -8.0, 0.0]), np.array([15.0, 8.0, 4.0])
    for axis in range(3):
        for value in (lo[axis], hi[axis]):
            pts = rng.uniform(lo, hi, size=(60_000, 3))
            pts[:, axis] = value
            faces.append(pts)
    for x in np.arange(-12.0, 13.0, 4.0):
        for y in (-4.0, 4.0):
            angle = rng.uniform(0, 2 * np.pi, 4000)
            faces.append(np.stack([x + 0.3 * np.cos(angle), y + 0.3 * np.sin(angle),
                                   rng.uniform(0, 4, 4000)], axis=1))
    return np.concatenate(faces)


def _frames(n: int) -> tuple[list[np.ndarray], np.ndarray]:
    """``n`` sensor-frame clouds (30k, 3) float32 and their poses (n, 4, 4) over one period."""
    from dsmnet_ros.geometry.se3 import exp_se3, invert, transform_points

    rng = np.random.default_rng(0)
    world = _world(rng)
    clouds, poses = [], []
    for i in range(n):
        phase = 2 * np.pi * i * PERIOD_S / TRAJECTORY_PERIOD_S
        T = exp_se3(np.array([0.0, 0.0, 0.3 * np.sin(phase), 10.0 * np.sin(phase), 2.0 * np.sin(2 * phase), 1.5]))
        local = transform_points(invert(T), world)
        near = np.nonzero(np.linalg.norm(local, axis=1) < 30.0)[0]
        pick = rng.choice(near, size=POINTS_PER_CLOUD, replace=len(near) < POINTS_PER_CLOUD)
        clouds.append((local[pick] + rng.normal(0, 0.02, (POINTS_PER_CLOUD, 3))).astype(np.float32))
        poses.append(T)
    return clouds, np.array(poses)


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--warmup", type=float, default=20.0,
                        help="RSS growth is measured after this (one trajectory period: the map then covers the hall)")
    parser.add_argument("--backend", default="gicp")
    parser.add_argument("--window-size", type=int, default=5)
    parser.add_argument("--out", default=str(REPO / "docs" / "bench_node"), help="path stem for .md/.json")
    args = parser.parse_args()
    from dsmnet_ros.threads import limit_blas_threads

    limit_blas_threads()  # as the refiner and dsmnet entry points do

    import rclpy
    from ament_index_python.packages import get_package_prefix
    from diagnostic_msgs.msg import DiagnosticArray
    from nav_msgs.msg import Odometry
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.qos import QoSProfile
    from sensor_msgs.msg import PointCloud2
    from std_msgs.msg import Header

    import msgs_adapters as ma
    from dsmnet_ros.io.atomic import atomic_write_text

    n_unique = int(round(TRAJECTORY_PERIOD_S / PERIOD_S))
    print(f"bench_node: generating {n_unique} clouds of {POINTS_PER_CLOUD} points ...", flush=True)
    clouds, poses = _frames(n_unique)

    exe = Path(get_package_prefix("dsmnet_ros")) / "lib" / "dsmnet_ros" / "refiner"
    log_path = Path(tempfile.gettempdir()) / "bench_node_refiner.log"  # the node's log, not a result
    proc = subprocess.Popen([str(exe), "--ros-args", "-p", f"backend.name:={args.backend}",
                             "-p", f"window.size:={args.window_size}", "-p", "map.publish_period_s:=2.0",
                             "-p", "output.diagnostics_period_s:=1.0"],
                            stdout=subprocess.DEVNULL, stderr=open(log_path, "wb"))  # noqa: SIM115
    rclpy.init()
    node = Node("bench_node_driver")
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    reliable = QoSProfile(depth=20)  # the node's default input QoS (input.reliability: reliable)
    pub_points = node.create_publisher(PointCloud2, "/points", reliable)
    pub_odom = node.create_publisher(Odometry, "/odom", reliable)
    diagnostics: list[tuple[float, dict[str, str]]] = []

    def on_diag(msg: DiagnosticArray) -> None:
        for status in msg.status:
            if status.name.startswith("refiner"):
                diagnostics.append((time.monotonic(), {kv.key: kv.value for kv in status.values}))

    node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 10)
    deadline = time.monotonic() + 30.0
    while time.monotonic() < deadline and (pub_points.get_subscription_count() == 0 or not diagnostics):
        executor.spin_once(timeout_sec=0.05)
    if pub_points.get_subscription_count() == 0:
        print("bench_node: the refiner did not come up; see", log_path, file=sys.stderr)
        proc.kill()
        return 1

    print(f"bench_node: publishing 10 Hz for {args.seconds:.0f} s (backend={args.backend}, K={args.window_size})",
          flush=True)
    rss: list[tuple[float, float]] = []
    start = time.monotonic()
    stamp0 = 1_700_000_000 * 1_000_000_000
    i = 0
    while True:
        now = time.monotonic() - start
        if now >= args.seconds:
            break
        stamp = stamp0 + int(i * PERIOD_S * 1e9)
        header = Header()
        header.frame_id = "velodyne"
        ma.set_header_stamp(header, stamp)
        pub_odom.publish(ma.odometry_from_T(poses[i % n_unique], stamp_ns=stamp, frame_id="odom",
                                            child_frame_id="velodyne", msg_cls=Odometry))
        pub_points.publish(ma.create_cloud_xyz32(header, clouds[i % n_unique], msg_cls=PointCloud2))
        if i % 10 == 0:
            rss.append((now, _rss_mb(proc.pid)))
        i += 1
        next_t = start + i * PERIOD_S
        while time.monotonic() < next_t:
            executor.spin_once(timeout_sec=max(0.0, min(0.01, next_t - time.monotonic())))
    end = time.monotonic()
    settle = end + 3.0
    while time.monotonic() < settle:
        executor.spin_once(timeout_sec=0.05)
    final = diagnostics[-1][1]
    proc.send_signal(signal.SIGINT)
    rc = proc.wait(timeout=20)
    node.destroy_node()
    rclpy.try_shutdown()

    rss_after = [m for t, m in rss if t >= args.warmup]
    drops = {k.split(".", 1)[1]: int(v) for k, v in final.items() if k.startswith("drops.") and int(v)}
    results = {
        "published_clouds": i,
        "duration_s": round(end - start, 2),
        "frames_in": int(final["frames_in"]),
        "keyframes": int(final["keyframes"]),
        "windows": int(final["windows"]),
        "keyframes_per_s": round(int(final["keyframes"]) / (end - start), 3),
        "cloud_callback_p50_ms": float(final["cloud_callback_p50_ms"]),
        "cloud_callback_p95_ms": float(final["cloud_callback_p95_ms"]),
        "cloud_callback_max_ms": float(final["cloud_callback_max_ms"]),
        "window_latency_p50_s": float(final["window_latency_p50_s"]),
        "window_latency_p95_s": float(final["window_latency_p95_s"]),
        "dropped": int(final["dropped"]),
        "drops": drops,
        "rss_after_warmup_mb": round(rss_after[0], 1) if rss_after else None,
        "rss_end_mb": round(rss_after[-1], 1) if rss_after else None,
        "rss_growth_mb": round(rss_after[-1] - rss_after[0], 1) if rss_after else None,
        "rss_trace_mb": [[round(t, 1), round(m, 1)] for t, m in rss[::10]],
        "backend": args.backend, "window_size": args.window_size, "points_per_cloud": POINTS_PER_CLOUD,
        "refiner_exit_status": rc, "cpu": platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
    }
    command = "python benchmarks/bench_node.py " + " ".join(sys.argv[1:])
    table = [
        ("callback time per cloud message, p50 / p95 / max", f"{results['cloud_callback_p50_ms']:.2f} / "
         f"{results['cloud_callback_p95_ms']:.2f} / {results['cloud_callback_max_ms']:.2f} ms", "<= 5 ms"),
        ("keyframes processed per second", f"{results['keyframes_per_s']:.2f} "
         f"({results['keyframes']} keyframes, {results['windows']} windows)", "report"),
        (f"window latency p50 (K={args.window_size})", f"{results['window_latency_p50_s']:.3f} s", "<= 0.5 s"),
        ("window latency p95", f"{results['window_latency_p95_s']:.3f} s", "report"),
        ("dropped clouds (all reasons)", f"{results['dropped']} of {results['frames_in']} received "
         f"({i} published) {drops or ''}", "report"),
        (f"RSS growth after {args.warmup:.0f} s warm-up", f"{results['rss_growth_mb']} MB "
         f"({results['rss_after_warmup_mb']} -> {results['rss_end_mb']} MB)", "<= 50 MB"),
    ]
    lines = ["# refiner node benchmark", "",
             f"Command: `{command}` (after `. launch_scripts/env.sh`), backend `{args.backend}`, "
             f"{POINTS_PER_CLOUD}-point clouds at 10 Hz for {results['duration_s']} s, "
             f"{results['cores']} cores (shared machine).", "",
             "Figures are the node's own /diagnostics at the end of the run (callback and latency "
             "percentiles over the last 1000 clouds / 200 windows).", "",
             "| figure | measured | target |", "|---|---|---|"]
    lines += [f"| {a} | {b} | {c} |" for a, b, c in table]
    md = "\n".join(lines) + "\n"
    atomic_write_text(Path(args.out).with_suffix(".md"), md)
    atomic_write_text(Path(args.out).with_suffix(".json"), json.dumps(results, indent=2) + "\n")
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
