"""Density-aware point cloud registration (PCR), paper Sec. 3.1.

Pipeline for a source/target pair, both (B, N, 3) in normalised units:

1. Point-wise neighbourhood encoder (VAE): for each horizon k in ``horizons`` a PointNet++ cell
   over the k nearest neighbours gives a Gaussian (mu_k, logvar_k) per point.
2. Global encoder (VAE): set abstraction over ``n_centres`` FPS centres -> a Gaussian per centre
   and one global Gaussian (mu_G, logvar_G) per cloud (used by the distribution map D).
3. Local-density-consistent cross-attention, one per horizon: local features query the centre
   features; the proportion of the difference |z - a| / (|z| + |a|) masks the local feature
   (channels whose neighbourhood disagrees with the global context are damped).
4. Fused, L2-normalised point features F; similarity matrix M = softmax_j(F_s F_t^T / tau).
5. Significance map R(p_i) = sum of the top-5 entries of row i of M.
6. Rigid estimate: differentiable weighted SVD on soft correspondences (training), RANSAC on
   hard correspondences + weighted-SVD refinement on nearest neighbours (inference). When a
   correction of any size is allowed (``max_correction_deg >= global_min_correction_deg``) a
   classical coarse stage (:mod:`dsmnet_ros.geometry.features`: FPFH matches + RANSAC) adds
   its best distinct models to the refinement candidates: the learned features are not
   rotation invariant, so far-off priors need it.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import nn

from dsmnet_ros.geometry.features import GlobalRegistrationParams, global_registration
from dsmnet_ros.geometry.fps import farthest_point_sample
from dsmnet_ros.geometry.knn import NeighbourIndex, gather_points, knn_points
from dsmnet_ros.geometry.ransac import ransac_rigid, weighted_svd
from dsmnet_ros.model.config import PCRConfig
from dsmnet_ros.model.layers import GaussianHead, NeighbourhoodEncoder, mlp


class Encoding(NamedTuple):
    """features: (B, N, D) unit-norm point features. local_mu/local_logvar: per-horizon lists of
    (B, N, D). centre_mu/centre_logvar: (B, C, D). global_mu/global_logvar: (B, D)."""

    features: torch.Tensor
    local_mu: list[torch.Tensor]
    local_logvar: list[torch.Tensor]
    centre_mu: torch.Tensor
    centre_logvar: torch.Tensor
    global_mu: torch.Tensor
    global_logvar: torch.Tensor


class Registration(NamedTuple):
    """T_target_source: (B, 4, 4) in normalised units (the better-scoring of identity and the
    RANSAC estimate; refined when ``register(refine=True)``). T_ransac: (B, 4, 4) the RANSAC
    estimate itself. similarity: (B, N, M) row-softmax M.
    significance: (B, N) R map of the source, significance_target: (B, M) R map of the target
    (top-k of the columns). inlier_fraction: (B,) share of weighted source points within the
    final refinement distance."""

    T_target_source: torch.Tensor
    T_ransac: torch.Tensor
    similarity: torch.Tensor
    significance: torch.Tensor
    significance_target: torch.Tensor
    inlier_fraction: torch.Tensor


def kl_divergence(mu: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
    """Mean KL(N(mu, exp(logvar)) || N(0, I)) over all elements (scalar)."""
    return 0.5 * (mu.pow(2) + logvar.exp() - 1.0 - logvar).mean()


class PCRNet(nn.Module):
    def __init__(self, config: PCRConfig) -> None:
        super().__init__()
        self.config = config
        D = config.feat_dim
        self.local_encoders = nn.ModuleList(NeighbourhoodEncoder(D) for _ in config.horizons)
        self.local_heads = nn.ModuleList(GaussianHead(D, D) for _ in config.horizons)
        self.centre_encoder = NeighbourhoodEncoder(D)
        self.centre_position = mlp([3, D, D], last_activation=False)
        self.centre_head = GaussianHead(D, D)
        self.global_head = GaussianHead(D, D)
        self.query = nn.ModuleList(nn.Linear(D, D) for _ in config.horizons)
        self.key = nn.ModuleList(nn.Linear(D, D) for _ in config.horizons)
        self.value = nn.ModuleList(nn.Linear(D, D) for _ in config.horizons)
        self.fuse = mlp([D * (len(config.horizons) + 1), 2 * D, D], last_activation=False)
        self.log_temperature = nn.Parameter(torch.tensor(math.log(config.temperature_init)))

    # -- features ------------------------------------------------------------------------------
    def encode(self, points: torch.Tensor) -> Encoding:
        """points: (B, N, 3) normalised cloud (centred on its own centroid inside)."""
        cfg = self.config
        xyz = points - points.mean(1, keepdim=True)
        k_max = min(max(cfg.horizons), xyz.shape[1])
        nbr_idx = knn_points(xyz, xyz, k_max).idx
        local_z, local_mu, local_logvar = [], [], []
        for h, enc, head in zip(cfg.horizons, self.local_encoders, self.local_heads):
            z, mu, logvar = head(enc(xyz, xyz, nbr_idx[..., :min(h, k_max)]))
            local_z.append(z)
            local_mu.append(mu)
            local_logvar.append(logvar)
        n_centres = min(cfg.n_centres, xyz.shape[1])
        centre_idx = farthest_point_sample(xyz, n_centres)
        centres = gather_points(xyz, centre_idx)
        centre_nbrs = knn_points(centres, xyz, min(cfg.centre_k, xyz.shape[1])).idx
        centre_feats = self.centre_encoder(centres, xyz, centre_nbrs) + self.centre_position(centres)
        zc, mu_c, logvar_c = self.centre_head(centre_feats)
        _, mu_g, logvar_g = self.global_head(zc.max(dim=1).values)
        scale = cfg.feat_dim ** -0.5
        masked = []
        attended_sum = 0.0
        for i, z in enumerate(local_z):
            q = self.query[i](z)
            k = self.key[i](zc)
            v = self.value[i](zc)
            attended = torch.softmax(q @ k.transpose(1, 2) * scale, dim=-1) @ v  # (B, N, D)
            proportion = (z - attended).abs() / (z.abs() + attended.abs() + 1e-6)
            masked.append(z * (1.0 - proportion))
            attended_sum = attended_sum + attended
        fused = self.fuse(torch.cat(masked + [attended_sum / len(local_z)], -1))
        features = nn.functional.normalize(fused, dim=-1)
        return Encoding(features, local_mu, local_logvar, mu_c, logvar_c, mu_g, logvar_g)

    def kl(self, enc: Encoding) -> torch.Tensor:
        terms = [kl_divergence(m, lv) for m, lv in zip(enc.local_mu, enc.local_logvar)]
        terms.append(kl_divergence(enc.centre_mu, enc.centre_logvar))
        terms.append(kl_divergence(enc.global_mu, enc.global_logvar))
        return sum(terms) / len(terms)

    def similarity(self, source: Encoding, target: Encoding) -> torch.Tensor:
        """(B, N, M) row-softmax similarity matrix M."""
        logits = source.features @ target.features.transpose(1, 2)
        return torch.softmax(logits / self.log_temperature.exp(), dim=-1)

    def significance(self, similarity: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """R maps: (B, N) top-k row sums (source) and (B, M) top-k column sums of the column-
        normalised matrix (target), each in [0, 1]."""
        k = min(self.config.top_k_significance, similarity.shape[-1])
        r_source = similarity.topk(k, dim=-1).values.sum(-1)
        cols = similarity / similarity.sum(1, keepdim=True).clamp_min(1e-12)
        k_t = min(self.config.top_k_significance, similarity.shape[1])
        r_target = cols.topk(k_t, dim=1).values.sum(1)
        return r_source, r_target

    # -- training path -------------------------------------------------------------------------
    def soft_registration(self, source: torch.Tensor, target: torch.Tensor,
                          source_weights: torch.Tensor | None = None
                          ) -> tuple[torch.Tensor, torch.Tensor, Encoding, Encoding]:
        """Differentiable estimate: soft correspondences M @ target, weighted by R (and S).

        Returns (T_target_source (B, 4, 4), similarity (B, N, M), source/target encodings).
        """
        enc_s, enc_t = self.encode(source), self.encode(target)
        sim = self.similarity(enc_s, enc_t)
        r_source, _ = self.significance(sim)
        matched = sim @ target
        weights = r_source if source_weights is None else r_source * source_weights
        T = weighted_svd(source.double(), matched.double(), weights.double()).to(source.dtype)
        return T, sim, enc_s, enc_t

    # -- inference path ------------------------------------------------------------------------
    @torch.no_grad()
    def register(self, source: torch.Tensor, target: torch.Tensor, *,
                 source_weights: torch.Tensor | None = None,
                 target_encoding: Encoding | None = None, refine: bool = True,
                 generator: torch.Generator | None = None) -> tuple[Registration, Encoding]:
        """RANSAC on feature matches, identity kept as a competing hypothesis, then (optionally)
        weighted-SVD refinement on nearest neighbours weighted by R (and S via ``source_weights``).

        Args:
            source: (B, N, 3) normalised source clouds (already placed by their prior poses).
            target: (B or 1, M, 3) normalised target.
            source_weights: (B, N) in [0, 1] (the S-derived map), None = ones.
            target_encoding: reuse a cached target encoding (batch 1 or B).
            refine: run :meth:`refine_pose` on these same clouds (the cycle refines on the full
                frames instead and passes False).
        Returns:
            (Registration, source Encoding). ``Registration.confidence``-style weights for a
            later refinement are ``source_weights * R / max R`` (see :meth:`match_confidence`).
        """
        cfg = self.config
        B = source.shape[0]
        enc_s = self.encode(source)
        enc_t = target_encoding if target_encoding is not None else self.encode(target)
        if enc_t.features.shape[0] != B:
            enc_t = Encoding(*(x.expand(B, *x.shape[1:]) if torch.is_tensor(x)
                               else [y.expand(B, *y.shape[1:]) for y in x] for x in enc_t))
        if target.shape[0] != B:
            target = target.expand(B, -1, -1)
        sim = self.similarity(enc_s, enc_t)
        r_source, r_target = self.significance(sim)
        confidence = self.match_confidence(r_source, source_weights)
        best = sim.argmax(-1)
        matched = gather_points(target, best)
        src64, tgt64 = source.double(), target.double()
        Ts, T_ransac, fractions = [], [], []
        eye = torch.eye(4, dtype=torch.float64, device=source.device)
        for b in range(B):
            ransac = ransac_rigid(src64[b], matched[b].double(), weights=confidence[b].double(),
                                  n_hypotheses=cfg.ransac_hypotheses, inlier_threshold=cfg.ransac_threshold,
                                  generator=generator)
            T_ransac.append(ransac.T_target_source)
            if refine:
                T, fraction = self.refine_best([eye, ransac.T_target_source], src64[b], tgt64[b],
                                               confidence[b].double())
            else:
                candidates = [eye, ransac.T_target_source]
                scores = [self.alignment_score(src64[b], tgt64[b], T, confidence[b].double()) for T in candidates]
                T, fraction = candidates[int(torch.tensor(scores).argmax())], 0.0
            Ts.append(T)
            fractions.append(fraction)
        reg = Registration(torch.stack(Ts), torch.stack(T_ransac), sim, r_source, r_target,
                           torch.tensor(fractions, dtype=source.dtype, device=source.device))
        return reg, enc_s

    @staticmethod
    def match_confidence(r_source: torch.Tensor, source_weights: torch.Tensor | None) -> torch.Tensor:
        """(B, N) correspondence weights: R / max R, times the S-derived weights when given."""
        r = r_source / r_source.amax(1, keepdim=True).clamp_min(1e-12)
        return r if source_weights is None else r * source_weights

    def alignment_score(self, source: torch.Tensor, target: torch.Tensor, T: torch.Tensor,
                        weights: torch.Tensor, target_index: NeighbourIndex | None = None) -> float:
        """Weighted mean Gaussian kernel (sigma = ransac_threshold) of the NN residuals, in [0, 1]."""
        moved = source @ T[:3, :3].T + T[:3, 3]
        index = target_index if target_index is not None else NeighbourIndex(target)
        d2 = index.query(moved, 1).dists_sq[:, 0]
        sigma2 = self.config.ransac_threshold ** 2
        return float((weights * torch.exp(-d2 / (2 * sigma2))).sum() / weights.sum().clamp_min(1e-12))

    @property
    def global_stage(self) -> bool:
        """Whether the classical coarse stage proposes candidates (max_correction_deg at least
        global_min_correction_deg)."""
        return self.config.max_correction_deg >= self.config.global_min_correction_deg

    def global_params(self) -> GlobalRegistrationParams:
        cfg = self.config
        return GlobalRegistrationParams(
            normal_radius=cfg.global_normal_radius, feature_radius=cfg.global_feature_radius,
            n_points=cfg.global_points, hypotheses=cfg.global_hypotheses, edge_ratio=cfg.global_edge_ratio,
            inlier_distance=cfg.global_inlier_distance, n_models=cfg.global_models)

    def global_candidates(self, source: torch.Tensor, target: torch.Tensor) -> list[torch.Tensor]:
        """The coarse stage's models T_target_source (4, 4) for source (N, 3) / target (M, 3)
        normalised clouds (the source already placed by its prior), in their dtype and device."""
        results = global_registration(source.detach().double().cpu().numpy(),
                                      target.detach().double().cpu().numpy(), self.global_params(),
                                      seed=self.config.global_seed)
        return [torch.from_numpy(r.T_target_source).to(source.dtype).to(source.device)
                for r in results if r.n_valid > 0]

    def refine_best(self, candidates: list[torch.Tensor], source: torch.Tensor, target: torch.Tensor,
                    weights: torch.Tensor, target_index: NeighbourIndex | None = None,
                    max_distance: float | None = None) -> tuple[torch.Tensor, float]:
        """Refine the candidates T (the prior first, then RANSAC, ...) and keep the one whose refined pose
        aligns best (:meth:`alignment_score`): a wrong RANSAC model can score well before
        refinement and still end far from the surface. With :attr:`global_stage` the coarse
        stage's models (:meth:`global_candidates`) are candidates too. Returns (T, inlier fraction)."""
        index = target_index if target_index is not None else NeighbourIndex(target)
        if len(candidates) > 1:  # skip refining alternatives that start far behind; the first (the prior) always runs
            pre = [self.alignment_score(source, target, T0, weights, target_index=index) for T0 in candidates]
            candidates = [candidates[0]] + [T0 for T0, score in zip(candidates[1:], pre[1:]) if score >= 0.5 * max(pre)]
        if self.global_stage:  # always refined: a coarse model some degrees off scores low before refinement
            candidates = list(candidates) + self.global_candidates(source, target)
        best, best_score = None, -1.0
        max_cos = math.cos(math.radians(self.config.max_correction_deg))
        for i, T0 in enumerate(candidates):
            T, fraction = self.refine_pose(source, target, T0, weights, target_index=index,
                                           max_distance=max_distance)
            if float((torch.trace(T[:3, :3]) - 1.0) / 2.0) < max_cos:
                continue  # a correction beyond max_correction_deg is not a refinement of the prior
            # an alternative must beat the refined prior by a margin: on partial views a wrong
            # model can slide onto another part of the surface and score about as well
            score = self.alignment_score(source, target, T, weights, target_index=index) - \
                (self.config.hypothesis_margin if i > 0 else 0.0)
            if score > best_score:
                best, best_score = (T, fraction), score
        if best is None:  # every candidate rotated too far: keep the prior
            return candidates[0], 0.0
        return best

    def refine_pose(self, source: torch.Tensor, target: torch.Tensor, T: torch.Tensor,
                    weights: torch.Tensor, target_index: NeighbourIndex | None = None,
                    max_distance: float | None = None) -> tuple[torch.Tensor, float]:
        """Weighted SVD on nearest neighbours, Tukey-weighted, with a shrinking distance gate.

        source (N, 3), target (M, 3) normalised float64; T (4, 4) initial T_target_source;
        weights (N,) learned per-point weights; target_index: a prebuilt index of ``target``;
        max_distance: the initial gate (default ``refine_max_distance``).
        Stops early (past half the iterations) once an update moves by less than 1e-4 (normalised units / radians).
        Returns (T, weighted inlier fraction at the final gate)."""
        cfg = self.config
        index = target_index if target_index is not None else NeighbourIndex(target)
        n = max(cfg.refine_iterations, 1)
        fraction = 0.0
        for it in range(cfg.refine_iterations):
            gate_max = cfg.refine_max_distance if max_distance is None else max_distance
            gate = gate_max + (cfg.refine_min_distance - gate_max) * it / max(n - 1, 1)
            moved = source @ T[:3, :3].T + T[:3, 3]
            nn_res = index.query(moved, 1)
            dist = nn_res.dists_sq[:, 0].sqrt()
            tukey = (1.0 - (dist / gate).clamp(max=1.0) ** 2) ** 2
            w = weights * tukey
            if float(w.sum()) <= 1e-9 or int((w > 0).sum()) < 3:
                break
            delta = weighted_svd(moved[None], target[nn_res.idx[:, 0]][None], w[None])[0]
            T = delta @ T
            fraction = float((weights * (dist < gate)).sum() / weights.sum().clamp_min(1e-12))
            step = float((delta[:3, :3] - torch.eye(3, dtype=delta.dtype,
                                                    device=delta.device)).abs().max()) + float(delta[:3, 3].abs().max())
            if step < 1e-4 and it >= n // 2:
                break
        return T, fraction
