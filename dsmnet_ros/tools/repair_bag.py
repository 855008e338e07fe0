"""``dsmnet repair-bag``: recover the messages of an MCAP file that was cut off.

A recording that ends without a clean stop (power loss, a killed process, a full disk) leaves an
MCAP file without its summary and footer. Readers that seek to the summary (rosbags, so
``refine-bag`` and ``replay``) refuse it. Its records are still there up to the cut, so this tool
reads the file front to back with ``mcap``'s stream reader. It stops at the first record that is
incomplete or damaged. Every schema, channel and message read before that point goes into a new,
complete MCAP file:

    dsmnet repair-bag cut.mcap repaired.mcap

Messages are kept byte for byte: topics, types, QoS metadata, log and publish times, sequence
numbers. A writer compresses messages in chunks (1 MB by default), so what is lost is the
chunk that was being written when the recording stopped. The output is atomic, like every file
this project writes: a temporary file that is renamed at the end. An input that is complete
is copied the same way, and the tool says so. ROS-free.
"""
from __future__ import annotations

import argparse
import os
from dataclasses import dataclass, field
from pathlib import Path

from dsmnet_ros.errors import InputFileError, OutputFileError
from dsmnet_ros.io.atomic import atomic_path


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
    topic_of: dict[int, str] = {}
    with open(source, "rb") as stream:
        magic = stream.read(8)
        if magic != b"\x89MCAP0\r\n":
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
                    elif isinstance(record, Channel):
                        if record.id not in channel_ids:
                            channel_ids[record.id] = writer.register_channel(
                                record.topic, record.message_encoding, schema_ids.get(record.schema_id, 0),
                                dict(record.metadata))
                            topic_of[record.id] = record.topic
                    elif isinstance(record, Message):
                        if record.channel_id not in channel_ids:
                            continue  # a message of a channel whose record was lost: unreadable
                        writer.add_message(channel_ids[record.channel_id], record.log_time, record.data,
                                           record.publish_time, record.sequence)
                        summary.messages += 1
                        topic = topic_of[record.channel_id]
                        summary.per_topic[topic] = summary.per_topic.get(topic, 0) + 1
                        summary.first_ns = record.log_time if summary.first_ns is None else min(
                            summary.first_ns, record.log_time)
                        summary.last_ns = record.log_time if summary.last_ns is None else max(
                            summary.last_ns, record.log_time)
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


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bag", help="input MCAP file, e.g. a recording that was cut off")
    parser.add_argument("out", help="output MCAP file (complete, with its summary)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing output")


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if out.suffix != ".mcap":
        raise OutputFileError(f"output {str(out)!r} must end in .mcap")
    if out.exists() and not args.overwrite:
        raise OutputFileError(f"output exists already: {str(out)!r} (pass --overwrite)")
    summary = repair_mcap(args.bag, out)
    span = ((summary.last_ns or 0) - (summary.first_ns or 0)) / 1e9
    state = ("the input was complete; copied" if summary.complete
             else f"the input was cut off; recovered what came before the cut ({summary.stopped or 'end of file'})")
    print(f"repair-bag: {state}: {summary.messages} messages on {summary.channels} topics over {span:.1f} s "
          f"-> {out}")
    for topic, n in sorted(summary.per_topic.items()):
        print(f"  {topic}: {n}")
    return 0
