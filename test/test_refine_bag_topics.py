"""refine-bag's topic detection and --profile (issue 16): ground truth is never taken by default,
a choice among several candidates is explained, --strict-topics keeps the old error."""
from __future__ import annotations

import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

from dsmnet_ros.tools.refine_bag import CLOUD_TYPE, ODOM_TYPE, RefineBagError, detect_topics, is_ground_truth_topic


@dataclass
class _Topic:
    msgtype: str
    count: int


class _Bag:
    """The part of BagReader that detection reads: ``topics``, ``topics_of_type``, ``path``."""

    def __init__(self, **topics: tuple[str, int]) -> None:
        self.path = Path("fake.mcap")
        self.topics = {name.replace("__", "/"): _Topic(t, n) for name, (t, n) in topics.items()}

    def topics_of_type(self, msgtype: str) -> list[str]:
        return sorted(t for t, s in self.topics.items() if s.msgtype == msgtype)


def test_ground_truth_namespaces():
    assert is_ground_truth_topic("/gt/odom") and is_ground_truth_topic("/robot/ground_truth/odom")
    assert not is_ground_truth_topic("/odom") and not is_ground_truth_topic("/gt")  # a name, not a namespace
    assert not is_ground_truth_topic("/kiss/odometry")


def test_the_simulators_layout_takes_odom_not_gt_and_says_so():
    bag = _Bag(__points=(CLOUD_TYPE, 90), __odom=(ODOM_TYPE, 90), __gt__odom=(ODOM_TYPE, 90))
    notes: list[str] = []
    assert detect_topics(bag, notes=notes) == ("/points", "/odom")
    assert len(notes) == 1 and "/gt/odom" in notes[0] and "took /odom" in notes[0]


def test_two_candidates_left_take_the_busier_and_explain():
    bag = _Bag(__points=(CLOUD_TYPE, 90), __kiss__odom=(ODOM_TYPE, 90), __wheel__odom=(ODOM_TYPE, 500),
               __gt__odom=(ODOM_TYPE, 900))
    notes: list[str] = []
    assert detect_topics(bag, notes=notes)[1] == "/wheel/odom"
    assert "most messages" in notes[0] and "/kiss/odom (90 msgs)" in notes[0] and "/gt/odom" in notes[0]


def test_strict_topics_keeps_the_old_error():
    bag = _Bag(__points=(CLOUD_TYPE, 90), __odom=(ODOM_TYPE, 90), __gt__odom=(ODOM_TYPE, 90))
    with pytest.raises(RefineBagError, match="2 nav_msgs/msg/Odometry topics: /gt/odom .*--odom-topic"):
        detect_topics(bag, strict=True)


def test_only_ground_truth_is_an_error_unless_named():
    bag = _Bag(__points=(CLOUD_TYPE, 9), __gt__odom=(ODOM_TYPE, 9))
    with pytest.raises(RefineBagError, match="only ground-truth"):
        detect_topics(bag)
    assert detect_topics(bag, odom_topic="/gt/odom") == ("/points", "/gt/odom")


def test_refine_bag_on_the_simulators_capture_with_no_flags(tmp_path):
    """The README's example on the project's own capture: /gt/odom is skipped, auto picks object."""
    dsmnet = [sys.executable, "-m", "dsmnet_ros.tools.cli"]
    subprocess.run([*dsmnet, "simulate", "hpmb", "--object", "chair", "--groups", "3", "--odometry", "gt+drift",
                    "--out", str(tmp_path / "capture.mcap"), "--quiet"], check=True, capture_output=True)
    done = subprocess.run([*dsmnet, "refine-bag", str(tmp_path / "capture.mcap"), "--out",
                           str(tmp_path / "refined.mcap"), "-q"], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert "took /odom; skipped ground truth /gt/odom" in done.stdout
    assert "profile object (auto: " in done.stdout
    strict = subprocess.run([*dsmnet, "refine-bag", str(tmp_path / "capture.mcap"), "--out",
                             str(tmp_path / "strict.mcap"), "--strict-topics", "-q"], capture_output=True, text=True)
    assert strict.returncode != 0 and "choose one with --odom-topic" in strict.stderr
    forced = subprocess.run([*dsmnet, "refine-bag", str(tmp_path / "capture.mcap"), "--out",
                             str(tmp_path / "vehicle.mcap"), "--profile", "vehicle", "-q"],
                            capture_output=True, text=True)
    assert forced.returncode == 0, forced.stderr
    assert "profile vehicle (set by the profile parameter)" in forced.stdout
    assert "warning: map.voxel_size_m=0.1 is larger than a tenth" in forced.stdout
