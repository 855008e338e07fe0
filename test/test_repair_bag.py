"""dsmnet repair-bag: the messages of an MCAP recording that was cut off, recovered into a
complete MCAP that refine-bag and replay read; rosbag2 directories (MCAP or sqlite3) repaired into
a new directory with a rebuilt metadata.yaml (real files, written with BagWriter / rosbags)."""
from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from test_bags import CLOUD, make_cloud

from dsmnet_ros.errors import InputFileError
from dsmnet_ros.io.bags import BagError, BagWriter, open_bag
from dsmnet_ros.tools.cli import main as dsmnet_main
from dsmnet_ros.tools.repair_bag import repair_bag_dir, repair_mcap

FRAMES = 40


def _write_recording(path: Path) -> None:
    """40 clouds of 20k points (about 10 MB: several 1 MB chunks) and a string per frame."""
    rng = np.random.default_rng(3)
    from dsmnet_ros.io.bags import default_typestore

    String = default_typestore().types["std_msgs/msg/String"]
    with BagWriter(path) as bag:
        bag.add_topic("/points", CLOUD)
        bag.add_topic("/note", "std_msgs/msg/String")
        for i in range(FRAMES):
            stamp = 1_700_000_000_000_000_000 + i * 100_000_000
            bag.write("/points", stamp, make_cloud(stamp, rng.normal(size=(20_000, 3))))
            bag.write("/note", stamp + 1, String(data=f"frame {i}"))


def _messages(path: Path) -> list[tuple[str, int, bytes]]:
    with open_bag(path) as bag:
        return [(m.topic, m.stamp_ns, bytes(m.rawdata)) for m in bag.messages()]


def test_a_cut_recording_is_refused_with_the_fix_and_repaired_up_to_the_cut(tmp_path, capsys):
    full, cut, fixed = tmp_path / "full.mcap", tmp_path / "cut.mcap", tmp_path / "fixed.mcap"
    _write_recording(full)
    data = full.read_bytes()
    cut.write_bytes(data[: int(0.55 * len(data))])
    with pytest.raises(BagError, match="dsmnet repair-bag"):
        open_bag(cut).open()
    assert dsmnet_main(["repair-bag", str(cut), str(fixed)]) == 0
    out = capsys.readouterr().out
    assert "cut off" in out and "/points" in out
    original, repaired = _messages(full), _messages(fixed)
    # the complete chunks before the cut, byte for byte and in order; the cut chunk is lost
    assert 0.2 * len(original) < len(repaired) < 0.55 * len(original), (len(repaired), len(original))
    assert sorted(repaired, key=lambda m: (m[1], m[0])) == sorted(original, key=lambda m: (m[1], m[0]))[:len(repaired)]
    with open_bag(fixed) as bag:
        assert bag.topics["/points"].msgtype == CLOUD and bag.topics["/points"].count > 5
    # the output exists now: refused without --overwrite, and the input is never the output
    assert dsmnet_main(["repair-bag", str(cut), str(fixed)]) == 2
    assert "--overwrite" in capsys.readouterr().err


def test_a_complete_recording_is_copied_whole_and_bad_inputs_are_named(tmp_path, capsys):
    full, copy = tmp_path / "full.mcap", tmp_path / "copy.mcap"
    _write_recording(full)
    summary = repair_mcap(full, copy)
    assert summary.complete and summary.messages == 2 * FRAMES and not summary.stopped
    assert _messages(copy) == _messages(full)
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    with pytest.raises(InputFileError, match="not an MCAP file"):
        repair_mcap(junk, tmp_path / "x.mcap")
    header_only = tmp_path / "header.mcap"
    header_only.write_bytes(full.read_bytes()[:200])
    with pytest.raises(InputFileError, match="no complete message"):
        repair_mcap(header_only, tmp_path / "y.mcap")
    assert not (tmp_path / "y.mcap").exists()  # nothing half-written
    assert dsmnet_main(["repair-bag", str(tmp_path / "missing.mcap"), str(tmp_path / "z.mcap")]) == 2
    assert "missing.mcap" in capsys.readouterr().err


# --------------------------------------------------------------------------------------------
# rosbag2 directories (what `ros2 bag record` writes)
# --------------------------------------------------------------------------------------------


def _write_dir(path: Path, storage: str, points: int = 20_000) -> None:
    """The recording of :func:`_write_recording` as a rosbag2 directory (BagWriter, rosbags)."""
    rng = np.random.default_rng(3)
    from dsmnet_ros.io.bags import default_typestore

    String = default_typestore().types["std_msgs/msg/String"]
    with BagWriter(path, storage=storage) as bag:
        bag.add_topic("/points", CLOUD)
        bag.add_topic("/note", "std_msgs/msg/String")
        for i in range(FRAMES):
            stamp = 1_700_000_000_000_000_000 + i * 100_000_000
            bag.write("/points", stamp, make_cloud(stamp, rng.normal(size=(points, 3))))
            bag.write("/note", stamp + 1, String(data=f"frame {i}"))


