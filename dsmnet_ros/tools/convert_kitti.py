"""``dsmnet convert-kitti SEQ_DIR``: a KITTI odometry sequence -> a rosbag2 MCAP.

Input layout (``SEQ_DIR`` = ``.../sequences/NN``)::

    velodyne/000000.bin ...   float32 records (x, y, z, reflectance), velodyne frame
    times.txt                 one time in seconds per scan (relative to the sequence start)
    calib.txt                 P0..P3 and Tr (velodyne -> camera 0, 3x4)
    poses/NN.txt (optional)   camera-0 poses, 12 numbers per line; also looked up as
                              SEQ_DIR/poses.txt and SEQ_DIR/../../poses/NN.txt, or pass --poses

Output:

* ``--points-topic`` (``/velodyne_points``): sensor_msgs/PointCloud2 in ``--frame-id``
  (``velodyne``) at the recorded times (shifted by ``--start-time``), in a Velodyne-like layout
  (x, y, z, intensity = reflectance, ring and time estimated from elevation and azimuth, as
  velodyne_pointcloud packs them; ``--layout xyzi`` or ``xyz`` for less);
* ``--odom-topic`` (``/odom``): nav_msgs/Odometry from ``--odometry``: ``gt`` (the ground truth
  with the calibration applied, ``T_velo0_velo_k = inv(Tr) @ P_k @ Tr``), ``gt+drift`` (default
  when poses exist: the same with a seeded random-walk drift), ``icp`` / ``gicp`` / ``kiss``
  (computed on the scans; default ``kiss`` without poses), or ``none``;
* ``<out>_gt.tum``: the calibrated ground truth (TUM), when poses exist.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from dsmnet_ros.errors import InputFileError
from dsmnet_ros.geometry.se3 import invert
from dsmnet_ros.io.frames import Frame, read_kitti_bin, read_kitti_calib, read_kitti_poses, read_times
from dsmnet_ros.tools.convert_frames import (
    ConvertError,
    add_common_arguments,
    check_finite_poses,
    gt_tum_path,
    odometry_poses,
    select_range,
    write_scan_bag,
)


class KittiSequence:
    """The files of one KITTI odometry sequence, checked for consistency."""

    def __init__(self, seq_dir: Path, poses_path: Path | None = None) -> None:
        self.seq_dir = seq_dir
        if not seq_dir.is_dir():
            raise InputFileError(f"KITTI sequence directory {seq_dir} does not exist")
        velodyne = seq_dir / "velodyne"
        if not velodyne.is_dir():
            raise InputFileError(f"{seq_dir} is not a KITTI sequence: no velodyne/ directory")
        self.scans = sorted(velodyne.glob("*.bin"))
        if not self.scans:
            raise InputFileError(f"{velodyne} holds no .bin scans")
        self.times_rel_ns = read_times(seq_dir / "times.txt")
        if len(self.times_rel_ns) != len(self.scans):
            raise InputFileError(f"{seq_dir / 'times.txt'} has {len(self.times_rel_ns)} times for "
                                 f"{len(self.scans)} scans in {velodyne}")
        self.T_cam0_velo = read_kitti_calib(seq_dir / "calib.txt")["Tr"]
        self.poses_path = poses_path if poses_path is not None else self._find_poses()
        self.T_world_velo: np.ndarray | None = None
        if self.poses_path is not None:
            T_cam0_0_cam0 = read_kitti_poses(self.poses_path)
            if len(T_cam0_0_cam0) != len(self.scans):
                raise InputFileError(f"{self.poses_path} has {len(T_cam0_0_cam0)} poses for {len(self.scans)} scans")
            # ground truth of the velodyne, in the velodyne frame of scan 0
            self.T_world_velo = invert(self.T_cam0_velo)[None] @ T_cam0_0_cam0 @ self.T_cam0_velo[None]

    def _find_poses(self) -> Path | None:
        name = self.seq_dir.resolve().name
        for candidate in (self.seq_dir / "poses" / f"{name}.txt", self.seq_dir / "poses.txt",
                          self.seq_dir.resolve().parent.parent / "poses" / f"{name}.txt"):
            if candidate.is_file():
                return candidate
        poses_dir = self.seq_dir / "poses"
        if poses_dir.is_dir():
            files = sorted(poses_dir.glob("*.txt"))
            if len(files) == 1:
                return files[0]
        return None

    def load(self, index: int) -> Frame:
        return read_kitti_bin(self.scans[index])


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("sequence", help="KITTI sequence directory (velodyne/, times.txt, calib.txt)")
    parser.add_argument("--poses", default=None, help="KITTI pose file (default: poses/NN.txt, poses.txt, "
                                                      "../../poses/NN.txt)")
    add_common_arguments(parser, default_frame="velodyne", default_points="/velodyne_points",
                         default_layout="velodyne", default_odometry="auto",
                         odometry_choices=("auto", "gt", "gt+drift", "icp", "gicp", "kiss", "none"))


def run(args: argparse.Namespace) -> int:
    sequence = KittiSequence(Path(args.sequence), Path(args.poses) if args.poses else None)
    source = args.odometry
    if source == "auto":
        source = "gt+drift" if sequence.T_world_velo is not None else "kiss"
    if source in ("gt", "gt+drift") and sequence.T_world_velo is None:
        raise ConvertError(f"--odometry {source} needs ground-truth poses; none found for {sequence.seq_dir} "
                           "(pass --poses)")
    if sequence.T_world_velo is not None:
        check_finite_poses(sequence.T_world_velo, sequence.poses_path)
    index = select_range(len(sequence.scans), args.first, args.last, args.stride)
    stamps_ns = sequence.times_rel_ns[index] + int(round(args.start_time * 1e9))
    gt_poses = sequence.T_world_velo[index] if sequence.T_world_velo is not None else None

    def load_frame(k: int) -> Frame:
        return sequence.load(int(index[k]))

    out_path = Path(args.out) if args.out else Path(f"kitti_{sequence.seq_dir.resolve().name}.mcap")
    T_odom_sensor = odometry_poses(source, stamps_ns=stamps_ns, T_world_sensor_gt=gt_poses,
                                   load_frame=load_frame, seed=args.seed)
    gt = (gt_tum_path(out_path), gt_poses) if gt_poses is not None else None
    summary = write_scan_bag(out_path, stamps_ns=stamps_ns, load_frame=load_frame, T_odom_sensor=T_odom_sensor,
                             layout=args.layout, frame_id=args.frame_id, odom_frame=args.odom_frame,
                             points_topic=args.points_topic, odom_topic=args.odom_topic, gt=gt,
                             overwrite=args.overwrite, progress=not args.quiet)
    print(f"convert-kitti: {summary.frames} scans ({summary.points} points), {summary.odometry} odometry "
          f"({source}) -> " + ", ".join(map(str, summary.outputs)))
    return 0
