"""The DSMNet vs classical post-processing benchmark (issue #8; paper Table "HPMB").

For each held-out object (seeds from :data:`dsmnet_ros.sim.splits.EVAL_SEEDS`), each sensor and
each odometry (the "preprocessing"), a simulated HPMB-protocol capture is run offline through the
refiner session (:class:`dsmnet_ros.pipeline.session.RefinerSession`, the same entry point as the node)
once per post-processing method:

==========  =====================================================================
method      backend
==========  =====================================================================
none        ``passthrough``: the raw odometry map (priors unchanged)
mls         ``mls``: our PCL-style moving-least-squares projection
balm        ``balm``: our BALM-style plane bundle adjustment
dsmnet      ``dsmnet``: the trained model (marked *pending* when it cannot be built)
==========  =====================================================================

The reconstruction is the core's refined surface (``surface_points()``: each window's backend
output), compared against the capture's dense ground-truth surface: F-score@1% (tau = 1% of the
gt bounding-box diagonal), CD-L1 (mm) and CD-L2; the refined keyframe poses are compared with the
ground-truth poses at the same stamps: mean E_R (deg) and E_t (mm). Time per window is the median of the core's
per-window processing time. A vehicle-scale sequence gives the KITTI-like table: ATE RMSE,
RPE (delta 1 keyframe) and map F-score.

Everything is seeded: the same config gives the same figures (times aside).
"""
from __future__ import annotations

import copy
import dataclasses
import os
import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dsmnet_ros.config import RefinerConfig, iter_leaves
from dsmnet_ros.errors import ConfigError, DsmnetError
from dsmnet_ros.eval.metrics import ate_rmse, fscore, pose_errors, rpe, surface_metrics

#: post-processing method -> refiner backend
METHOD_BACKENDS: dict[str, str] = {"none": "passthrough", "mls": "mls", "balm": "balm", "dsmnet": "dsmnet"}
METHODS: tuple[str, ...] = tuple(METHOD_BACKENDS)
SENSORS: tuple[str, ...] = ("vlp16", "xt32")
ODOMETRIES: tuple[str, ...] = ("icp", "gicp", "kiss")
CLASSICAL: tuple[str, ...] = ("none", "mls", "balm")

#: how the core is configured: 'scale' = each table with its own profile file's values set
#: explicitly (object for the HPMB captures, vehicle for the street: the hand-set settings);
#: 'auto', 'object', 'vehicle' = that profile given to the core, nothing else set (a user's run)
PROFILE_MODES: tuple[str, ...] = ("scale", "auto", "object", "vehicle")


def scale_config(scale: str) -> RefinerConfig:
    """The refiner config of one scale ('object' or 'vehicle'): the built-in defaults
    (:class:`~dsmnet_ros.config.RefinerConfig`) with config/profiles/<scale>.yaml applied, its
    backend options included, and ``profile`` set to ``scale``. The benchmark's hand-set mode
    runs every method with it (its backend and that backend's options aside)."""
    from dsmnet_ros.pipeline.profiles import apply_profile

    config = RefinerConfig()
    config.profile = scale
    return apply_profile(config, scale)


def _scale_options(scale: str) -> dict[str, dict[str, Any]]:
    """Backend options of every method at one scale: those of config/profiles/<scale>.yaml."""
    options = scale_config(scale).backend.options
    return {backend: dict(options.get(backend, {})) for backend in METHOD_BACKENDS.values()}


#: backend options per scale, read from config/profiles/object.yaml and vehicle.yaml (the
#: reasons for each value are there); object scale: ~1 m objects at 2 m, vehicle scale: streets
OBJECT_OPTIONS: dict[str, dict[str, Any]] = _scale_options("object")
VEHICLE_OPTIONS: dict[str, dict[str, Any]] = _scale_options("vehicle")


class BenchmarkError(DsmnetError):
    """The benchmark was configured with an unknown object, sensor, odometry or method."""


@dataclass
class EvalCapture:
    """One simulated capture, as the benchmark consumes it.

    Attributes:
        name: label, e.g. ``quadruped#10000/vlp16/gicp``.
        stamps_ns: (F,) int64 frame stamps, increasing.
        points_sensor: F arrays (N_f, 3) float32, each in its sensor frame.
        T_world_sensor_odom: (F, 4, 4) float64 odometry poses (the priors), world frame.
        T_world_sensor_gt: (F, 4, 4) float64 ground-truth poses, same world frame.
        gt_points: (M, 3) float32 dense ground-truth surface, world frame.
    """

    name: str
    stamps_ns: np.ndarray
    points_sensor: list[np.ndarray]
    T_world_sensor_odom: np.ndarray
    T_world_sensor_gt: np.ndarray
    gt_points: np.ndarray


