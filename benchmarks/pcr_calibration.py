"""Calibration of the registration information the pose graph uses (issue 17, Build 2).

For held-out windows (objects built with EVAL_SEEDS, simulated HPMB captures, VLP-16), each
backend (dsmnet, gicp) refines a 5-keyframe window; for every registered keyframe j the script
computes what the core hands the graph (RefinerCore._add_registration_factors): the
point-to-plane information of j against the union of keyframes 0..j-1 at the refined poses
(pipeline/information.py ``align``, scaled by the profile's ``graph.registration_point_sigma_m``
and ``registration_effective_points``), clamped as the graph clamps it (``clamp_information``);
and the error of the factor's measurement, ``e = Log(T_gt_rel^-1 T_rel)`` (gtsam Pose3 tangent,
[rotation rad, translation m], right perturbation: the ordering of the information).

In the informed directions of the clamped information (those above the graph's "no information"
level), ``d^2 = e^T Lambda e`` follows a chi-square with that many degrees of freedom when the
information is calibrated. Reported: the fraction of errors inside the 1-sigma and 2-sigma
probability ellipsoids (chi-square quantiles at 68.27% and 95.45%: a calibrated model gives
68% / 95%), the fraction with d <= 1 and d <= 2 (the raw ellipsoids, 1.4% / 32% expected for
6 dof), and the median d^2 / dof (1 when calibrated; > 1: the information is over-confident).

Priors: ``odometry`` (default) takes the capture's own odometry (GICP run on the simulated
frames, sim/capture.py), rebased so that the window's first keyframe is at its true pose and
held fixed (n_fixed = 1); ``perturb`` perturbs keyframes 1..4 by N(0, 1.5 deg) / N(0, 4 cm) per
axis (as ``dsmnet evaluate --windows``). The quality gate the core applies first (refined pose
fits worse than the prior: factor dropped) is applied here too; the support gate
(``graph.gate_support_*``, which can drop directions) is not.

    python benchmarks/pcr_calibration.py --windows 24 --out docs/pcr_calibration
    python benchmarks/pcr_calibration.py --scene vehicle --windows 24 --out docs/pcr_calibration_vehicle

write ``docs/pcr_calibration*.png``, ``.md`` and ``.json``. ``--scene vehicle``: simulated VLP-16
street drives (``simulate_vehicle``, EVAL seeds, KISS-ICP odometry as the priors), keyframe
clouds preprocessed as the core does (vehicle profile: 0.1 m voxels), consecutive 5-frame
windows (at 8 m/s every frame is a keyframe), the vehicle profile's graph values.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from dsmnet_ros.config import RefinerConfig
from dsmnet_ros.geometry.se3 import exp_se3, invert, orthonormalize, transform_points
from dsmnet_ros.pipeline.backend import Window, make_backend
from dsmnet_ros.pipeline.graph import clamp_information
from dsmnet_ros.pipeline.information import align, prepare_target
from dsmnet_ros.pipeline.keyframes import preprocess_cloud
from dsmnet_ros.pipeline.profiles import apply_profile
from dsmnet_ros.sim.capture import simulate_hpmb, simulate_vehicle
from dsmnet_ros.sim.splits import EVAL_SEEDS

OBJECTS = ("chair", "table", "quadruped")
K = 5
ONE_SIGMA, TWO_SIGMA = 0.682689492, 0.954499736


def union(poses: np.ndarray, clouds: list[np.ndarray], max_points: int = 8000) -> np.ndarray:
    """The clouds under their poses, evenly thinned to at most ``max_points`` (as the core does)."""
    pts = np.concatenate([transform_points(T, c.astype(np.float64)) for T, c in zip(poses, clouds)])
    if len(pts) > max_points:
        pts = pts[np.linspace(0, len(pts) - 1, max_points).round().astype(np.int64)]
    return pts


def log_pose(T: np.ndarray) -> np.ndarray:
    import gtsam

    return np.asarray(gtsam.Pose3.Logmap(gtsam.Pose3(T)), dtype=np.float64).reshape(6)


def window_samples(backend, frames: list[np.ndarray], gt: np.ndarray, priors: np.ndarray, config) -> dict:
    """One window through ``backend``: per registered keyframe the clamped information, the
    error and the gate's verdict."""
    g = config.graph
    window = Window(stamps_ns=np.arange(K, dtype=np.int64) * 100_000_000,
                    points_sensor=[f.astype(np.float32) for f in frames], T_world_sensor=priors.copy(), n_fixed=1)
    t0 = time.perf_counter()
    result = backend.refine(window)
    seconds = time.perf_counter() - t0
    T = np.stack([orthonormalize(np.asarray(P, dtype=np.float64)) for P in result.T_world_sensor])
    samples, gated, kept_prior = [], 0, 0
    for j in range(1, K):
        clouds = frames[:j]
        target = prepare_target(union(T[:j], clouds))
        if target is None:
            continue
        after = align(frames[j], T[j], target, max_distance_m=g.registration_max_distance_m,
                      point_sigma_m=g.registration_point_sigma_m, effective_points=g.registration_effective_points,
                      max_points=g.registration_max_points)
        prior_target = prepare_target(union(priors[:j], clouds))
        before = align(frames[j], priors[j], prior_target, max_distance_m=g.registration_max_distance_m,
                       point_sigma_m=1.0, effective_points=1.0, max_points=g.registration_max_points)
        if (after.residual_m > g.gate_margin * before.residual_m + 1e-9
                or after.inlier_ratio + 0.05 < before.inlier_ratio):
            gated += 1
            continue
        if after.matched < 6:
            continue
        T_rel = invert(T[j - 1]) @ T[j]
        if np.allclose(T_rel, invert(priors[j - 1]) @ priors[j], rtol=0.0, atol=1e-9):
            kept_prior += 1
            continue
        info = clamp_information(after.information, g)
        e = log_pose(invert(invert(gt[j - 1]) @ gt[j]) @ T_rel)
        w, V = np.linalg.eigh(0.5 * (info + info.T))
        informed = w > 1e-6 * w.max()
        d2 = float(np.sum(w[informed] * (V[:, informed].T @ e) ** 2))
        # per-axis sigmas of align's information (the graph's clamped one has no finite sigma in
        # the directions it leaves to the odometry)
        cov = np.linalg.pinv(0.5 * (after.information + after.information.T), rcond=1e-12, hermitian=True)
        raw = 0.5 * (after.information + after.information.T)
        samples.append({"d2": d2, "dof": int(informed.sum()), "d2_raw": float(e @ raw @ e), "error": e.tolist(),
                        "sigma": np.sqrt(np.clip(np.diag(cov), 0.0, None)).tolist()})
    return {"samples": samples, "gated": gated, "kept_prior": kept_prior, "seconds": seconds}


