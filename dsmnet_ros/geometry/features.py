"""Classical global registration: FPFH-style descriptors, descriptor matching and RANSAC.

The coarse stage of PCR for priors that may be far off (issue 17, "large misalignment"): the
learned features are not rotation invariant, so when a correction of any size is allowed
(``pcr.max_correction_deg`` at least ``pcr.global_min_correction_deg``) this module proposes
one more hypothesis, found without the prior.

* :func:`estimate_normals` - per point, the smallest principal axis of its neighbours within a
  radius (PCA), oriented away from the cloud's centroid (a partial view faces its sensor, whose
  direction the centroid roughly gives; the sign is all this orientation decides).
* :func:`fpfh` - a fast point feature histogram in the manner of Rusu et al. (ICRA 2009):
  for each point p and each neighbour q within ``radius`` the Darboux frame (u = n_p,
  v = u x d, w = u x v, d the unit offset) gives three angles, alpha = v . n_q,
  phi = u . d and theta = atan2(w . n_q, u . n_q); their histograms (``bins`` each) are the
  simple histogram SPFH(p), and FPFH(p) = SPFH(p) + the mean of the neighbours' SPFH weighted by
  1 / distance, each third renormalised to sum 1.
* :func:`match_descriptors` - mutual nearest neighbours in descriptor space (L2).
* :func:`ransac_global` - minimal sets of 3 matches that pass an edge-length test, rigid
  models by Kabsch, scored by the share of source points that land within a distance of the
  target (a k-d tree); the best distinct models refitted on the matches they explain.
* :func:`global_registration` - all of the above on two clouds; deterministic for a seed.

Everything is numpy (float64) and scipy's k-d tree; lengths are in the clouds' units (PCR calls
it on normalised clouds, RMS radius of the target = 1).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from dsmnet_ros.errors import DsmnetError


class FeatureError(DsmnetError):
    """Bad input to the descriptors or the global registration."""


@dataclass(frozen=True)
class GlobalRegistrationParams:
    """normal_radius / feature_radius: neighbourhoods of the normals and of the histograms;
    max_neighbours: nearest neighbours searched within those radii; bins: per angle;
    n_points: at most this many points of each cloud are used (a seeded random subset);
    hypotheses: minimal sets drawn; edge_ratio: the edge-length test (shorter / longer edge of
    each of the three pairs must reach it); inlier_distance: the score's and the refit's
    distance; score_points: source points scored per hypothesis; n_models: how many distinct
    models (rotations apart by more than distinct_deg) to return, best first."""

    normal_radius: float = 0.3
    feature_radius: float = 0.75
    max_neighbours: int = 48
    bins: int = 11
    n_points: int = 1024
    hypotheses: int = 4000
    edge_ratio: float = 0.9
    inlier_distance: float = 0.1
    score_points: int = 256
    n_models: int = 1
    distinct_deg: float = 20.0

    def check(self) -> None:
        if not (self.normal_radius > 0 and self.feature_radius > 0 and self.inlier_distance > 0):
            raise FeatureError("global registration: radii and inlier_distance must be > 0")
        if self.bins < 2 or self.max_neighbours < 3 or self.n_points < 16 or self.hypotheses < 1:
            raise FeatureError("global registration: bins >= 2, max_neighbours >= 3, n_points >= 16, "
                               "hypotheses >= 1")
        if self.n_models < 1:
            raise FeatureError(f"global registration: n_models={self.n_models} must be >= 1")
        if not 0.0 < self.edge_ratio <= 1.0:
            raise FeatureError(f"global registration: edge_ratio={self.edge_ratio} must be in (0, 1]")


class GlobalResult(NamedTuple):
    """T_target_source: (4, 4) float64; score: share of scored source points within
    inlier_distance of the target; n_matches: descriptor matches used; n_valid: minimal sets
    that passed the edge test."""

    T_target_source: np.ndarray
    score: float
    n_matches: int
    n_valid: int


def _neighbours(tree: cKDTree, query: np.ndarray, radius: float, k: int) -> tuple[np.ndarray, np.ndarray]:
    """(M, k) indices and (M, k) bool mask of up to k nearest points within radius."""
    k = min(k, tree.n)
    dist, idx = tree.query(query, k=k, distance_upper_bound=radius)
    dist = np.asarray(dist).reshape(len(query), k)
    idx = np.asarray(idx).reshape(len(query), k)
    mask = np.isfinite(dist)
    return np.where(mask, idx, 0), mask


def estimate_normals(points: np.ndarray, radius: float, max_neighbours: int = 48,
                     tree: cKDTree | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals of ``points`` (N, 3) by PCA of the neighbours within ``radius``.

    Returns (normals (N, 3), valid (N,) bool: at least 3 neighbours, not collinear). Invalid
    points get the normal of the whole cloud's smallest axis. Normals point away from the centroid.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 3:
        raise FeatureError(f"estimate_normals: points must be (N>=3, 3), got {pts.shape}")
    tree = tree if tree is not None else cKDTree(pts)
    idx, mask = _neighbours(tree, pts, radius, max_neighbours)
    w = mask.astype(np.float64)
    count = w.sum(1)
    nb = pts[idx]  # (N, k, 3)
    mean = (nb * w[..., None]).sum(1) / np.maximum(count, 1.0)[:, None]
    off = (nb - mean[:, None]) * w[..., None]
    cov = np.einsum("nki,nkj->nij", off, off) / np.maximum(count, 1.0)[:, None, None]
    evals, evecs = np.linalg.eigh(cov)  # ascending
    normals = evecs[:, :, 0]
    valid = (count >= 3) & (evals[:, 1] > 1e-12)
    if not np.all(valid):
        c = pts - pts.mean(0)
        normals[~valid] = np.linalg.eigh(c.T @ c)[1][:, 0]
    outward = np.einsum("ni,ni->n", normals, pts - pts.mean(0))
    normals = np.where((outward < 0)[:, None], -normals, normals)
    return normals, valid


def _spfh(points: np.ndarray, normals: np.ndarray, idx: np.ndarray, mask: np.ndarray, bins: int) -> np.ndarray:
    """(N, 3 * bins) simple point feature histograms over the masked neighbours (self excluded)."""
    n = len(points)
    d = points[idx] - points[:, None]  # (N, k, 3)
    dist = np.linalg.norm(d, axis=-1)
    use = mask & (dist > 1e-9)
    d_hat = d / np.maximum(dist, 1e-12)[..., None]
    u = np.broadcast_to(normals[:, None], d.shape)
    v = np.cross(u, d_hat)
    v_norm = np.linalg.norm(v, axis=-1)
    use &= v_norm > 1e-6  # the offset along the normal: no frame
    v = v / np.maximum(v_norm, 1e-12)[..., None]
    w = np.cross(u, v)
    n_q = normals[idx]
    alpha = np.einsum("nki,nki->nk", v, n_q)
    phi = np.einsum("nki,nki->nk", u, d_hat)
    theta = np.arctan2(np.einsum("nki,nki->nk", w, n_q), np.einsum("nki,nki->nk", u, n_q))
    values = (np.clip((alpha + 1.0) / 2.0, 0.0, 1.0), np.clip((phi + 1.0) / 2.0, 0.0, 1.0),
              np.clip((theta + np.pi) / (2.0 * np.pi), 0.0, 1.0))
    hist = np.zeros((n, 3 * bins))
    rows = np.broadcast_to(np.arange(n)[:, None], use.shape)[use]
    for j, value in enumerate(values):
        b = np.minimum((value[use] * bins).astype(np.int64), bins - 1)
        np.add.at(hist, (rows, j * bins + b), 1.0)
    count = use.sum(1).astype(np.float64)
    return hist / np.maximum(count, 1.0)[:, None]


def fpfh(points: np.ndarray, normals: np.ndarray, radius: float, *, bins: int = 11, max_neighbours: int = 48,
         tree: cKDTree | None = None) -> np.ndarray:
    """(N, 3 * bins) FPFH descriptors of ``points`` (N, 3) with unit ``normals`` (N, 3)."""
    pts = np.asarray(points, dtype=np.float64)
    nrm = np.asarray(normals, dtype=np.float64)
    if pts.shape != nrm.shape or pts.ndim != 2 or pts.shape[1] != 3:
        raise FeatureError(f"fpfh: points {pts.shape} and normals {nrm.shape} must be equal (N, 3)")
    tree = tree if tree is not None else cKDTree(pts)
    idx, mask = _neighbours(tree, pts, radius, max_neighbours)
    spfh = _spfh(pts, nrm, idx, mask, bins)
    dist = np.linalg.norm(pts[idx] - pts[:, None], axis=-1)
    weight = np.where(mask & (dist > 1e-9), 1.0 / np.maximum(dist, 1e-9), 0.0)
    count = (weight > 0).sum(1).astype(np.float64)
    neighbour_part = np.einsum("nk,nkb->nb", weight, spfh[idx]) / np.maximum(count, 1.0)[:, None]
    out = (spfh + neighbour_part).reshape(len(pts), 3, bins)
    out = out / np.maximum(out.sum(-1, keepdims=True), 1e-12)
    return out.reshape(len(pts), 3 * bins)


def match_descriptors(desc_source: np.ndarray, desc_target: np.ndarray, *, mutual: bool = True,
                      min_matches: int = 16) -> np.ndarray:
    """(C, 2) int64 (source index, target index) nearest neighbours in descriptor space (L2).

    ``mutual``: keep only pairs that are each other's nearest; when fewer than ``min_matches``
    are mutual, every source point's nearest target is used instead."""
    ds = np.asarray(desc_source, dtype=np.float64)
    dt = np.asarray(desc_target, dtype=np.float64)
    if ds.ndim != 2 or dt.ndim != 2 or ds.shape[1] != dt.shape[1] or len(ds) < 1 or len(dt) < 1:
        raise FeatureError(f"match_descriptors: descriptors {ds.shape} / {dt.shape} must be (N, D), (M, D)")
    fwd = cKDTree(dt).query(ds, k=1)[1]
    pairs = np.stack([np.arange(len(ds)), fwd], 1).astype(np.int64)
    if not mutual:
        return pairs
    back = cKDTree(ds).query(dt, k=1)[1]
    keep = back[fwd] == np.arange(len(ds))
    if int(keep.sum()) >= min_matches:
        return pairs[keep]
    return pairs


