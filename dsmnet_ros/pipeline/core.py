"""The refiner core behind :class:`~dsmnet_ros.pipeline.session.RefinerSession` (which the node,
refine-bag and the benchmark drive: it adds the frame rule, the deskew policy and the
transports' drops to this).

Usage (what the session does for every record)::

    from dsmnet_ros.config import RefinerConfig, load_config
    from dsmnet_ros.pipeline.core import RefinerCore

    core = RefinerCore(load_config("config/refiner.yaml"))   # or RefinerCore(RefinerConfig())
    for each message in stamp order:
        outputs = core.add_odometry(stamp_ns, T_odom_sensor,            # (4, 4) float64
                                    covariance=None)                    # or the (6, 6) ROS one
        outputs = core.add_cloud(stamp_ns, points, point_times_s=None,  # (N, 3) float32
                                 frame="sensor")                        # or "odom"
        for out in outputs: ...                                         # WindowOutput
    outputs = core.flush()                 # end of input: pending clouds, last partial window
    stamps_ns, T_map_sensor = core.trajectory()   # (N,), (N, 4, 4): optimised keyframe poses
    points_map = core.map_points()                # (M, 3) float32: keyframes under those poses
    core.surface_points()                         # (S, 3) float32: the backends' window surfaces
    core.T_map_odom                               # (4, 4) current correction
    core.correct(T_odom_sensor)                   # T_map_odom @ T_odom_sensor
    core.counters                                 # frames, keyframes, windows, drops, graph counts
    core.reset()                                  # forget everything (a bag loop does it too)

Data flow: a cloud waits (bounded) until odometry reaches its stamp, takes the interpolated pose
(:mod:`~dsmnet_ros.pipeline.sync`), is optionally deskewed with its per-point times, is turned
into the sensor frame if it came in the odom frame, and becomes a keyframe when the selector
says so. Each keyframe is a variable of the pose graph (:mod:`~dsmnet_ros.pipeline.graph`),
linked to the one before by the odometry and softly anchored to its input pose; its cloud is
stored in the :class:`~dsmnet_ros.pipeline.keyframe_map.KeyframeMap`. Every ``stride``
keyframes a window of the last K goes to the backend
(:func:`~dsmnet_ros.pipeline.backend.make_backend`) with the graph's estimates as priors; its
refined poses become registration factors (gated, with point-to-plane information,
:mod:`~dsmnet_ros.pipeline.information`), loop closures are searched for the new keyframes
(:mod:`~dsmnet_ros.pipeline.loops`), iSAM2 updates every keyframe's pose, the map re-fuses the
keyframes that moved, and the newest keyframe's correction becomes ``T_map_odom``. The window's
backend output is fused into the surface map. See docs/NODE.md, "The pose graph".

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
import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np

from dsmnet_ros.config import RefinerConfig
from dsmnet_ros.geometry.se3 import invert, orthonormalize, rotation_angle_deg, transform_points
from dsmnet_ros.pipeline import stream_time
from dsmnet_ros.pipeline.backend import Backend, Window, make_backend
from dsmnet_ros.pipeline.graph import GraphStats, PoseGraph, odometry_sigmas
from dsmnet_ros.pipeline.information import align, prepare_target
from dsmnet_ros.pipeline.keyframe_map import KeyframeMap
from dsmnet_ros.pipeline.keyframes import Keyframe, KeyframeSelector, preprocess_cloud
from dsmnet_ros.pipeline.loops import LoopDetector
from dsmnet_ros.pipeline.profiles import ProfileChoice, ProfileHook
from dsmnet_ros.pipeline.stream_time import StreamClock
from dsmnet_ros.pipeline.sync import OdometryBuffer
from dsmnet_ros.pipeline.window import SlidingWindow

#: a cloud with fewer finite, in-range points than this is dropped as 'empty'
MIN_POINTS = 10
#: per-point times are grouped into this many bins for deskewing (one interpolated pose per bin)
DESKEW_BINS = 32
#: odometry this far from its frame's origin (a UTM, ECEF or similar frame) is refined in a local
#: frame centred near the first pose: GICP's voxel grids, the voxel maps' keys (+-105 km at
#: 0.1 m, +-4 km at 4 mm) and float32 points cannot hold such coordinates. The origin is on a
#: LOCAL_ORIGIN_GRID_M grid; every output (trajectory, correction, map, windows) is moved back.
LOCAL_ORIGIN_BEYOND_M = 1000.0
LOCAL_ORIGIN_GRID_M = 1000.0
#: points of the target a keyframe's inliers are counted against, for the re-localisation test
RELOCATE_TARGET_POINTS = 20000
#: with the motion choosing a glitch's return, the scan at the returned pose need fit only this
#: fraction of its inliers at the estimate (along a corridor's axis both fit alike)
RETURN_MIN_FACTOR = 0.9
#: a glitch's dropped input is held by the motion across it, with this many times the odometry
#: sigmas of the step across (the interpolation by time is a guess, the scan decides within it)
GLITCH_SIGMA_FACTOR = 3.0
#: the least deviation of a keyframe's input from the motion before it that may be a glitch: a
#: walker's heading sways by a degree or so between keyframes (train corridors: 1.0-1.1 deg)
GLITCH_MIN_M = 0.2
GLITCH_MIN_DEG = 3.0
DROP_REASONS = ("malformed", "empty", "no_odom", "odom_gap", "out_of_order", "pending_overflow",
                "backend_error", "queue_full", "bad_stamp", "transport_gap", "frame")


#: an odometry pose whose 3x3 block is further than this from orthonormal is malformed
ROTATION_TOLERANCE = 1e-3
#: dropped-message stamps kept per stream for the transport-gap count (RefinerCore.note_skipped)
MAX_SKIPPED_NOTES = 1000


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
    #: registration factors the quality gate refused (the keyframe kept its odometry constraint)
    gate_rejected: int = 0
    registration_factors: int = 0
    loop_closures: int = 0
    loops_rejected: int = 0
    refused_keyframes: int = 0
    #: keyframes re-localised after a jump or a stall of the input (graph.relocate)
    relocations: int = 0
    #: keyframes whose input was a glitch (out and back within one keyframe), dropped for the motion
    #: across it
    glitches_dropped: int = 0
    #: times loop closures refuted an input taken for drift-free (graph.anchor_white_refute_*):
    #: its anchors were loosened like a drifting input's
    drift_refuted: int = 0
    #: loop attempts skipped after an agreed loop on the same stretch (graph.loop_agreed_skip_keyframes)
    loops_skipped: int = 0
    #: windows that left moved keyframes for later because the worker was behind
    #: (graph.refuse_max_keyframes_behind), and keyframes re-fused later, when it was idle
    refuse_deferred_windows: int = 0
    refused_when_idle: int = 0

    @property
    def dropped(self) -> int:
        return sum(self.drops.values())

    def copy(self) -> Counters:
        # every field by name (a positional copy silently shifted them when a field was added)
        return dataclasses.replace(self, drops=dict(self.drops))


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
        self._newest_before_loop: dict[str, int | None] = {}
        # stamps a transport dropped on purpose (the node's full queue), per stream: the gap
        # each leaves is not a message lost in transport (note_skipped)
        self._skipped_ns: dict[str, list[int]] = {"cloud": [], "odometry": []}
        self._events: collections.deque[tuple[str, str]] = collections.deque(maxlen=1000)
        #: set by a live transport (the node) while its worker is behind the input: windows then
        #: re-fuse at most graph.refuse_max_keyframes_behind moved keyframes (poses unaffected)
        self.behind = False
        self._build_state()

    # ---- state -------------------------------------------------------------------------------
    def _build_state(self) -> None:
        c = self.config
        self.odometry = OdometryBuffer(
            tolerance_ns=int(c.sync.tolerance_s * 1e9), max_gap_ns=int(c.sync.max_gap_s * 1e9),
            history_ns=int(c.sync.odom_history_s * 1e9))
        self.selector = KeyframeSelector(c.keyframes)
        self.window = SlidingWindow(c.window)
        self.map = KeyframeMap(c.map.voxel_size_m, c.map.max_voxels,
                               refuse_translation_m=c.graph.refuse_translation_m,
                               refuse_rotation_deg=c.graph.refuse_rotation_deg)
        self.graph = PoseGraph(c.graph)
        self._fused_upto = 0  # keyframes 0.._fused_upto-1 are in the map
        self.loops = LoopDetector(c.graph)
        # the backends' window surfaces (PCS, MLS, or the window union): the surface output,
        # beside the raw keyframe map. Each is stored in its window's first keyframe's frame and
        # follows that keyframe's optimised pose, as the map's keyframes do
        self.surface = KeyframeMap(c.map.voxel_size_m, c.map.max_voxels,
                                   refuse_translation_m=c.graph.refuse_translation_m,
                                   refuse_rotation_deg=c.graph.refuse_rotation_deg)
        self._surface_anchors: list[int] = []  # per stored surface: the keyframe it hangs on
        self._odom_covariance: np.ndarray | None = None
        self._pending: collections.deque[_PendingCloud] = collections.deque()
        self._traj_stamps: list[int] = []
        self._T_map_odom = np.eye(4)  # in the local frame (see LOCAL_ORIGIN_BEYOND_M)
        self._origin: np.ndarray | None = None  # the local frame's origin in the odom frame
        self._newest_cloud_ns: int | None = None
        self._newest_odom_ns: int | None = None
        self._window_index = 0
        self._upkeep_deferred = False  # moved keyframes left unfused while behind (catch_up_map)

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
        structural = (config.window != old.window or config.sync != old.sync or config.map != old.map
                      or config.graph != old.graph)
        self.config = config
        if structural:
            self.reset("config change")
        else:
            self.selector.config = config.keyframes
            self.window.config = config.window

    # ---- inputs ------------------------------------------------------------------------------
    def note_skipped(self, what: str, stamp_ns: int) -> None:
        """A ``what`` ('cloud' or 'odometry') message at ``stamp_ns`` that the transport dropped
        and counted itself (the node's full queue, ``queue_full``): the gap it leaves in the
        stream is not counted again as ``transport_gap``. Call before the next message of that
        stream comes in."""
        if what not in self._skipped_ns:
            raise ValueError(f"note_skipped: stream {what!r} must be 'cloud' or 'odometry'")
        self._note(what, stamp_ns)

    def add_odometry(self, stamp_ns: int, T_odom_sensor: np.ndarray, *,
                     covariance: np.ndarray | None = None) -> list[WindowOutput]:
        """Add one odometry pose (4, 4) float64 at ``stamp_ns``; returns the windows it completed.

        ``covariance``: the message's (6, 6) pose covariance in ROS order ``[x y z rx ry rz]``
        (all zeros or None: unset); it sets the odometry factors' sigmas when
        ``graph.odom_covariance`` is 'auto'."""
        self.counters.odom_in += 1
        stamp_ns = int(stamp_ns)
        T = np.asarray(T_odom_sensor, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            self._drop_content("odometry", stamp_ns, "malformed",
                               f"odometry at {stamp_ns} ns is not a finite 4x4 pose")
            return []
        R = T[:3, :3]
        if np.abs(R.T @ R - np.eye(3)).max() > ROTATION_TOLERANCE or np.linalg.det(R) < 0:
            self._drop_content("odometry", stamp_ns, "malformed",
                               f"odometry at {stamp_ns} ns: its 3x3 block is not a rotation")
            return []
        if not self._check_time(stamp_ns, self._newest_odom_ns, "odometry"):
            return []
        self._newest_odom_ns = stamp_ns
        T = self._to_local(T)
        if covariance is not None:
            cov = np.asarray(covariance, dtype=np.float64)
            self._odom_covariance = cov.reshape(6, 6) if cov.size == 36 and np.all(np.isfinite(cov)) else None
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
            self._drop_content("cloud", stamp_ns, "malformed",
                               f"cloud at {stamp_ns} ns: points are not numbers")
            return []
        if points.ndim != 2 or points.shape[1] != 3:
            self._drop_content("cloud", stamp_ns, "malformed",
                               f"cloud at {stamp_ns} ns: points shape {points.shape}, expected (N, 3)")
            return []
        if frame not in ("sensor", "odom"):
            self._drop_content("cloud", stamp_ns, "malformed",
                               f"cloud at {stamp_ns} ns: frame={frame!r}, expected 'sensor' or 'odom'")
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
            self._drop_content("cloud", stamp_ns, "empty",
                               f"cloud at {stamp_ns} ns has {len(points)} finite points")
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
        self.settle_map()
        return outputs

    def catch_up_map(self) -> int:
        """Re-fuse up to ``graph.refuse_max_keyframes`` of the moved keyframes that windows left
        for later while the worker was :attr:`behind`; returns how many (0 when nothing was
        deferred: the map then stays exactly as the windows left it). For an idle worker."""
        if not self._upkeep_deferred or self._fused_upto == 0:
            return 0
        before = self.map.refused
        self.map.update(self.graph.estimates(), upto=self._fused_upto,
                        max_refuse=self.config.graph.refuse_max_keyframes)
        done = self.map.refused - before
        self.counters.refused_keyframes += done
        self.counters.refused_when_idle += done
        if not self.map.pending_refuse:
            self._upkeep_deferred = False
        return done

    def settle_map(self) -> None:
        """Re-fuse every refined keyframe that moved (the per-window budget,
        ``graph.refuse_max_keyframes``, may have left some for later): the map then matches the
        optimised poses exactly. ``flush`` does this; so does a save of the map."""
        if self._fused_upto == 0:
            return
        before = self.map.refused
        estimates = self.graph.estimates()
        self.map.update(estimates, upto=self._fused_upto)
        self.counters.refused_keyframes += self.map.refused - before
        self._upkeep_deferred = False
        if self._surface_anchors:
            self.surface.update(estimates[np.asarray(self._surface_anchors)])

    # ---- outputs -----------------------------------------------------------------------------
    @property
    def T_map_odom(self) -> np.ndarray:
        """(4, 4) float64 current correction: refined T_map_sensor @ inverse(T_odom_sensor)."""
        return self._correction_out(self._T_map_odom)

    def correct(self, T_odom_sensor: np.ndarray) -> np.ndarray:
        """An odometry pose moved into the map frame: ``T_map_odom @ T_odom_sensor``."""
        return self._correction_out(self._T_map_odom) @ np.asarray(T_odom_sensor, dtype=np.float64)

    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """Keyframe stamps (N,) int64 and optimised ``T_map_sensor`` (N, 4, 4) of every keyframe
        since the last reset (keyframes no window has refined yet: their graph prediction)."""
        stamps = np.array(self._traj_stamps, dtype=np.int64)
        poses = self.graph.estimates().reshape(-1, 4, 4)
        return stamps, self._poses_out(poses)

    def map_points(self) -> np.ndarray:
        """(M, 3) float32 global map in the map frame: every refined keyframe's cloud fused once
        under its optimised pose (:class:`~dsmnet_ros.pipeline.keyframe_map.KeyframeMap`)."""
        return self._points_out(self.map.points())

    def surface_points(self) -> np.ndarray:
        """(M, 3) float32 refined surface: every window's backend output (DSMNet's PCS samples,
        MLS-projected points, or the window's union) voxel-fused in the map frame, each carried
        by the optimised pose of its window's first keyframe. New surfaces are fused as windows
        run; those whose keyframe a loop closure moved are re-fused by :meth:`settle_map` (a
        save, the end of input), not per window (a window's surface is several keyframes big)."""
        return self._points_out(self.surface.points())

    def map_counts(self) -> np.ndarray:
        """(M,) int64 points fused into each voxel of :meth:`map_points`."""
        return self.map.counts()

    @property
    def graph_stats(self) -> GraphStats:
        """Factor counts and loop closures of the pose graph since the last reset."""
        return self.graph.stats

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

    # ---- the local frame (LOCAL_ORIGIN_BEYOND_M) --------------------------------------------------
    def _to_local(self, T_odom_sensor: np.ndarray) -> np.ndarray:
        """An input pose in the local frame; the first pose after a reset sets its origin."""
        if self._origin is None:
            t = T_odom_sensor[:3, 3]
            far = float(np.max(np.abs(t))) > LOCAL_ORIGIN_BEYOND_M
            self._origin = np.round(t / LOCAL_ORIGIN_GRID_M) * LOCAL_ORIGIN_GRID_M if far else np.zeros(3)
            if far:
                self._event("origin", f"odometry {np.round(t, 1).tolist()} m from its frame's origin: refined "
                            f"in a local frame at {self._origin.tolist()} m; outputs are moved back (the "
                            "map's float32 points are coarser that far out)")
        if not self._origin.any():
            return T_odom_sensor
        T = T_odom_sensor.copy()
        T[:3, 3] -= self._origin
        return T

    def _shift(self) -> np.ndarray | None:
        """The local frame's origin, or None when it is the odom frame's own."""
        return None if self._origin is None or not self._origin.any() else self._origin

    def _poses_out(self, poses: np.ndarray) -> np.ndarray:
        origin = self._shift()
        if origin is None:
            return poses
        poses = np.array(poses, dtype=np.float64, copy=True)
        poses[..., :3, 3] += origin
        return poses

    def _points_out(self, points: np.ndarray) -> np.ndarray:
        origin = self._shift()
        if origin is None:
            return points
        return (np.asarray(points, dtype=np.float64) + origin).astype(np.float32)

    def _correction_out(self, T_local: np.ndarray) -> np.ndarray:
        """A local-frame map<-odom correction as the odom frame sees it: S T S^-1."""
        origin = self._shift()
        if origin is None:
            return T_local.copy()
        T = T_local.copy()
        T[:3, 3] = T_local[:3, 3] + origin - T_local[:3, :3] @ origin
        return T

    # ---- internals ---------------------------------------------------------------------------
    def _event(self, kind: str, message: str) -> None:
        self._events.append((kind, message))

    def _drop(self, reason: str, message: str) -> None:
        self.counters.drops[reason] = self.counters.drops.get(reason, 0) + 1
        self._event(reason, message)

    def _drop_content(self, what: str, stamp_ns: int, reason: str, message: str) -> None:
        """Drop a message for what it holds (malformed, empty), before its stamp is judged: its
        stamp is noted, so the gap it leaves in the stream is not also a transport gap."""
        self._drop(reason, message)
        self._note(what, stamp_ns)

    def _note(self, what: str, stamp_ns: int) -> None:
        skipped = self._skipped_ns[what]
        skipped.append(int(stamp_ns))
        if len(skipped) > MAX_SKIPPED_NOTES:  # stamps far ahead of the stream (garbage) never leave
            del skipped[0]

    def _check_time(self, stamp_ns: int, newest_ns: int | None, what: str) -> bool:
        """False when the message is dropped (stamp 0 or out of order); counts transport gaps;
        resets on a loop (a jump back by more than a few periods or ``sync.time_jump_back_s``,
        or to the stream's start), then True. See :mod:`dsmnet_ros.pipeline.stream_time`."""
        clock = self._stream_clocks[what]
        clock.jump_back_ns = int(self.config.sync.time_jump_back_s * 1e9)
        skipped = self._skipped_ns[what]
        # messages the transport dropped and noted (queue_full) are the stream going on: the
        # newest of them before this stamp is where the stream was, so that seconds of them (a
        # worker behind its input) are not a jump ahead; gaps between them are still counted
        seen = sorted({newest_ns, *(s for s in skipped if newest_ns < s < stamp_ns)}) if newest_ns is not None else []
        if seen:
            newest_ns = seen[-1]
        verdict = clock.judge(stamp_ns, newest_ns, use_own_newest=False)
        if verdict.kind == "ahead":
            self._drop("bad_stamp", f"{what} with stamp {stamp_ns} ns dropped: "
                       f"{(stamp_ns - (newest_ns or 0)) / 1e9:.3f} s ahead of the stream (taken as a "
                       "time jump only if the next message follows it)")
            return False
        if verdict.kind == "bad_stamp":
            self._drop("bad_stamp", f"{what} with stamp {stamp_ns} ns (unset or negative) dropped")
            return False
        if verdict.kind == "out_of_order":
            self._drop("out_of_order", f"{what} at {stamp_ns} ns is {verdict.behind_ns / 1e9:.3f} s "
                       "behind the newest")
            return False
        if verdict.kind == "first" and self.counters.resets:
            # after a loop set off by the other stream, a late message of this stream from before
            # the loop is stale: it must not start this stream's new segment (then reset again).
            # Stale: far ahead of the other stream's new pass, or a few periods ahead of it and
            # within the other stream's old pass (not newer than it was before the loop).
            other = "odometry" if what == "cloud" else "cloud"
            other_ns = self._newest_odom_ns if what == "cloud" else self._newest_cloud_ns
            ahead_ns = stamp_ns - other_ns if other_ns is not None else 0
            few_periods_ns = stream_time.LOOP_PERIODS * verdict.period_ns
            other_before_ns = self._newest_before_loop.get(other)
            stale = ahead_ns > clock.jump_back_ns or (
                other_before_ns is not None and verdict.period_ns > 0 and ahead_ns > few_periods_ns
                and stamp_ns <= other_before_ns + few_periods_ns)
            if stale:
                clock.start_ns = clock.newest_ns = None
                self._drop("out_of_order", f"{what} at {stamp_ns} ns is from before the loop "
                           f"({ahead_ns / 1e9:.3f} s ahead of the other stream)")
                return False
        missing = verdict.missing
        if verdict.kind == "ok" and verdict.period_ns > 0:
            period = verdict.period_ns
            missing += sum(max(int(round((b - a) / period)) - 1, 0) for a, b in zip(seen, seen[1:])
                           if b - a > stream_time.GAP_PERIODS * period)
        if skipped:
            skipped[:] = [s for s in skipped if s > stamp_ns] if verdict.kind != "loop" else []
        if verdict.kind == "loop":
            self._newest_before_loop = {"cloud": self._newest_cloud_ns, "odometry": self._newest_odom_ns}
            self.reset(f"{what} time jumped back {verdict.behind_ns / 1e9:.3f} s: a loop")
        elif missing:
            self.counters.drops["transport_gap"] += missing
            self._event("transport_gap", f"{what} stream: about {missing} message(s) lost in "
                        f"transport before {stamp_ns} ns (a {(stamp_ns - (newest_ns or 0)) / 1e9:.3f} s step, "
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
            assert lookup.T_odom_sensor is not None  # status "ok" carries a pose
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
        assert times is not None  # deskew runs only for clouds with point times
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
        if cloud.frame == "odom":  # T_odom_sensor is in the local frame: so must the points be
            local = points.astype(np.float64) - (self._origin if self._origin is not None else 0.0)
            points = transform_points(invert(T_odom_sensor), local).astype(np.float32)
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
        index = self.graph.add_keyframe(T_odom_sensor, self._odom_covariance)
        self.map.add_keyframe(points_sensor)
        self.loops.add_keyframe(self.graph.T_odom(index - 1) if index else None, T_odom_sensor)
        keyframe = Keyframe(cloud.stamp_ns, points_sensor, T_odom_sensor.copy(),
                            self.graph.estimate(index), index=index)
        self.counters.keyframes += 1
        self._traj_stamps.append(keyframe.stamp_ns)
        keyframes = self.window.push(keyframe)
        if keyframes is None:
            return None
        return self._run_window(keyframes)

    def _apply_chosen_profile(self, config: RefinerConfig) -> None:
        """Switch to the config 'auto' chose on the first cloud (issue 16). No keyframe exists
        yet, so the state is rebuilt from the new config, keeping the odometry and the inputs."""
        kept = (self.odometry, self._pending, self._newest_cloud_ns, self._newest_odom_ns, self._origin)
        self.config = config
        if not self._backend_given:
            self.backend = make_backend(config.backend.name, config.backend.options_for())
        self._build_state()
        self.odometry, self._pending, self._newest_cloud_ns, self._newest_odom_ns, self._origin = kept

    def _run_window(self, keyframes: list[Keyframe]) -> WindowOutput:
        """Refine one window with the backend, turn it into graph factors (gated), look for loop
        closures, update iSAM2, and bring the map and ``T_map_odom`` in line with the graph."""
        t0 = time.perf_counter()
        stats_before = (self.graph.stats.registration_factors, self.graph.stats.loop_factors,
                        self.graph.stats.rejected_loops)
        n_fixed = 0
        while n_fixed < len(keyframes) and keyframes[n_fixed].refined:
            n_fixed += 1
        priors = np.stack([self.graph.estimate(k.index) for k in keyframes])
        window = Window(
            stamps_ns=np.array([k.stamp_ns for k in keyframes], dtype=np.int64),
            points_sensor=[k.points_sensor for k in keyframes],
            T_world_sensor=priors.copy(), index=self._window_index, n_fixed=n_fixed)
        info: dict = {}
        refined_ok = True
        try:
            result = self.backend.refine(window)
            T_refined = np.asarray(result.T_world_sensor, dtype=np.float64)
            points_map = np.asarray(result.points_world, dtype=np.float32)
            if T_refined.shape != window.T_world_sensor.shape or not np.all(np.isfinite(T_refined)):
                raise ValueError(f"poses of shape {T_refined.shape} or not finite")
            if points_map.ndim != 2 or points_map.shape[1] != 3:
                raise ValueError(f"points_world of shape {points_map.shape}")
            points_map = points_map[np.all(np.isfinite(points_map), axis=1)]
            info = dict(result.info)
        except Exception as err:  # noqa: BLE001 - a failing backend must never stop the pipeline
            self._drop("backend_error", f"window {self._window_index}: backend "
                       f"{self.backend.name!r} failed ({type(err).__name__}: {err}); priors kept")
            refined_ok = False
            T_refined = priors.copy()
            points_map = np.concatenate([transform_points(T, p) for T, p in
                                         zip(T_refined, window.points_sensor)]).astype(np.float32)
        T_refined = np.stack([orthonormalize(T) for T in T_refined])
        # keyframes whose step got a registration factor with every informed direction kept: the
        # scan and the odometry agreed within what the backend corrects (no jump to look for)
        registered_whole: set[int] = set()
        if refined_ok:
            info["gate"] = self._add_registration_factors(keyframes, priors, T_refined, n_fixed, registered_whole)
        for k in keyframes:
            k.refined = True
        self.graph.update()
        if refined_ok and self.backend.refines_poses:
            self._relocate_jumps(keyframes[n_fixed:], registered_whole)
            self._close_loops(keyframes[n_fixed:])
        estimates = self.graph.estimates()
        before = self.map.refused
        self._fused_upto = keyframes[-1].index + 1
        budget = self.config.graph.refuse_max_keyframes
        behind_budget = self.config.graph.refuse_max_keyframes_behind
        shed = self.behind and (budget == 0 or behind_budget < budget)
        if shed:  # 0 means 'all' for the normal budget, 'none' (-1 to the map) while behind
            budget = behind_budget if behind_budget > 0 else -1
        self.map.update(estimates, upto=self._fused_upto, max_refuse=budget)
        self.counters.refused_keyframes += self.map.refused - before
        if shed and self.map.pending_refuse:
            self._upkeep_deferred = True
            self.counters.refuse_deferred_windows += 1
        stats = self.graph.stats  # this window's factors, added to the counters (which survive resets)
        self.counters.registration_factors += stats.registration_factors - stats_before[0]
        self.counters.loop_closures += stats.loop_factors - stats_before[1]
        self.counters.loops_rejected += stats.rejected_loops - stats_before[2]
        T_map_sensor = estimates[[k.index for k in keyframes]]
        for k, T in zip(keyframes, T_map_sensor):
            k.T_map_sensor = T.copy()
        newest = len(estimates) - 1
        self._T_map_odom = orthonormalize(estimates[newest] @ invert(self.graph.T_odom(newest)))
        # the backend's window surface, carried rigidly onto the graph's pose of the window's anchor
        T_fix = T_map_sensor[0] @ invert(T_refined[0])
        points_map = transform_points(T_fix, points_map.astype(np.float64)).astype(np.float32)
        self.surface.add_keyframe(transform_points(invert(T_map_sensor[0]), points_map.astype(np.float64)))
        self._surface_anchors.append(keyframes[0].index)
        # a window's surface is the union of its K keyframes (several times a keyframe's cloud:
        # 20-30 ms to re-fuse at street scale, measured): while streaming only new surfaces are
        # fused (all moved ones too when the budget is off); settle_map (a save, the end of
        # input) re-fuses the moved ones
        self.surface.update(estimates[np.asarray(self._surface_anchors)],
                            max_refuse=-1 if self.config.graph.refuse_max_keyframes > 0 else 0)
        self.counters.windows += 1
        info["graph_update_s"] = stats.last_update_s
        output = WindowOutput(
            index=self._window_index, stamps_ns=window.stamps_ns.copy(),
            T_map_sensor=self._poses_out(T_map_sensor.copy()),
            points_map=self._points_out(points_map), T_map_odom=self._correction_out(self._T_map_odom),
            process_s=time.perf_counter() - t0, backend_info=info)
        self._window_index += 1
        return output

    def _add_registration_factors(self, keyframes: list[Keyframe], priors: np.ndarray,
                                  T_refined: np.ndarray, n_fixed: int, registered_whole: set[int]) -> dict:
        """One between(x_{j-1}, x_j) factor per newly refined keyframe j of the window, with the
        information of j's point-to-plane alignment to the window's earlier keyframes at its
        refined pose. The quality gate drops the factor when j fits those keyframes worse at the
        refined poses than at the priors (no ground truth needed). Adds to ``registered_whole``
        the keyframes whose factor kept every informed direction of its registration."""
        g = self.config.graph
        accepted = rejected = 0
        if np.allclose(T_refined, priors, rtol=0.0, atol=1e-9):
            return {"accepted": 0, "rejected": 0}  # the backend registered nothing (passthrough, mls)
        for j in range(max(n_fixed, 1), len(keyframes)):
            clouds = [keyframes[i].points_sensor for i in range(j)]
            target_refined = prepare_target(_union(T_refined[:j], clouds))
            if target_refined is None:
                continue
            after = align(keyframes[j].points_sensor, T_refined[j], target_refined,
                          max_distance_m=g.registration_max_distance_m, point_sigma_m=g.registration_point_sigma_m,
                          effective_points=g.registration_effective_points, max_points=g.registration_max_points)
            before = None
            if g.gate:
                same_target = np.allclose(T_refined[:j], priors[:j], rtol=0.0, atol=1e-9)
                target_prior = target_refined if same_target else prepare_target(_union(priors[:j], clouds))
                if target_prior is not None:
                    before = align(keyframes[j].points_sensor, priors[j], target_prior,
                                   max_distance_m=g.registration_max_distance_m, point_sigma_m=1.0,
                                   effective_points=1.0, max_points=g.registration_max_points)
                    worse = (after.residual_m > g.gate_margin * before.residual_m + 1e-9
                             or after.inlier_ratio + 0.05 < before.inlier_ratio)
                    self.graph.note_registration(keyframes[j].index, gated=worse)
                    if worse:
                        rejected += 1
                        self.counters.gate_rejected += 1
                        self._event("gate", f"keyframe {keyframes[j].index}: refined pose fits its window "
                                    f"worse (residual {after.residual_m * 1e3:.1f} mm vs "
                                    f"{before.residual_m * 1e3:.1f} mm at the prior); factor dropped")
                        continue
            if after.matched < 6:
                continue
            T_rel = invert(T_refined[j - 1]) @ T_refined[j]
            if np.allclose(T_rel, invert(priors[j - 1]) @ priors[j], rtol=0.0, atol=1e-9):
                continue  # the backend kept this keyframe's prior step (a rejected registration)
            information = after.information
            whole = True
            if before is not None and g.gate_support_sigma > 0:
                supported, dropped = self._supported_information(keyframes, j, T_refined, T_rel,
                                                                 target_refined, after, information)
                if supported is None:
                    rejected += 1
                    self.counters.gate_rejected += 1
                    continue
                whole = not dropped
                information = supported
            T_rel = self.graph.add_registration(keyframes[j - 1].index, keyframes[j].index, T_rel,
                                                information)
            # start the new keyframe where its registration put it, relative to the window's
            # keyframe before it as the graph has it
            self.graph.set_initial(keyframes[j].index, self.graph.estimate(keyframes[j - 1].index) @ T_rel)
            if whole:
                registered_whole.add(keyframes[j].index)
            accepted += 1
        return {"accepted": accepted, "rejected": rejected}

    def _supported_information(self, keyframes: list[Keyframe], j: int, T_refined: np.ndarray,
                               T_rel: np.ndarray, target, after,
                               information: np.ndarray) -> tuple[np.ndarray | None, bool]:
        """Keep only the directions of a registration the scan supports (``graph.gate_support_*``).

        Along each eigen-direction of the registration's information where the refined step is
        more than ``gate_support_sigma`` odometry sigmas from the odometry's step, the refined
        pose must fit the window better than the same pose moved back to the odometry's value in
        that direction: its residual below ``gate_support_gain`` x the alternative's. Otherwise
        the direction's information is dropped and the odometry keeps it, e.g. a corridor scan
        that slid back onto its own beam rings along the axis (door recesses made the axis look
        measured) while fixing a real rotation error. Returns the information kept (None when
        no direction is left) and whether a direction was dropped."""
        g = self.config.graph
        i_kf, j_kf = keyframes[j - 1].index, keyframes[j].index
        sig = self.graph.odometry_sigmas_of(j_kf)
        if sig is None:
            return information, False
        xi = self.graph.step_tangent(i_kf, j_kf, T_rel)  # measured step, in the odometry step's tangent
        info = 0.5 * (information + information.T)
        w, V = np.linalg.eigh(info)
        informed = w > 1e-6 * max(float(w.max()), 1e-12)
        n_informed = kept = int(informed.sum())
        for k in np.argsort(w):  # weakest directions first: where a wrong basin hides
            if not informed[k]:
                continue
            e = V[:, k]
            along = float(e @ xi)
            sigma_e = 1.0 / np.sqrt(float(e @ (e / sig ** 2)))
            if abs(along) / sigma_e <= g.gate_support_sigma:
                continue
            T_alt = self.graph.step_from_tangent(i_kf, j_kf, xi - along * e)
            alt = align(keyframes[j].points_sensor, T_refined[j - 1] @ T_alt, target,
                        max_distance_m=g.registration_max_distance_m, point_sigma_m=1.0, effective_points=1.0,
                        max_points=g.registration_max_points)
            if after.residual_m <= g.gate_support_gain * alt.residual_m:
                continue
            info = info - w[k] * np.outer(e, e)
            kept -= 1
            self._event("gate", f"keyframe {j_kf}: a registration direction {abs(along) / sigma_e:.1f} "
                        f"odometry sigmas off the odometry, yet its residual ({after.residual_m * 1e3:.1f} mm) "
                        f"is not below {g.gate_support_gain:g} x that at the odometry's value "
                        f"({alt.residual_m * 1e3:.1f} mm); the odometry keeps that direction")
        return (None if kept <= 0 else info), kept < n_informed

    def _relocate_jumps(self, new_keyframes: list[Keyframe], registered_whole: set[int]) -> None:
        """Re-localise the new keyframes whose input pose jumped (``graph.relocate*``).

        A jump or a stall of the odometry stack leaves one keyframe far from where its scan
        fits, beyond what the backend corrects (GICP refuses corrections over
        ``max_correction_m``, or stops in a wrong basin nearby), and the anchors would keep the
        offset for good. Such a keyframe fits the keyframes before its predecessor (at the
        graph's estimates) with far fewer inliers than its predecessor does
        (``relocate_trigger``). It is then registered against the keyframes before it with the
        loop search, from its estimate and from the constant-velocity prediction by time (a
        stall missed the motion of every frame it held). With no inlier floor (``min_inlier_ratio``
        0), a start whose GICP converges is kept as it is: the coarse yaw offsets are tried only
        from a start whose GICP did not converge. The
        result re-localises it (:meth:`PoseGraph.relocate`) when three things agree: its inliers
        are several times those at the estimate (``relocate_min_factor``) and near its
        predecessor's (``relocate_min_fraction``), and it is where the keyframes before it were
        heading (``relocate_velocity_tolerance``): the scan and the motion both say the input is
        what jumped. A keyframe in ``registered_whole`` (its step registered in full) is only
        tested for a bridged jump."""
        g = self.config.graph
        if not g.relocate:
            return
        relocated = False  # a keyframe of this pass was re-localised
        for k in new_keyframes:
            j = k.index
            if j < 3:
                continue
            if relocated:
                # the keyframes after a re-localised one were registered, and their steps judged,
                # against its pose before it moved: a glitch's return looked "registered in full"
                # and then kept the glitch's offset (train corridor glitches: 1.7 m for good)
                registered_whole.discard(j)
            if self._odometry_glitch(j):
                relocated = True
                continue
            # a registration of the step that the gate and the support test let through, yet many
            # spreads off the steps before: the backend bridged the jump itself
            step = self.graph.registered_step(j)
            bridged = step is not None and g.relocate_step_sigma > 0 and step[2] > g.relocate_step_sigma
            # a re-localisation just before: the input may have come back from a glitch
            back = self.graph.return_hypothesis(j)
            if not bridged and back is None and j in registered_whole:
                continue  # registered in full: the scan and the odometry agreed
            # constant velocity, by time: a stall missed the motion of every frame it held
            T_cv = self._predict_from(j - 1, j)
            if T_cv is None:
                continue
            T_prev = self.graph.estimate(j - 1)
            # the motion says it came back: the constant-velocity prediction lies at its pose under
            # the segment from before, not under the glitch's. Along a corridor's axis the scan
            # cannot tell the two apart, and the return would keep the glitch's offset for good
            # (predicted from before the glitch: the glitch's own pose, re-localised where the
            # axis left it free, would carry its error into the prediction)
            T_cv_before = None if back is None else self._predict_from(self.graph.relocations[-1][0], j)
            came_back = (back is not None and T_cv_before is not None
                         and _came_back(T_cv_before, back, self.graph.T_input(j)))
            if not bridged and not came_back and j in registered_whole:
                continue
            if bridged and not came_back:
                assert step is not None  # for the type checker
                T_i_j, information, off_sigma = step
                if self._heading_agrees(T_prev, T_cv, T_prev @ T_i_j) and self._input_left_its_motion(j, T_i_j):
                    offset = self.graph.relocate(j - 1, j, T_i_j, information)
                    self.counters.relocations += 1
                    relocated = True
                    self._event("relocate", f"keyframe {j}: the input jumped by {np.linalg.norm(offset[:3, 3]):.2f} m "
                                f"(the step error of its registration is {off_sigma:.0f} spreads off the "
                                "steps' before); re-localised, the input after it re-based")
                    continue
                if j in registered_whole:
                    continue
            # the estimates this test reads: the keyframe and the submap before it, not all of them
            first = max(0, j - 1 - g.relocate_submap_keyframes)
            estimates = {m: self.graph.estimate(m) for m in range(first, j + 1)}
            # one small target for both: the keyframes before the predecessor
            members = list(range(first, j - 1))
            target = prepare_target(_union(np.array([estimates[m] for m in members]),
                                           [self.map.cloud(m) for m in members], max_points=RELOCATE_TARGET_POINTS))
            if target is None:
                continue
            ratio_j = self._inliers(j, estimates[j], target)
            ratio_i = self._inliers(j - 1, T_prev, target)
            if came_back and back is not None and self._relocate_return(k, back, T_prev, T_cv, target, ratio_i,
                                                                        ratio_j, motion=True):
                relocated = True
                continue
            if ratio_j >= g.relocate_trigger * ratio_i:
                continue
            if (self._relocate_return(k, back, T_prev, T_cv, target, ratio_i, ratio_j) if back is not None
                    else self._relocate_past_glitch(k, target, ratio_i, ratio_j)):
                relocated = True
                continue
            around = range(max(0, j - g.relocate_submap_keyframes), j)
            submap = np.concatenate([transform_points(estimates[m], self.map.cloud(m).astype(np.float64))
                                     for m in around])
            best = None
            for start in (estimates[j], T_cv):
                result = self.loops._register(submap, k.points_sensor.astype(np.float64), start, coarse=True,
                                              min_inlier_ratio=0.0)
                if result is not None and (best is None or result[1] > best[1]):
                    best = result
            if best is None:
                continue
            T_map_j, _, _, information, _ = best
            ratio = self._inliers(j, T_map_j, target)
            agrees = self._heading_agrees(T_prev, T_cv, T_map_j)
            if ratio < max(g.relocate_min_factor * ratio_j, g.relocate_min_fraction * ratio_i) or not agrees:
                self._event("relocate", f"keyframe {j}: inliers {ratio_j:.0%} against the keyframes "
                            f"before it (its predecessor {ratio_i:.0%}); a wide search found {ratio:.0%}"
                            f"{'' if agrees else ' away from where the keyframes before it were heading'}"
                            ", not re-localised")
                continue
            offset = self.graph.relocate(j - 1, j, invert(T_prev) @ T_map_j, information)
            self.counters.relocations += 1
            relocated = True
            self._event("relocate", f"keyframe {j}: the input jumped by {np.linalg.norm(offset[:3, 3]):.2f} m "
                        f"(inliers {ratio_j:.0%} -> {ratio:.0%}, its predecessor {ratio_i:.0%}); "
                        "re-localised, the input after it re-based")

    def _relocate_return(self, k: Keyframe, back: np.ndarray, T_prev: np.ndarray, T_cv: np.ndarray, target,
                         ratio_i: float, ratio_j: float, *, motion: bool = False) -> bool:
        """Re-localise keyframe ``k`` at ``back``, its own input pose under the segment from before
        the latest re-localisation (:meth:`PoseGraph.return_hypothesis`), when that is where its
        scan fits: the input came back from a
        glitch (one keyframe, or a few, far off), and the odometry itself says where. The wide
        search is not needed then, and where a corridor's axis leaves it free, its GICP slides
        and does not converge (train corridor glitches: the return kept the glitch's offset,
        1.7 m). The same inlier and heading tests as the wide search's result; with ``motion``
        (the constant-velocity prediction already chose the return, :func:`_came_back`), the scan
        there need only fit about as well as at the estimate."""
        g = self.config.graph
        j = k.index
        if not self._heading_agrees(T_prev, T_cv, back):
            return False
        a = self._scan_fit(j, back, target)
        factor = RETURN_MIN_FACTOR if motion else g.relocate_min_factor
        if a.inlier_ratio < max(factor * ratio_j, g.relocate_min_fraction * ratio_i):
            return False
        i_spike, j_spike, jump = self.graph.relocations[-1]
        # a glitch of one keyframe: the return is measured from the keyframe before it (the
        # glitch's pose is about to be dropped, and would carry j along wherever it goes), as the
        # input's own step across the glitch (against that keyframe's estimate, it froze in
        # wherever the glitch's re-localisation had pulled the estimate meanwhile: train street#3,
        # 0.28 m)
        one = j_spike == j - 1 and i_spike == j - 2
        i = j - 2 if one else j - 1
        T_i = self.graph.T_input(i) if one else self.graph.estimate(i)
        self.graph.relocate(i, j, invert(T_i) @ back, a.information)
        self.counters.relocations += 1
        self._event("relocate", f"keyframe {j}: the input came back from a glitch of "
                    f"{np.linalg.norm(jump[:3, 3]):.2f} m (inliers {ratio_j:.0%} -> {a.inlier_ratio:.0%} "
                    f"at its own pose from before the glitch, its predecessor {ratio_i:.0%}); re-localised there")
        if one:
            # its own re-localisation held the glitch, where its scan leaves it free, at the
            # glitch's value; the motion across it holds it there instead
            self._drop_glitch(j - 1)
        return True

    def _drop_glitch(self, m: int) -> None:
        """Drop keyframe ``m``'s input (a glitch between two keyframes whose input is right): it is
        held by the motion from ``m - 1`` to ``m + 1`` (graph estimates), interpolated by time."""
        t = self._traj_stamps
        if not t[m - 1] < t[m] < t[m + 1]:
            return
        across = invert(self.graph.estimate(m - 1)) @ self.graph.estimate(m + 1)
        self.graph.drop_input(m, m - 1, _scaled_step(across, (t[m] - t[m - 1]) / (t[m + 1] - t[m - 1])),
                              GLITCH_SIGMA_FACTOR * odometry_sigmas(across, self.config.graph))
        self.counters.glitches_dropped += 1

    def _relocate_past_glitch(self, k: Keyframe, target, ratio_i: float, ratio_j: float) -> bool:
        """The predecessor of keyframe ``k`` was a glitch of the input that nothing re-localised
        (along a corridor's axis its scan fitted there too), and ``k``, where the input is right
        again, fits badly under the glitch's step back. The odometry from the keyframe before the
        glitch, ``j - 2``, puts ``k`` where the motion before the glitch was heading
        (:func:`_came_back`), and its scan fits there: the glitch's input is dropped
        (:meth:`PoseGraph.drop_input`; it is held by the motion across it, interpolated by time,
        and by its scan), and ``k``'s odometry factor comes from ``j - 2``
        (:meth:`PoseGraph.bridge_odometry`)."""
        g = self.config.graph
        j = k.index
        if j < 4:
            return False
        t = self._traj_stamps
        if not t[j - 2] < t[j - 1] < t[j]:
            return False
        T_base = self.graph.estimate(j - 2)
        T_skip = T_base @ invert(self.graph.T_odom(j - 2)) @ self.graph.T_odom(j)
        T_cv = self._predict_from(j - 2, j)
        if T_cv is None or not _came_back(T_cv, T_skip, self.graph.estimate(j)):
            return False
        a = self._scan_fit(j, T_skip, target)
        if a.inlier_ratio < max(g.relocate_min_factor * ratio_j, g.relocate_min_fraction * ratio_i):
            return False
        # j's input is right, in the segment it is in: only its odometry step, out of the glitch, is not
        self.graph.bridge_odometry(j - 2, j)
        self._drop_glitch(j - 1)
        self._event("relocate", f"keyframe {j - 1}: a glitch of the input (keyframe {j} fits at its input's "
                    f"step from keyframe {j - 2}: inliers {ratio_j:.0%} -> {a.inlier_ratio:.0%}, "
                    f"its predecessor {ratio_i:.0%}); its input dropped, keyframe {j} bridged to {j - 2}")
        return True

    def _odometry_glitch(self, j: int) -> bool:
        """The input alone says keyframe ``j - 1`` was a glitch: its pose is off the motion of the
        two keyframes before it (constant velocity by time, input poses only) by more than
        ``GLITCH_MIN_M`` or ``GLITCH_MIN_DEG``, and ``j``'s pose is back on that motion (within a
        quarter of the glitch, plus 5 cm / 1 deg; a vehicle braking hard leaves the line further
        at ``j`` than at ``j - 1``). Nothing moves out and back within one keyframe's time that
        way, and where the scan leaves a direction free (a corridor's axis), nothing else would
        see it (train corridor glitches: the glitch kept 0.5 m). The glitch's input is dropped and ``j``'s
        odometry bridged from ``j - 2``. Only where nothing re-localised ``j - 1`` (then the
        return is the re-localisation's, :meth:`_relocate_return`)."""
        m = j - 1
        if m < 3 or m in self.graph.dropped or not self.graph.same_segment(m - 2, j):
            return False
        sizes = self._input_out_and_back(j, GLITCH_MIN_M, GLITCH_MIN_DEG)
        if sizes is None:
            return False
        glitch_m, glitch_deg, back_m, back_deg = sizes
        self.graph.bridge_odometry(m - 1, j)
        self._drop_glitch(m)
        self._event("relocate", f"keyframe {m}: a glitch of the input ({glitch_m:.2f} m / {glitch_deg:.1f} deg off "
                    f"the motion before it, keyframe {j} back on it within {back_m:.2f} m / {back_deg:.1f} deg); "
                    f"its input dropped, keyframe {j} bridged to {m - 1}")
        return True

    def _input_out_and_back(self, j: int, min_m: float, min_deg: float) -> tuple[float, float, float, float] | None:
        """(glitch m, deg, back m, deg) when the input alone has keyframe ``j - 1`` out of its
        motion and ``j`` back on it, else None. The motion is the constant velocity of the two
        keyframes before ``j - 1`` by time, input poses only; out: more than ``min_m`` or
        ``min_deg`` off it; back: within a quarter of that, plus 5 cm / 1 deg and a tenth of the
        input's path from ``j - 2`` to ``j`` (a vehicle braking hard is further off at ``j``)."""
        m = j - 1
        if m < 3:
            return None
        t = self._traj_stamps
        if not t[m - 2] < t[m - 1] < t[m] < t[j]:
            return None
        P_m = self._predict_from(m - 1, m, pose=self.graph.T_odom)
        P_j = self._predict_from(m - 1, j, pose=self.graph.T_odom)
        assert P_m is not None and P_j is not None  # the stamps are in order (checked above)
        glitch_m, glitch_deg = _size(invert(P_m) @ self.graph.T_odom(m))
        back_m, back_deg = _size(invert(P_j) @ self.graph.T_odom(j))
        if not (glitch_m > min_m or glitch_deg > min_deg):
            return None
        # the prediction's own error grows with the motion it extrapolates: a tenth of the input's
        # path from m - 1 to j more (two keyframes out, a car accelerating at 2.5 m/s^2 is 10-15 cm
        # off it: train loop#2, a 3.6 deg yaw glitch came back within 1.5 deg and 12 cm, missed)
        path_m = float(np.linalg.norm(self.graph.T_odom(m)[:3, 3] - self.graph.T_odom(m - 1)[:3, 3])
                       + np.linalg.norm(self.graph.T_odom(j)[:3, 3] - self.graph.T_odom(m)[:3, 3]))
        if back_m > 0.25 * glitch_m + 0.05 + 0.1 * path_m or back_deg > 0.25 * glitch_deg + 1.0:
            return None
        return glitch_m, glitch_deg, back_m, back_deg

    def _input_left_its_motion(self, j: int, T_i_j: np.ndarray) -> bool:
        """Whether the input, and not the registration ``T_i_j`` of the step into keyframe ``j``,
        is what left the motion (:func:`_left_the_motion`, against the input's own
        constant-velocity prediction from the two keyframes before). A jump of the odometry
        stack is a jump of its own motion; a white-noise input whose registration slid 0.57 m
        along a corridor's axis (38 spreads off the steps before) was on its motion within
        0.2 m, and its false re-localisation left the keyframe 0.38 m off (train corridor#2
        gt+noise: ATE 0.089 -> 0.091 m, F of the raw clouds 0.685 where 0.733 is kept)."""
        P = self._predict_from(j - 1, j, pose=self.graph.T_odom)
        if P is None:
            return True  # stamps out of order: the registration's spreads decide, as before
        T_in, T_reg = self.graph.T_odom(j), self.graph.T_odom(j - 1) @ T_i_j
        left = _left_the_motion(P, T_in, T_reg)
        if not left:
            (apart_m, apart_deg), (in_m, in_deg) = _size(invert(T_in) @ T_reg), _size(invert(P) @ T_in)
            self._event("relocate", f"keyframe {j}: its registration is {apart_m:.2f} m / {apart_deg:.1f} deg off "
                        f"the input, but the input is on its own motion ({in_m:.2f} m / {in_deg:.1f} deg off it); "
                        "not re-localised")
        return left

    def _predict_from(self, i: int, j: int, pose=None) -> np.ndarray | None:
        """Keyframe ``j``'s pose as the motion from keyframe ``i - 1`` to ``i`` goes on to ``j``'s
        stamp at constant velocity, with the poses ``pose(index)`` gives (the graph's estimates
        unless told; the input's, ``graph.T_odom``); None without two earlier keyframes or with
        stamps out of order."""
        if i < 1 or j <= i:
            return None
        t = self._traj_stamps
        dt_before, dt = t[i] - t[i - 1], t[j] - t[i]
        if dt_before <= 0 or dt <= 0:
            return None
        pose = pose or self.graph.estimate
        T_i = pose(i)
        return T_i @ _scaled_step(invert(pose(i - 1)) @ T_i, dt / dt_before)

    def _scan_fit(self, j: int, T_map_j: np.ndarray, target):
        """Keyframe ``j``'s scan at ``T_map_j`` against ``target`` as a verified loop is judged
        (``graph.loop_inlier_distance_m``, the registration's point sigma, a loop's effective
        points): inlier ratio and information, :func:`align`."""
        g = self.config.graph
        return align(self.map.cloud(j).astype(np.float64), T_map_j, target, max_distance_m=g.loop_inlier_distance_m,
                     point_sigma_m=g.registration_point_sigma_m, effective_points=g.loop_effective_points,
                     max_points=g.registration_max_points)

    def _heading_agrees(self, T_prev: np.ndarray, T_cv: np.ndarray, T_found: np.ndarray) -> bool:
        """Whether ``T_found`` lies where the constant-velocity prediction ``T_cv`` from the
        keyframe before (``T_prev``) puts it: within ``relocate_velocity_tolerance`` of the
        predicted motion, plus ``loop_max_correspondence_m`` and 10 deg."""
        g = self.config.graph
        moved = invert(T_prev) @ T_cv
        off = invert(T_cv) @ T_found
        return bool(np.linalg.norm(off[:3, 3]) <= g.relocate_velocity_tolerance * np.linalg.norm(moved[:3, 3])
                    + g.loop_max_correspondence_m
                    and rotation_angle_deg(off[:3, :3]) <= g.relocate_velocity_tolerance
                    * rotation_angle_deg(moved[:3, :3]) + 10.0)

    def _inliers(self, j: int, T_map_j: np.ndarray, target) -> float:
        """Inlier ratio (``graph.loop_inlier_distance_m``) of keyframe ``j`` at ``T_map_j``."""
        g = self.config.graph
        return align(self.map.cloud(j).astype(np.float64), T_map_j, target, max_distance_m=g.loop_inlier_distance_m,
                     point_sigma_m=1.0, effective_points=1.0, max_points=g.registration_max_points).inlier_ratio

    def _close_loops(self, new_keyframes: list[Keyframe]) -> None:
        """Try a loop closure for each newly refined keyframe; update the graph when one holds."""
        if not self.config.graph.loop_closure:
            return
        for k in new_keyframes:
            skipped = self.loops.skipped
            loop = self.loops.try_close(k.index, self.graph.estimates(), self.map.cloud, self.graph.T_input)
            self.counters.loops_skipped += self.loops.skipped - skipped
            if loop is None:
                continue
            self.graph.add_loop(loop.old, loop.new, loop.T_old_new, loop.information)
            self._event("loop", f"loop closure: keyframe {loop.new} -> {loop.old} "
                        f"({loop.inlier_ratio:.0%} inliers, residual {loop.residual_m * 1e3:.1f} mm)")
            kept = len(self.graph.stats.loops)
            proven = self.graph.drift_proven
            self.graph.update()
            if self.graph.drift_proven and not proven:
                self.counters.drift_refuted += 1
                self._event("anchors", f"loop closures up to keyframe {loop.new} measured the input far off "
                            "where it had been taken for drift-free (graph.anchor_white_refute_*): its anchors "
                            "now loosen with the path, the earlier ones too")
            added = self.graph.stats.loops[kept:]
            if added and added[-1].prior_error <= self.config.graph.loop_agreed_error:
                self.loops.note_agreed(loop.old, loop.new)

    # ---- read-only accessors for RefinerSession (pipeline/session.py, issue 11) ------------------
    def counters_copy(self) -> Counters:
        """A copy of the running counters."""
        return self.counters.copy()

    def map_version(self) -> tuple[int, int, int]:
        """(resets, id of the map object, map version): changes whenever the map does."""
        return (self.counters.resets, id(self.map), self.map.version)

    def map_size(self) -> int:
        """Voxels in the map, O(1)."""
        return len(self.map)

    def surface_version(self) -> tuple[int, int, int]:
        """(resets, id of the surface object, its version): changes whenever the surface does."""
        return (self.counters.resets, id(self.surface), self.surface.version)

    def surface_readout(self, *, by_key: bool = True):
        """The surface's voxels read in one pass (``.points``, ``.counts``), in voxel-key order or
        (``by_key=False``, O(voxels) instead of a sort) in the map's own deterministic order."""
        voxels = self.surface.voxels.read(by_key=by_key)
        if self._shift() is None:
            return voxels
        return voxels._replace(points=self._points_out(voxels.points))

    def map_readout(self, *, by_key: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """The map's (M, 3) float32 points and (M,) counts read in one pass, in voxel-key order or
        (``by_key=False``) in the map's own order, which depends only on the sequence of inserts."""
        voxels = self.map.voxels.read(by_key=by_key)
        return self._points_out(voxels.points), voxels.counts


def _size(T: np.ndarray) -> tuple[float, float]:
    """(metres, degrees) of the relative pose ``T``."""
    return float(np.linalg.norm(T[:3, 3])), rotation_angle_deg(T[:3, :3])


def _came_back(T_cv: np.ndarray, T_back: np.ndarray, T_now: np.ndarray) -> bool:
    """Whether the constant-velocity prediction ``T_cv`` puts a keyframe at ``T_back`` (its input
    pose if the input came back from a glitch) rather than at ``T_now`` (where it is under the
    glitch's offset). Where the two are at least 10 cm apart, by translation: ``T_cv`` within a
    quarter of that distance of ``T_back`` (plus 5 cm, as :meth:`PoseGraph._spike_base` compares
    offsets) and nearer it than ``T_now``, and not more than 1 deg further from it in rotation
    (a walker's heading sways more than a prediction over a few frames keeps). Otherwise, where
    they are at least 1 deg apart, by rotation alike (plus 0.5 deg). Closer than that, the
    prediction's own error would decide: False."""
    apart_m, apart_deg = _size(invert(T_now) @ T_back)
    back_m, back_deg = _size(invert(T_cv) @ T_back)
    now_m, now_deg = _size(invert(T_cv) @ T_now)
    if apart_m > 0.1:
        return bool(back_m <= 0.25 * apart_m + 0.05 and back_m < now_m and back_deg <= now_deg + 1.0)
    if apart_deg > 1.0:
        return bool(back_deg <= 0.25 * apart_deg + 0.5 and back_deg < now_deg)
    return False


def _left_the_motion(T_pred: np.ndarray, T_in: np.ndarray, T_reg: np.ndarray) -> bool:
    """Whether the input pose ``T_in`` left the motion ``T_pred`` predicts (from the input's own
    poses before) rather than the registered pose ``T_reg``: ``T_pred`` nearer ``T_reg`` than
    ``T_in``, by translation where the two are more than 10 cm apart, else by rotation where
    they are more than 1 deg apart. Closer than that: True (nothing to tell them apart by)."""
    apart_m, apart_deg = _size(invert(T_in) @ T_reg)
    reg_m, reg_deg = _size(invert(T_pred) @ T_reg)
    in_m, in_deg = _size(invert(T_pred) @ T_in)
    if apart_m > 0.1:
        return bool(reg_m < in_m)
    if apart_deg > 1.0:
        return bool(reg_deg < in_deg)
    return True


def _scaled_step(T: np.ndarray, factor: float) -> np.ndarray:
    """The relative pose ``T`` scaled along its screw motion, ``exp(factor * log(T))``: a
    constant-velocity prediction over ``factor`` times the step's time (an arc when it turns)."""
    import gtsam

    from dsmnet_ros.pipeline.graph import matrix, pose3

    return matrix(gtsam.Pose3.Expmap(factor * np.asarray(gtsam.Pose3.Logmap(pose3(T)))))


def _union(T_world_sensor: np.ndarray, clouds: list[np.ndarray], max_points: int = 8000) -> np.ndarray:
    """The clouds under their poses, evenly thinned to at most ``max_points``: (M, 3) float64.

    The points kept are those of thinning the whole union, but only they are moved (a window
    of 4 street keyframes is 56k points, thinned to 8k)."""
    sizes = [len(c) for c in clouds]
    total = sum(sizes)
    if total == 0:
        return np.zeros((0, 3))
    keep = (np.linspace(0, total - 1, max_points).round().astype(np.int64) if total > max_points
            else np.arange(total))
    starts = np.cumsum([0, *sizes])
    parts = []
    for T, c, lo, hi in zip(T_world_sensor, clouds, starts[:-1], starts[1:]):
        rows = keep[(keep >= lo) & (keep < hi)] - lo
        if len(rows):
            parts.append(transform_points(T, c[rows].astype(np.float64)))
    return np.concatenate(parts)
