"""The scenario suite of the pose graph: does the refiner refine, and does it never harm?

Cases cross scenes with input odometry:

* scenes: HPMB turntable captures of objects (object scale), a corridor whose axis registration
  cannot pin, a street loop that returns to its start, and an open street drive;
* odometry: ground truth plus white noise (``gt+noise``, 5 cm / 0.5 deg, and ``gt+small``, a
  good stack's 1 cm / 0.1 deg), ``gt+drift``, the real runners ``icp``, ``gicp`` and ``kiss``
  run on the simulated frames, and a good stack that fails once (``gt+jump``: 0.5 m / 3 deg
  halfway through; ``gt+stall``: no motion reported for 15 frames), see
  :func:`dsmnet_ros.sim.capture.input_failure`.

Per case and backend the table gives the input and refined ATE and mean rotation error, the
F-score of the *raw* clouds fused under the input and under the refined poses (pose quality seen
through the map), the F-score of the map the refiner outputs, and for the loop the end-to-start
error. Every figure is against the simulator's ground truth; nothing in the refiner sees it.

Split: ``--split train`` builds the scenes from training seeds (for tuning), ``--split eval``
from evaluation seeds (for the table in docs/RESULTS.md). Configs come from the profile files
(config/profiles/), chosen by the scene's scale, as ``auto`` would.
"""
from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from dsmnet_ros.errors import ConfigError
from dsmnet_ros.eval.benchmark import EvalCapture, eval_capture
from dsmnet_ros.eval.metrics import ate_rmse, default_tau, pose_errors
from dsmnet_ros.geometry.se3 import transform_points
from dsmnet_ros.pipeline.map_fusion import voxel_downsample

SCENES = ("object", "corridor", "loop", "street")
SUITE_ODOMETRIES = ("gt+noise", "gt+small", "gt+drift", "icp", "gicp", "kiss", "gt+jump", "gt+stall")
#: inputs that do not drift: never harm them; they are left out of the drift gain
DRIFT_FREE = ("gt+noise", "gt+small")
#: a good stack that fails once: never harm them; they have their own gain, not the drift gain
#: (their metres of offset would swamp it)
FAILURES = ("gt+jump", "gt+stall")
#: the default suite: 17 cases (scene, odometry)
DEFAULT_CASES: tuple[tuple[str, str], ...] = (
    ("object", "gt+noise"), ("object", "gt+small"), ("object", "gt+drift"), ("object", "gicp"),
    ("object", "kiss"),
    ("corridor", "gt+noise"), ("corridor", "gt+small"), ("corridor", "gt+drift"), ("corridor", "kiss"),
    ("loop", "gt+noise"), ("loop", "gt+drift"), ("loop", "kiss"),
    ("street", "gt+small"), ("street", "gt+drift"), ("street", "kiss"),
    ("street", "gt+jump"), ("street", "gt+stall"),
)
#: seeds per split (objects draw their instance from the seed; scenes their layout)
SPLIT_SEEDS = {"train": (1, 2, 3), "eval": (10_001, 10_002, 10_003)}
OBJECTS = {"train": ("chair", "quadruped", "table"), "eval": ("sofa", "lamp", "statue")}
#: fixed F-score thresholds where 1% of the bounding-box diagonal is too coarse to see poses
FIXED_TAU_M = {"object": None, "corridor": 0.05, "loop": 0.10, "street": 0.10}


@dataclass
class SuiteRow:
    """One (case, backend) result."""

    case: str
    scene: str
    odometry: str
    backend: str
    seed: int
    keyframes: int = 0
    ate_in_m: float = float("nan")
    ate_out_m: float = float("nan")
    rot_in_deg: float = float("nan")
    rot_out_deg: float = float("nan")
    f_raw_in: float = float("nan")
    f_raw_out: float = float("nan")
    f_map: float = float("nan")
    end_to_start_in_m: float = float("nan")
    end_to_start_out_m: float = float("nan")
    loops: int = 0
    loops_rejected: int = 0
    gate_rejected: int = 0
    relocations: int = 0
    window_p50_s: float = float("nan")
    wall_s: float = float("nan")
    status: str = "ok"

    @property
    def ate_ratio(self) -> float:
        return self.ate_out_m / self.ate_in_m if self.ate_in_m > 0 else float("nan")


