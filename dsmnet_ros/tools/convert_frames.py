"""``dsmnet convert-frames DIR``: a directory of PCD/PLY/NPY frames plus a poses file -> a bag.

For HPMB-style captures recorded outside ROS: every frame file of DIR (``.pcd``, ``.ply``,
``.npy``, KITTI ``.bin``; natural sort order, so ``frame_2`` comes before ``frame_10``) becomes
one sensor_msgs/PointCloud2 in the sensor frame, and the poses become nav_msgs/Odometry, so the
bag can be replayed into the refiner (``dsmnet replay``) or refined offline (``dsmnet refine-bag``).

Poses: ``--poses FILE`` in TUM (``t x y z qx qy qz qw``; it also gives the stamps) or KITTI
format (12 numbers per line; stamps then come from ``--times`` or ``--rate``), one pose
``T_world_sensor`` per frame. Default: the first of poses.tum, poses.txt, trajectory.tum in DIR.

``--odometry`` picks what goes on the odometry topic:

* ``poses`` (default) -- the poses file itself (it *is* the odometry, e.g. from your own stack);
* ``gt+drift`` / ``icp`` / ``gicp`` / ``kiss`` -- the poses file is the ground truth (written
  as ``<out>_gt.tum``), and odometry is that ground truth with a seeded drift, or computed on
  the frames with :func:`dsmnet_ros.odometry.run_odometry`;
* ``none`` -- clouds only.

The shared writer :func:`write_scan_bag` is also what ``dsmnet convert-kitti`` uses.
"""
from __future__ import annotations

import argparse
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dsmnet_ros.errors import DsmnetError, InputFileError
from dsmnet_ros.geometry.se3 import invert, transform_points
from dsmnet_ros.io.atomic import check_replaceable, discard
from dsmnet_ros.io.bags import BagWriter
from dsmnet_ros.io.frames import FRAME_SUFFIXES, Frame, read_frame, read_poses, read_times
from dsmnet_ros.io.trajectory import write_tum
from dsmnet_ros.tools.progress import progress_bar

ODOMETRY_SOURCES = ("poses", "gt", "gt+drift", "icp", "gicp", "kiss", "none")
LAYOUTS = ("xyz", "xyzi", "velodyne")
#: default epoch of generated stamps: KITTI-like relative times start at 0, which ROS tools treat
#: as "no time" under use_sim_time, so they are shifted by this many seconds
DEFAULT_START_TIME_S = 1_000_000_000.0


class ConvertError(DsmnetError):
    """A converter option or input does not fit (the message names which)."""


@dataclass
class ScanBagSummary:
    """What a converter wrote."""

    frames: int = 0
    points: int = 0
    odometry: int = 0
    outputs: list[Path] = field(default_factory=list)


def natural_key(path: Path) -> list[Any]:
    """Sort key that orders embedded numbers numerically (frame_2 < frame_10)."""
    return [int(tok) if tok.isdigit() else tok.lower() for tok in re.split(r"(\d+)", path.name)]


def list_frames(directory: Path) -> list[Path]:
    """Frame files of ``directory`` in natural order (one suffix only, to avoid mixing exports)."""
    if not directory.is_dir():
        raise InputFileError(f"frames directory {directory} does not exist or is not a directory")
    files = [p for p in directory.iterdir() if p.is_file() and p.suffix.lower() in FRAME_SUFFIXES]
    if not files:
        raise InputFileError(f"frames directory {directory} holds no {'/'.join(FRAME_SUFFIXES)} files")
    suffixes = sorted({p.suffix.lower() for p in files})
    if len(suffixes) > 1:
        raise InputFileError(f"frames directory {directory} mixes {', '.join(suffixes)} files; keep one kind")
    return sorted(files, key=natural_key)


# ----------------------------------------------------------------------------------------------
# point layouts
# ----------------------------------------------------------------------------------------------

def velodyne_rings_and_times(points_sensor: np.ndarray, *, beams: int = 64, scan_period_s: float = 0.1,
                             elevation_range_deg: tuple[float, float] = (-24.9, 2.0)) -> tuple[np.ndarray, np.ndarray]:
    """Approximate beam index and point time of a spinning LiDAR scan without them (e.g. KITTI).

    ring: the elevation angle binned evenly over ``elevation_range_deg`` into ``beams`` rings
    (0 = lowest). time: seconds relative to the scan stamp, taken as the forward-facing instant
    of a clockwise spin, ``-azimuth / 2 pi * scan_period_s`` in [-period/2, period/2].
    Returns ((N,) uint16, (N,) float32).
    """
    pts = np.asarray(points_sensor, dtype=np.float64)
    elevation = np.degrees(np.arctan2(pts[:, 2], np.hypot(pts[:, 0], pts[:, 1])))
    lo, hi = elevation_range_deg
    ring = np.clip(np.round((elevation - lo) / (hi - lo) * (beams - 1)), 0, beams - 1).astype(np.uint16)
    azimuth = np.arctan2(pts[:, 1], pts[:, 0])
    time_s = (-azimuth / (2 * np.pi) * scan_period_s).astype(np.float32)
    return ring, time_s


