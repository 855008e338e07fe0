"""How well a scan pins a pose: point-to-plane alignment residuals and information matrices.

A registration factor is only as good as its information matrix. Every backend's refined pose
of a keyframe is turned into a factor with the information of the point-to-plane alignment of
that keyframe to the other keyframes of its window, evaluated at the refined pose: the
Gauss-Newton Hessian ``sum_i J_i^T J_i / sigma^2`` of the residuals
``r_i = n_i . (T p_i - q_i)`` over the correspondences, with ``J_i = n_i^T R [-[p_i]x, I]``
(right perturbation ``T exp(xi)``, gtsam order ``[rot, trans]``).

Correlated errors (beam rings, a surface seen by one sensor) make ``N`` correspondences worth far
fewer independent ones, so the Hessian is rescaled to ``effective_points`` of them. A direction
the scene does not constrain (a corridor's axis, a plane's in-plane motion) keeps a tiny
eigenvalue, so the graph leaves that direction to the odometry.

The same correspondences give the consistency score used by the quality gate: the robust
(trimmed) mean point-to-plane distance of a keyframe to its neighbours. It needs no ground truth.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from dsmnet_ros.geometry.se3 import transform_points

#: neighbours for the target normals (PCA)
NORMAL_NEIGHBOURS = 8


class TargetSurface:
    """A target cloud prepared for point-to-plane queries.

    Attributes:
        points: (M, 3) float64 world-frame points.
        tree: scipy cKDTree over ``points``.
        normals: (M, 3) float64 unit normals (PCA of NORMAL_NEIGHBOURS neighbours).
        planarity: (M,) float64 in [0, 1], 1 for a clean plane, ~0 at an edge, a corner or a blob.

    Normals are computed lazily, only for the target points a query matched
    (:meth:`surface_at`), and kept: an alignment of a 2,500-point source against a 100k-point
    loop submap needs at most 2,500 of them. Each normal depends only on its point's neighbours in
    the whole target, so the values are those of computing all of them up front
    (``normals``/``planarity`` still give all M).
    """

    def __init__(self, points: np.ndarray, tree: cKDTree) -> None:
        self.points = points
        self.tree = tree
        self._normals = np.zeros((len(points), 3))
        self._planarity = np.zeros(len(points))
        self._done = np.zeros(len(points), dtype=bool)

    def surface_at(self, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Normals (n, 3) and planarity (n,) of target points ``idx`` (n,)."""
        idx = np.asarray(idx, dtype=np.int64)
        todo = np.unique(idx[~self._done[idx]])
        if len(todo):
            self._normals[todo], self._planarity[todo] = _pca_normals(self.points, self.tree, todo)
            self._done[todo] = True
        return self._normals[idx], self._planarity[idx]

    @property
    def normals(self) -> np.ndarray:
        return self.surface_at(np.arange(len(self.points)))[0]

    @property
    def planarity(self) -> np.ndarray:
        return self.surface_at(np.arange(len(self.points)))[1]


