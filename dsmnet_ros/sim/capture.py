"""Simulated captures: the HPMB object protocol and vehicle-scale street sequences.

A :class:`Capture` holds K frames at 10 Hz, their ground-truth and odometry poses and a dense
noise-free ground-truth surface. :func:`write_capture` (in :mod:`dsmnet_ros.sim.bagout`) turns
it into a rosbag2 bag plus side files.

Random streams: one capture seed gives the object (``make_object(name, seed)``) and, through
``numpy.random.default_rng([seed, stream])``, independent streams for sensor noise, the
ground-truth reference scan and the drift model, so changing the odometry source never changes
the frames.
"""
from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from dsmnet_ros.errors import ConfigError
from dsmnet_ros.geometry.se3 import invert, transform_points
from dsmnet_ros.odometry import ODOMETRY_METHODS, DriftModel, drift_poses, run_odometry
from dsmnet_ros.sim.objects import load_mesh, make_object
from dsmnet_ros.sim.raycast import RayScene, scan, xyz
from dsmnet_ros.sim.scenes import make_street_scene
from dsmnet_ros.sim.sensors import SensorModel, get_sensor
from dsmnet_ros.sim.trajectories import drive_distances, driving_poses, hpmb_poses

#: first frame stamp of every capture (2023-11-14T22:13:20Z), then 1 / rate_hz apart
START_STAMP_NS = 1_700_000_000_000_000_000
#: odometry sources accepted by the simulators
ODOMETRY_SOURCES: tuple[str, ...] = ("gt", "gt+drift", *ODOMETRY_METHODS)
CAPTURE_VERSION = 1

_STREAM_SENSOR, _STREAM_REFERENCE, _STREAM_DRIFT = 1, 2, 3
Progress = Callable[[str, int, int], None]


@dataclass
class Capture:
    """One simulated recording.

    Attributes:
        stamps_ns: (K,) int64 frame stamps (10 Hz).
        points: K structured arrays (N_k,) with dtype ``msgs_adapters.XYZIRT_DTYPE``, in the
            sensor frame ('lidar').
        T_world_sensor_gt: (K, 4, 4) true poses of the sensor in the world ('map').
        T_world_sensor_odom: (K, 4, 4) poses from the odometry source, in the odometry frame
            ('odom'), which coincides with the world at the first frame.
        gt_surface: (M, 3) float32 dense noise-free reference scan over the same trajectory,
            in the world frame.
        metadata: JSON-friendly description (sensor, object, seed, noise, frames, ...).
    """

    stamps_ns: np.ndarray
    points: list[np.ndarray]
    T_world_sensor_gt: np.ndarray
    T_world_sensor_odom: np.ndarray
    gt_surface: np.ndarray
    metadata: dict = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return len(self.stamps_ns)

    def frames_xyz(self) -> list[np.ndarray]:
        """K arrays (N_k, 3) float64 of the frames' points in the sensor frame."""
        return [xyz(p) for p in self.points]

    def map_points(self, poses: np.ndarray | None = None) -> np.ndarray:
        """(sum N_k, 3) float64 accumulated map under ``poses`` (default: the odometry poses)."""
        poses = self.T_world_sensor_odom if poses is None else poses
        return np.concatenate([transform_points(T, f) for T, f in zip(poses, self.frames_xyz())])


def _stamps(n: int, rate_hz: float) -> np.ndarray:
    return START_STAMP_NS + np.round(np.arange(n) * 1e9 / rate_hz).astype(np.int64)


def voxel_unique(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """Keep the first point of each ``voxel_m`` cube: (N, 3) -> (M, 3), order preserved."""
    if len(points) == 0 or voxel_m <= 0:
        return points
    keys = np.floor(points / voxel_m).astype(np.int64)
    keys -= keys.min(axis=0)
    span = keys.max(axis=0) + 1
    flat = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]
    _, first = np.unique(flat, return_index=True)
    return points[np.sort(first)]