def structured_points(frame: Frame, layout: str) -> np.ndarray:
    """The frame as a structured array in ``layout``: xyz, xyzi (+ float32 intensity) or velodyne
    (x, y, z, intensity, ring, time as velodyne_pointcloud publishes them, point_step 22)."""
    from msgs_adapters import VELODYNE_PACKED_DTYPE

    points = frame.points
    if layout == "xyz":
        dtype = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4")])
    elif layout == "xyzi":
        dtype = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")])
    elif layout == "velodyne":
        dtype = VELODYNE_PACKED_DTYPE
    else:
        raise ConvertError(f"--layout must be one of {LAYOUTS}, got {layout!r}")
    out = np.zeros(len(points), dtype=dtype)
    out["x"], out["y"], out["z"] = points[:, 0], points[:, 1], points[:, 2]
    if "intensity" in dtype.names:
        out["intensity"] = frame.fields.get("intensity", np.zeros(len(points), np.float32))
    if layout == "velodyne":
        ring = frame.fields.get("ring")
        time_s = frame.fields.get("time")
        if ring is None or time_s is None:
            approx_ring, approx_time = velodyne_rings_and_times(points)
            ring = approx_ring if ring is None else ring
            time_s = approx_time if time_s is None else time_s
        out["ring"], out["time"] = ring, time_s
    return out


# ----------------------------------------------------------------------------------------------
# odometry sources and the shared writer
# ----------------------------------------------------------------------------------------------

def odometry_poses(source: str, *, stamps_ns: np.ndarray, T_world_sensor_gt: np.ndarray | None,
                   load_frame: Callable[[int], Frame], seed: int = 0) -> np.ndarray | None:
    """(K, 4, 4) ``T_odom_sensor`` from ``source`` (see the module docstring), or None for 'none'.

    For 'gt'/'poses' it is the given poses; 'gt+drift' adds the seeded drift of
    :mod:`dsmnet_ros.odometry.drift`; 'icp'/'gicp'/'kiss' run on every frame (all loaded at once).
    """
    if source == "none":
        return None
    if source in ("poses", "gt"):
        if T_world_sensor_gt is None:
            raise ConvertError(f"--odometry {source} needs poses (none were found)")
        return T_world_sensor_gt
    try:
        from dsmnet_ros.odometry import drift_poses, run_odometry
    except ImportError as err:
        raise ConvertError(f"--odometry {source}: dsmnet_ros.odometry is not available in this build") from err
    if source == "gt+drift":
        if T_world_sensor_gt is None:
            raise ConvertError("--odometry gt+drift needs ground-truth poses (none were found)")
        return drift_poses(T_world_sensor_gt, seed=seed)
    if source in ("icp", "gicp", "kiss"):
        frames = [load_frame(k).points for k in range(len(stamps_ns))]
        initial = T_world_sensor_gt[0] if T_world_sensor_gt is not None else None
        return run_odometry(frames, stamps_ns, source, initial=initial)
    raise ConvertError(f"--odometry must be one of {', '.join(ODOMETRY_SOURCES)}, got {source!r}")


