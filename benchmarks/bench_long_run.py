"""A long run of the installed refiner node on a street drive that keeps revisiting (a script,
not a test).

Streams the street drive of ``benchmarks/street_drive.py`` (a simulated VLP-16 lap around a city
block, KISS-ICP odometry, looped lap after lap so the drive revisits the same streets) into the
node over loopback DDS at 10 Hz for ``--seconds`` (600 by default: 6,000 clouds), and measures:

- window latency per window, here in the driver: cloud published -> the node's ``~/cloud``
  output with that cloud's stamp received; p50 / p95 of the first and of the last minute;
- the node's RSS (from /proc) every second, and its growth after ``--warmup`` seconds;
- drops by reason, keyframes, windows, loop closures and map voxels (the node's /diagnostics),
  and how the map, the keyframes and the loop closures grew, every 30 s;
- the trajectory: the node's last ``~/path`` against the simulator's truth (ATE of the refined
  keyframe poses beside the input odometry's at the same stamps, over all and lap by lap), so a
  run whose map grows because its poses went wrong says so.

Writes docs/bench_long_run.md and .json. Run it in the background (it takes ``--seconds`` + 1 min):

    . launch_scripts/env.sh && nohup python benchmarks/bench_long_run.py > /tmp/long_run.log 2>&1 &
    python benchmarks/bench_long_run.py --seconds 120 --out /tmp/long_run_2min   # a shorter look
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
sys.path.insert(0, str(REPO / "benchmarks"))
sys.path.insert(0, str(REPO))

from street_drive import StreetDrive, load_drive  # noqa: E402

PERIOD_S = 0.1


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def _pct(values: list[float], q: float) -> float | None:
    return round(float(np.percentile(values, q)), 4) if values else None


def _growth(diagnostics: list[tuple[float, dict[str, str]]], start: float) -> list[dict[str, float]]:
    """The node's map voxels, keyframes, loop closures and drops every 30 s of the run."""
    out: list[dict[str, float]] = []
    next_t = 0.0
    for t, values in diagnostics:
        if t - start >= next_t:
            out.append({"t_s": round(t - start), "map_voxels": int(values.get("map_voxels", 0)),
                        "keyframes": int(values.get("keyframes", 0)),
                        "loop_closures": int(values.get("graph.loop_closures", 0)),
                        "dropped": int(values.get("dropped", 0))})
            next_t += 30.0
    return out


def _trajectory(path: object, drive: StreetDrive, D: np.ndarray, out: Path) -> dict[str, object] | None:
    """ATE of the node's last ``~/path`` and of the input odometry at its stamps, against the truth
    (the path is written beside the results, ``<out>.path.tum``)."""
    if path is None or not getattr(path, "poses", None):
        return None
    import msgs_adapters as ma
    from dsmnet_ros.io.trajectory import write_tum

    stamps = np.array([ma.stamp_ns_from_header(p.header) for p in path.poses], dtype=np.int64)
    refined = np.stack([ma.T_from_pose(p.pose) for p in path.poses])
    write_tum(out.with_suffix(".path.tum"), stamps, refined)
    return drive.score_trajectory(stamps, refined, D)


