"""The one ingestion object: decoded records in, refined outputs out, the same for every transport.

The refiner node (its worker thread), ``dsmnet refine-bag``, the benchmark and the demo all drive
a :class:`RefinerSession`; none of them touches the :class:`~dsmnet_ros.pipeline.core.RefinerCore`
inside. In one place the session owns:

* the cloud-frame rule (:class:`~dsmnet_ros.pipeline.frames.CloudFramePolicy`, with the static
  transforms): which frame a cloud is read in, clouds held until the first odometry, frame drops;
* the deskew policy: a cloud whose time field is unusable (``CloudRecord.times_error``) is kept
  and not deskewed, with a ``deskew`` event, counted in :attr:`RefinerSession.bad_point_times` (node and refine-bag
  alike);
* drop accounting: the core's drops plus the transports' (``malformed`` messages, ``queue_full``,
  ``shutdown``, ``worker_error``, frame drops), counted thread-safely, in one
  :class:`~dsmnet_ros.pipeline.core.Counters`, and one event stream (:meth:`drain_events`);
* the odometry correction (:meth:`correct`, :attr:`SessionSnapshot.T_map_odom`);
* the outputs: trajectory, the map as one read-out (:meth:`map_view`, re-read only when it
  changed), the backends' surface likewise (:meth:`surface_view`: the second output, PCS/MLS
  samples; the map stays the raw keyframes under the optimised poses), and a cheap
  :class:`SessionSnapshot` for other threads.

Usage::

    from dsmnet_ros.pipeline.records import cloud_record, odometry_record
    session = RefinerSession(config)
    session.add_static_transform(parent, child, T_parent_child)    # each /tf_static transform
    for message in stamp order:
        try:
            record = odometry_record(msg)                              # or cloud_record(msg,
        except MalformedMessageError as err:                           #   point_times=session.wants_point_times)
            session.drop("malformed", str(err)); continue
        T_map_sensor = session.correct(record.T_odom_sensor)           # the odometry, map frame
        outputs = session.add_odometry(record)                         # or add_cloud(record)
    outputs = session.flush()
    stamps_ns, T_map_sensor = session.trajectory()
    view = session.map_view()                                         # points, counts, version
    surface = session.surface_view()                                  # the same, of the surface

Threads: ``add_*``, ``flush``, ``reset``, ``set_config``, ``snapshot`` and ``map_view`` belong to
one thread (the node's worker), and so does ``surface_view``. :meth:`drop`,
:meth:`add_static_transform`, :meth:`counters` with a snapshot, :attr:`last_map_view` and
:attr:`last_surface_view` may be called from any thread.
"""
from __future__ import annotations

import collections
import threading
from dataclasses import dataclass

import numpy as np

from dsmnet_ros.config import RefinerConfig
from dsmnet_ros.pipeline.backend import Backend
from dsmnet_ros.pipeline.core import Counters, RefinerCore, WindowOutput
from dsmnet_ros.pipeline.frames import CloudFramePolicy, FrameDrop, StaticTransforms
from dsmnet_ros.pipeline.graph import GraphStats
from dsmnet_ros.pipeline.profiles import ProfileChoice
from dsmnet_ros.pipeline.records import CloudRecord, OdometryRecord

#: the event kind of :meth:`RefinerSession.drain_events` for one-time notes (not warnings)
NOTE = "note"


@dataclass(frozen=True)
class MapView:
    """The map as read out once: ``points`` (M, 3) float32 (map frame, voxel-key order),
    ``counts`` (M,) uint32 points fused per voxel, and ``version``, which changes whenever the map
    does (so a reader can tell whether its copy is current)."""

    version: tuple[int, int, int]
    points: np.ndarray
    counts: np.ndarray