@dataclass
class MethodRun:
    """What one method produced on one capture."""

    stamps_ns: np.ndarray
    T_world_sensor: np.ndarray
    points_world: np.ndarray
    window_times_s: list[float]
    backend_errors: int = 0
    profile: str = ""


@dataclass
class Row:
    """One (capture, method) result. Metrics are NaN when ``status`` is not 'ok'."""

    object: str
    seed: int
    sensor: str
    odometry: str
    method: str
    status: str = "ok"
    fscore: float = float("nan")
    fscore_fixed: float = float("nan")
    precision: float = float("nan")
    recall: float = float("nan")
    cd_l1_mm: float = float("nan")
    cd_l2_mm2: float = float("nan")
    E_R_deg: float = float("nan")
    E_t_mm: float = float("nan")
    ate_m: float = float("nan")
    rpe_m: float = float("nan")
    rpe_deg: float = float("nan")
    s_per_window: float = float("nan")
    n_windows: int = 0
    n_map_points: int = 0
    profile: str = ""


@dataclass
class BenchmarkConfig:
    """What the benchmark runs. ``preset('default')`` is the documented <= 30 min set."""

    objects: list[str] = field(default_factory=lambda: ["quadruped", "chair", "lamp", "bicycle", "statue"])
    seeds: list[int] = field(default_factory=lambda: [10_000])
    sensors: list[str] = field(default_factory=lambda: list(SENSORS))
    odometries: list[str] = field(default_factory=lambda: list(ODOMETRIES))
    methods: list[str] = field(default_factory=lambda: list(METHODS))
    n_groups: int = 18
    #: the refiner config of the object tables (hand-set mode): config/profiles/object.yaml
    pipeline: RefinerConfig = field(default_factory=lambda: scale_config("object"))
    vehicle: bool = True
    vehicle_frames: int = 60
    vehicle_sensor: str = "hdl64"
    vehicle_odometries: list[str] = field(default_factory=lambda: ["gicp", "kiss"])
    vehicle_seed: int = 10_000
    vehicle_tau_m: float = 0.1
    #: per-backend option overrides applied at both scales, e.g. {"dsmnet": {"weights": "my.pt"}}
    backend_overrides: dict[str, dict[str, Any]] = field(default_factory=dict)
    #: one of PROFILE_MODES: 'scale' (the hand-set settings) or a profile given to the core
    profile: str = "scale"

    #: the refiner config of the vehicle table (hand-set mode): config/profiles/vehicle.yaml
    vehicle_pipeline: RefinerConfig = field(default_factory=lambda: scale_config("vehicle"))

    def settings(self, scale: str) -> RefinerConfig:
        """The refiner config of ``scale`` ('object' or 'vehicle') in the hand-set mode."""
        return self.pipeline if scale == "object" else self.vehicle_pipeline

    def options(self, scale: str) -> dict[str, dict[str, Any]]:
        """Backend options for ``scale`` ('object' or 'vehicle'): those of :meth:`settings`, with
        the overrides applied."""
        base = self.settings(scale).backend.options
        return {name: {**dict(base.get(name, {})), **self.backend_overrides.get(name, {})}
                for name in METHOD_BACKENDS.values()}

    def validate(self) -> BenchmarkConfig:
        if self.profile not in PROFILE_MODES:
            raise BenchmarkError(f"profile={self.profile!r} is unknown (choose from {', '.join(PROFILE_MODES)})")
        for method in self.methods:
            if method not in METHOD_BACKENDS:
                raise BenchmarkError(f"method={method!r} is unknown (choose from {', '.join(METHODS)})")
        for sensor in self.sensors:
            if sensor not in SENSORS:
                raise BenchmarkError(f"sensor={sensor!r} is unknown (choose from {', '.join(SENSORS)})")
        for odometry in [*self.odometries, *self.vehicle_odometries]:
            if odometry not in ODOMETRIES:
                raise BenchmarkError(f"odometry={odometry!r} is unknown (choose from {', '.join(ODOMETRIES)})")
        from dsmnet_ros.sim.splits import EVAL_SEEDS

        for seed in self.seeds:
            if seed not in EVAL_SEEDS:
                raise BenchmarkError(f"seed={seed} is not a held-out seed (EVAL_SEEDS is "
                                     f"[{EVAL_SEEDS.start}, {EVAL_SEEDS.stop}))")
        if self.n_groups < 1:
            raise ConfigError(f"n_groups must be >= 1, got {self.n_groups}")
        return self


def preset(name: str) -> BenchmarkConfig:
    """'default' (the RESULTS.md set) or 'quick' (about a minute, for tests and smoke runs)."""
    if name == "default":
        return BenchmarkConfig()
    if name == "quick":
        return BenchmarkConfig(objects=["chair"], sensors=["vlp16"], odometries=["gicp"], n_groups=3,
                               vehicle=True, vehicle_frames=12, vehicle_odometries=["gicp"])
    raise ConfigError(f"preset={name!r} is unknown (choose from default, quick)")