def _reference_sensor(sensor: SensorModel, step_deg: float) -> SensorModel:
    """The noise-free reference scanner on a ``step_deg`` grid over ``sensor``'s elevation range."""
    lo, hi = min(sensor.elevations_deg), max(sensor.elevations_deg)
    elevations = tuple(float(e) for e in np.arange(lo, hi + 1e-9, step_deg))
    return get_sensor("reference").with_overrides(elevations_deg=elevations, azimuth_step_deg=step_deg,
                                                  range_sigma_m=0.0, dropout_prob=0.0,
                                                  max_range_m=sensor.max_range_m)


def _gt_surface(scene: RayScene, sensor: SensorModel, poses: np.ndarray, *, max_views: int, step_deg: float,
                voxel_m: float, seed: int, windowed: bool) -> tuple[np.ndarray, list[int]]:
    reference = _reference_sensor(sensor, step_deg)
    views = np.unique(np.linspace(0, len(poses) - 1, min(max_views, len(poses))).round().astype(int)).tolist()
    rng = np.random.default_rng([seed, _STREAM_REFERENCE])
    clouds = [transform_points(poses[k], xyz(scan(scene, reference, poses[k], rng, noise=False, dropout=False,
                                                  windowed=windowed)))
              for k in views]
    return voxel_unique(np.concatenate(clouds), voxel_m).astype(np.float32), views


def _odometry(source: str, frames: list[np.ndarray], stamps: np.ndarray, gt: np.ndarray, seed: int,
              drift: DriftModel | None, progress: Progress | None) -> tuple[np.ndarray, dict]:
    if source not in ODOMETRY_SOURCES:
        raise ConfigError(f"odometry={source!r} is unknown (choose from {', '.join(ODOMETRY_SOURCES)})")
    if source == "gt":
        return gt.copy(), {"source": "gt"}
    if source == "gt+drift":
        model = drift or DriftModel()
        return drift_poses(gt, seed=int(np.random.default_rng([seed, _STREAM_DRIFT]).integers(2**31)),
                           model=model), {"source": "gt+drift", "drift_model": model.as_dict()}
    callback = None if progress is None else (lambda i, n: progress(f"odometry {source}", i, n))
    poses = run_odometry(frames, stamps, source, initial=gt[0], progress=callback)
    return poses, {"source": source, "initial": "ground truth of frame 0"}


def _check_positive(**values: float) -> None:
    for name, value in values.items():
        if not value > 0:
            raise ConfigError(f"{name}={value} must be > 0")


