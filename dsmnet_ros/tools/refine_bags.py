"""``dsmnet refine-bags 'PATTERN' --out DIR [--workers N] [--address ADDR]``: many bags on Ray.

Each bag that PATTERN matches (a glob, ``**`` recursive; rosbag2 directories, ``.mcap``,
``.db3``, ROS 1 ``.bag``) is refined exactly as ``dsmnet refine-bag`` would, by the same
function (:func:`dsmnet_ros.tools.refine_bag.refine_bag`) with the same settings, in a Ray
worker (:mod:`dsmnet_ros.eval.batch`). Per bag, in ``DIR/<bag stem>/``:

* ``refined.mcap``, ``refined_map.ply``, ``refined_trajectory.tum``, ``refined_surface.ply``: refine-bag's outputs
  (byte for byte those of ``dsmnet refine-bag BAG --out DIR/<stem>/refined.mcap``; test);
* ``done.json``, written atomically and last: the bag's figures, and the settings it was refined
  with. A re-run skips every bag whose marker is there with the same settings, and refines the
  rest: those that failed, were interrupted, are new, or had other settings.

A bag that fails (unreadable, no topics, nothing refined, a crash of its worker) is reported in
the table and leaves no outputs; the others go on. The exit status is 1 when any bag failed.
The run ends with a summary table (also ``DIR/summary.json``): bag, status, frames (clouds
read), keyframes, drops, ATE against the bag's ground-truth odometry when it has one (the
simulator's ``/gt/odom``; no alignment, the frames are shared), wall time. A progress bar on
stderr counts bags.
"""
from __future__ import annotations

import argparse
import dataclasses
import glob
import hashlib
import json
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dsmnet_ros.config import RefinerConfig
from dsmnet_ros.errors import DsmnetError
from dsmnet_ros.io.atomic import atomic_write_text
from dsmnet_ros.io.bags import BAG_SUFFIXES

OUT_NAME = "refined.mcap"
MARKER_NAME = "done.json"


class RefineBagsError(DsmnetError):
    """refine-bags cannot run as asked (no bag matched, two bags with one stem, options)."""


@dataclass
class BagOptions:
    """refine-bag's options other than the config, the same for every bag."""

    points_topic: str | None = None
    odom_topic: str | None = None
    namespace: str = "/refiner"
    copy_input: bool = False
    strict_topics: bool = False


@dataclass
class BagResult:
    """One bag's line of the summary table (and its done.json)."""

    bag: str
    stem: str
    status: str                     # 'ok', 'skipped' (done by an earlier run), 'failed'
    clouds: int = 0
    keyframes: int = 0
    drops: dict[str, int] = field(default_factory=dict)
    ate_m: float | None = None      # None: no ground truth in the bag
    ate_keyframes: int = 0
    wall_s: float = 0.0             # refine_bag's own wall time (plus the ATE), in its worker
    profile: str = ""
    error: str = ""
    settings: str = ""              # digest of the config and options it was refined with
    outputs: list[str] = field(default_factory=list)

    @property
    def dropped(self) -> int:
        return int(sum(self.drops.values()))


# ---- which bags -----------------------------------------------------------------------------------
def bag_stem(path: Path) -> str:
    """``drive.mcap`` -> ``drive``; a rosbag2 directory -> its name."""
    return path.name[: -len(path.suffix)] if path.is_file() and path.suffix in BAG_SUFFIXES else path.name