def simulate_scene(scene: str, seed: int, split: str, odometry: str) -> tuple[EvalCapture, dict]:
    """Simulate one scene with ``odometry`` priors; returns the capture and its metadata."""
    from dsmnet_ros.sim import capture as sim

    if scene == "object":
        objects = OBJECTS[split]
        name = objects[seed % len(objects)]
        cap = sim.simulate_hpmb(name, sensor="vlp16", seed=seed, odometry=odometry)
        label = f"object:{name}#{seed}"
    elif scene == "corridor":
        cap = sim.simulate_corridor(sensor="vlp16", seed=seed, odometry=odometry)
        label = f"corridor#{seed}"
    elif scene == "loop":
        cap = sim.simulate_loop(sensor="vlp16", seed=seed, odometry=odometry)
        label = f"loop#{seed}"
    elif scene == "street":
        cap = sim.simulate_vehicle(sensor="vlp16", seed=seed, odometry=odometry, n_frames=120)
        label = f"street#{seed}"
    else:
        raise ConfigError(f"scene {scene!r} is unknown (choose from {', '.join(SCENES)})")
    return eval_capture(cap, f"{label}/{odometry}"), dict(cap.metadata)


def suite_config(scene: str, backend: str, overrides: dict[str, Any] | None = None):
    """The refiner config of a scene: its scale's profile file, the backend, offline sync."""
    from dsmnet_ros.config import RefinerConfig, apply_flat

    config = RefinerConfig()
    # the core applies the profile's values under every value set here (pipeline.profiles)
    config.profile = "object" if scene == "object" else "vehicle"
    config.backend.name = backend
    config.sync.max_pending_clouds = max(config.sync.max_pending_clouds, 1000)
    if overrides:
        apply_flat(config, overrides)
    return config.validate()


def fscore_within(pred: np.ndarray, gt: np.ndarray, tau: float) -> float:
    """F-score@tau (as :func:`dsmnet_ros.eval.metrics.fscore`), with bounded nearest-neighbour
    queries: only 'within tau or not' matters, which is much faster on street-scale clouds."""
    from scipy.spatial import cKDTree

    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    if len(pred) == 0 or len(gt) == 0:
        return 0.0
    d_pred, _ = cKDTree(gt).query(pred, k=1, distance_upper_bound=tau * (1 + 1e-9))
    d_gt, _ = cKDTree(pred).query(gt, k=1, distance_upper_bound=tau * (1 + 1e-9))
    precision = float(np.mean(d_pred <= tau))
    recall = float(np.mean(d_gt <= tau))
    return 0.0 if precision + recall == 0 else 2 * precision * recall / (precision + recall)


def raw_fscore(capture: EvalCapture, stamps_ns: np.ndarray, T_world_sensor: np.ndarray, tau: float,
               voxel_m: float) -> float:
    """F-score of the raw keyframe clouds fused under the given poses (pose quality as a map)."""
    index = {int(s): i for i, s in enumerate(capture.stamps_ns)}
    parts = [transform_points(T, capture.points_sensor[index[int(s)]].astype(np.float64))
             for s, T in zip(stamps_ns, T_world_sensor) if int(s) in index]
    if not parts:
        return float("nan")
    fused = voxel_downsample(np.concatenate(parts).astype(np.float32), voxel_m)
    return fscore_within(fused, capture.gt_points, tau)


def refine_capture(capture: EvalCapture, config) -> tuple[Any, list]:
    """Drive a refiner session with ``config`` over one capture, as ``refine-bag`` and the
    benchmark do (odometry first, then the cloud, in the sensor frame), and flush it: returns the
    session and its window outputs."""
    from dsmnet_ros.pipeline.records import CloudRecord, OdometryRecord
    from dsmnet_ros.pipeline.session import RefinerSession

    session = RefinerSession(config)
    outputs = []
    for k, stamp in enumerate(capture.stamps_ns):
        outputs += session.add_odometry(OdometryRecord(int(stamp), capture.T_world_sensor_odom[k],
                                                       frame_id="odom", child_frame_id="sensor"))
        outputs += session.add_cloud(CloudRecord(int(stamp), capture.points_sensor[k], frame_id="sensor"))
    outputs += session.flush()
    return session, outputs