def simulate_hpmb(object_name: str = "quadruped", *, sensor: str = "vlp16", seed: int = 0, n_groups: int = 18,
                  turns_per_group: int = 5, rail_step_m: float = 0.05, turn_step_deg: float = 5.0,
                  distance_m: float = 2.0, odometry: str = "gt", mesh_path: str | os.PathLike[str] | None = None,
                  drift: DriftModel | None = None, gt_max_views: int = 30, gt_step_deg: float = 0.1,
                  gt_voxel_m: float = 0.002, progress: Progress | None = None) -> Capture:
    """Simulate the HPMB protocol (docs/SIMULATOR.md): an object 2 m from a LiDAR on a rail.

    K = n_groups * turns_per_group frames at 10 Hz. The world frame is the object's (turntable)
    frame, the object standing on z = 0; the sensor is level at the object's mid height, and
    ``distance_m`` from the turntable axis. ``mesh_path`` (PLY/OBJ/OFF/STL) replaces the procedural
    object. ``odometry``: 'gt', 'gt+drift', 'icp', 'gicp' or 'kiss'.

    The ground-truth surface is the noise-free reference scanner (``gt_step_deg`` grid over the
    sensor's elevation range) at up to ``gt_max_views`` of the K poses, evenly spread, merged
    and thinned to one point per ``gt_voxel_m`` cube.
    """
    t_start = time.perf_counter()
    _check_positive(rail_step_m=rail_step_m, distance_m=distance_m, gt_max_views=gt_max_views,
                    gt_step_deg=gt_step_deg)
    if odometry not in ODOMETRY_SOURCES:
        raise ConfigError(f"odometry={odometry!r} is unknown (choose from {', '.join(ODOMETRY_SOURCES)})")
    sensor_model = get_sensor(sensor)
    if mesh_path is not None:
        mesh = load_mesh(mesh_path)
        object_label = os.fspath(mesh_path)
    else:
        mesh = make_object(object_name, seed)
        object_label = object_name
    lo, hi = mesh.bounds
    sensor_height = float((lo[2] + hi[2]) / 2)
    if distance_m <= float(np.linalg.norm(hi[:2] - lo[:2])) / 2:
        raise ConfigError(f"distance_m={distance_m} puts the sensor inside the object's footprint")
    scene = RayScene(mesh)
    poses_gt, group, turn = hpmb_poses(n_groups=n_groups, turns_per_group=turns_per_group, rail_step_m=rail_step_m,
                                       turn_step_deg=turn_step_deg, distance_m=distance_m,
                                       sensor_height_m=sensor_height)
    stamps = _stamps(len(poses_gt), sensor_model.rate_hz)
    rng = np.random.default_rng([seed, _STREAM_SENSOR])
    frames = []
    for k, T in enumerate(poses_gt):
        frames.append(scan(scene, sensor_model, T, rng))
        if progress is not None:
            progress("scan", k + 1, len(poses_gt))
    t_scan = time.perf_counter()
    gt_surface, gt_views = _gt_surface(scene, sensor_model, poses_gt, max_views=gt_max_views, step_deg=gt_step_deg,
                                       voxel_m=gt_voxel_m, seed=seed, windowed=True)
    t_gt = time.perf_counter()
    poses_odom, odom_meta = _odometry(odometry, [xyz(f) for f in frames], stamps, poses_gt, seed, drift, progress)
    t_odom = time.perf_counter()
    metadata = {
        "version": CAPTURE_VERSION, "kind": "hpmb", "object": object_label, "mesh_path": None if mesh_path is None
        else os.fspath(mesh_path), "seed": int(seed), "sensor": sensor_model.describe(),
        "noise": {"range_sigma_m": sensor_model.range_sigma_m, "dropout_prob": sensor_model.dropout_prob,
                  "grazing_dropout_cos": sensor_model.grazing_dropout_cos},
        "n_frames": len(frames), "rate_hz": sensor_model.rate_hz,
        "start_stamp_ns": int(stamps[0]), "end_stamp_ns": int(stamps[-1]),
        "points_per_frame": {"min": int(min(map(len, frames))), "median": float(np.median(list(map(len, frames)))),
                             "max": int(max(map(len, frames)))},
        "protocol": {"n_groups": n_groups, "turns_per_group": turns_per_group, "rail_step_m": rail_step_m,
                     "turn_step_deg": turn_step_deg, "distance_m": distance_m, "sensor_height_m": sensor_height,
                     "group": group.tolist(), "turn_deg": turn.tolist()},
        "object_bounds_m": [lo.tolist(), hi.tolist()],
        "odometry": odom_meta,
        "gt_surface": {"points": int(len(gt_surface)), "scanner": "reference (noise-free)",
                       "grid_step_deg": gt_step_deg, "voxel_m": gt_voxel_m, "view_frames": gt_views},
        "frames": {"world": "map", "odometry": "odom", "sensor": "lidar"},
        "timing_s": {"scan": round(t_scan - t_start, 3), "gt_surface": round(t_gt - t_scan, 3),
                     "odometry": round(t_odom - t_gt, 3)},
    }
    return Capture(stamps, frames, poses_gt, poses_odom, gt_surface, metadata)


