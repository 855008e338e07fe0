"""Reading and writing ROS bags without ROS: rosbag2 (sqlite3 / MCAP), bare .db3 / .mcap, ROS 1 .bag.

Reading goes through ``rosbags.highlevel.AnyReader`` with the ROS 2 Jazzy typestore as the default
for bags that carry no message definitions::

    with open_bag("capture.mcap") as bag:
        print(bag.topics)                      # {topic: TopicSummary(msgtype, count, qos, ...)}
        for record in bag.messages(topics=["/points"]):
            record.stamp_ns, record.rawdata    # bag record time (int ns), serialized bytes
            cloud = record.message             # deserialized on first access only

Writing goes through :class:`BagWriter`: a rosbag2 directory (``storage='mcap'`` or ``'sqlite3'``)
or, when the path ends in ``.mcap``, one MCAP file written with the ``mcap`` library and
``ros2msg`` schemas generated from the typestore (rosbags, ``mcap-ros2-support`` and Foxglove read
it). Output is atomic: it is written under a temporary name and renamed at close; an exception
inside the ``with`` block leaves no output at all.

Every failure a user can cause (missing, corrupt or truncated bag, unknown message type, missing
topic) raises :class:`BagError`, an :class:`~dsmnet_ros.errors.InputFileError`, whose message
names the bag and the problem. This module is ROS-free: it never imports rclpy.
"""
from __future__ import annotations

import contextlib
import functools
import os
import shutil
import tempfile
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from io import StringIO
from pathlib import Path
from types import TracebackType
from typing import Any