def _pca_normals(pts: np.ndarray, tree: cKDTree, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """PCA normals (n, 3) and planarity (n,) of points ``rows`` over their neighbours in ``pts``."""
    _, nn = tree.query(pts[rows], k=NORMAL_NEIGHBOURS)
    neigh = pts[nn]  # (n, k, 3)
    mean = neigh.mean(axis=1)
    cov = np.empty((len(rows), 3, 3))
    for a in range(3):  # six products instead of a batched einsum: several times faster here
        for b in range(a, 3):
            cov[:, a, b] = cov[:, b, a] = (neigh[:, :, a] * neigh[:, :, b]).mean(axis=1) - mean[:, a] * mean[:, b]
    w, V = np.linalg.eigh(cov)  # ascending
    # 1 for a clean plane; an edge or a corner (two planes in one neighbourhood: lambda0/lambda1
    # about 0.25 for an L) has an unreliable normal and gets ~0
    planarity = np.clip(1.0 - 3.0 * w[:, 0] / np.maximum(w[:, 1], 1e-18), 0.0, 1.0) ** 2
    return V[:, :, 0], planarity


class Alignment(NamedTuple):
    """A source scan against a target surface at one pose.

    Attributes:
        information: (6, 6) float64 information of the source pose (right perturbation).
        residual_m: trimmed mean |point-to-plane distance| of the matched points (inf if none).
        inlier_ratio: fraction of source points with a target neighbour within the distance.
        matched: number of matched source points.
    """

    information: np.ndarray
    residual_m: float
    inlier_ratio: float
    matched: int


def prepare_target(points_world: np.ndarray) -> TargetSurface | None:
    """Normals and planarity of a target cloud; None when it has too few points."""
    pts = np.asarray(points_world, dtype=np.float64)
    if len(pts) < NORMAL_NEIGHBOURS + 1:
        return None
    # an unbalanced tree without compacted nodes builds about 2x faster (70k points: 18 -> 9 ms)
    # and answers the same nearest neighbours: most targets are queried a few thousand times
    return TargetSurface(pts, cKDTree(pts, balanced_tree=False, compact_nodes=False))


def align(points_sensor: np.ndarray, T_world_sensor: np.ndarray, target: TargetSurface, *,
          max_distance_m: float, point_sigma_m: float, effective_points: float,
          trim: float = 0.8, max_points: int = 2500) -> Alignment:
    """Point-to-plane information and residual of ``points_sensor`` (N, 3) at ``T_world_sensor``.

    Args:
        max_distance_m: correspondences farther than this are outliers.
        point_sigma_m: the per-correspondence noise along the normal.
        effective_points: the Hessian is scaled to this many independent correspondences.
        trim: the residual is the mean of the smallest ``trim`` fraction of distances.
        max_points: the source is evenly subsampled to at most this many points.
    """
    src = np.asarray(points_sensor, dtype=np.float64)
    if len(src) > max_points:
        src = src[np.linspace(0, len(src) - 1, max_points).round().astype(np.int64)]
    if len(src) == 0:
        return Alignment(np.zeros((6, 6)), float("inf"), 0.0, 0)
    world = transform_points(T_world_sensor, src)
    dist, idx = target.tree.query(world, k=1, distance_upper_bound=max_distance_m)
    ok = np.isfinite(dist)
    n_ok = int(ok.sum())
    if n_ok < 6:
        return Alignment(np.zeros((6, 6)), float("inf"), n_ok / len(src), n_ok)
    p, q = src[ok], target.points[idx[ok]]
    n, weight = target.surface_at(idx[ok])
    plane_d = np.abs(np.einsum("ij,ij->i", n, world[ok] - q))
    keep = max(1, int(round(trim * n_ok)))
    residual = float(np.mean(np.sort(plane_d)[:keep]))
    R = T_world_sensor[:3, :3]
    nR = n @ R  # (m, 3) = (R^T n)^T: the normal in the source frame
    J = np.concatenate([np.cross(p, nR), nR], axis=1)  # n^T R [-[p]x, I] = [(p x R^T n)^T, (R^T n)^T]
    Jw = J * weight[:, None]
    H = (Jw.T @ J) / point_sigma_m ** 2
    H *= effective_points / max(float(weight.sum()), 1e-9)
    return Alignment(H, residual, n_ok / len(src), n_ok)


def pair_residual(points_sensor: np.ndarray, T_world_sensor: np.ndarray, target: TargetSurface, *,
                  max_distance_m: float, max_points: int = 4000) -> tuple[float, float]:
    """(trimmed point-to-plane residual, inlier ratio) of one scan against a target."""
    a = align(points_sensor, T_world_sensor, target, max_distance_m=max_distance_m,
              point_sigma_m=1.0, effective_points=1.0, max_points=max_points)
    return a.residual_m, a.inlier_ratio
