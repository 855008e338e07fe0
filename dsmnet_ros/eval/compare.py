"""Before/after comparison of a raw odometry map and a refined map against ground truth.

Used by the demo (launch_scripts/demo.py) and reusable on any saved outputs: the raw map is the
capture's frames under the odometry poses, voxel-fused exactly like the refiner's map; the
refined map and trajectory are what the node saved (map.ply, trajectory.tum). All clouds are
(N, 3) in the world/map frame (the simulator's odometry frame coincides with the world at the
first frame, so no alignment is applied).
"""
from __future__ import annotations

import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from dsmnet_ros.eval.metrics import MetricError, ate_rmse, default_tau, pose_errors, surface_metrics
from dsmnet_ros.geometry.se3 import transform_points


@dataclass
class MapScore:
    """Figures of one map (and its trajectory) against the ground truth."""

    label: str
    n_points: int
    precision: float
    recall: float
    fscore: float
    tau_mm: float
    cd_l1_mm: float
    cd_l2_mm2: float
    E_R_deg: float
    E_t_mm: float
    ate_mm: float
    n_poses: int


def fused_map(points_sensor: list[np.ndarray], T_world_sensor: np.ndarray, voxel_size_m: float) -> np.ndarray:
    """(M, 3) float32 union of the frames (each (N_k, 3), sensor frame) under the poses
    (K, 4, 4), averaged per voxel of ``voxel_size_m`` like the refiner's map, in key order (0: no fusion)."""
    from dsmnet_ros.geometry.voxels import voxel_downsample

    union = np.concatenate([transform_points(T, np.asarray(p, dtype=np.float64))
                            for T, p in zip(T_world_sensor, points_sensor)]).astype(np.float32)
    return voxel_downsample(union, voxel_size_m, reduce="centroid")


def score_map(label: str, points_world: np.ndarray, gt_points: np.ndarray, stamps_ns: np.ndarray,
              T_world_sensor: np.ndarray, gt_stamps_ns: np.ndarray, T_world_sensor_gt: np.ndarray, *,
              tau: float | None = None) -> MapScore:
    """Surface figures of ``points_world`` (F-score at ``tau``, default 1% of the ground truth's
    diagonal) and pose figures of the poses at ``stamps_ns`` that have a ground-truth pose at the
    same stamp."""
    if len(points_world) == 0:
        raise MetricError(f"{label}: the map is empty")
    surf = surface_metrics(points_world, gt_points, tau=tau)
    index = {int(s): i for i, s in enumerate(gt_stamps_ns)}
    keep = [i for i, s in enumerate(stamps_ns) if int(s) in index]
    E_R = E_t = ate = float("nan")
    if keep:
        T_est = np.asarray(T_world_sensor)[keep]
        T_gt = np.asarray(T_world_sensor_gt)[[index[int(stamps_ns[i])] for i in keep]]
        pe = pose_errors(T_est, T_gt)
        E_R, E_t, ate = pe.mean_E_R_deg, 1000 * pe.mean_E_t_m, 1000 * ate_rmse(T_est, T_gt)
    return MapScore(label, int(len(points_world)), surf.precision, surf.recall, surf.fscore, 1000 * surf.tau,
                    surf.cd_l1_mm, surf.cd_l2 * 1e6, E_R, E_t, ate, len(keep))