# ---- captures -----------------------------------------------------------------------------------
def load_hpmb_capture(object_name: str, seed: int, sensor: str, n_groups: int) -> EvalCapture:
    """Simulate an HPMB-protocol capture (dsmnet_ros.sim) with ground-truth odometry.

    The frames do not depend on the odometry source (the simulator draws them from their own
    random stream), so one simulation serves every preprocessing; see :func:`run_odometry`.
    """
    from dsmnet_ros.sim.capture import simulate_hpmb

    capture = simulate_hpmb(object_name, sensor=sensor, seed=seed, odometry="gt", n_groups=n_groups)
    return eval_capture(capture, f"{object_name}#{seed}/{sensor}")


def load_vehicle_capture(sensor: str, n_frames: int, seed: int) -> EvalCapture:
    """Simulate a vehicle-scale (KITTI-like) street sequence with ground-truth odometry."""
    from dsmnet_ros.sim.capture import simulate_vehicle

    capture = simulate_vehicle(sensor=sensor, seed=seed, odometry="gt", n_frames=n_frames)
    return eval_capture(capture, f"vehicle#{seed}/{sensor}")


def run_odometry(capture: EvalCapture, odometry: str) -> np.ndarray:
    """(F, 4, 4) poses of odometry ``odometry`` on the capture's frames, started at the first
    ground-truth pose (so odometry and ground truth share the world frame, as in the simulator)."""
    from dsmnet_ros.odometry import run_odometry as _run

    return np.asarray(_run([p.astype(np.float64) for p in capture.points_sensor], capture.stamps_ns, odometry,
                           initial=capture.T_world_sensor_gt[0]), dtype=np.float64)


def with_odometry(capture: EvalCapture, odometry: str, T_world_sensor_odom: np.ndarray) -> EvalCapture:
    """A copy of ``capture`` whose priors are ``T_world_sensor_odom`` (F, 4, 4)."""
    return dataclasses.replace(capture, name=f"{capture.name}/{odometry}",
                               T_world_sensor_odom=np.asarray(T_world_sensor_odom, dtype=np.float64))


def eval_capture(capture: Any, name: str) -> EvalCapture:
    """dsmnet_ros.sim.capture.Capture -> EvalCapture (xyz only, float32)."""
    return EvalCapture(
        name=name,
        stamps_ns=np.asarray(capture.stamps_ns, dtype=np.int64),
        points_sensor=[np.asarray(p, dtype=np.float32) for p in capture.frames_xyz()],
        T_world_sensor_odom=np.asarray(capture.T_world_sensor_odom, dtype=np.float64),
        T_world_sensor_gt=np.asarray(capture.T_world_sensor_gt, dtype=np.float64),
        gt_points=np.asarray(capture.gt_surface, dtype=np.float32),
    )


# ---- one method on one capture -------------------------------------------------------------------
def backend_available(method: str, options: dict[str, Any] | None = None) -> tuple[bool, str]:
    """Whether the method's backend can be built and refine a tiny window here.

    Backends may load lazily (the dsmnet one reads its weights on the first window), so building
    is not enough: a two-frame window of a small plane is refined and any error means pending.
    """
    from dsmnet_ros.pipeline.backend import Window, make_backend

    rng = np.random.default_rng(0)
    plane = np.column_stack([rng.uniform(-0.5, 0.5, (256, 2)), np.zeros(256)]).astype(np.float32)
    probe = Window(stamps_ns=np.array([0, 100_000_000], dtype=np.int64), points_sensor=[plane, plane.copy()],
                   T_world_sensor=np.stack([np.eye(4), np.eye(4)]))
    try:
        make_backend(METHOD_BACKENDS[method], dict(options or {})).refine(probe)
    except Exception as err:  # noqa: BLE001 - any failure (missing weights, import, runtime) means pending
        return False, f"{type(err).__name__}: {err}"
    return True, ""


def refiner_config(method: str, options: dict[str, Any], settings: RefinerConfig | None,
                   profile: str = "object") -> RefinerConfig:
    """The RefinerConfig the benchmark drives the core with (one per method and scale).

    With ``settings`` (the hand-set mode: :func:`scale_config`) every leaf of ``settings`` is
    used as given (marked as set by the user, so the core's ``profile`` changes none of them) and
    ``profile`` names the scale's profile; with ``settings=None`` only the backend and
    ``options`` are set and the core applies ``profile`` ('auto' chooses). Either way the backend
    is ``method``'s with exactly ``options``.
    """
    from dsmnet_ros.pipeline.profiles import mark_user_set

    config = RefinerConfig() if settings is None else copy.deepcopy(settings)
    config.profile = profile
    config.backend.name = METHOD_BACKENDS[method]
    config.backend.options = {config.backend.name: dict(options)}
    # offline: every frame waits for its odometry, nothing is dropped for lag
    config.sync.max_pending_clouds = max(config.sync.max_pending_clouds, 1000)
    if settings is not None:
        mark_user_set(config, [name for name, _, _ in iter_leaves(config) if name != "profile"])
    return config.validate()


