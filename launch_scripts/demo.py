#!/usr/bin/env python3
"""The README's main job (``make demo``): refine a simulated sparse-LiDAR capture through the
installed ``refiner`` node over loopback DDS and show the map before and after.

Steps:

1. simulate a deterministic capture and write it as an MCAP bag plus ground truth
   (``dsmnet_ros.sim``). The default (``--scene loop``) is a VLP-16 drive once around a city
   block (eval seed, 130 frames at 7 m/s) that ends where it started, with drifting odometry
   (``gt+drift``): the case the pose graph is for, a revisit that closes a loop. ``--scene
   object`` is an HPMB-like capture instead (an eval-seed chair 2 m from a VLP-16 on a rail and
   turntable, 30 frames, KISS-ICP priors, the DSMNet backend when its weights load);
2. start the installed refiner (resolved like ``ros2 run dsmnet_ros refiner``): for the loop
   with its default settings (profile ``auto``, default backend), for the object with
   object-scale parameters and the chosen backend;
3. replay the bag's ``/points`` and ``/odom`` into it with ``dsmnet replay``;
4. collect ``~/cloud``, ``~/map``, ``~/path`` and ``~/odometry``, wait for the node to finish the
   windows, call ``~/save_map`` (map.ply + trajectory.tum), stop the node with SIGINT;
5. print a before/after table (raw odometry map vs refined map: F-score, Chamfer, pose error,
   and for the loop the end-to-start error) and write ``demo_maps.png`` (top and side views of
   both maps against the ground truth, with the input, refined and true trajectories) and
   ``summary.json`` to the output directory (``out/demo`` by default).

Run it in the project environment (``. launch_scripts/env.sh``, which ``make demo`` sources):
``python launch_scripts/demo.py [--scene loop|object]
[--backend default|auto|dsmnet|balm|mls|gicp|passthrough] [--out DIR]``.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
#: object-scale refiner parameters: every rail/turntable step is a keyframe, full-resolution
#: clouds, a map voxel well below tau (1% of the object's diagonal, ~1.5 cm), no input drops
OBJECT_PARAMS: dict[str, object] = {
    "input.reliability": "reliable",
    # a deep reader history: while a window is refined the executor can be starved for seconds,
    # and a keep-last-10 reader then loses replayed clouds (seen: 25 of 30 arrived)
    "input.qos_depth": 200,
    "input.cloud_queue_size": 400,
    "keyframes.min_translation_m": 0.001,
    "keyframes.min_rotation_deg": 0.5,
    "keyframes.voxel_size_m": 0.0,
    "window.size": 5,
    "window.stride": 2,
    "map.voxel_size_m": 0.004,
    "map.publish_period_s": 1.0,
    "output.diagnostics_period_s": 0.5,
}


#: loop-scene parameters: only what a replay needs; everything else is the node's default
#: (profile auto -> vehicle, the default backend, the pose graph)
LOOP_PARAMS: dict[str, object] = {
    "input.qos_depth": 200,
    "input.cloud_queue_size": 400,
    "map.publish_period_s": 1.0,
    "output.diagnostics_period_s": 0.5,
}
#: F-score threshold of the loop scene: 1% of a street block's diagonal is ~40 cm and saturates
LOOP_TAU_M = 0.10


def log(message: str) -> None:
    print(f"[demo] {message}", flush=True)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=REPO / "out" / "demo", help="output directory")
    parser.add_argument("--scene", choices=("loop", "object"), default="loop",
                        help="loop: a street block driven once around (default); object: HPMB-like capture")
    parser.add_argument("--frames", type=int, default=130,
                        help="frames of the loop drive (>= 125 at 7 m/s: once around)")
    parser.add_argument("--object", default="chair", help="procedural object (dsmnet_ros.sim.objects)")
    parser.add_argument("--seed", type=int, default=10_000, help="object seed (a held-out EVAL_SEEDS one)")
    parser.add_argument("--sensor", default="vlp16", help="vlp16 or xt32")
    parser.add_argument("--odometry", default=None,
                        help="odometry of the priors: gt+drift (loop default), kiss (object default), icp, "
                             "gicp, gt+noise")
    parser.add_argument("--n-groups", type=int, default=6, help="rail groups (5 turntable steps each)")
    parser.add_argument("--backend", default=None,
                        help="refiner backend; 'default' (the node's, loop default), 'auto' (object default) "
                             "= dsmnet when its weights load, else balm; or a backend name")
    parser.add_argument("--rate", type=float, default=2.0, help="replay speed factor")
    parser.add_argument("--timeout", type=float, default=240.0, help="give up after this many seconds")
    parser.add_argument("--results", type=Path, default=None,
                        help="also write the table into this markdown file's 'demo' section (e.g. docs/RESULTS.md)")
    args = parser.parse_args(argv)
    if args.odometry is None:
        args.odometry = "gt+drift" if args.scene == "loop" else "kiss"
    if args.backend is None:
        args.backend = "default" if args.scene == "loop" else "auto"
    return args


def choose_backend(requested: str) -> tuple[str, str]:
    """(backend name, why)."""
    from dsmnet_ros.eval.benchmark import backend_available

    if requested != "auto":
        from dsmnet_ros.pipeline.backend import make_backend

        try:  # refine a tiny window: a backend that loads lazily (dsmnet) must fail here, not in the node
            make_backend(requested)
            probe = backend_available_name(requested)
        except Exception as err:  # noqa: BLE001 - reported as one line
            probe = (False, f"{type(err).__name__}: {err}")
        if not probe[0]:
            raise SystemExit(f"[demo] error: backend {requested!r} is not usable here: {probe[1]}")
        return requested, "requested"

    ok, why = backend_available("dsmnet")
    if ok:
        return "dsmnet", "auto: the dsmnet weights load"
    return "balm", f"auto: dsmnet unavailable ({why}); using the BALM-style baseline"


def backend_available_name(backend: str) -> tuple[bool, str]:
    """Probe a backend by its registry name (the benchmark probes by method name)."""
    from dsmnet_ros.eval.benchmark import METHOD_BACKENDS, backend_available

    method = next((m for m, b in METHOD_BACKENDS.items() if b == backend), None)
    if method is None:
        return True, ""  # gicp and other backends outside the benchmark: built above, used as is
    return backend_available(method)


def backend_params(backend: str) -> dict[str, object]:
    from dsmnet_ros.eval.benchmark import OBJECT_OPTIONS

    options = OBJECT_OPTIONS.get(backend, {})
    return {"backend.name": backend, **{f"backend.{backend}.{k}": v for k, v in options.items()}}


def ros_value(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value) if "." in repr(value) or "e" in repr(value) else f"{value}.0"
    return str(value)


class Collector:
    """rclpy node that records the refiner's outputs and calls its services."""

    def __init__(self, node_ns: str = "/refiner") -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from nav_msgs.msg import Odometry
        from nav_msgs.msg import Path as PathMsg
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import PointCloud2
        from std_srvs.srv import Trigger

        reliable = QoSProfile(depth=500, reliability=ReliabilityPolicy.RELIABLE)
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self._rclpy = rclpy
        self._trigger = Trigger
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = Node("dsmnet_demo", context=self.context)
        self.received: dict[str, list] = {"cloud": [], "map": [], "path": [], "odometry": [], "diagnostics": []}
        self._lock = threading.Lock()

        def keep(kind: str):
            def callback(msg) -> None:
                with self._lock:
                    self.received[kind].append(msg)
            return callback

        self.node.create_subscription(PointCloud2, f"{node_ns}/cloud", keep("cloud"), reliable)
        self.node.create_subscription(PointCloud2, f"{node_ns}/map", keep("map"), latched)
        self.node.create_subscription(PathMsg, f"{node_ns}/path", keep("path"), reliable)
        self.node.create_subscription(Odometry, f"{node_ns}/odometry", keep("odometry"), reliable)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", keep("diagnostics"), reliable)
        self.save_client = self.node.create_client(Trigger, f"{node_ns}/save_map")
        self.node_ns = node_ns
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, name="demo-spin", daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        while not self._stop.is_set():
            self.executor.spin_once(timeout_sec=0.05)

    def count(self, kind: str) -> int:
        with self._lock:
            return len(self.received[kind])

    def last(self, kind: str):
        with self._lock:
            return self.received[kind][-1] if self.received[kind] else None

    def refiner_ready(self) -> bool:
        return (self.node.count_subscribers("/points") > 0 and self.node.count_subscribers("/odom") > 0
                and self.save_client.service_is_ready())

    def diagnostics(self) -> dict[str, str]:
        with self._lock:
            messages = list(self.received["diagnostics"])
        for msg in reversed(messages):
            for status in msg.status:
                if status.name.startswith("refiner"):
                    return {kv.key: kv.value for kv in status.values}
        return {}

    def save_map(self, timeout_s: float = 30.0):
        future = self.save_client.call_async(self._trigger.Request())
        deadline = time.monotonic() + timeout_s
        while not future.done() and time.monotonic() < deadline:
            time.sleep(0.05)
        if not future.done():
            raise TimeoutError(f"{self.node_ns}/save_map did not answer within {timeout_s} s")
        return future.result()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        self.executor.shutdown()
        self.node.destroy_node()
        self._rclpy.try_shutdown(context=self.context)


