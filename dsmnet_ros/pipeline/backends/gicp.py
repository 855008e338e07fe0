"""The ``gicp`` backend: each new keyframe aligned to the growing window map with small_gicp.

The window's first ``max(n_fixed, 1)`` keyframes are the anchor and keep their poses. Every
later keyframe, in stamp order, starts from its prior corrected by the previous keyframe's
correction, is registered (GICP, ``T_world_sensor``) onto the union of the keyframes before it,
and joins that union. A registration that does not converge, or that moves the pose by more
than ``max_correction_m`` / ``max_correction_deg``, is rejected and the prior kept (counted in
``WindowResult.info['rejected']``).

Each keyframe's cloud is downsampled (``downsampling_m``), given its covariances and a KD-tree
once, when it first comes in as a source: a keyframe is in ``K / stride`` windows, and preparing
the clouds was most of a registration's cost (street scale, K = 5, stride 2: 7.6 ms to prepare a
14k-point source, 21 ms for a 57k-point target, 7 ms for the GICP iterations). The target is the
union of the earlier keyframes' downsampled points under their poses, downsampled once more
(where keyframes overlap) before its covariances are estimated.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from dsmnet_ros.geometry import gicp_prep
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
    voxel_resolution_m: float = leaf(1.0, "voxel size of the target's Gaussian voxel map (VGICP only, m)", gt=0.0)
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

    def __init__(self, options: GicpOptions | None = None) -> None:
        super().__init__(options)
        # {keyframe key: (prepared source, its downsampled points as (M, 3) float64)}: only the
        # current window's keyframes are kept (no reference to the window's arrays)
        self._prepared: dict[tuple, tuple[gicp_prep.PreparedCloud, np.ndarray]] = {}

    def reset(self) -> None:
        self._prepared.clear()

    @staticmethod
    def _key(stamp_ns: int, points: np.ndarray) -> tuple:
        """A keyframe's cache key: its stamp and the bytes of its points (a reset, or a new cloud
        under an old stamp, is prepared anew)."""
        return int(stamp_ns), points.shape, hash(np.ascontiguousarray(points).tobytes())

    def _prepare(self, key: tuple, points: np.ndarray) -> tuple[gicp_prep.PreparedCloud, np.ndarray]:
        """The keyframe's downsampled cloud with covariances and KD-tree, made once per keyframe."""
        found = self._prepared.get(key)
        if found is None:
            prepared = gicp_prep.prepare(points.astype(np.float64), self.options.downsampling_m)
            found = (prepared, np.asarray(prepared.cloud.points(), dtype=np.float64)[:, :3])
            self._prepared[key] = found
        return found

    def refine(self, window: Window) -> WindowResult:
        opts = self.options
        t0 = time.perf_counter()
        priors = np.array(window.T_world_sensor, dtype=np.float64)
        refined = priors.copy()
        n_anchor = min(max(window.n_fixed, 1), len(window))
        # GICP and VGICP on prepared clouds; ICP and PLANE_ICP (normals) go through small_gicp's
        # numpy overload, which prepares both clouds on every call
        cached = opts.registration_type in ("GICP", "VGICP")
        prepared = []
        if cached:
            keys = [self._key(st, pts) for st, pts in zip(window.stamps_ns, window.points_sensor)]
            for key in set(self._prepared) - set(keys):
                del self._prepared[key]  # keyframes that left the window
            prepared = [self._prepare(key, pts) for key, pts in zip(keys, window.points_sensor)]
        T_correction = np.eye(4)
        rejected = 0
        for k in range(n_anchor, len(window)):
            init = T_correction @ priors[k]
            result = self._align(window, prepared, refined, k, init) if k > 0 else None
            T_new = init
            if result is not None:
                candidate = np.array(result.T_target_source, dtype=np.float64)
                dR, dt = pose_error(candidate, init)
                if (result.converged and np.all(np.isfinite(candidate)) and dt <= opts.max_correction_m
                        and dR <= opts.max_correction_deg):
                    T_new = candidate
                else:
                    rejected += 1
            refined[k] = T_new
            T_correction = T_new @ invert(priors[k])
        points_world = union_world(window, refined, opts.output_voxel_m)
        return WindowResult(
            T_world_sensor=refined, points_world=points_world,
            confidence=np.ones(len(points_world), dtype=np.float32),
            timings_s={"gicp": time.perf_counter() - t0}, info={"rejected": rejected})


    def _align(self, window: Window, prepared: list, refined: np.ndarray, k: int, init: np.ndarray):
        """Keyframe k registered onto the union of keyframes 0..k-1 at ``refined``: small_gicp's
        result, or None when either cloud has under 10 points."""
        import small_gicp

        opts = self.options
        if prepared:
            source, down = prepared[k]
            if opts.registration_type == "VGICP":  # the earlier keyframes' covariances, voxelised
                voxels = small_gicp.GaussianVoxelMap(opts.voxel_resolution_m)
                for i in range(k):
                    voxels.insert(prepared[i][0].cloud, refined[i])
                if len(down) < 10 or voxels.size() < 1:
                    return None
                return small_gicp.align(voxels, source.cloud, init,
                                        max_correspondence_distance=opts.max_correspondence_m,
                                        num_threads=opts.num_threads, max_iterations=opts.max_iterations)
            target = gicp_prep.prepare(np.concatenate([transform_points(refined[i], prepared[i][1])
                                                       for i in range(k)]), opts.downsampling_m)
            if len(down) < 10 or target.cloud.size() < 10:
                return None
            return small_gicp.align(target.cloud, source.cloud, target.tree, init,
                                    registration_type=opts.registration_type,
                                    max_correspondence_distance=opts.max_correspondence_m,
                                    num_threads=opts.num_threads, max_iterations=opts.max_iterations)
        source_points = window.points_sensor[k].astype(np.float64)
        target_points = np.concatenate([transform_points(refined[i], window.points_sensor[i].astype(np.float64))
                                        for i in range(k)])
        if len(source_points) < 10 or len(target_points) < 10:
            return None
        return small_gicp.align(target_points, source_points, init, registration_type=opts.registration_type,
                                downsampling_resolution=opts.downsampling_m, voxel_resolution=opts.voxel_resolution_m,
                                max_correspondence_distance=opts.max_correspondence_m,
                                num_threads=opts.num_threads, max_iterations=opts.max_iterations)
