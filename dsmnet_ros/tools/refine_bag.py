"""``dsmnet refine-bag IN --out OUT``: refine a whole bag offline with the node's pipeline core.

Every cloud and odometry message of the bag goes, in record-time order and with nothing dropped
for lack of time, through :class:`dsmnet_ros.pipeline.session.RefinerSession`, the ingestion
object the ``refiner`` node's worker drives; messages become records with the same
:mod:`dsmnet_ros.pipeline.records` functions the node uses, and the session applies the same
frame rule, deskew policy and drop accounting, so the refined poses and map equal the node's for
the same input (``test/test_parity.py``, ``test/test_session_parity.py``). The only drops are by
policy (malformed or empty clouds, clouds without odometry, a frame that cannot be resolved,
...); they are counted and reported. A cloud whose time field cannot be used is kept and not
deskewed (``bad_point_times`` in the summary), as in the node.

Outputs (each complete or absent; nothing is left behind when the run fails or is interrupted):

* ``OUT`` -- an MCAP (one ``.mcap`` file, or a rosbag2 directory if OUT has no ``.mcap`` suffix)
  with the node's output topics under ``--namespace`` (default ``/refiner``): ``cloud`` (each
  refined window cloud, map frame), ``path`` (refined keyframe poses after each window),
  ``odometry`` (every input odometry pose moved into the map frame), ``map`` (the final
  voxel-fused map, once) and ``surface`` (the final fused backend surfaces, once); with
  ``--copy-input`` the input topics too;
* ``--map`` -- the map as binary PLY (x, y, z, count per voxel), as the node's ``~/save_map``;
* ``--surface`` -- the surface (the backends' fused window surfaces: DSMNet's PCS samples, MLS
  points; the node's ``~/surface``) as binary PLY of the same layout, as ``~/save_map``'s
  ``surface.ply``;
* ``--trajectory`` -- the refined keyframe poses ``T_map_sensor`` in TUM format.

Topic detection (:func:`detect_topics`): topics under a ground-truth namespace (a ``gt`` or
``ground_truth`` segment, as in the simulator's ``/gt/odom``) are never taken by default. When
one candidate is left it is taken; when several are, the one with the most messages is taken
(then the shortest name) and the summary says which and why. ``--strict-topics`` stops with the
list of candidates whenever the bag has more than one, as refine-bag did before.

Settings: ``--profile`` (default: the config's ``profile``, ``auto``) picks the settings for the
scale (:mod:`dsmnet_ros.pipeline.profiles`); ``--config`` values that differ from the built-in
defaults and every ``--set`` win over the profile. The summary names the profile in force and
prints the core's warnings about settings that cannot work.
"""
from __future__ import annotations

import argparse
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dsmnet_ros.config import PROFILE_CHOICES, RefinerConfig, apply_flat, load_config
from dsmnet_ros.errors import DsmnetError, InputFileError
from dsmnet_ros.io.atomic import check_replaceable, discard
from dsmnet_ros.io.bags import BagReader, BagWriter, open_bag
from dsmnet_ros.io.ply import write_ply
from dsmnet_ros.io.trajectory import write_tum
from dsmnet_ros.pipeline.frames import StaticTransforms
from dsmnet_ros.pipeline.records import MalformedMessageError, cloud_record, odometry_record
from dsmnet_ros.pipeline.session import NOTE, RefinerSession
from dsmnet_ros.tools.progress import progress_bar

CLOUD_TYPE = "sensor_msgs/msg/PointCloud2"
ODOM_TYPE = "nav_msgs/msg/Odometry"
PATH_TYPE = "nav_msgs/msg/Path"
TF_TYPE = "tf2_msgs/msg/TFMessage"


class RefineBagError(DsmnetError):
    """refine-bag cannot run as asked (topic choice, output path, options)."""