def find_bags(pattern: str, *, exclude: Path | None = None) -> list[Path]:
    """The bags PATTERN matches, sorted: files with a bag suffix and rosbag2 directories (a file
    inside a matched rosbag2 directory is that directory's storage, not a bag of its own); none
    under ``exclude`` (the output directory). Raises :class:`RefineBagsError` when none match or
    two have the same stem (their outputs would collide)."""
    matches = sorted({Path(p) for p in glob.glob(os.path.expanduser(pattern), recursive=True)})
    excluded = exclude.resolve() if exclude is not None else None

    def outside(path: Path) -> bool:
        return excluded is None or not path.resolve().is_relative_to(excluded)

    dirs = [p for p in matches if p.is_dir() and (p / "metadata.yaml").is_file() and outside(p)]
    files = [p for p in matches if p.is_file() and p.suffix in BAG_SUFFIXES and outside(p)
             and not any(p.resolve().is_relative_to(d.resolve()) for d in dirs)]
    bags = sorted(dirs + files)
    if not bags:
        raise RefineBagsError(f"no bag matches {pattern!r} (rosbag2 directories and files ending in "
                              f"{', '.join(BAG_SUFFIXES)}; quote the pattern so the shell does not expand it)")
    by_stem: dict[str, list[Path]] = {}
    for bag in bags:
        by_stem.setdefault(bag_stem(bag), []).append(bag)
    clashes = {stem: paths for stem, paths in by_stem.items() if len(paths) > 1}
    if clashes:
        listing = "; ".join(f"{stem}: {', '.join(map(str, paths))}" for stem, paths in clashes.items())
        raise RefineBagsError(f"bags with the same stem would share DIR/<stem>/: {listing}")
    return bags


