"""``dsmnet repair-bag``: recover a recording that was cut off (an MCAP file or a rosbag2 directory).

A recording that ends without a clean stop (power loss, a killed process, a full disk) leaves an
MCAP file without its summary and footer. Readers that seek to the summary (rosbags, so
``refine-bag`` and ``replay``) refuse it. Its records are still there up to the cut, so this tool
reads the file front to back with ``mcap``'s stream reader. It stops at the first record that is
incomplete or damaged. Every schema, channel and message read before that point goes into a new,
complete MCAP file:

    dsmnet repair-bag cut.mcap repaired.mcap

Messages are kept byte for byte: topics, types, QoS metadata, log and publish times, sequence
numbers. A writer compresses messages in chunks (1 MB by default), so what is lost is the
chunk that was being written when the recording stopped.

A rosbag2 directory (what ``ros2 bag record`` writes) is repaired into a new directory:

    dsmnet repair-bag rosbag2_2024_05_01 rosbag2_2024_05_01_repaired

Its ``.mcap`` files are repaired one by one as above. Its ``.db3`` (sqlite3) files are copied,
after sqlite has applied a leftover ``-wal`` or rolled back a leftover ``-journal`` in the copy (the
input is never written) and ``PRAGMA integrity_check`` has passed; a database that fails it is
refused, with its name. Its ``metadata.yaml``, which rosbag2 writes when a recording stops
cleanly, is missing or stale after a cut, so it is rebuilt from what the files hold: message
counts, per-topic counts, starting time, duration, per-file entries. QoS profiles and type hashes
come from the storage files themselves; ``ros_distro``, ``custom_data`` and the compression
settings are kept from the old metadata when it can be read.

The output is atomic, like everything this project writes: a temporary file or directory that
is renamed at the end; on any error nothing is left behind. An input that is complete is copied
the same way, and the tool says so. ROS-free.
"""
from __future__ import annotations

import argparse
import datetime
import os
import re
import shutil
import sqlite3
from dataclasses import dataclass, field
from io import StringIO
from pathlib import Path
from typing import Any

from dsmnet_ros.errors import InputFileError, OutputFileError
from dsmnet_ros.io.atomic import atomic_path, check_replaceable

#: (topic, message type, serialization format, offered QoS profiles (YAML text), type hash)
TopicKey = tuple[str, str, str, str, str]

_ZSTD_MAGIC = b"\x28\xb5\x2f\xfd"
_MCAP_MAGIC = b"\x89MCAP0\r\n"
#: leftovers sqlite keeps beside a database that was not closed cleanly
_SQLITE_SIDE_FILES = ("-wal", "-journal", "-shm")


@dataclass
class RepairSummary:
    """What :func:`repair_mcap` recovered."""

    messages: int = 0
    channels: int = 0
    schemas: int = 0
    first_ns: int | None = None
    last_ns: int | None = None
    complete: bool = False  # the input had its footer: nothing was cut off
    stopped: str = ""  # why reading stopped early (empty when complete)
    per_topic: dict[str, int] = field(default_factory=dict)
    #: messages per channel identity (what a rosbag2 metadata.yaml lists per topic)
    per_key: dict[TopicKey, int] = field(default_factory=dict)
    #: the first 4 bytes of the first message (to tell zstd per-message compression)
    first_data_head: bytes = b""

    def add(self, key: TopicKey, log_time: int, data: bytes) -> None:
        if not self.messages:
            self.first_data_head = bytes(data[:4])
        self.messages += 1
        self.per_topic[key[0]] = self.per_topic.get(key[0], 0) + 1
        self.per_key[key] = self.per_key.get(key, 0) + 1
        self.first_ns = log_time if self.first_ns is None else min(self.first_ns, log_time)
        self.last_ns = log_time if self.last_ns is None else max(self.last_ns, log_time)