def run_method(capture: EvalCapture, method: str, options: dict[str, Any], settings: RefinerConfig | None,
               profile: str = "object") -> MethodRun:
    """Drive the refiner core over the capture in stamp order (odometry first, then the cloud);
    ``settings``/``profile`` as in :func:`refiner_config`."""
    from dsmnet_ros.pipeline.records import CloudRecord, OdometryRecord
    from dsmnet_ros.pipeline.session import RefinerSession

    session = RefinerSession(refiner_config(method, options, settings, profile))
    T_odom = capture.T_world_sensor_odom
    outputs = []
    for k, stamp in enumerate(capture.stamps_ns):
        outputs += session.add_odometry(OdometryRecord(int(stamp), T_odom[k], frame_id="odom",
                                                       child_frame_id="sensor"))
        outputs += session.add_cloud(CloudRecord(int(stamp), capture.points_sensor[k], frame_id="sensor"))
    outputs += session.flush()
    times = [float(out.process_s) for out in outputs]
    stamps_ns, T_world_sensor = session.trajectory()
    choice = session.profile_choice
    return MethodRun(np.asarray(stamps_ns, dtype=np.int64), np.asarray(T_world_sensor, dtype=np.float64),
                     np.asarray(session.surface_points(), dtype=np.float32), times,
                     backend_errors=int(session.counters().drops.get("backend_error", 0)),
                     profile=choice.name if choice else "")


def score(capture: EvalCapture, run: MethodRun, row: Row, *, with_trajectory: bool = False,
          fixed_tau_m: float | None = None) -> Row:
    """Fill ``row`` with surface, pose and time figures of ``run`` against ``capture``'s truth.

    ``fixed_tau_m`` adds an F-score at that absolute threshold (``row.fscore_fixed``): at street
    scale 1% of the bounding-box diagonal is tens of centimetres and saturates.
    """
    row.profile = run.profile
    if run.backend_errors:
        # the core keeps the priors of a window whose backend raised: those are not its figures
        row.status = f"error: backend failed on {run.backend_errors} window(s)"
        return row
    if len(run.points_world) == 0:
        row.status = "error: empty map"
        return row
    surf = surface_metrics(run.points_world, capture.gt_points)
    row.fscore, row.precision, row.recall = surf.fscore, surf.precision, surf.recall
    row.cd_l1_mm, row.cd_l2_mm2 = surf.cd_l1_mm, surf.cd_l2 * 1e6
    if fixed_tau_m is not None:
        row.fscore_fixed = fscore(run.points_world, capture.gt_points, tau=fixed_tau_m).fscore
    index = {int(s): i for i, s in enumerate(capture.stamps_ns)}
    keep = [i for i, s in enumerate(run.stamps_ns) if int(s) in index]
    if keep:
        T_est = run.T_world_sensor[keep]
        T_gt = capture.T_world_sensor_gt[[index[int(run.stamps_ns[i])] for i in keep]]
        pe = pose_errors(T_est, T_gt)
        row.E_R_deg, row.E_t_mm = pe.mean_E_R_deg, 1000.0 * pe.mean_E_t_m
        if with_trajectory:
            row.ate_m = ate_rmse(T_est, T_gt)
            if len(keep) > 1:
                rel = rpe(T_est, T_gt, delta=1)
                row.rpe_m, row.rpe_deg = rel.trans_rmse_m, rel.rot_mean_deg
    row.s_per_window = float(np.median(run.window_times_s)) if run.window_times_s else float("nan")
    row.n_windows = len(run.window_times_s)
    row.n_map_points = int(len(run.points_world))
    return row


# ---- the whole benchmark -------------------------------------------------------------------------
@dataclass
class BenchmarkResults:
    """Rows of the object-scale and vehicle-scale runs, plus how they were produced."""

    object_rows: list[Row]
    vehicle_rows: list[Row]
    config: BenchmarkConfig
    pending: dict[str, str]
    wall_s: float
    machine: str


