"""``dsmnet simulate``: HPMB object captures, vehicle-scale drives, a street loop, a corridor and training sets.

Examples (docs/SIMULATOR.md has more)::

    dsmnet simulate hpmb --object quadruped --sensor vlp16 --odometry gicp --seed 0 --out capture.mcap
    dsmnet simulate vehicle --sensor hdl64 --frames 100 --odometry kiss --out drive.mcap
    dsmnet simulate corridor --frames 200 --odometry gt+noise --out corridor.mcap
    dsmnet simulate loop --frames 200 --speed 7 --odometry gt+drift --out loop.mcap
    dsmnet simulate trainset --kind registration --regime small --count 5000 --out data/reg_small
    dsmnet simulate trainset --kind sampling --count 2000 --out data/sampling
"""
from __future__ import annotations

import argparse
import sys
import time

from dsmnet_ros.odometry.drift import DriftModel, PoseNoiseModel
from dsmnet_ros.sim.capture import ODOMETRY_SOURCES
from dsmnet_ros.sim.objects import OBJECT_NAMES
from dsmnet_ros.sim.sensors import SENSOR_NAMES


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="what", metavar="WHAT", required=True)

    hpmb = sub.add_parser("hpmb", help="an object at 2 m, rail of 18 groups x 5 cm, turntable 5 x 5 deg per group")
    hpmb.add_argument("--object", default="quadruped", choices=OBJECT_NAMES,
                      help="procedural object (default quadruped)")
    hpmb.add_argument("--mesh", default=None, help="a PLY/OBJ/OFF/STL mesh file to scan instead of --object")
    hpmb.add_argument("--sensor", default="vlp16", choices=SENSOR_NAMES)
    hpmb.add_argument("--groups", type=int, default=18, help="rail groups (default 18)")
    hpmb.add_argument("--turns", type=int, default=5, help="turntable turns per group (default 5)")
    hpmb.add_argument("--rail-step", type=float, default=0.05, help="rail step in metres (default 0.05)")
    hpmb.add_argument("--turn-step", type=float, default=5.0, help="turntable step in degrees (default 5)")
    hpmb.add_argument("--distance", type=float, default=2.0, help="sensor to turntable axis in metres (default 2)")
    _common_capture(hpmb)

    vehicle = sub.add_parser("vehicle", help="a KITTI-like drive through a street scene at 10 Hz")
    vehicle.add_argument("--sensor", default="hdl64", choices=SENSOR_NAMES)
    vehicle.add_argument("--frames", type=int, default=100, help="number of frames (default 100)")
    vehicle.add_argument("--speed", type=float, default=8.0, help="driving speed in m/s (default 8)")
    vehicle.add_argument("--motion-distortion", action="store_true",
                         help="the sensor moves during each revolution (points in their firing-time frame)")
    _common_capture(vehicle)

    corridor = sub.add_parser("corridor", help="a robot down a long corridor with few features along its axis")
    corridor.add_argument("--sensor", default="vlp16", choices=SENSOR_NAMES)
    corridor.add_argument("--frames", type=int, default=200, help="number of frames (default 200)")
    corridor.add_argument("--speed", type=float, default=1.0, help="walking speed in m/s (default 1)")
    corridor.add_argument("--length", type=float, default=None,
                          help="corridor length in metres (default 50, or longer when the walk needs it)")
    corridor.add_argument("--width", type=float, default=2.5, help="corridor width in metres (default 2.5)")
    corridor.add_argument("--height", type=float, default=3.0, help="corridor height in metres (default 3)")
    corridor.add_argument("--doors", type=int, default=4, help="door recesses along the corridor (default 4)")
    corridor.add_argument("--motion-distortion", action="store_true",
                          help="the sensor moves during each revolution (points in their firing-time frame)")
    _common_capture(corridor)

    loop = sub.add_parser("loop", help="one drive around a city block, back to the start (a loop closure)")
    loop.add_argument("--sensor", default="vlp16", choices=SENSOR_NAMES)
    loop.add_argument("--frames", type=int, default=200, help="number of frames (default 200)")
    loop.add_argument("--speed", type=float, default=7.0, help="driving speed in m/s (default 7)")
    loop.add_argument("--overlap", type=float, default=0.0,
                      help="metres driven on past the start (default 0: the last frame is at the start)")
    loop.add_argument("--motion-distortion", action="store_true",
                      help="the sensor moves during each revolution (points in their firing-time frame)")
    _common_capture(loop)

    trainset = sub.add_parser("trainset", help="registration pairs or sampling sets for training the model")
    trainset.add_argument("--kind", required=True, choices=("registration", "sampling"))
    trainset.add_argument("--count", type=int, required=True, help="number of pairs / sets")
    trainset.add_argument("--regime", default="small", choices=("small", "large"), help="registration only")
    trainset.add_argument("--sensor", default="vlp16", choices=SENSOR_NAMES)
    trainset.add_argument("--split", default="train", choices=("train", "eval"),
                          help="object seeds: train = TRAIN_SEEDS (default), eval = EVAL_SEEDS")
    trainset.add_argument("--n-points", type=int, default=2048, help="registration: points per view (default 2048)")
    trainset.add_argument("--frames-per-set", type=int, default=5, help="sampling: frames stacked (default 5)")
    trainset.add_argument("--n-input", type=int, default=4096, help="sampling: input points (default 4096)")
    trainset.add_argument("--n-target", type=int, default=2048, help="sampling: target points (default 2048)")
    trainset.add_argument("--target-views", default="same", choices=("same", "complete"),
                          help="sampling: target from the input's viewpoints (default) or all around")
    trainset.add_argument("--rng-seed", type=int, default=0)
    trainset.add_argument("--out", required=True, help="output directory")
    trainset.add_argument("--quiet", action="store_true", help="no progress bar")