def repair_mcap(in_path: str | os.PathLike[str], out_path: str | os.PathLike[str]) -> RepairSummary:
    """Copy every complete record of the MCAP file ``in_path`` into a new MCAP file ``out_path``."""
    from mcap.records import Channel, Footer, Message, Schema
    from mcap.stream_reader import StreamReader
    from mcap.writer import CompressionType, Writer

    source, target = Path(in_path), Path(out_path)
    if not source.is_file():
        raise InputFileError(f"bag {str(source)!r} does not exist or is not a file")
    if source.suffix != ".mcap":
        raise InputFileError(f"bag {str(source)!r}: repair-bag reads MCAP files (.mcap) only")
    if target.exists() and target.resolve() == source.resolve():
        raise OutputFileError("the output path equals the input bag")
    summary = RepairSummary()
    key_of: dict[int, TopicKey] = {}
    schema_names: dict[int, str] = {}
    with open(source, "rb") as stream:
        magic = stream.read(8)
        if magic != _MCAP_MAGIC:
            raise InputFileError(f"bag {str(source)!r} is not an MCAP file (no MCAP magic at its start)")
        stream.seek(0)
        with atomic_path(target) as tmp, open(tmp, "wb") as out:
            writer = Writer(out, compression=CompressionType.ZSTD)
            writer.start(profile="ros2", library="dsmnet_ros repair-bag")
            schema_ids: dict[int, int] = {}
            channel_ids: dict[int, int] = {}
            try:
                for record in StreamReader(stream, validate_crcs=True).records:
                    if isinstance(record, Schema):
                        if record.id not in schema_ids:
                            schema_ids[record.id] = writer.register_schema(record.name, record.encoding, record.data)
                            schema_names[record.id] = record.name
                    elif isinstance(record, Channel):
                        if record.id not in channel_ids:
                            metadata = dict(record.metadata)
                            channel_ids[record.id] = writer.register_channel(
                                record.topic, record.message_encoding, schema_ids.get(record.schema_id, 0),
                                metadata)
                            key_of[record.id] = (record.topic, schema_names.get(record.schema_id, ""),
                                                 record.message_encoding,
                                                 metadata.get("offered_qos_profiles", ""),
                                                 metadata.get("topic_type_hash", ""))
                            summary.per_key.setdefault(key_of[record.id], 0)  # listed even if empty
                    elif isinstance(record, Message):
                        if record.channel_id not in channel_ids:
                            continue  # a message of a channel whose record was lost: unreadable
                        writer.add_message(channel_ids[record.channel_id], record.log_time, record.data,
                                           record.publish_time, record.sequence)
                        summary.add(key_of[record.channel_id], record.log_time, record.data)
                    elif isinstance(record, Footer):
                        summary.complete = True
            except Exception as err:  # noqa: BLE001 - a cut file ends in any parse error
                summary.stopped = f"{type(err).__name__}: {err}".strip().rstrip(":") or type(err).__name__
            if summary.messages == 0:
                why = f" ({summary.stopped})" if summary.stopped else ""
                raise InputFileError(f"bag {str(source)!r}: no complete message could be read{why}")
            writer.finish()
            out.flush()
            os.fsync(out.fileno())
    summary.schemas, summary.channels = len(schema_ids), len(channel_ids)
    return summary


# --------------------------------------------------------------------------------------------
# rosbag2 directories
# --------------------------------------------------------------------------------------------


@dataclass
class FileOutcome:
    """One storage file of a rosbag2 directory and what became of it."""

    name: str
    state: str  # "complete", "cut", "dropped" (nothing readable), "missing" (listed, not on disk)
    messages: int = 0
    first_ns: int | None = None
    last_ns: int | None = None
    note: str = ""


@dataclass
class DirRepairSummary:
    """What :func:`repair_bag_dir` wrote."""

    storage: str  # "mcap" or "sqlite3"
    files: list[FileOutcome] = field(default_factory=list)
    per_key: dict[TopicKey, int] = field(default_factory=dict)
    messages: int = 0
    first_ns: int | None = None
    last_ns: int | None = None
    #: "missing", "unreadable", "stale" or "current": the input's metadata.yaml against the files
    metadata_state: str = "missing"
    #: what the old metadata.yaml said (total messages), when it could be read
    old_message_count: int | None = None
    notes: list[str] = field(default_factory=list)
    first_data_head: bytes = b""

    @property
    def per_topic(self) -> dict[str, int]:
        counts: dict[str, int] = {}
        for key, n in self.per_key.items():
            counts[key[0]] = counts.get(key[0], 0) + n
        return counts

    def add_file(self, outcome: FileOutcome, per_key: dict[TopicKey, int]) -> None:
        self.files.append(outcome)
        for key, n in per_key.items():
            self.per_key[key] = self.per_key.get(key, 0) + n
        self.messages += outcome.messages
        for t in (outcome.first_ns, outcome.last_ns):
            if t is not None:
                self.first_ns = t if self.first_ns is None else min(self.first_ns, t)
                self.last_ns = t if self.last_ns is None else max(self.last_ns, t)