def _info(bag_dir: Path) -> dict:
    from ruamel.yaml import YAML

    return YAML(typ="safe").load((bag_dir / "metadata.yaml").read_text())["rosbag2_bagfile_information"]


def _save_info(bag_dir: Path, info: dict) -> None:
    from ruamel.yaml import YAML

    yaml = YAML(typ="safe")
    yaml.default_flow_style = False
    with open(bag_dir / "metadata.yaml", "w") as fh:
        yaml.dump({"rosbag2_bagfile_information": info}, fh)


def _check_metadata_matches(bag_dir: Path, messages: list[tuple[str, int, bytes]]) -> None:
    """metadata.yaml counts what the files hold, and the project's reader reports the same."""
    info = _info(bag_dir)
    per_topic = Counter(topic for topic, _, _ in messages)
    stamps = [stamp for _, stamp, _ in messages]
    assert info["message_count"] == len(messages)
    assert {t["topic_metadata"]["name"]: t["message_count"] for t in info["topics_with_message_count"]} == per_topic
    assert info["starting_time"]["nanoseconds_since_epoch"] == min(stamps)
    assert info["duration"]["nanoseconds"] == max(stamps) - min(stamps)
    assert sum(f["message_count"] for f in info["files"]) == len(messages)
    with open_bag(bag_dir) as bag:
        assert bag.message_count == len(messages)
        assert {t: s.count for t, s in bag.topics.items()} == per_topic
        assert (bag.start_ns, bag.end_ns) == (min(stamps), max(stamps))
        assert bag.topics["/points"].msgtype == CLOUD and len(bag.topics["/points"].qos) == 1


def _key(message: tuple[str, int, bytes]) -> tuple[int, str]:
    return message[1], message[0]


