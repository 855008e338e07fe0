"""dsmnet_ros.io.bags: real bags written into tmp_path, read back with rosbags AND the mcap library."""
from __future__ import annotations

import shutil
import sqlite3
from pathlib import Path

import numpy as np
import pytest

from dsmnet_ros.errors import InputFileError
from dsmnet_ros.io.bags import BagError, BagWriter, default_typestore, open_bag, reliable_qos

TS = default_typestore()
CLOUD = "sensor_msgs/msg/PointCloud2"


def make_cloud(stamp_ns: int, points: np.ndarray, frame_id: str = "lidar"):
    """A rosbags PointCloud2 with float32 x, y, z from (N, 3) points in ``frame_id``."""
    types = TS.types
    points = np.ascontiguousarray(points, dtype=np.float32)
    sec, nanosec = divmod(stamp_ns, 1_000_000_000)
    fields = [types["sensor_msgs/msg/PointField"](name=n, offset=4 * i, datatype=7, count=1)
              for i, n in enumerate("xyz")]
    return types[CLOUD](
        header=types["std_msgs/msg/Header"](stamp=types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec),
                                            frame_id=frame_id),
        height=1, width=len(points), fields=fields, is_bigendian=False, point_step=12,
        row_step=12 * len(points), data=np.frombuffer(points.tobytes(), dtype=np.uint8), is_dense=True)


def cloud_points(msg) -> np.ndarray:
    return np.frombuffer(bytes(msg.data), dtype=np.float32).reshape(-1, 3)


def write_sample(path: Path, *, storage: str = "mcap", frames: int = 4) -> list[np.ndarray]:
    rng = np.random.default_rng(7)
    clouds = [rng.normal(size=(50, 3)).astype(np.float32) for _ in range(frames)]
    String = TS.types["std_msgs/msg/String"]
    with BagWriter(path, storage=storage) as bag:
        bag.add_topic("/points", CLOUD)
        bag.add_topic("/note", "std_msgs/msg/String")
        for i, pts in enumerate(clouds):
            stamp = 1_700_000_000_000_000_000 + i * 100_000_000
            bag.write("/points", stamp, make_cloud(stamp, pts))
            bag.write("/note", stamp + 1, String(data=f"frame {i}"))
    return clouds


@pytest.mark.parametrize("name,storage", [("out.mcap", "mcap"), ("out_dir", "mcap"), ("out_sql", "sqlite3")])
def test_roundtrip_every_output_kind(tmp_path: Path, name: str, storage: str) -> None:
    out = tmp_path / name
    clouds = write_sample(out, storage=storage)
    with open_bag(out) as bag:
        assert set(bag.topics) == {"/points", "/note"}
        assert bag.topics["/points"].msgtype == CLOUD
        assert bag.topics["/points"].count == 4
        assert bag.message_count == 8
        assert bag.start_ns == 1_700_000_000_000_000_000
        assert bag.end_ns == 1_700_000_000_300_000_001
        records = list(bag.messages(topics=["/points"]))
        assert [r.stamp_ns for r in records] == [1_700_000_000_000_000_000 + i * 100_000_000 for i in range(4)]
        for record, pts in zip(records, clouds):
            np.testing.assert_array_equal(cloud_points(record.message), pts)
            assert record.message.header.frame_id == "lidar"
        notes = [r.message.data for r in bag.messages(topics=["/note"])]
        assert notes == [f"frame {i}" for i in range(4)]
        # record-time window [start, stop)
        window = list(bag.messages(start_ns=1_700_000_000_100_000_000, stop_ns=1_700_000_000_200_000_000))
        assert [r.topic for r in window] == ["/points", "/note"]
    assert [p.name for p in tmp_path.iterdir()] == [name], "no temporary files may remain"