def _storage_sort_key(name: str) -> tuple[str, int, str]:
    """rosbag2 names split files ``<bag>_<index>.<ext>``: order them by index, not as text."""
    stem = name.split(".", 1)[0]
    match = re.fullmatch(r"(.*)_(\d+)", stem)
    return (match.group(1), int(match.group(2)), name) if match else (stem, -1, name)


def _read_old_metadata(path: Path) -> tuple[dict[str, Any] | None, str]:
    """The ``rosbag2_bagfile_information`` of ``path`` (None when absent or unreadable) and why."""
    from ruamel.yaml import YAML

    if not path.is_file():
        return None, "missing"
    try:
        loaded = YAML(typ="safe").load(path.read_text("utf-8"))
        info = loaded["rosbag2_bagfile_information"]
        if not isinstance(info, dict):
            raise TypeError("rosbag2_bagfile_information is not a mapping")
        return info, ""
    except Exception as err:  # noqa: BLE001 - a metadata.yaml cut mid-write fails in any way
        return None, " ".join(str(err).split())[:200] or type(err).__name__


def _is_bag_dir(path: Path) -> bool:
    return path.is_dir() and ((path / "metadata.yaml").is_file()
                              or any(p.suffix in (".mcap", ".db3") for p in path.iterdir()))


def repair_bag_dir(in_dir: str | os.PathLike[str], out_dir: str | os.PathLike[str], *,
                   overwrite: bool = False) -> DirRepairSummary:
    """Repair the rosbag2 directory ``in_dir`` into a new rosbag2 directory ``out_dir``.

    MCAP files are repaired as :func:`repair_mcap` does; sqlite3 files are recovered and checked
    (see the module docstring); ``metadata.yaml`` is rebuilt from what the files hold.
    Raises InputFileError for an input that is not a rosbag2 directory, mixes storage formats,
    uses file compression, holds a damaged database or no readable message; OutputFileError for
    an output that exists (unless ``overwrite`` and it is a rosbag2 directory) or lies in the input.
    """
    source, target = Path(in_dir), Path(out_dir)
    if not _is_bag_dir(source):
        raise InputFileError(f"bag {str(source)!r} is not a rosbag2 directory "
                             "(no metadata.yaml and no .mcap or .db3 file in it)")
    _check_output(source, target, overwrite)
    old, why_unreadable = _read_old_metadata(source / "metadata.yaml")
    on_disk = {p.name: p for p in source.iterdir() if p.is_file()}
    compressed = sorted(n for n in on_disk if n.endswith((".mcap.zstd", ".db3.zstd")))
    if compressed or (old is not None and str(old.get("compression_mode", "")).lower() == "file"):
        raise InputFileError(f"bag {str(source)!r} uses file compression ({', '.join(compressed) or 'metadata.yaml'}): "
                             "repair-bag cannot repair a compressed storage file; decompress it first")
    kinds = {n.rsplit(".", 1)[-1] for n in on_disk if n.endswith((".mcap", ".db3"))}
    if kinds == {"mcap", "db3"}:
        raise InputFileError(f"bag {str(source)!r} holds both .mcap and .db3 files: one rosbag2 directory "
                             "has one storage format")
    listed: list[str] = []
    if old is not None:
        listed = [Path(str(p)).name for p in old.get("relative_file_paths") or []]
    storage = "sqlite3" if kinds == {"db3"} else "mcap"
    if not kinds:  # no storage file on disk: metadata.yaml alone
        raise InputFileError(f"bag {str(source)!r} has no .mcap or .db3 file: nothing to recover"
                             + (f" (its metadata.yaml lists {', '.join(listed)})" if listed else ""))
    suffix = ".db3" if storage == "sqlite3" else ".mcap"
    names = sorted({n for n in on_disk if n.endswith(suffix)} | {n for n in listed if n.endswith(suffix)},
                   key=_storage_sort_key)
    summary = DirRepairSummary(storage=storage)
    if old is None:
        summary.metadata_state = "missing" if why_unreadable == "missing" else "unreadable"
        if why_unreadable != "missing":
            summary.notes.append(f"metadata.yaml cannot be read ({why_unreadable})")
    else:
        try:
            summary.old_message_count = int(old["message_count"])
        except (KeyError, TypeError, ValueError):
            summary.old_message_count = None
    with atomic_path(target) as tmp:
        tmp.mkdir()
        for name in names:
            if name not in on_disk:
                summary.add_file(FileOutcome(name, "missing", note="listed in metadata.yaml but not in the "
                                             "directory: its messages are lost"), {})
                continue
            if storage == "mcap":
                outcome, per_key, head = _repair_mcap_file(on_disk[name], tmp / name)
            else:
                outcome, per_key, head = _recover_db3(on_disk[name], tmp / name, summary.notes)
            summary.add_file(outcome, per_key)
            if head and not summary.first_data_head:
                summary.first_data_head = head
        if not summary.messages:
            raise InputFileError(f"bag {str(source)!r}: no complete message could be read from "
                                 f"{', '.join(names)}")
        info = _metadata(summary, old)
        if old is not None:
            summary.metadata_state = "current" if _same_counts(old, info) else "stale"
        _write_yaml(tmp / "metadata.yaml", {"rosbag2_bagfile_information": info})
    return summary


