"""Held-out evaluation of DSMNet against classical baselines (used by ``dsmnet evaluate``).

* PCR: each held-out pair (target = frame 0, source = frame 1, both with identity priors) is
  refined by the inference API; the corrected pose of frame 1 is the estimate of
  T_target_source. Baselines: identity, point-to-point ICP and GICP (small_gicp). When DSMNet's
  classical coarse stage is on (``pcr.max_correction_deg >= pcr.global_min_correction_deg``, the
  large regime), that stage is also reported on its own: ``fpfh_ransac`` (FPFH matches + RANSAC,
  :func:`dsmnet_ros.geometry.features.global_registration` with PCR's settings, on the clouds
  normalised as PCR normalises them) and ``fpfh_ransac_icp`` (small_gicp ICP started from it).
* PCS: each held-out sampling set (a stacked noisy union) is reduced to the size of the clean
  target by DSMNet's PCS, FPS, a voxel grid (voxel size bisected to give about that many
  points) and uniform random sampling; F-score@1% and Chamfer against the clean target.

Clouds from the simulator carry repeated points (resampling); every method gets the distinct
points only.
"""
from __future__ import annotations

import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dsmnet_ros.eval.metrics import surface_metrics
from dsmnet_ros.geometry.fps import farthest_point_sample
from dsmnet_ros.geometry.se3 import pose_error
from dsmnet_ros.geometry.voxels import voxel_downsample
from dsmnet_ros.model.cycle import CycleSettings, sample_surface
from dsmnet_ros.model.data import RegistrationData, SamplingData
from dsmnet_ros.model.inference import DSMNetInference


def _unique(points: np.ndarray) -> np.ndarray:
    return np.unique(np.asarray(points, dtype=np.float64), axis=0)


def small_gicp_align(source: np.ndarray, target: np.ndarray, registration_type: str, *,
                     downsampling_m: float = 0.01, max_correspondence_m: float = 0.3,
                     max_iterations: int = 50, init: np.ndarray | None = None) -> np.ndarray:
    """T_target_source by small_gicp ('ICP' point-to-point or 'GICP'), from ``init`` (default identity)."""
    import small_gicp

    guess = np.eye(4) if init is None else np.asarray(init, dtype=np.float64)
    result = small_gicp.align(target, source, guess, registration_type=registration_type,
                              downsampling_resolution=downsampling_m,
                              max_correspondence_distance=max_correspondence_m, num_threads=1,
                              max_iterations=max_iterations)
    return np.asarray(result.T_target_source)


