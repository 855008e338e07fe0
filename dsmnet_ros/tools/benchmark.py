"""``dsmnet benchmark``: DSMNet vs classical post-processing on simulated HPMB-like captures.

Examples::

    dsmnet benchmark                      # the default set (docs/RESULTS.md), <= 30 min here
    dsmnet benchmark --quick              # ~1 min smoke run (= --preset quick)
    dsmnet benchmark --objects chair lamp --sensors vlp16 --odometries gicp --methods none mls
    dsmnet benchmark --quick --profile auto   # the settings 'auto' picks, instead of the hand-set ones

The logic lives in :mod:`dsmnet_ros.eval.benchmark`; this module only parses arguments, prints
the tables and writes the files (atomically).
"""
from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

from dsmnet_ros.eval import benchmark as bench
from dsmnet_ros.eval.results_doc import update_section
from dsmnet_ros.io.atomic import atomic_write_text


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", choices=("default", "quick"), default="default",
                        help="base set of objects/sensors/odometries (default: the RESULTS.md set)")
    parser.add_argument("--quick", action="store_true", help="shorthand for --preset quick (~1 min)")
    parser.add_argument("--objects", nargs="+", help="object names (dsmnet_ros.sim.objects)")
    parser.add_argument("--seeds", nargs="+", type=int, help="held-out object seeds (EVAL_SEEDS)")
    parser.add_argument("--sensors", nargs="+", choices=bench.SENSORS)
    parser.add_argument("--odometries", nargs="+", choices=bench.ODOMETRIES, help="preprocessing")
    parser.add_argument("--methods", nargs="+", choices=bench.METHODS, help="post-processing")
    parser.add_argument("--n-groups", type=int, help="rail groups of the HPMB protocol (18 in the paper)")
    parser.add_argument("--dsmnet-weights", type=Path, help="weights file of the dsmnet backend (default: shipped)")
    parser.add_argument("--no-vehicle", action="store_true", help="skip the vehicle-scale table")
    parser.add_argument("--vehicle-frames", type=int, help="frames of the vehicle-scale sequence")
    parser.add_argument("--vehicle-odometries", nargs="+", choices=bench.ODOMETRIES, help="vehicle-scale odometries")
    parser.add_argument("--results", type=Path, default=Path("docs/RESULTS.md"),
                        help="markdown file whose benchmark section is (re)written (default: docs/RESULTS.md)")
    parser.add_argument("--chart", type=Path, default=None,
                        help="PNG bar chart (default: benchmark_fscore.png beside --results)")
    parser.add_argument("--json", type=Path, default=None,
                        help="raw rows as JSON (default: out/benchmark/benchmark_results.json)")
    parser.add_argument("--profile", choices=bench.PROFILE_MODES, default="scale",
                        help="settings: 'scale' (default) sets each table's profile file "
                             "(config/profiles/object.yaml, vehicle.yaml) explicitly, the hand-set "
                             "settings; 'auto', 'object' or 'vehicle' gives that profile to the core "
                             "with nothing else set, as a user's run without flags ('auto')")
    parser.add_argument("--suite", choices=("train", "eval"), default=None,
                        help="run the pose-graph scenario suite instead (dsmnet_ros.eval.suite): "
                             "objects, a corridor, a street loop and a street x gt+noise, gt+small, "
                             "gt+drift, real odometry and a good stack that jumps or stalls once; "
                             "'train' builds it from training seeds (for tuning), "
                             "'eval' from evaluation seeds (the table in --results)")
    parser.add_argument("--suite-backends", nargs="+", default=["passthrough", "gicp"],
                        help="backends of the suite (default: passthrough gicp)")
    parser.add_argument("--suite-cases", nargs="+", default=None,
                        help="scene:odometry cases of the suite (default: all 17)")
    parser.add_argument("--suite-seeds", nargs="+", type=int, default=None,
                        help="seeds of the suite (default: the split's first)")
    parser.add_argument("--workers", type=int, default=None,
                        help="run the grid's captures on the batch engine (Ray), N at once; default: "
                             "one after another in this process (the same rows either way)")
    parser.add_argument("--address", default=None,
                        help="with --workers: join this Ray cluster ('auto', HOST:PORT, ray://HOST:10001)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--quiet", action="store_true", help="print only the final tables")


