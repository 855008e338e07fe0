"""``dsmnet replay BAG``: publish a bag's messages into ROS 2 topics, like ``ros2 bag play``.

Reads every bag :func:`dsmnet_ros.io.bags.open_bag` reads (rosbag2 sqlite3/MCAP directory, bare
``.db3`` / ``.mcap``, ROS 1 ``.bag``). rosbag2 messages are published as the serialized CDR bytes
stored in the bag (rclpy ``Publisher.publish(bytes)``), with no decode and re-encode; ROS 1
messages are converted to CDR once each. The publishing (rclpy) half lives in
:mod:`dsmnet_ros.nodes.player`; this module is the command line.

Option names follow ``ros2 bag play`` (``--rate``, ``--topics``, ``--remap``, ``--loop``,
``--clock``, ``--start-offset``, ``--playback-duration``, ``--delay``); the extras are
``--fast`` (no timing), ``--qos`` and ``--wait-for-subscribers``.

QoS: every topic is published **reliable, volatile, keep-last** (depth ``--qos-depth``, 100) by
default, so a subscriber that keeps up sees every message; ``--qos bag`` uses the profile each
topic was recorded with, ``--qos best_effort`` the sensor-data style. ``/clock`` (with
``--clock``) is reliable keep-last 1, which best-effort and reliable subscribers both match.
"""
from __future__ import annotations

import argparse
import sys

from dsmnet_ros.nodes.player import (
    BagPlayer,
    Progress,
    ReplayError,
    ReplayOptions,
    ReplayStats,
    message_class,
    parse_remaps,
    play_bag,
)

__all__ = ["BagPlayer", "Progress", "ReplayError", "ReplayOptions", "ReplayStats", "add_arguments", "message_class",
           "options_from_args", "parse_remaps", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bag", help="rosbag2 directory (sqlite3 or MCAP), .db3, .mcap or ROS 1 .bag")
    parser.add_argument("-r", "--rate", type=float, default=1.0, help="playback speed factor (default 1.0)")
    parser.add_argument("--fast", action="store_true", help="publish as fast as possible, ignoring recorded timing")
    parser.add_argument("--topics", nargs="+", metavar="TOPIC", help="play only these topics")
    parser.add_argument("-m", "--remap", nargs="+", action="extend", default=[], metavar="FROM:=TO",
                        help="publish topic FROM under the name TO")
    parser.add_argument("--start-offset", "--start", dest="start_offset", type=float, default=0.0, metavar="SEC",
                        help="start this many seconds into the bag")
    parser.add_argument("--playback-duration", "--duration", dest="duration", type=float, default=None,
                        metavar="SEC", help="play at most this many seconds of bag time")
    parser.add_argument("-l", "--loop", action="store_true", help="play again from the start, until Ctrl-C")
    parser.add_argument("--clock", nargs="?", type=float, const=40.0, default=None, metavar="HZ",
                        help="publish /clock from the bag's time (default 40 Hz; per message with --fast)")
    parser.add_argument("--qos", choices=("reliable", "best_effort", "bag"), default="reliable",
                        help="publisher QoS: reliable (default), best_effort, or as recorded in the bag")
    parser.add_argument("--qos-depth", type=int, default=100,
                        help="keep-last depth of every publisher (default 100); 0 = keep all, so a lagging "
                             "reliable subscriber loses nothing (memory grows instead)")
    parser.add_argument("-d", "--delay", type=float, default=0.0, metavar="SEC",
                        help="sleep this long after creating the publishers, before playing")
    parser.add_argument("--wait-for-subscribers", type=int, default=0, metavar="N",
                        help="wait until every played topic has N subscribers (timeout --wait-timeout)")
    parser.add_argument("--wait-timeout", type=float, default=30.0, metavar="SEC")
    parser.add_argument("--node-name", default="dsmnet_replay")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress line")


def options_from_args(args: argparse.Namespace) -> ReplayOptions:
    options = ReplayOptions(
        rate=args.rate, fast=args.fast, topics=args.topics, remap=parse_remaps(args.remap),
        start_offset_s=args.start_offset, duration_s=args.duration, loop=args.loop, clock_hz=args.clock,
        qos=args.qos, qos_depth=args.qos_depth, delay_s=args.delay,
        wait_for_subscribers=args.wait_for_subscribers, wait_timeout_s=args.wait_timeout, node_name=args.node_name)
    options.validate()
    return options


def run(args: argparse.Namespace) -> int:
    options = options_from_args(args)
    stats = play_bag(args.bag, options, progress=not args.quiet)
    if stats is None:
        print("replay: interrupted before playback started", file=sys.stderr)
        return 0
    topics = ", ".join(f"{t} {n}" for t, n in sorted(stats.per_topic.items()))
    state = "interrupted after" if stats.interrupted else "published"
    print(f"replay: {state} {stats.messages} messages ({stats.bytes / 1e6:.1f} MB) in {stats.wall_s:.2f} s"
          f"{f' over {stats.loops} loops' if stats.loops > 1 else ''}: {topics or 'nothing'}")
    return 0