@dataclass
class RefineSummary:
    """What one refine-bag run read, produced and dropped."""

    points_topic: str
    odom_topic: str
    topic_notes: list[str] = field(default_factory=list)
    profile: str = ""
    warnings: list[str] = field(default_factory=list)
    clouds: int = 0
    odometry: int = 0
    keyframes: int = 0
    windows: int = 0
    map_points: int = 0
    surface_points: int = 0
    drops: dict[str, int] = field(default_factory=dict)
    #: the pose graph: registration factors kept, refused by the quality gate, loop closures
    #: kept and removed again, keyframes re-fused into the map after they moved
    graph: dict[str, int] = field(default_factory=dict)
    #: one-time frame notes (an extrinsic applied, a frame mismatch) and /tf_static problems
    notes: list[str] = field(default_factory=list)
    #: clouds whose per-point time field could not be used: kept, not deskewed (as in the node)
    bad_point_times: int = 0
    #: clouds deskewed with their per-point times
    deskewed: int = 0
    wall_s: float = 0.0
    outputs: list[Path] = field(default_factory=list)

    @property
    def frames_per_s(self) -> float:
        return self.clouds / self.wall_s if self.wall_s > 0 else 0.0


#: a topic with one of these namespace segments carries ground truth: never taken by default
GROUND_TRUTH_SEGMENTS = frozenset({"gt", "ground_truth", "groundtruth"})


def is_ground_truth_topic(topic: str) -> bool:
    """Whether ``topic`` lies under a ground-truth namespace (``/gt/odom``, ``/robot/ground_truth/odom``)."""
    return any(segment.lower() in GROUND_TRUTH_SEGMENTS for segment in topic.strip("/").split("/")[:-1])


def detect_topics(bag: BagReader, points_topic: str | None = None, odom_topic: str | None = None, *,
                  strict: bool = False, notes: list[str] | None = None) -> tuple[str, str]:
    """The (cloud, odometry) topics to refine: the given ones (checked) or the detected ones.

    Detection skips ground-truth topics (:func:`is_ground_truth_topic`); of several remaining
    candidates it takes the one with the most messages (then the shortest, then the first name)
    and appends to ``notes`` which one it took and why. ``strict``: several candidates of a type
    (ground truth included) are an error that lists them, as before issue 16.
    """
    return (_pick_topic(bag, points_topic, CLOUD_TYPE, "--points-topic", strict=strict, notes=notes),
            _pick_topic(bag, odom_topic, ODOM_TYPE, "--odom-topic", strict=strict, notes=notes))


def _pick_topic(bag: BagReader, chosen: str | None, msgtype: str, option: str, *, strict: bool = False,
                notes: list[str] | None = None) -> str:
    topics = bag.topics
    if chosen is not None:
        if chosen not in topics:
            raise RefineBagError(f"bag {str(bag.path)!r} has no topic {chosen!r} ({option}); "
                                 f"its {msgtype} topics: {', '.join(bag.topics_of_type(msgtype)) or 'none'}")
        if topics[chosen].msgtype != msgtype:
            raise RefineBagError(f"{option} {chosen!r} is a {topics[chosen].msgtype} topic, not {msgtype}")
        return chosen
    candidates = bag.topics_of_type(msgtype)
    if not candidates:
        raise RefineBagError(f"bag {str(bag.path)!r} has no {msgtype} topic "
                             f"(topics: {', '.join(f'{t} [{s.msgtype}]' for t, s in topics.items()) or 'none'})")
    listing = ", ".join(f"{t} ({topics[t].count} msgs)" for t in candidates)
    if len(candidates) > 1 and strict:
        raise RefineBagError(f"bag {str(bag.path)!r} has {len(candidates)} {msgtype} topics: {listing}; "
                             f"choose one with {option}")
    usable = [t for t in candidates if not is_ground_truth_topic(t)]
    if not usable:
        raise RefineBagError(f"bag {str(bag.path)!r} has only ground-truth {msgtype} topics ({listing}); "
                             f"pass {option} to refine one of them anyway")
    skipped = [t for t in candidates if t not in usable]
    why_skipped = f"; skipped ground truth {', '.join(skipped)}" if skipped else ""
    if len(usable) == 1:
        if skipped and notes is not None:
            notes.append(f"{msgtype}: took {usable[0]}{why_skipped} (choose with {option})")
        return usable[0]
    taken = sorted(usable, key=lambda t: (-topics[t].count, len(t), t))[0]
    if notes is not None:
        notes.append(f"{msgtype}: took {taken} of {', '.join(f'{t} ({topics[t].count} msgs)' for t in usable)}: "
                     f"the one with the most messages{why_skipped} (choose with {option}; "
                     f"--strict-topics stops instead)")
    return taken


