"""BALM-style plane bundle adjustment over a window: our own implementation after Liu & Zhang,
"BALM: Bundle Adjustment for Lidar Mapping" (RA-L 2021), a classical baseline of the paper.

1. **Plane features.** The window's points (each frame subsampled to ``max_points_per_frame``)
   are put in the world frame with the current poses and hashed into voxels of
   ``voxel_size``. A voxel is a plane feature when it holds >= ``min_points_per_voxel`` points from
   >= 2 frames and its covariance eigenvalues satisfy lambda_min / lambda_mid < ``planarity_ratio``.
   Voxels that fail are split into 8 children, down to ``max_depth`` levels (BALM's adaptive
   voxelisation).
2. **Eigenvalue cost.** For the fixed voxel association, the cost is
   ``sum_v N_v * lambda_min(C_v)``, where C_v is the covariance of all points in voxel v under the
   current poses: the sum of squared distances to each voxel's best plane.
3. **Levenberg-Marquardt over the window poses.** The residual of point i in voxel v is
   ``n_v . (w_i - c_v)`` with n_v the smallest eigenvector and c_v the centroid of v. Its
   Jacobian differentiates w_i and the centroid c_v (which couples every frame that sees v);
   the normal's dependence is dropped, which leaves the gradient exact (n_v minimises the
   Rayleigh quotient, so its first-order effect on the cost vanishes) and approximates the
   Hessian. Poses are perturbed on the left about the window centroid o:
   ``w' = w + omega x (w - o) + v``. The minimised cost is the eigenvalue cost divided by
   ``plane_sigma_m^2`` plus a Gaussian prior that keeps each free pose near its odometry
   estimate (``prior_sigma_m``, ``prior_sigma_deg``): sparse object-scale windows leave some
   directions unconstrained by the planes, and without it BA drifts there. Each iteration's
   step is capped (``max_step_m``, ``max_step_deg``); LM damping adapts to whether the true
   cost fell. The first ``max(1, n_fixed)`` poses stay fixed (the gauge). The prior is our
   addition; BALM itself has none.
4. Association and LM are repeated ``outer_iterations`` times; the output is the union of all
   (not subsampled) points under the refined poses.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from dsmnet_ros.geometry.se3 import make_T, transform_points
from dsmnet_ros.options import Options, leaf
from dsmnet_ros.pipeline.backend import Backend, Window, WindowResult, register_backend


@dataclass
class BalmOptions(Options):
    """Options of the BALM-style backend (ROS parameters ``backend.balm.<field>``)."""

    prefix = "backend.balm"

    voxel_size: float = leaf(0.5, "edge of the root voxels (m)", gt=0.0, finite=True)
    max_depth: int = leaf(2, "how many times a non-planar voxel may be split into 8 children", lo=0, hi=6)
    min_points_per_voxel: int = leaf(10, "fewer points and a voxel is not a feature", lo=4)
    planarity_ratio: float = leaf(0.04, "a voxel is planar when lambda_min / lambda_mid is below this",
                                  gt=0.0, hi=1.0)
    max_points_per_frame: int = leaf(4000, "frames are randomly subsampled to this many points for the BA", lo=10)
    max_iterations: int = leaf(15, "LM iterations per association", lo=1)
    outer_iterations: int = leaf(2, "re-associations (voxelise again with the refined poses)", lo=1)
    initial_damping: float = leaf(1e-3, "initial LM damping factor (relative to diag(H))", gt=0.0, finite=True)
    plane_sigma_m: float = leaf(0.02, "expected point-to-plane noise; plane residuals are divided by it (m)",
                                gt=0.0, finite=True)
    prior_sigma_m: float = leaf(0.05, "translation prior: how far (1 sigma) a pose may move from its prior (m)",
                                gt=0.0, finite=True)
    prior_sigma_deg: float = leaf(2.0, "rotation prior, the same in degrees", gt=0.0, finite=True)
    max_step_m: float = leaf(0.05, "an LM step translating any pose farther than this is shrunk (m)",
                             gt=0.0, finite=True)
    max_step_deg: float = leaf(2.0, "an LM step rotating any pose more than this is shrunk (deg)",
                               gt=0.0, finite=True)
    seed: int = leaf(0, "seed of the subsampling")


@dataclass
class PlaneFeatures:
    """The voxel association of one BA round.

    Attributes:
        frame: (P,) frame index of each feature point.
        points_sensor: (P, 3) float64 feature points in their sensor frame.
        voxel: (P,) voxel id in [0, V) of each feature point.
        n_voxels: V.
    """

    frame: np.ndarray
    points_sensor: np.ndarray
    voxel: np.ndarray
    n_voxels: int


def _voxel_stats(points_world: np.ndarray, voxel: np.ndarray, n_voxels: int
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per-voxel count (V,), centroid (V, 3), eigenvalues (V, 3) ascending, eigenvectors (V, 3, 3)."""
    count = np.bincount(voxel, minlength=n_voxels).astype(np.float64)
    safe = np.maximum(count, 1.0)
    centroid = np.stack([np.bincount(voxel, points_world[:, a], n_voxels) for a in range(3)], axis=1) / safe[:, None]
    centred = points_world - centroid[voxel]
    cov = np.empty((n_voxels, 3, 3))
    for a in range(3):
        for b in range(a, 3):
            cov[:, a, b] = cov[:, b, a] = np.bincount(voxel, centred[:, a] * centred[:, b], n_voxels) / safe
    eigval, eigvec = np.linalg.eigh(cov)
    return count, centroid, eigval, eigvec


