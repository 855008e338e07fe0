"""The DSMNet cycle over one window (paper Sec. 3.3), on torch tensors in the world frame.

Iteration t = 1..T:
1. PCR registers every non-anchor frame to the current target: the anchor frames in t = 1, the
   previous PCS output O afterwards. Source correspondences are weighted by the S map of the
   previous PCS output (all ones in t = 1).
2. PCS samples the union of the registered frames into O. Its input is weighted by R * D from
   this iteration's PCR (all ones in t = 1): a density pre-selection by weighted FPS, and an input
   channel of the network.
3. S(p) = min_o |p - o|^2 is computed for every frame point; O becomes the next PCR target.

Corrections are world-frame left multiplications: T_world_sensor_new = C_k @ T_world_sensor.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import NamedTuple

import torch

from dsmnet_ros.geometry.fps import farthest_point_sample
from dsmnet_ros.geometry.knn import NeighbourIndex, knn_points
from dsmnet_ros.model.maps import d_weights, distribution_d, r_weights, s_weights, significance_s
from dsmnet_ros.model.network import DSMNet


@dataclass
class CycleSettings:
    """iterations: T. n_output: size of O (None: the config's pcs.n_output; patch mode: total).
    patch_extent: a union whose bounding-box diagonal exceeds this (metres) is sampled in spatial
    patches of ``patch_points`` points (None: pcs.n_input; capped at it). patch_batch: patches
    per PCS forward."""

    iterations: int = 2
    n_output: int | None = None
    patch_extent: float = 8.0
    patch_batch: int = 8
    patch_points: int | None = None


class Normaliser(NamedTuple):
    centre: torch.Tensor  # (3,)
    scale: float

    @staticmethod
    def of(points: torch.Tensor) -> Normaliser:
        centre = points.mean(0)
        scale = float((points - centre).pow(2).sum(-1).mean().sqrt().clamp_min(1e-6))
        return Normaliser(centre, scale)

    def apply(self, points: torch.Tensor) -> torch.Tensor:
        return (points - self.centre) / self.scale

    def undo(self, points: torch.Tensor) -> torch.Tensor:
        return points * self.scale + self.centre

    def transform_to_world(self, T_norm: torch.Tensor) -> torch.Tensor:
        """(4, 4) transform between normalised clouds -> the same transform in world units."""
        T = torch.eye(4, dtype=torch.float64, device=T_norm.device)
        R = T_norm[:3, :3].double()
        c = self.centre.double()
        T[:3, :3] = R
        T[:3, 3] = c - R @ c + self.scale * T_norm[:3, 3].double()
        return T


class CycleOutput(NamedTuple):
    """corrections: (K, 4, 4) float64 world-frame corrections. points: (S, 3) refined surface O.
    confidence: (S,). maps: dict of (N_union,) tensors R, D, S and frame (frame index of each
    point), over the input frames concatenated in order (values from each frame's PCR subset,
    carried to every point by nearest neighbour). timings_s: per stage (summed over iterations)."""

    corrections: torch.Tensor
    points: torch.Tensor
    confidence: torch.Tensor
    maps: dict[str, torch.Tensor]
    timings_s: dict[str, float]


def _apply(T: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    return points @ T[:3, :3].T.to(points.dtype) + T[:3, 3].to(points.dtype)


def _downsample(points: torch.Tensor, n: int) -> torch.Tensor:
    if points.shape[0] <= n:
        return points
    return points[farthest_point_sample(points, n)]


def _unique_rows(points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(N, 3) -> (distinct rows (U, 3) in first-occurrence order, their first indices (U,))."""
    _, inverse = torch.unique(points, dim=0, return_inverse=True)
    n = points.shape[0]
    first = torch.full((int(inverse.max()) + 1,), n, dtype=torch.long, device=points.device)
    first = first.scatter_reduce(0, inverse, torch.arange(n, device=points.device), reduce="amin")
    first = torch.sort(first).values
    return points[first], first


def _propagate(values: torch.Tensor, subset: torch.Tensor, full: torch.Tensor) -> torch.Tensor:
    """Per-point values (n,) on a frame's PCR subset (n, 3) -> (N,) on the full frame (N, 3)
    through each full point's nearest subset point (same frame, so no transform needed)."""
    if subset.shape[0] == full.shape[0] and torch.equal(subset, full):
        return values
    nearest = knn_points(full[None], subset[None], 1).idx[0, :, 0]
    return values[nearest]


def fixed_size_torch(points: torch.Tensor, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """(N, 3) -> (n, 3) like :func:`dsmnet_ros.model.data.fixed_size`: distinct points, FPS down
    to n, or padded with random repeats (deterministic for a given generator)."""
    unique = torch.unique(points, dim=0)
    if unique.shape[0] >= n:
        return _downsample(unique, n)
    extra = torch.randint(unique.shape[0], (n - unique.shape[0],), generator=generator).to(points.device)
    return torch.cat([unique, unique[extra]])


@torch.no_grad()
def sample_surface(model: DSMNet, union: torch.Tensor, weights: torch.Tensor, *,
                   n_output: int | None, settings: CycleSettings) -> tuple[torch.Tensor, torch.Tensor]:
    """PCS over a union (N, 3) world with weights (N,) -> (O (S, 3), confidence (S,)).

    Object-level unions (and any of at most ``settings.patch_points`` points) are pre-selected
    to pcs.n_input points (weighted FPS) and sampled in one patch; larger ones are cut into
    FPS-seeded kNN patches of ``settings.patch_points`` points (default and at most
    pcs.n_input), sampled as batches and merged by keeping each output point only in the patch
    whose seed is nearest to it.
    """
    cfg = model.config.pcs
    n_out = int(n_output or cfg.n_output)
    diag = float((union.amax(0) - union.amin(0)).norm())
    uniform = bool(torch.all(weights == weights[0]))
    patch_points = min(int(settings.patch_points or cfg.n_input), cfg.n_input)  # never above the trained size
    if diag <= settings.patch_extent or union.shape[0] <= patch_points:
        n_in = max(cfg.n_input, n_out)
        if union.shape[0] > n_in:
            sel = farthest_point_sample(union, n_in, weights=None if uniform else weights + 1e-3)
        else:  # pad with repeats, as the training sets are
            gen = torch.Generator().manual_seed(union.shape[0])
            extra = torch.randint(union.shape[0], (n_in - union.shape[0],), generator=gen).to(union.device)
            sel = torch.cat([torch.arange(union.shape[0], device=union.device), extra])
        union, weights = union[sel], weights[sel]
        norm = Normaliser.of(union)
        out = model.pcs(norm.apply(union)[None], weights[None], n_output=min(n_out, union.shape[0]))
        return norm.undo(out.points[0]), out.confidence[0]
    # smaller patches span less space: PCS's offsets are bounded in units of the patch radius,
    # so a patch of 4096 sparse vehicle-scale points would let them reach metres
    n_patches = max(2, math.ceil(union.shape[0] / patch_points * 1.5))
    per_patch = max(16, math.ceil(n_out / n_patches))
    seeds = union[farthest_point_sample(union, n_patches)]
    members = knn_points(seeds[None], union[None], min(patch_points, union.shape[0])).idx[0]  # (P, n_in)
    outs, confs = [], []
    for start in range(0, n_patches, settings.patch_batch):
        idx = members[start:start + settings.patch_batch]
        pts = union[idx]  # (b, n_in, 3)
        centre = pts.mean(1, keepdim=True)
        scale = (pts - centre).pow(2).sum(-1).mean(1).sqrt().clamp_min(1e-6)[:, None, None]
        res = model.pcs((pts - centre) / scale, weights[idx], n_output=min(per_patch, pts.shape[1]))
        world = res.points * scale + centre
        owner = knn_points(world, seeds[None].expand(world.shape[0], -1, -1), 1).idx[..., 0]
        own = owner == torch.arange(start, start + world.shape[0], device=union.device)[:, None]
        outs.append(world[own])
        confs.append(res.confidence[own])
    return torch.cat(outs), torch.cat(confs)


@torch.no_grad()
def run_cycle(model: DSMNet, frames_world: list[torch.Tensor], *, n_fixed: int = 0,
              settings: CycleSettings | None = None, generator: torch.Generator | None = None,
              dense_frames_world: list[torch.Tensor] | None = None) -> CycleOutput:
    """Run T PCR+PCS iterations over K frames (each (N_k, 3), world frame, prior poses applied).

    The first max(n_fixed, 1) frames are anchors and keep an identity correction. PCR features,
    RANSAC and the maps use each frame's ``pcr.n_points`` subset; the weighted-SVD refinement
    uses up to ``pcr.refine_points`` FPS points of each frame and PCS the full frames (weights
    carried over by nearest neighbour).

    dense_frames_world: optionally the same K frames before a (vehicle-scale) downsampling of
    ``frames_world``, each (N'_k, 3) in the same frame; the weighted-SVD refinement then draws
    its source points from them and, in iteration 1, aligns to the dense anchor frames (a
    nearest-neighbour refinement against voxel centroids is biased by the voxel size).
    """
    settings = settings or CycleSettings()
    model.eval()
    pcr = model.pcr
    K = len(frames_world)
    device = frames_world[0].device
    n_anchor = min(max(n_fixed, 1), K)
    n_pcr = model.config.pcr.n_points
    frames = [fixed_size_torch(f, n_pcr, generator) for f in frames_world]
    dense = dense_frames_world if dense_frames_world is not None else frames_world
    if len(dense) != K:
        raise ValueError(f"run_cycle: {len(dense)} dense frames for {K} frames")
    # only the movable frames are ever refined; the anchors' subsets would be dead FPS work
    refine_subsets = {k: _downsample(dense[k], model.config.pcr.refine_points) for k in range(n_anchor, K)}
    corrections = torch.eye(4, dtype=torch.float64, device=device).repeat(K, 1, 1)
    ones = [torch.ones(f.shape[0], dtype=f.dtype, device=device) for f in frames]
    s_w = list(ones)  # S-derived PCR weights on the subsets
    rd_w = list(ones)  # R*D-derived PCS weights on the subsets
    r_map, d_map, s_map = list(ones), [torch.zeros_like(o) for o in ones], [torch.zeros_like(o) for o in ones]
    target_full = torch.cat(dense[:n_anchor])
    target_feature = torch.cat(frames_world[:n_anchor])  # the PCR feature target (n_pcr points)
    timings = {"pcr": 0.0, "maps": 0.0, "pcs": 0.0}
    out_points = out_conf = None
    for iteration in range(max(settings.iterations, 1)):
        t0 = time.perf_counter()
        movable = list(range(n_anchor, K))
        if movable:
            norm = Normaliser.of(target_full)
            target_n = norm.apply(fixed_size_torch(target_feature, n_pcr, generator))[None]
            sources = torch.stack([norm.apply(_apply(corrections[k], frames[k])) for k in movable])
            weights = torch.stack([s_w[k] for k in movable])
            reg, enc_s = pcr.register(sources, target_n, source_weights=weights, refine=False,
                                      generator=generator)
            confidence = pcr.match_confidence(reg.significance, weights)
            target_full_n = norm.apply(target_full).double()
            target_index = NeighbourIndex(target_full_n)
            for i, k in enumerate(movable):
                subset = refine_subsets[k]
                full_n = norm.apply(_apply(corrections[k], subset)).double()
                full_w = _propagate(confidence[i], frames[k], subset).double()
                eye = torch.eye(4, dtype=torch.float64, device=device)
                T_n, _ = pcr.refine_best([eye, reg.T_ransac[i]], full_n, target_full_n, full_w,
                                         target_index=target_index,
                                         max_distance=None if iteration == 0 else
                                         model.config.pcr.refine_max_distance_later)
                corrections[k] = norm.transform_to_world(T_n) @ corrections[k]
            t1 = time.perf_counter()
            timings["pcr"] += t1 - t0
            mid = len(enc_s.local_mu) // 2
            d_raw = distribution_d(enc_s.local_mu[mid], enc_s.local_logvar[mid], enc_s.global_mu,
                                   enc_s.global_logvar, model.config.pcr.d_map_samples, generator=generator)
            r_w = r_weights(reg.significance)
            d_w = d_weights(d_raw)
            for i, k in enumerate(movable):
                r_map[k], d_map[k] = reg.significance[i], d_raw[i]
                rd_w[k] = (r_w[i] * d_w[i]) if iteration > 0 else ones[k]
            timings["maps"] += time.perf_counter() - t1
        t2 = time.perf_counter()
        union = torch.cat([_apply(corrections[k], frames_world[k]) for k in range(K)])
        union_w = torch.cat([_propagate(rd_w[k], frames[k], frames_world[k]) for k in range(K)])
        out_points, out_conf = sample_surface(model, union, union_w, n_output=settings.n_output,
                                              settings=settings)
        t3 = time.perf_counter()
        timings["pcs"] += t3 - t2
        for k in range(K):
            s_map[k] = significance_s(_apply(corrections[k], frames[k])[None], out_points[None])[0]
            s_w[k] = s_weights(s_map[k][None])[0]
        # sparse windows are padded by repeats before PCS, so O can hold exact duplicates; they
        # would weight the next registration towards a few points
        out_points, first = _unique_rows(out_points)
        out_conf = out_conf[first]
        target_full = target_feature = out_points
        timings["maps"] += time.perf_counter() - t3
    frame_index = torch.cat([torch.full((f.shape[0],), k, dtype=torch.long, device=device)
                             for k, f in enumerate(frames_world)])
    maps = {name: torch.cat([_propagate(values[k], frames[k], frames_world[k]) for k in range(K)])
            for name, values in (("R", r_map), ("D", d_map), ("S", s_map))}
    maps["frame"] = frame_index
    return CycleOutput(corrections, out_points, out_conf.clamp(0, 1), maps, timings)
