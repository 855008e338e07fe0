"""The ``passthrough`` backend: no refinement; the window cloud is the priors' union."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dsmnet_ros.geometry.se3 import transform_points
from dsmnet_ros.options import Options, leaf
from dsmnet_ros.pipeline.backend import Backend, Window, WindowResult, register_backend
from dsmnet_ros.pipeline.map_fusion import voxel_downsample


@dataclass
class PassthroughOptions(Options):
    """Options of the passthrough backend."""

    prefix = "backend.passthrough"

    voxel_size_m: float = leaf(0.05, "voxel size of the window cloud (0 keeps every point)", lo=0.0, hi=10.0)


def union_world(window: Window, T_world_sensor: np.ndarray, voxel_size_m: float) -> np.ndarray:
    """The window's clouds moved by ``T_world_sensor`` (K, 4, 4): one (M, 3) float32 cloud."""
    parts = [transform_points(T, pts.astype(np.float32, copy=False))
             for T, pts in zip(T_world_sensor, window.points_sensor)]
    union = np.concatenate(parts) if parts else np.zeros((0, 3), dtype=np.float32)
    return voxel_downsample(union.astype(np.float32, copy=False), voxel_size_m)


@register_backend
class PassthroughBackend(Backend):
    """Returns the prior poses unchanged (a baseline, and a cheap backend for tests)."""

    name = "passthrough"
    options_cls = PassthroughOptions
    refines_poses = False

    def refine(self, window: Window) -> WindowResult:
        T_world_sensor = np.array(window.T_world_sensor, dtype=np.float64)
        points_world = union_world(window, T_world_sensor, self.options.voxel_size_m)
        return WindowResult(T_world_sensor=T_world_sensor, points_world=points_world,
                            confidence=np.ones(len(points_world), dtype=np.float32))
