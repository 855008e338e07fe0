"""Publishing a bag into ROS 2 topics: the rclpy half of ``dsmnet replay`` (the CLI is
:mod:`dsmnet_ros.tools.replay`).

rosbag2 messages are published as the serialized CDR bytes stored in the bag (rclpy
``Publisher.publish(bytes)``), with no decode and re-encode; ROS 1 messages are converted to CDR
once each. QoS: see :mod:`dsmnet_ros.tools.replay`. rclpy is imported inside the functions, so
importing this module (the CLI does, for its options) loads no ROS.
"""
from __future__ import annotations

import importlib
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from dsmnet_ros.errors import DsmnetError
from dsmnet_ros.io.bags import BagMessage, BagReader, open_bag


class ReplayError(DsmnetError):
    """A replay option or bag cannot be played (the message names which)."""


@dataclass
class ReplayOptions:
    """How to play a bag. Times in seconds are bag (record) time unless stated otherwise."""

    rate: float = 1.0                       # playback speed factor; ignored with fast
    fast: bool = False                      # publish as fast as possible, ignoring recorded timing
    topics: list[str] | None = None         # input topics to play (None: all)
    remap: dict[str, str] = field(default_factory=dict)   # input topic -> published topic
    start_offset_s: float = 0.0             # skip this much of the bag's beginning
    duration_s: float | None = None         # play at most this much bag time
    loop: bool = False                      # start again at the end, until interrupted
    clock_hz: float | None = None           # publish /clock at this wall rate (None: no /clock)
    qos: str = "reliable"                   # reliable | best_effort | bag
    qos_depth: int = 100                    # keep-last depth; 0 = keep all (nothing overwritten)
    delay_s: float = 0.0                    # wall-clock sleep before playback starts
    wait_for_subscribers: int = 0           # wait until every topic has this many subscribers
    wait_timeout_s: float = 30.0
    ack_timeout_s: float = 10.0             # at the end, wait this long for reliable acks
    node_name: str = "dsmnet_replay"

    def validate(self) -> None:
        if not (self.rate > 0):
            raise ReplayError(f"--rate must be > 0, got {self.rate}")
        if self.start_offset_s < 0:
            raise ReplayError(f"--start-offset must be >= 0 s, got {self.start_offset_s}")
        if self.duration_s is not None and self.duration_s <= 0:
            raise ReplayError(f"--playback-duration must be > 0 s, got {self.duration_s}")
        if self.clock_hz is not None and self.clock_hz <= 0:
            raise ReplayError(f"--clock must be > 0 Hz, got {self.clock_hz}")
        if self.qos not in ("reliable", "best_effort", "bag"):
            raise ReplayError(f"--qos must be reliable, best_effort or bag, got {self.qos!r}")
        if self.qos_depth < 0:
            raise ReplayError(f"--qos-depth must be >= 0 (0 = keep all), got {self.qos_depth}")
        for source, target in self.remap.items():
            for name in (source, target):
                if not name.startswith("/"):
                    raise ReplayError(f"--remap topics must be absolute (start with '/'), got {name!r}")


@dataclass
class ReplayStats:
    """What a replay published."""

    messages: int = 0
    bytes: int = 0
    loops: int = 0
    wall_s: float = 0.0
    per_topic: dict[str, int] = field(default_factory=dict)   # published topic -> messages
    skipped_topics: dict[str, str] = field(default_factory=dict)   # input topic -> why
    interrupted: bool = False


def parse_remaps(items: list[str]) -> dict[str, str]:
    """``['/a:=/b', ...]`` -> ``{'/a': '/b'}``."""
    remap: dict[str, str] = {}
    for item in items:
        source, sep, target = item.partition(":=")
        if not sep or not source or not target:
            raise ReplayError(f"--remap expects FROM:=TO, got {item!r}")
        remap[source] = target
    return remap


def message_class(msgtype: str) -> type | None:
    """The rclpy message class of ``pkg/msg/Name``, or None when it is not installed."""
    package, _, name = msgtype.rpartition("/")
    module_name = package.replace("/", ".")
    try:
        module = importlib.import_module(module_name)
    except ImportError:
        return None
    return getattr(module, name, None)


def qos_profile(options: ReplayOptions, recorded: tuple[Any, ...]) -> Any:
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    keep_all = options.qos_depth == 0
    if options.qos == "bag" and recorded:
        profile = recorded[0]
        reliability = (ReliabilityPolicy.BEST_EFFORT if profile.reliability.name == "BEST_EFFORT"
                       else ReliabilityPolicy.RELIABLE)
        durability = (DurabilityPolicy.TRANSIENT_LOCAL if profile.durability.name == "TRANSIENT_LOCAL"
                      else DurabilityPolicy.VOLATILE)
        depth = max(int(profile.depth or 0), options.qos_depth, 1)
        return QoSProfile(history=HistoryPolicy.KEEP_ALL if keep_all else HistoryPolicy.KEEP_LAST,
                          depth=depth, reliability=reliability, durability=durability)
    reliability = ReliabilityPolicy.BEST_EFFORT if options.qos == "best_effort" else ReliabilityPolicy.RELIABLE
    return QoSProfile(history=HistoryPolicy.KEEP_ALL if keep_all else HistoryPolicy.KEEP_LAST,
                      depth=max(options.qos_depth, 1), reliability=reliability,
                      durability=DurabilityPolicy.VOLATILE)