def summarise(samples: list[dict], raw: bool = False) -> dict:
    """Coverage figures; ``raw``: of align's unclamped 6-dof information instead of the graph's."""
    from scipy.stats import chi2

    if not samples:
        return {"n": 0}
    d2 = np.array([s["d2_raw" if raw else "d2"] for s in samples])
    dof = np.full(len(d2), 6) if raw else np.array([s["dof"] for s in samples])
    err = np.array([s["error"] for s in samples])
    return {
        "n": int(len(d2)),
        "inside_1sigma": float(np.mean(d2 <= chi2.ppf(ONE_SIGMA, dof))),
        "inside_2sigma": float(np.mean(d2 <= chi2.ppf(TWO_SIGMA, dof))),
        "d_le_1": float(np.mean(d2 <= 1.0)), "d_le_2": float(np.mean(d2 <= 4.0)),
        "median_d2_per_dof": float(np.median(d2 / dof)),
        "dof_median": float(np.median(dof)),
        "median_error_deg": float(np.degrees(np.median(np.linalg.norm(err[:, :3], axis=1)))),
        "median_error_cm": float(100 * np.median(np.linalg.norm(err[:, 3:], axis=1))),
        "coverage_levels": np.linspace(0.0, 1.0, 21).tolist(),
        "coverage": [float(np.mean(chi2.cdf(d2, dof) <= p)) for p in np.linspace(0.0, 1.0, 21)],
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--windows", type=int, default=24, help="held-out windows (EVAL_SEEDS objects)")
    parser.add_argument("--backends", default="dsmnet,gicp")
    parser.add_argument("--priors", choices=("odometry", "perturb"), default="odometry")
    parser.add_argument("--scene", choices=("object", "vehicle"), default="object",
                        help="HPMB object captures (object profile) or street drives (vehicle profile)")
    parser.add_argument("--frames", type=int, default=60, help="vehicle: frames per drive (windows of 5)")
    parser.add_argument("--out", default="docs/pcr_calibration", help="output stem (.png, .md, .json)")
    args = parser.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    args.profile = args.scene
    config = apply_profile(RefinerConfig(), args.profile)
    backends = {}
    for name in args.backends.split(","):
        c = RefinerConfig()
        c.backend.name = name
        c = apply_profile(c, args.profile)
        backends[name] = make_backend(name, c.backend.options_for())
    per_backend: dict[str, dict] = {n: {"samples": [], "gated": 0, "kept_prior": 0, "seconds": []} for n in backends}
    t_start = time.perf_counter()
    windows = _vehicle_windows(args, config) if args.scene == "vehicle" else None
    for w in range(args.windows):
        if windows is not None:
            name, seed, frames, gt, priors = next(windows)
            for bname, backend in backends.items():
                _accumulate(per_backend[bname], window_samples(backend, frames, gt, priors, config), w, name, seed)
            print(f"window {w + 1}/{args.windows} ({name} {seed}): "
                  + ", ".join(f"{b} {len(a['samples'])}" for b, a in per_backend.items()), flush=True)
            continue
        seed = EVAL_SEEDS[1 + w]
        name = OBJECTS[w % len(OBJECTS)]
        odometry = "gicp" if args.priors == "odometry" else "gt"
        # one rail group of 5 turntable steps, then the window's first keyframe a group later
        cap = simulate_hpmb(name, seed=seed, n_groups=2, turns_per_group=5, odometry=odometry, gt_max_views=2,
                            gt_step_deg=1.0)
        frames = cap.frames_xyz()[K:2 * K] if args.priors == "odometry" else cap.frames_xyz()[:K]
        gt = cap.T_world_sensor_gt[K:2 * K] if args.priors == "odometry" else cap.T_world_sensor_gt[:K]
        if args.priors == "odometry":
            odo = cap.T_world_sensor_odom[K:2 * K]
            priors = np.stack([gt[0] @ invert(odo[0]) @ T for T in odo])  # first keyframe at its truth
        else:
            rng = np.random.default_rng(seed)
            priors = gt.copy()
            for k in range(1, K):
                priors[k] = exp_se3(np.r_[rng.normal(0, np.radians(1.5), 3), rng.normal(0, 0.04, 3)]) @ gt[k]
        for bname, backend in backends.items():
            _accumulate(per_backend[bname], window_samples(backend, frames, gt, priors, config), w, name, seed)
        print(f"window {w + 1}/{args.windows} ({name} {seed}): "
              + ", ".join(f"{b} {len(a['samples'])}" for b, a in per_backend.items()), flush=True)
    wall_s = time.perf_counter() - t_start
    results = {"profile": args.profile, "priors": args.priors, "windows": args.windows, "wall_s": wall_s,
               "graph": {k: getattr(config.graph, k) for k in ("registration_point_sigma_m",
                                                               "registration_effective_points",
                                                               "registration_max_distance_m",
                                                               "registration_max_points",
                                                               "registration_sigma_min_m",
                                                               "registration_degenerate_sigma_m")},
               "backends": {}}
    for bname, acc in per_backend.items():
        for raw in (False, True):
            label = f"{bname}, align unclamped (6 dof)" if raw else bname
            results["backends"][label] = {**summarise(acc["samples"], raw=raw), "gated": acc["gated"],
                                          "kept_prior": acc["kept_prior"],
                                          "median_window_s": float(np.median(acc["seconds"]))}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    samples = {b: a["samples"] for b, a in per_backend.items()}
    Path(f"{out}.json").write_text(json.dumps({**results, "samples": samples}, indent=1) + "\n")
    _figure(results, samples, Path(f"{out}.png"))
    Path(f"{out}.md").write_text(_table(results, argv if argv is not None else sys.argv[1:]) + "\n")
    print(_table(results, argv if argv is not None else sys.argv[1:]))
    return 0


def _accumulate(acc: dict, out: dict, w: int, name: str, seed: int) -> None:
    acc["samples"] += [dict(s, window=w, object=name, seed=seed) for s in out["samples"]]
    acc["gated"] += out["gated"]
    acc["kept_prior"] += out["kept_prior"]
    acc["seconds"].append(out["seconds"])


def _vehicle_windows(args: argparse.Namespace, config):
    """(name, seed, frames, gt, priors) of consecutive 5-frame windows of street drives, one
    drive per EVAL seed, KISS-ICP priors rebased so that each window's first frame is at its truth."""
    drive = 0
    while True:
        seed = EVAL_SEEDS[1 + drive]
        cap = simulate_vehicle(sensor="vlp16", seed=seed, n_frames=args.frames, odometry="kiss", gt_max_views=1)
        clouds = [preprocess_cloud(f, config.input, config.keyframes) for f in cap.frames_xyz()]
        for start in range(0, args.frames - K + 1, K):
            gt = cap.T_world_sensor_gt[start:start + K]
            odo = cap.T_world_sensor_odom[start:start + K]
            priors = np.stack([gt[0] @ invert(odo[0]) @ T for T in odo])
            yield "street", seed, [c.astype(np.float64) for c in clouds[start:start + K]], gt, priors
        drive += 1


def _table(results: dict, argv: list[str]) -> str:
    lines = [f"`python benchmarks/pcr_calibration.py {' '.join(argv)}` ({results['windows']} windows, "
             f"profile {results['profile']}, priors {results['priors']}, {results['wall_s'] / 60:.1f} min)", "",
             "| backend | factors | inside 1-sigma (68.3% if calibrated) | inside 2-sigma (95.4%) | d <= 1 | d <= 2 "
             "| median d^2/dof (1) | informed dof | median error | gated / kept prior |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for name, s in results["backends"].items():
        if not s.get("n"):
            lines.append(f"| {name} | 0 | - | - | - | - | - | - | - | {s['gated']} / {s['kept_prior']} |")
            continue
        lines.append(f"| {name} | {s['n']} | {100 * s['inside_1sigma']:.0f}% | {100 * s['inside_2sigma']:.0f}% "
                     f"| {100 * s['d_le_1']:.0f}% | {100 * s['d_le_2']:.0f}% | {s['median_d2_per_dof']:.2f} "
                     f"| {s['dof_median']:.0f} | {s['median_error_deg']:.2f} deg / {s['median_error_cm']:.2f} cm "
                     f"| {s['gated']} / {s['kept_prior']} |")
    return "\n".join(lines)


def _figure(results: dict, samples: dict[str, list[dict]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4.2))
    ax1.plot([0, 1], [0, 1], "k--", lw=1, label="calibrated")
    for name, s in results["backends"].items():
        if s.get("n"):
            ax1.plot(s["coverage_levels"], s["coverage"], marker="o", ms=3, label=f"{name} ({s['n']} factors)")
    for level in (ONE_SIGMA, TWO_SIGMA):
        ax1.axvline(level, color="grey", lw=0.6, ls=":")
    ax1.set_xlabel("nominal probability of the ellipsoid (chi-square, informed dof)")
    ax1.set_ylabel("fraction of held-out errors inside")
    ax1.set_title("coverage of the graph's registration information")
    ax1.legend(loc="best", fontsize=7)
    for name, rows in samples.items():
        if not rows:
            continue
        err = np.abs(np.array([r["error"] for r in rows])[:, 3:]).ravel()
        sig = np.array([r["sigma"] for r in rows])[:, 3:].ravel()
        ok = sig > 0
        ax2.loglog(100 * sig[ok], 100 * err[ok], ".", ms=4, alpha=0.6, label=name)
    lim = [1e-2, 1e2]
    ax2.plot(lim, lim, "k--", lw=1, label="|error| = sigma")
    ax2.plot(lim, [2 * v for v in lim], "k:", lw=1, label="|error| = 2 sigma")
    ax2.set_xlabel("predicted translation sigma per axis (cm; align, unclamped)")
    ax2.set_ylabel("|translation error| per axis (cm)")
    ax2.set_title("per-axis translation")
    ax2.legend(fontsize=8)
    fig.suptitle(f"PCR information calibration, held-out {results['profile']}-scale windows "
                 f"({results['windows']}, priors: {results['priors']})", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