@dataclass(frozen=True)
class SessionSnapshot:
    """The session's outputs after one record, for readers in other threads (immutable).

    ``counters``: the core's counters at that moment (merge the transports' live drops with
    :meth:`RefinerSession.counters`). ``stamps_ns`` (N,) int64 and ``T_map_sensor`` (N, 4, 4)
    float64: the trajectory. ``map_voxels``: size of the map. ``map_version``: see :class:`MapView`;
    ``surface_version``: the same for :meth:`RefinerSession.surface_view`.
    """

    counters: Counters
    pending_clouds: int
    map_voxels: int
    map_version: tuple[int, int, int]
    stamps_ns: np.ndarray
    T_map_sensor: np.ndarray
    T_map_odom: np.ndarray
    surface_version: tuple[int, int, int] = (0, 0, 0)

    def correct(self, T_odom_sensor: np.ndarray) -> np.ndarray:
        """An odometry pose moved into the map frame with this snapshot's correction."""
        return correct(self.T_map_odom, T_odom_sensor)


def correct(T_map_odom: np.ndarray, T_odom_sensor: np.ndarray) -> np.ndarray:
    """``T_map_odom @ T_odom_sensor``: the odometry correction, (4, 4) float64."""
    return np.asarray(T_map_odom, dtype=np.float64) @ np.asarray(T_odom_sensor, dtype=np.float64)