class Progress:
    """A progress line on stderr: rewritten in place on a terminal, one line every 5 s otherwise."""

    def __init__(self, total: int, enabled: bool = True, stream: Any = None) -> None:
        self.total = total
        self.enabled = enabled
        self.stream = stream or sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.period_s = 0.2 if self.tty else 5.0
        self._last = 0.0
        self._t0 = time.monotonic()

    def update(self, stats: ReplayStats, bag_elapsed_s: float, bag_total_s: float, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if not force and now - self._last < self.period_s:
            return
        self._last = now
        wall = max(now - self._t0, 1e-9)
        line = (f"replay: {stats.messages}/{self.total} msgs  bag {bag_elapsed_s:7.2f}/{bag_total_s:.2f} s  "
                f"{stats.messages / wall:8.1f} msg/s  {stats.bytes / wall / 1e6:7.1f} MB/s"
                + (f"  loop {stats.loops + 1}" if stats.loops else ""))
        if self.tty:
            self.stream.write("\r" + line + "\x1b[K")
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def finish(self) -> None:
        if self.enabled and self.tty:
            self.stream.write("\n")
            self.stream.flush()


class BagPlayer:
    """Publishes one open bag through an rclpy node (created in ``context``) per ReplayOptions."""

    def __init__(self, bag: BagReader, options: ReplayOptions, *, context: Any = None,
                 progress: bool = True, log: Callable[[str], None] | None = None) -> None:
        from rclpy.node import Node

        options.validate()
        self.bag = bag
        self.options = options
        self.log = log or (lambda text: print(text, file=sys.stderr))
        self.stats = ReplayStats()
        available = bag.topics
        selected = list(available) if options.topics is None else list(dict.fromkeys(options.topics))
        missing = [t for t in selected if t not in available]
        if missing:
            raise ReplayError(f"bag {str(bag.path)!r} has no topic {', '.join(map(repr, missing))} "
                              f"(topics: {', '.join(available) or 'none'})")
        unknown_remaps = [t for t in options.remap if t not in available]
        if unknown_remaps:
            raise ReplayError(f"--remap source {', '.join(map(repr, unknown_remaps))} is not a topic of the bag")
        self.node = Node(options.node_name, context=context)
        self.publishers: dict[str, Any] = {}
        self.output_topic: dict[str, str] = {}
        for topic in selected:
            summary = available[topic]
            cls = message_class(summary.msgtype)
            if cls is None:
                self.stats.skipped_topics[topic] = f"message type {summary.msgtype} is not installed"
                continue
            out = options.remap.get(topic, topic)
            self.output_topic[topic] = out
            self.publishers[topic] = self.node.create_publisher(cls, out, qos_profile(options, summary.qos))
        for topic, why in self.stats.skipped_topics.items():
            self.log(f"replay: skipping {topic}: {why}")
        if not self.publishers:
            why = "; ".join(f"{t}: {w}" for t, w in self.stats.skipped_topics.items()) or "no topics"
            raise ReplayError(f"bag {str(bag.path)!r}: none of the selected topics can be published ({why})")
        self.clock_publisher = None
        if options.clock_hz is not None:
            from rclpy.qos import QoSProfile, ReliabilityPolicy
            from rosgraph_msgs.msg import Clock

            self._clock_cls = Clock
            self.clock_publisher = self.node.create_publisher(
                Clock, "/clock", QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE))
        self._window = self._bag_window()
        total = sum(available[t].count for t in self.publishers)
        self.progress = Progress(total, enabled=progress)

    def _bag_window(self) -> tuple[int, int | None]:
        """[start_ns, stop_ns) in bag record time."""
        start_ns = self.bag.start_ns + int(round(self.options.start_offset_s * 1e9))
        stop_ns = None
        if self.options.duration_s is not None:
            stop_ns = start_ns + int(round(self.options.duration_s * 1e9)) + 1
        return start_ns, stop_ns

    def wait_for_subscribers(self) -> None:
        want = self.options.wait_for_subscribers
        if want <= 0:
            return
        deadline = time.monotonic() + self.options.wait_timeout_s
        while True:
            lacking = [self.output_topic[t] for t, p in self.publishers.items() if p.get_subscription_count() < want]
            if not lacking:
                return
            if time.monotonic() > deadline:
                raise ReplayError(f"--wait-for-subscribers {want}: no subscriber on {', '.join(lacking)} "
                                  f"after {self.options.wait_timeout_s:g} s")
            time.sleep(0.02)

    def play(self) -> ReplayStats:
        """Publish until the end (or forever with loop); Ctrl-C ends it cleanly (stats.interrupted)."""
        wall_start = time.monotonic()
        try:
            self.wait_for_subscribers()
            if self.options.delay_s > 0:
                time.sleep(self.options.delay_s)
            while True:
                self._play_once()
                self.stats.loops += 1
                if not self.options.loop:
                    break
        except KeyboardInterrupt:
            self.stats.interrupted = True
        finally:
            self.stats.wall_s = time.monotonic() - wall_start
            self.progress.finish()
        if not self.stats.interrupted:
            self._wait_for_acks()
        return self.stats

    def _wait_for_acks(self) -> None:
        from rclpy.duration import Duration

        if self.options.qos == "best_effort":
            return
        timeout = Duration(seconds=self.options.ack_timeout_s)
        for topic, publisher in self.publishers.items():
            if publisher.get_subscription_count() and not publisher.wait_for_all_acked(timeout):
                self.log(f"replay: warning: not every subscriber of {self.output_topic[topic]} acknowledged "
                         f"all messages within {self.options.ack_timeout_s:g} s")

    def _publish_clock(self, bag_time_ns: int) -> None:
        from builtin_interfaces.msg import Time

        sec, nanosec = divmod(int(bag_time_ns), 1_000_000_000)
        self.clock_publisher.publish(self._clock_cls(clock=Time(sec=sec, nanosec=nanosec)))

    def _play_once(self) -> None:
        start_ns, stop_ns = self._window
        bag_total_s = ((stop_ns - 1 if stop_ns is not None else self.bag.end_ns) - start_ns) / 1e9
        rate = self.options.rate
        fast = self.options.fast
        clock_period_ns = int(1e9 / self.options.clock_hz) if self.clock_publisher is not None else 0
        wall0_ns = time.monotonic_ns()
        next_clock_ns = wall0_ns
        bag0_ns = start_ns

        def bag_now(wall_ns: int) -> int:
            return bag0_ns + int((wall_ns - wall0_ns) * rate)

        record: BagMessage
        for record in self.bag.messages(topics=list(self.publishers), start_ns=start_ns, stop_ns=stop_ns):
            if fast:
                if self.clock_publisher is not None:
                    self._publish_clock(record.stamp_ns)
            else:
                target_ns = wall0_ns + int((record.stamp_ns - bag0_ns) / rate)
                while True:
                    now_ns = time.monotonic_ns()
                    if self.clock_publisher is not None and now_ns >= next_clock_ns:
                        self._publish_clock(min(bag_now(now_ns), record.stamp_ns))
                        next_clock_ns += clock_period_ns
                    remaining_ns = target_ns - now_ns
                    if remaining_ns <= 0:
                        break
                    if self.clock_publisher is not None:
                        remaining_ns = min(remaining_ns, max(next_clock_ns - now_ns, 0))
                    time.sleep(min(remaining_ns, 100_000_000) / 1e9)
            payload = record.cdr
            self.publishers[record.topic].publish(payload)
            self.stats.messages += 1
            self.stats.bytes += len(payload)
            out = self.output_topic[record.topic]
            self.stats.per_topic[out] = self.stats.per_topic.get(out, 0) + 1
            self.progress.update(self.stats, (record.stamp_ns - start_ns) / 1e9, bag_total_s)
        self.progress.update(self.stats, bag_total_s, bag_total_s, force=True)

    def close(self) -> None:
        for publisher in self.publishers.values():
            self.node.destroy_publisher(publisher)
        if self.clock_publisher is not None:
            self.node.destroy_publisher(self.clock_publisher)
        self.node.destroy_node()


def play_bag(bag_path: str, options: ReplayOptions, *, progress: bool = True) -> ReplayStats | None:
    """Play the bag at ``bag_path`` in its own rclpy context; None when interrupted before
    playback started. SIGINT (KeyboardInterrupt) and SIGTERM end playback between two messages."""
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    # Python's own SIGINT handling (KeyboardInterrupt) ends playback between two messages; SIGTERM
    # is turned into the same clean path.
    previous_term = signal.signal(signal.SIGTERM, _raise_keyboard_interrupt)
    context = rclpy.Context()
    with open_bag(bag_path) as bag:
        rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
        player = None
        try:
            player = BagPlayer(bag, options, context=context, progress=progress)
            return player.play()
        except KeyboardInterrupt:
            return None
        finally:
            if player is not None:
                player.close()
            rclpy.try_shutdown(context=context)
            signal.signal(signal.SIGTERM, previous_term)


def _raise_keyboard_interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt
