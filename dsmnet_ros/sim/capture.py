"""Simulated captures: the HPMB object protocol, vehicle-scale street sequences, a street loop
that returns to its start, and an indoor corridor with a weak direction.

A :class:`Capture` holds K frames at 10 Hz, their ground-truth and odometry poses and a dense
noise-free ground-truth surface. :func:`write_capture` (in :mod:`dsmnet_ros.sim.bagout`) turns
it into a rosbag2 bag plus side files.

Random streams: one capture seed gives the object (``make_object(name, seed)``) and, through
``numpy.random.default_rng([seed, stream])``, independent streams for sensor noise, the
ground-truth reference scan and the drift and white-noise models, so changing the odometry source
never changes the frames.
"""
from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from dsmnet_ros.errors import ConfigError
from dsmnet_ros.geometry.se3 import invert, transform_points
from dsmnet_ros.geometry.voxels import voxel_downsample
from dsmnet_ros.odometry import ODOMETRY_METHODS, DriftModel, drift_poses, run_odometry
from dsmnet_ros.odometry.drift import PoseNoiseModel, noisy_poses
from dsmnet_ros.sim.objects import load_mesh, make_object
from dsmnet_ros.sim.raycast import RayScene, scan, xyz
from dsmnet_ros.sim.scenes import make_corridor_scene, make_loop_scene, make_street_scene, rounded_rectangle
from dsmnet_ros.sim.sensors import SensorModel, get_sensor
from dsmnet_ros.sim.trajectories import corridor_poses, drive_distances, driving_poses, hpmb_poses

#: first frame stamp of every capture (2023-11-14T22:13:20Z), then 1 / rate_hz apart
START_STAMP_NS = 1_700_000_000_000_000_000
#: odometry sources accepted by the simulators
ODOMETRY_SOURCES: tuple[str, ...] = ("gt", "gt+drift", "gt+noise", "gt+small", "gt+jump", "gt+stall",
                                      *ODOMETRY_METHODS)
#: 'gt+small': a good odometry stack (1 cm / 0.1 deg of white pose noise), which must come out no worse
SMALL_NOISE = PoseNoiseModel(translation_sigma_m=0.01, rotation_sigma_deg=0.1)
#: 'gt+jump': that stack re-initialising once, halfway through: every later pose is off by this
#: (rx, ry, rz rad, tx, ty, tz m) in the odom frame (0.5 m, 0.3 m and 3 deg of yaw)
JUMP = (0.0, 0.0, float(np.radians(3.0)), 0.5, 0.3, 0.0)
#: 'gt+stall': that stack reporting no motion for this many frames from a third of the way through,
#: then going on from where it stopped (the motion of the stalled frames is lost)
STALL_FRAMES = 15
CAPTURE_VERSION = 1

_STREAM_SENSOR, _STREAM_REFERENCE, _STREAM_DRIFT, _STREAM_NOISE = 1, 2, 3, 4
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
    return voxel_downsample(np.concatenate(clouds), voxel_m, reduce="first").astype(np.float32), views


def _odometry(source: str, frames: list[np.ndarray], stamps: np.ndarray, gt: np.ndarray, seed: int,
              drift: DriftModel | None, progress: Progress | None,
              noise: PoseNoiseModel | None = None) -> tuple[np.ndarray, dict]:
    if source not in ODOMETRY_SOURCES:
        raise ConfigError(f"odometry={source!r} is unknown (choose from {', '.join(ODOMETRY_SOURCES)})")
    if source == "gt":
        return gt.copy(), {"source": "gt"}
    if source == "gt+noise":
        model = noise or PoseNoiseModel()
        return noisy_poses(gt, seed=int(np.random.default_rng([seed, _STREAM_NOISE]).integers(2**31)),
                           model=model), {"source": "gt+noise", "noise_model": model.as_dict()}
    if source == "gt+small":
        return noisy_poses(gt, seed=int(np.random.default_rng([seed, _STREAM_NOISE, 1]).integers(2**31)),
                           model=SMALL_NOISE), {"source": "gt+small", "noise_model": SMALL_NOISE.as_dict()}
    if source in ("gt+jump", "gt+stall"):
        poses = noisy_poses(gt, seed=int(np.random.default_rng([seed, _STREAM_NOISE, 1]).integers(2**31)),
                            model=SMALL_NOISE)
        return input_failure(poses, gt, source), {"source": source, "noise_model": SMALL_NOISE.as_dict(),
                                                  "jump": list(JUMP), "stall_frames": STALL_FRAMES}
    if source == "gt+drift":
        model = drift or DriftModel()
        return drift_poses(gt, seed=int(np.random.default_rng([seed, _STREAM_DRIFT]).integers(2**31)),
                           model=model), {"source": "gt+drift", "drift_model": model.as_dict()}
    callback = None if progress is None else (lambda i, n: progress(f"odometry {source}", i, n))
    poses = run_odometry(frames, stamps, source, initial=gt[0], progress=callback)
    return poses, {"source": source, "initial": "ground truth of frame 0"}


