"""Surface and trajectory metrics of the evaluation protocol (DESIGN.md, "Evaluation protocol").

Surface metrics compare a predicted point set against a ground-truth point set, both (N, 3) in
the same (world) frame, through nearest-neighbour distances from scipy's cKDTree:

- precision / recall / F-score at a threshold tau (default: 1% of the ground truth's bounding-box
  diagonal, "F-score@1%");
- CD-L2, paper Eq. 3: mean squared nearest-neighbour distance from pred to gt plus from gt to pred;
- CD-L1: the same with unsquared distances (metres here; multiply by 1000 to report mm).

Pose metrics compare float64 (4, 4) ``T_world_sensor`` poses (estimated vs ground truth, same
world frame, so no alignment is applied):

- E_R (degrees) and E_t (metres) per pose, via :func:`dsmnet_ros.geometry.se3.pose_error`;
- ATE RMSE of the translations, no alignment;
- RPE at a frame delta: the error of the relative motion ``T_i^-1 T_{i+delta}``.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from dsmnet_ros.errors import DsmnetError
from dsmnet_ros.geometry.se3 import invert, pose_error


class MetricError(DsmnetError):
    """A metric got malformed input (wrong shape, empty set, non-finite values, bad tau)."""


class FScore(NamedTuple):
    """Precision, recall and F-score at ``tau`` (metres)."""

    precision: float
    recall: float
    fscore: float
    tau: float


class Chamfer(NamedTuple):
    """Chamfer distances between two point sets.

    Attributes:
        l2: paper Eq. 3, mean squared NN distance pred->gt plus gt->pred (m^2).
        l1: mean unsquared NN distance pred->gt plus gt->pred (m).
        pred_to_gt: mean unsquared NN distance from pred to gt (m, the "accuracy" half).
        gt_to_pred: mean unsquared NN distance from gt to pred (m, the "completeness" half).
    """

    l2: float
    l1: float
    pred_to_gt: float
    gt_to_pred: float


class SurfaceMetrics(NamedTuple):
    """Everything the benchmark reports for one reconstructed surface against ground truth."""

    precision: float
    recall: float
    fscore: float
    tau: float
    cd_l2: float
    cd_l1_mm: float


class PoseErrors(NamedTuple):
    """Per-pose errors over a trajectory and their means.

    Attributes:
        E_R_deg: (N,) rotation errors in degrees.
        E_t_m: (N,) translation errors in metres.
        mean_E_R_deg: mean of ``E_R_deg``.
        mean_E_t_m: mean of ``E_t_m``.
    """

    E_R_deg: np.ndarray
    E_t_m: np.ndarray
    mean_E_R_deg: float
    mean_E_t_m: float


class RelativePoseError(NamedTuple):
    """RPE at ``delta`` frames: RMSE of translation (m) and mean rotation error (deg)."""

    trans_rmse_m: float
    rot_mean_deg: float
    delta: int
    n_pairs: int


def _check_points(points: np.ndarray, name: str) -> np.ndarray:
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise MetricError(f"{name} must be (N, 3), got shape {arr.shape}")
    if len(arr) == 0:
        raise MetricError(f"{name} is empty (0 points)")
    if not np.all(np.isfinite(arr)):
        raise MetricError(f"{name} has {int((~np.isfinite(arr)).any(axis=1).sum())} non-finite points")
    return arr


def _check_poses(poses: np.ndarray, name: str) -> np.ndarray:
    arr = np.asarray(poses, dtype=np.float64)
    if arr.ndim != 3 or arr.shape[1:] != (4, 4):
        raise MetricError(f"{name} must be (N, 4, 4), got shape {arr.shape}")
    if len(arr) == 0:
        raise MetricError(f"{name} is empty (0 poses)")
    if not np.all(np.isfinite(arr)):
        raise MetricError(f"{name} has non-finite entries")
    return arr


def bbox_diagonal(points: np.ndarray) -> float:
    """Length (m) of the diagonal of the axis-aligned bounding box of ``points`` (N, 3)."""
    arr = _check_points(points, "points")
    return float(np.linalg.norm(arr.max(axis=0) - arr.min(axis=0)))


def default_tau(gt: np.ndarray, fraction: float = 0.01) -> float:
    """The F-score threshold: ``fraction`` (1% by default) of the gt bounding-box diagonal (m)."""
    return fraction * bbox_diagonal(gt)


def nn_distances(query: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """(Q,) unsquared distance from each query point (Q, 3) to its nearest reference point (R, 3)."""
    q = _check_points(query, "query")
    r = _check_points(reference, "reference")
    dist, _ = cKDTree(r).query(q, k=1)
    return np.asarray(dist, dtype=np.float64)


def fscore(pred: np.ndarray, gt: np.ndarray, tau: float | None = None) -> FScore:
    """Precision, recall and F-score@tau of ``pred`` (N, 3) against ``gt`` (M, 3), same frame.

    A point counts as matched when its nearest neighbour in the other set is within ``tau``
    (inclusive). ``tau`` defaults to 1% of the gt bounding-box diagonal. F is 0 when P + R = 0.
    """
    return _fscore_and_distances(pred, gt, tau)[0]


def _fscore_and_distances(pred: np.ndarray, gt: np.ndarray,
                          tau: float | None) -> tuple[FScore, np.ndarray, np.ndarray]:
    """F-score@tau plus the two nearest-neighbour distance arrays (pred->gt, gt->pred) behind it."""
    pred = _check_points(pred, "pred")
    gt = _check_points(gt, "gt")
    if tau is None:
        tau = default_tau(gt)
    tau = float(tau)
    if not np.isfinite(tau) or tau <= 0.0:
        raise MetricError(f"tau must be a positive distance in metres, got {tau}")
    d_pred = nn_distances(pred, gt)
    d_gt = nn_distances(gt, pred)
    precision = float(np.mean(d_pred <= tau))
    recall = float(np.mean(d_gt <= tau))
    f = 0.0 if precision + recall == 0.0 else 2.0 * precision * recall / (precision + recall)
    return FScore(precision, recall, f, tau), d_pred, d_gt


def chamfer(pred: np.ndarray, gt: np.ndarray) -> Chamfer:
    """Both Chamfer distances of ``pred`` (N, 3) and ``gt`` (M, 3) from one pair of kNN queries."""
    pred = _check_points(pred, "pred")
    gt = _check_points(gt, "gt")
    d_pred = nn_distances(pred, gt)
    d_gt = nn_distances(gt, pred)
    return Chamfer(
        l2=float(np.mean(d_pred**2) + np.mean(d_gt**2)),
        l1=float(np.mean(d_pred) + np.mean(d_gt)),
        pred_to_gt=float(np.mean(d_pred)),
        gt_to_pred=float(np.mean(d_gt)),
    )


def chamfer_l2(pred: np.ndarray, gt: np.ndarray) -> float:
    """Paper Eq. 3 (m^2): mean_i min_j |p_i - g_j|^2 + mean_j min_i |g_j - p_i|^2."""
    return chamfer(pred, gt).l2


def chamfer_l1(pred: np.ndarray, gt: np.ndarray) -> float:
    """Unsquared Chamfer distance (m): mean NN distance both ways, summed. Report x1000 as mm."""
    return chamfer(pred, gt).l1


def surface_metrics(pred: np.ndarray, gt: np.ndarray, tau: float | None = None) -> SurfaceMetrics:
    """F-score@tau (default 1% of the gt bbox diagonal), CD-L2 (m^2) and CD-L1 (mm) in one pass."""
    fs, d_pred, d_gt = _fscore_and_distances(pred, gt, tau)
    return SurfaceMetrics(
        precision=fs.precision, recall=fs.recall, fscore=fs.fscore, tau=fs.tau,
        cd_l2=float(np.mean(d_pred**2) + np.mean(d_gt**2)),
        cd_l1_mm=1000.0 * float(np.mean(d_pred) + np.mean(d_gt)),
    )


def pose_errors(T_est: np.ndarray, T_gt: np.ndarray) -> PoseErrors:
    """E_R (deg) and E_t (m) of each estimated pose (N, 4, 4) against its ground truth (N, 4, 4)."""
    est = _check_poses(T_est, "T_est")
    gt = _check_poses(T_gt, "T_gt")
    if len(est) != len(gt):
        raise MetricError(f"T_est has {len(est)} poses but T_gt has {len(gt)}")
    errs = np.array([pose_error(a, b) for a, b in zip(est, gt)], dtype=np.float64).reshape(-1, 2)
    return PoseErrors(errs[:, 0], errs[:, 1], float(errs[:, 0].mean()), float(errs[:, 1].mean()))


def ate_rmse(T_est: np.ndarray, T_gt: np.ndarray) -> float:
    """Absolute trajectory error (m): RMSE of translation differences, no alignment applied."""
    est = _check_poses(T_est, "T_est")
    gt = _check_poses(T_gt, "T_gt")
    if len(est) != len(gt):
        raise MetricError(f"T_est has {len(est)} poses but T_gt has {len(gt)}")
    diff = est[:, :3, 3] - gt[:, :3, 3]
    return float(np.sqrt(np.mean(np.sum(diff**2, axis=1))))


def rpe(T_est: np.ndarray, T_gt: np.ndarray, delta: int = 1) -> RelativePoseError:
    """Relative pose error at ``delta`` frames.

    For each i, E_i = (T_gt_i^-1 T_gt_{i+delta})^-1 (T_est_i^-1 T_est_{i+delta}); returns the RMSE of
    ||t(E_i)|| (m) and the mean rotation angle of E_i (deg) over all N - delta pairs.
    """
    est = _check_poses(T_est, "T_est")
    gt = _check_poses(T_gt, "T_gt")
    if len(est) != len(gt):
        raise MetricError(f"T_est has {len(est)} poses but T_gt has {len(gt)}")
    if not isinstance(delta, (int, np.integer)) or delta < 1 or delta >= len(est):
        raise MetricError(f"rpe delta must be an integer in [1, {len(est) - 1}], got {delta}")
    rel_est = invert(est[:-delta]) @ est[delta:]
    rel_gt = invert(gt[:-delta]) @ gt[delta:]
    err = invert(rel_gt) @ rel_est
    trans = np.linalg.norm(err[:, :3, 3], axis=1)
    cos = np.clip((np.trace(err[:, :3, :3], axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    rot = np.degrees(np.arccos(cos))
    return RelativePoseError(float(np.sqrt(np.mean(trans**2))), float(np.mean(rot)), int(delta),
                             int(len(err)))