def run_case(capture: EvalCapture, scene: str, backend: str, *, seed: int, odometry: str,
             overrides: dict[str, Any] | None = None) -> SuiteRow:
    """Refine one capture (:func:`refine_capture`) and score it."""
    row = SuiteRow(case=capture.name, scene=scene, odometry=odometry, backend=backend, seed=seed)
    t0 = time.perf_counter()
    session, outputs = refine_capture(capture, suite_config(scene, backend, overrides))
    row.wall_s = time.perf_counter() - t0
    stamps, T_out = session.trajectory()
    index = {int(s): i for i, s in enumerate(capture.stamps_ns)}
    idx = np.array([index[int(s)] for s in stamps], dtype=np.int64)
    row.keyframes = len(idx)
    if len(idx) == 0:
        row.status = "error: no keyframes"
        return row
    gt, prior = capture.T_world_sensor_gt[idx], capture.T_world_sensor_odom[idx]
    row.ate_in_m, row.ate_out_m = ate_rmse(prior, gt), ate_rmse(T_out, gt)
    row.rot_in_deg = pose_errors(prior, gt).mean_E_R_deg
    row.rot_out_deg = pose_errors(T_out, gt).mean_E_R_deg
    tau = FIXED_TAU_M[scene] or default_tau(capture.gt_points)
    voxel = tau / 4.0
    row.f_raw_in = raw_fscore(capture, stamps, prior, tau, voxel)
    row.f_raw_out = raw_fscore(capture, stamps, T_out, tau, voxel)
    map_points = session.map_points()
    if len(map_points):
        row.f_map = fscore_within(map_points, capture.gt_points, tau)
    if scene == "loop":
        # end-to-start: the last keyframe's pose relative to the first, against the truth
        rel_gt = np.linalg.inv(gt[0]) @ gt[-1]
        row.end_to_start_in_m = float(np.linalg.norm((np.linalg.inv(prior[0]) @ prior[-1] - rel_gt)[:3, 3]))
        row.end_to_start_out_m = float(np.linalg.norm((np.linalg.inv(T_out[0]) @ T_out[-1] - rel_gt)[:3, 3]))
    c = session.counters()
    row.loops, row.loops_rejected, row.gate_rejected = c.loop_closures, c.loops_rejected, c.gate_rejected
    row.relocations = c.relocations
    times = [o.process_s for o in outputs]
    row.window_p50_s = float(np.median(times)) if times else float("nan")
    return row


def run_suite(*, split: str = "train", backends: Sequence[str] = ("passthrough", "gicp"),
              cases: Sequence[tuple[str, str]] = DEFAULT_CASES, seeds: Sequence[int] | None = None,
              overrides: dict[str, Any] | None = None,
              log: Callable[[str], None] | None = None) -> list[SuiteRow]:
    """Every case x seed x backend; the simulation of a case is shared by its backends."""
    if split not in SPLIT_SEEDS:
        raise ConfigError(f"split={split!r} must be one of {sorted(SPLIT_SEEDS)}")
    seeds = list(seeds if seeds is not None else SPLIT_SEEDS[split][:1])
    rows: list[SuiteRow] = []
    for scene, odometry in cases:
        for seed in seeds:
            capture, _ = simulate_scene(scene, seed, split, odometry)
            for backend in backends:
                try:
                    row = run_case(capture, scene, backend, seed=seed, odometry=odometry, overrides=overrides)
                except Exception as err:  # noqa: BLE001 - one failing case is a row, not a crash
                    row = SuiteRow(case=capture.name, scene=scene, odometry=odometry, backend=backend,
                                   seed=seed, status=f"error: {type(err).__name__}: {err}")
                rows.append(row)
                if log is not None:
                    log(format_row(row))
    return rows