from rosbags.highlevel import AnyReader
from rosbags.interfaces import (
    Connection,
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

from dsmnet_ros.errors import InputFileError
from dsmnet_ros.io.atomic import atomic_path, deferred_signals
from dsmnet_ros.io.msg_migrate import ros1_to_cdr_converter

#: Storage plugins BagWriter can write into a rosbag2 directory.
STORAGES = ("mcap", "sqlite3")
#: File suffixes open_bag accepts for a bare storage file.
BAG_SUFFIXES = (".mcap", ".db3", ".bag")


class BagError(InputFileError):
    """A bag is missing, corrupt or truncated, or lacks a topic or message type asked for."""


@functools.lru_cache(maxsize=1)
def default_typestore() -> Typestore:
    """The ROS 2 Jazzy typestore (shared; do not register types into it, use a fresh one)."""
    return get_typestore(Stores.ROS2_JAZZY)


def reliable_qos(depth: int = 10) -> Qos:
    """A reliable, volatile, keep-last QoS profile (what ``ros2 bag record`` stores for most topics)."""
    never = QosTime(sec=0, nsec=0)
    return Qos(
        history=QosHistory.KEEP_LAST,
        depth=depth,
        reliability=QosReliability.RELIABLE,
        durability=QosDurability.VOLATILE,
        deadline=never,
        lifespan=never,
        liveliness=QosLiveliness.AUTOMATIC,
        liveliness_lease_duration=never,
        avoid_ros_namespace_conventions=False,
    )


# --------------------------------------------------------------------------------------------
# reading
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TopicSummary:
    """One topic of a bag: its message type, message count and the QoS profiles it was offered with."""

    topic: str
    msgtype: str
    count: int
    qos: tuple[Qos, ...] = ()


class BagMessage:
    """One message of a bag.

    ``stamp_ns`` is the bag's record (log) time in integer nanoseconds, not ``header.stamp``.
    ``rawdata`` is the bytes as stored: CDR for rosbag2/MCAP, ROS 1 serialization for ``.bag``
    (:attr:`cdr` always gives CDR). ``message`` deserializes on first access.
    """

    __slots__ = ("topic", "msgtype", "stamp_ns", "rawdata", "_bag", "_message")

    def __init__(self, bag: BagReader, topic: str, msgtype: str, stamp_ns: int, rawdata: bytes) -> None:
        self.topic = topic
        self.msgtype = msgtype
        self.stamp_ns = stamp_ns
        self.rawdata = rawdata
        self._bag = bag
        self._message: object | None = None

    @property
    def message(self) -> Any:
        """The deserialized message (a rosbags dataclass), decoded once and cached."""
        if self._message is None:
            self._message = self._bag.deserialize(self.rawdata, self.msgtype)
        return self._message

    @property
    def cdr(self) -> bytes:
        """The message as little-endian CDR bytes, what a ROS 2 publisher sends."""
        return self._bag.to_cdr(self.rawdata, self.msgtype)

    def __repr__(self) -> str:
        return (f"BagMessage(topic={self.topic!r}, msgtype={self.msgtype!r}, stamp_ns={self.stamp_ns}, "
                f"{len(self.rawdata)} B)")


def _resolve_bag_path(path: str | os.PathLike[str]) -> Path:
    """Map what a user may pass (directory, metadata.yaml, bare file) onto what AnyReader opens."""
    bag_path = Path(path)
    if not bag_path.exists():
        raise BagError(f"bag {str(bag_path)!r} does not exist")
    if bag_path.is_dir():
        if (bag_path / "metadata.yaml").is_file():
            return bag_path
        storage_files = sorted(p for p in bag_path.iterdir() if p.suffix in (".mcap", ".db3"))
        if len(storage_files) == 1:
            return storage_files[0]
        raise BagError(f"bag directory {str(bag_path)!r} has no metadata.yaml"
                       + (f" and {len(storage_files)} storage files" if storage_files else " and no .mcap/.db3 file"))
    if bag_path.name == "metadata.yaml":
        return bag_path.parent
    if bag_path.suffix not in BAG_SUFFIXES:
        raise BagError(f"bag {str(bag_path)!r}: unknown bag format (expected a rosbag2 directory, "
                       f"or a file ending in {', '.join(BAG_SUFFIXES)})")
    return bag_path


class BagReader:
    """A context-managed reader over one bag; create it with :func:`open_bag`."""

    def __init__(self, path: str | os.PathLike[str], *, typestore: Typestore | None = None) -> None:
        self.path = Path(path)
        self._resolved = _resolve_bag_path(self.path)
        self._fallback_typestore = typestore or default_typestore()
        self._reader: AnyReader | None = None
        self._converters: dict[str, Any] = {}
        self._typestore: Typestore | None = None   # set by open(), kept after close()
        self._is2: bool | None = None

    # -- lifecycle ---------------------------------------------------------------------------
    def open(self) -> BagReader:
        reader = AnyReader([self._resolved], default_typestore=self._fallback_typestore)
        try:
            reader.open()
        except Exception as err:  # noqa: BLE001 - parsers of corrupt files raise anything
            hint = ""
            if self._resolved.suffix == ".mcap":
                repaired = self._resolved.with_name(self._resolved.stem + "_repaired.mcap")
                hint = (f"; if the recording was cut off, 'dsmnet repair-bag {self._resolved} {repaired}' "
                        "recovers what came before the cut")
            raise BagError(f"bag {str(self.path)!r} cannot be read (corrupt or truncated?): "
                           f"{_one_line(err).rstrip('.')}{hint}") from err
        self._reader = reader
        self._add_missing_types()
        # kept past close(), so BagMessages read earlier can still be decoded
        self._typestore = reader.typestore
        self._is2 = reader.is2
        return self

    def close(self) -> None:
        if self._reader is not None:
            reader, self._reader = self._reader, None
            with contextlib.suppress(Exception):
                reader.close()

    def __enter__(self) -> BagReader:
        return self.open() if self._reader is None else self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def _add_missing_types(self) -> None:
        """Register types a bag uses but does not define (older rosbag2 files) from the fallback store."""
        reader = self._require_open()
        missing = {c.msgtype for c in reader.connections} - set(reader.typestore.fielddefs)
        known = {t: self._fallback_typestore.fielddefs[t] for t in missing if t in self._fallback_typestore.fielddefs}
        if known:
            # register() also needs the nested types; the fallback store has them all
            reader.typestore.register({k: v for k, v in self._fallback_typestore.fielddefs.items()
                                       if k not in reader.typestore.fielddefs})

    def _require_open(self) -> AnyReader:
        if self._reader is None:
            raise BagError(f"bag {str(self.path)!r} is not open (use 'with open_bag(...)')")
        return self._reader

    # -- metadata ----------------------------------------------------------------------------
    @property
    def is_ros1(self) -> bool:
        """True for a ROS 1 ``.bag`` (its raw bytes are ROS 1 serialized, not CDR)."""
        return not self._require_open().is2

    @property
    def typestore(self) -> Typestore:
        """The typestore the bag's messages deserialize with (its own definitions first)."""
        return self._require_open().typestore

    @property
    def topics(self) -> dict[str, TopicSummary]:
        """``{topic: TopicSummary}``, sorted by topic name."""
        reader = self._require_open()
        summaries: dict[str, TopicSummary] = {}
        for connection in sorted(reader.connections, key=lambda c: c.topic):
            qos = tuple(getattr(connection.ext, "offered_qos_profiles", None) or ())
            previous = summaries.get(connection.topic)
            count = connection.msgcount + (previous.count if previous else 0)
            summaries[connection.topic] = TopicSummary(connection.topic, connection.msgtype, count,
                                                       qos or (previous.qos if previous else ()))
        return summaries

    @property
    def message_count(self) -> int:
        return int(self._require_open().message_count)

    @property
    def start_ns(self) -> int:
        """Record time of the first message (ns); 0 for an empty bag."""
        reader = self._require_open()
        return int(reader.start_time) if reader.message_count else 0

    @property
    def end_ns(self) -> int:
        """Record time of the last message (ns); 0 for an empty bag."""
        reader = self._require_open()
        # rosbags' end_time is one past the last message
        return int(reader.end_time) - 1 if reader.message_count else 0

    @property
    def duration_ns(self) -> int:
        return self.end_ns - self.start_ns if self.message_count else 0

    def msgdef(self, msgtype: str) -> str:
        """The ROS 2 ``.msg`` definition text of ``msgtype`` (with nested ``MSG:`` sections)."""
        try:
            text, _ = self.typestore.generate_msgdef(msgtype, ros_version=2)
        except Exception as err:  # noqa: BLE001
            raise BagError(f"bag {str(self.path)!r}: unknown message type {msgtype!r}") from err
        return text

    def topics_of_type(self, *msgtypes: str) -> list[str]:
        """Topics whose message type is one of ``msgtypes`` (sorted)."""
        return [t for t, s in self.topics.items() if s.msgtype in msgtypes]

    # -- messages ----------------------------------------------------------------------------
    def messages(self, topics: Iterable[str] | None = None, *, start_ns: int | None = None,
                 stop_ns: int | None = None) -> Iterator[BagMessage]:
        """Messages in record-time order, optionally only ``topics`` and ``start_ns <= t < stop_ns``.

        Raises BagError for a topic the bag lacks, and for a bag found truncated or corrupt while
        reading (with the number of messages read before the fault).
        """
        reader = self._require_open()
        connections: Sequence[Connection] = reader.connections
        if topics is not None:
            wanted = list(dict.fromkeys(topics))
            present = {c.topic for c in reader.connections}
            missing = [t for t in wanted if t not in present]
            if missing:
                raise BagError(f"bag {str(self.path)!r} has no topic {', '.join(map(repr, missing))} "
                               f"(topics: {', '.join(sorted(present)) or 'none'})")
            connections = [c for c in reader.connections if c.topic in set(wanted)]
            if not connections:
                return
        read = 0
        iterator = reader.messages(connections=connections, start=start_ns, stop=stop_ns)
        while True:
            try:
                connection, stamp_ns, rawdata = next(iterator)
            except StopIteration:
                return
            except Exception as err:  # noqa: BLE001 - truncated storage raises parser-specific errors
                raise BagError(f"bag {str(self.path)!r} is corrupt or truncated after {read} messages: "
                               f"{_one_line(err)}") from err
            read += 1
            yield BagMessage(self, connection.topic, connection.msgtype, int(stamp_ns), rawdata)

    def deserialize(self, rawdata: bytes | memoryview, msgtype: str) -> Any:
        """Deserialize one message's bytes (CDR, or ROS 1 for a .bag) into a rosbags dataclass."""
        typestore = self._typestore
        if typestore is None:
            self._require_open()
        if msgtype not in typestore.fielddefs:
            raise BagError(f"bag {str(self.path)!r}: unknown message type {msgtype!r} "
                           "(not defined in the bag nor in the ROS 2 Jazzy typestore)")
        try:
            if self._is2:
                return typestore.deserialize_cdr(rawdata, msgtype)
            return typestore.deserialize_ros1(rawdata, msgtype)
        except Exception as err:  # noqa: BLE001
            raise BagError(f"bag {str(self.path)!r}: a {msgtype} message cannot be decoded "
                           f"(corrupt?): {_one_line(err)}") from err

    def to_cdr(self, rawdata: bytes | memoryview, msgtype: str) -> bytes:
        """The message as CDR bytes; a no-op for rosbag2, a conversion for ROS 1 bags.

        ROS 1 messages map onto the ROS 2 Jazzy type of the same name when it exists (dropping
        ``Header.seq`` and the like); other types are converted field for field.
        """
        if self._is2 is None:
            self._require_open()
        if self._is2:
            return bytes(rawdata)
        converter = self._converters.get(msgtype)
        if converter is None:
            converter = self._make_ros1_converter(msgtype)
            self._converters[msgtype] = converter
        try:
            return bytes(converter(rawdata))
        except Exception as err:  # noqa: BLE001
            raise BagError(f"bag {str(self.path)!r}: a {msgtype} message cannot be converted to CDR: "
                           f"{_one_line(err)}") from err

    def _make_ros1_converter(self, msgtype: str) -> Any:
        source = self._typestore
        if source is None or msgtype not in source.fielddefs:
            raise BagError(f"bag {str(self.path)!r}: unknown message type {msgtype!r}")
        return ros1_to_cdr_converter(source, self._fallback_typestore, msgtype)

    def ros2_msgtype_known(self, msgtype: str) -> bool:
        """Whether rclpy-side code can expect ``msgtype`` to exist as a ROS 2 Jazzy type."""
        return msgtype in self._fallback_typestore.fielddefs


def open_bag(path: str | os.PathLike[str], *, typestore: Typestore | None = None) -> BagReader:
    """Open a bag for reading; use as ``with open_bag(path) as bag:``.

    ``path``: a rosbag2 directory (sqlite3 or MCAP storage, with metadata.yaml), its
    ``metadata.yaml``, a bare ``.db3`` or ``.mcap`` file, or a ROS 1 ``.bag``.
    ``typestore``: types for bags without embedded definitions (default: ROS 2 Jazzy).
    Raises BagError if it does not exist or cannot be parsed.
    """
    return BagReader(path, typestore=typestore).open()


def _one_line(err: BaseException) -> str:
    text = " ".join(str(err).split()) or type(err).__name__
    return text if len(text) <= 300 else text[:297] + "..."


# --------------------------------------------------------------------------------------------
# writing
# --------------------------------------------------------------------------------------------


@dataclass
class _Topic:
    msgtype: str
    handle: Any  # rosbags Connection or mcap channel id
    count: int = 0


@dataclass
class _McapFileWriter:
    """One MCAP file written with the ``mcap`` library (ros2 profile, ros2msg schemas, CDR)."""

    path: Path
    typestore: Typestore
    compression: str
    _stream: Any = None
    _writer: Any = None
    _schemas: dict[str, int] = field(default_factory=dict)

    def open(self) -> None:
        from mcap.writer import CompressionType, Writer

        kinds = {"none": CompressionType.NONE, "zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4}
        self._stream = open(self.path, "xb")  # noqa: SIM115 - closed in close()/abort()
        self._writer = Writer(self._stream, compression=kinds[self.compression])
        self._writer.start(profile="ros2", library="dsmnet_ros")

    def add_topic(self, topic: str, msgtype: str, qos: Sequence[Qos]) -> int:
        if msgtype not in self._schemas:
            msgdef, _ = self.typestore.generate_msgdef(msgtype, ros_version=2)
            self._schemas[msgtype] = self._writer.register_schema(
                name=msgtype, encoding="ros2msg", data=msgdef.encode("utf-8"))
        return self._writer.register_channel(
            topic=topic, message_encoding="cdr", schema_id=self._schemas[msgtype],
            metadata={"offered_qos_profiles": qos_profiles_yaml(qos)})

    def write(self, channel_id: int, stamp_ns: int, data: bytes, sequence: int) -> None:
        self._writer.add_message(channel_id=channel_id, log_time=stamp_ns, data=data,
                                 publish_time=stamp_ns, sequence=sequence)

    def close(self) -> None:
        self._writer.finish()
        self._stream.flush()
        os.fsync(self._stream.fileno())
        self._stream.close()

    def abort(self) -> None:
        with contextlib.suppress(Exception):
            self._stream.close()


def qos_profiles_yaml(qos: Sequence[Qos]) -> str:
    """QoS profiles as the YAML text rosbag2 stores for a topic (``offered_qos_profiles``, metadata v9)."""
    from ruamel.yaml import YAML

    def duration(time: QosTime) -> dict[str, int]:
        return {"sec": time.sec, "nsec": time.nsec}

    profiles = [
        {
            "history": profile.history.name.lower(),
            "depth": profile.depth,
            "reliability": profile.reliability.name.lower(),
            "durability": profile.durability.name.lower(),
            "deadline": duration(profile.deadline),
            "lifespan": duration(profile.lifespan),
            "liveliness": profile.liveliness.name.lower(),
            "liveliness_lease_duration": duration(profile.liveliness_lease_duration),
            "avoid_ros_namespace_conventions": profile.avoid_ros_namespace_conventions,
        }
        for profile in qos
    ]
    yaml = YAML(typ="safe")
    yaml.default_flow_style = False
    stream = StringIO()
    yaml.dump(profiles, stream)
    return stream.getvalue().strip()


class BagWriter:
    """Write a bag atomically: a rosbag2 directory, or one MCAP file when ``path`` ends in ``.mcap``.

    ::

        with BagWriter(out_path, storage="mcap") as bag:
            bag.add_topic("/points", "sensor_msgs/msg/PointCloud2")
            bag.write("/points", stamp_ns, cloud_msg)     # a rosbags message object, or CDR bytes

    ``storage``: ``'mcap'`` (default) or ``'sqlite3'`` for a directory; a ``.mcap`` path is always
    MCAP. ``compression``: ``'none'`` (default) or ``'zstd'`` (MCAP chunks / sqlite3 per-message).
    ``typestore``: where message types are looked up (default: ROS 2 Jazzy); a type unknown to it
    can be added with ``add_topic(..., msgdef=...)``. ``stamp_ns`` is the record (log) time.
    The output appears only when the ``with`` block exits without an exception; it replaces an
    existing output only if ``overwrite=True``.
    """

    def __init__(self, path: str | os.PathLike[str], *, storage: str = "mcap", compression: str = "none",
                 typestore: Typestore | None = None, overwrite: bool = False) -> None:
        if storage not in STORAGES:
            raise BagError(f"BagWriter: storage must be one of {STORAGES}, got {storage!r}")
        if compression not in ("none", "zstd"):
            raise BagError(f"BagWriter: compression must be 'none' or 'zstd', got {compression!r}")
        self.path = Path(path)
        self.single_file = self.path.suffix == ".mcap"
        if self.single_file and storage != "mcap":
            raise BagError(f"BagWriter: path {str(self.path)!r} ends in .mcap but storage is {storage!r}")
        if self.path.exists() and not overwrite:
            raise BagError(f"BagWriter: output {str(self.path)!r} exists already (pass overwrite=True)")
        self.storage = storage
        self.compression = compression
        self.typestore = typestore or default_typestore()
        self._own_typestore = typestore is not None
        self._topics: dict[str, _Topic] = {}
        self._stack: contextlib.ExitStack | None = None
        self._backend: Any = None
        self.message_count = 0

    # -- lifecycle ---------------------------------------------------------------------------
    def __enter__(self) -> BagWriter:
        if self._stack is not None:
            raise BagError(f"BagWriter for {str(self.path)!r} is already open")
        stack = contextlib.ExitStack()
        try:
            tmp_path = stack.enter_context(atomic_path(self.path))
            if self.single_file:
                self._backend = _McapFileWriter(tmp_path, self.typestore, self.compression)
                self._backend.open()
            else:
                self._backend = self._open_rosbag2(tmp_path, stack)
        except BaseException as err:
            # unwind with the error (not close()), so atomic_path discards the output, not commits it
            stack.__exit__(type(err), err, err.__traceback__)
            raise
        self._stack = stack
        return self

    def _open_rosbag2(self, tmp_path: Path, stack: contextlib.ExitStack) -> Any:
        """rosbags names the storage file after its directory; stage it under the final name."""
        from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer

        with deferred_signals():  # a signal between the two would leave the staging folder behind
            staging = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.", suffix=".staging", dir=tmp_path.parent))
            stack.callback(shutil.rmtree, staging, True)
        self._staged_dir = staging / self.path.name
        self._atomic_tmp = tmp_path
        plugin = StoragePlugin.MCAP if self.storage == "mcap" else StoragePlugin.SQLITE3
        writer = Writer(self._staged_dir, version=9, storage_plugin=plugin)
        if self.compression == "zstd":
            mode = CompressionMode.STORAGE if self.storage == "mcap" else CompressionMode.MESSAGE
            writer.set_compression(mode, CompressionFormat.ZSTD)
        writer.open()
        return writer

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        stack, self._stack = self._stack, None
        if stack is None:
            return
        if exc_type is not None:
            with contextlib.suppress(Exception):
                self._backend.abort()
            # the exception propagates through atomic_path, which removes the partial output
            stack.__exit__(exc_type, exc, tb)
            return
        try:
            self._backend.close()
            if not self.single_file:
                os.replace(self._staged_dir, self._atomic_tmp)
        except BaseException as err:
            with contextlib.suppress(Exception):
                self._backend.abort()
            if stack.__exit__(type(err), err, err.__traceback__):
                return
            if not isinstance(err, Exception):
                raise  # KeyboardInterrupt and the like stay what they are
            raise BagError(f"bag {str(self.path)!r} could not be finished: {_one_line(err)}") from err
        stack.close()

    # -- topics and messages -----------------------------------------------------------------
    @property
    def topics(self) -> dict[str, str]:
        """``{topic: msgtype}`` added so far."""
        return {name: t.msgtype for name, t in self._topics.items()}

    def counts(self) -> dict[str, int]:
        """``{topic: messages written}``."""
        return {name: t.count for name, t in self._topics.items()}

    def add_topic(self, topic: str, msgtype: str, qos: Qos | Sequence[Qos] | None = None, *,
                  msgdef: str | None = None) -> None:
        """Declare ``topic`` with ROS 2 type ``msgtype`` (e.g. ``sensor_msgs/msg/PointCloud2``).

        ``qos``: offered QoS profile(s) stored with the topic (default: one reliable profile).
        ``msgdef``: the ``.msg`` text of a type the typestore lacks (nested ``MSG:`` sections allowed).
        Adding the same topic again with the same type is a no-op; with another type it is an error.
        """
        self._require_open()
        if not topic.startswith("/"):
            raise BagError(f"BagWriter: topic must be absolute (start with '/'), got {topic!r}")
        if topic in self._topics:
            if self._topics[topic].msgtype != msgtype:
                raise BagError(f"BagWriter: topic {topic!r} already added as {self._topics[topic].msgtype}, "
                               f"not {msgtype}")
            return
        self._ensure_type(msgtype, msgdef)
        profiles: list[Qos]
        if qos is None:
            profiles = [reliable_qos()]
        elif isinstance(qos, Qos):
            profiles = [qos]
        else:
            profiles = list(qos)
        if self.single_file:
            handle = self._backend.add_topic(topic, msgtype, profiles)
        else:
            handle = self._backend.add_connection(topic, msgtype, typestore=self.typestore,
                                                  offered_qos_profiles=profiles)
        self._topics[topic] = _Topic(msgtype, handle)

    def _ensure_type(self, msgtype: str, msgdef: str | None) -> None:
        if msgtype in self.typestore.fielddefs:
            return
        if msgdef is None:
            raise BagError(f"BagWriter: unknown message type {msgtype!r} (not in the typestore; "
                           "pass msgdef= with its .msg definition)")
        try:
            types = get_types_from_msg(msgdef, msgtype)
            if not self._own_typestore:
                # never mutate the shared default store
                self.typestore = get_typestore(Stores.ROS2_JAZZY)
                self._own_typestore = True
                if self.single_file:
                    self._backend.typestore = self.typestore
            self.typestore.register(types)
        except Exception as err:  # noqa: BLE001
            raise BagError(f"BagWriter: cannot parse msgdef of {msgtype!r}: {_one_line(err)}") from err

    def write(self, topic: str, stamp_ns: int, msg_or_bytes: object) -> None:
        """Write one message at record time ``stamp_ns`` (int ns).

        ``msg_or_bytes``: a message object of the topic's type (rosbags dataclass or any object
        with the same fields), or its CDR bytes as they would go on the wire.
        """
        self._require_open()
        entry = self._topics.get(topic)
        if entry is None:
            raise BagError(f"BagWriter: topic {topic!r} was not added (call add_topic first; "
                           f"added: {', '.join(self._topics) or 'none'})")
        if isinstance(stamp_ns, bool) or not isinstance(stamp_ns, int | _np_integer()) or stamp_ns < 0:
            raise BagError(f"BagWriter: stamp_ns must be a non-negative integer (ns), got {stamp_ns!r}")
        if isinstance(msg_or_bytes, bytes | bytearray | memoryview):
            data = bytes(msg_or_bytes)
        else:
            try:
                data = bytes(self.typestore.serialize_cdr(msg_or_bytes, entry.msgtype))
            except Exception as err:  # noqa: BLE001
                raise BagError(f"BagWriter: message for {topic!r} is not a valid {entry.msgtype}: "
                               f"{_one_line(err)}") from err
        if self.single_file:
            self._backend.write(entry.handle, int(stamp_ns), data, entry.count)
        else:
            self._backend.write(entry.handle, int(stamp_ns), data)
        entry.count += 1
        self.message_count += 1

    def _require_open(self) -> None:
        if self._stack is None:
            raise BagError(f"BagWriter for {str(self.path)!r} is not open (use 'with BagWriter(...)')")


@functools.lru_cache(maxsize=1)
def _np_integer() -> type:
    import numpy as np

    return np.integer
