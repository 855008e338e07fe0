"""``dsmnet evaluate``: held-out PCR and PCS tables for a weights file.

    dsmnet evaluate --data-dir /tmp/dsmnet_eval_data --generate --markdown docs/MODEL_eval.md

The held-out sets are built from EVAL_SEEDS objects (never seen in training): small-residual
pairs (<= 5 deg, 0.2 m), large-rotation pairs (<= 180 deg, 0.5 m) and sampling sets. Results
go to a JSON (``--json``) and a markdown file (``--markdown``) and are printed.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from dsmnet_ros.errors import ConfigError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--weights", default=None, help="weights file (default: the shipped weights)")
    parser.add_argument("--device", default="cpu", help="cpu | cuda | auto")
    parser.add_argument("--iterations", type=int, default=2, help="cycle iterations T")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    parser.add_argument("--data-dir", default="/tmp/dsmnet_eval_data", help="held-out sets (built with --generate)")
    parser.add_argument("--generate", action="store_true", help="build the held-out sets from EVAL_SEEDS first")
    parser.add_argument("--sensor", default="vlp16")
    parser.add_argument("--n-pairs", type=int, default=100,
                        help="pairs per regime (small, large; the odometry regime scores all its pairs)")
    parser.add_argument("--n-sets", type=int, default=50, help="sampling sets")
    parser.add_argument("--data-seed", type=int, default=100, help="rng seed of the held-out sets")
    parser.add_argument("--regimes", default="small,large",
                        help="comma-separated registration regimes: small, large, odometry (pairs whose priors "
                             "are the icp/gicp/kiss runners' residuals on EVAL_SEEDS captures, per scale and runner)")
    parser.add_argument("--odometry-object-seeds", type=int, nargs="*", default=[10001],
                        help="EVAL_SEEDS of the odometry regime's HPMB captures (one per object name)")
    parser.add_argument("--odometry-street-seeds", type=int, nargs="*", default=[10011, 10012],
                        help="EVAL_SEEDS of the odometry regime's street drives")
    parser.add_argument("--odometry-pairs-per-capture", type=int, default=8,
                        help="odometry regime: pairs per object capture and runner (street: 2.5x this)")
    parser.add_argument("--skip-sampling", action="store_true")
    parser.add_argument("--windows", type=int, default=0,
                        help="also refine this many simulated 5-frame HPMB windows with perturbed priors")
    parser.add_argument("--json", default=None, help="write the results JSON here")
    parser.add_argument("--markdown", default=None, help="write the markdown tables here")


def run(args: argparse.Namespace) -> int:
    import torch

    from dsmnet_ros.eval.model_eval import (
        evaluate_registration,
        evaluate_sampling,
        evaluate_windows,
        group_table,
        odometry_pair_groups,
        registration_table,
        sampling_table,
        windows_table,
    )
    from dsmnet_ros.io.atomic import atomic_write_text
    from dsmnet_ros.model.data import RegistrationData, SamplingData
    from dsmnet_ros.model.inference import DSMNetInference
    from dsmnet_ros.sim.splits import EVAL_SEEDS

    regimes = [r for r in args.regimes.split(",") if r]
    for r in regimes:
        if r not in ("small", "large", "odometry"):
            raise ConfigError(f"--regimes: unknown regime {r!r} (small, large, odometry)")
    torch.set_num_threads(args.threads)
    data_dir = Path(args.data_dir)
    if args.generate:
        from dsmnet_ros.sim.datasets import generate_registration_set, generate_sampling_set

        for i, regime in enumerate(regimes):
            if regime == "odometry":
                from dsmnet_ros.sim.datasets import generate_odometry_registration_set

                generate_odometry_registration_set(
                    data_dir / "registration_odometry", object_seeds=args.odometry_object_seeds,
                    street_seeds=args.odometry_street_seeds, pairs_per_capture=args.odometry_pairs_per_capture,
                    street_pairs_per_capture=int(2.5 * args.odometry_pairs_per_capture), sensor=args.sensor,
                    rng_seed=args.data_seed + i, split="eval")
                continue
            generate_registration_set(data_dir / f"registration_{regime}", n_pairs=args.n_pairs, regime=regime,
                                      sensor=args.sensor, seeds=EVAL_SEEDS, rng_seed=args.data_seed + i)
        if not args.skip_sampling:
            generate_sampling_set(data_dir / "sampling", n_sets=args.n_sets, sensor=args.sensor, seeds=EVAL_SEEDS,
                                  rng_seed=args.data_seed + 10)
    model = DSMNetInference.from_weights(args.weights, device=args.device, iterations=args.iterations,
                                         num_threads=args.threads)
    results: dict = {"weights": str(args.weights or "shipped"), "iterations": args.iterations,
                     "sensor": args.sensor, "registration": {}, "sampling": None}
    md = [f"Weights: `{args.weights or 'shipped'}`, T = {args.iterations}, sensor {args.sensor}, "
          f"{args.threads} thread(s), EVAL_SEEDS objects.", ""]
    default_max_correction = model.model.config.pcr.max_correction_deg
    for regime in regimes:
        data = RegistrationData.load(data_dir / f"registration_{regime}")
        if data.manifest.get("split") not in (None, "eval"):
            raise ConfigError(f"registration_{regime} split is {data.manifest.get('split')!r}, expected 'eval'")
        t0 = time.perf_counter()
        # small residuals: DSMNet refines its prior (corrections <= 10 deg, the default); large
        # rotations are a global registration problem: let RANSAC propose any rotation
        model.model.config.pcr.max_correction_deg = 180.0 if regime == "large" else default_max_correction
        correction = model.model.config.pcr.max_correction_deg
        if regime == "odometry":
            groups = odometry_pair_groups(data_dir / "registration_odometry")
            summary = evaluate_registration(model, data, groups=groups)
            md += [f"### PCR on odometry residuals ({summary['identity']['n']} pairs: frame a at its true pose, "
                   "frame a + d (d = 1..4) placed by the runner; identity = the runner's own prior; "
                   f"DSMNet max_correction_deg = {correction:g})", "",
                   registration_table(summary), "", group_table(summary), ""]
        else:
            summary = evaluate_registration(model, data, limit=args.n_pairs)
            limits = data.manifest.get("regime_limits", {})
            md += [f"### PCR, {regime} regime ({summary['identity']['n']} pairs, rotation <= "
                   f"{limits.get('max_rotation_deg', '?')} deg, translation <= {limits.get('max_translation_m', '?')} "
                   f"m; DSMNet max_correction_deg = {correction:g})", "", registration_table(summary), ""]
        results["registration"][regime] = summary
        print(f"registration {regime}: {time.perf_counter() - t0:.0f} s", flush=True)
    if not args.skip_sampling:
        data = SamplingData.load(data_dir / "sampling")
        summary = evaluate_sampling(model, data, limit=args.n_sets)
        results["sampling"] = summary
        md += [f"### PCS ({summary['fps']['n']} sets, output size = clean target size)", "",
               sampling_table(summary), ""]
    if args.windows > 0:
        model.model.config.pcr.max_correction_deg = default_max_correction
        summary = evaluate_windows(model, n_windows=args.windows, sensor=args.sensor)
        results["windows"] = summary
        md += ["### 5-frame HPMB windows (frame 0 anchor, priors of frames 1-4 perturbed by 1.5 deg / 4 cm "
               "per axis; mean over frames 1-4)", "", windows_table(summary), ""]
    text = "\n".join(md)
    print(text)
    if args.json:
        atomic_write_text(args.json, json.dumps(results, indent=2) + "\n")
    if args.markdown:
        atomic_write_text(args.markdown, text + "\n")
    return 0
