"""The refiner core: the one ROS-free entry point of the node and of the offline tools.

Usage (the node's worker thread and ``dsmnet refine-bag`` do exactly this)::

    from dsmnet_ros.config import RefinerConfig, load_config
    from dsmnet_ros.pipeline.core import RefinerCore

    core = RefinerCore(load_config("config/refiner.yaml"))   # or RefinerCore(RefinerConfig())
    for each message in stamp order:
        outputs = core.add_odometry(stamp_ns, T_odom_sensor)            # (4, 4) float64
        outputs = core.add_cloud(stamp_ns, points, point_times_s=None,  # (N, 3) float32
                                 frame="sensor")                        # or "odom"
        for out in outputs: ...                                         # WindowOutput
    outputs = core.flush()                 # end of input: pending clouds, last partial window
    stamps_ns, T_map_sensor = core.trajectory()   # (N,), (N, 4, 4): refined keyframe poses
    points_map = core.map_points()                # (M, 3) float32 voxel-fused global map
    core.T_map_odom                               # (4, 4) current correction
    core.correct(T_odom_sensor)                   # T_map_odom @ T_odom_sensor
    core.counters                                 # frames in, keyframes, windows, drops by reason
    core.reset()                                  # forget everything (a bag loop does it too)

Data flow: a cloud waits (bounded) until odometry reaches its stamp, takes the interpolated pose
(:mod:`~dsmnet_ros.pipeline.sync`), is optionally deskewed with its per-point times, is turned
into the sensor frame if it came in the odom frame, and becomes a keyframe when the selector
says so. Every ``stride`` keyframes a window of the last K goes to the backend
(:func:`~dsmnet_ros.pipeline.backend.make_backend`); its refined poses replace the keyframes'
``T_map_sensor``, its cloud is fused into the :class:`~dsmnet_ros.pipeline.map_fusion.VoxelMap`,
and the newest keyframe's correction becomes ``T_map_odom``. New keyframes start from
``T_map_odom @ T_odom_sensor``.

Determinism: no randomness, no wall-clock dependence in the results, and a cloud's pose depends
only on the odometry around its stamp, so the same messages give the same outputs whether clouds
and odometry are interleaved by a bag reader or by DDS. Bad input never raises: it is dropped,
counted in ``counters.drops[reason]`` and reported by :meth:`drain_events`.

Drop reasons: ``malformed`` (not (N, 3) numbers), ``empty`` (fewer than ``MIN_POINTS`` finite
points in range), ``no_odom``, ``odom_gap``, ``out_of_order`` (older than the newest stamp of its
stream, by less than ``sync.time_jump_back_s``), ``pending_overflow`` (waited for odometry while
``sync.max_pending_clouds`` newer clouds arrived), ``backend_error`` (keyframes kept their priors).
``queue_full`` is the node's. A stamp more than ``sync.time_jump_back_s`` behind the newest one
resets the state (``counters.resets``) and is then processed.
"""
from __future__ import annotations

import collections
import time
from dataclasses import dataclass, field

import numpy as np

from dsmnet_ros.config import RefinerConfig
from dsmnet_ros.geometry.se3 import invert, orthonormalize, transform_points
from dsmnet_ros.pipeline.backend import Backend, Window, make_backend
from dsmnet_ros.pipeline.keyframes import Keyframe, KeyframeSelector, preprocess_cloud
from dsmnet_ros.pipeline.profiles import ProfileChoice, ProfileHook
from dsmnet_ros.pipeline.map_fusion import VoxelMap
from dsmnet_ros.pipeline.stream_time import StreamClock
from dsmnet_ros.pipeline.sync import OdometryBuffer
from dsmnet_ros.pipeline.window import SlidingWindow

#: a cloud with fewer finite, in-range points than this is dropped as 'empty'
MIN_POINTS = 10
#: per-point times are grouped into this many bins for deskewing (one interpolated pose per bin)
DESKEW_BINS = 32
DROP_REASONS = ("malformed", "empty", "no_odom", "odom_gap", "out_of_order", "pending_overflow",
                "backend_error", "queue_full", "bad_stamp", "transport_gap")


@dataclass
class Counters:
    """Running counts (never reset by :meth:`RefinerCore.reset`, so drops stay visible)."""

    frames_in: int = 0
    odom_in: int = 0
    keyframes: int = 0
    windows: int = 0
    resets: int = 0
    clouds_with_nan: int = 0
    deskewed: int = 0
    drops: dict[str, int] = field(default_factory=lambda: {r: 0 for r in DROP_REASONS})

    @property
    def dropped(self) -> int:
        return sum(self.drops.values())

    def copy(self) -> Counters:
        return Counters(self.frames_in, self.odom_in, self.keyframes, self.windows, self.resets,
                        self.clouds_with_nan, self.deskewed, dict(self.drops))