def _check_output(source: Path, target: Path, overwrite: bool) -> None:
    if target.exists() or target.is_symlink():
        if not overwrite:
            raise OutputFileError(f"output exists already: {str(target)!r} (pass --overwrite to replace "
                                  "a rosbag2 directory this tool wrote)")
        check_replaceable(target, "bag")
    src, out = source.resolve(), target.resolve()
    if out == src:
        raise OutputFileError(f"the output {str(target)!r} is the input bag: write the repaired bag elsewhere")
    if src in out.parents or out in src.parents:
        raise OutputFileError(f"the output {str(target)!r} is inside the input bag {str(source)!r} or holds it: "
                              "write the repaired bag beside it")


def _repair_mcap_file(source: Path, target: Path) -> tuple[FileOutcome, dict[TopicKey, int], bytes]:
    """One .mcap of a directory: repaired, or dropped when it holds no complete message."""
    with open(source, "rb") as fh:
        magic = fh.read(len(_MCAP_MAGIC))
    if len(magic) < len(_MCAP_MAGIC):
        return FileOutcome(source.name, "dropped", note=f"{len(magic)} bytes: no MCAP record was written"), {}, b""
    try:
        result = repair_mcap(source, target)
    except InputFileError as err:
        if magic != _MCAP_MAGIC:
            raise InputFileError(f"bag file {str(source)!r} is not an MCAP file (no MCAP magic at its start): "
                                 "is this a rosbag2 directory?") from err
        return FileOutcome(source.name, "dropped", note=" ".join(str(err).split())), {}, b""
    state = "complete" if result.complete else "cut"
    outcome = FileOutcome(source.name, state, result.messages, result.first_ns, result.last_ns,
                          note="" if result.complete else (result.stopped or "end of file"))
    return outcome, result.per_key, result.first_data_head


