"""Keyframe selection (translation, rotation and time thresholds) and keyframe preprocessing."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dsmnet_ros.config import InputConfig, KeyframeConfig
from dsmnet_ros.geometry.se3 import invert, rotation_angle_deg
from dsmnet_ros.pipeline.map_fusion import even_subsample, voxel_downsample


@dataclass
class Keyframe:
    """One selected frame.

    Attributes:
        stamp_ns: cloud stamp.
        points_sensor: (N, 3) float32 preprocessed cloud in the sensor frame at ``stamp_ns``.
        T_odom_sensor: (4, 4) float64 odometry pose at ``stamp_ns``.
        T_map_sensor: (4, 4) float64 refined pose (the prior until a window refines it).
        refined: whether a window has refined it.
    """

    stamp_ns: int
    points_sensor: np.ndarray
    T_odom_sensor: np.ndarray
    T_map_sensor: np.ndarray
    refined: bool = False
    #: the keyframe's variable in the pose graph (its position since the last reset)
    index: int = -1


class KeyframeSelector:
    """Decides whether a frame is a keyframe: the first frame is; later ones once the sensor has
    moved ``min_translation_m``, turned ``min_rotation_deg`` or ``max_interval_s`` passed since
    the last keyframe (all measured on the odometry poses)."""

    def __init__(self, config: KeyframeConfig) -> None:
        self.config = config
        self._last_T: np.ndarray | None = None
        self._last_stamp_ns = 0

    def reset(self) -> None:
        self._last_T = None

    def is_keyframe(self, stamp_ns: int, T_odom_sensor: np.ndarray) -> bool:
        """True when the frame qualifies; the caller then calls :meth:`accept`."""
        if self._last_T is None:
            return True
        T_last_current = invert(self._last_T) @ T_odom_sensor
        if np.linalg.norm(T_last_current[:3, 3]) >= self.config.min_translation_m > 0:
            return True
        if rotation_angle_deg(T_last_current[:3, :3]) >= self.config.min_rotation_deg > 0:
            return True
        interval_ns = int(self.config.max_interval_s * 1e9)
        return interval_ns > 0 and stamp_ns - self._last_stamp_ns >= interval_ns

    def accept(self, stamp_ns: int, T_odom_sensor: np.ndarray) -> None:
        self._last_T = np.array(T_odom_sensor, dtype=np.float64)
        self._last_stamp_ns = int(stamp_ns)


def preprocess_cloud(points_sensor: np.ndarray, input_config: InputConfig,
                     keyframe_config: KeyframeConfig) -> np.ndarray:
    """Range crop, voxel downsampling and point cap of a sensor-frame cloud: (N, 3) -> (M, 3) f4."""
    points = np.asarray(points_sensor, dtype=np.float32)
    ranges = np.linalg.norm(points, axis=1)
    keep = (ranges >= input_config.min_range_m) & (ranges <= input_config.max_range_m)
    points = points[keep]
    points = voxel_downsample(points, keyframe_config.voxel_size_m)
    return even_subsample(points, keyframe_config.max_points)