def write_scan_bag(out_path: Path, *, stamps_ns: np.ndarray, load_frame: Callable[[int], Frame],
                   T_odom_sensor: np.ndarray | None, layout: str, frame_id: str, odom_frame: str,
                   points_topic: str, odom_topic: str, gt: tuple[Path, np.ndarray] | None = None,
                   overwrite: bool = False, progress: bool = False) -> ScanBagSummary:
    """Write the clouds (and odometry) as an MCAP bag, plus the ground-truth TUM when ``gt`` is set.

    ``stamps_ns`` (K,) are the scans' header stamps and record times; ``load_frame(k)`` gives scan
    k in the sensor frame ``frame_id``; ``T_odom_sensor`` (K, 4, 4) or None; ``gt``: (TUM path,
    (K, 4, 4) T_world_sensor). Outputs are complete or absent.
    """
    from msgs_adapters import create_cloud_structured, odometry_from_T

    if gt is not None and not overwrite and gt[0].exists():
        raise ConvertError(f"output exists already: {gt[0]} (pass --overwrite)")
    if overwrite:  # replace only what this tool itself writes, never a user's folder or file
        check_replaceable(out_path, "bag", option="--out")
        if gt is not None:
            check_replaceable(gt[0], "tum", option="ground-truth TUM")
    summary = ScanBagSummary()
    bar = progress_bar(len(stamps_ns), progress, unit="frame")
    written: list[Path] = []
    try:
        with BagWriter(out_path, overwrite=overwrite) as bag:
            types = bag.typestore.types
            bag.add_topic(points_topic, "sensor_msgs/msg/PointCloud2")
            if T_odom_sensor is not None:
                bag.add_topic(odom_topic, "nav_msgs/msg/Odometry")
            previous_ns = None
            for k, stamp_ns in enumerate(int(s) for s in stamps_ns):
                if previous_ns is not None and stamp_ns <= previous_ns:
                    raise ConvertError(f"frame {k}: stamp {stamp_ns} ns is not after the previous {previous_ns} ns")
                previous_ns = stamp_ns
                if T_odom_sensor is not None:
                    odom = odometry_from_T(T_odom_sensor[k], stamp_ns=stamp_ns, frame_id=odom_frame,
                                           child_frame_id=frame_id, msg_cls=types["nav_msgs/msg/Odometry"])
                    bag.write(odom_topic, stamp_ns, odom)
                    summary.odometry += 1
                frame = load_frame(k)
                cloud = create_cloud_structured(structured_points(frame, layout), frame_id=frame_id,
                                                stamp_ns=stamp_ns, msg_cls=types["sensor_msgs/msg/PointCloud2"])
                bag.write(points_topic, stamp_ns, cloud)
                summary.frames += 1
                summary.points += len(frame.points)
                bar.update(1)
            if gt is not None:
                write_tum(gt[0], stamps_ns, gt[1])
                written.append(gt[0])
    except BaseException:
        discard(written)
        raise
    finally:
        bar.close()
    summary.outputs = [out_path, *written]
    return summary


def check_finite_poses(poses: np.ndarray, source: Path) -> None:
    """Raise ConvertError naming the first pose (1-based) of ``source`` with a NaN or inf entry."""
    bad = np.flatnonzero(~np.all(np.isfinite(np.asarray(poses, dtype=np.float64).reshape(len(poses), -1)), axis=1))
    if len(bad):
        raise ConvertError(f"{source}: pose {int(bad[0]) + 1} of {len(poses)} has non-finite values "
                           f"({len(bad)} such poses)")


def stamps_from_rate(count: int, rate_hz: float, start_time_s: float) -> np.ndarray:
    if not rate_hz > 0:
        raise ConvertError(f"--rate must be > 0 Hz, got {rate_hz}")
    start_ns = int(round(start_time_s * 1e9))
    return start_ns + np.round(np.arange(count) * (1e9 / rate_hz)).astype(np.int64)


def select_range(count: int, first: int, last: int | None, stride: int) -> np.ndarray:
    """Indices first, first+stride, ... up to last (inclusive), checked against ``count``."""
    if stride < 1:
        raise ConvertError(f"--stride must be >= 1, got {stride}")
    last = count - 1 if last is None else last
    if not 0 <= first <= last < count:
        raise ConvertError(f"frame range --first {first} --last {last} is outside 0..{count - 1}")
    return np.arange(first, last + 1, stride)


def gt_tum_path(out_path: Path) -> Path:
    stem = out_path.name[: -len(".mcap")] if out_path.name.endswith(".mcap") else out_path.name
    return out_path.with_name(f"{stem}_gt.tum")


# ----------------------------------------------------------------------------------------------
# the subcommand
# ----------------------------------------------------------------------------------------------

def _find_poses(directory: Path) -> Path | None:
    for name in ("poses.tum", "poses.txt", "trajectory.tum"):
        if (directory / name).is_file():
            return directory / name
    return None