def machine_description() -> str:
    """One line: CPU model, logical cores, Python, torch threads."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    threads = "n/a"
    try:
        import torch

        threads = str(torch.get_num_threads())
    except ImportError:
        pass
    return (f"{cpu}, {os.cpu_count()} logical cores, {platform.system()} {platform.release()}, "
            f"Python {platform.python_version()}, torch threads {threads}")


def _odometry_failure(T_world_sensor_odom: np.ndarray) -> str:
    bad = ~np.isfinite(T_world_sensor_odom).all(axis=(1, 2))
    return f"error: odometry diverged ({int(bad.sum())} non-finite poses)" if bad.any() else ""


def _run_methods(config: BenchmarkConfig, pending: dict[str, str], capture: EvalCapture,
                 row_key: tuple[str, int, str, str], scale: str, trajectory: bool, say: Callable[[str], None],
                 fixed_tau_m: float | None = None) -> list[Row]:
    """Every configured method on one capture: one Row each (``row_key``: object, seed, sensor, odometry)."""
    if config.profile == "scale":  # the hand-set settings of the scale's profile
        options, profile, settings = config.options(scale), scale, config.settings(scale)
    else:  # what the core makes of the profile, as a user's run: only the overrides are set
        options, profile, settings = ({name: dict(config.backend_overrides.get(name, {}))
                                       for name in METHOD_BACKENDS.values()}, config.profile, None)
    rows = []
    failure = _odometry_failure(capture.T_world_sensor_odom)
    for method in config.methods:
        row = Row(*row_key, method)
        if method in pending:
            row.status = "pending"
        elif failure:
            row.status = failure
        else:
            run = run_method(capture, method, options[METHOD_BACKENDS[method]], settings, profile)
            score(capture, run, row, with_trajectory=trajectory, fixed_tau_m=fixed_tau_m)
            say(f"[benchmark]   {method:7s} F@1% {row.fscore:.3f}  CD-L1 {row.cd_l1_mm:6.1f} mm  "
                f"E_R {row.E_R_deg:.2f} deg  E_t {row.E_t_mm:.1f} mm  ATE {row.ate_m:.3f} m  "
                f"{row.s_per_window:.3f} s/window  profile {row.profile}")
        rows.append(row)
    if failure:
        say(f"[benchmark]   {capture.name}: {failure}")
    return rows


def _object_rows(config: BenchmarkConfig, pending: dict[str, str], object_name: str, seed: int, sensor: str,
                 loader: Callable[[str, int, str, int], EvalCapture],
                 odometry_fn: Callable[[EvalCapture, str], np.ndarray], say: Callable[[str], None]) -> list[Row]:
    """One (object, seed, sensor) capture: simulated once, then every odometry x method."""
    t0 = time.perf_counter()
    base = loader(object_name, seed, sensor, config.n_groups)
    say(f"[benchmark] {base.name}: {len(base.points_sensor)} frames, "
        f"{int(np.median([len(p) for p in base.points_sensor]))} points/frame (median), "
        f"simulated in {time.perf_counter() - t0:.1f} s")
    rows: list[Row] = []
    for odometry in config.odometries:
        t0 = time.perf_counter()
        capture = with_odometry(base, odometry, odometry_fn(base, odometry))
        say(f"[benchmark]  {capture.name}: odometry in {time.perf_counter() - t0:.1f} s")
        rows += _run_methods(config, pending, capture, (object_name, seed, sensor, odometry), "object",
                             trajectory=False, say=say)
    return rows


def _vehicle_rows(config: BenchmarkConfig, pending: dict[str, str],
                  odometry_fn: Callable[[EvalCapture, str], np.ndarray], say: Callable[[str], None]) -> list[Row]:
    """The vehicle-scale sequence: simulated once, then every vehicle odometry x method."""
    t0 = time.perf_counter()
    base = load_vehicle_capture(config.vehicle_sensor, config.vehicle_frames, config.vehicle_seed)
    say(f"[benchmark] {base.name}: {len(base.points_sensor)} frames simulated in {time.perf_counter() - t0:.1f} s")
    rows: list[Row] = []
    for odometry in config.vehicle_odometries:
        t0 = time.perf_counter()
        capture = with_odometry(base, odometry, odometry_fn(base, odometry))
        say(f"[benchmark]  {capture.name}: odometry in {time.perf_counter() - t0:.1f} s")
        key = ("vehicle", config.vehicle_seed, config.vehicle_sensor, odometry)
        rows += _run_methods(config, pending, capture, key, "vehicle", trajectory=True, say=say,
                             fixed_tau_m=config.vehicle_tau_m)
    return rows


def _capture_job(kind: str, config: BenchmarkConfig, pending: dict[str, str], key: tuple[Any, ...],
                 loader: Callable[[str, int, str, int], EvalCapture],
                 odometry_fn: Callable[[EvalCapture, str], np.ndarray]) -> tuple[list[Row], list[str]]:
    """One capture of the grid in a batch worker (dsmnet_ros.eval.batch): its rows and its log lines."""
    lines: list[str] = []
    if kind == "vehicle":
        return _vehicle_rows(config, pending, odometry_fn, lines.append), lines
    return _object_rows(config, pending, *key, loader, odometry_fn, lines.append), lines


def _failed_rows(config: BenchmarkConfig, kind: str, key: tuple[Any, ...], error: str) -> list[Row]:
    """The rows of a capture whose batch job failed, each with the error as its status."""
    if kind == "vehicle":
        keys = [("vehicle", config.vehicle_seed, config.vehicle_sensor, od) for od in config.vehicle_odometries]
    else:
        keys = [(*key, od) for od in config.odometries]
    return [Row(*k, m, status=f"error: {error}") for k in keys for m in config.methods]


def run_benchmark(config: BenchmarkConfig, log: Callable[[str], None] | None = None,
                  capture_loader: Callable[[str, int, str, int], EvalCapture] | None = None,
                  odometry_runner: Callable[[EvalCapture, str], np.ndarray] | None = None, *,
                  workers: int | None = None, address: str | None = None) -> BenchmarkResults:
    """Run every (object, seed, sensor, odometry, method) and the vehicle table; see module doc.

    ``capture_loader(object, seed, sensor, n_groups)`` and ``odometry_runner(capture, odometry)``
    default to the simulator and the project's odometry; tests pass small synthetic ones.
    ``workers``: run the captures (one job per object x seed x sensor, and the vehicle sequence)
    on the batch engine (:mod:`dsmnet_ros.eval.batch`, Ray; ``address`` joins a cluster), that
    many at once; None runs them here, one after another. The rows are the same either way.
    """
    config.validate()
    say = log or (lambda _msg: None)
    loader = capture_loader or load_hpmb_capture
    odometry_fn = odometry_runner or run_odometry
    t_start = time.perf_counter()
    pending: dict[str, str] = {}
    for method in config.methods:
        ok, why = backend_available(method, config.options("object")[METHOD_BACKENDS[method]])
        if not ok:
            pending[method] = why
            say(f"[benchmark] {method}: pending ({why})")

    object_rows: list[Row] = []
    vehicle_rows: list[Row] = []
    captures = [("object", (o, s, se)) for o in config.objects for s in config.seeds for se in config.sensors]
    if config.vehicle:
        captures.append(("vehicle", ()))
    if workers is None:
        for kind, key in captures:
            if kind == "vehicle":
                vehicle_rows += _vehicle_rows(config, pending, odometry_fn, say)
            else:
                object_rows += _object_rows(config, pending, *key, loader, odometry_fn, say)
    else:
        from dsmnet_ros.eval.batch import run_jobs

        def done(outcome) -> None:
            for line in outcome.value[1] if outcome.ok else [f"[benchmark] {outcome.key}: FAILED: {outcome.error}"]:
                say(line)

        jobs = [("/".join(map(str, key)) or kind, (kind, config, pending, key, loader, odometry_fn))
                for kind, key in captures]
        report = run_jobs(_capture_job, jobs, workers=workers, address=address, on_done=done)
        say(f"[benchmark] batch engine: {len(jobs)} captures on {report.workers} workers in {report.wall_s:.1f} s "
            f"(+ {report.startup_s:.1f} s Ray start-up)")
        for (kind, key), outcome in zip(captures, report.outcomes):
            rows = outcome.value[0] if outcome.ok else _failed_rows(config, kind, key, outcome.error)
            if kind == "vehicle":
                vehicle_rows += rows
            else:
                object_rows += rows
    return BenchmarkResults(object_rows, vehicle_rows, config, pending, time.perf_counter() - t_start,
                            machine_description())


# ---- tables --------------------------------------------------------------------------------------
_SUMMARY_FIELDS = ("fscore", "cd_l1_mm", "E_R_deg", "E_t_mm", "s_per_window")


def summarize(rows: Sequence[Row]) -> dict[tuple[str, str, str], dict[str, float]]:
    """Mean over objects and seeds of each (sensor, odometry, method): {field: value, 'n': count}."""
    groups: dict[tuple[str, str, str], list[Row]] = {}
    for row in rows:
        groups.setdefault((row.sensor, row.odometry, row.method), []).append(row)
    out: dict[tuple[str, str, str], dict[str, float]] = {}
    for key, members in groups.items():
        ok = [r for r in members if r.status == "ok"]
        stats: dict[str, float] = {"n": float(len(ok))}
        for name in _SUMMARY_FIELDS:
            values = [getattr(r, name) for r in ok if np.isfinite(getattr(r, name))]
            stats[name] = float(np.mean(values)) if values else float("nan")
        out[key] = stats
    return out


def claim_check(summary: dict[tuple[str, str, str], dict[str, float]]) -> list[dict[str, Any]]:
    """The paper's claim per (sensor, odometry): DSMNet F >= 2x best classical (and >= 0.5 on VLP-16)."""
    checks = []
    pairs = list(dict.fromkeys((s, o) for s, o, _ in summary))  # first-seen (= run) order
    for sensor, odometry in pairs:
        classical = {m: summary[(sensor, odometry, m)]["fscore"] for m in CLASSICAL if (sensor, odometry, m) in summary}
        finite = {m: f for m, f in classical.items() if np.isfinite(f)}
        best_method = max(finite, key=finite.get) if finite else ""
        best = finite.get(best_method, float("nan"))
        dsm = summary.get((sensor, odometry, "dsmnet"), {}).get("fscore", float("nan"))
        if not np.isfinite(dsm):
            verdict = "pending (DSMNet not run)"
        else:
            ratio_ok = dsm >= 2.0 * best
            abs_ok = dsm >= 0.5 if sensor == "vlp16" else True
            verdict = "met" if ratio_ok and abs_ok else "NOT met"
        checks.append({"sensor": sensor, "odometry": odometry, "best_classical": best_method,
                       "best_classical_f": best, "dsmnet_f": dsm,
                       "ratio": dsm / best if np.isfinite(dsm) and best > 0 else float("nan"),
                       "verdict": verdict})
    return checks