def _recover_db3(source: Path, target: Path, notes: list[str]) -> tuple[FileOutcome, dict[TopicKey, int], bytes]:
    """Copy one sqlite3 database (and a leftover -wal / -journal, which sqlite applies or rolls back
    in the copy), check it and count what it holds. The input files are only read."""
    side = {s: source.with_name(source.name + s) for s in ("-wal", "-journal")}
    side = {s: p for s, p in side.items() if p.is_file() and p.stat().st_size > 0}
    shutil.copyfile(source, target)
    for s, p in side.items():
        shutil.copyfile(p, target.with_name(target.name + s))
    seen_without_wal = _count_ignoring_wal(source) if "-wal" in side else None
    damaged = (f"bag file {str(source)!r} is damaged beyond reading; nothing was written "
               f"(sqlite3's '.recover' command may salvage part of it)")
    con = sqlite3.connect(target, isolation_level=None)
    try:
        try:
            report = [str(row[0]) for row in con.execute("PRAGMA integrity_check")]
            tables = {str(row[0]) for row in con.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        except sqlite3.DatabaseError as err:
            raise InputFileError(f"{damaged}: {err}") from err
        if report != ["ok"]:
            problems = " ".join(" ".join(report).split())
            raise InputFileError(f"{damaged}: integrity check failed: {problems[:300]}")
        if not {"messages", "topics"} <= tables:
            raise InputFileError(f"bag file {str(source)!r} is an sqlite database but not a rosbag2 one "
                                 "(no messages and topics tables)")
        if str(con.execute("PRAGMA journal_mode").fetchone()[0]).lower() == "wal":
            con.execute("PRAGMA journal_mode=DELETE")  # checkpoints the WAL into the copy, removes it
        columns = {str(row[1]) for row in con.execute("PRAGMA table_info(topics)")}
        qos_col = "offered_qos_profiles" if "offered_qos_profiles" in columns else "''"
        hash_col = "type_description_hash" if "type_description_hash" in columns else "''"
        counts = dict(con.execute("SELECT topic_id, COUNT(*) FROM messages GROUP BY topic_id").fetchall())
        per_key: dict[TopicKey, int] = {}
        known: set[int] = set()
        for tid, name, msgtype, fmt, qos, digest in con.execute(
                f"SELECT id, name, type, serialization_format, {qos_col}, {hash_col} FROM topics ORDER BY id"):
            key = (str(name), str(msgtype), str(fmt), str(qos or ""), str(digest or ""))
            per_key[key] = per_key.get(key, 0) + int(counts.get(tid, 0))
            known.add(tid)
        first, last = con.execute("SELECT MIN(m.timestamp), MAX(m.timestamp) FROM messages AS m "
                                  "JOIN topics AS t ON m.topic_id = t.id").fetchone()
        head_row = con.execute("SELECT substr(data, 1, 4) FROM messages ORDER BY id LIMIT 1").fetchone()
    finally:
        con.close()
    for s in _SQLITE_SIDE_FILES:
        target.with_name(target.name + s).unlink(missing_ok=True)
    _fsync(target)
    total = sum(per_key.values())
    orphans = sum(n for tid, n in counts.items() if tid not in known)
    if orphans:
        notes.append(f"{source.name}: {orphans} messages name a topic the topics table lacks: unreadable, "
                     "left out of the counts")
    if "-wal" in side:
        extra = f"{total - seen_without_wal} messages" if seen_without_wal is not None else "what it held"
        notes.append(f"{source.name}-wal: a write-ahead log was left behind; sqlite applied it in the copy "
                     f"({extra} that readers ignoring it, like rosbags, would miss); the input is untouched")
    if "-journal" in side:
        notes.append(f"{source.name}-journal: a rollback journal was left behind; sqlite rolled back the "
                     "unfinished transaction in the copy (its messages were never committed and are lost); "
                     "the input is untouched")
    outcome = FileOutcome(source.name, "copied", total, None if first is None else int(first),
                          None if last is None else int(last))
    head = bytes(head_row[0]) if head_row and isinstance(head_row[0], bytes | memoryview) else b""
    return outcome, per_key, head


def _count_ignoring_wal(path: Path) -> int | None:
    """Messages in the database file alone (what an immutable reader like rosbags sees)."""
    try:
        con = sqlite3.connect(f"{path.resolve().as_uri()}?immutable=1", uri=True)
        try:
            return int(con.execute("SELECT COUNT(*) FROM messages").fetchone()[0])
        finally:
            con.close()
    except sqlite3.Error:
        return None


def _fsync(path: Path) -> None:
    with open(path, "rb+") as fh:
        os.fsync(fh.fileno())


def _qos_list(text: str) -> list[Any]:
    """A topic's QoS profiles as metadata.yaml version 9 stores them (a list, not YAML text)."""
    from ruamel.yaml import YAML

    if not text.strip():
        return []
    try:
        loaded = YAML(typ="safe").load(text)
    except Exception:  # noqa: BLE001
        return []
    return loaded if isinstance(loaded, list) else []


def _metadata(summary: DirRepairSummary, old: dict[str, Any] | None) -> dict[str, Any]:
    """``rosbag2_bagfile_information`` (version 9) of what the repaired files hold."""
    old = old or {}
    kept = [f for f in summary.files if f.state in ("complete", "cut", "copied")]
    first = summary.first_ns or 0
    mode = str(old.get("compression_mode") or "")
    fmt = str(old.get("compression_format") or "")
    if "compression_mode" not in old and summary.first_data_head == _ZSTD_MAGIC:
        mode, fmt = "message", "zstd"  # messages compressed one by one (rosbag2 --compression-mode message)
        summary.notes.append("messages are zstd-compressed one by one: metadata.yaml says so")

    def span(f_first: int | None, f_last: int | None) -> int:
        return (f_last - f_first) if f_first is not None and f_last is not None else 0

    return {
        "version": 9,
        "storage_identifier": summary.storage,
        "relative_file_paths": [f.name for f in kept],
        "duration": {"nanoseconds": span(summary.first_ns, summary.last_ns)},
        "starting_time": {"nanoseconds_since_epoch": first},
        "message_count": summary.messages,
        "topics_with_message_count": [
            {"topic_metadata": {"name": key[0], "type": key[1], "serialization_format": key[2],
                                "offered_qos_profiles": _qos_list(key[3]), "type_description_hash": key[4]},
             "message_count": n}
            for key, n in summary.per_key.items()
        ],
        "compression_format": fmt,
        "compression_mode": mode,
        "files": [
            {"path": f.name, "starting_time": {"nanoseconds_since_epoch": f.first_ns or 0},
             "duration": {"nanoseconds": span(f.first_ns, f.last_ns)}, "message_count": f.messages}
            for f in kept
        ],
        "custom_data": old.get("custom_data"),
        "ros_distro": str(old.get("ros_distro") or ""),
    }


def _same_counts(old: dict[str, Any], new: dict[str, Any]) -> bool:
    """Whether the old metadata said what the files hold (totals, per topic, time range, files)."""
    def topics(info: dict[str, Any]) -> list[tuple[str, int]]:
        try:
            return sorted((str(t["topic_metadata"]["name"]), int(t["message_count"]))
                          for t in info.get("topics_with_message_count") or [])
        except (KeyError, TypeError, ValueError):
            return []

    def get(info: Any, *keys: str) -> Any:
        for k in keys:
            info = info.get(k) if isinstance(info, dict) else None
        return info

    return (get(old, "message_count") == new["message_count"] and topics(old) == topics(new)
            and get(old, "starting_time", "nanoseconds_since_epoch") == new["starting_time"]["nanoseconds_since_epoch"]
            and get(old, "duration", "nanoseconds") == new["duration"]["nanoseconds"]
            and [Path(str(p)).name for p in old.get("relative_file_paths") or []] == new["relative_file_paths"])


def _write_yaml(path: Path, data: dict[str, Any]) -> None:
    from ruamel.yaml import YAML

    yaml = YAML(typ="safe")
    yaml.default_flow_style = False
    stream = StringIO()
    yaml.dump(data, stream)
    with open(path, "w", encoding="utf-8") as fh:
        fh.write(stream.getvalue())
        fh.flush()
        os.fsync(fh.fileno())


# --------------------------------------------------------------------------------------------
# command line
# --------------------------------------------------------------------------------------------


def _when(ns: int | None) -> str:
    if ns is None:
        return "-"
    moment = datetime.datetime.fromtimestamp(ns / 1e9, tz=datetime.UTC)
    return moment.isoformat(timespec="milliseconds").replace("+00:00", "Z")


def dir_report(source: Path, target: Path, summary: DirRepairSummary) -> str:
    """The summary ``dsmnet repair-bag`` prints for a rosbag2 directory."""
    kept = [f for f in summary.files if f.state in ("complete", "cut", "copied")]
    lines = [f"repair-bag: rosbag2 directory {str(source)!r} ({summary.storage}) -> {str(target)!r}: "
             f"{summary.messages} messages in {len(kept)} file{'s' if len(kept) != 1 else ''}"]
    states = {"complete": "complete, copied", "copied": "checked (integrity ok), copied",
              "cut": "cut off, recovered what came before the cut", "dropped": "dropped",
              "missing": "missing"}
    for f in summary.files:
        where = f", {_when(f.first_ns)} .. {_when(f.last_ns)}" if f.messages else ""
        note = f" ({f.note})" if f.note else ""
        lines.append(f"  {f.name}: {states[f.state]}{note}: {f.messages} messages{where}")
    old = summary.old_message_count
    meta = {"missing": "missing (rosbag2 writes it when a recording stops cleanly): rebuilt from the files",
            "unreadable": "unreadable: rebuilt from the files",
            "stale": f"stale (it said {old if old is not None else '?'} messages, the files hold "
                     f"{summary.messages}): rebuilt from the files",
            "current": "matched the files: rewritten from them"}[summary.metadata_state]
    lines.append(f"  metadata.yaml: {meta}")
    span = ((summary.last_ns or 0) - (summary.first_ns or 0)) / 1e9
    lines.append(f"  time range: {_when(summary.first_ns)} .. {_when(summary.last_ns)} ({span:.3f} s)")
    lines.append("  messages per topic:")
    for topic, n in sorted(summary.per_topic.items()):
        lines.append(f"    {topic}: {n}")
    lost = [f"{f.name}: what came after the cut (the last message kept is at {_when(f.last_ns)})"
            for f in summary.files if f.state == "cut"]
    if old is not None and old > summary.messages:
        lost.append(f"{old - summary.messages} of the {old} messages the old metadata.yaml listed")
    lost += [f"{f.name}: {f.note}" for f in summary.files if f.state in ("dropped", "missing")]
    lines.append("  lost: " + ("; ".join(lost) if lost else "nothing found missing"))
    lines += [f"  note: {n}" for n in summary.notes]
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bag", help="input: an MCAP file, or a rosbag2 directory (MCAP or sqlite3 storage), "
                                    "e.g. a recording that was cut off")
    parser.add_argument("out", help="output: an MCAP file (complete, with its summary) for an MCAP file; "
                                    "a new rosbag2 directory, with a rebuilt metadata.yaml, for a directory")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an existing output (an MCAP file or rosbag2 directory)")


