"""``dsmnet train``: train DSMNet on the simulator's training sets and write the weights.

    dsmnet train --generate --data-dir /tmp/dsmnet_data --out dsmnet_ros/model/weights/dsmnet_small.pt

With ``--generate`` the training sets are (re)built first from TRAIN_SEEDS objects with the
given sizes and seeds; otherwise ``--registration`` / ``--sampling`` point at existing sets.
The loss log (CSV), the curves (PNG) and the checkpoint go to ``--log-dir``; ``--resume`` picks
a checkpoint up where it stopped. The JSON beside the weights records data, seed and settings.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from dsmnet_ros.errors import ConfigError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--generate", action="store_true", help="build the training sets first (TRAIN_SEEDS)")
    parser.add_argument("--data-dir", default="/tmp/dsmnet_train_data", help="where --generate writes the sets")
    parser.add_argument("--n-pairs", type=int, default=4000, help="registration pairs to generate")
    parser.add_argument("--n-sets", type=int, default=1000, help="sampling sets to generate")
    parser.add_argument("--sensor", default="vlp16", help="simulated sensor of the training sets")
    parser.add_argument("--data-seed", type=int, default=0, help="rng seed of the generated sets")
    parser.add_argument("--min-points", type=int, default=64,
                        help="--generate: fewest points a view of a registration pair may have")
    parser.add_argument("--odometry-object-seeds", type=int, nargs="*", default=[],
                        help="with --generate: also build odometry-residual pairs (icp, gicp, kiss) from one HPMB "
                             "capture per object name and seed (TRAIN_SEEDS) -> <data-dir>/registration_odometry")
    parser.add_argument("--odometry-street-seeds", type=int, nargs="*", default=[],
                        help="with --generate: ... and from one VLP-16 street drive per seed (TRAIN_SEEDS)")
    parser.add_argument("--odometry-pairs-per-capture", type=int, default=40,
                        help="odometry pairs per object capture and method")
    parser.add_argument("--odometry-street-pairs-per-capture", type=int, default=60,
                        help="odometry pairs per street drive and method")
    parser.add_argument("--registration", nargs="+",
                        help="directories holding pairs.npz, drawn from as one set (default: <data-dir>/registration, "
                             "plus <data-dir>/registration_odometry when it was generated)")
    parser.add_argument("--sampling", help="directory holding sampling.npz (default: <data-dir>/sampling)")
    parser.add_argument("--out", default=None, help="weights file to write (default: the shipped weights path)")
    parser.add_argument("--log-dir", default=None, help="CSV/PNG/checkpoint directory (default: beside --out)")
    parser.add_argument("--config", choices=("small", "tiny"), default="small", help="architecture preset")
    parser.add_argument("--steps", type=int, default=2000, help="optimizer steps (PCR and PCS alternate)")
    parser.add_argument("--max-minutes", type=float, default=None, help="stop early after this wall time")
    parser.add_argument("--pcr-batch", type=int, default=8)
    parser.add_argument("--pcs-batch", type=int, default=4)
    parser.add_argument("--lr", type=float, default=2e-3)
    parser.add_argument("--seed", type=int, default=0, help="training seed (torch and numpy)")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch CPU threads (1: on a shared 2-core machine more threads spin and slow down)")
    parser.add_argument("--checkpoint-every", type=int, default=100)
    parser.add_argument("--resume", default=None, help="checkpoint.pt to resume from")
    parser.add_argument("--init", default=None,
                        help="weights file to start from (fine-tuning; fresh optimizer and schedule)")


def run(args: argparse.Namespace) -> int:
    from dsmnet_ros.model.config import ModelConfig, tiny_config
    from dsmnet_ros.model.training import TrainSettings, train
    from dsmnet_ros.model.weights import SHIPPED_WEIGHTS

    data_dir = Path(args.data_dir)
    odometry = bool(args.odometry_object_seeds or args.odometry_street_seeds)
    reg_dirs = [Path(d) for d in args.registration] if args.registration else \
        [data_dir / "registration"] + ([data_dir / "registration_odometry"] if odometry else [])
    samp_dir = Path(args.sampling) if args.sampling else data_dir / "sampling"
    if args.generate:
        from dsmnet_ros.sim.datasets import generate_registration_set, generate_sampling_set

        if args.n_pairs < 1 or args.n_sets < 1:
            raise ConfigError(f"--n-pairs={args.n_pairs} and --n-sets={args.n_sets} must be >= 1")
        print(f"generating {args.n_pairs} registration pairs -> {data_dir / 'registration'}", flush=True)
        generate_registration_set(data_dir / "registration", n_pairs=args.n_pairs, regime="small",
                                  sensor=args.sensor, rng_seed=args.data_seed, min_points=args.min_points)
        if odometry:
            from dsmnet_ros.sim.datasets import generate_odometry_registration_set

            print(f"generating odometry-residual pairs -> {data_dir / 'registration_odometry'}", flush=True)
            generate_odometry_registration_set(
                data_dir / "registration_odometry", object_seeds=args.odometry_object_seeds,
                street_seeds=args.odometry_street_seeds, sensor=args.sensor, rng_seed=args.data_seed + 2,
                pairs_per_capture=args.odometry_pairs_per_capture,
                street_pairs_per_capture=args.odometry_street_pairs_per_capture)
        print(f"generating {args.n_sets} sampling sets -> {samp_dir}", flush=True)
        generate_sampling_set(samp_dir, n_sets=args.n_sets, sensor=args.sensor, rng_seed=args.data_seed + 1)
    out = Path(args.out) if args.out else SHIPPED_WEIGHTS
    log_dir = Path(args.log_dir) if args.log_dir else out.parent / f"{out.stem}_log"
    config = tiny_config() if args.config == "tiny" else ModelConfig()
    settings = TrainSettings(steps=args.steps, max_minutes=args.max_minutes, pcr_batch=args.pcr_batch,
                             pcs_batch=args.pcs_batch, lr=args.lr, seed=args.seed, num_threads=args.threads,
                             checkpoint_every=args.checkpoint_every)
    command = "dsmnet train " + " ".join(sys.argv[2:]) if len(sys.argv) > 2 else "dsmnet train"
    meta = train(registration_dir=reg_dirs, sampling_dir=samp_dir, out_path=out, log_dir=log_dir, config=config,
                 settings=settings, resume=args.resume, init=args.init,
                 extra_meta={"command": command, "generate": bool(args.generate), "data_seed": args.data_seed,
                             "n_pairs": args.n_pairs, "n_sets": args.n_sets, "sensor": args.sensor},
                 log=lambda line: print(line, flush=True))
    print(f"wrote {out} ({meta['trained_steps']} steps, {meta['training_time_min']} min); logs in {log_dir}")
    return 0