def read_static_transforms(bag: BagReader, statics: StaticTransforms | None = None) -> tuple[StaticTransforms,
                                                                                             list[str]]:
    """Every transform on the bag's ``/tf_static`` topics (tf2_msgs/TFMessage), read before the
    rest: static transforms hold for the whole bag, whenever they were recorded. Returns the
    transforms and a note per malformed one (skipped)."""
    from msgs_adapters import MsgsAdapterError, T_from_transform

    statics = statics if statics is not None else StaticTransforms()
    notes: list[str] = []
    topics = [t for t in bag.topics_of_type(TF_TYPE) if t.rstrip("/").endswith("tf_static")]
    for record in bag.messages(topics=topics) if topics else ():
        for tf in record.message.transforms:
            try:
                statics.set(tf.header.frame_id, tf.child_frame_id, T_from_transform(tf.transform))
            except (MsgsAdapterError, ValueError, TypeError, AttributeError) as err:
                notes.append(f"skipped a malformed {record.topic} transform {tf.header.frame_id!r} -> "
                             f"{tf.child_frame_id!r}: {err}")
    return statics, notes


def session_for_bag(config: RefinerConfig, bag: BagReader) -> tuple[RefinerSession, list[str]]:
    """The session (the node's pipeline: frame rule, deskew, drops) with the bag's /tf_static."""
    session = RefinerSession(config)
    _, notes = read_static_transforms(bag, session.statics)
    return session, notes


def _stem(out_path: Path) -> str:
    return out_path.name[: -len(".mcap")] if out_path.name.endswith(".mcap") else out_path.name


def default_side_paths(out_path: Path) -> tuple[Path, Path]:
    """Default map PLY and TUM paths beside OUT: ``<stem>_map.ply``, ``<stem>_trajectory.tum``."""
    stem = _stem(out_path)
    return out_path.with_name(f"{stem}_map.ply"), out_path.with_name(f"{stem}_trajectory.tum")


def default_surface_path(out_path: Path) -> Path:
    """Default surface PLY path beside OUT: ``<stem>_surface.ply``."""
    return out_path.with_name(f"{_stem(out_path)}_surface.ply")


