"""Frame-sequence odometry: ICP / GICP on a sliding local map (small_gicp) and KISS-ICP.

ICP and GICP register each frame (sensor frame) to a local map made of the last
``map_frames`` registered frames (world frame), starting from a constant-velocity prediction.
KISS-ICP runs its own adaptive-threshold voxel-map pipeline; its voxel size and thresholds are
scaled to the scene, because its defaults (1 m voxels for a 100 m sensor) are meant for roads,
not for an object 2 m away.
"""
from __future__ import annotations

from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace

import numpy as np

from dsmnet_ros.errors import ConfigError
from dsmnet_ros.geometry.se3 import check_T, invert, orthonormalize, transform_points

ODOMETRY_METHODS: tuple[str, ...] = ("icp", "gicp", "kiss")


@dataclass(frozen=True)
class OdometryConfig:
    """Tuning of the odometry runners (lengths in metres).

    voxel_m: downsampling voxel (ICP/GICP) and KISS-ICP voxel size.
    max_correspondence_m: correspondence gate of ICP/GICP (KISS-ICP adapts its own, starting from it).
    map_frames: how many past frames form the ICP/GICP local map.
    max_iterations: per-frame optimizer iterations.
    max_range_m / min_range_m: points outside are ignored.
    num_neighbors / source_num_neighbors: neighbours for GICP's per-point covariances in the
        local map / in the new frame. A single sparse frame needs more: with 20 neighbours a
        VLP-16 ring point sees only its own ring (a line), with 40 the next rings too (measured
        on four HPMB captures: mean translation error 0.52 -> 0.42 m over 90 frames).
    kiss_voxel_m: KISS-ICP's voxel size (its own default is max_range / 100 = 1 m on roads).
    max_correction_deg: an ICP/GICP result rotating more than this away from the constant-velocity
        prediction (or moving more than 3 gates) counts as diverged; the prediction is kept.
    """

    voxel_m: float = 0.25
    max_correspondence_m: float = 1.0
    map_frames: int = 10
    max_iterations: int = 30
    max_range_m: float = 100.0
    min_range_m: float = 0.0
    max_correction_deg: float = 20.0
    kiss_voxel_m: float = 1.0
    num_neighbors: int = 20
    source_num_neighbors: int = 40

    def __post_init__(self) -> None:
        if self.voxel_m <= 0 or self.max_correspondence_m <= 0 or self.kiss_voxel_m <= 0:
            raise ConfigError(f"voxel_m={self.voxel_m} and max_correspondence_m={self.max_correspondence_m} "
                              "must be > 0")
        if self.num_neighbors < 3 or self.source_num_neighbors < 3:
            raise ConfigError(f"num_neighbors={self.num_neighbors} and "
                              f"source_num_neighbors={self.source_num_neighbors} must be >= 3")
        if self.map_frames < 1 or self.max_iterations < 1:
            raise ConfigError(f"map_frames={self.map_frames} and max_iterations={self.max_iterations} must be >= 1")
        if not 0 <= self.min_range_m < self.max_range_m:
            raise ConfigError(f"need 0 <= min_range_m ({self.min_range_m}) < max_range_m ({self.max_range_m})")

    def as_dict(self) -> dict:
        return asdict(self)


def auto_config(frames_points_sensor: Sequence[np.ndarray], **overrides) -> OdometryConfig:
    """Scale the configuration to the scene from the median range r of the first non-empty frame.

    ICP/GICP: voxel = 1.5 % of r below r = 5 m (an object at 2 m gets 3 cm voxels), small_gicp's
    road default of 0.25 m above; gate = 10 voxels; points beyond 5 r (objects) or 100 m are ignored.
    KISS-ICP: 2.5 % of r (5 cm at 2 m, measured best on HPMB captures) below r = 5 m, and its
    road default of 1 m above (finer voxels cost seconds per 100k-point frame without helping).
    """
    sample = next((np.asarray(f) for f in frames_points_sensor if len(f)), None)
    if sample is None:
        raise ConfigError("odometry: every frame is empty")
    median_range = float(np.median(np.linalg.norm(sample[:, :3], axis=1)))
    voxel = float(np.clip(0.015 * median_range, 0.01, 0.5)) if median_range < 5.0 else 0.25
    kiss_voxel = float(np.clip(0.025 * median_range, 0.02, 1.0)) if median_range < 5.0 else 1.0
    base = OdometryConfig(voxel_m=voxel, max_correspondence_m=10 * voxel, kiss_voxel_m=kiss_voxel,
                          max_range_m=max(5.0 * median_range, 1.0) if median_range < 5.0 else 100.0)
    return replace(base, **overrides)


def _check_inputs(frames: Sequence[np.ndarray], stamps_ns) -> tuple[list[np.ndarray], np.ndarray]:
    stamps = np.asarray(stamps_ns, dtype=np.int64)
    if len(frames) == 0:
        raise ConfigError("odometry: frames_points_sensor is empty")
    if stamps.shape != (len(frames),):
        raise ConfigError(f"odometry: {len(stamps)} stamps for {len(frames)} frames")
    if np.any(np.diff(stamps) <= 0):
        raise ConfigError("odometry: stamps_ns must be strictly increasing")
    out = []
    for k, f in enumerate(frames):
        f = np.asarray(f, dtype=np.float64)
        if f.ndim != 2 or f.shape[1] < 3:
            raise ConfigError(f"odometry: frame {k} must be (N, 3), got shape {f.shape}")
        out.append(f[:, :3])
    return out, stamps