def run(args: argparse.Namespace) -> int:
    source, out = Path(args.bag), Path(args.out)
    if source.is_dir():
        if out.suffix == ".mcap":
            raise OutputFileError(f"output {str(out)!r}: the input is a rosbag2 directory, so the output is a "
                                  "rosbag2 directory too (give a path that does not end in .mcap)")
        summary_dir = repair_bag_dir(source, out, overwrite=args.overwrite)
        print(dir_report(source, out, summary_dir))
        return 0
    if not source.exists():
        raise InputFileError(f"bag {str(source)!r} does not exist")
    if source.suffix != ".mcap":
        hint = " (for a .db3, pass the rosbag2 directory that holds it)" if source.suffix == ".db3" else ""
        raise InputFileError(f"bag {str(source)!r} is neither an MCAP file (.mcap) nor a rosbag2 directory{hint}")
    if out.suffix != ".mcap":
        raise OutputFileError(f"output {str(out)!r} must end in .mcap")
    if out.exists() and not args.overwrite:
        raise OutputFileError(f"output exists already: {str(out)!r} (pass --overwrite)")
    summary = repair_mcap(source, out)
    span = ((summary.last_ns or 0) - (summary.first_ns or 0)) / 1e9
    state = ("the input was complete; copied" if summary.complete
             else f"the input was cut off; recovered what came before the cut ({summary.stopped or 'end of file'})")
    print(f"repair-bag: {state}: {summary.messages} messages on {summary.channels} topics over {span:.1f} s "
          f"-> {out}")
    for topic, n in sorted(summary.per_topic.items()):
        print(f"  {topic}: {n}")
    return 0
