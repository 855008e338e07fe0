"""Synthetic odometry sources that need the ground truth: 'gt+drift' (a seeded random-walk
drift that accumulates) and 'gt+noise' (white noise on each absolute pose, which does not).

Drift model (per frame k >= 1, with Delta_k = inv(T_gt[k-1]) @ T_gt[k] the true motion):

    bias_k  = bias_{k-1} + N(0, bias_walk^2)                 (6-vector: rotation vector, translation)
    xi_k    = bias_k + N(0, white^2)
    T_odom[k] = T_odom[k-1] @ Delta_k @ exp(xi_k),   T_odom[0] = T_gt[0]

The translational parts scale with the true step length plus a floor, so a standing sensor
drifts little and a moving one drifts in proportion to distance travelled, as real odometry does:
sigma_t = translation_sigma_per_m * |t(Delta_k)| + translation_sigma_floor_m.
Rotation noise is per frame in degrees. All draws come from ``numpy.random.default_rng(seed)``.

White-noise model ('gt+noise', :func:`noisy_poses`), independently for each frame k >= 1:

    xi_k ~ N(0, diag(rotation_sigma^2 I3, translation_sigma^2 I3))   (rotation vector, translation)
    T_odom[k] = T_gt[k] @ exp(xi_k),   T_odom[0] = T_gt[0]

so the error of each pose is bounded (its sigma is the same at every frame), and the error of a
relative motion between any two frames is about sqrt(2) times it, however far apart they are.
The sigmas are per axis, in the sensor frame.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from dsmnet_ros.errors import ConfigError
from dsmnet_ros.geometry.se3 import exp_se3, invert


@dataclass(frozen=True)
class DriftModel:
    """Per-frame noise levels of the drift model (see the module docstring)."""

    rotation_sigma_deg: float = 0.05
    rotation_bias_walk_deg: float = 0.01
    translation_sigma_per_m: float = 0.01
    translation_bias_walk_per_m: float = 0.002
    translation_sigma_floor_m: float = 0.001

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            if not value >= 0:
                raise ConfigError(f"DriftModel.{name}={value} must be >= 0")

    def as_dict(self) -> dict:
        return asdict(self)


def drift_poses(T_world_sensor_gt: np.ndarray, *, seed: int, model: DriftModel | None = None) -> np.ndarray:
    """(K, 4, 4) drifted poses from (K, 4, 4) ground truth; deterministic given ``seed``."""
    model = model or DriftModel()
    gt = np.asarray(T_world_sensor_gt, dtype=np.float64)
    if gt.ndim != 3 or gt.shape[1:] != (4, 4) or len(gt) == 0:
        raise ConfigError(f"T_world_sensor_gt must be (K, 4, 4) with K >= 1, got {gt.shape}")
    rng = np.random.default_rng(seed)
    out = np.empty_like(gt)
    out[0] = gt[0]
    bias = np.zeros(6)
    rot_white = np.radians(model.rotation_sigma_deg)
    rot_walk = np.radians(model.rotation_bias_walk_deg)
    for k in range(1, len(gt)):
        delta = invert(gt[k - 1]) @ gt[k]
        step = float(np.linalg.norm(delta[:3, 3]))
        t_white = model.translation_sigma_per_m * step + model.translation_sigma_floor_m
        t_walk = model.translation_bias_walk_per_m * step
        draw = rng.standard_normal(12)
        bias[:3] += draw[:3] * rot_walk
        bias[3:] += draw[3:6] * t_walk
        xi = bias + np.concatenate([draw[6:9] * rot_white, draw[9:12] * t_white])
        out[k] = out[k - 1] @ delta @ exp_se3(xi)
    return out


@dataclass(frozen=True)
class PoseNoiseModel:
    """Per-axis sigmas of the white pose noise of 'gt+noise' (see the module docstring)."""

    translation_sigma_m: float = 0.05
    rotation_sigma_deg: float = 0.5

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            if not value >= 0:
                raise ConfigError(f"PoseNoiseModel.{name}={value} must be >= 0")

    def as_dict(self) -> dict:
        return asdict(self)


def noisy_poses(T_world_sensor_gt: np.ndarray, *, seed: int, model: PoseNoiseModel | None = None) -> np.ndarray:
    """(K, 4, 4) ground truth with white, non-accumulating noise on each pose but the first.

    Deterministic given ``seed``; frame 0 stays exact, as every odometry source here starts from
    the true first pose.
    """
    model = model or PoseNoiseModel()
    gt = np.asarray(T_world_sensor_gt, dtype=np.float64)
    if gt.ndim != 3 or gt.shape[1:] != (4, 4) or len(gt) == 0:
        raise ConfigError(f"T_world_sensor_gt must be (K, 4, 4) with K >= 1, got {gt.shape}")
    draws = np.random.default_rng(seed).standard_normal((len(gt), 6))
    sigmas = np.array([np.radians(model.rotation_sigma_deg)] * 3 + [model.translation_sigma_m] * 3)
    out = gt.copy()
    for k in range(1, len(gt)):
        out[k] = gt[k] @ exp_se3(draws[k] * sigmas)
    return out