class _OutputTopics:
    """Builds the refined messages (rosbags classes of the writer's typestore) and writes them."""

    def __init__(self, writer: BagWriter, namespace: str, config: RefinerConfig) -> None:
        self.writer = writer
        self.types = writer.typestore.types
        self.typestore = writer.typestore
        self.config = config
        ns = "/" + namespace.strip("/") if namespace.strip("/") else ""
        self.cloud_topic, self.path_topic = f"{ns}/cloud", f"{ns}/path"
        self.odom_topic, self.map_topic = f"{ns}/odometry", f"{ns}/map"
        self.surface_topic = f"{ns}/surface"
        for topic, msgtype in ((self.cloud_topic, CLOUD_TYPE), (self.path_topic, PATH_TYPE),
                               (self.odom_topic, ODOM_TYPE), (self.map_topic, CLOUD_TYPE),
                               (self.surface_topic, CLOUD_TYPE)):
            writer.add_topic(topic, msgtype)

    def cloud(self, record_ns: int, stamp_ns: int, points_map: np.ndarray, topic: str | None = None) -> None:
        from msgs_adapters import create_cloud_xyz32, header_from

        header = header_from(self.config.frames.map_frame, int(stamp_ns), self.types[CLOUD_TYPE],
                             typestore=self.typestore)
        msg = create_cloud_xyz32(header, np.asarray(points_map, dtype=np.float32),
                                 msg_cls=self.types[CLOUD_TYPE], typestore=self.typestore)
        self.writer.write(topic or self.cloud_topic, record_ns, msg)

    def path(self, record_ns: int, stamp_ns: int, stamps_ns: np.ndarray, poses: np.ndarray) -> None:
        from msgs_adapters import path_from_poses

        msg = path_from_poses(zip((int(s) for s in stamps_ns), poses), frame_id=self.config.frames.map_frame,
                              msg_cls=self.types[PATH_TYPE], typestore=self.typestore, stamp_ns=int(stamp_ns))
        self.writer.write(self.path_topic, record_ns, msg)

    def odometry(self, record_ns: int, input_msg: Any, T_map_sensor: np.ndarray) -> None:
        from msgs_adapters import odometry_from_T, stamp_ns_from_header, twist_from_odometry

        stamp_ns = stamp_ns_from_header(input_msg.header)
        child = self.config.frames.sensor_frame or input_msg.child_frame_id
        msg = odometry_from_T(T_map_sensor, stamp_ns=stamp_ns, frame_id=self.config.frames.map_frame,
                              child_frame_id=child, msg_cls=self.types[ODOM_TYPE], typestore=self.typestore,
                              covariance=np.asarray(input_msg.pose.covariance, dtype=np.float64),
                              twist=twist_from_odometry(input_msg),  # body-frame twist: unchanged
                              twist_covariance=np.asarray(input_msg.twist.covariance, dtype=np.float64))
        self.writer.write(self.odom_topic, record_ns, msg)