def simulate_vehicle(*, sensor: str = "hdl64", seed: int = 0, n_frames: int = 50, speed_mps: float = 8.0,
                     odometry: str = "gt", drift: DriftModel | None = None, gt_max_views: int = 10,
                     gt_step_deg: float = 0.2, gt_voxel_m: float = 0.05, sensor_height_m: float = 1.73,
                     motion_distortion: bool = False, progress: Progress | None = None) -> Capture:
    """Simulate a KITTI-like drive: a street scene (ground, buildings, cars, poles, trees), 10 Hz.

    The vehicle starts from rest, accelerates at 2.5 m/s^2 and drives the road's centreline at
    ``speed_mps``; the sensor is level at
    ``sensor_height_m`` (KITTI's Velodyne height). Each frame is cast from one pose (no motion
    distortion) unless ``motion_distortion``: then the sensor moves during each revolution
    towards the next frame's pose (the last frame extrapolates the last motion), each point is
    in the sensor frame at its firing time, and ``T_world_sensor_gt[k]`` is the pose at the
    revolution's start (the stamp), so deskewing with the ``time`` field is exact. The world
    frame is the scene's. ``gt_surface`` is the noise-free reference
    scanner at up to ``gt_max_views`` poses, thinned to ``gt_voxel_m``.
    """
    t_start = time.perf_counter()
    if n_frames < 2:
        raise ConfigError(f"n_frames={n_frames} must be >= 2")
    _check_positive(speed_mps=speed_mps, gt_max_views=gt_max_views, gt_step_deg=gt_step_deg)
    if odometry not in ODOMETRY_SOURCES:
        raise ConfigError(f"odometry={odometry!r} is unknown (choose from {', '.join(ODOMETRY_SOURCES)})")
    sensor_model = get_sensor(sensor)
    drive_m = float(drive_distances(n_frames, speed_mps=speed_mps, rate_hz=sensor_model.rate_hz)[-1])
    street = make_street_scene(seed=seed, length_m=max(40.0, drive_m + 30.0))
    scene = RayScene(street.mesh, street.reflectivity)
    poses_gt = driving_poses(street.centreline_xy, n_frames=n_frames, speed_mps=speed_mps,
                             rate_hz=sensor_model.rate_hz, sensor_height_m=sensor_height_m, seed=seed)
    stamps = _stamps(n_frames, sensor_model.rate_hz)
    rng = np.random.default_rng([seed, _STREAM_SENSOR])
    frames = []
    for k, T in enumerate(poses_gt):
        T_end = None
        if motion_distortion:
            T_end = poses_gt[k + 1] if k + 1 < n_frames else T @ (invert(poses_gt[k - 1]) @ T)
        frames.append(scan(scene, sensor_model, T, rng, windowed=False, T_world_sensor_end=T_end))
        if progress is not None:
            progress("scan", k + 1, n_frames)
    t_scan = time.perf_counter()
    gt_surface, gt_views = _gt_surface(scene, sensor_model, poses_gt, max_views=gt_max_views, step_deg=gt_step_deg,
                                       voxel_m=gt_voxel_m, seed=seed, windowed=False)
    t_gt = time.perf_counter()
    poses_odom, odom_meta = _odometry(odometry, [xyz(f) for f in frames], stamps, poses_gt, seed, drift, progress)
    t_odom = time.perf_counter()
    metadata = {
        "version": CAPTURE_VERSION, "kind": "vehicle", "object": "street", "seed": int(seed),
        "sensor": sensor_model.describe(),
        "noise": {"range_sigma_m": sensor_model.range_sigma_m, "dropout_prob": sensor_model.dropout_prob,
                  "grazing_dropout_cos": sensor_model.grazing_dropout_cos},
        "n_frames": n_frames, "rate_hz": sensor_model.rate_hz,
        "start_stamp_ns": int(stamps[0]), "end_stamp_ns": int(stamps[-1]),
        "points_per_frame": {"min": int(min(map(len, frames))), "median": float(np.median(list(map(len, frames)))),
                             "max": int(max(map(len, frames)))},
        "trajectory": {"speed_mps": speed_mps, "sensor_height_m": sensor_height_m, "length_m": drive_m,
                       "start_accel_mps2": 2.5, "motion_distortion": bool(motion_distortion)},
        "scene": street.counts, "odometry": odom_meta,
        "gt_surface": {"points": int(len(gt_surface)), "scanner": "reference (noise-free)",
                       "grid_step_deg": gt_step_deg, "voxel_m": gt_voxel_m, "view_frames": gt_views},
        "frames": {"world": "map", "odometry": "odom", "sensor": "lidar"},
        "timing_s": {"scan": round(t_scan - t_start, 3), "gt_surface": round(t_gt - t_scan, 3),
                     "odometry": round(t_odom - t_gt, 3)},
    }
    return Capture(stamps, frames, poses_gt, poses_odom, gt_surface, metadata)


def __getattr__(name: str):
    # write_capture lives beside the bag code; re-exported here for the documented interface
    if name in ("write_capture", "capture_paths"):
        from dsmnet_ros.sim import bagout

        return getattr(bagout, name)
    raise AttributeError(name)
