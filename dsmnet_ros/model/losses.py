"""Training losses: L_R (paper Eq. 2), the KL terms, L_S = Chamfer (Eq. 3) and an auxiliary
correspondence loss on the similarity matrix (our addition, see docs/MODEL.md)."""
from __future__ import annotations

import torch

from dsmnet_ros.geometry.chamfer import chamfer_distance
from dsmnet_ros.geometry.knn import knn_points


def _apply(T: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    return points @ T[:, :3, :3].transpose(1, 2) + T[:, None, :3, 3]


def registration_loss(source: torch.Tensor, T_pred: torch.Tensor, T_gt: torch.Tensor) -> torch.Tensor:
    """L_R = mean_i |(R_gt p_i + t_gt) - (R_pred p_i + t_pred)| (Euclidean); source (B, N, 3)."""
    return (_apply(T_gt, source) - _apply(T_pred, source)).norm(dim=-1).mean()


def correspondence_loss(similarity: torch.Tensor, source: torch.Tensor, target: torch.Tensor,
                        T_gt: torch.Tensor, max_distance: float) -> torch.Tensor:
    """Negative log-likelihood of the true nearest target point under each row of M, over the
    source points whose true nearest target lies within ``max_distance`` (the overlap)."""
    gt = knn_points(_apply(T_gt, source), target, 1)
    valid = gt.dists_sq[..., 0] < max_distance ** 2
    prob = torch.gather(similarity, 2, gt.idx).squeeze(-1)
    nll = -torch.log(prob.clamp_min(1e-9))
    return (nll * valid).sum() / valid.sum().clamp_min(1)


def sampling_loss(output: torch.Tensor, target: torch.Tensor, observed: torch.Tensor | None = None,
                  observable_distance: float = 0.25) -> torch.Tensor:
    """L_S: symmetric squared Chamfer distance (Eq. 3), batch mean; (B, S, 3) vs (B, M, 3).

    With ``observed`` (B, N, 3), the network's input, the target->output half counts only the
    target points within ``observable_distance`` of some input point: surface the sensor never
    saw cannot be sampled from the input, and without the mask that half of the loss (large and
    object-dependent) pulls outputs off the surface into the holes. (Our deviation from Eq. 3.)
    """
    if observed is None:
        return chamfer_distance(output, target).cd.mean()
    to_target = knn_points(output, target, 1).dists_sq[..., 0].mean(1)
    visible = knn_points(target, observed, 1).dists_sq[..., 0] < observable_distance ** 2
    back = knn_points(target, output, 1).dists_sq[..., 0]
    from_target = (back * visible).sum(1) / visible.sum(1).clamp_min(1)
    return (to_target + from_target).mean()
