"""The ``dsmnet`` backend: the learned PCR+PCS cycle (dsmnet_ros.model.inference) per window.

The model is loaded once, lazily, on the first window (weights_only=True, on ``device``).
"""
from __future__ import annotations

import time
from dataclasses import dataclass

from dsmnet_ros.errors import ConfigError
from dsmnet_ros.pipeline.backend import Backend, Window, WindowResult, register_backend

_DEVICES = ("cpu", "cuda", "auto")


@dataclass
class DsmnetOptions:
    """Options of the dsmnet backend.

    weights: path of a weights file ('' = the weights shipped in the package).
    device: 'cpu', 'cuda' or 'auto'. iterations: T cycle iterations. num_threads: torch CPU
    threads during refine (0 = leave torch's setting). n_output: refined points per window
    (0 = the model's default; patched windows: approximate total). patch_extent_m: windows whose
    union spans more than this are sampled in spatial patches. patch_batch: patches per forward.
    seed: RNG seed of the sampling steps (RANSAC, D map), so a window always gives one answer.
    max_frame_points / voxel_m: vehicle-scale windows (union wider than patch_extent_m) are
    voxel downsampled per frame to at most max_frame_points centroids, the voxel edge starting
    at voxel_m metres and growing until the frame fits (object-level windows are not touched),
    and run vehicle_iterations cycle iterations (0 = ``iterations``; see model/inference.py).
    patch_points: points per PCS patch of patched windows (0 = the model's pcs.n_input).
    """

    weights: str = ""
    device: str = "cpu"
    iterations: int = 2
    num_threads: int = 1
    n_output: int = 0
    patch_extent_m: float = 8.0
    patch_batch: int = 8
    seed: int = 0
    max_frame_points: int = 2048
    voxel_m: float = 0.1
    vehicle_iterations: int = 1
    patch_points: int = 512

    def validate(self) -> None:
        if self.device not in _DEVICES and not self.device.startswith("cuda:"):
            raise ConfigError(f"backend.dsmnet.device={self.device!r} must be one of {list(_DEVICES)}")
        if not 1 <= self.iterations <= 10:
            raise ConfigError(f"backend.dsmnet.iterations={self.iterations} must be in [1, 10]")
        if not 0 <= self.num_threads <= 64:
            raise ConfigError(f"backend.dsmnet.num_threads={self.num_threads} must be in [0, 64]")
        if self.n_output < 0:
            raise ConfigError(f"backend.dsmnet.n_output={self.n_output} must be >= 0")
        if not self.patch_extent_m > 0:
            raise ConfigError(f"backend.dsmnet.patch_extent_m={self.patch_extent_m} must be > 0")
        if not 1 <= self.patch_batch <= 256:
            raise ConfigError(f"backend.dsmnet.patch_batch={self.patch_batch} must be in [1, 256]")
        if not 16 <= self.max_frame_points <= 1_000_000:
            raise ConfigError(f"backend.dsmnet.max_frame_points={self.max_frame_points} must be in [16, 1000000]")
        if not 0 <= self.vehicle_iterations <= 10:
            raise ConfigError(f"backend.dsmnet.vehicle_iterations={self.vehicle_iterations} must be in [0, 10]")
        if self.patch_points != 0 and not 32 <= self.patch_points <= 65536:
            raise ConfigError(f"backend.dsmnet.patch_points={self.patch_points} must be 0 or in [32, 65536]")
        if not self.voxel_m > 0:
            raise ConfigError(f"backend.dsmnet.voxel_m={self.voxel_m} must be > 0")


@register_backend
class DsmnetBackend(Backend):
    """DSMNet (PCR + PCS cycle) refinement of a window of keyframes."""

    name = "dsmnet"
    options_cls = DsmnetOptions

    def __init__(self, options: DsmnetOptions | None = None) -> None:
        super().__init__(options)
        self._model = None

    def _load(self):
        if self._model is None:
            from dsmnet_ros.model.inference import DSMNetInference

            opts = self.options
            self._model = DSMNetInference.from_weights(
                opts.weights or None, device=opts.device, iterations=opts.iterations,
                num_threads=opts.num_threads or None, patch_extent=opts.patch_extent_m,
                patch_batch=opts.patch_batch, seed=opts.seed, max_frame_points=opts.max_frame_points,
                voxel_m=opts.voxel_m, vehicle_iterations=opts.vehicle_iterations or None,
                patch_points=opts.patch_points or None)
        return self._model

    @property
    def device(self) -> str:
        return str(self._load().device)

    def refine(self, window: Window) -> WindowResult:
        t0 = time.perf_counter()
        model = self._load()
        t_load = time.perf_counter() - t0
        out = model.refine(window.points_sensor, window.T_world_sensor, n_fixed=window.n_fixed,
                           n_output=self.options.n_output or None)
        timings = {**out.timings_s, "load": t_load}
        return WindowResult(T_world_sensor=out.T_world_sensor, points_world=out.points_world,
                            confidence=out.confidence, timings_s=timings,
                            info={"maps": out.maps, "iterations": model.iterations, "window": window.index})
