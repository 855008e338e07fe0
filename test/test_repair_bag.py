"""dsmnet repair-bag: the messages of an MCAP recording that was cut off, recovered into a
complete MCAP that refine-bag and replay read (real files, written with BagWriter)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from test_bags import CLOUD, make_cloud

from dsmnet_ros.errors import InputFileError
from dsmnet_ros.io.bags import BagError, BagWriter, open_bag
from dsmnet_ros.tools.cli import main as dsmnet_main
from dsmnet_ros.tools.repair_bag import repair_mcap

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