def _kabsch_batch(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(H, n, 3), (H, n, 3) -> (H, 4, 4) least-squares rigid transforms mapping p onto q."""
    mp, mq = p.mean(1), q.mean(1)
    cov = np.einsum("hni,hnj->hij", p - mp[:, None], q - mq[:, None])
    U, _, Vt = np.linalg.svd(cov)
    d = np.sign(np.linalg.det(np.einsum("hji,hkj->hik", Vt, U)))  # det(V U^T)
    D = np.zeros_like(cov)
    D[:, 0, 0] = 1.0
    D[:, 1, 1] = 1.0
    D[:, 2, 2] = np.where(d == 0, 1.0, d)
    R = np.einsum("hji,hjk,hlk->hil", Vt, D, U)  # V D U^T
    T = np.zeros((len(p), 4, 4))
    T[:, :3, :3] = R
    T[:, :3, 3] = mq - np.einsum("hij,hj->hi", R, mp)
    T[:, 3, 3] = 1.0
    return T


def ransac_global(source: np.ndarray, target: np.ndarray, matches: np.ndarray, params: GlobalRegistrationParams,
                  rng: np.random.Generator, target_tree: cKDTree | None = None) -> list[GlobalResult]:
    """RANSAC over descriptor ``matches`` (C, 2) between ``source`` (N, 3) and ``target`` (M, 3).

    Minimal sets of 3 distinct matches are drawn uniformly; a set passes when each of its three
    source edges and the matching target edge agree to ``edge_ratio`` (a rigid motion keeps
    lengths) and its triangle is not degenerate. Each passing model is scored by the share of
    ``score_points`` source points (a fixed random subset) within ``inlier_distance`` of the target;
    the best-scoring models are refitted by Kabsch on the matches they explain (twice, while the
    score does not drop). Returns up to ``n_models`` models, best first, each rotating away from
    the ones before it by more than ``distinct_deg``."""
    src = np.asarray(source, dtype=np.float64)
    tgt = np.asarray(target, dtype=np.float64)
    C = len(matches)
    eye = np.eye(4)
    if C < 3:
        return [GlobalResult(eye, 0.0, C, 0)]
    tree = target_tree if target_tree is not None else cKDTree(tgt)
    H = params.hypotheses
    sets = np.stack([rng.choice(C, 3, replace=False) for _ in range(H)]) if C < 8 else \
        rng.integers(0, C, size=(H, 3))
    three = (sets[:, 0] != sets[:, 1]) & (sets[:, 1] != sets[:, 2]) & (sets[:, 0] != sets[:, 2])
    sets = sets[three]
    ps = src[matches[sets, 0]]  # (H, 3, 3)
    qs = tgt[matches[sets, 1]]
    ok = np.ones(len(sets), dtype=bool)
    for a, b in ((0, 1), (1, 2), (0, 2)):
        ls = np.linalg.norm(ps[:, a] - ps[:, b], axis=-1)
        lt = np.linalg.norm(qs[:, a] - qs[:, b], axis=-1)
        ok &= (np.minimum(ls, lt) >= params.edge_ratio * np.maximum(ls, lt)) & (ls > 2 * params.inlier_distance)
    area = np.linalg.norm(np.cross(ps[:, 1] - ps[:, 0], ps[:, 2] - ps[:, 0]), axis=-1)
    ok &= area > (2 * params.inlier_distance) ** 2
    ps, qs = ps[ok], qs[ok]
    n_valid = int(len(ps))
    if n_valid == 0:
        return [GlobalResult(eye, 0.0, C, 0)]
    Ts = _kabsch_batch(ps, qs)
    m = min(params.score_points, len(src))
    probe = src[rng.choice(len(src), m, replace=False)]

    def score_of(T: np.ndarray) -> np.ndarray:
        T = T.reshape(-1, 4, 4)
        moved = np.einsum("hij,nj->hni", T[:, :3, :3], probe) + T[:, None, :3, 3]
        dist = tree.query(moved.reshape(-1, 3), k=1, distance_upper_bound=params.inlier_distance)[0]
        return np.isfinite(dist).reshape(len(T), m).mean(1)

    scores = score_of(Ts)
    ms, mt = src[matches[:, 0]], tgt[matches[:, 1]]
    results: list[GlobalResult] = []
    min_cos = np.cos(np.radians(params.distinct_deg))

    def distinct(T: np.ndarray) -> bool:
        return all((np.trace(T[:3, :3].T @ r.T_target_source[:3, :3]) - 1.0) / 2.0 < min_cos for r in results)

    for h in np.argsort(-scores, kind="stable")[:50 * params.n_models]:
        if len(results) >= params.n_models:
            break
        T, score = Ts[h], float(scores[h])
        if not distinct(T):
            continue
        for _ in range(2):  # refit on the matches it explains while the score does not drop
            resid = np.linalg.norm(ms @ T[:3, :3].T + T[:3, 3] - mt, axis=1)
            inl = resid < params.inlier_distance
            if int(inl.sum()) < 3:
                break
            T_new = _kabsch_batch(ms[inl][None], mt[inl][None])[0]
            score_new = float(score_of(T_new)[0])
            if score_new < score:
                break
            T, score = T_new, score_new
        # another model only when it rotates away from every kept one by more than distinct_deg
        if distinct(T):
            results.append(GlobalResult(T, score, C, n_valid))
    return results


def describe(points: np.ndarray, params: GlobalRegistrationParams,
             rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A cloud (N, 3) -> (its subset of at most ``n_points`` points (P, 3), FPFH (P, 3 * bins))."""
    pts = np.unique(np.asarray(points, dtype=np.float64), axis=0)
    if len(pts) < 3:
        raise FeatureError(f"global registration: needs >= 3 distinct points, got {len(pts)}")
    if len(pts) > params.n_points:
        pts = pts[np.sort(rng.choice(len(pts), params.n_points, replace=False))]
    tree = cKDTree(pts)
    normals, _ = estimate_normals(pts, params.normal_radius, params.max_neighbours, tree=tree)
    desc = fpfh(pts, normals, params.feature_radius, bins=params.bins, max_neighbours=params.max_neighbours,
                tree=tree)
    return pts, desc


def global_registration(source: np.ndarray, target: np.ndarray, params: GlobalRegistrationParams | None = None,
                        *, seed: int = 0) -> list[GlobalResult]:
    """T_target_source of two clouds (N, 3), (M, 3) from FPFH matches and RANSAC, no initial guess:
    up to ``params.n_models`` distinct models, best first (at least one; the identity with score 0
    when no minimal set passed).

    Deterministic for one input and ``seed``."""
    params = params or GlobalRegistrationParams()
    params.check()
    rng = np.random.default_rng(seed)
    src, desc_s = describe(source, params, rng)
    tgt, desc_t = describe(target, params, rng)
    matches = match_descriptors(desc_s, desc_t)
    return ransac_global(src, tgt, matches, params, rng, target_tree=cKDTree(tgt))