def _fmt(value: float, digits: int) -> str:
    return "-" if not np.isfinite(value) else f"{value:.{digits}f}"


def object_table_markdown(results: BenchmarkResults) -> str:
    summary = summarize(results.object_rows)
    lines = ["| sensor | preprocessing | post-processing | F-score@1% | CD-L1 (mm) | E_R (deg) | E_t (mm) "
             "| s / window | n |",
             "|---|---|---|---|---|---|---|---|---|"]
    for sensor in results.config.sensors:
        for odometry in results.config.odometries:
            for method in results.config.methods:
                stats = summary.get((sensor, odometry, method))
                if stats is None:
                    continue
                if method in results.pending:
                    lines.append(f"| {sensor} | {odometry} | {method} | pending | pending | pending | pending "
                                 f"| pending | 0 |")
                    continue
                if stats["n"] == 0:
                    lines.append(f"| {sensor} | {odometry} | {method} | failed | failed | failed | failed "
                                 f"| failed | 0 |")
                    continue
                lines.append(
                    f"| {sensor} | {odometry} | {method} | {_fmt(stats['fscore'], 3)} | {_fmt(stats['cd_l1_mm'], 1)} "
                    f"| {_fmt(stats['E_R_deg'], 3)} | {_fmt(stats['E_t_mm'], 1)} | {_fmt(stats['s_per_window'], 3)} "
                    f"| {int(stats['n'])} |")
    return "\n".join(lines)