def refine_bag(in_path: str | os.PathLike[str], out_path: str | os.PathLike[str], *,
               config: RefinerConfig | None = None, points_topic: str | None = None,
               odom_topic: str | None = None, map_path: str | os.PathLike[str] | None = None,
               trajectory_path: str | os.PathLike[str] | None = None, namespace: str = "/refiner",
               copy_input: bool = False, overwrite: bool = False, progress: bool = False,
               strict_topics: bool = False, surface_path: str | os.PathLike[str] | None = None) -> RefineSummary:
    """Refine the bag at ``in_path`` and write OUT, the PLY map, the PLY surface and the TUM
    trajectory.

    ``config``: the refiner configuration (default :class:`RefinerConfig`, i.e. what the node
    uses without a params file); its ``profile`` is applied by the core. ``strict_topics``: see
    :func:`detect_topics`. Returns the :class:`RefineSummary`. Raises
    :class:`~dsmnet_ros.errors.DsmnetError` subclasses for every user error; on any failure
    no output remains.
    """
    started = time.perf_counter()
    config = (config or RefinerConfig()).validate()
    in_path, out_path = Path(in_path), Path(out_path)
    default_map, default_traj = default_side_paths(out_path)
    map_path = Path(map_path) if map_path is not None else default_map
    trajectory_path = Path(trajectory_path) if trajectory_path is not None else default_traj
    surface_path = Path(surface_path) if surface_path is not None else default_surface_path(out_path)
    outputs = [out_path, map_path, trajectory_path, surface_path]
    if len({p.resolve() for p in outputs}) != len(outputs):
        raise RefineBagError(f"--out, --map, --trajectory and --surface must be four different paths, got "
                             f"{', '.join(map(str, outputs))}")
    if in_path.resolve() in {p.resolve() for p in outputs}:
        raise RefineBagError(f"an output path equals the input bag {str(in_path)!r}")
    if not overwrite:
        existing = [str(p) for p in outputs if p.exists()]
        if existing:
            raise RefineBagError(f"output exists already: {', '.join(existing)} (pass --overwrite)")
    else:  # replace only what refine-bag itself writes, never a user's folder or file
        for path, kind, option in ((out_path, "bag", "--out"), (map_path, "ply", "--map"),
                                   (trajectory_path, "tum", "--trajectory"), (surface_path, "ply", "--surface")):
            check_replaceable(path, kind, option=option)

    written: list[Path] = []
    with open_bag(in_path) as bag:
        topic_notes: list[str] = []
        points_topic, odom_topic = detect_topics(bag, points_topic, odom_topic, strict=strict_topics,
                                                 notes=topic_notes)
        summary = RefineSummary(points_topic, odom_topic, topic_notes=topic_notes)
        topics = bag.topics
        total = topics[points_topic].count + topics[odom_topic].count
        read_topics = list(topics) if copy_input else [points_topic, odom_topic]
        bar = progress_bar(total, progress, unit="msg", desc="refine-bag")
        try:
            with BagWriter(out_path, overwrite=overwrite) as writer:
                out = _OutputTopics(writer, namespace, config)
                copied: set[str] = set()
                session, summary.notes = session_for_bag(config, bag)
                last_record_ns = bag.start_ns
                for record in bag.messages(topics=read_topics):
                    last_record_ns = record.stamp_ns
                    if copy_input:
                        if record.topic not in copied:
                            writer.add_topic(record.topic, record.msgtype,
                                             topics[record.topic].qos or None,
                                             msgdef=None if bag.ros2_msgtype_known(record.msgtype)
                                             else bag.msgdef(record.msgtype))
                            copied.add(record.topic)
                        writer.write(record.topic, record.stamp_ns, record.cdr)
                    if record.topic not in (odom_topic, points_topic):
                        continue
                    bar.update(1)
                    try:
                        if record.topic == odom_topic:
                            summary.odometry += 1
                            odom = odometry_record(record.message)
                        else:
                            summary.clouds += 1
                            cloud = cloud_record(record.message, point_times=session.wants_point_times)
                    except MalformedMessageError as err:
                        session.drop("malformed", f"{record.topic}: {err}")
                        continue
                    if record.topic == odom_topic:
                        out.odometry(record.stamp_ns, record.message, session.correct(odom.T_odom_sensor))
                        windows = session.add_odometry(odom)
                    else:
                        windows = session.add_cloud(cloud)
                    _write_windows(out, session, windows, record.stamp_ns)
                _write_windows(out, session, session.flush(), last_record_ns)
                view = session.map_view()
                stamps, poses = session.trajectory()
                if not len(stamps):  # nothing refined: write nothing, and say why
                    raise RefineBagError(_why_nothing(bag, points_topic, odom_topic, summary, session))
                final_stamp = int(stamps[-1]) if len(stamps) else last_record_ns
                out.cloud(last_record_ns, final_stamp, view.points, topic=out.map_topic)
                # the side files are written inside the bag's 'with', so a failure removes them all
                write_ply(map_path, view.points, count=view.counts)
                written.append(map_path)
                surface = session.surface_view()
                out.cloud(last_record_ns, final_stamp, surface.points, topic=out.surface_topic)
                write_ply(surface_path, surface.points, count=surface.counts)
                written.append(surface_path)
                write_tum(trajectory_path, stamps, poses)
                written.append(trajectory_path)
        except BaseException:
            discard(written)
            raise
        finally:
            bar.close()
    counters = session.counters()
    summary.keyframes = counters.keyframes
    summary.windows = counters.windows
    summary.map_points = int(len(view.points))
    summary.surface_points = int(len(surface.points))
    summary.drops = {k: v for k, v in counters.drops.items() if v}
    summary.graph = {"registration_factors": counters.registration_factors,
                     "gate_rejected": counters.gate_rejected, "loop_closures": counters.loop_closures,
                     "loops_rejected": counters.loops_rejected, "refused_keyframes": counters.refused_keyframes,
                     "relocations": counters.relocations, "loops_skipped": counters.loops_skipped,
                     "glitches_dropped": counters.glitches_dropped, "drift_refuted": counters.drift_refuted}
    summary.bad_point_times = session.bad_point_times
    summary.deskewed = counters.deskewed
    choice = session.profile_choice
    summary.profile = choice.describe() if choice else config.profile
    events = session.drain_events()
    summary.warnings = [message for kind, message in events if kind == "settings"]
    summary.notes += [message for kind, message in events if kind == NOTE]
    summary.wall_s = time.perf_counter() - started
    summary.outputs = outputs
    return summary