@pytest.mark.parametrize("name", ["single.mcap", "bagdir"])
def test_mcap_library_reads_what_we_write(tmp_path: Path, name: str) -> None:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    out = tmp_path / name
    clouds = write_sample(out)
    mcap_file = out if out.suffix == ".mcap" else out / f"{name}.mcap"
    with open(mcap_file, "rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        schemas = {s.name: s.encoding for s in summary.schemas.values()}
        assert schemas[CLOUD] == "ros2msg"
        assert {c.topic: c.message_encoding for c in summary.channels.values()} == {"/points": "cdr", "/note": "cdr"}
        decoded = [(channel.topic, msg) for _, channel, _, msg in reader.iter_decoded_messages(topics=["/points"])]
    assert len(decoded) == 4
    for (_, msg), pts in zip(decoded, clouds):
        assert msg.width == 50
        np.testing.assert_array_equal(np.frombuffer(bytes(msg.data), dtype=np.float32).reshape(-1, 3), pts)


def test_ros1_bag_is_read_and_converted_to_ros2_cdr(tmp_path: Path) -> None:
    from rosbags.rosbag1 import Writer as Ros1Writer
    from rosbags.typesys import Stores, get_typestore

    ros1 = get_typestore(Stores.ROS1_NOETIC)
    path = tmp_path / "old.bag"
    pts = np.arange(30, dtype=np.float32).reshape(10, 3)
    types = ros1.types
    msg = types[CLOUD](
        header=types["std_msgs/msg/Header"](seq=42, stamp=types["builtin_interfaces/msg/Time"](sec=5, nanosec=7),
                                            frame_id="velodyne"),
        height=1, width=10,
        fields=[types["sensor_msgs/msg/PointField"](name=n, offset=4 * i, datatype=7, count=1) for i,
                n in enumerate("xyz")],
        is_bigendian=False, point_step=12, row_step=120, data=np.frombuffer(pts.tobytes(), np.uint8), is_dense=True)
    with Ros1Writer(path) as writer:
        conn = writer.add_connection("/velodyne_points", CLOUD, typestore=ros1)
        writer.write(conn, 5_000_000_007, ros1.serialize_ros1(msg, CLOUD))
    with open_bag(path) as bag:
        assert bag.is_ros1
        assert bag.topics["/velodyne_points"].msgtype == CLOUD
        (record,) = list(bag.messages())
        assert record.message.header.seq == 42
        ros2_msg = TS.deserialize_cdr(record.cdr, CLOUD)   # what a ROS 2 subscriber would decode
    assert ros2_msg.header.frame_id == "velodyne"
    assert (ros2_msg.header.stamp.sec, ros2_msg.header.stamp.nanosec) == (5, 7)
    np.testing.assert_array_equal(cloud_points(ros2_msg), pts)


def test_ros1_type_changed_in_ros2_is_migrated_field_by_field(tmp_path: Path) -> None:
    """sensor_msgs/Range gained ``variance`` in ROS 2: the rest is copied, the new field is 0."""
    from rosbags.rosbag1 import Writer as Ros1Writer
    from rosbags.typesys import Stores, get_typestore

    ros1 = get_typestore(Stores.ROS1_NOETIC)
    rng = "sensor_msgs/msg/Range"
    types = ros1.types
    header = types["std_msgs/msg/Header"](seq=3, stamp=types["builtin_interfaces/msg/Time"](sec=9, nanosec=1),
                                          frame_id="sonar")
    msg = types[rng](header=header, radiation_type=1, field_of_view=0.5, min_range=0.25, max_range=4.0, range=1.5)
    with Ros1Writer(tmp_path / "r.bag") as writer:
        conn = writer.add_connection("/range", rng, typestore=ros1)
        writer.write(conn, 1_000, ros1.serialize_ros1(msg, rng))
    with open_bag(tmp_path / "r.bag") as bag:
        (record,) = list(bag.messages())
        out = TS.deserialize_cdr(record.cdr, rng)
    assert (out.header.frame_id, out.header.stamp.sec, out.header.stamp.nanosec) == ("sonar", 9, 1)
    assert (out.radiation_type, out.field_of_view, out.min_range, out.max_range, out.range) == (1, 0.5, 0.25, 4.0, 1.5)
    assert out.variance == 0.0


@pytest.mark.parametrize("name", ["one.mcap", "dir_mcap", "dir_sqlite3"])
def test_offered_qos_profiles_read_back(tmp_path: Path, name: str) -> None:
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    latched = Qos(QosHistory.KEEP_ALL, 0, QosReliability.BEST_EFFORT, QosDurability.TRANSIENT_LOCAL,
                  QosTime(2147483647, 4294967295), QosTime(1, 2), QosLiveliness.MANUAL_BY_TOPIC, QosTime(3, 4), True)
    storage = "sqlite3" if name.endswith("sqlite3") else "mcap"
    with BagWriter(tmp_path / name, storage=storage) as bag:
        bag.add_topic("/a", "std_msgs/msg/String")
        bag.add_topic("/b", "std_msgs/msg/String", qos=[reliable_qos(5), latched])
        bag.write("/a", 1, TS.types["std_msgs/msg/String"](data="x"))
    with open_bag(tmp_path / name) as bag:
        assert bag.topics["/a"].qos == (reliable_qos(),)
        assert bag.topics["/b"].qos == (reliable_qos(5), latched)


def test_bare_storage_file_and_metadata_path_open(tmp_path: Path) -> None:
    write_sample(tmp_path / "d", storage="sqlite3")
    with open_bag(tmp_path / "d" / "d.db3") as bag:
        assert bag.topics["/points"].count == 4
    with open_bag(tmp_path / "d" / "metadata.yaml") as bag:
        assert bag.message_count == 8


def test_custom_type_with_msgdef_roundtrips(tmp_path: Path) -> None:
    out = tmp_path / "custom.mcap"
    with BagWriter(out) as bag:
        bag.add_topic("/c", "my_msgs/msg/Custom", msgdef="int32 a\nstring b\n")
        bag.write("/c", 10, bag.typestore.types["my_msgs/msg/Custom"](a=3, b="hi"))
    assert "my_msgs/msg/Custom" not in default_typestore().fielddefs, "the shared store must stay unmodified"
    with open_bag(out) as bag:
        (record,) = list(bag.messages())
        assert (record.message.a, record.message.b) == (3, "hi")


def test_writer_output_absent_after_exception(tmp_path: Path) -> None:
    for name, storage in (("x.mcap", "mcap"), ("xdir", "sqlite3")):
        out = tmp_path / name
        with pytest.raises(RuntimeError, match="boom"):
            with BagWriter(out, storage=storage) as bag:
                bag.add_topic("/note", "std_msgs/msg/String")
                bag.write("/note", 1, TS.types["std_msgs/msg/String"](data="a"))
                raise RuntimeError("boom")
        assert not out.exists()
    assert list(tmp_path.iterdir()) == []


def test_writer_refuses_existing_output_unless_overwrite(tmp_path: Path) -> None:
    out = tmp_path / "o.mcap"
    write_sample(out, frames=1)
    with pytest.raises(BagError, match="exists already"):
        BagWriter(out)
    write_sample_two = BagWriter(out, overwrite=True)
    with write_sample_two as bag:
        bag.add_topic("/note", "std_msgs/msg/String")
        bag.write("/note", 3, TS.types["std_msgs/msg/String"](data="new"))
    with open_bag(out) as bag:
        assert list(bag.topics) == ["/note"]


def test_writer_errors_name_the_problem(tmp_path: Path) -> None:
    with pytest.raises(BagError, match="storage"):
        BagWriter(tmp_path / "a", storage="rosbag1")
    with pytest.raises(BagError, match="ends in .mcap"):
        BagWriter(tmp_path / "a.mcap", storage="sqlite3")
    with BagWriter(tmp_path / "b.mcap") as bag:
        with pytest.raises(BagError, match="unknown message type 'nope_msgs/msg/X'"):
            bag.add_topic("/x", "nope_msgs/msg/X")
        with pytest.raises(BagError, match="'/y' was not added"):
            bag.write("/y", 1, b"")
        bag.add_topic("/s", "std_msgs/msg/String")
        with pytest.raises(BagError, match="stamp_ns"):
            bag.write("/s", -5, TS.types["std_msgs/msg/String"](data="a"))
        with pytest.raises(BagError, match="not a valid std_msgs/msg/String"):
            bag.write("/s", 5, object())
        with pytest.raises(BagError, match="already added"):
            bag.add_topic("/s", CLOUD)


def test_reader_errors_are_typed_and_name_the_bag(tmp_path: Path) -> None:
    with pytest.raises(BagError, match="does not exist"):
        open_bag(tmp_path / "missing.mcap")
    for name in ("garbage.mcap", "garbage.db3", "garbage.bag"):
        (tmp_path / name).write_bytes(b"this is not a bag " * 20)
        with pytest.raises(InputFileError, match=f"{name}.*cannot be read"):
            open_bag(tmp_path / name)
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(BagError, match="unknown bag format"):
        open_bag(tmp_path / "notes.txt")
    (tmp_path / "emptydir").mkdir()
    with pytest.raises(BagError, match="no metadata.yaml"):
        open_bag(tmp_path / "emptydir")


@pytest.mark.parametrize("kind", ["mcap", "sqlite3"])
def test_truncated_bag_is_an_error(tmp_path: Path, kind: str) -> None:
    out = tmp_path / "full"
    write_sample(out, storage=kind, frames=40)
    storage_file = out / f"full.{'mcap' if kind == 'mcap' else 'db3'}"
    data = storage_file.read_bytes()
    storage_file.write_bytes(data[: len(data) // 2])
    with pytest.raises(BagError, match="corrupt or truncated"):
        with open_bag(out) as bag:
            for _ in bag.messages():
                pass


def test_missing_topic_and_unknown_type(tmp_path: Path) -> None:
    out = tmp_path / "s"
    write_sample(out, storage="sqlite3", frames=1)
    with open_bag(out) as bag:
        with pytest.raises(BagError, match=r"no topic '/lidar'.*topics: /note, /points"):
            list(bag.messages(topics=["/lidar"]))
    # a bag whose type definitions are gone and whose type the Jazzy store does not know
    custom = tmp_path / "c"
    with BagWriter(custom, storage="sqlite3") as bag:
        bag.add_topic("/c", "my_msgs/msg/Custom", msgdef="int32 a\n")
        bag.add_topic("/s", "std_msgs/msg/String")
        bag.write("/c", 1, bag.typestore.types["my_msgs/msg/Custom"](a=1))
        bag.write("/s", 2, TS.types["std_msgs/msg/String"](data="kept"))
    with sqlite3.connect(custom / "c.db3") as con:
        con.execute("DELETE FROM message_definitions")
    with open_bag(custom) as bag:
        # known types fall back to the Jazzy store
        assert [r.message.data for r in bag.messages(topics=["/s"])] == ["kept"]
        (record,) = list(bag.messages(topics=["/c"]))
        with pytest.raises(BagError, match="unknown message type 'my_msgs/msg/Custom'"):
            _ = record.message


def test_directory_with_single_storage_file_but_no_metadata(tmp_path: Path) -> None:
    out = tmp_path / "d"
    write_sample(out, frames=2)
    (out / "metadata.yaml").unlink()
    with open_bag(out) as bag:
        assert bag.topics["/points"].count == 2
    shutil.copy(out / "d.mcap", out / "e.mcap")
    with pytest.raises(BagError, match="no metadata.yaml and 2 storage files"):
        open_bag(out)