def _trajectory_lines(traj: dict | None) -> list[str]:
    if traj is None:
        return ["Trajectory: no `~/path` message was received.", ""]
    laps = traj["by_lap_input_refined_m"]
    return [f"Trajectory ({traj['keyframes']} keyframes of the last `~/path`, against the simulator's truth, no "
            f"alignment): ATE input {traj['ate_input_m']} m, refined {traj['ate_refined_m']} m. Lap by lap "
            "(input / refined m): " + ", ".join(f"{lap}: {a} / {b}" for lap, a, b in laps), ""]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=600.0)
    parser.add_argument("--warmup", type=float, default=60.0, help="RSS growth is measured after this")
    parser.add_argument("--backend", default="gicp")
    parser.add_argument("--param", action="append", default=[], help="extra -p name:=value for the node")
    parser.add_argument("--out", default=str(REPO / "docs" / "bench_long_run"), help="path stem for .md/.json")
    args = parser.parse_args()
    from dsmnet_ros.threads import limit_blas_threads

    limit_blas_threads()  # as the refiner and dsmnet entry points do

    import rclpy
    from ament_index_python.packages import get_package_prefix
    from diagnostic_msgs.msg import DiagnosticArray
    from nav_msgs.msg import Odometry
    from nav_msgs.msg import Path as PathMsg
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.qos import QoSProfile
    from sensor_msgs.msg import PointCloud2
    from std_msgs.msg import Header

    import msgs_adapters as ma
    from dsmnet_ros.io.atomic import atomic_write_text

    drive = load_drive()
    D = drive.lap_motion()
    exe = Path(get_package_prefix("dsmnet_ros")) / "lib" / "dsmnet_ros" / "refiner"
    log_path = Path(tempfile.gettempdir()) / "bench_long_run_refiner.log"  # the node's log
    params = [f"backend.name:={args.backend}", "profile:=vehicle", "map.publish_period_s:=2.0",
              "output.diagnostics_period_s:=1.0", *args.param]
    cmd = [str(exe), "--ros-args"] + [x for p in params for x in ("-p", p)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=open(log_path, "wb"))  # noqa: SIM115
    rclpy.init()
    node = Node("bench_long_run_driver")
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    reliable = QoSProfile(depth=20)  # the node's default input QoS (input.reliability: reliable)
    pub_points = node.create_publisher(PointCloud2, "/points", reliable)
    pub_odom = node.create_publisher(Odometry, "/odom", reliable)
    diagnostics: list[tuple[float, dict[str, str]]] = []
    sent_s: dict[int, float] = {}
    windows: list[tuple[float, float]] = []  # (time since start, latency s)
    start = time.monotonic()

    def on_diag(msg: DiagnosticArray) -> None:
        for status in msg.status:
            if status.name.startswith("refiner"):
                diagnostics.append((time.monotonic(), {kv.key: kv.value for kv in status.values}))

    last_path: list[PathMsg] = []

    def on_path(msg: PathMsg) -> None:
        last_path[:] = [msg]

    def on_window(msg: PointCloud2) -> None:
        stamp = ma.stamp_ns_from_header(msg.header)
        if stamp in sent_s:
            now = time.monotonic()
            windows.append((sent_s[stamp] - start, now - sent_s[stamp]))

    node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 10)
    node.create_subscription(PointCloud2, "/refiner/cloud", on_window, 50)
    node.create_subscription(PathMsg, "/refiner/path", on_path, 1)
    deadline = time.monotonic() + 60.0
    while time.monotonic() < deadline and (pub_points.get_subscription_count() == 0 or not diagnostics):
        executor.spin_once(timeout_sec=0.05)
    if pub_points.get_subscription_count() == 0:
        print("bench_long_run: the refiner did not come up; see", log_path, file=sys.stderr)
        proc.kill()
        return 1
    print(f"bench_long_run: {args.seconds:.0f} s at 10 Hz, backend={args.backend}, lap of {drive.n} frames",
          flush=True)
    rss: list[tuple[float, float]] = []
    start = time.monotonic()
    i = 0
    while True:
        now = time.monotonic() - start
        if now >= args.seconds:
            break
        stamp, cloud, T = drive.frame(i, D)
        header = Header()
        header.frame_id = "velodyne"
        ma.set_header_stamp(header, stamp)
        pub_odom.publish(ma.odometry_from_T(T, stamp_ns=stamp, frame_id="odom", child_frame_id="velodyne",
                                            msg_cls=Odometry))
        sent_s[stamp] = time.monotonic()
        pub_points.publish(ma.create_cloud_xyz32(header, cloud, msg_cls=PointCloud2))
        if i % 10 == 0:
            rss.append((now, _rss_mb(proc.pid)))
        if i % 600 == 0:
            print(f"  t={now:.0f} s, {len(windows)} windows, RSS {rss[-1][1]:.0f} MB", flush=True)
        i += 1
        next_t = start + i * PERIOD_S
        while time.monotonic() < next_t:
            executor.spin_once(timeout_sec=max(0.0, min(0.01, next_t - time.monotonic())))
    end = time.monotonic()
    settle = end + 5.0
    while time.monotonic() < settle:
        executor.spin_once(timeout_sec=0.05)
    final = diagnostics[-1][1]
    proc.send_signal(signal.SIGINT)
    try:
        rc = proc.wait(timeout=60)
    except subprocess.TimeoutExpired:
        proc.kill()
        rc = proc.wait()
    node.destroy_node()
    rclpy.try_shutdown()

    duration = end - start
    first = [lat for t, lat in windows if t < 60.0]
    last = [lat for t, lat in windows if t >= duration - 60.0]
    rss_after = [m for t, m in rss if t >= args.warmup]
    drops = {k.split(".", 1)[1]: int(v) for k, v in final.items() if k.startswith("drops.") and int(v)}
    results = {
        "published_clouds": i, "duration_s": round(duration, 1),
        "frames_in": int(final["frames_in"]), "keyframes": int(final["keyframes"]),
        "windows": int(final["windows"]), "windows_received": len(windows),
        "loop_closures": int(final.get("graph.loop_closures", 0)),
        "map_voxels": int(final.get("map_voxels", 0)),
        "first_minute": {"windows": len(first), "p50_s": _pct(first, 50), "p95_s": _pct(first, 95)},
        "last_minute": {"windows": len(last), "p50_s": _pct(last, 50), "p95_s": _pct(last, 95)},
        "all_p50_s": _pct([lat for _, lat in windows], 50), "all_p95_s": _pct([lat for _, lat in windows], 95),
        "latency_by_minute": [[m, _pct([lat for t, lat in windows if m * 60 <= t < (m + 1) * 60], 50),
                               _pct([lat for t, lat in windows if m * 60 <= t < (m + 1) * 60], 95)]
                              for m in range(int(np.ceil(duration / 60)))],
        "dropped": int(final["dropped"]), "drops": drops,
        "rss_after_warmup_mb": round(rss_after[0], 1) if rss_after else None,
        "rss_end_mb": round(rss_after[-1], 1) if rss_after else None,
        "rss_growth_mb": round(rss_after[-1] - rss_after[0], 1) if rss_after else None,
        "rss_trace_mb": [[round(t, 1), round(m, 1)] for t, m in rss[::6]],
        "backend": args.backend, "params": params,
               "points_per_cloud_median": int(np.median([len(c) for c in drive.clouds])),
        "growth_every_30s": _growth(diagnostics, start),
        "trajectory": _trajectory(last_path[0] if last_path else None, drive, D, Path(args.out)),
        "refiner_exit_status": rc, "cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
        "load_avg_end": os.getloadavg()[0],
    }
    command = "python benchmarks/bench_long_run.py " + " ".join(sys.argv[1:])
    f, la = results["first_minute"], results["last_minute"]
    lines = [
        "# Long run: the refiner node on a revisiting street drive", "",
        f"Command: `{command}` (after `. launch_scripts/env.sh`), backend `{args.backend}`, "
        f"{results['published_clouds']} clouds (about {results['points_per_cloud_median']} points, simulated "
        f"VLP-16, KISS-ICP odometry) at 10 Hz for {results['duration_s']} s, laps of {drive.n} frames "
        f"looped; {results['cores']} cores shared with other work (load {results['load_avg_end']:.1f} at the end).", "",
        "Latency per window is measured in the driver: cloud published -> the node's `~/cloud` output "
        "of that stamp received.", "",
        "| figure | measured | target |", "|---|---|---|",
        f"| window latency, first minute, p50 / p95 | {f['p50_s']} / {f['p95_s']} s ({f['windows']} windows) | report |",
        f"| window latency, last minute, p50 / p95 | {la['p50_s']} / {la['p95_s']} s ({la['windows']} windows) | "
        "within 20 % of the first |",
        f"| RSS growth after {args.warmup:.0f} s | {results['rss_growth_mb']} MB ({results['rss_after_warmup_mb']} -> "
        f"{results['rss_end_mb']} MB) | <= 50 MB |",
        f"| dropped (all reasons) | {results['dropped']} {drops or ''} | 0 |",
        f"| keyframes / windows / loop closures | {results['keyframes']} / {results['windows']} / "
        f"{results['loop_closures']} | report |",
        f"| map voxels at the end | {results['map_voxels']} | report |", "",
        "Per minute (p50 / p95 s): " + ", ".join(f"{m}: {a} / {b}" for m, a, b in results["latency_by_minute"]), "",
        *_trajectory_lines(results["trajectory"]),
        "Every 30 s (s: map voxels / keyframes / loop closures / dropped): "
        + ", ".join(f"{g['t_s']}: {g['map_voxels']} / {g['keyframes']} / {g['loop_closures']} / {g['dropped']}"
                    for g in results["growth_every_30s"]), "",
    ]
    md = "\n".join(lines)
    atomic_write_text(Path(args.out).with_suffix(".md"), md)
    atomic_write_text(Path(args.out).with_suffix(".json"), json.dumps(results, indent=2) + "\n")
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