def wait_until(predicate, timeout_s: float, period_s: float = 0.1) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(period_s)
    return predicate()


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    t_start = time.monotonic()
    out: Path = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass
    from ament_index_python.packages import get_package_prefix

    from dsmnet_ros.eval import compare
    from dsmnet_ros.io.ply import read_ply
    from dsmnet_ros.io.trajectory import read_tum
    from dsmnet_ros.sim.bagout import write_capture
    from dsmnet_ros.sim.capture import simulate_hpmb, simulate_loop

    # 1. the capture
    t0 = time.monotonic()
    if args.scene == "loop":
        capture = simulate_loop(sensor=args.sensor, seed=args.seed, n_frames=args.frames, odometry=args.odometry)
        what = "a street block driven once around"
    else:
        capture = simulate_hpmb(args.object, sensor=args.sensor, seed=args.seed, n_groups=args.n_groups,
                                odometry=args.odometry)
        what = args.object
    paths = write_capture(capture, out / "capture.mcap", overwrite=True)
    frames = capture.frames_xyz()
    log(f"simulated {what} (seed {args.seed}) with a {args.sensor}: {capture.n_frames} frames, "
        f"median {int(np.median([len(f) for f in frames]))} points/frame, {args.odometry} odometry "
        f"({time.monotonic() - t0:.1f} s) -> {paths['bag']}")
    if not np.all(np.isfinite(capture.T_world_sensor_odom)):
        log(f"error: {args.odometry} odometry diverged on this capture; try --odometry kiss or gt+drift")
        return 1

    # 2. the node
    refined_dir = out / "refined"
    if args.backend == "default":
        from dsmnet_ros.config import DEFAULT_BACKEND

        backend, why = DEFAULT_BACKEND, "the node's default backend"
        scene_params = dict(LOOP_PARAMS if args.scene == "loop" else OBJECT_PARAMS)
    else:
        backend, why = choose_backend(args.backend)
        scene_params = {**(LOOP_PARAMS if args.scene == "loop" else OBJECT_PARAMS), **backend_params(backend)}
    log(f"backend: {backend} ({why})")
    params = {**scene_params, "output.output_dir": str(refined_dir)}
    exe = Path(get_package_prefix("dsmnet_ros")) / "lib" / "dsmnet_ros" / "refiner"
    cmd = [str(exe), "--ros-args"]
    for key, value in params.items():
        cmd += ["-p", f"{key}:={ros_value(value)}"]
    log(f"starting {exe} (ROS_DOMAIN_ID {os.environ.get('ROS_DOMAIN_ID', '0')}, "
        f"DDS profile {os.environ.get('FASTDDS_DEFAULT_PROFILES_FILE', 'default')})")
    node_log = open(out / "refiner.log", "wb")  # noqa: SIM115 - closed in finally
    proc = subprocess.Popen(cmd, stdout=node_log, stderr=subprocess.STDOUT)
    collector = None
    try:
        collector = Collector()
        if not wait_until(lambda: proc.poll() is None and collector.refiner_ready(), 60.0):
            log(f"error: the refiner did not come up within 60 s (see {out / 'refiner.log'})")
            return 1

        # 3. replay the bag into it
        t0 = time.monotonic()
        replay_cmd = [sys.executable, "-m", "dsmnet_ros.tools.cli", "replay", str(paths["bag"]),
                      "--topics", "/points", "/odom", "--rate", str(args.rate), "--wait-for-subscribers", "1",
                      "--quiet"]
        log("replaying /points and /odom: " + " ".join(["dsmnet", *replay_cmd[3:]]))
        try:
            replay = subprocess.run(replay_cmd, capture_output=True, text=True, timeout=args.timeout)
        except subprocess.TimeoutExpired:
            log(f"error: dsmnet replay did not finish within {args.timeout:.0f} s")
            return 1
        if replay.returncode != 0:
            log(f"error: dsmnet replay exited with {replay.returncode}: {replay.stderr.strip()[-500:]}")
            return 1
        log(f"replay done in {time.monotonic() - t0:.1f} s")

        # 4. wait for the node to work through the queue, then save
        n = capture.n_frames
        remaining = max(10.0, args.timeout - (time.monotonic() - t_start))

        def caught_up() -> bool:
            d = collector.diagnostics()
            # a message DDS reports lost on the wire (the node counts it as transport_lost) is
            # one ~/odometry fewer, not a reason to wait forever
            lost = int(d.get("transport_lost", 0))
            return (int(d.get("frames_processed", -1)) >= n - lost and int(d.get("queue_depth_clouds", 1)) == 0
                    and int(d.get("pending_clouds", 1)) == 0 and collector.count("odometry") >= n - lost)

        if not wait_until(caught_up, remaining):
            log(f"error: the refiner did not process all {n} frames in time: {collector.diagnostics()}")
            return 1
        diag = collector.diagnostics()
        if int(diag.get("transport_lost", 0)):
            log(f"note: DDS reported {diag['transport_lost']} message(s) lost in transport (the machine was "
                "too busy for the replay rate); the figures below are from what arrived")
        wait_until(lambda: collector.count("map") > 0, 10.0)
        response = collector.save_map()
        if not response.success:
            log(f"error: save_map failed: {response.message}")
            return 1
        log(f"save_map: {response.message}")
        counts = {k: collector.count(k) for k in ("cloud", "map", "path", "odometry")}
        last_map = collector.last("map")
        last_path = collector.last("path")
        log(f"received {counts['cloud']} ~/cloud, {counts['map']} ~/map "
            f"({last_map.width if last_map is not None else 0} points), {counts['path']} ~/path "
            f"({len(last_path.poses) if last_path is not None else 0} poses), {counts['odometry']} ~/odometry; "
            f"node: {diag.get('keyframes')} keyframes, {diag.get('windows')} windows, {diag.get('dropped')} dropped, "
            f"window latency p50 {float(diag.get('window_latency_p50_s', 'nan')):.3f} s")
        frame_ids = sorted({m.header.frame_id for kind in ("cloud", "path", "odometry")
                            for m in collector.received[kind][-1:]})
    finally:
        if collector is not None:
            collector.close()
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        node_log.close()
    log(f"refiner exited with status {proc.returncode}")

    # 5. before / after
    if args.scene == "loop":
        from dsmnet_ros.config import RefinerConfig

        map_voxel, tau = RefinerConfig().map.voxel_size_m, LOOP_TAU_M
    else:
        map_voxel, tau = float(OBJECT_PARAMS["map.voxel_size_m"]), None
    refined_points = read_ply(refined_dir / "map.ply")["points"]
    refined_stamps, refined_poses = read_tum(refined_dir / "trajectory.tum")
    # the input odometry's map over the same keyframes the refiner kept
    index = {int(st): i for i, st in enumerate(capture.stamps_ns)}
    kf = np.array([index[int(st)] for st in refined_stamps if int(st) in index], dtype=np.int64)
    raw_points = compare.fused_map([frames[i] for i in kf], capture.T_world_sensor_odom[kf], map_voxel)
    gt = capture.gt_surface
    scores = [
        compare.score_map(f"raw ({args.odometry} odometry)", raw_points, gt, capture.stamps_ns[kf],
                          capture.T_world_sensor_odom[kf], capture.stamps_ns, capture.T_world_sensor_gt, tau=tau),
        compare.score_map(f"refined ({backend})", refined_points, gt, refined_stamps, refined_poses,
                          capture.stamps_ns, capture.T_world_sensor_gt, tau=tau),
    ]
    trajectories = {scores[0].label: capture.T_world_sensor_odom[kf, :3, 3],
                    scores[1].label: refined_poses[:, :3, 3], "ground truth": capture.T_world_sensor_gt[kf, :3, 3]}
    f_name = "F@10cm" if args.scene == "loop" else "F-score@1%"
    figure = compare.plot_maps(out / "demo_maps.png", gt, {scores[0].label: raw_points,
                                                           scores[1].label: refined_points},
                               title=f"{what} seed {args.seed}, {args.sensor}, {capture.n_frames} frames: "
                                     f"{f_name} {scores[0].fscore:.3f} -> {scores[1].fscore:.3f}, "
                                     f"ATE {scores[0].ate_mm / 1000:.3f} -> {scores[1].ate_mm / 1000:.3f} m",
                               trajectories=trajectories, tau=tau)
    table = compare.table(scores)
    end_to_start = {}
    if args.scene == "loop":
        rel_gt = np.linalg.inv(capture.T_world_sensor_gt[kf[0]]) @ capture.T_world_sensor_gt[kf[-1]]
        for label, T in ((scores[0].label, capture.T_world_sensor_odom[kf]), (scores[1].label, refined_poses)):
            rel = np.linalg.inv(T[0]) @ T[-1]
            end_to_start[label] = float(np.linalg.norm(rel[:3, 3] - rel_gt[:3, 3]))
        table += "\n\nEnd-to-start error (the last keyframe relative to the first, against the truth): " + \
            "; ".join(f"{k} {v:.3f} m" for k, v in end_to_start.items())
    print()
    print(table)
    print()
    summary = {
        "capture": {"scene": args.scene, "object": args.object if args.scene == "object" else "street block",
                    "seed": args.seed, "sensor": args.sensor, "odometry": args.odometry,
                    "n_frames": int(capture.n_frames), "bag": str(paths["bag"])},
        "backend": backend, "backend_choice": why, "params": params, "received": counts,
        "output_frame_ids": frame_ids, "diagnostics": diag, "scores": compare.scores_as_dicts(scores),
        "end_to_start_m": end_to_start,
        "files": {"map": str(refined_dir / "map.ply"), "trajectory": str(refined_dir / "trajectory.tum"),
                  "figure": str(figure)},
        "wall_s": time.monotonic() - t_start,
    }
    from dsmnet_ros.io.atomic import atomic_write_text

    atomic_write_text(out / "summary.json", json.dumps(summary, indent=1, default=str) + "\n")
    if args.results is not None:
        from dsmnet_ros.eval.results_doc import update_section
        from dsmnet_ros.io.atomic import atomic_write_bytes

        atomic_write_bytes(args.results.parent / "demo_maps.png", figure.read_bytes())
        update_section(args.results, "demo", "\n".join([
            "## Demo (`make demo`)", "",
            f"Command: `make demo` (= `python launch_scripts/demo.py`), {summary['wall_s']:.0f} s here. "
            f"{what} seed {args.seed}, {args.sensor}, {capture.n_frames} frames, {args.odometry} odometry, "
            f"refined by the `{backend}` backend in the installed refiner node over loopback DDS.", "",
            table, "", "![raw vs refined maps against ground truth](demo_maps.png)", ""]))
    gained = scores[1].fscore - scores[0].fscore
    log(f"{f_name} {scores[0].fscore:.3f} -> {scores[1].fscore:.3f} ({'+' if gained >= 0 else ''}{gained:.3f}), "
        f"ATE {scores[0].ate_mm / 1000:.3f} -> {scores[1].ate_mm / 1000:.3f} m; "
        f"wrote {figure}, {out / 'summary.json'}, {refined_dir / 'map.ply'}, {refined_dir / 'trajectory.tum'} "
        f"({summary['wall_s']:.0f} s)")
    return 0 if proc.returncode == 0 else 1


if __name__ == "__main__":
    from dsmnet_ros.errors import DsmnetError

    try:
        sys.exit(main())
    except DsmnetError as err:  # a bad option value (e.g. --frames too short for a loop): one line
        print(f"[demo] error: {err}", file=sys.stderr)
        sys.exit(2)
