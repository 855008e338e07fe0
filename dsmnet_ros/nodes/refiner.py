"""The ``refiner`` node: attaches DSMNet-style map refinement to any LiDAR odometry stack.

Inputs (remappable): ``points`` (sensor_msgs/PointCloud2, sensor or odom frame) and ``odom``
(nav_msgs/Odometry), sensor-data QoS with configurable reliability.

Outputs: ``~/cloud`` (refined window cloud, map frame), ``~/map`` (voxel-fused global map,
transient-local, every ``map.publish_period_s``), ``~/surface`` (the backends' fused window
surfaces: DSMNet's PCS samples, MLS points; same QoS and period, sent only when it changed;
``output.publish_surface``), ``~/odometry`` (every input odometry message
with ``T_map_odom`` applied, at the input rate), ``~/path`` (refined keyframe poses),
``/diagnostics``, and ``map -> odom`` on ``/tf`` at every odometry message; sensor extrinsics come
from ``/tf_static`` (:mod:`dsmnet_ros.nodes.tf`, the frame rule in :mod:`dsmnet_ros.pipeline.frames`).

Services (std_srvs/Trigger): ``~/save_map`` (map.ply + surface.ply + trajectory.tum into
``output.output_dir``, atomically) and ``~/reset``. Parameters mirror :class:`dsmnet_ros.config.RefinerConfig` with
dotted names (``ros2 param list`` shows them with descriptions and ranges); see docs/NODE.md.

Threading: the subscription callbacks only convert and enqueue into bounded drop-oldest queues
(:mod:`dsmnet_ros.nodes.queues`); one worker thread drives the :class:`RefinerSession` (frame rule,
deskew policy, drops: the same object refine-bag drives) and publishes its
results; timers and services run in their own callback groups on a MultiThreadedExecutor and
read a snapshot the worker publishes after each message, so they never wait for a window being
refined.
"""
from __future__ import annotations

import collections
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import rclpy
import rclpy.utilities
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from nav_msgs.msg import Odometry
from nav_msgs.msg import Path as PathMsg
from rcl_interfaces.msg import SetParametersResult
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.clock import Clock
from rclpy.clock_type import ClockType
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Header
from std_srvs.srv import Trigger

from dsmnet_ros.config import RefinerConfig
from dsmnet_ros.errors import ConfigError, DsmnetError
from dsmnet_ros.io.atomic import remove_temporaries
from dsmnet_ros.io.ply import write_ply
from dsmnet_ros.io.trajectory import write_tum
from dsmnet_ros.nodes import messages
from dsmnet_ros.nodes.parameters import check_parameter_overrides, config_from_parameters, declare_config_parameters
from dsmnet_ros.nodes.queues import InputQueues, QueueItem
from dsmnet_ros.nodes.tf import MapOdomBroadcaster, subscribe_static
from dsmnet_ros.pipeline.backend import make_backend
from dsmnet_ros.pipeline.core import WindowOutput
from dsmnet_ros.pipeline.records import MalformedMessageError, cloud_record, odometry_record
from dsmnet_ros.pipeline.session import NOTE, MapView, RefinerSession, SessionSnapshot
from dsmnet_ros.pipeline.stream_time import StreamClock
from dsmnet_ros.threads import limit_blas_threads
from msgs_adapters import MsgsAdapterError, stamp_ns_from_header

NODE_NAME = "refiner"
#: ~/map's periodic read-outs take at most this share of the worker's time (see _read_map_periodic)
MAP_READOUT_SHARE = 0.1
#: window latencies kept for the p50/p95 in /diagnostics
LATENCY_HISTORY = 200
#: how long the worker holds clouds back in its queue while the core waits for odometry for
#: ``sync.max_pending_clouds`` clouds already (under load odometry trails the clouds on the wire);
#: after that the clouds go in and the core drops the oldest (drops.pending_overflow)
ODOM_CATCH_UP_S = 2.0
#: exit status when output.save_on_shutdown could not write its files
EXIT_SAVE_FAILED = 1
#: exit status for an invalid configuration or an unusable backend at start
EXIT_CONFIG = 2


class BackendUnavailableError(DsmnetError):
    """The configured backend cannot run (missing or corrupt weights, no such device)."""


def backend_problem(backend: Any) -> str | None:
    """None when ``backend`` can run, else one line saying why (loads its model, if any)."""
    try:
        str(backend.device)
    except Exception as err:  # noqa: BLE001 - any failure to load means the backend cannot run
        lines = [line.strip() for line in str(err).splitlines() if line.strip()]
        first = lines[0] if lines else "no message"
        cut = first.find(". ", 40)  # torch's load errors run on for lines: keep their first sentence
        return f"{type(err).__name__}: {first[:cut + 1] if cut > 0 else first}"[:300]
    return None


class _Throttle:
    """At most one log line per kind every ``period_s``, with the number suppressed since."""

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self._last: dict[str, float] = {}
        self._suppressed: collections.Counter[str] = collections.Counter()

    def __call__(self, kind: str) -> tuple[bool, int]:
        now = time.monotonic()
        if now - self._last.get(kind, -1e18) >= self.period_s:
            self._last[kind] = now
            suppressed, self._suppressed[kind] = self._suppressed[kind], 0
            return True, suppressed
        self._suppressed[kind] += 1
        return False, 0