def plane_cost(points_world: np.ndarray, voxel: np.ndarray, n_voxels: int) -> float:
    """BALM's eigenvalue cost: sum over voxels of N_v * lambda_min(C_v) (m^2)."""
    count, _, eigval, _ = _voxel_stats(points_world, voxel, n_voxels)
    return float(np.sum(count * np.maximum(eigval[:, 0], 0.0)))


def extract_planes(points_sensor: list[np.ndarray], T_world_sensor: np.ndarray, options: BalmOptions
                   ) -> PlaneFeatures:
    """Adaptive voxelisation of the window into plane features (see the module docstring)."""
    frame = np.concatenate([np.full(len(p), k, dtype=np.int64) for k, p in enumerate(points_sensor)])
    local = np.concatenate(points_sensor, axis=0) if points_sensor else np.zeros((0, 3))
    world = np.concatenate([transform_points(T, p) for T, p in zip(T_world_sensor, points_sensor)], axis=0) \
        if points_sensor else np.zeros((0, 3))
    pending = np.arange(len(world))
    kept_points: list[np.ndarray] = []
    kept_voxel: list[np.ndarray] = []
    n_voxels = 0
    for depth in range(options.max_depth + 1):
        if len(pending) == 0:
            break
        size = options.voxel_size / (2**depth)
        keys = np.floor(world[pending] / size).astype(np.int64)
        _, inverse = np.unique(keys, axis=0, return_inverse=True)
        inverse = inverse.reshape(-1)
        n_cells = int(inverse.max()) + 1
        count, _, eigval, _ = _voxel_stats(world[pending], inverse, n_cells)
        frames_seen = np.zeros(n_cells, dtype=np.int64)
        # distinct frames per cell: count unique (cell, frame) pairs
        pairs = np.unique(inverse * (len(points_sensor) + 1) + frame[pending])
        np.add.at(frames_seen, pairs // (len(points_sensor) + 1), 1)
        big_enough = count >= options.min_points_per_voxel
        planar = eigval[:, 0] < options.planarity_ratio * np.maximum(eigval[:, 1], 1e-18)
        is_feature = big_enough & planar & (frames_seen >= 2) & (eigval[:, 1] > 0)
        take = is_feature[inverse]
        ids = np.cumsum(is_feature) - 1 + n_voxels
        kept_points.append(pending[take])
        kept_voxel.append(ids[inverse[take]])
        n_voxels += int(is_feature.sum())
        # only cells with enough points can yield planar children
        pending = pending[~take & big_enough[inverse]]
    sel = np.concatenate(kept_points) if kept_points else np.zeros(0, dtype=np.int64)
    vox = np.concatenate(kept_voxel) if kept_voxel else np.zeros(0, dtype=np.int64)
    return PlaneFeatures(frame=frame[sel], points_sensor=local[sel], voxel=vox.astype(np.int64), n_voxels=n_voxels)


def _apply_increment(T_world_sensor: np.ndarray, delta: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Left-perturb poses (F, 4, 4) by delta (F, 6) = (omega, v) about ``origin`` (3,)."""
    out = np.empty_like(T_world_sensor)
    for k, (T, d) in enumerate(zip(T_world_sensor, delta)):
        R = Rotation.from_rotvec(d[:3]).as_matrix()
        out[k] = make_T(R, origin + d[3:] - R @ origin) @ T
    return out


def _world_points(features: PlaneFeatures, T_world_sensor: np.ndarray) -> np.ndarray:
    R = T_world_sensor[features.frame, :3, :3]
    t = T_world_sensor[features.frame, :3, 3]
    return np.einsum("pij,pj->pi", R, features.points_sensor) + t


def _prior_deviation(poses: np.ndarray, priors: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """(F, 6) (omega, v) such that ``_apply_increment(priors, dev, origin) == poses``."""
    dev = np.zeros((len(poses), 6))
    for k, (T, T0) in enumerate(zip(poses, priors)):
        D = T @ np.linalg.inv(T0)
        dev[k, :3] = Rotation.from_matrix(D[:3, :3]).as_rotvec()
        dev[k, 3:] = D[:3, 3] - origin + D[:3, :3] @ origin
    return dev


def bundle_adjust(features: PlaneFeatures, T_world_sensor: np.ndarray, n_fixed: int, options: BalmOptions,
                  T_prior: np.ndarray | None = None) -> tuple[np.ndarray, dict[str, float]]:
    """Levenberg-Marquardt on the eigenvalue cost; returns refined poses (K, 4, 4) and diagnostics.

    The minimised cost is ``plane_cost / plane_sigma^2 + sum_f |omega_f / prior_sigma_rad|^2 +
    |v_f / prior_sigma_m|^2``, where (omega_f, v_f) is free frame f's deviation from its prior
    pose ``T_prior`` (default: the input poses). The prior keeps directions the planes leave
    unconstrained (sliding along a single plane) at the odometry's estimate.
    """
    K = len(T_world_sensor)
    poses = np.array(T_world_sensor, dtype=np.float64, copy=True)
    priors = poses.copy() if T_prior is None else np.asarray(T_prior, dtype=np.float64)
    free = np.arange(n_fixed, K)
    info = {"cost_initial": 0.0, "cost_final": 0.0, "iterations": 0, "accepted": 0}
    if features.n_voxels == 0 or len(free) == 0:
        return poses, info
    world = _world_points(features, poses)
    origin = world.mean(axis=0)
    inv_plane_var = 1.0 / options.plane_sigma_m**2
    prior_scale = np.concatenate([np.full(3, 1.0 / np.radians(options.prior_sigma_deg)),
                                  np.full(3, 1.0 / options.prior_sigma_m)])
    max_step_rad = np.radians(options.max_step_deg)

    def total_cost(trial_poses: np.ndarray, trial_world: np.ndarray) -> tuple[float, float]:
        plane = plane_cost(trial_world, features.voxel, features.n_voxels)
        dev = _prior_deviation(trial_poses[free], priors[free], origin) * prior_scale
        return plane * inv_plane_var + float(np.sum(dev**2)), plane

    cost, plane = total_cost(poses, world)
    info["cost_initial"] = plane
    damping = options.initial_damping
    col_of_frame = np.full(K, -1, dtype=np.int64)
    col_of_frame[free] = np.arange(len(free))
    point_free = col_of_frame[features.frame] >= 0
    for _ in range(options.max_iterations):
        info["iterations"] += 1
        count, centroid, _, eigvec = _voxel_stats(world, features.voxel, features.n_voxels)
        normal = eigvec[:, :, 0][features.voxel]  # (P, 3)
        residual = np.einsum("pi,pi->p", normal, world - centroid[features.voxel])
        # g_j = d(n . w_j)/d(omega, v) = [(w_j - o) x n, n]
        g = np.concatenate([np.cross(world - origin, normal), normal], axis=1)  # (P, 6)
        # per (voxel, free frame) sums of g, for the centroid's share of the Jacobian
        flat = features.voxel[point_free] * len(free) + col_of_frame[features.frame[point_free]]
        G = np.zeros((features.n_voxels * len(free), 6))
        np.add.at(G, flat, g[point_free])
        G = G.reshape(features.n_voxels, len(free) * 6) / np.maximum(count, 1.0)[:, None]
        J = -G[features.voxel]  # (P, n_par)
        rows = np.nonzero(point_free)[0]
        cols = 6 * col_of_frame[features.frame[rows]]
        for a in range(6):
            J[rows, cols + a] += g[rows, a]
        # plane term plus the prior term (its Jacobian is ~ diag(prior_scale) for small deviations)
        prior_res = (_prior_deviation(poses[free], priors[free], origin) * prior_scale).reshape(-1)
        prior_diag = np.tile(prior_scale**2, len(free))
        H = inv_plane_var * (J.T @ J) + np.diag(prior_diag)
        grad = inv_plane_var * (J.T @ residual) + np.tile(prior_scale, len(free)) * prior_res
        diag = np.maximum(np.diag(H), 1e-12)
        improved = False
        relative_drop = 0.0
        for _attempt in range(8):
            try:
                step = np.linalg.solve(H + damping * np.diag(diag), -grad)
            except np.linalg.LinAlgError:
                damping *= 10.0
                continue
            delta = np.zeros((K, 6))
            delta[free] = step.reshape(len(free), 6)
            # trust region on each pose's motion per iteration
            rot = np.linalg.norm(delta[:, :3], axis=1)
            trans = np.linalg.norm(delta[:, 3:], axis=1)
            shrink = np.minimum(1.0, np.minimum(max_step_rad / np.maximum(rot, 1e-15),
                                                options.max_step_m / np.maximum(trans, 1e-15)))
            delta *= shrink[:, None]
            trial = _apply_increment(poses, delta, origin)
            trial_world = _world_points(features, trial)
            trial_cost, trial_plane = total_cost(trial, trial_world)
            if trial_cost < cost:
                relative_drop = (cost - trial_cost) / max(cost, 1e-300)
                poses, world, cost, plane = trial, trial_world, trial_cost, trial_plane
                damping = max(damping / 3.0, 1e-9)
                improved = True
                info["accepted"] += 1
                break
            damping *= 4.0
        if not improved or relative_drop < 1e-7:
            break
    info["cost_final"] = plane
    return poses, info


@register_backend
class BalmBackend(Backend):
    """Plane bundle adjustment of the window poses; outputs the registered union."""

    name = "balm"
    options_cls = BalmOptions

    def __init__(self, options: BalmOptions | None = None) -> None:
        super().__init__(options)
        self.options.validate()

    def refine(self, window: Window) -> WindowResult:
        t0 = time.perf_counter()
        opts = self.options
        rng = np.random.default_rng(opts.seed + int(window.index))
        full = [np.asarray(p, dtype=np.float64) for p in window.points_sensor]
        sampled = [p if len(p) <= opts.max_points_per_frame
                   else p[rng.choice(len(p), opts.max_points_per_frame, replace=False)] for p in full]
        poses = np.array(window.T_world_sensor, dtype=np.float64, copy=True)
        priors = poses.copy()
        n_fixed = min(max(1, int(window.n_fixed)), len(window))
        info: dict[str, float] = {"n_fixed": n_fixed, "iterations": 0, "accepted": 0}
        t_assoc = t_lm = 0.0
        for outer in range(opts.outer_iterations):
            ta = time.perf_counter()
            features = extract_planes(sampled, poses, opts)
            tb = time.perf_counter()
            poses, round_info = bundle_adjust(features, poses, n_fixed, opts, T_prior=priors)
            t_assoc += tb - ta
            t_lm += time.perf_counter() - tb
            if outer == 0:
                info["cost_initial"] = round_info["cost_initial"]
            info["cost_final"] = round_info["cost_final"]
            info["n_planes"] = features.n_voxels
            info["n_feature_points"] = int(len(features.frame))
            info["iterations"] += round_info["iterations"]
            info["accepted"] += round_info["accepted"]
        tc = time.perf_counter()
        points_world = np.concatenate([transform_points(T, p) for T, p in zip(poses, full)], axis=0) \
            if full else np.zeros((0, 3))
        t1 = time.perf_counter()
        return WindowResult(
            T_world_sensor=poses,
            points_world=points_world.astype(np.float32),
            confidence=np.ones(len(points_world), dtype=np.float32),
            timings_s={"associate": t_assoc, "lm": t_lm, "accumulate": t1 - tc, "total": t1 - t0},
            info=info,
        )
