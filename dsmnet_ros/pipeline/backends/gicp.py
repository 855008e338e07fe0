"""The ``gicp`` backend: each new keyframe aligned to the growing window map with small_gicp.

The window's first ``max(n_fixed, 1)`` keyframes are the anchor and keep their poses. Every
later keyframe, in stamp order, starts from its prior corrected by the previous keyframe's
correction, is registered (GICP, ``T_world_sensor``) onto the union of the keyframes before it,
and joins that union. A registration that does not converge, or that moves the pose by more
than ``max_correction_m`` / ``max_correction_deg``, is rejected and the prior kept (counted in
``WindowResult.info['rejected']``).
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from dsmnet_ros.geometry.se3 import invert, pose_error, transform_points
from dsmnet_ros.options import Options, leaf
from dsmnet_ros.pipeline.backend import Backend, Window, WindowResult, register_backend
from dsmnet_ros.pipeline.backends.passthrough import union_world

_TYPES = ("GICP", "VGICP", "ICP", "PLANE_ICP")


@dataclass
class GicpOptions(Options):
    """Options of the gicp backend (small_gicp.align arguments, lengths in metres)."""

    prefix = "backend.gicp"

    registration_type: str = leaf("GICP", "small_gicp registration type", choices=_TYPES)
    downsampling_m: float = leaf(0.25, "voxel downsampling of source and target (m)", gt=0.0)
    max_correspondence_m: float = leaf(1.0, "correspondence distance (m)", gt=0.0)
    max_iterations: int = leaf(20, "GICP iterations", lo=1, hi=1000)
    num_threads: int = leaf(1, "small_gicp threads", lo=1, hi=64)
    max_correction_m: float = leaf(1.0, "a registration that moves the pose farther than this (m) is "
                                   "rejected and the prior kept", gt=0.0)
    max_correction_deg: float = leaf(10.0, "... or turns it more than this (deg)", gt=0.0)
    output_voxel_m: float = leaf(0.05, "voxel size of the window surface (0 keeps every point)", lo=0.0)


@register_backend
class GicpBackend(Backend):
    """Frame-to-window-map GICP refinement (small_gicp)."""

    name = "gicp"
    options_cls = GicpOptions

    def refine(self, window: Window) -> WindowResult:
        import small_gicp

        opts = self.options
        t0 = time.perf_counter()
        priors = np.array(window.T_world_sensor, dtype=np.float64)
        refined = priors.copy()
        n_anchor = min(max(window.n_fixed, 1), len(window))
        target_parts = [transform_points(refined[k], window.points_sensor[k].astype(np.float64))
                        for k in range(n_anchor)]
        T_correction = np.eye(4)
        rejected = 0
        for k in range(n_anchor, len(window)):
            source = window.points_sensor[k].astype(np.float64)
            init = T_correction @ priors[k]
            target = np.concatenate(target_parts) if target_parts else np.zeros((0, 3))
            T_new = init
            if len(source) >= 10 and len(target) >= 10:
                result = small_gicp.align(
                    target, source, init, registration_type=opts.registration_type,
                    downsampling_resolution=opts.downsampling_m,
                    max_correspondence_distance=opts.max_correspondence_m,
                    num_threads=opts.num_threads, max_iterations=opts.max_iterations)
                candidate = np.array(result.T_target_source, dtype=np.float64)
                dR, dt = pose_error(candidate, init)
                if (result.converged and np.all(np.isfinite(candidate)) and dt <= opts.max_correction_m
                        and dR <= opts.max_correction_deg):
                    T_new = candidate
                else:
                    rejected += 1
            refined[k] = T_new
            T_correction = T_new @ invert(priors[k])
            target_parts.append(transform_points(T_new, source))
        points_world = union_world(window, refined, opts.output_voxel_m)
        return WindowResult(
            T_world_sensor=refined, points_world=points_world,
            confidence=np.ones(len(points_world), dtype=np.float32),
            timings_s={"gicp": time.perf_counter() - t0}, info={"rejected": rejected})