class RefinerNode(Node):
    """See the module docstring."""

    def __init__(self, **node_kwargs: Any) -> None:
        super().__init__(NODE_NAME, **node_kwargs)
        notes = declare_config_parameters(self, RefinerConfig())
        check_parameter_overrides(self)  # a misspelled -p name stops the node, naming the closest
        for note in notes:
            self.get_logger().info(note)
        self.config = config_from_parameters(self)
        # the one ingestion object (frame rule, deskew, drops, outputs), shared with refine-bag
        self.session = RefinerSession(self.config)
        problem = backend_problem(self.session.backend)
        if problem is not None:
            raise BackendUnavailableError(
                f"backend {self.config.backend.name!r} cannot run: {problem} (fix its options, or "
                "choose another backend, e.g. -p backend.name:=gicp)")
        self._core_lock = threading.Lock()
        # what timers, services and the odometry callback read (replaced by the worker after
        # every item); the map is read out only to publish or save (session.map_view)
        self._snapshot: SessionSnapshot = self.session.snapshot(None)
        self._map_message: tuple[tuple[int, int, int], Any] | None = None  # (version, PointCloud2)
        self._map_wanted = False  # the map timer found the worker busy: the worker reads it out
        self._map_read_at, self._map_read_cost_s = 0.0, 0.0  # the last read-out that re-read
        self._surface_sent: tuple[int, int, int] | None = None  # version of the last ~/surface sent
        self._shedding = False  # the worker is behind (_behind): map upkeep deferred
        self._path_cache = messages.PathCache()
        self._pending_config: RefinerConfig | None = None
        self._throttle = _Throttle(self.config.output.log_throttle_s)
        self._counts_lock = threading.Lock()
        self._clouds_received = 0
        self._odom_received = 0
        self._callback_s: collections.deque[float] = collections.deque(maxlen=LATENCY_HISTORY * 5)
        self._latencies_s: collections.deque[float] = collections.deque(maxlen=LATENCY_HISTORY)
        # ~/odometry never goes back in time: out-of-order input is not republished (loops are)
        self._odom_out_clock = StreamClock(int(self.config.sync.time_jump_back_s * 1e9))
        # False once shutdown began: later input is counted, not queued. Odometry is taken a while
        # longer (until the drain ends): the queued clouds need the poses still in flight.
        self._accepting = True
        self._accepting_odom = True
        self._ignored_at_shutdown = 0
        self._worker_busy = False
        self._holding_since: float | None = None  # clouds held back for odometry since (monotonic)
        self._handled = 0
        self._last_input_s = 0.0  # monotonic times for the stall check of /diagnostics
        self._last_handled_s = time.monotonic()
        self._drop_history: collections.deque[tuple[int, dict[str, int]]] = collections.deque(maxlen=10000)
        self._transport_lost = 0
        self._qos_warned: set[str] = set()
        self._odom_frame_seen = ""
        self._stamp_ns = 0
        self._queues = InputQueues(self.config.input.cloud_queue_size, self.config.input.odom_queue_size)

        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.add_post_set_parameters_callback(self._after_set_parameters)

        reliability = (ReliabilityPolicy.RELIABLE if self.config.input.reliability == "reliable"
                       else ReliabilityPolicy.BEST_EFFORT)
        qos_in = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=self.config.input.qos_depth,
                            reliability=reliability, durability=DurabilityPolicy.VOLATILE)
        # odometry is small and ~10x as frequent: a deeper history costs little and keeps it whole
        qos_odom = QoSProfile(history=HistoryPolicy.KEEP_LAST,
                              depth=max(100, 10 * self.config.input.qos_depth),
                              reliability=reliability, durability=DurabilityPolicy.VOLATILE)
        qos_map = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                             reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        inputs = MutuallyExclusiveCallbackGroup()
        odom_group = MutuallyExclusiveCallbackGroup()
        timers = MutuallyExclusiveCallbackGroup()
        services = MutuallyExclusiveCallbackGroup()

        self.pub_cloud = self.create_publisher(PointCloud2, "~/cloud", 10)
        self.pub_map = self.create_publisher(PointCloud2, "~/map", qos_map)
        self.pub_surface = self.create_publisher(PointCloud2, "~/surface", qos_map)
        self.pub_odom = self.create_publisher(Odometry, "~/odometry", 50)
        self.pub_path = self.create_publisher(PathMsg, "~/path", 10)
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self._subscriptions_in = [
            self.create_subscription(PointCloud2, "points", self._on_points, qos_in, callback_group=inputs,
                                     event_callbacks=self._input_events("points")),
            self.create_subscription(Odometry, "odom", self._on_odom, qos_odom, callback_group=odom_group,
                                     event_callbacks=self._input_events("odom"))]
        self.create_service(Trigger, "~/save_map", self._on_save_map, callback_group=services)
        self.create_service(Trigger, "~/reset", self._on_reset, callback_group=services)
        self._map_timer = None
        self._diag_timer = None
        self._make_timers(timers)

        # Frames (docs/NODE.md "Frames"): the session applies the cloud-frame rule in the worker;
        # TF: map->odom out on /tf at every odometry message, extrinsics in from /tf_static.
        self._tf_broadcaster: MapOdomBroadcaster | None = None
        if self.config.output.publish_tf:
            try:
                self._tf_broadcaster = MapOdomBroadcaster(self)
            except ImportError as err:
                self.get_logger().warning(f"map->odom is not broadcast on /tf: {err} "
                                          "(~/odometry still carries the correction)")
        try:
            self._tf_static_sub = subscribe_static(self, self._on_static_transform,
                                                   lambda message: self._warn("tf_static", message),
                                                   callback_group=MutuallyExclusiveCallbackGroup())
        except ImportError as err:
            self._tf_static_sub = None
            self.get_logger().warning(f"/tf_static is not read: {err}; clouds in a frame other than "
                                      "the odometry's need frames.cloud_extrinsic")

        self._stop = threading.Event()
        self._worker = threading.Thread(target=self._work, name="refiner-worker", daemon=True)
        self._worker.start()
        c = self.config
        if self._backend_device().startswith("unavailable"):
            self.get_logger().warning(
                f"backend {c.backend.name!r} cannot run: {self._backend_device()}; every window will "
                "keep its odometry priors (counted as drops.backend_error). Pick another backend "
                "with -p backend.name:=gicp")
        self.get_logger().info(
            f"refiner ready: backend={c.backend.name} ({self._backend_device()}), K={c.window.size}, "
            f"stride={c.window.stride}, inputs 'points'+'odom' ({c.input.reliability}), "
            f"frames {c.frames.map_frame}<-{c.frames.odom_frame}")

    def _make_timers(self, group: MutuallyExclusiveCallbackGroup) -> None:
        # A steady clock, not ROS time: under use_sim_time a ROS-time timer stops without /clock
        # and misfires around /clock jumps (bag loops), and /diagnostics must report exactly then.
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        if self.config.map.publish_period_s > 0:
            self._map_timer = self.create_timer(self.config.map.publish_period_s, self._publish_map,
                                                callback_group=group, clock=steady)
        if self.config.output.diagnostics_period_s > 0:
            self._diag_timer = self.create_timer(self.config.output.diagnostics_period_s,
                                                 self._publish_diagnostics, callback_group=group,
                                                 clock=steady)

    def _input_events(self, topic: str) -> SubscriptionEventCallbacks:
        """QoS events of an input: an incompatible publisher is named with the fix; DDS-reported
        lost messages are counted (``transport_lost`` in /diagnostics)."""
        def incompatible(status: Any) -> None:
            if topic not in self._qos_warned:
                self._qos_warned.add(topic)
                other = "best_effort" if self.config.input.reliability == "reliable" else "reliable"
                self.get_logger().warning(
                    f"a publisher on {self.resolve_topic_name(topic)!r} offers a QoS incompatible with "
                    f"input.reliability={self.config.input.reliability!r}: nothing is received from it; "
                    f"restart with -p input.reliability:={other} (see docs/NODE.md)")

        def lost(status: Any) -> None:
            with self._counts_lock:
                self._transport_lost += int(getattr(status, "total_count_change", 0))

        return SubscriptionEventCallbacks(incompatible_qos=incompatible, message_lost=lost)

    # ---- callbacks: convert and enqueue only ---------------------------------------------------
    def _count_drop(self, reason: str) -> None:
        self.session.drop(reason)

    def _warn(self, kind: str, message: str) -> None:
        with self._counts_lock:
            show, suppressed = self._throttle(kind)
        if show:
            more = f" ({suppressed} more since the last report)" if suppressed else ""
            self.get_logger().warning(message + more)

    def _on_points(self, msg: PointCloud2) -> None:
        t0 = time.perf_counter()
        if not self._accepting:
            self._ignored_at_shutdown += 1
            return
        self._last_input_s = time.monotonic()
        self._clouds_received += 1  # only this callback (one mutually exclusive group) writes it
        try:
            self._convert_points(msg)
        finally:
            self._callback_s.append(time.perf_counter() - t0)

    def _convert_points(self, msg: PointCloud2) -> None:
        try:
            record = cloud_record(msg, point_times=self.session.wants_point_times)
        except MalformedMessageError as err:
            self._count_drop("malformed")
            self._note_dropped_stamp("cloud", msg)
            self._warn("malformed", f"dropped a {err} on 'points'")
            return
        self._enqueue(QueueItem("cloud", record, stamp_ns=record.stamp_ns), "cloud",
                      self.config.input.cloud_queue_size)

    def _note_dropped_stamp(self, kind: str, msg: Any) -> None:
        """A message dropped here (malformed) leaves a gap in its stream's stamps: noted with the
        queue, so that the core does not count it again as lost in transport."""
        try:
            stamp_ns = stamp_ns_from_header(msg.header)
        except (AttributeError, MsgsAdapterError):  # no header, or a stamp that is not one
            return
        if stamp_ns > 0:
            self._queues.note_skipped(kind, stamp_ns)

    def _enqueue(self, item: QueueItem, what: str, capacity: int) -> None:
        if self._queues.put(item) is not None:
            self._count_drop("queue_full")
            option = "cloud_queue_size" if what == "cloud" else "odom_queue_size"
            hint = ""
            if what == "cloud":
                k = self.config.keyframes
                # each keyframe costs a share of a window; fewer of them is what keeps pace
                hint = (f"; fewer keyframes keep pace: keyframes.min_translation_m={k.min_translation_m:g} "
                        f"(e.g. 2.0 at street speed), keyframes.min_rotation_deg={k.min_rotation_deg:g} "
                        "(docs/NODE.md, Benchmark)")
            self._warn("queue_full", f"worker is behind: dropped the oldest queued {what} "
                       f"(input.{option}={capacity}){hint}")

    def _on_static_transform(self, parent: str, child: str, T_parent_child: np.ndarray) -> None:
        if self.session.add_static_transform(parent, child, T_parent_child):
            self.get_logger().info(f"extrinsic {parent} -> {child} from /tf_static")

    def _broadcast_map_odom(self, odom_msg: Odometry, T_map_odom: np.ndarray) -> None:
        """map -> odom on /tf, stamped with the odometry message (REP-105)."""
        if self._tf_broadcaster is None:
            return
        frames = self.config.frames
        self._tf_broadcaster.send(frames.map_frame, frames.odom_frame or odom_msg.header.frame_id or "odom",
                                  odom_msg.header.stamp, T_map_odom)

    def _on_odom(self, msg: Odometry) -> None:
        self._odom_received += 1  # only this callback (its own mutually exclusive group) writes it
        try:
            record = odometry_record(msg)
        except MalformedMessageError as err:
            self._count_drop("malformed")
            self._note_dropped_stamp("odom", msg)
            self._warn("malformed", f"dropped a {err} on 'odom'")
            return
        self._odom_frame_seen = record.frame_id
        if not self._accepting_odom:
            self._ignored_at_shutdown += 1
            return
        self._last_input_s = time.monotonic()
        verdict = self._odom_out_clock.judge(record.stamp_ns)
        republish = verdict.kind in ("first", "ok", "loop")  # never back in time, except a loop
        self._enqueue(QueueItem("odom", record, stamp_ns=record.stamp_ns), "odometry",
                      self.config.input.odom_queue_size)
        if not republish:
            return
        out = Odometry()
        out.header.frame_id = self.config.frames.map_frame
        out.header.stamp = msg.header.stamp
        out.child_frame_id = self.config.frames.sensor_frame or msg.child_frame_id
        snapshot = self._snapshot  # read once: ~/odometry and /tf carry the same correction
        messages.fill_pose(out.pose.pose, snapshot.correct(record.T_odom_sensor))
        out.pose.covariance = msg.pose.covariance
        out.twist = msg.twist  # body-frame twist: unchanged by a map correction
        self.pub_odom.publish(out)
        self._broadcast_map_odom(msg, snapshot.T_map_odom)

    # ---- parameters --------------------------------------------------------------------------
    def _on_set_parameters(self, params: list) -> SetParametersResult:
        overrides = {p.name: p.value for p in params}
        try:
            config = config_from_parameters(self, overrides)
        except DsmnetError as err:
            return SetParametersResult(successful=False, reason=str(err))
        old = self.config
        options = config.backend.options_for()
        if config.backend.name != old.backend.name or options != old.backend.options_for():
            try:
                problem = backend_problem(make_backend(config.backend.name, options))
            except DsmnetError as err:
                problem = str(err)
            if problem is not None:
                return SetParametersResult(successful=False, reason=(
                    f"backend {config.backend.name!r} cannot run with these parameters: {problem}"))
        return SetParametersResult(successful=True)

    def _after_set_parameters(self, params: list) -> None:
        try:
            config = config_from_parameters(self)
        except DsmnetError as err:  # validated just before; kept defensive
            self.get_logger().error(f"parameters not applied: {err}")
            return
        self._queues.set_capacity(config.input.cloud_queue_size, config.input.odom_queue_size)
        self._throttle.period_s = config.output.log_throttle_s
        self._pending_config = config
        self._queues.put(QueueItem("command", "config"))

    # ---- worker ------------------------------------------------------------------------------
    def _hold_clouds(self) -> bool:
        """Whether the next cloud should wait in the queue: the core already waits for odometry
        for as many clouds as it may, and it has not waited longer than ODOM_CATCH_UP_S."""
        full = self._snapshot.pending_clouds >= self.config.sync.max_pending_clouds
        if not full:
            self._holding_since = None
            return False
        now = time.monotonic()
        if self._holding_since is None:
            self._holding_since = now
        return now - self._holding_since < ODOM_CATCH_UP_S

    def _work(self) -> None:
        while not self._stop.is_set():
            item = self._queues.get(timeout_s=0.1, hold_clouds=self._hold_clouds())
            if item is None:
                self._catch_up_map()
                continue
            self._worker_busy = True
            try:
                self._handle(item, self._queues.take_skipped())
            except Exception as err:  # noqa: BLE001 - the worker must survive anything
                self._count_drop("worker_error")
                self.get_logger().error(f"worker: {type(err).__name__}: {err}")
            finally:
                self._handled += 1
                self._last_handled_s = time.monotonic()
                self._worker_busy = False
            if self._map_wanted:
                # the map timer fired while this worker held the core: read the map out for it now
                # (at most once per publish period, and only when the map changed)
                self._map_wanted = False
                try:
                    with self._core_lock:
                        self._read_map_periodic()
                    self._send_map()
                except Exception as err:  # noqa: BLE001 - the worker must survive anything
                    self.get_logger().error(f"map publication: {type(err).__name__}: {err}")

    def _catch_up_map(self) -> None:
        """Idle worker: the map re-fusions that windows left for later while behind."""
        try:
            with self._core_lock:
                if self.session.catch_up_map():
                    self._snapshot = self.session.snapshot(self._snapshot)
        except Exception as err:  # noqa: BLE001 - the worker must survive anything
            self.get_logger().error(f"map upkeep: {type(err).__name__}: {err}")

    def _behind(self) -> bool:
        """Behind from the moment half the cloud queue or more is waiting until at most one cloud
        is (hysteresis: the queue drains instead of hovering at half full): windows defer map
        upkeep meanwhile (``graph.refuse_max_keyframes_behind``) so that registration keeps pace."""
        waiting = self._queues.depth()["cloud"]
        if waiting >= max(1, self.config.input.cloud_queue_size // 2):
            self._shedding = True
        elif waiting <= 1:
            self._shedding = False
        return self._shedding

    def _handle(self, item: QueueItem, skipped: list[tuple[str, int]] | None = None) -> None:
        """One queued item into the session; ``skipped``: (kind, stamp) of the items the queue
        dropped before it (counted as ``queue_full`` already, not as transport gaps)."""
        behind = self._behind()
        with self._core_lock:
            if skipped:
                self.session.note_skipped(skipped)
            self.session.set_behind(behind)
            if item.kind == "command":
                if item.payload == "config" and self._pending_config is not None:
                    config, self._pending_config = self._pending_config, None
                    self.session.set_config(config)
                    self.config = config
                    self.get_logger().info(f"parameters applied (backend={config.backend.name})")
                elif item.payload == "reset":
                    self.session.reset("~/reset service")
                outputs = []
            elif item.kind == "odom":
                outputs = self.session.add_odometry(item.payload)
            else:
                outputs = self.session.add_cloud(item.payload)
            events = self.session.drain_events()
            self._snapshot = self.session.snapshot(self._snapshot)
            stamps, poses = self._snapshot.stamps_ns, self._snapshot.T_map_sensor
        for kind, message in events:
            if kind in ("reset", "profile"):  # profile: the auto choice, once (issue 16)
                self.get_logger().info(message)
            elif kind == NOTE:  # one-time frame notes
                self.get_logger().warning(message)
            else:
                self._warn(kind, message)
        for output in outputs:
            self._latencies_s.append(time.monotonic() - item.received_s)
            self._publish_window(output, stamps, poses)

    def _publish_window(self, output: WindowOutput, stamps: np.ndarray, poses: np.ndarray) -> None:
        frames = self.config.frames
        self._stamp_ns = output.stamp_ns
        self.pub_cloud.publish(messages.cloud_message(PointCloud2, Header, frames.map_frame,
                                                      output.stamp_ns, output.points_map))
        # the whole re-optimised path, its unchanged poses' messages reused (PathCache)
        self.pub_path.publish(self._path_cache.message(PathMsg, frames.map_frame, output.stamp_ns,
                                                       stamps, poses))

    def _read_map(self) -> MapView:
        """The map read out, again only if it changed since the last read (call with the core
        lock held): O(voxels) when it did, O(1) when not; the surface likewise, when
        ``output.publish_surface``."""
        before = (self.session.last_map_view, self.session.last_surface_view)
        t0 = time.monotonic()
        if self.config.output.publish_surface:
            self.session.surface_view()
        view = self.session.map_view()
        if view is not before[0] or self.session.last_surface_view is not before[1]:  # read out again
            self._map_read_at = time.monotonic()
            self._map_read_cost_s = self._map_read_at - t0
        return view

    def _read_map_periodic(self) -> None:
        """``~/map``'s read-out on its period (core lock held), skipped (the last read-out is
        published again) until the previous read's cost is at most ``MAP_READOUT_SHARE`` of the
        time since it: a 2M-voxel map and its surface take about 0.3 s to read out, and every
        read holds the worker."""
        if (self.session.last_map_view is not None
                and (time.monotonic() - self._map_read_at) * MAP_READOUT_SHARE < self._map_read_cost_s):
            return
        self._read_map()

    def _surface_stale(self) -> bool:
        """~/surface is published and its last read-out is older than the snapshot's surface."""
        if not self.config.output.publish_surface:
            return False
        readout = self.session.last_surface_view
        return readout is None or readout.version != self._snapshot.surface_version

    # ---- timers ------------------------------------------------------------------------------
    def _publish_map(self) -> None:
        """~/map on its period: the cached read-out, refreshed only when the map changed. The
        timer never waits for a window: when the worker holds the core, it reads the map out
        right after its current item and publishes it."""
        if self._core_lock.acquire(blocking=False):
            try:
                self._read_map_periodic()
            finally:
                self._core_lock.release()
        elif ((readout := self.session.last_map_view) is None or readout.version != self._snapshot.map_version
              or self._surface_stale()):
            self._map_wanted = True
            return
        self._send_map()

    def _send_map(self) -> None:
        """Publish the cached read-out; its message is built once per read-out (new stamp only)."""
        readout = self.session.last_map_view
        if readout is None:
            return
        stamp_ns = self._stamp_ns or self.get_clock().now().nanoseconds
        cached = self._map_message
        if cached is None or cached[0] != readout.version:
            msg = messages.cloud_message(PointCloud2, Header, self.config.frames.map_frame, stamp_ns,
                                         readout.points)
            self._map_message = (readout.version, msg)
        else:
            msg = cached[1]
            messages.set_header_stamp(msg.header, int(stamp_ns))
        self.pub_map.publish(msg)
        self._send_surface(stamp_ns)

    def _send_surface(self, stamp_ns: int) -> None:
        """~/surface with the map, but only when its read-out changed since it was last sent."""
        surface = self.session.last_surface_view
        if not self.config.output.publish_surface or surface is None or surface.version == self._surface_sent:
            return
        self.pub_surface.publish(messages.cloud_message(PointCloud2, Header, self.config.frames.map_frame,
                                                        stamp_ns, surface.points))
        self._surface_sent = surface.version

    def counters(self) -> dict[str, Any]:
        """Merged core + node counters (what /diagnostics reports)."""
        snapshot = self._snapshot
        c = self.session.counters(snapshot)  # the core's as of the snapshot + the transports' now
        pending, map_size = snapshot.pending_clouds, snapshot.map_voxels
        drops = dict(c.drops)
        depth = self._queues.depth()
        latencies = np.array(self._latencies_s, dtype=np.float64)
        callbacks_ms = 1e3 * np.array(self._callback_s, dtype=np.float64)
        with self._counts_lock:
            transport_lost = self._transport_lost
        return {
            "frames_in": self._clouds_received, "frames_processed": c.frames_in, "odom_in": c.odom_in,
            "odom_received": self._odom_received, "transport_lost": transport_lost,
            "keyframes": c.keyframes, "windows": c.windows, "resets": c.resets,
            "clouds_with_nan": c.clouds_with_nan, "deskewed": c.deskewed,
            "bad_point_times": self.session.bad_point_times,
            "dropped": sum(drops.values()), "drops": drops,
            "queue_depth_clouds": depth["cloud"], "queue_depth_odom": depth["odom"],
            "pending_clouds": pending, "map_voxels": map_size,
            "graph.registration_factors": c.registration_factors, "graph.gate_rejected": c.gate_rejected,
            "graph.loop_closures": c.loop_closures, "graph.loops_rejected": c.loops_rejected,
            "graph.refused_keyframes": c.refused_keyframes, "graph.relocations": c.relocations,
            "graph.refuse_deferred_windows": c.refuse_deferred_windows,
            "graph.refused_when_idle": c.refused_when_idle,
            "graph.loops_skipped": c.loops_skipped, "graph.glitches_dropped": c.glitches_dropped,
            "graph.drift_refuted": c.drift_refuted,
            "window_latency_p50_s": float(np.percentile(latencies, 50)) if len(latencies) else 0.0,
            "window_latency_p95_s": float(np.percentile(latencies, 95)) if len(latencies) else 0.0,
            "cloud_callback_p50_ms": float(np.percentile(callbacks_ms, 50)) if len(callbacks_ms) else 0.0,
            "cloud_callback_p95_ms": float(np.percentile(callbacks_ms, 95)) if len(callbacks_ms) else 0.0,
            "cloud_callback_max_ms": float(callbacks_ms.max()) if len(callbacks_ms) else 0.0,
        }

    def health(self, counts: dict[str, Any]) -> tuple[int, str]:
        """(DiagnosticStatus level, message naming the reason) from the counters.

        ERROR: the backend cannot run (it failed on every window lately), or input arrives but
        the worker handled nothing for ``output.stall_timeout_s``. WARN: more than
        ``output.drop_warn_fraction`` of the last ``output.diagnostics_window`` inputs were
        dropped (any reason; messages lost in transport count as inputs), or the queue is full.
        """
        out = self.config.output
        now = time.monotonic()
        inputs = counts["frames_in"] + counts["odom_received"] + counts["drops"].get("transport_gap", 0)
        drops = dict(counts["drops"])
        drops["@windows"] = counts["windows"]
        history = self._drop_history
        history.append((inputs, drops))
        # the newest sample at least diagnostics_window inputs back (or the oldest one)
        base_inputs, base_drops = history[0]
        for sample_inputs, sample_drops in reversed(history):
            if inputs - sample_inputs >= out.diagnostics_window:
                base_inputs, base_drops = sample_inputs, sample_drops
                break
        while len(history) > 2 and inputs - history[1][0] >= out.diagnostics_window:
            history.popleft()
        delta = {k: v - base_drops.get(k, 0) for k, v in drops.items()}
        windows = delta.pop("@windows")
        n_inputs = inputs - base_inputs
        n_dropped = sum(v for v in delta.values() if v > 0)
        if self._backend_device().startswith("unavailable"):
            return DiagnosticStatus.ERROR, f"backend {self.config.backend.name!r} cannot run"
        if windows > 0 and delta.get("backend_error", 0) >= windows:
            return DiagnosticStatus.ERROR, (f"backend {self.config.backend.name!r} failed on each of the "
                                            f"last {windows} windows (priors kept)")
        idle_s = now - self._last_handled_s
        if (self._last_input_s > self._last_handled_s and now - self._last_input_s < out.stall_timeout_s
                and idle_s > out.stall_timeout_s):
            return DiagnosticStatus.ERROR, (f"stalled: input arrives but nothing was processed for "
                                            f"{idle_s:.1f} s (output.stall_timeout_s={out.stall_timeout_s})")
        if n_inputs > 0 and n_dropped > out.drop_warn_fraction * n_inputs:
            reasons = ", ".join(f"{k} {v}" for k, v in sorted(delta.items(), key=lambda kv: -kv[1]) if v > 0)
            return DiagnosticStatus.WARN, (f"{100.0 * n_dropped / n_inputs:.0f}% of the last {n_inputs} "
                                           f"inputs dropped ({reasons})")
        if counts["queue_depth_clouds"] >= self.config.input.cloud_queue_size:
            return DiagnosticStatus.WARN, "worker behind (queue full)"
        return DiagnosticStatus.OK, "ok"

    def _publish_diagnostics(self) -> None:
        counts = self.counters()
        status = DiagnosticStatus()
        status.name = f"{self.get_name()}: pipeline"
        status.hardware_id = "dsmnet_ros"
        level, message = self.health(counts)
        status.level, status.message = level, message
        values = {k: v for k, v in counts.items() if k != "drops"}
        values.update({f"drops.{reason}": n for reason, n in counts["drops"].items()})
        values["backend"] = self.config.backend.name
        choice = self.session.profile_choice  # issue 16: the profile in force and why
        values["profile"] = choice.describe() if choice else f"{self.config.profile} (no cloud yet)"
        values["device"] = self._backend_device()
        status.values = [KeyValue(key=k, value=(f"{v:.6f}" if isinstance(v, float) else str(v)))
                         for k, v in values.items()]
        msg = DiagnosticArray()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.status = [status]
        self.pub_diag.publish(msg)

    def _backend_device(self) -> str:
        """The backend's device; a backend that cannot load (e.g. no weights) says why."""
        try:
            return str(self.session.backend.device)
        except Exception as err:  # noqa: BLE001 - reported in diagnostics, windows count backend_error
            return f"unavailable ({type(err).__name__}: {err})"

    # ---- services ----------------------------------------------------------------------------
    def save(self, directory: str | None = None) -> tuple[Path, Path, Path]:
        """Write map.ply, surface.ply and trajectory.tum (each atomically) into ``directory`` /
        output.output_dir; returns (map, trajectory, surface) paths."""
        out_dir = Path(directory or self.config.output.output_dir).expanduser()
        snapshot, readout, surface = self._map_for_save()
        ply = write_ply(out_dir / "map.ply", readout.points, count=readout.counts)
        surface_ply = write_ply(out_dir / "surface.ply", surface.points, count=surface.counts)
        tum = write_tum(out_dir / "trajectory.tum", snapshot.stamps_ns, snapshot.T_map_sensor)
        return ply, tum, surface_ply

    def _map_for_save(self) -> tuple[SessionSnapshot, MapView, MapView]:
        """The snapshot, a map read-out and a surface read-out for a save, without waiting for a
        window: with the core free, both as of the snapshot; while a window is being refined, the
        last read-outs (as ~/map and ~/surface last published them, at most one publish period
        older than the trajectory) unless the snapshot's map was empty or never read out."""
        if self._core_lock.acquire(blocking=False):
            try:
                self.session.settle_map()  # the map as the snapshot's poses have it, exactly
                return self._snapshot, self._read_map(), self.session.surface_view()
            finally:
                self._core_lock.release()
        snapshot, readout, surface = self._snapshot, self.session.last_map_view, self.session.last_surface_view
        empty = np.zeros((0, 3), dtype=np.float32)
        if surface is None and snapshot.map_voxels == 0:
            surface = MapView(snapshot.surface_version, empty, np.zeros(0, dtype=np.uint32))
        if surface is not None:
            if readout is not None and readout.version == snapshot.map_version:
                return snapshot, readout, surface
            if snapshot.map_voxels == 0:
                return snapshot, MapView(snapshot.map_version, empty, np.zeros(0, dtype=np.uint32)), surface
            if readout is not None:
                return snapshot, readout, surface
        with self._core_lock:  # the map or the surface was never read out: once, for this save
            return self._snapshot, self._read_map(), self.session.surface_view()

    def _on_save_map(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        try:
            ply, tum, surface = self.save()
        except (OSError, DsmnetError) as err:
            response.success = False
            response.message = f"save failed: {err}"
            self.get_logger().error(response.message)
            return response
        response.success = True
        response.message = f"wrote {ply}, {surface} and {tum}"
        self.get_logger().info(response.message)
        return response

    def _on_reset(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        self._queues.put(QueueItem("command", "reset"))
        response.success = True
        response.message = "reset queued"
        return response

    # ---- shutdown ----------------------------------------------------------------------------
    def drain(self, timeout_s: float) -> tuple[int, int]:
        """Stop taking clouds and let the worker process what is queued, for at most ``timeout_s``
        (odometry is still taken meanwhile: the queued clouds need the poses still in flight).

        Returns (items processed, inputs still queued: dropped as ``drops.shutdown`` by
        :meth:`stop_worker`). Logs both, and any input that arrived after the stop.
        """
        self._accepting = False
        # the queued clouds and odometry go in by stamp, odometry first on a tie (as refine-bag
        # reads a bag): odometry that trailed the clouds on the wire cannot leave them waiting
        self._queues.merge_by_stamp(int(self.config.sync.time_jump_back_s * 1e9))
        depth = self._queues.depth()
        queued = depth["cloud"] + depth["odom"]
        handled_before = self._handled
        t0 = time.monotonic()
        deadline = t0 + timeout_s
        while time.monotonic() < deadline and self._worker.is_alive():
            depth = self._queues.depth()
            if depth["cloud"] + depth["odom"] + depth["command"] == 0 and not self._worker_busy:
                break
            time.sleep(0.01)
        depth = self._queues.depth()
        left = depth["cloud"] + depth["odom"]
        processed = self._handled - handled_before
        message = (f"shutdown: processed {processed} of {queued} queued inputs in "
                   f"{time.monotonic() - t0:.2f} s (output.shutdown_drain_s={timeout_s:g})")
        if left:
            message += f"; dropped {left} still queued ({depth['cloud']} clouds, {depth['odom']} odometry)"
        if self._ignored_at_shutdown:
            message += f"; ignored {self._ignored_at_shutdown} that arrived after the stop"
        (self.get_logger().warning if left else self.get_logger().info)(message)
        return processed, left

    def stop_worker(self, timeout_s: float = 5.0) -> None:
        """Stop and join the worker thread (before the executor and rclpy go down); what is
        still queued is counted as ``drops.shutdown``."""
        self._accepting = self._accepting_odom = False
        self._stop.set()
        self._queues.close()
        if self._worker.is_alive():
            self._worker.join(timeout=timeout_s)
        depth = self._queues.depth()
        left = depth["cloud"] + depth["odom"]
        for _ in range(left):
            self._count_drop("shutdown")

    def finish(self) -> bool:
        """End of run: flush the pipeline; write the files when ``output.save_on_shutdown``.

        Returns False when the save failed (the node then exits non-zero)."""
        with self._core_lock:
            self.session.flush()
            self._snapshot = self.session.snapshot(None)
        if self.config.output.save_on_shutdown:
            try:
                ply, tum, surface = self.save()
                drops = ", ".join(f"{k} {v}" for k, v in sorted(self.counters()["drops"].items()) if v)
                self.get_logger().info(f"save_on_shutdown: wrote {ply}, {surface} and {tum} "
                                       f"({len(self._snapshot.stamps_ns)} poses; drops: {drops or 'none'})")
            except (OSError, DsmnetError) as err:
                self.get_logger().error(f"save_on_shutdown failed: {err}")
                return False
        return True


def _spin(executor: MultiThreadedExecutor, stop: threading.Event) -> None:
    try:
        executor.spin()
    except ExternalShutdownException:
        pass
    finally:
        stop.set()


def main(argv: list[str] | None = None) -> int:
    """Run the node until SIGINT/SIGTERM; exit 0 after a clean, ordered shutdown.

    rclpy's own signal handler shuts the context down from inside the signal, while executor
    threads may still be waiting on it (seen as ``RCLError: context is not valid`` or a crash
    under load). So the signals only set an event here; the main thread then stops the worker,
    flushes and saves (context still valid), stops and joins the executor, and only then shuts
    rclpy down.
    """
    args = list(argv if argv is not None else sys.argv)
    logger = rclpy.logging.get_logger(NODE_NAME)
    try:
        limit_blas_threads()  # numpy's spinning BLAS threads would take the executor's core
    except ConfigError as err:
        print(f"{NODE_NAME}: error: {err}", file=sys.stderr)
        return EXIT_CONFIG
    problem = _params_file_problem(args)
    if problem is not None:
        print(f"{NODE_NAME}: error: {problem}", file=sys.stderr)
        return EXIT_CONFIG
    try:
        extra = rclpy.utilities.remove_ros_args(args)[1:]
    except Exception as err:  # noqa: BLE001 - rcl's argument parser: one line, not a traceback
        first = next((line for line in str(err).splitlines() if line.strip()), type(err).__name__)
        print(f"{NODE_NAME}: error: invalid ROS arguments: {first}", file=sys.stderr)
        return EXIT_CONFIG
    if extra:
        print(f"{NODE_NAME}: error: unexpected argument(s) {' '.join(map(repr, extra))}; the node takes "
              "only ROS arguments: refiner --ros-args -p NAME:=VALUE --params-file FILE", file=sys.stderr)
        return EXIT_CONFIG
    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except Exception as err:  # noqa: BLE001 - rcl's argument parser: one line, not a traceback
        first = next((line for line in str(err).splitlines() if line.strip()), type(err).__name__)
        print(f"{NODE_NAME}: error: cannot start: {first}", file=sys.stderr)
        return EXIT_CONFIG
    # Installed before the node is built: loading a backend (torch, weights) takes seconds, and a
    # signal in that time must still end in the ordered shutdown below, not a traceback.
    stop = threading.Event()
    # SIGHUP too (a closed terminal): the same ordered shutdown, no half-written ~/save_map file
    previous = {sig: signal.signal(sig, lambda *_: stop.set())
                for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    try:
        node = RefinerNode()
    except (DsmnetError, ParameterException) as err:
        kind = "cannot start" if isinstance(err, BackendUnavailableError) else "invalid configuration"
        logger.error(f"{kind}: {' '.join(str(err).split())}")
        rclpy.try_shutdown()
        return EXIT_CONFIG
    executor = MultiThreadedExecutor(num_threads=4)
    executor.add_node(node)
    spin_thread = threading.Thread(target=_spin, args=(executor, stop), name="executor", daemon=True)
    spin_thread.start()
    saved = True
    try:
        while not stop.wait(0.2):
            pass
    finally:
        node.drain(node.config.output.shutdown_drain_s)
        node.stop_worker()
        saved = node.finish()
        executor.shutdown(timeout_sec=5.0)
        spin_thread.join(timeout=5.0)
        node.destroy_node()
        rclpy.try_shutdown()
        for path in remove_temporaries():  # a ~/save_map cut short by the signal
            logger.warning(f"removed the unfinished {path}")
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0 if saved else EXIT_SAVE_FAILED


def _params_file_problem(args: list[str]) -> str | None:
    """One line about a ``--params-file`` that is missing or not a YAML mapping (rcl would
    otherwise fail with a multi-line message), else None."""
    import yaml

    for i, arg in enumerate(args[:-1]):
        if arg != "--params-file":
            continue
        path = Path(args[i + 1])
        if not path.is_file():
            return f"--params-file {str(path)!r} does not exist"
        try:
            data = yaml.safe_load(path.read_text())
        except (OSError, UnicodeDecodeError) as err:
            return f"--params-file {str(path)!r} cannot be read: {err}"
        except yaml.YAMLError as err:
            mark = getattr(err, "problem_mark", None)
            where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark is not None else ""
            return f"--params-file {str(path)!r} is not valid YAML{where}: {getattr(err, 'problem', err)}"
        if not isinstance(data, dict):
            return f"--params-file {str(path)!r}: the top level must be a mapping of node names"
    return None


if __name__ == "__main__":
    sys.exit(main())