def add_common_arguments(parser: argparse.ArgumentParser, *, default_frame: str, default_points: str,
                         default_layout: str, default_odometry: str,
                         odometry_choices: tuple[str, ...] = ODOMETRY_SOURCES) -> None:
    parser.add_argument("-o", "--out", default=None, help="output: .mcap file or rosbag2 directory (MCAP storage)")
    parser.add_argument("--odometry", choices=odometry_choices, default=default_odometry,
                        help=f"odometry source (default {default_odometry})")
    parser.add_argument("--seed", type=int, default=0, help="seed of the gt+drift odometry (default 0)")
    parser.add_argument("--layout", choices=LAYOUTS, default=default_layout,
                        help=f"PointCloud2 point layout (default {default_layout})")
    parser.add_argument("--frame-id", default=default_frame, help=f"sensor frame id (default {default_frame})")
    parser.add_argument("--odom-frame", default="odom", help="odometry frame id (default odom)")
    parser.add_argument("--points-topic", default=default_points, help=f"cloud topic (default {default_points})")
    parser.add_argument("--odom-topic", default="/odom", help="odometry topic (default /odom)")
    parser.add_argument("--first", type=int, default=0, help="first frame index (default 0)")
    parser.add_argument("--last", type=int, default=None, help="last frame index, inclusive (default: the last)")
    parser.add_argument("--stride", type=int, default=1, help="take every n-th frame (default 1)")
    parser.add_argument("--start-time", type=float, default=DEFAULT_START_TIME_S, metavar="SEC",
                        help="epoch added to relative times (default 1e9 s: ROS treats time 0 as unset)")
    parser.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress bar")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("directory", help="directory of .pcd / .ply / .npy / .bin frames")
    parser.add_argument("--poses", default=None,
                        help="TUM or KITTI pose file, one T_world_sensor per frame (default: poses.tum, "
                             "poses.txt or trajectory.tum in the directory)")
    parser.add_argument("--times", default=None, help="one time in seconds per frame (KITTI poses or no poses)")
    parser.add_argument("--rate", type=float, default=10.0, help="frame rate when no stamps are given (default 10 Hz)")
    parser.add_argument("--frames-in", choices=("sensor", "world"), default="sensor",
                        help="frames are in the sensor frame (default) or in the poses' world frame")
    add_common_arguments(parser, default_frame="lidar", default_points="/points", default_layout="xyzi",
                         default_odometry="poses")


def run(args: argparse.Namespace) -> int:
    directory = Path(args.directory)
    files = list_frames(directory)
    poses_path = Path(args.poses) if args.poses else _find_poses(directory)
    stamps_ns: np.ndarray | None = None
    poses: np.ndarray | None = None
    if poses_path is not None:
        stamps_ns, poses = read_poses(poses_path)
        check_finite_poses(poses, poses_path)
        if len(poses) != len(files):
            raise ConvertError(f"{poses_path} has {len(poses)} poses for {len(files)} frames in {directory}")
    elif args.odometry in ("poses", "gt", "gt+drift") or args.frames_in == "world":
        raise InputFileError(f"no poses file: pass --poses (looked for poses.tum, poses.txt, trajectory.tum "
                             f"in {directory})")
    if args.times:
        stamps_ns = read_times(args.times) + int(round(args.start_time * 1e9))
        if len(stamps_ns) != len(files):
            raise ConvertError(f"{args.times} has {len(stamps_ns)} times for {len(files)} frames")
    elif stamps_ns is None:
        stamps_ns = stamps_from_rate(len(files), args.rate, args.start_time)
    index = select_range(len(files), args.first, args.last, args.stride)
    files = [files[i] for i in index]
    stamps_ns = stamps_ns[index]
    poses = poses[index] if poses is not None else None

    def load_frame(k: int) -> Frame:
        frame = read_frame(files[k])
        if args.frames_in == "world":
            frame = Frame(transform_points(invert(poses[k]), frame.points).astype(np.float32), frame.fields)
        return frame

    layout = args.layout
    out_path = Path(args.out) if args.out else Path(f"{directory.resolve().name}.mcap")
    T_odom_sensor = odometry_poses(args.odometry, stamps_ns=stamps_ns, T_world_sensor_gt=poses,
                                   load_frame=load_frame, seed=args.seed)
    gt = (gt_tum_path(out_path), poses) if poses is not None and args.odometry not in ("poses", "none") else None
    summary = write_scan_bag(out_path, stamps_ns=stamps_ns, load_frame=load_frame, T_odom_sensor=T_odom_sensor,
                             layout=layout, frame_id=args.frame_id, odom_frame=args.odom_frame,
                             points_topic=args.points_topic, odom_topic=args.odom_topic, gt=gt,
                             overwrite=args.overwrite, progress=not args.quiet)
    print(f"convert-frames: {summary.frames} frames ({summary.points} points) and {summary.odometry} odometry "
          f"({args.odometry}) -> " + ", ".join(map(str, summary.outputs)))
    return 0