def input_failure(poses: np.ndarray, gt: np.ndarray, kind: str) -> np.ndarray:
    """``poses`` (N, 4, 4) with one failure of the stack: 'gt+jump' (every pose from N // 2 on
    off by :data:`JUMP`) or 'gt+stall' (:data:`STALL_FRAMES` frames from N // 3 on held at the
    first one's pose, later ones moved by the true motion from the end of the stall)."""
    from dsmnet_ros.geometry.se3 import exp_se3

    out = np.array(poses, dtype=np.float64, copy=True)
    n = len(out)
    if kind == "gt+jump":
        out[n // 2:] = exp_se3(np.array(JUMP)) @ out[n // 2:]
    elif kind == "gt+stall":
        start, end = n // 3, min(n // 3 + STALL_FRAMES, n)
        out[start:end] = out[start]
        if end < n:
            out[end:] = out[start] @ invert(gt[end - 1]) @ gt[end:]
    else:
        raise ConfigError(f"input failure {kind!r} is unknown (gt+jump, gt+stall)")
    return out


def _check_positive(**values: float) -> None:
    for name, value in values.items():
        if not value > 0:
            raise ConfigError(f"{name}={value} must be > 0")


def simulate_hpmb(object_name: str = "quadruped", *, sensor: str = "vlp16", seed: int = 0, n_groups: int = 18,
                  turns_per_group: int = 5, rail_step_m: float = 0.05, turn_step_deg: float = 5.0,
                  distance_m: float = 2.0, odometry: str = "gt", mesh_path: str | os.PathLike[str] | None = None,
                  drift: DriftModel | None = None, gt_max_views: int = 30, gt_step_deg: float = 0.1,
                  gt_voxel_m: float = 0.002, progress: Progress | None = None,
                  noise: PoseNoiseModel | None = None) -> Capture:
    """Simulate the HPMB protocol (docs/SIMULATOR.md): an object 2 m from a LiDAR on a rail.

    K = n_groups * turns_per_group frames at 10 Hz. The world frame is the object's (turntable)
    frame, the object standing on z = 0; the sensor is level at the object's mid height, and
    ``distance_m`` from the turntable axis. ``mesh_path`` (PLY/OBJ/OFF/STL) replaces the procedural
    object. ``odometry``: 'gt', 'gt+drift' (``drift``), 'gt+noise' (``noise``), 'gt+small' (1 cm / 0.1 deg
    white noise), 'gt+jump' / 'gt+stall' ('gt+small' failing once, :func:`input_failure`), 'icp', 'gicp'
    or 'kiss'.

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
    poses_odom, odom_meta = _odometry(odometry, [xyz(f) for f in frames], stamps, poses_gt, seed, drift, progress,
                                      noise)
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


def _simulate_drive(scene: RayScene, sensor_model: SensorModel, poses_gt: np.ndarray, *, seed: int, odometry: str,
                    drift: DriftModel | None, noise: PoseNoiseModel | None, gt_max_views: int, gt_step_deg: float,
                    gt_voxel_m: float, motion_distortion: bool, progress: Progress | None, t_start: float,
                    metadata: dict) -> Capture:
    """Scan a scene along a trajectory (optionally moving during each revolution), add the
    ground-truth surface and the odometry; ``metadata`` (kind, object, trajectory, scene) is
    completed with what every vehicle-scale capture records."""
    n_frames = len(poses_gt)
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
    poses_odom, odom_meta = _odometry(odometry, [xyz(f) for f in frames], stamps, poses_gt, seed, drift, progress,
                                      noise)
    t_odom = time.perf_counter()
    head = {key: metadata.pop(key) for key in ("kind", "object")}
    trajectory, scene_meta = metadata.pop("trajectory"), metadata.pop("scene")
    out = {
        "version": CAPTURE_VERSION, **head, "seed": int(seed),
        "sensor": sensor_model.describe(),
        "noise": {"range_sigma_m": sensor_model.range_sigma_m, "dropout_prob": sensor_model.dropout_prob,
                  "grazing_dropout_cos": sensor_model.grazing_dropout_cos},
        "n_frames": n_frames, "rate_hz": sensor_model.rate_hz,
        "start_stamp_ns": int(stamps[0]), "end_stamp_ns": int(stamps[-1]),
        "points_per_frame": {"min": int(min(map(len, frames))), "median": float(np.median(list(map(len, frames)))),
                             "max": int(max(map(len, frames)))},
        "trajectory": {**trajectory, "motion_distortion": bool(motion_distortion)},
        "scene": scene_meta, "odometry": odom_meta,
        "gt_surface": {"points": int(len(gt_surface)), "scanner": "reference (noise-free)",
                       "grid_step_deg": gt_step_deg, "voxel_m": gt_voxel_m, "view_frames": gt_views},
        "frames": {"world": "map", "odometry": "odom", "sensor": "lidar"},
        "timing_s": {"scan": round(t_scan - t_start, 3), "gt_surface": round(t_gt - t_scan, 3),
                     "odometry": round(t_odom - t_gt, 3)},
        **metadata,
    }
    return Capture(stamps, frames, poses_gt, poses_odom, gt_surface, out)


def _check_drive(n_frames: int, odometry: str, **positive: float) -> None:
    if n_frames < 2:
        raise ConfigError(f"n_frames={n_frames} must be >= 2")
    _check_positive(**positive)
    if odometry not in ODOMETRY_SOURCES:
        raise ConfigError(f"odometry={odometry!r} is unknown (choose from {', '.join(ODOMETRY_SOURCES)})")


def simulate_vehicle(*, sensor: str = "hdl64", seed: int = 0, n_frames: int = 50, speed_mps: float = 8.0,
                     odometry: str = "gt", drift: DriftModel | None = None, gt_max_views: int = 10,
                     gt_step_deg: float = 0.2, gt_voxel_m: float = 0.05, sensor_height_m: float = 1.73,
                     motion_distortion: bool = False, progress: Progress | None = None,
                     noise: PoseNoiseModel | None = None) -> Capture:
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
    _check_drive(n_frames, odometry, speed_mps=speed_mps, gt_max_views=gt_max_views, gt_step_deg=gt_step_deg)
    sensor_model = get_sensor(sensor)
    drive_m = float(drive_distances(n_frames, speed_mps=speed_mps, rate_hz=sensor_model.rate_hz)[-1])
    street = make_street_scene(seed=seed, length_m=max(40.0, drive_m + 30.0))
    scene = RayScene(street.mesh, street.reflectivity)
    poses_gt = driving_poses(street.centreline_xy, n_frames=n_frames, speed_mps=speed_mps,
                             rate_hz=sensor_model.rate_hz, sensor_height_m=sensor_height_m, seed=seed)
    return _simulate_drive(
        scene, sensor_model, poses_gt, seed=seed, odometry=odometry, drift=drift, noise=noise,
        gt_max_views=gt_max_views, gt_step_deg=gt_step_deg, gt_voxel_m=gt_voxel_m,
        motion_distortion=motion_distortion, progress=progress, t_start=t_start,
        metadata={"kind": "vehicle", "object": "street", "scene": street.counts,
                  "trajectory": {"speed_mps": speed_mps, "sensor_height_m": sensor_height_m, "length_m": drive_m,
                                 "start_accel_mps2": 2.5}})


#: corner radius (m) and x:y aspect of the loop sized from the drive (simulate_loop)
LOOP_CORNER_RADIUS_M, LOOP_ASPECT = 10.0, 4.0 / 3.0


def simulate_loop(*, sensor: str = "vlp16", seed: int = 0, n_frames: int = 200, speed_mps: float = 7.0,
                  odometry: str = "gt", drift: DriftModel | None = None, noise: PoseNoiseModel | None = None,
                  size_m: tuple[float, float] | None = None, overlap_m: float = 0.0, gt_max_views: int = 12,
                  gt_step_deg: float = 0.2, gt_voxel_m: float = 0.05, sensor_height_m: float = 1.73,
                  motion_distortion: bool = False, progress: Progress | None = None) -> Capture:
    """Simulate one drive around a city block that ends where it started (a loop closure case).

    The road is a closed rounded rectangle (:func:`~dsmnet_ros.sim.scenes.make_loop_scene`),
    driven counter-clockwise from the middle of its southern straight, heading +x, starting from
    rest (2.5 m/s^2 up to ``speed_mps``), as :func:`simulate_vehicle` drives. By default
    (``size_m=None``) the loop is sized from the drive: its perimeter is the drive's length less
    ``overlap_m``, with a 4:3 aspect and 10 m corners, so that the last frame is back at the first
    frame's position and heading (``overlap_m > 0``: the last frames drive on past the start,
    over the first ones). An explicit ``size_m`` (x, y) gives a fixed loop whatever the drive (one
    that is too short does not close). Defaults: 200 frames at 7 m/s, a 42 x 31 m loop, about
    25k VLP-16 points per frame. ``metadata["loop"]`` records the loop and the true end-to-start
    distance and heading difference.
    """
    t_start = time.perf_counter()
    _check_drive(n_frames, odometry, speed_mps=speed_mps, gt_max_views=gt_max_views, gt_step_deg=gt_step_deg)
    if overlap_m < 0:
        raise ConfigError(f"overlap_m={overlap_m} must be >= 0")
    sensor_model = get_sensor(sensor)
    drive_m = float(drive_distances(n_frames, speed_mps=speed_mps, rate_hz=sensor_model.rate_hz)[-1])
    radius = LOOP_CORNER_RADIUS_M
    if size_m is None:
        # perimeter = 2 (x + y) - (8 - 2 pi) R with x = aspect * y
        perimeter = drive_m - overlap_m
        size_y = (perimeter + (8.0 - 2.0 * np.pi) * radius) / (2.0 * (1.0 + LOOP_ASPECT))
        if size_y < 20.0:
            raise ConfigError(f"n_frames={n_frames} at speed_mps={speed_mps} drive {drive_m:.0f} m, too short for a "
                              f"loop (at least {2 * (20.0 * (1 + LOOP_ASPECT)) - (8 - 2 * np.pi) * radius:.0f} m "
                              f"around, plus overlap_m)")
        size_m = (LOOP_ASPECT * size_y, size_y)
    size_m = (float(size_m[0]), float(size_m[1]))
    block = make_loop_scene(seed=seed, size_m=size_m, corner_radius_m=min(radius, min(size_m) / 2))
    scene = RayScene(block.mesh, block.reflectivity)
    half_x, half_y = block.half_size_m
    # the centreline driven: around once, and on past the start for the overlap and the look-ahead
    road = rounded_rectangle(np.arange(0.0, max(drive_m, block.perimeter_m) + 10.0, 0.25), half_x, half_y,
                             block.corner_radius_m)[0]
    poses_gt = driving_poses(road, n_frames=n_frames, speed_mps=speed_mps, rate_hz=sensor_model.rate_hz,
                             sensor_height_m=sensor_height_m, seed=seed)
    end_to_start = invert(poses_gt[0]) @ poses_gt[-1]
    loop_meta = {"size_m": list(size_m), "corner_radius_m": block.corner_radius_m, "perimeter_m": block.perimeter_m,
                 "overlap_m": round(drive_m - block.perimeter_m, 3),
                 "end_to_start_m": float(np.linalg.norm(end_to_start[:3, 3])),
                 "end_to_start_yaw_deg": float(np.degrees(np.arctan2(end_to_start[1, 0], end_to_start[0, 0])))}
    return _simulate_drive(
        scene, sensor_model, poses_gt, seed=seed, odometry=odometry, drift=drift, noise=noise,
        gt_max_views=gt_max_views, gt_step_deg=gt_step_deg, gt_voxel_m=gt_voxel_m,
        motion_distortion=motion_distortion, progress=progress, t_start=t_start,
        metadata={"kind": "loop", "object": "street loop", "scene": block.counts, "loop": loop_meta,
                  "trajectory": {"speed_mps": speed_mps, "sensor_height_m": sensor_height_m, "length_m": drive_m,
                                 "start_accel_mps2": 2.5}})


def simulate_corridor(*, sensor: str = "vlp16", seed: int = 0, n_frames: int = 200, speed_mps: float = 1.0,
                      odometry: str = "gt", drift: DriftModel | None = None, noise: PoseNoiseModel | None = None,
                      length_m: float | None = None, width_m: float = 2.5, height_m: float = 3.0,
                      n_doors: int = 4, wobble_m: float = 0.05, sensor_height_m: float = 0.8,
                      gt_max_views: int = 12, gt_step_deg: float = 0.2, gt_voxel_m: float = 0.05,
                      motion_distortion: bool = False, progress: Progress | None = None) -> Capture:
    """Simulate a robot going down a long, featureless corridor: registration is weak along its axis.

    The corridor (:func:`~dsmnet_ros.sim.scenes.make_corridor_scene`: floor, ceiling, two plane
    walls, ``n_doors`` seeded door recesses, open ends) runs along the world x axis from x = 0;
    ``length_m=None`` makes it 50 m, or longer when the walk needs it (5 m clear at each end).
    The sensor starts at x = 5 m from rest (1 m/s^2 up to ``speed_mps``), ``sensor_height_m`` above
    the floor, wobbling sideways by about ``wobble_m`` (:func:`~dsmnet_ros.sim.trajectories.corridor_poses`).
    Defaults: 200 frames at 1 m/s (20 m), about 28k VLP-16 points per frame. The scene's door
    positions are in ``metadata["scene"]["doors"]``.
    """
    t_start = time.perf_counter()
    _check_drive(n_frames, odometry, speed_mps=speed_mps, gt_max_views=gt_max_views, gt_step_deg=gt_step_deg)
    if not 0 < sensor_height_m < height_m:
        raise ConfigError(f"sensor_height_m={sensor_height_m} must be in (0, height_m={height_m})")
    if wobble_m < 0 or wobble_m > width_m / 4:
        raise ConfigError(f"wobble_m={wobble_m} must be in [0, width_m / 4 = {width_m / 4}]")
    sensor_model = get_sensor(sensor)
    start_x, accel = 5.0, 1.0
    walk_m = float(drive_distances(n_frames, speed_mps=speed_mps, rate_hz=sensor_model.rate_hz,
                                   start_accel_mps2=accel)[-1])
    needed = walk_m + 2 * start_x
    if length_m is None:
        length_m = max(50.0, needed)
    elif length_m < needed:
        raise ConfigError(f"length_m={length_m} is too short: the walk of {walk_m:.1f} m needs {needed:.1f} m")
    corridor = make_corridor_scene(seed=seed, length_m=length_m, width_m=width_m, height_m=height_m, n_doors=n_doors)
    scene = RayScene(corridor.mesh, corridor.reflectivity)
    poses_gt = corridor_poses(n_frames=n_frames, speed_mps=speed_mps, rate_hz=sensor_model.rate_hz,
                              start_x_m=start_x, sensor_height_m=sensor_height_m, wobble_m=wobble_m, seed=seed,
                              start_accel_mps2=accel)
    return _simulate_drive(
        scene, sensor_model, poses_gt, seed=seed, odometry=odometry, drift=drift, noise=noise,
        gt_max_views=gt_max_views, gt_step_deg=gt_step_deg, gt_voxel_m=gt_voxel_m,
        motion_distortion=motion_distortion, progress=progress, t_start=t_start,
        metadata={"kind": "corridor", "object": "corridor",
                  "scene": {**corridor.counts, "length_m": corridor.length_m, "width_m": corridor.width_m,
                            "height_m": corridor.height_m, "doors": corridor.doors},
                  "trajectory": {"speed_mps": speed_mps, "sensor_height_m": sensor_height_m, "length_m": walk_m,
                                 "start_x_m": start_x, "start_accel_mps2": accel, "wobble_m": wobble_m,
                                 "axis": [1.0, 0.0, 0.0]}})