def _crop(points: np.ndarray, config: OdometryConfig) -> np.ndarray:
    r = np.linalg.norm(points, axis=1)
    keep = np.isfinite(r) & (r >= config.min_range_m) & (r <= config.max_range_m)
    return points[keep]


def run_odometry(frames_points_sensor: Sequence[np.ndarray], stamps_ns, method: str, *,
                 initial: np.ndarray | None = None, config: OdometryConfig | None = None,
                 progress: Callable[[int, int], None] | None = None) -> np.ndarray:
    """Estimate ``T_world_sensor`` (K, 4, 4) for K frames.

    Args:
        frames_points_sensor: K arrays (N_k, 3) of points in each frame's sensor frame.
        stamps_ns: (K,) strictly increasing integer nanoseconds.
        method: 'icp' (point-to-point, small_gicp), 'gicp' (small_gicp GICP) or 'kiss' (KISS-ICP).
        initial: (4, 4) pose of the first frame in the world (identity by default); all poses
            are expressed in that world frame.
        config: tuning; by default :func:`auto_config` scales it to the scene.

    A frame that is empty or fails to register keeps the constant-velocity prediction.
    """
    frames, stamps = _check_inputs(frames_points_sensor, stamps_ns)
    if method not in ODOMETRY_METHODS:
        raise ConfigError(f"odometry method={method!r} is unknown (choose from {', '.join(ODOMETRY_METHODS)})")
    T_world_first = np.eye(4) if initial is None else check_T(initial, "initial")
    config = config or auto_config(frames)
    frames = [_crop(f, config) for f in frames]
    if method == "kiss":
        poses_first = _run_kiss(frames, stamps, config, progress)
    else:
        poses_first = _run_small_gicp(frames, "ICP" if method == "icp" else "GICP", config, progress)
    return T_world_first[None] @ poses_first


def _run_small_gicp(frames: list[np.ndarray], registration_type: str, config: OdometryConfig,
                    progress) -> np.ndarray:
    import small_gicp

    poses = np.repeat(np.eye(4)[None], len(frames), axis=0)
    local_map: deque[np.ndarray] = deque(maxlen=config.map_frames)
    if len(frames[0]):
        local_map.append(frames[0])
    velocity = np.eye(4)  # T_prev_current of the last step
    for k in range(1, len(frames)):
        prediction = poses[k - 1] @ velocity
        poses[k] = prediction
        if len(frames[k]) >= 10 and local_map:
            target, target_tree = small_gicp.preprocess_points(
                np.concatenate(local_map), downsampling_resolution=config.voxel_m,
                num_neighbors=config.num_neighbors, num_threads=1)
            source, _ = small_gicp.preprocess_points(frames[k], downsampling_resolution=config.voxel_m,
                                                     num_neighbors=config.source_num_neighbors, num_threads=1)
            result = small_gicp.align(target, source, target_tree, init_T_target_source=prediction,
                                      registration_type=registration_type,
                                      max_correspondence_distance=config.max_correspondence_m,
                                      max_iterations=config.max_iterations, num_threads=1)
            T = np.asarray(result.T_target_source, dtype=np.float64)
            if _plausible(T, prediction, config):
                poses[k] = orthonormalize(T)
        velocity = orthonormalize(invert(poses[k - 1]) @ poses[k])
        if len(frames[k]):
            local_map.append(transform_points(poses[k], frames[k]))
        if progress is not None:
            progress(k + 1, len(frames))
    return poses


def _plausible(T: np.ndarray, prediction: np.ndarray, config: OdometryConfig) -> bool:
    """Reject non-finite results and corrections far beyond the correspondence gate (divergence)."""
    if not np.all(np.isfinite(T)) or np.abs(T).max() > 1e6:
        return False
    R = T[:3, :3]
    # a degenerate solve can return a finite but non-rigid matrix, which would compound
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-3 or np.linalg.det(R) <= 0:
        return False
    correction = invert(prediction) @ T
    angle = np.degrees(np.arccos(np.clip((np.trace(correction[:3, :3]) - 1) / 2, -1.0, 1.0)))
    shift_m = np.linalg.norm(correction[:3, 3])
    return bool(angle <= config.max_correction_deg and shift_m <= 3 * config.max_correspondence_m)


def _run_kiss(frames: list[np.ndarray], stamps: np.ndarray, config: OdometryConfig, progress) -> np.ndarray:
    from kiss_icp.config import KISSConfig
    from kiss_icp.kiss_icp import KissICP

    kiss_config = KISSConfig()
    kiss_config.data.max_range = config.max_range_m
    kiss_config.data.min_range = config.min_range_m
    kiss_config.data.deskew = False  # the simulator's frames are taken from a static pose
    kiss_config.mapping.voxel_size = config.kiss_voxel_m
    kiss_config.adaptive_threshold.initial_threshold = max(config.max_correspondence_m, 2 * config.kiss_voxel_m)
    kiss_config.adaptive_threshold.min_motion_th = min(0.1, config.kiss_voxel_m)  # KISS default 0.1 m, less for objects
    kiss_config.registration.max_num_threads = 1
    odometry = KissICP(kiss_config)
    poses = np.repeat(np.eye(4)[None], len(frames), axis=0)
    for k, frame in enumerate(frames):
        if len(frame):
            odometry.register_frame(frame, np.zeros(len(frame)))
            poses[k] = np.asarray(odometry.last_pose, dtype=np.float64)
        elif k:
            poses[k] = poses[k - 1]
        if progress is not None:
            progress(k + 1, len(frames))
    return poses