def per_object_table_markdown(results: BenchmarkResults) -> str:
    methods = " | ".join(f"F {m}" for m in results.config.methods)
    lines = ["| object | seed | sensor | preprocessing | " + methods + " |",
             "|---|---|---|---|" + "---|" * len(results.config.methods)]
    keyed: dict[tuple[str, int, str, str], dict[str, Row]] = {}
    for row in results.object_rows:
        keyed.setdefault((row.object, row.seed, row.sensor, row.odometry), {})[row.method] = row
    for (obj, seed, sensor, odometry), by_method in keyed.items():
        cells = []
        for method in results.config.methods:
            row = by_method.get(method)
            if row is None or row.status == "pending":
                cells.append("pending")
            else:
                cells.append(_fmt(row.fscore, 3) if row.status == "ok" else "failed")
        lines.append(f"| {obj} | {seed} | {sensor} | {odometry} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def vehicle_table_markdown(results: BenchmarkResults) -> str:
    tau_cm = 100 * results.config.vehicle_tau_m
    lines = ["| sensor | odometry | post-processing | ATE RMSE (m) | RPE trans (m) | RPE rot (deg) | map F-score@1% "
             f"| map F-score@{tau_cm:g} cm | CD-L1 (mm) | s / window |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for row in results.vehicle_rows:
        if row.status != "ok":
            word = "pending" if row.status == "pending" else "failed"
            lines.append(f"| {row.sensor} | {row.odometry} | {row.method} | {word} | {word} | {word} | {word} "
                         f"| {word} | {word} | {word} |")
            continue
        lines.append(f"| {row.sensor} | {row.odometry} | {row.method} | {_fmt(row.ate_m, 3)} | {_fmt(row.rpe_m, 3)} "
                     f"| {_fmt(row.rpe_deg, 3)} | {_fmt(row.fscore, 3)} | {_fmt(row.fscore_fixed, 3)} "
                     f"| {_fmt(row.cd_l1_mm, 0)} "
                     f"| {_fmt(row.s_per_window, 3)} |")
    return "\n".join(lines)


def claim_table_markdown(results: BenchmarkResults) -> str:
    lines = ["| sensor | preprocessing | best classical (F) | DSMNet F | ratio | target | verdict |",
             "|---|---|---|---|---|---|---|"]
    for c in claim_check(summarize(results.object_rows)):
        target = ">= 2x and >= 0.5" if c["sensor"] == "vlp16" else ">= 2x"
        lines.append(f"| {c['sensor']} | {c['odometry']} | {c['best_classical']} ({_fmt(c['best_classical_f'], 3)}) "
                     f"| {_fmt(c['dsmnet_f'], 3)} | {_fmt(c['ratio'], 2)} | {target} | {c['verdict']} |")
    return "\n".join(lines)


def results_markdown(results: BenchmarkResults, command: str, chart_name: str | None = None) -> str:
    """The benchmark section of docs/RESULTS.md."""
    cfg = results.config
    parts = [
        "## HPMB-like object benchmark (simulated)",
        "",
        f"Command: `{command}`",
        "",
        f"Machine: {results.machine}. Wall time {results.wall_s / 60:.1f} min.",
        "",
        f"Objects {', '.join(cfg.objects)} with held-out seeds {', '.join(map(str, cfg.seeds))}; "
        f"{cfg.n_groups} rail groups x 5 turntable steps; sensors {', '.join(cfg.sensors)}; "
        f"window K={cfg.pipeline.window.size}, stride {cfg.pipeline.window.stride}; map voxel "
        f"{cfg.pipeline.map.voxel_size_m * 1000:.0f} mm. Means over objects (n = objects x seeds).",
        "",
        ("Settings: config/profiles/object.yaml (object tables) and vehicle.yaml (vehicle table), "
         "set explicitly." if cfg.profile == "scale" else
         f"Settings: profile `{cfg.profile}` given to the core, nothing else set (as a user's run)."),
        "",
        object_table_markdown(results),
        "",
    ]
    if chart_name:
        parts += [f"![F-score@1% by preprocessing and post-processing]({chart_name})", ""]
    parts += ["### Paper claim (DSMNet F-score@1% >= 2x the best classical, and >= 0.5 on VLP-16)", "",
              claim_table_markdown(results), ""]
    if results.pending:
        parts += ["Pending methods (their backend could not be built when this ran):", ""]
        parts += [f"- `{m}`: {why}" for m, why in results.pending.items()]
        parts += [""]
    failures = sorted({(r.object, r.seed, r.sensor, r.odometry, r.status) for r in results.object_rows
                       + results.vehicle_rows if r.status not in ("ok", "pending")})
    if failures:
        parts += ["Failed runs (no figures; means above are over the runs that succeeded):", ""]
        parts += [f"- {o}#{s} {se} {od}: {st}" for o, s, se, od, st in failures]
        parts += [""]
    parts += ["### Per object (F-score@1%)", "", per_object_table_markdown(results), ""]
    if results.vehicle_rows:
        parts += ["## Vehicle-scale (KITTI-like, simulated)", "",
                  f"{cfg.vehicle_frames} frames of a {cfg.vehicle_sensor} on a simulated street, "
                  f"{', '.join(cfg.vehicle_odometries)} odometry, keyframes every "
                  f"{cfg.vehicle_pipeline.keyframes.min_translation_m} m, "
                  f"window K={cfg.vehicle_pipeline.window.size}, map voxel {cfg.vehicle_pipeline.map.voxel_size_m} m. "
                  "ATE without alignment; RPE at a delta of 1 keyframe.", "",
                  vehicle_table_markdown(results), ""]
    return "\n".join(parts)


def plot_fscore_bars(results: BenchmarkResults, path: str | os.PathLike[str]) -> None:
    """Grouped bar chart of mean F-score@1%: one panel per sensor, groups = preprocessing."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from dsmnet_ros.io.atomic import atomic_path

    summary = summarize(results.object_rows)
    cfg = results.config
    fig, axes = plt.subplots(1, len(cfg.sensors), figsize=(5.0 * len(cfg.sensors), 3.6), squeeze=False)
    width = 0.8 / max(len(cfg.methods), 1)
    for ax, sensor in zip(axes[0], cfg.sensors):
        x = np.arange(len(cfg.odometries))
        for j, method in enumerate(cfg.methods):
            values = [summary.get((sensor, o, method), {}).get("fscore", float("nan")) for o in cfg.odometries]
            heights = [v if np.isfinite(v) else 0.0 for v in values]
            bars = ax.bar(x + (j - (len(cfg.methods) - 1) / 2) * width, heights, width, label=method)
            for bar, v in zip(bars, values):
                if not np.isfinite(v):
                    ax.text(bar.get_x() + bar.get_width() / 2, 0.01, "pending", rotation=90, ha="center",
                            va="bottom", fontsize=7)
        ax.set_xticks(x, cfg.odometries)
        ax.set_title(f"{sensor}: F-score@1% (mean over objects)")
        ax.set_ylim(0, 1.18)
        ax.set_xlabel("preprocessing (odometry)")
        ax.grid(axis="y", alpha=0.3)
    axes[0][0].set_ylabel("F-score@1%")
    axes[0][-1].legend(title="post-processing", fontsize=8, title_fontsize=8, ncol=len(cfg.methods),
                       loc="upper center")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)


def rows_as_dicts(rows: Sequence[Row]) -> list[dict[str, Any]]:
    return [dataclasses.asdict(r) for r in rows]
