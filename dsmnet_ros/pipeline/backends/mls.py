"""MLS: our own moving-least-squares surface projection, in the style of PCL's MovingLeastSquares.

A classical post-processing baseline (paper Table: "MLS"). Poses are left unchanged; the
window's points are accumulated in the world frame with the prior poses and each point is
projected onto a local surface fitted around it:

1. neighbours q_j within ``search_radius`` of point p (at most ``max_neighbors``, nearest first),
   Gaussian weights w_j = exp(-|q_j - p|^2 / h^2) with h = ``gauss_scale * search_radius``;
2. weighted centroid c and covariance; the eigenvector of the smallest eigenvalue is the local
   normal n, the other two span the tangent plane (u, v);
3. weighted least-squares fit of a degree-``polynomial_order`` height field
   z = f(x, y) over the neighbours' tangent-frame coordinates (x, y, z) = ((q - c).u, (q - c).v,
   (q - c).n), order 2: f = a0 + a1 x + a2 y + a3 x^2 + a4 xy + a5 y^2;
4. p is moved to c + x_p u + y_p v + f(x_p, y_p) n (PCL's "simple" projection).

Points with fewer than ``min_neighbors`` neighbours (including themselves) are kept in place;
those with too few neighbours for the polynomial fall back to the plane (order 0 fit, f = a0).
Everything is vectorised over padded kNN neighbourhoods, in chunks of ``chunk_size`` points.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from dsmnet_ros.errors import ConfigError
from dsmnet_ros.geometry.se3 import transform_points
from dsmnet_ros.geometry.voxels import voxel_first
from dsmnet_ros.options import Options, leaf
from dsmnet_ros.pipeline.backend import Backend, Window, WindowResult, register_backend


@dataclass
class MlsOptions(Options):
    """Options of the MLS backend (ROS parameters ``backend.mls.<field>``)."""

    prefix = "backend.mls"

    search_radius: float = leaf(0.06, "neighbourhood radius (m)", gt=0.0, finite=True)
    polynomial_order: int = leaf(2, "0 (plane), 1 or 2 (quadric height field)", lo=0, hi=2)
    gauss_scale: float = leaf(1.0, "Gaussian weight width as a fraction of search_radius", gt=0.0, finite=True)
    min_neighbors: int = leaf(4, "fewer neighbours than this and a point is left where it is", lo=3)
    max_neighbors: int = leaf(40, "neighbourhoods are capped at this many nearest points (>= min_neighbors)")
    voxel_size: float = leaf(0.0, "if > 0, the projected points are thinned to one point per voxel (m)",
                             lo=0.0, finite=True)
    chunk_size: int = leaf(8192, "points per vectorised batch (bounds memory)", lo=1)

    def check(self) -> None:
        if self.max_neighbors < self.min_neighbors:
            raise ConfigError(f"{self.prefix}.max_neighbors ({self.max_neighbors}) must be >= "
                              f"min_neighbors ({self.min_neighbors})")


def _n_coefficients(order: int) -> int:
    return {0: 1, 1: 3, 2: 6}[order]


def _design(x: np.ndarray, y: np.ndarray, order: int) -> np.ndarray:
    """Polynomial basis (..., n_coef) of tangent-frame coordinates x, y (...,)."""
    columns = [np.ones_like(x)]
    if order >= 1:
        columns += [x, y]
    if order >= 2:
        columns += [x * x, x * y, y * y]
    return np.stack(columns, axis=-1)


def mls_project(points: np.ndarray, options: MlsOptions | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Project ``points`` (N, 3) onto their local MLS surfaces.

    Returns:
        projected: (N, 3) float64, in the input frame.
        n_neighbors: (N,) int, the neighbourhood size used for each point (0 = left in place).
    """
    opts = options or MlsOptions()
    opts.validate()
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ConfigError(f"mls_project: points must be (N, 3), got shape {pts.shape}")
    projected = pts.copy()
    n_used = np.zeros(len(pts), dtype=np.int64)
    if len(pts) < opts.min_neighbors:
        return projected, n_used
    tree = cKDTree(pts)
    k = min(opts.max_neighbors, len(pts))
    h2 = (opts.gauss_scale * opts.search_radius) ** 2
    n_poly = _n_coefficients(opts.polynomial_order)
    for start in range(0, len(pts), opts.chunk_size):
        stop = min(start + opts.chunk_size, len(pts))
        query = pts[start:stop]
        dist, idx = tree.query(query, k=k, distance_upper_bound=opts.search_radius)
        dist = dist.reshape(len(query), k)
        idx = idx.reshape(len(query), k)
        valid = np.isfinite(dist)
        count = valid.sum(axis=1)
        neighbours = pts[np.where(valid, idx, 0)]  # (B, k, 3); invalid rows get weight 0 below
        weights = np.where(valid, np.exp(-(dist**2) / h2), 0.0)  # (B, k)
        wsum = weights.sum(axis=1, keepdims=True)
        wsum = np.where(wsum > 0, wsum, 1.0)
        centroid = (weights[..., None] * neighbours).sum(axis=1) / wsum  # (B, 3)
        centred = neighbours - centroid[:, None, :]
        cov = np.einsum("bk,bki,bkj->bij", weights, centred, centred) / wsum[..., None]
        _, eigvec = np.linalg.eigh(cov)  # ascending eigenvalues
        normal = eigvec[:, :, 0]
        tangent_u = eigvec[:, :, 2]
        tangent_v = eigvec[:, :, 1]
        local_x = np.einsum("bki,bi->bk", centred, tangent_u)
        local_y = np.einsum("bki,bi->bk", centred, tangent_v)
        local_z = np.einsum("bki,bi->bk", centred, normal)
        query_rel = query - centroid
        qx = np.einsum("bi,bi->b", query_rel, tangent_u)
        qy = np.einsum("bi,bi->b", query_rel, tangent_v)
        height = np.zeros(len(query))
        poly_ok = count >= max(opts.min_neighbors, n_poly + 1)
        if opts.polynomial_order > 0 and np.any(poly_ok):
            A = _design(local_x[poly_ok], local_y[poly_ok], opts.polynomial_order)  # (b, k, n)
            w = weights[poly_ok]
            AtWA = np.einsum("bk,bki,bkj->bij", w, A, A)
            AtWz = np.einsum("bk,bki,bk->bi", w, A, local_z[poly_ok])
            # tiny ridge keeps degenerate (collinear) neighbourhoods solvable
            ridge = 1e-9 * np.trace(AtWA, axis1=1, axis2=2)[:, None, None] * np.eye(n_poly) + 1e-15 * np.eye(n_poly)
            coef = np.linalg.solve(AtWA + ridge, AtWz[..., None])[..., 0]
            height[poly_ok] = np.einsum("bi,bi->b", _design(qx[poly_ok], qy[poly_ok], opts.polynomial_order), coef)
        # plane fallback (order 0): the weighted mean height is 0 by construction of the centroid
        moved = centroid + qx[:, None] * tangent_u + qy[:, None] * tangent_v + height[:, None] * normal
        enough = count >= opts.min_neighbors
        projected[start:stop][enough] = moved[enough]
        n_used[start:stop] = np.where(enough, count, 0)
    return projected, n_used