def settings_digest(config: RefinerConfig, options: BagOptions) -> str:
    """A digest of everything that decides a bag's outputs besides the bag itself."""
    text = json.dumps({"config": dataclasses.asdict(config), "options": dataclasses.asdict(options)},
                      sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def read_marker(bag_dir: Path) -> BagResult | None:
    try:
        data = json.loads((bag_dir / MARKER_NAME).read_text())
        return BagResult(**data)
    except (OSError, ValueError, TypeError):
        return None


# ---- one bag (runs in a Ray worker) --------------------------------------------------------------
def ground_truth_ate(bag_path: Path, stamps_ns: np.ndarray, T_map_sensor: np.ndarray) -> tuple[float | None, int]:
    """ATE RMSE (m, no alignment) of the refined keyframe poses against the bag's ground-truth
    odometry (a topic under a ``gt``/``ground_truth`` namespace; of several the one with the most
    messages), interpolated at the keyframe stamps inside its span. ``(None, 0)``: no ground truth."""
    from dsmnet_ros.eval.metrics import ate_rmse
    from dsmnet_ros.geometry.se3 import interpolate
    from dsmnet_ros.io.bags import open_bag
    from dsmnet_ros.tools.refine_bag import ODOM_TYPE, is_ground_truth_topic
    from msgs_adapters import MsgsAdapterError, T_from_odometry, stamp_ns_from_header

    with open_bag(bag_path) as bag:
        candidates = [t for t in bag.topics_of_type(ODOM_TYPE) if is_ground_truth_topic(t)]
        if not candidates:
            return None, 0
        topic = sorted(candidates, key=lambda t: (-bag.topics[t].count, t))[0]
        gt: dict[int, np.ndarray] = {}
        for record in bag.messages(topics=[topic]):
            try:
                gt[stamp_ns_from_header(record.message.header)] = T_from_odometry(record.message)
            except (MsgsAdapterError, ValueError, TypeError, AttributeError):
                continue
    if len(gt) < 1 or not len(stamps_ns):
        return None, 0
    gt_stamps = np.array(sorted(gt), dtype=np.int64)
    gt_poses = np.stack([gt[int(s)] for s in gt_stamps])
    inside = (stamps_ns >= gt_stamps[0]) & (stamps_ns <= gt_stamps[-1])
    if not inside.any():
        return None, 0
    T_gt = interpolate(gt_stamps, gt_poses, stamps_ns[inside]) if len(gt_stamps) > 1 else gt_poses[:1]
    return ate_rmse(T_map_sensor[inside], T_gt), int(inside.sum())


def refine_one(bag_path: str, bag_dir: str, config: RefinerConfig, options: BagOptions, settings: str) -> BagResult:
    """Refine one bag into ``bag_dir`` with refine-bag, add its ATE, then write the done marker."""
    from dsmnet_ros.io.trajectory import read_tum
    from dsmnet_ros.tools.refine_bag import refine_bag

    started = time.perf_counter()
    bag, out_dir = Path(bag_path), Path(bag_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    # overwrite: outputs without a marker are those of a run stopped before its marker (refine_bag
    # still replaces only files it wrote itself)
    summary = refine_bag(bag, out_dir / OUT_NAME, config=config, points_topic=options.points_topic,
                         odom_topic=options.odom_topic, namespace=options.namespace,
                         copy_input=options.copy_input, overwrite=True, progress=False,
                         strict_topics=options.strict_topics)
    stamps_ns, poses = read_tum(summary.outputs[2])
    ate_m, ate_keyframes = ground_truth_ate(bag, np.asarray(stamps_ns, dtype=np.int64), poses)
    result = BagResult(bag=str(bag), stem=out_dir.name, status="ok", clouds=summary.clouds,
                       keyframes=summary.keyframes, drops=dict(summary.drops), ate_m=ate_m,
                       ate_keyframes=ate_keyframes, wall_s=time.perf_counter() - started,
                       profile=summary.profile, settings=settings, outputs=[str(p) for p in summary.outputs])
    atomic_write_text(out_dir / MARKER_NAME, json.dumps(dataclasses.asdict(result), indent=1) + "\n")
    return result


# ---- the batch ----------------------------------------------------------------------------------
@dataclass
class BatchSummary:
    results: list[BagResult]
    workers: int
    startup_s: float
    wall_s: float


def refine_bags(pattern: str, out_dir: str | os.PathLike[str], *, config: RefinerConfig | None = None,
                options: BagOptions | None = None, workers: int = 0, address: str | None = None,
                progress: bool = False, log: Any = None) -> BatchSummary:
    """Refine every bag PATTERN matches into ``out_dir``; see the module doc. ``workers`` 0: one
    per CPU of this machine, or of the cluster at ``address``."""
    from dsmnet_ros.eval.batch import run_jobs
    from dsmnet_ros.tools.progress import progress_bar

    config = (config or RefinerConfig()).validate()
    options = options or BagOptions()
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise RefineBagsError(f"--out {str(out)!r} exists and is not a directory")
    bags = find_bags(pattern, exclude=out)
    settings = settings_digest(config, options)
    say = log or (lambda _msg: None)
    results: dict[str, BagResult] = {}
    jobs = []
    for bag in bags:
        stem = bag_stem(bag)
        marker = read_marker(out / stem)
        if marker is not None and marker.settings == settings and marker.status == "ok":
            marker.status = "skipped"
            results[stem] = marker
            continue
        if marker is not None:
            say(f"refine-bags: {stem}: done earlier with other settings; refining again")
            (out / stem / MARKER_NAME).unlink(missing_ok=True)
        jobs.append((stem, (str(bag), str(out / stem), config, options, settings)))
    if len(results):
        say(f"refine-bags: {len(results)} of {len(bags)} bags done by an earlier run (skipped)")
    out.mkdir(parents=True, exist_ok=True)
    bar = progress_bar(len(jobs), progress and bool(jobs), unit="bag", desc="refine-bags")

    def done(outcome) -> None:
        bar.update(1)
        if not outcome.ok:
            say(f"refine-bags: {outcome.key}: FAILED: {outcome.error}")

    try:
        report = run_jobs(refine_one, jobs, workers=workers or (0 if address else os.cpu_count() or 1),
                          address=address, on_done=done)
    finally:
        bar.close()
    for (stem, args), outcome in zip(jobs, report.outcomes):
        results[stem] = outcome.value if outcome.ok else BagResult(
            bag=args[0], stem=stem, status="failed", error=outcome.error, wall_s=outcome.wall_s, settings=settings)
    ordered = [results[bag_stem(b)] for b in bags]
    summary = BatchSummary(ordered, report.workers, report.startup_s, report.wall_s)
    atomic_write_text(out / "summary.json", json.dumps({
        "pattern": pattern, "workers": summary.workers, "ray_startup_s": summary.startup_s,
        "wall_s": summary.wall_s, "bags": [dataclasses.asdict(r) for r in ordered]}, indent=1) + "\n")
    return summary


def summary_table(results: list[BagResult]) -> str:
    """The markdown table printed at the end."""
    lines = ["| bag | status | frames | keyframes | drops | ATE (m) | wall (s) |",
             "|---|---|---|---|---|---|---|"]
    for r in results:
        if r.status == "failed":
            lines.append(f"| {r.stem} | failed: {r.error} | - | - | - | - | {r.wall_s:.1f} |")
            continue
        drops = str(r.dropped) + (f" ({', '.join(f'{k} {v}' for k, v in sorted(r.drops.items()))})"
                                  if r.drops else "")
        ate = "-" if r.ate_m is None else f"{r.ate_m:.4f}"
        lines.append(f"| {r.stem} | {r.status} | {r.clouds} | {r.keyframes} | {drops} | {ate} | {r.wall_s:.1f} |")
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from dsmnet_ros.config import PROFILE_CHOICES

    parser.add_argument("pattern", help="glob of the bags, quoted ('bags/*.mcap', 'runs/**/metadata.yaml' "
                                        "is not needed: rosbag2 directories match as directories)")
    parser.add_argument("-o", "--out", required=True, help="output directory: DIR/<bag stem>/refined.mcap, ...")
    parser.add_argument("-j", "--workers", type=int, default=0,
                        help="bags refined at once (default: one per CPU, of the cluster with --address)")
    parser.add_argument("--address", default=None,
                        help="join this Ray cluster ('auto', HOST:PORT or ray://HOST:10001) instead of "
                             "starting a local Ray; every node needs dsmnet_ros and sees the same paths")
    parser.add_argument("--points-topic", default=None, help="PointCloud2 topic (as refine-bag)")
    parser.add_argument("--odom-topic", default=None, help="nav_msgs/Odometry topic (as refine-bag)")
    parser.add_argument("--strict-topics", action="store_true", help="as refine-bag")
    parser.add_argument("--profile", choices=PROFILE_CHOICES, default=None, help="as refine-bag")
    parser.add_argument("--config", default=None, help="refiner YAML (as refine-bag)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="as refine-bag")
    parser.add_argument("--backend", default=None, help="shortcut for --set backend.name=NAME")
    parser.add_argument("--namespace", default="/refiner", help="namespace of the output topics")
    parser.add_argument("--copy-input", action="store_true", help="copy every input topic into each output")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from dsmnet_ros.tools.refine_bag import config_from_args

    if args.workers < 0:
        raise RefineBagsError(f"--workers must be >= 1, got {args.workers}")
    config = config_from_args(args)
    options = BagOptions(points_topic=args.points_topic, odom_topic=args.odom_topic, namespace=args.namespace,
                         copy_input=args.copy_input, strict_topics=args.strict_topics)
    summary = refine_bags(args.pattern, args.out, config=config, options=options, workers=args.workers,
                          address=args.address, progress=not args.quiet,
                          log=lambda msg: print(msg, file=sys.stderr, flush=True))
    print(summary_table(summary.results))
    failed = [r for r in summary.results if r.status == "failed"]
    refined = [r for r in summary.results if r.status == "ok"]
    engine = (f"{summary.workers} workers, {summary.wall_s:.1f} s (+ {summary.startup_s:.1f} s Ray start-up)"
              if refined or failed else "nothing left to refine, Ray not started")
    print(f"refine-bags: {len(refined)} refined, {len(summary.results) - len(refined) - len(failed)} skipped "
          f"(done), {len(failed)} failed; {engine}; wrote {Path(args.out) / 'summary.json'}")
    return 1 if failed else 0