def _why_nothing(bag: BagReader, points_topic: str, odom_topic: str, summary: RefineSummary,
                 session: RefinerSession) -> str:
    """One line on why no cloud became a keyframe (stamps that never overlap, every cloud dropped)."""
    from msgs_adapters import MsgsAdapterError, stamp_ns_from_header

    spans: dict[str, list[int]] = {points_topic: [], odom_topic: []}
    for record in bag.messages(topics=[points_topic, odom_topic]):
        try:
            spans[record.topic].append(stamp_ns_from_header(record.message.header))
        except (MsgsAdapterError, ValueError, TypeError, AttributeError):
            continue

    def span(topic: str) -> str:
        values = spans[topic]
        return f"{min(values) / 1e9:.3f}..{max(values) / 1e9:.3f} s" if values else "none"

    clouds, odom = spans[points_topic], spans[odom_topic]
    drops = ", ".join(f"{k} {v}" for k, v in sorted(session.counters().drops.items()) if v) or "none"
    if clouds and odom and (max(clouds) < min(odom) or min(clouds) > max(odom)):
        why = (f"the cloud stamps ({points_topic}: {span(points_topic)}) and the odometry stamps "
               f"({odom_topic}: {span(odom_topic)}) never overlap")
    elif not clouds or not odom:
        why = f"{summary.clouds} clouds and {summary.odometry} odometry messages had usable stamps"
    else:
        why = (f"every cloud was dropped (clouds {span(points_topic)}, odometry {span(odom_topic)})")
    return f"produced nothing: no cloud became a keyframe: {why}; drops: {drops}; no output written"


def _write_windows(out: _OutputTopics, session: RefinerSession, windows: Sequence[Any], record_ns: int) -> None:
    if not windows:
        return
    stamps, poses = session.trajectory()
    for window in windows:
        out.cloud(record_ns, window.stamp_ns, window.points_map)
        # the path as the node publishes it: every keyframe so far, refined where refined
        upto = int(np.searchsorted(stamps, window.stamp_ns, side="right"))
        out.path(record_ns, window.stamp_ns, stamps[:upto], poses[:upto])