class RefinerSession:
    """Decoded cloud and odometry records in, refined poses, map and counters out (module docstring)."""

    def __init__(self, config: RefinerConfig | None = None, *, backend: Backend | None = None,
                 statics: StaticTransforms | None = None) -> None:
        self._core = RefinerCore(config, backend=backend)
        c = self._core.config
        self._frames = CloudFramePolicy(c.frames, max_waiting=c.sync.max_pending_clouds, statics=statics)
        self._lock = threading.Lock()  # the transports' drops and events (any thread)
        self._drops: collections.Counter[str] = collections.Counter()
        self._bad_point_times = 0
        self._events: collections.deque[tuple[str, str]] = collections.deque(maxlen=1000)
        self._map_view: MapView | None = None
        self._surface_view: MapView | None = None

    # ---- configuration ---------------------------------------------------------------------------
    @property
    def config(self) -> RefinerConfig:
        """The config in force (the profile applied)."""
        return self._core.config

    @property
    def backend(self) -> Backend:
        return self._core.backend

    @backend.setter
    def backend(self, backend: Backend) -> None:
        """Swap the backend object (a custom one) without a reset; owner thread."""
        self._core.backend = backend

    @property
    def wants_point_times(self) -> bool:
        """Whether transports should decode per-point times (``input.deskew``)."""
        return bool(self._core.config.input.deskew)

    def set_config(self, config: RefinerConfig) -> None:
        """Apply a new config (see :meth:`RefinerCore.set_config`); the frame rule follows it."""
        self._core.set_config(config)
        self._frames.set_config(self._core.config.frames)
        self._frames.max_waiting = self._core.config.sync.max_pending_clouds

    def reset(self, reason: str = "request") -> None:
        """Forget the state (counters are kept); see :meth:`RefinerCore.reset`."""
        self._core.reset(reason)

    # ---- inputs ---------------------------------------------------------------------------------
    def add_static_transform(self, parent: str, child: str, T_parent_child: np.ndarray) -> bool:
        """One ``/tf_static`` transform; True when it is new or changed (any thread)."""
        known = dict((c, p) for p, c in self._frames.statics.edges())
        return self._frames.statics.set(parent, child, T_parent_child) and known.get(child) != parent

    @property
    def statics(self) -> StaticTransforms:
        return self._frames.statics

    def add_odometry(self, record: OdometryRecord) -> list[WindowOutput]:
        """One odometry record; clouds that waited for the first odometry go in before it.
        Returns the windows completed."""
        outputs = self._add_clouds(self._frames.observe_odometry(record.frame_id, record.child_frame_id))
        outputs += self._core.add_odometry(record.stamp_ns, record.T_odom_sensor, covariance=record.covariance)
        return outputs

    def add_cloud(self, record: CloudRecord) -> list[WindowOutput]:
        """One cloud record: its frame decided (held while no odometry says how to read it),
        then into the core. Returns the windows completed."""
        return self._add_clouds(self._frames.submit(record.frame_id, record))

    def drop(self, reason: str, message: str | None = None) -> None:
        """Count a drop the transport made (``malformed``, ``queue_full``, ``shutdown``, ...);
        ``message`` (if given) becomes a ``(reason, message)`` event. Any thread."""
        with self._lock:
            self._drops[reason] += 1
            if message is not None:
                self._events.append((reason, message))

    def set_behind(self, behind: bool) -> None:
        """The transport's worker is (or no longer is) behind its input: see
        :attr:`RefinerCore.behind` and ``graph.refuse_max_keyframes_behind``. Worker thread."""
        self._core.behind = bool(behind)

    def catch_up_map(self) -> int:
        """Map upkeep left for later while behind, for an idle worker
        (:meth:`RefinerCore.catch_up_map`); returns keyframes re-fused. Worker thread."""
        return self._core.catch_up_map()

    def note_skipped(self, skipped: list[tuple[str, int]]) -> None:
        """(kind, stamp) of messages the transport dropped and counted (``queue_full``; kind
        'cloud' or 'odom'), oldest first: the gaps they leave are not lost in transport. Worker
        thread, before the next message of each stream."""
        for kind, stamp_ns in skipped:
            self._core.note_skipped("odometry" if kind == "odom" else kind, stamp_ns)

    def flush(self) -> list[WindowOutput]:
        """End of input: clouds still waiting for a first odometry are dropped (``no_odom``);
        the core resolves its pending clouds and runs the last partial window."""
        waiting = self._frames.take_waiting()
        for _ in waiting:
            self.drop("no_odom")
        if waiting:
            self._event("no_odom", f"{len(waiting)} cloud(s) never saw an odometry message to tell "
                        "how to read their frame; dropped")
        self._collect_notes()
        return self._core.flush()

    def _add_clouds(self, resolved: list) -> list[WindowOutput]:
        outputs: list[WindowOutput] = []
        for record, decision in resolved:
            if isinstance(decision, FrameDrop):
                self.drop(decision.reason)
                self._event(decision.kind, decision.message)
                continue
            times = record.point_times_s
            if record.times_error is not None and self.wants_point_times:
                with self._lock:
                    self._bad_point_times += 1
                self._event("deskew", f"cloud at {record.stamp_ns} ns: unusable per-point times "
                            f"({record.times_error}); not deskewed")
                times = None
            outputs += self._core.add_cloud(record.stamp_ns, decision.apply(record.points), point_times_s=times,
                                            frame=decision.frame)
        self._collect_notes()
        return outputs

    # ---- outputs --------------------------------------------------------------------------------
    @property
    def T_map_odom(self) -> np.ndarray:
        """(4, 4) float64 current correction."""
        return self._core.T_map_odom

    def correct(self, T_odom_sensor: np.ndarray) -> np.ndarray:
        """An odometry pose moved into the map frame: ``T_map_odom @ T_odom_sensor``."""
        return correct(self._core.T_map_odom, T_odom_sensor)

    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """Keyframe stamps (N,) int64 and optimised ``T_map_sensor`` (N, 4, 4)."""
        return self._core.trajectory()

    def map_points(self) -> np.ndarray:
        """(M, 3) float32 map (:meth:`RefinerCore.map_points`)."""
        return self._core.map_points()

    def surface_points(self) -> np.ndarray:
        """(S, 3) float32 fused backend surfaces (:meth:`RefinerCore.surface_points`)."""
        return self._core.surface_points()

    @property
    def map_version(self) -> tuple[int, int, int]:
        """Changes whenever the map does (resets, a new map object, new or re-fused voxels)."""
        return self._core.map_version()

    def settle_map(self) -> None:
        """Re-fuse every keyframe the per-window budget left at an old pose
        (``graph.refuse_max_keyframes``), so the map matches the trajectory exactly; a save does
        this first. Owner thread."""
        self._core.settle_map()

    def map_view(self) -> MapView:
        """The map read out (points and counts in one pass), again only when it changed:
        O(voxels) when it did, O(1) when not. Owner thread. The points come in the map's own
        order (it depends only on the sequence of inserts, so the node and refine-bag agree),
        not sorted by voxel key: the sort took 0.63 s of the 0.76 s a read-out cost at 2M voxels,
        and the node reads the map out once per ``map.publish_period_s``."""
        version = self.map_version
        view = self._map_view
        if view is None or view.version != version:
            points, counts = self._core.map_readout(by_key=False)
            view = MapView(version, points, counts.astype(np.uint32))
            self._map_view = view
        return view

    @property
    def last_map_view(self) -> MapView | None:
        """The newest :meth:`map_view` read-out (any thread; None before the first)."""
        return self._map_view

    @property
    def surface_version(self) -> tuple[int, int, int]:
        """Changes whenever the surface may have: a reset, a new surface object, a window
        (every window inserts its backend output)."""
        return self._core.surface_version()

    def surface_view(self) -> MapView:
        """The surface (:meth:`surface_points`, with the points fused per voxel) read out, again
        only when it changed (:attr:`surface_version`). Owner thread."""
        version = self.surface_version
        view = self._surface_view
        if view is None or view.version != version:
            voxels = self._core.surface_readout(by_key=False)
            view = MapView(version, voxels.points, voxels.counts.astype(np.uint32))
            self._surface_view = view
        return view

    @property
    def last_surface_view(self) -> MapView | None:
        """The newest :meth:`surface_view` read-out (any thread; None before the first)."""
        return self._surface_view

    def counters(self, snapshot: SessionSnapshot | None = None) -> Counters:
        """Core counters (live, owner thread; or those of ``snapshot``, any thread) merged with the
        transports' live drops."""
        c = (snapshot.counters if snapshot is not None else self._core.counters_copy()).copy()
        with self._lock:
            for reason, n in self._drops.items():
                c.drops[reason] = c.drops.get(reason, 0) + n
        return c

    def transport_drops(self) -> dict[str, int]:
        """The drops the session itself counted (frame rule, decode, transports), by reason; the
        core's own are in ``counters(...)`` only. Any thread."""
        with self._lock:
            return dict(self._drops)

    def core_counters(self) -> Counters:
        """The core's counters alone (what reached it and what it dropped); owner thread."""
        return self._core.counters_copy()

    @property
    def held_clouds(self) -> int:
        """Clouds held by the frame rule until the first odometry."""
        return self._frames.waiting

    @property
    def bad_point_times(self) -> int:
        """Clouds whose time field could not be used (kept, not deskewed). Any thread."""
        return self._bad_point_times

    @property
    def pending_clouds(self) -> int:
        """Clouds waiting for odometry (in the core or for the first odometry's frames)."""
        return self._core.pending_clouds + self._frames.waiting

    @property
    def profile_choice(self) -> ProfileChoice | None:
        return self._core.profile_choice

    @property
    def graph_stats(self) -> GraphStats:
        return self._core.graph_stats

    def snapshot(self, previous: SessionSnapshot | None = None) -> SessionSnapshot:
        """The outputs now (owner thread); the trajectory arrays of ``previous`` are reused when no
        keyframe, window or reset changed them."""
        c = self._core.counters_copy()
        unchanged = previous is not None and (c.keyframes, c.windows, c.resets) == (
            previous.counters.keyframes, previous.counters.windows, previous.counters.resets)
        if unchanged and previous is not None:
            stamps, poses = previous.stamps_ns, previous.T_map_sensor
        else:
            stamps, poses = self._core.trajectory()
        return SessionSnapshot(c, self.pending_clouds, self._core.map_size(), self.map_version, stamps, poses,
                               self._core.T_map_odom, self.surface_version)

    def drain_events(self) -> list[tuple[str, str]]:
        """(kind, message) since the last call: the core's drops, resets and warnings, then the
        session's (frame drops, deskew, transport drops given a message); kind :data:`NOTE` is a
        one-time frame note (an extrinsic applied, a frame mismatch)."""
        events = self._core.drain_events()
        with self._lock:
            events += list(self._events)
            self._events.clear()
        return events

    # ---- internals ------------------------------------------------------------------------------
    def _event(self, kind: str, message: str) -> None:
        with self._lock:
            self._events.append((kind, message))

    def _collect_notes(self) -> None:
        for note in self._frames.drain_notes():
            self._event(NOTE, note)