@dataclass
class WindowOutput:
    """One refined window.

    Attributes:
        index: window number since the last reset.
        stamps_ns: (K,) int64 keyframe stamps.
        T_map_sensor: (K, 4, 4) float64 refined keyframe poses.
        points_map: (M, 3) float32 refined window cloud in the map frame.
        T_map_odom: (4, 4) float64 correction after this window.
        process_s: wall time of backend + fusion (diagnostic only, never used in results).
        backend_info: the backend's ``WindowResult.info``.
    """

    index: int
    stamps_ns: np.ndarray
    T_map_sensor: np.ndarray
    points_map: np.ndarray
    T_map_odom: np.ndarray
    process_s: float
    backend_info: dict = field(default_factory=dict)

    @property
    def stamp_ns(self) -> int:
        """Stamp of the newest keyframe (the stamp the node publishes the window with)."""
        return int(self.stamps_ns[-1])


@dataclass
class _PendingCloud:
    stamp_ns: int
    points: np.ndarray
    point_times_s: np.ndarray | None
    frame: str


class RefinerCore:
    """Stamped clouds and odometry in, refined keyframe poses, window clouds and map out."""

    def __init__(self, config: RefinerConfig | None = None, backend: Backend | None = None) -> None:
        # profile (issue 16, pipeline/profiles.py): a named one applies now, 'auto' on the first cloud
        self._profiles = ProfileHook()
        self._backend_given = backend is not None
        self.config = self._profiles.resolve((config or RefinerConfig()).validate())
        self.backend = backend or make_backend(self.config.backend.name, self.config.backend.options_for())
        self.counters = Counters()
        # stamp rules per stream (pipeline.stream_time); the period estimates survive resets
        jump_ns = int(self.config.sync.time_jump_back_s * 1e9)
        self._stream_clocks = {"cloud": StreamClock(jump_ns), "odometry": StreamClock(jump_ns)}
        self._events: collections.deque[tuple[str, str]] = collections.deque(maxlen=1000)
        self._build_state()

    # ---- state -------------------------------------------------------------------------------
    def _build_state(self) -> None:
        c = self.config
        self.odometry = OdometryBuffer(
            tolerance_ns=int(c.sync.tolerance_s * 1e9), max_gap_ns=int(c.sync.max_gap_s * 1e9),
            history_ns=int(c.sync.odom_history_s * 1e9))
        self.selector = KeyframeSelector(c.keyframes)
        self.window = SlidingWindow(c.window)
        self.map = VoxelMap(c.map.voxel_size_m, c.map.max_voxels)
        self._pending: collections.deque[_PendingCloud] = collections.deque()
        self._traj_stamps: list[int] = []
        self._traj_poses: list[np.ndarray] = []
        self._traj_index: dict[int, int] = {}
        self._T_map_odom = np.eye(4)
        self._newest_cloud_ns: int | None = None
        self._newest_odom_ns: int | None = None
        self._window_index = 0

    def reset(self, reason: str = "request") -> None:
        """Forget odometry, keyframes, trajectory, map and correction (counters are kept)."""
        self.counters.resets += 1
        self._event("reset", f"state reset ({reason})")
        self.backend.reset()
        self._build_state()

    def set_config(self, config: RefinerConfig) -> None:
        """Apply a new (validated) config; the backend is rebuilt when its name or options
        changed, and the state resets when the window, sync or map geometry changed."""
        config = self._profiles.resolve(config.validate())  # the profile in force, under the user's values
        old = self.config
        new_options = config.backend.options_for()
        if config.backend.name != old.backend.name or new_options != old.backend.options_for():
            self.backend = make_backend(config.backend.name, new_options)
        structural = (config.window != old.window or config.sync != old.sync or config.map != old.map)
        self.config = config
        if structural:
            self.reset("config change")
        else:
            self.selector.config = config.keyframes
            self.window.config = config.window

    # ---- inputs ------------------------------------------------------------------------------
    def add_odometry(self, stamp_ns: int, T_odom_sensor: np.ndarray) -> list[WindowOutput]:
        """Add one odometry pose (4, 4) float64 at ``stamp_ns``; returns the windows it completed."""
        self.counters.odom_in += 1
        stamp_ns = int(stamp_ns)
        T = np.asarray(T_odom_sensor, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            self._drop("malformed", f"odometry at {stamp_ns} ns is not a finite 4x4 pose")
            return []
        if not self._check_time(stamp_ns, self._newest_odom_ns, "odometry"):
            return []
        self._newest_odom_ns = stamp_ns
        self.odometry.add(stamp_ns, T)
        return self._resolve_pending(final=False)

    def add_cloud(self, stamp_ns: int, points: np.ndarray, *, point_times_s: np.ndarray | None = None,
                  frame: str = "sensor") -> list[WindowOutput]:
        """Add one cloud: ``points`` (N, 3) in the sensor frame at ``stamp_ns`` (``frame='sensor'``)
        or in the odom frame (``frame='odom'``); ``point_times_s`` (N,) seconds relative to
        ``stamp_ns`` enable deskewing when ``input.deskew`` is set. Returns completed windows."""
        self.counters.frames_in += 1
        stamp_ns = int(stamp_ns)
        try:
            points = np.asarray(points, dtype=np.float32)
        except (TypeError, ValueError):
            self._drop("malformed", f"cloud at {stamp_ns} ns: points are not numbers")
            return []
        if points.ndim != 2 or points.shape[1] != 3:
            self._drop("malformed", f"cloud at {stamp_ns} ns: points shape {points.shape}, expected (N, 3)")
            return []
        if frame not in ("sensor", "odom"):
            self._drop("malformed", f"cloud at {stamp_ns} ns: frame={frame!r}, expected 'sensor' or 'odom'")
            return []
        if point_times_s is not None:
            point_times_s = np.asarray(point_times_s, dtype=np.float64)
            if point_times_s.shape != (len(points),):
                self._event("malformed", f"cloud at {stamp_ns} ns: point times shape "
                            f"{point_times_s.shape} != ({len(points)},); not deskewed")
                point_times_s = None
        finite = np.all(np.isfinite(points), axis=1)
        if not finite.all():
            self.counters.clouds_with_nan += 1
            self._event("nan", f"cloud at {stamp_ns} ns: {int((~finite).sum())} non-finite points removed")
            points = points[finite]
            if point_times_s is not None:
                point_times_s = point_times_s[finite]
        if point_times_s is not None and not np.all(np.isfinite(point_times_s)):
            point_times_s = None
        if len(points) < MIN_POINTS:
            self._drop("empty", f"cloud at {stamp_ns} ns has {len(points)} finite points")
            return []
        if not self._check_time(stamp_ns, self._newest_cloud_ns, "cloud"):
            return []
        self._newest_cloud_ns = stamp_ns
        self._pending.append(_PendingCloud(stamp_ns, points, point_times_s, frame))
        outputs = []
        while len(self._pending) > self.config.sync.max_pending_clouds:
            old = self._pending.popleft()
            self._drop("pending_overflow", f"cloud at {old.stamp_ns} ns never got odometry "
                       f"(newest odometry {self.odometry.newest_ns})")
        outputs += self._resolve_pending(final=False)
        return outputs

    def flush(self) -> list[WindowOutput]:
        """End of input: resolve waiting clouds by tolerance and run the last partial window."""
        outputs = self._resolve_pending(final=True)
        keyframes = self.window.flush()
        if keyframes is not None:
            outputs.append(self._run_window(keyframes))
        return outputs

    # ---- outputs -----------------------------------------------------------------------------
    @property
    def T_map_odom(self) -> np.ndarray:
        """(4, 4) float64 current correction: refined T_map_sensor @ inverse(T_odom_sensor)."""
        return self._T_map_odom.copy()

    def correct(self, T_odom_sensor: np.ndarray) -> np.ndarray:
        """An odometry pose moved into the map frame: ``T_map_odom @ T_odom_sensor``."""
        return self._T_map_odom @ np.asarray(T_odom_sensor, dtype=np.float64)

    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """Keyframe stamps (N,) int64 and refined ``T_map_sensor`` (N, 4, 4) since the last reset."""
        stamps = np.array(self._traj_stamps, dtype=np.int64)
        poses = np.array(self._traj_poses, dtype=np.float64).reshape(-1, 4, 4)
        return stamps, poses

    def map_points(self) -> np.ndarray:
        """(M, 3) float32 voxel-fused global map in the map frame."""
        return self.map.points()

    @property
    def profile_choice(self) -> ProfileChoice | None:
        """The profile in force and why (None while 'auto' has seen no cloud)."""
        return self._profiles.choice

    @property
    def pending_clouds(self) -> int:
        return len(self._pending)

    def drain_events(self) -> list[tuple[str, str]]:
        """(kind, message) of drops, resets and warnings since the last call, oldest first."""
        events = list(self._events)
        self._events.clear()
        return events

    # ---- internals ---------------------------------------------------------------------------
    def _event(self, kind: str, message: str) -> None:
        self._events.append((kind, message))

    def _drop(self, reason: str, message: str) -> None:
        self.counters.drops[reason] = self.counters.drops.get(reason, 0) + 1
        self._event(reason, message)

    def _check_time(self, stamp_ns: int, newest_ns: int | None, what: str) -> bool:
        """False when the message is dropped (stamp 0 or out of order); counts transport gaps;
        resets on a loop (a jump back by more than a few periods or ``sync.time_jump_back_s``,
        or to the stream's start), then True. See :mod:`dsmnet_ros.pipeline.stream_time`."""
        clock = self._stream_clocks[what]
        clock.jump_back_ns = int(self.config.sync.time_jump_back_s * 1e9)
        verdict = clock.judge(stamp_ns, newest_ns, use_own_newest=False)
        if verdict.kind == "bad_stamp":
            self._drop("bad_stamp", f"{what} with stamp {stamp_ns} ns (unset or negative) dropped")
            return False
        if verdict.kind == "out_of_order":
            self._drop("out_of_order", f"{what} at {stamp_ns} ns is {verdict.behind_ns / 1e9:.3f} s "
                       "behind the newest")
            return False
        if verdict.kind == "loop":
            self.reset(f"{what} time jumped back {verdict.behind_ns / 1e9:.3f} s: a loop")
        elif verdict.missing:
            self.counters.drops["transport_gap"] += verdict.missing
            self._event("transport_gap", f"{what} stream: about {verdict.missing} message(s) lost in "
                        f"transport before {stamp_ns} ns (a {(stamp_ns - newest_ns) / 1e9:.3f} s step, "
                        f"period {verdict.period_ns / 1e6:.1f} ms)")
        return True

    def _resolve_pending(self, *, final: bool) -> list[WindowOutput]:
        outputs: list[WindowOutput] = []
        while self._pending:
            cloud = self._pending[0]
            sweep_end_ns = cloud.stamp_ns
            if self.config.input.deskew and cloud.point_times_s is not None and len(cloud.point_times_s):
                sweep_end_ns = cloud.stamp_ns + int(max(cloud.point_times_s.max(), 0.0) * 1e9)
            newest = self.odometry.newest_ns
            if not final and (newest is None or newest < sweep_end_ns):
                break  # wait for odometry to reach the cloud (FIFO keeps the stream order)
            self._pending.popleft()
            lookup = self.odometry.lookup(cloud.stamp_ns, final=final)
            if lookup.status != "ok":
                reason = "odom_gap" if lookup.status == "odom_gap" else "no_odom"
                self._drop(reason, f"cloud at {cloud.stamp_ns} ns: {reason.replace('_', ' ')} "
                           f"(odometry {self._odom_span()})")
                continue
            output = self._process(cloud, lookup.T_odom_sensor)
            if output is not None:
                outputs.append(output)
        return outputs

    def _odom_span(self) -> str:
        if not len(self.odometry):
            return "none"
        return f"up to {self.odometry.newest_ns} ns"

    def _deskew(self, cloud: _PendingCloud, T_odom_sensor: np.ndarray, points_sensor: np.ndarray) -> np.ndarray:
        """Move each point into the sensor frame at the cloud stamp using its own time's pose."""
        times = cloud.point_times_s
        lo, hi = float(times.min()), float(times.max())
        if hi - lo <= 0:
            return points_sensor
        edges = np.linspace(lo, hi, DESKEW_BINS + 1)
        bins = np.clip(np.searchsorted(edges, times, side="right") - 1, 0, DESKEW_BINS - 1)
        centers_ns = cloud.stamp_ns + np.round(0.5 * (edges[:-1] + edges[1:]) * 1e9).astype(np.int64)
        poses = self.odometry.lookup_many(centers_ns)
        if poses is None:
            self._event("deskew", f"cloud at {cloud.stamp_ns} ns: odometry does not cover its sweep; not deskewed")
            return points_sensor
        T_sensor_odom = invert(T_odom_sensor)
        out = np.empty_like(points_sensor)
        for b in range(DESKEW_BINS):
            members = bins == b
            if members.any():
                out[members] = transform_points(T_sensor_odom @ poses[b], points_sensor[members])
        self.counters.deskewed += 1
        return out

    def _process(self, cloud: _PendingCloud, T_odom_sensor: np.ndarray) -> WindowOutput | None:
        points = cloud.points
        if cloud.frame == "odom":
            points = transform_points(invert(T_odom_sensor), points.astype(np.float64)).astype(np.float32)
        elif self.config.input.deskew and cloud.point_times_s is not None:
            points = self._deskew(cloud, T_odom_sensor, points)
        # ---- profile hook (issue 16): the auto choice on the first cloud, settings warnings ----
        chosen = self._profiles.observe(self.config, points, T_odom_sensor, self.counters.keyframes)
        for kind, message in self._profiles.drain_events():
            self._event(kind, message)
        if chosen is not None:
            self._apply_chosen_profile(chosen)
        # ---- end of the profile hook ----
        if not self.selector.is_keyframe(cloud.stamp_ns, T_odom_sensor):
            return None
        points_sensor = preprocess_cloud(points, self.config.input, self.config.keyframes)
        if len(points_sensor) < MIN_POINTS:
            self._drop("empty", f"cloud at {cloud.stamp_ns} ns has {len(points_sensor)} points in range")
            return None
        self.selector.accept(cloud.stamp_ns, T_odom_sensor)
        keyframe = Keyframe(cloud.stamp_ns, points_sensor, T_odom_sensor.copy(),
                            self._T_map_odom @ T_odom_sensor)
        self.counters.keyframes += 1
        self._traj_index[keyframe.stamp_ns] = len(self._traj_stamps)
        self._traj_stamps.append(keyframe.stamp_ns)
        self._traj_poses.append(keyframe.T_map_sensor.copy())
        keyframes = self.window.push(keyframe)
        if keyframes is None:
            return None
        return self._run_window(keyframes)

    def _apply_chosen_profile(self, config: RefinerConfig) -> None:
        """Switch to the config 'auto' chose on the first cloud (issue 16). No keyframe exists
        yet, so the state is rebuilt from the new config, keeping the odometry and the inputs."""
        kept = (self.odometry, self._pending, self._newest_cloud_ns, self._newest_odom_ns)
        self.config = config
        if not self._backend_given:
            self.backend = make_backend(config.backend.name, config.backend.options_for())
        self._build_state()
        self.odometry, self._pending, self._newest_cloud_ns, self._newest_odom_ns = kept

    def _run_window(self, keyframes: list[Keyframe]) -> WindowOutput:
        t0 = time.perf_counter()
        n_fixed = 0
        while n_fixed < len(keyframes) and keyframes[n_fixed].refined:
            n_fixed += 1
        window = Window(
            stamps_ns=np.array([k.stamp_ns for k in keyframes], dtype=np.int64),
            points_sensor=[k.points_sensor for k in keyframes],
            T_world_sensor=np.stack([k.T_map_sensor for k in keyframes]),
            index=self._window_index, n_fixed=n_fixed)
        info: dict = {}
        try:
            result = self.backend.refine(window)
            T_map_sensor = np.asarray(result.T_world_sensor, dtype=np.float64)
            points_map = np.asarray(result.points_world, dtype=np.float32)
            if T_map_sensor.shape != window.T_world_sensor.shape or not np.all(np.isfinite(T_map_sensor)):
                raise ValueError(f"poses of shape {T_map_sensor.shape} or not finite")
            if points_map.ndim != 2 or points_map.shape[1] != 3:
                raise ValueError(f"points_world of shape {points_map.shape}")
            points_map = points_map[np.all(np.isfinite(points_map), axis=1)]
            info = dict(result.info)
        except Exception as err:  # noqa: BLE001 - a failing backend must never stop the pipeline
            self._drop("backend_error", f"window {self._window_index}: backend "
                       f"{self.backend.name!r} failed ({type(err).__name__}: {err}); priors kept")
            T_map_sensor = window.T_world_sensor.copy()
            points_map = np.concatenate([transform_points(T, p) for T, p in
                                         zip(T_map_sensor, window.points_sensor)]).astype(np.float32)
        T_map_sensor = np.stack([orthonormalize(T) for T in T_map_sensor])
        for k, T in zip(keyframes, T_map_sensor):
            k.T_map_sensor = T.copy()
            k.refined = True
            self._traj_poses[self._traj_index[k.stamp_ns]] = T.copy()
        newest = keyframes[-1]
        self._T_map_odom = orthonormalize(newest.T_map_sensor @ invert(newest.T_odom_sensor))
        self.map.insert(points_map)
        self.counters.windows += 1
        output = WindowOutput(
            index=self._window_index, stamps_ns=window.stamps_ns.copy(), T_map_sensor=T_map_sensor.copy(),
            points_map=points_map, T_map_odom=self._T_map_odom.copy(),
            process_s=time.perf_counter() - t0, backend_info=info)
        self._window_index += 1
        return output