def format_row(row: SuiteRow) -> str:
    loop = (f" end-to-start {row.end_to_start_in_m:.3f}->{row.end_to_start_out_m:.3f} m"
            if row.scene == "loop" else "")
    return (f"{row.case:32s} {row.backend:11s} ATE {row.ate_in_m:.4f}->{row.ate_out_m:.4f} m "
            f"({row.ate_ratio:.2f}x) rot {row.rot_in_deg:.2f}->{row.rot_out_deg:.2f} deg "
            f"F_raw {row.f_raw_in:.3f}->{row.f_raw_out:.3f} F_map {row.f_map:.3f}{loop} "
            f"loops {row.loops}/{row.loops_rejected} gate {row.gate_rejected} reloc {row.relocations} "
            f"p50 {row.window_p50_s:.3f}s {row.status}")


def verdicts(rows: Sequence[SuiteRow], backend: str) -> dict[str, Any]:
    """The issue's acceptance figures for one backend: never harm, gain where the input drifts."""
    mine = [r for r in rows if r.backend == backend and r.status == "ok"]
    harm = [r.case for r in mine if not (r.ate_out_m <= 1.02 * r.ate_in_m and r.f_raw_out >= r.f_raw_in - 0.01)]
    drifting = [r for r in mine if r.odometry not in DRIFT_FREE + FAILURES]
    gain = (1.0 - float(np.mean([r.ate_out_m for r in drifting])) / float(np.mean([r.ate_in_m for r in drifting]))
            if drifting else float("nan"))
    loops = [r for r in mine if r.scene == "loop" and r.odometry not in DRIFT_FREE + FAILURES]
    failed = [r for r in mine if r.odometry in FAILURES]
    failure_gain = (1.0 - float(np.mean([r.ate_out_m for r in failed])) / float(np.mean([r.ate_in_m for r in failed]))
                    if failed else float("nan"))
    loop_gain = (1.0 - float(np.mean([r.end_to_start_out_m for r in loops]))
                 / float(np.mean([r.end_to_start_in_m for r in loops])) if loops else float("nan"))
    return {"backend": backend, "cases": len(mine), "harmed": harm, "drift_gain": gain, "loop_gain": loop_gain,
            "failure_gain": failure_gain}


def suite_markdown(rows: Sequence[SuiteRow], command: str) -> str:
    lines = [f"Command: `{command}`", "",
             "| case | backend | ATE in (m) | ATE out (m) | ratio | rot in (deg) | rot out (deg) | "
             "F raw in | F raw out | F map | end-to-start in/out (m) | loops (kept/rejected) | gate rejected | "
             "re-localised | window p50 (s) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if r.status != "ok":
            lines.append(f"| {r.case} | {r.backend} | {r.status} |" + " |" * 13)
            continue
        e2s = f"{r.end_to_start_in_m:.3f} / {r.end_to_start_out_m:.3f}" if r.scene == "loop" else ""
        lines.append(f"| {r.case} | {r.backend} | {r.ate_in_m:.4f} | {r.ate_out_m:.4f} | {r.ate_ratio:.2f} | "
                     f"{r.rot_in_deg:.2f} | {r.rot_out_deg:.2f} | {r.f_raw_in:.3f} | {r.f_raw_out:.3f} | "
                     f"{r.f_map:.3f} | {e2s} | {r.loops}/{r.loops_rejected} | {r.gate_rejected} | "
                     f"{r.relocations} | {r.window_p50_s:.3f} |")
    lines.append("")
    for backend in dict.fromkeys(r.backend for r in rows):
        v = verdicts(rows, backend)
        lines.append(f"- **{backend}**: {v['cases']} cases; harmed (ATE > 1.02x input or raw F down > 0.01): "
                     f"{', '.join(v['harmed']) or 'none'}; mean ATE gain on drifting inputs "
                     f"{100 * v['drift_gain']:.0f}%; loop end-to-start gain {100 * v['loop_gain']:.0f}%"
                     + (f"; mean ATE gain where the input failed once (jump, stall) {100 * v['failure_gain']:.0f}%"
                        if np.isfinite(v["failure_gain"]) else ""))
    return "\n".join(lines) + "\n"


def rows_as_dicts(rows: Sequence[SuiteRow]) -> list[dict[str, Any]]:
    return [dataclasses.asdict(r) for r in rows]