def config_from_args(args: argparse.Namespace) -> bench.BenchmarkConfig:
    config = bench.preset("quick" if args.quick else args.preset)
    if args.objects:
        config.objects = list(args.objects)
    if args.seeds:
        config.seeds = list(args.seeds)
    if args.sensors:
        config.sensors = list(args.sensors)
    if args.odometries:
        config.odometries = list(args.odometries)
    if args.methods:
        config.methods = list(args.methods)
    if args.n_groups is not None:
        config.n_groups = args.n_groups
    if args.dsmnet_weights is not None:
        if not args.dsmnet_weights.is_file():
            raise FileNotFoundError(f"--dsmnet-weights {args.dsmnet_weights} does not exist")
        config.backend_overrides["dsmnet"] = {"weights": str(args.dsmnet_weights)}
    config.profile = args.profile
    if args.no_vehicle:
        config.vehicle = False
    if args.vehicle_frames is not None:
        config.vehicle_frames = args.vehicle_frames
    if args.vehicle_odometries:
        config.vehicle_odometries = list(args.vehicle_odometries)
    return config.validate()


def run(args: argparse.Namespace) -> int:
    try:
        import torch

        torch.set_num_threads(max(1, args.threads))
    except ImportError:
        pass
    if args.suite is not None:
        return run_suite(args)
    config = config_from_args(args)
    log = None if args.quiet else (lambda msg: print(msg, flush=True))
    if args.workers is not None and args.workers < 1:
        raise bench.BenchmarkError(f"--workers must be >= 1, got {args.workers}")
    results = bench.run_benchmark(config, log=log, workers=args.workers, address=args.address)
    command = "dsmnet benchmark " + " ".join(shlex.quote(a) for a in sys.argv[2:]) if len(sys.argv) > 2 \
        else "dsmnet benchmark"
    results_path: Path = args.results
    chart = args.chart or results_path.with_name("benchmark_fscore.png")
    raw = args.json or Path("out") / "benchmark" / "benchmark_results.json"
    bench.plot_fscore_bars(results, chart)
    update_section(results_path, "benchmark", bench.results_markdown(results, command.strip(), chart.name))
    atomic_write_text(raw, json.dumps({
        "command": command.strip(), "machine": results.machine, "wall_s": results.wall_s,
        "pending": results.pending, "object_rows": bench.rows_as_dicts(results.object_rows),
        "vehicle_rows": bench.rows_as_dicts(results.vehicle_rows)}, indent=1, default=float) + "\n")
    print()
    print(bench.object_table_markdown(results))
    print()
    print(bench.claim_table_markdown(results))
    if results.vehicle_rows:
        print()
        print(bench.vehicle_table_markdown(results))
    print(f"\nwrote {results_path}, {chart}, {raw} ({results.wall_s / 60:.1f} min)")
    return 0


def run_suite(args: argparse.Namespace) -> int:
    """``--suite``: every case x backend, the table into --results' ``suite_<split>`` section."""
    import time

    from dsmnet_ros.errors import ConfigError
    from dsmnet_ros.eval import suite

    cases = suite.DEFAULT_CASES
    if args.suite_cases:
        bad = [c for c in args.suite_cases if c.count(":") != 1]
        if bad:
            raise ConfigError(f"--suite-cases: expected scene:odometry, got {' '.join(bad)}")
        cases = tuple(tuple(c.split(":", 1)) for c in args.suite_cases)  # type: ignore[misc]
        for scene, odometry in cases:
            if scene not in suite.SCENES or odometry not in suite.SUITE_ODOMETRIES:
                raise ConfigError(f"--suite-cases: {scene}:{odometry} is unknown (scenes {', '.join(suite.SCENES)}; "
                                 f"odometries {', '.join(suite.SUITE_ODOMETRIES)})")
    log = None if args.quiet else (lambda msg: print(msg, flush=True))
    t0 = time.perf_counter()
    rows = suite.run_suite(split=args.suite, backends=args.suite_backends, cases=cases,
                           seeds=args.suite_seeds, log=log)
    wall = time.perf_counter() - t0
    command = ("dsmnet benchmark " + " ".join(shlex.quote(a) for a in sys.argv[2:])).strip()
    body = suite.suite_markdown(rows, command) + f"\nMachine: {bench.machine_description()}; {wall / 60:.1f} min.\n"
    update_section(args.results, f"suite_{args.suite}", body)
    raw = args.json or Path("out") / "benchmark" / f"suite_{args.suite}.json"
    atomic_write_text(raw, json.dumps({"command": command, "wall_s": wall, "rows": suite.rows_as_dicts(rows)},
                                      indent=1, default=float) + "\n")
    print()
    print(body)
    print(f"wrote {args.results} (section suite_{args.suite}) and {raw} ({wall / 60:.1f} min)")
    return 0