def voxel_thin(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Indices (M,) of one point per occupied voxel of edge ``voxel_size`` (the first seen):
    :func:`~dsmnet_ros.geometry.voxels.voxel_first`."""
    return voxel_first(points, voxel_size)


@register_backend
class MlsBackend(Backend):
    """Moving-least-squares projection of the accumulated window (poses unchanged)."""

    name = "mls"
    options_cls = MlsOptions
    refines_poses = False

    def __init__(self, options: MlsOptions | None = None) -> None:
        super().__init__(options)
        self.options.validate()

    def refine(self, window: Window) -> WindowResult:
        t0 = time.perf_counter()
        clouds = [transform_points(T, np.asarray(p, dtype=np.float64))
                  for T, p in zip(window.T_world_sensor, window.points_sensor)]
        points_world = np.concatenate(clouds, axis=0) if clouds else np.zeros((0, 3))
        t1 = time.perf_counter()
        projected, n_used = mls_project(points_world, self.options)
        if self.options.voxel_size > 0 and len(projected):
            keep = voxel_thin(projected, self.options.voxel_size)
            projected, n_used = projected[keep], n_used[keep]
        t2 = time.perf_counter()
        # confidence: how well supported the local fit was (1 at max_neighbors, 0 if not moved)
        confidence = np.clip(n_used / float(self.options.max_neighbors), 0.0, 1.0).astype(np.float32)
        return WindowResult(
            T_world_sensor=np.array(window.T_world_sensor, dtype=np.float64, copy=True),
            points_world=projected.astype(np.float32),
            confidence=confidence,
            timings_s={"accumulate": t1 - t0, "mls": t2 - t1, "total": t2 - t0},
            info={"n_points_in": int(len(points_world)), "n_projected": int(np.count_nonzero(n_used))},
        )