def _left_over(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


def test_a_cut_mcap_rosbag2_directory_without_metadata_is_repaired_with_rebuilt_metadata(tmp_path, capsys):
    full, cut, fixed = tmp_path / "full", tmp_path / "cut", tmp_path / "fixed"
    _write_dir(full, "mcap")
    (storage,) = full.glob("*.mcap")
    cut.mkdir()
    data = storage.read_bytes()
    (cut / storage.name).write_bytes(data[: int(0.55 * len(data))])  # killed mid-write: no metadata.yaml
    with pytest.raises(BagError, match="dsmnet repair-bag"):
        open_bag(cut).open()
    assert dsmnet_main(["repair-bag", str(cut), str(fixed)]) == 0
    out = capsys.readouterr().out
    assert "cut off" in out and "metadata.yaml: missing" in out and "/points: " in out, out
    original, repaired = _messages(full), _messages(fixed)
    # the complete chunks before the cut, byte for byte; the cut chunk is lost
    assert 0.2 * len(original) < len(repaired) < 0.55 * len(original), (len(repaired), len(original))
    assert sorted(repaired, key=_key) == sorted(original, key=_key)[:len(repaired)]
    _check_metadata_matches(fixed, repaired)
    assert f"{len(repaired)} messages in 1 file" in out
    assert sorted(p.name for p in fixed.iterdir()) == sorted(["metadata.yaml", storage.name])
    with open_bag(full) as a, open_bag(fixed) as b:  # QoS and types come from the storage file
        assert a.topics["/points"].qos == b.topics["/points"].qos
    # the same cut with the metadata.yaml of the whole recording (stale): rewritten to the truth
    (cut / "metadata.yaml").write_bytes((full / "metadata.yaml").read_bytes())
    assert dsmnet_main(["repair-bag", str(cut), str(tmp_path / "fixed2")]) == 0
    assert f"stale (it said {2 * FRAMES} messages, the files hold {len(repaired)})" in capsys.readouterr().out
    _check_metadata_matches(tmp_path / "fixed2", repaired)
    assert _messages(tmp_path / "fixed2") == _messages(fixed)
    assert _left_over(tmp_path) == []


def test_a_sqlite3_directory_with_stale_or_missing_metadata_gets_it_rebuilt(tmp_path, capsys):
    rec = tmp_path / "rec"
    _write_dir(rec, "sqlite3", points=2_000)
    (db,) = rec.glob("*.db3")
    original = _messages(rec)
    info = _info(rec)
    # what a split or an earlier stop would have left: fewer messages, a shorter span
    info["message_count"] = 10
    for topic in info["topics_with_message_count"]:
        topic["message_count"] = 5
    info["duration"]["nanoseconds"] = 400_000_000
    _save_info(rec, info)
    with open_bag(rec) as bag:
        assert bag.message_count == 10  # the reader trusts metadata.yaml
    fixed = tmp_path / "fixed"
    assert dsmnet_main(["repair-bag", str(rec), str(fixed)]) == 0
    out = capsys.readouterr().out
    assert f"stale (it said 10 messages, the files hold {2 * FRAMES})" in out and "integrity ok" in out, out
    assert (fixed / db.name).read_bytes() == db.read_bytes()  # the database is copied as it is
    _check_metadata_matches(fixed, original)
    assert _messages(fixed) == original
    assert _info(fixed)["storage_identifier"] == "sqlite3"
    # no metadata.yaml at all
    (rec / "metadata.yaml").unlink()
    assert dsmnet_main(["repair-bag", str(rec), str(tmp_path / "fixed2")]) == 0
    assert "metadata.yaml: missing" in capsys.readouterr().out
    _check_metadata_matches(tmp_path / "fixed2", original)
    assert _messages(tmp_path / "fixed2") == original
    assert _left_over(tmp_path) == []


def test_a_leftover_sqlite_wal_is_applied_in_the_copy_and_the_input_is_untouched(tmp_path, capsys):
    import shutil
    import sqlite3

    rec, cut = tmp_path / "rec", tmp_path / "cut"
    _write_dir(rec, "sqlite3", points=500)
    (db,) = rec.glob("*.db3")
    cut.mkdir()
    con = sqlite3.connect(db, isolation_level=None)
    con.execute("PRAGMA journal_mode=WAL")
    con.execute("PRAGMA wal_autocheckpoint=0")
    # ten more frames of both topics, committed to the write-ahead log only
    con.execute("INSERT INTO messages (topic_id, timestamp, data) SELECT topic_id, timestamp + 4000000000, data "
                "FROM messages WHERE timestamp < 1700000001000000000")
    for name in (db.name, db.name + "-wal"):  # the power went off here: the WAL was never checkpointed
        shutil.copyfile(rec / name, cut / name)
    con.close()
    wal = (cut / (db.name + "-wal")).read_bytes()
    with open_bag(cut) as bag:
        assert bag.message_count == 2 * FRAMES  # rosbags opens the database immutable: it ignores the WAL
    fixed = tmp_path / "fixed"
    assert dsmnet_main(["repair-bag", str(cut), str(fixed)]) == 0
    out = capsys.readouterr().out
    assert f"{db.name}-wal" in out and "20 messages that readers ignoring it" in out, out
    assert sorted(p.name for p in fixed.iterdir()) == sorted([db.name, "metadata.yaml"])
    repaired = _messages(fixed)
    assert len(repaired) == 2 * FRAMES + 20
    _check_metadata_matches(fixed, repaired)
    assert (cut / (db.name + "-wal")).read_bytes() == wal and not (cut / (db.name + "-shm")).exists()


def test_a_damaged_database_is_refused_by_name_and_nothing_is_written(tmp_path, capsys):
    rec = tmp_path / "rec"
    _write_dir(rec, "sqlite3", points=2_000)
    (db,) = rec.glob("*.db3")
    good = db.read_bytes()
    junk = np.random.default_rng(1).integers(0, 256, 8192, dtype=np.uint8).tobytes()
    for offset in (0, int(0.4 * len(good))):  # a junk header; junk in the b-tree pages
        db.write_bytes(good[:offset] + junk + good[offset + len(junk):])
        with pytest.raises(InputFileError, match=f"{db.name}.* is damaged beyond reading"):
            repair_bag_dir(rec, tmp_path / "fixed")
        assert dsmnet_main(["repair-bag", str(rec), str(tmp_path / "fixed")]) == 2
        assert str(db) in capsys.readouterr().err
        assert sorted(p.name for p in tmp_path.iterdir()) == ["rec"]  # no output, no temporary


def test_an_existing_output_and_inputs_that_are_not_bags_are_refused_by_name(tmp_path, capsys):
    rec = tmp_path / "rec"
    _write_dir(rec, "sqlite3", points=100)
    taken = tmp_path / "taken"
    taken.mkdir()
    (taken / "notes.txt").write_text("mine")
    assert dsmnet_main(["repair-bag", str(rec), str(taken)]) == 2
    assert f"output exists already: '{taken}'" in capsys.readouterr().err
    assert dsmnet_main(["repair-bag", str(rec), str(taken), "--overwrite"]) == 2  # not a bag: never replaced
    assert str(taken) in capsys.readouterr().err and (taken / "notes.txt").read_text() == "mine"
    assert dsmnet_main(["repair-bag", str(rec), str(rec / "inside")]) == 2
    assert "inside the input" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    (tmp_path / "notes.txt").write_text("not a bag")
    (db,) = rec.glob("*.db3")
    for bad in (tmp_path / "empty", tmp_path / "notes.txt", db):
        assert dsmnet_main(["repair-bag", str(bad), str(tmp_path / "out")]) == 2
        err = capsys.readouterr().err
        assert str(bad) in err and ("not a rosbag2 directory" in err or "neither an MCAP file" in err), err
    assert not (tmp_path / "out").exists() and _left_over(tmp_path) == []
    # --overwrite replaces a rosbag2 directory this tool wrote, never the input
    assert dsmnet_main(["repair-bag", str(rec), str(tmp_path / "out")]) == 0
    assert dsmnet_main(["repair-bag", str(rec), str(tmp_path / "out"), "--overwrite"]) == 0
    assert dsmnet_main(["repair-bag", str(rec), str(rec), "--overwrite"]) == 2
    assert "is the input bag" in capsys.readouterr().err and _messages(rec) == _messages(tmp_path / "out")


def test_split_mcap_files_are_repaired_in_rosbag2_order_and_an_empty_last_one_is_dropped(tmp_path, capsys):
    from dsmnet_ros.io.bags import default_typestore

    String = default_typestore().types["std_msgs/msg/String"]
    cut = tmp_path / "rec"
    cut.mkdir()
    rng = np.random.default_rng(5)
    for index in (0, 1, 2, 10):  # the files of a split recording; numeric order, not text order
        with BagWriter(cut / f"rec_{index}.mcap") as bag:
            bag.add_topic("/points", CLOUD)
            bag.add_topic("/note", "std_msgs/msg/String")
            frames, points = (40, 20_000) if index == 10 else (10, 5_000)  # the last: several 1 MB chunks
            for i in range(frames):
                stamp = 1_700_000_000_000_000_000 + (index * 10 + i) * 100_000_000
                bag.write("/points", stamp, make_cloud(stamp, rng.normal(size=(points, 3))))
                bag.write("/note", stamp + 1, String(data=f"{index} {i}"))
    whole = [m for index in (0, 1, 2, 10) for m in _messages(cut / f"rec_{index}.mcap")]
    last = cut / "rec_10.mcap"
    data = last.read_bytes()
    last.write_bytes(data[: int(0.55 * len(data))])  # the file being written at the cut
    (cut / "rec_11.mcap").write_bytes(b"")  # opened by the recorder, nothing written yet
    fixed = tmp_path / "fixed"
    assert dsmnet_main(["repair-bag", str(cut), str(fixed)]) == 0
    out = capsys.readouterr().out
    assert "rec_11.mcap: dropped" in out and "rec_10.mcap: cut off" in out and "rec_2.mcap: complete" in out, out
    info = _info(fixed)
    assert info["relative_file_paths"] == ["rec_0.mcap", "rec_1.mcap", "rec_2.mcap", "rec_10.mcap"]
    assert [f["message_count"] for f in info["files"]][:3] == [20, 20, 20]
    repaired = _messages(fixed)
    assert 60 + 0.2 * 80 < len(repaired) < 60 + 0.55 * 80, len(repaired)
    assert repaired == whole[:len(repaired)]  # all of the first three files, then the part before the cut
    _check_metadata_matches(fixed, repaired)


def test_a_leftover_rollback_journal_is_rolled_back_in_the_copy(tmp_path, capsys):
    import shutil
    import sqlite3

    rec, cut = tmp_path / "rec", tmp_path / "cut"
    _write_dir(rec, "sqlite3", points=2_000)
    original = _messages(rec)
    (db,) = rec.glob("*.db3")
    cut.mkdir()
    con = sqlite3.connect(db, isolation_level=None)
    con.execute("PRAGMA cache_size=5")  # spill pages of the open transaction into the database file
    con.execute("BEGIN")
    con.execute("INSERT INTO messages (topic_id, timestamp, data) SELECT topic_id, timestamp + 4000000000, data "
                "FROM messages")
    con.execute("DELETE FROM messages WHERE timestamp < 1700000001000000000")
    journal = rec / (db.name + "-journal")
    assert journal.stat().st_size > 0
    for name in (db.name, journal.name):  # killed with the transaction open
        shutil.copyfile(rec / name, cut / name)
    con.execute("ROLLBACK")
    con.close()
    fixed = tmp_path / "fixed"
    assert dsmnet_main(["repair-bag", str(cut), str(fixed)]) == 0
    out = capsys.readouterr().out
    assert f"{journal.name}: a rollback journal was left behind" in out, out
    assert sorted(p.name for p in fixed.iterdir()) == sorted([db.name, "metadata.yaml"])
    assert _messages(fixed) == original  # the committed state, before the unfinished transaction
    _check_metadata_matches(fixed, original)
    assert (cut / journal.name).exists()  # the input is untouched