def _common_capture(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--odometry", default="gt", choices=ODOMETRY_SOURCES, help="source of /odom (default gt)")
    parser.add_argument("--drift-rotation-deg", type=float, default=DriftModel.rotation_sigma_deg,
                        help="gt+drift: white rotation noise per frame in degrees")
    parser.add_argument("--drift-translation-per-m", type=float, default=DriftModel.translation_sigma_per_m,
                        help="gt+drift: white translation noise per metre travelled")
    parser.add_argument("--noise-translation-m", type=float, default=PoseNoiseModel.translation_sigma_m,
                        help="gt+noise: white noise on each pose, sigma per axis in metres (default 0.05)")
    parser.add_argument("--noise-rotation-deg", type=float, default=PoseNoiseModel.rotation_sigma_deg,
                        help="gt+noise: white noise on each pose, sigma per axis in degrees (default 0.5)")
    parser.add_argument("--seed", type=int, default=0, help="object/scene and noise seed (default 0)")
    parser.add_argument("--out", required=True, help="output .mcap file, or a bag directory")
    parser.add_argument("--storage", default="mcap", choices=("mcap", "sqlite3"))
    parser.add_argument("--overwrite", action="store_true", help="replace an existing output")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


class _Bar:
    """Progress on stderr, one stage at a time (library code reports through a callback).

    A tqdm bar on a terminal; otherwise (logs, CI) one line per finished stage.
    """

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled and sys.stderr is not None
        self.interactive = self.enabled and sys.stderr.isatty()
        self._bar = None
        self._stage = None
        self._t_stage = 0.0

    def __call__(self, stage: str, done: int, total: int) -> None:
        if not self.enabled:
            return
        if stage != self._stage:
            self.close()
            self._stage = stage
            self._t_stage = time.perf_counter()
            if self.interactive:
                from tqdm import tqdm

                self._bar = tqdm(total=total, desc=stage, unit="frame", file=sys.stderr, leave=False)
        if self._bar is not None:
            self._bar.n = done
            self._bar.refresh()
        elif done == total:
            print(f"  {stage}: {done}/{total} in {time.perf_counter() - self._t_stage:.1f} s", file=sys.stderr)
            self._stage = None

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None


def run(args: argparse.Namespace) -> int:
    if args.what == "trainset":
        return _run_trainset(args)
    from dsmnet_ros.io.bags import BagError
    from dsmnet_ros.sim.bagout import capture_paths, write_capture
    from dsmnet_ros.sim.capture import simulate_corridor, simulate_hpmb, simulate_loop, simulate_vehicle

    bag_path = capture_paths(args.out)["bag"]
    if bag_path.exists() and not args.overwrite:
        raise BagError(f"output {str(bag_path)!r} exists already (pass --overwrite)")
    if args.overwrite:  # replace only what simulate itself writes, never a user's folder or file
        from dsmnet_ros.io.atomic import check_replaceable

        kinds = {"bag": "bag", "gt_surface": "ply", "gt_tum": "tum", "odom_tum": "tum", "meta": "json"}
        for key, path in capture_paths(args.out).items():
            check_replaceable(path, kinds[key], option=key)
    drift = DriftModel(rotation_sigma_deg=args.drift_rotation_deg, translation_sigma_per_m=args.drift_translation_per_m)
    noise = PoseNoiseModel(translation_sigma_m=args.noise_translation_m, rotation_sigma_deg=args.noise_rotation_deg)
    bar = _Bar(not args.quiet)
    t_start = time.perf_counter()
    try:
        if args.what == "hpmb":
            capture = simulate_hpmb(args.object, sensor=args.sensor, seed=args.seed, n_groups=args.groups,
                                    turns_per_group=args.turns, rail_step_m=args.rail_step,
                                    turn_step_deg=args.turn_step, distance_m=args.distance, odometry=args.odometry,
                                    mesh_path=args.mesh, drift=drift, noise=noise, progress=bar)
        elif args.what == "corridor":
            capture = simulate_corridor(sensor=args.sensor, seed=args.seed, n_frames=args.frames,
                                        speed_mps=args.speed, odometry=args.odometry, drift=drift, noise=noise,
                                        length_m=args.length, width_m=args.width, height_m=args.height,
                                        n_doors=args.doors, motion_distortion=args.motion_distortion, progress=bar)
        elif args.what == "loop":
            capture = simulate_loop(sensor=args.sensor, seed=args.seed, n_frames=args.frames, speed_mps=args.speed,
                                    odometry=args.odometry, drift=drift, noise=noise, overlap_m=args.overlap,
                                    motion_distortion=args.motion_distortion, progress=bar)
        else:
            capture = simulate_vehicle(sensor=args.sensor, seed=args.seed, n_frames=args.frames,
                                       speed_mps=args.speed, odometry=args.odometry, drift=drift, noise=noise,
                                       motion_distortion=args.motion_distortion, progress=bar)
        bar("write bag", 0, 1)
        paths = write_capture(capture, args.out, storage=args.storage, overwrite=args.overwrite)
        bar("write bag", 1, 1)
    finally:
        bar.close()
    meta = capture.metadata
    print(f"wrote {paths['bag']}: {capture.n_frames} frames of {meta['sensor']['name']} "
          f"({meta['points_per_frame']['median']:.0f} points median), odometry {args.odometry}, "
          f"gt surface {len(capture.gt_surface)} points, {time.perf_counter() - t_start:.1f} s")
    for key in ("gt_surface", "gt_tum", "odom_tum", "meta"):
        print(f"  {key}: {paths[key]}")
    return 0


def _run_trainset(args: argparse.Namespace) -> int:
    from dsmnet_ros.sim.datasets import generate_registration_set, generate_sampling_set
    from dsmnet_ros.sim.splits import EVAL_SEEDS, TRAIN_SEEDS

    seeds = TRAIN_SEEDS if args.split == "train" else EVAL_SEEDS
    bar = _Bar(not args.quiet)
    t_start = time.perf_counter()

    def progress(done: int, total: int) -> None:
        bar(args.kind, done, total)

    try:
        if args.kind == "registration":
            path = generate_registration_set(args.out, n_pairs=args.count, regime=args.regime, sensor=args.sensor,
                                             seeds=seeds, n_points=args.n_points, rng_seed=args.rng_seed,
                                             progress=progress)
        else:
            path = generate_sampling_set(args.out, n_sets=args.count, frames_per_set=args.frames_per_set,
                                         n_input=args.n_input, n_target=args.n_target, sensor=args.sensor,
                                         seeds=seeds, rng_seed=args.rng_seed, target_views=args.target_views,
                                         progress=progress)
    finally:
        bar.close()
    print(f"wrote {path} and {path.parent / 'manifest.json'}: {args.count} {args.kind} samples "
          f"({args.split} seeds), {time.perf_counter() - t_start:.1f} s")
    return 0