def fpfh_ransac_align(model: DSMNetInference, source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """T_target_source (metres) by DSMNet's classical coarse stage alone: the clouds centred on the
    target's centroid and divided by its RMS radius (as PCR normalises them), then
    :func:`~dsmnet_ros.geometry.features.global_registration` with PCR's settings, best model."""
    from dsmnet_ros.geometry.features import global_registration

    pcr = model.model.pcr
    centre = target.mean(0)
    scale = max(float(np.sqrt(((target - centre) ** 2).sum(1).mean())), 1e-6)
    T_n = global_registration((source - centre) / scale, (target - centre) / scale, pcr.global_params(),
                              seed=pcr.config.global_seed)[0].T_target_source
    T = np.eye(4)
    T[:3, :3] = T_n[:3, :3]
    T[:3, 3] = centre - T_n[:3, :3] @ centre + scale * T_n[:3, 3]
    return T


def evaluate_registration(model: DSMNetInference, data: RegistrationData, *, limit: int | None = None,
                          progress: Callable[[int, int], None] | None = None,
                          groups: np.ndarray | None = None) -> dict[str, Any]:
    """Per-method E_R (deg) / E_t (m) summaries over the pairs; with ``groups`` (one label per
    pair, e.g. 'object/kiss'), also per label under ``summary['by_group']``.

    Set ``model.model.config.pcr.max_correction_deg`` beforehand for global registration (the
    default 10 deg keeps DSMNet a refiner of its prior); when that turns PCR's coarse stage on,
    the rows ``fpfh_ransac`` and ``fpfh_ransac_icp`` report that stage alone."""
    n = len(data) if limit is None else min(limit, len(data))
    names = ["identity", "icp", "gicp"]
    global_rows = model.model.pcr.global_stage
    if global_rows:
        names += ["fpfh_ransac", "fpfh_ransac_icp"]
    methods: dict[str, list[tuple[float, float]]] = {name: [] for name in names + ["dsmnet"]}
    times: dict[str, list[float]] = {k: [] for k in methods}
    eye2 = np.repeat(np.eye(4)[None], 2, axis=0)
    for i in range(n):
        src, tgt, T_gt = _unique(data.source[i]), _unique(data.target[i]), data.T_target_source[i]
        t0 = time.perf_counter()
        estimates = {"identity": np.eye(4)}
        times["identity"].append(0.0)
        for name, kind in (("icp", "ICP"), ("gicp", "GICP")):
            t0 = time.perf_counter()
            estimates[name] = small_gicp_align(src, tgt, kind)
            times[name].append(time.perf_counter() - t0)
        if global_rows:
            t0 = time.perf_counter()
            estimates["fpfh_ransac"] = fpfh_ransac_align(model, src, tgt)
            times["fpfh_ransac"].append(time.perf_counter() - t0)
            estimates["fpfh_ransac_icp"] = small_gicp_align(src, tgt, "ICP", init=estimates["fpfh_ransac"])
            times["fpfh_ransac_icp"].append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        out = model.refine([tgt.astype(np.float32), src.astype(np.float32)], eye2, n_fixed=1)
        times["dsmnet"].append(time.perf_counter() - t0)
        estimates["dsmnet"] = out.T_world_sensor[1]
        for name, T in estimates.items():
            methods[name].append(pose_error(T, T_gt))
        if progress is not None:
            progress(i + 1, n)
    summary = _summarise(methods, times)
    if groups is not None:
        labels = np.asarray(groups)[:n]
        members = {str(g): np.flatnonzero(labels == g) for g in sorted(set(labels.tolist()))}
        summary["by_group"] = {
            g: _summarise({k: [v[i] for i in at] for k, v in methods.items()},
                          {k: [v[i] for i in at] for k, v in times.items()})
            for g, at in members.items()}
    return summary


def _summarise(methods: dict[str, list[tuple[float, float]]], times: dict[str, list[float]]) -> dict[str, Any]:
    summary = {}
    for name, errs in methods.items():
        arr = np.asarray(errs)
        summary[name] = {
            "E_R_deg_median": float(np.median(arr[:, 0])), "E_R_deg_mean": float(np.mean(arr[:, 0])),
            "E_t_m_median": float(np.median(arr[:, 1])), "E_t_m_mean": float(np.mean(arr[:, 1])),
            "success_rate": float(np.mean((arr[:, 0] < 1.0) & (arr[:, 1] < 0.02))),
            "time_s_median": float(np.median(times[name])), "n": int(len(arr)),
        }
    return summary


def voxel_downsample_to(points: np.ndarray, n_target: int) -> np.ndarray:
    """Voxel-grid centroids with the voxel size bisected so the count is close to n_target."""
    points = np.asarray(points, dtype=np.float64)

    def grid(size: float) -> np.ndarray:
        return voxel_downsample(points, size, reduce="centroid")

    extent = float(np.linalg.norm(points.max(0) - points.min(0))) or 1.0
    lo, hi = extent * 1e-4, extent
    best = grid(hi)
    for _ in range(30):
        mid = np.sqrt(lo * hi)
        cand = grid(mid)
        if len(cand) > n_target:
            lo = mid
        else:
            hi, best = mid, cand
        if abs(len(cand) - n_target) <= 0.02 * n_target:
            return cand
    return best


def evaluate_sampling(model: DSMNetInference, data: SamplingData, *, limit: int | None = None, seed: int = 0,
                      progress: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """Per-method F-score@1%, CD-L2 (m^2) and CD-L1 (mm) summaries over the sampling sets."""
    n = len(data) if limit is None else min(limit, len(data))
    rng = np.random.default_rng(seed)
    rows: dict[str, list[tuple[float, float, float, float, float]]] = {
        "input_union": [], "random": [], "voxel": [], "fps": [], "dsmnet": []}
    settings = CycleSettings(iterations=1, patch_extent=model.options.patch_extent_m)
    for i in range(n):
        union = _unique(data.input[i])
        gt = np.asarray(data.target[i], dtype=np.float64)
        m = len(gt)
        outputs = {
            "input_union": union,
            "random": union[rng.choice(len(union), min(m, len(union)), replace=False)],
            "voxel": voxel_downsample_to(union, m),
            "fps": union[farthest_point_sample(union.astype(np.float32), min(m, len(union)))],
        }
        origin = union.mean(0)
        pts = torch.from_numpy((union - origin).astype(np.float32)).to(model.device)
        with torch.inference_mode():
            o, _ = sample_surface(model.model, pts, torch.ones(len(pts), device=model.device), n_output=m,
                                  settings=settings)
        outputs["dsmnet"] = o.cpu().numpy().astype(np.float64) + origin
        for name, pred in outputs.items():
            sm = surface_metrics(pred, gt)
            rows[name].append((sm.fscore, sm.precision, sm.recall, sm.cd_l2, sm.cd_l1_mm))
        if progress is not None:
            progress(i + 1, n)
    out = {}
    for name, vals in rows.items():
        arr = np.asarray(vals)
        out[name] = {"fscore_mean": float(arr[:, 0].mean()), "precision_mean": float(arr[:, 1].mean()),
                     "recall_mean": float(arr[:, 2].mean()), "cd_l2_mean": float(arr[:, 3].mean()),
                     "cd_l1_mm_mean": float(arr[:, 4].mean()), "n": int(len(arr))}
    return out


def registration_table(summary: dict[str, Any]) -> str:
    lines = ["| method | median E_R (deg) | mean E_R (deg) | median E_t (cm) | mean E_t (cm) "
             "| success (E_R<1deg, E_t<2cm) | median time (s) |",
             "|---|---|---|---|---|---|---|"]
    for name, s in summary.items():
        if name == "by_group":
            continue
        lines.append(f"| {name} | {s['E_R_deg_median']:.3f} | {s['E_R_deg_mean']:.3f} | {100 * s['E_t_m_median']:.2f} "
                     f"| {100 * s['E_t_m_mean']:.2f} | {100 * s['success_rate']:.0f}% | {s['time_s_median']:.3f} |")
    return "\n".join(lines)


def odometry_pair_groups(directory: str | os.PathLike[str]) -> np.ndarray:
    """One 'scale/runner' label per pair (e.g. 'object/kiss') of an odometry-residual set written
    by :func:`dsmnet_ros.sim.datasets.generate_odometry_registration_set`, in pair order."""
    with np.load(Path(directory) / "pairs.npz") as z:
        return np.char.add(np.char.add(z["scale"].astype(str), "/"), z["method"].astype(str))


def group_table(summary: dict[str, Any]) -> str:
    """Median E_R (deg) / E_t (cm) per group (``summary['by_group']``) and method, one row per group."""
    groups = summary.get("by_group", {})
    methods = [m for m in summary if m != "by_group"]
    lines = ["| group | pairs | " + " | ".join(f"{m} median E_R (deg) / E_t (cm)" for m in methods) + " |",
             "|---|---|" + "---|" * len(methods)]
    for g, per in groups.items():
        cells = [f"{per[m]['E_R_deg_median']:.3f} / {100 * per[m]['E_t_m_median']:.2f}" for m in methods]
        lines.append(f"| {g} | {per[methods[0]]['n']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def sampling_table(summary: dict[str, Any]) -> str:
    lines = ["| method | F-score@1% | precision | recall | CD-L2 (mm^2) | CD-L1 (mm) |", "|---|---|---|---|---|---|"]
    for name, s in summary.items():
        lines.append(f"| {name} | {s['fscore_mean']:.3f} | {s['precision_mean']:.3f} | {s['recall_mean']:.3f} "
                     f"| {1e6 * s['cd_l2_mean']:.1f} | {s['cd_l1_mm_mean']:.1f} |")
    return "\n".join(lines)


def evaluate_windows(model: DSMNetInference, *, n_windows: int = 3, object_name: str = "chair",
                     sensor: str = "vlp16", first_seed: int = 10_001, prior_rotation_deg: float = 1.5,
                     prior_translation_m: float = 0.04) -> dict[str, Any]:
    """5-frame HPMB windows (one rail group, turntable 5 deg steps; EVAL seeds): frames 1-4 get
    priors perturbed by N(0, prior_rotation_deg) per axis and N(0, prior_translation_m) per axis,
    frame 0 is the anchor. Returns mean per-frame pose errors before/after and the F-score@1% of
    the raw map (priors) vs DSMNet's refined surface, against the capture's ground-truth surface."""
    from dsmnet_ros.geometry.se3 import exp_se3, transform_points
    from dsmnet_ros.sim.capture import simulate_hpmb

    rows = []
    for w in range(n_windows):
        seed = first_seed + w
        cap = simulate_hpmb(object_name, sensor=sensor, seed=seed, n_groups=1, turns_per_group=5, gt_max_views=5,
                            gt_step_deg=0.25)
        frames = cap.frames_xyz()
        gt = cap.T_world_sensor_gt
        rng = np.random.default_rng(seed)
        priors = gt.copy()
        for k in range(1, len(frames)):
            priors[k] = exp_se3(np.r_[rng.normal(0, np.radians(prior_rotation_deg), 3),
                                      rng.normal(0, prior_translation_m, 3)]) @ gt[k]
        raw = np.concatenate([transform_points(priors[k], frames[k]) for k in range(len(frames))])
        out = model.refine([f.astype(np.float32) for f in frames], priors, n_fixed=1)
        before = np.mean([pose_error(priors[k], gt[k]) for k in range(1, len(frames))], axis=0)
        after = np.mean([pose_error(out.T_world_sensor[k], gt[k]) for k in range(1, len(frames))], axis=0)
        rows.append((*before, *after, surface_metrics(raw, cap.gt_surface).fscore,
                     surface_metrics(out.points_world, cap.gt_surface).fscore))
    arr = np.asarray(rows)
    keys = ("E_R_deg_prior", "E_t_m_prior", "E_R_deg_dsmnet", "E_t_m_dsmnet", "fscore_raw_map", "fscore_dsmnet")
    return {"per_window": [dict(zip(keys, map(float, r))) for r in arr],
            "mean": dict(zip(keys, map(float, arr.mean(0)))),
            "object": object_name, "sensor": sensor, "seeds": [first_seed + w for w in range(n_windows)]}


def windows_table(summary: dict[str, Any]) -> str:
    lines = ["| window (seed) | prior E_R (deg) | prior E_t (cm) | DSMNet E_R (deg) | DSMNet E_t (cm) "
             "| F@1% raw map | F@1% DSMNet |",
             "|---|---|---|---|---|---|---|"]
    for seed, r in zip(summary["seeds"], summary["per_window"] + []):
        lines.append(f"| {summary['object']} {seed} | {r['E_R_deg_prior']:.2f} | {100 * r['E_t_m_prior']:.1f} | "
                     f"{r['E_R_deg_dsmnet']:.2f} | {100 * r['E_t_m_dsmnet']:.1f} | {r['fscore_raw_map']:.3f} | "
                     f"{r['fscore_dsmnet']:.3f} |")
    return "\n".join(lines)