def config_from_args(args: argparse.Namespace) -> RefinerConfig:
    """--config FILE, then --set key=value overrides, then --backend, then --profile (the core
    applies the profile under the values set here: see :mod:`dsmnet_ros.pipeline.profiles`)."""
    import yaml

    from dsmnet_ros.pipeline.profiles import mark_user_set

    config = load_config(args.config) if args.config else RefinerConfig()
    overrides: dict[str, Any] = {}
    for item in args.set:
        key, sep, text = item.partition("=")
        if not sep or not key:
            raise RefineBagError(f"--set expects KEY=VALUE (dotted config name), got {item!r}")
        try:
            overrides[key.strip()] = yaml.safe_load(text)
        except yaml.YAMLError as err:
            raise RefineBagError(f"--set {key}: value {text!r} is not valid YAML") from err
    if args.backend:
        overrides["backend.name"] = args.backend
    if getattr(args, "profile", None):
        overrides["profile"] = args.profile
    apply_flat(config, overrides)
    mark_user_set(config, overrides)
    return config.validate()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bag", help="input bag: rosbag2 directory, .db3, .mcap or ROS 1 .bag")
    parser.add_argument("-o", "--out", required=True,
                        help="output MCAP: a .mcap file, or a rosbag2 directory (MCAP storage) otherwise")
    parser.add_argument("--map", default=None, help="map PLY (default: <out>_map.ply beside OUT)")
    parser.add_argument("--trajectory", default=None,
                        help="refined keyframe trajectory, TUM (default: <out>_trajectory.tum)")
    parser.add_argument("--surface", default=None,
                        help="surface PLY: the backends' fused window surfaces (default: <out>_surface.ply)")
    parser.add_argument("--points-topic", default=None, help="PointCloud2 topic (auto-detected when unique)")
    parser.add_argument("--odom-topic", default=None,
                        help="nav_msgs/Odometry topic (default: detected; ground truth such as /gt/odom "
                             "is never taken, of several the one with the most messages)")
    parser.add_argument("--strict-topics", action="store_true",
                        help="stop when the bag has several candidate topics of a type instead of choosing")
    parser.add_argument("--profile", choices=PROFILE_CHOICES, default=None,
                        help="settings for the scale: object, vehicle or auto (chosen from the first "
                             "cloud); default: the config's profile (auto). --config values and --set win")
    parser.add_argument("--config", default=None,
                        help="refiner YAML (plain or ros__parameters form, e.g. config/refiner.yaml)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override one config value, e.g. --set window.size=7 (repeatable)")
    parser.add_argument("--backend", default=None, help="shortcut for --set backend.name=NAME")
    parser.add_argument("--namespace", default="/refiner", help="namespace of the output topics (default /refiner)")
    parser.add_argument("--copy-input", action="store_true", help="copy every input topic into OUT as well")
    parser.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    config = config_from_args(args)
    try:
        summary = refine_bag(args.bag, args.out, config=config, points_topic=args.points_topic,
                             odom_topic=args.odom_topic, map_path=args.map, trajectory_path=args.trajectory,
                             namespace=args.namespace, copy_input=args.copy_input, overwrite=args.overwrite,
                             progress=not args.quiet, strict_topics=args.strict_topics,
                             surface_path=args.surface)
    except OSError as err:
        raise InputFileError(f"cannot write outputs: {err}") from err
    drops = ", ".join(f"{k} {v}" for k, v in sorted(summary.drops.items())) or "none"
    for note in summary.topic_notes:
        print(f"refine-bag: topics: {note}")
    print(f"refine-bag: profile {summary.profile}")
    for warning in summary.warnings:
        print(f"refine-bag: warning: {warning}")
    print(f"refine-bag: {summary.clouds} clouds ({summary.points_topic}) + {summary.odometry} odometry "
          f"({summary.odom_topic}) -> {summary.keyframes} keyframes, {summary.windows} windows, "
          f"map {summary.map_points} points, surface {summary.surface_points} points in {summary.wall_s:.1f} s "
          f"({summary.frames_per_s:.1f} frames/s); "
          f"dropped by policy: {drops}")
    g = summary.graph
    if g:
        print(f"refine-bag: graph: {g['registration_factors']} registration factors "
              f"({g['gate_rejected']} refused by the quality gate), {g['loop_closures']} loop closures "
              f"({g['loops_rejected']} removed as inconsistent, {g['loops_skipped']} attempts skipped on "
              f"agreed stretches), {g['refused_keyframes']} keyframes re-fused, "
              f"{g['relocations']} re-localised after a jump of the input, "
              f"{g.get('glitches_dropped', 0)} glitches of the input dropped"
              + (", the input's drift-free anchors loosened after loop closures measured it far off"
                 if g.get("drift_refuted") else ""))
    if summary.bad_point_times:
        print(f"refine-bag: {summary.bad_point_times} clouds with an unusable per-point time field: kept, "
              "not deskewed")
    for note in summary.notes:
        print(f"refine-bag: note: {note}")
    print("refine-bag: wrote " + ", ".join(str(p) for p in summary.outputs))
    return 0