def table(scores: list[MapScore]) -> str:
    """A markdown before/after table."""
    tau = f"{scores[0].tau_mm / 1000:.2f} m" if scores else "tau"
    lines = [f"| map | points | F-score@{tau} | precision | recall | CD-L1 (mm) | CD-L2 (mm^2) | E_R (deg) | E_t (mm) "
             "| ATE (mm) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for s in scores:
        lines.append(f"| {s.label} | {s.n_points} | {s.fscore:.3f} | {s.precision:.3f} | {s.recall:.3f} "
                     f"| {s.cd_l1_mm:.1f} | {s.cd_l2_mm2:.0f} | {s.E_R_deg:.3f} | {s.E_t_mm:.1f} | {s.ate_mm:.1f} |")
    return "\n".join(lines)


def scores_as_dicts(scores: list[MapScore]) -> list[dict]:
    return [asdict(s) for s in scores]


def plot_maps(path: str | os.PathLike[str], gt_points: np.ndarray, maps: dict[str, np.ndarray],
              title: str = "", max_points: int = 60000, *,
              trajectories: dict[str, np.ndarray] | None = None, tau: float | None = None) -> Path:
    """PNG: rows = top (x-y) and side (x-z) views; columns = ground truth then each map, the
    maps coloured by their distance to the ground truth (mm, clipped at 3 tau). ``trajectories``
    ({label: (N, 3) positions}) are drawn on the top views: each map's own (the one with its
    label) and 'ground truth' dashed on every panel. Atomic write."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from dsmnet_ros.io.atomic import atomic_path

    rng = np.random.default_rng(0)

    def thin(points: np.ndarray) -> np.ndarray:
        return points if len(points) <= max_points else points[rng.choice(len(points), max_points, replace=False)]

    tau = default_tau(gt_points) if tau is None else float(tau)
    tree = cKDTree(gt_points)
    trajectories = trajectories or {}
    columns = [("ground truth", thin(gt_points), None)]
    for label, points in maps.items():
        shown = thin(np.asarray(points))
        dist, _ = tree.query(shown, k=1)
        columns.append((label, shown, 1000 * dist))
    fig, axes = plt.subplots(2, len(columns), figsize=(4.2 * len(columns), 8.0), squeeze=False)
    lo, hi = gt_points.min(axis=0), gt_points.max(axis=0)
    if trajectories:  # a drive: frame the part of the scene around the trajectories
        xyz = np.concatenate([np.asarray(t)[:, :3] for t in trajectories.values()])
        t_lo, t_hi = xyz.min(axis=0), xyz.max(axis=0)
        margin = 0.4 * float((t_hi - t_lo)[:2].max()) + 5.0
        lo[:2], hi[:2] = np.maximum(lo[:2], t_lo[:2] - margin), np.minimum(hi[:2], t_hi[:2] + margin)
    pad = 0.08 * (hi - lo).max()
    scatter = None
    for col, (label, points, dist_mm) in enumerate(columns):
        for row, (a, b, view) in enumerate(((0, 1, "top (x-y)"), (0, 2, "side (x-z)"))):
            ax = axes[row][col]
            if dist_mm is None:
                ax.scatter(points[:, a], points[:, b], s=0.3, c="0.3", linewidths=0)
            else:
                order = np.argsort(dist_mm)  # far points drawn last, on top
                scatter = ax.scatter(points[order, a], points[order, b], s=0.3, c=dist_mm[order], cmap="viridis",
                                     vmin=0.0, vmax=3000 * tau, linewidths=0)
            if row == 0 and trajectories:
                truth = trajectories.get("ground truth")
                if truth is not None:
                    ax.plot(truth[:, 0], truth[:, 1], "--", color="black", lw=0.8, label="ground truth")
                own = trajectories.get(label)
                if own is not None:
                    ax.plot(own[:, 0], own[:, 1], "-", color="tab:red", lw=1.0, label="trajectory")
                    ax.plot(own[-1:, 0], own[-1:, 1], "o", color="tab:red", ms=3)
                ax.legend(fontsize=6, loc="lower right")
            ax.set_xlim(lo[a] - pad, hi[a] + pad)
            ax.set_ylim(lo[b] - pad, hi[b] + pad)
            ax.set_aspect("equal")
            ax.set_title(f"{label}: {view}", fontsize=9)
            ax.tick_params(labelsize=7)
    if scatter is not None:
        cbar = fig.colorbar(scatter, ax=axes.ravel().tolist(), shrink=0.6)
        cbar.set_label(f"distance to ground truth (mm; tau = {1000 * tau:.1f} mm)")
    if title:
        fig.suptitle(title, fontsize=10)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)
    return Path(path)
