"""``dsmnet replay``: real bags in tmp_path played into real rclpy subscribers over loopback DDS."""
from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from ros_helpers import interrupt, ros_env, wait_for
from test_bags import CLOUD, TS, cloud_points, make_cloud

from dsmnet_ros.io.bags import BagWriter, open_bag

BAG_T0 = 1_700_000_000_000_000_000
STEP_NS = 100_000_000


def dsmnet(*args: str) -> list[str]:
    return [sys.executable, "-m", "dsmnet_ros.tools.cli", *args]


def write_cloud_bag(path: Path, frames: int = 10) -> list[np.ndarray]:
    rng = np.random.default_rng(3)
    clouds = [rng.normal(size=(200, 3)).astype(np.float32) for _ in range(frames)]
    String = TS.types["std_msgs/msg/String"]
    with BagWriter(path) as bag:
        bag.add_topic("/points", CLOUD)
        bag.add_topic("/note", "std_msgs/msg/String")
        for i, pts in enumerate(clouds):
            bag.write("/points", BAG_T0 + i * STEP_NS, make_cloud(BAG_T0 + i * STEP_NS, pts))
            bag.write("/note", BAG_T0 + i * STEP_NS + 1, String(data=f"n{i}"))
    return clouds


class Listener:
    """An rclpy node in its own context and executor thread, recording what arrives on topics."""

    def __init__(self, subscriptions: dict[str, type], raw: bool = False) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import QoSProfile, ReliabilityPolicy

        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node("replay_listener", context=self.context)
        self.received: dict[str, list] = {topic: [] for topic in subscriptions}
        self.lock = threading.Lock()
        qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        for topic, cls in subscriptions.items():
            self.node.create_subscription(cls, topic, self._callback(topic), qos, raw=raw)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self.executor.spin, daemon=True)
        self.thread.start()

    def _callback(self, topic: str):
        def store(msg) -> None:
            with self.lock:
                self.received[topic].append(msg)
        return store

    def count(self, topic: str) -> int:
        with self.lock:
            return len(self.received[topic])

    def close(self) -> None:
        import rclpy

        self.executor.shutdown()
        self.thread.join(timeout=5)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)

    def __enter__(self) -> Listener:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def run_replay(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run(dsmnet("replay", *args), env=ros_env(), capture_output=True, text=True, timeout=timeout)


def test_replay_publishes_the_stored_bytes_with_remap_and_topic_filter(tmp_path: Path) -> None:
    from sensor_msgs.msg import PointCloud2
    from std_msgs.msg import String

    bag_path = tmp_path / "clouds.mcap"
    write_cloud_bag(bag_path)
    with open_bag(bag_path) as bag:
        stored = [r.rawdata for r in bag.messages(topics=["/points"])]
    with Listener({"/cloud_in": PointCloud2, "/note": String}, raw=True) as listener:
        done = run_replay(str(bag_path), "--fast", "--topics", "/points", "--remap", "/points:=/cloud_in",
                          "--wait-for-subscribers", "1")
        assert done.returncode == 0, done.stderr
        assert wait_for(lambda: listener.count("/cloud_in") == 10, 10)
        time.sleep(0.3)  # nothing else may arrive: /note was filtered out
        with listener.lock:
            received = list(listener.received["/cloud_in"])
            notes = len(listener.received["/note"])
    # DDS pads a serialized payload to a multiple of 4 bytes; everything before that is the bag's bytes
    assert len(received) == len(stored)
    for got, want in zip(received, stored):
        assert got[: len(want)] == want, "replay must publish the bag's CDR bytes unchanged and in order"
        assert len(got) - len(want) < 4 and set(got[len(want):]) <= {0}
    assert notes == 0
    assert "published 10 messages" in done.stdout
    assert "/cloud_in 10" in done.stdout
    assert "replay: 10/10 msgs" in done.stderr, "the progress line reports the final count"


def test_replay_skips_types_it_cannot_publish(tmp_path: Path) -> None:
    from std_msgs.msg import String

    bag_path = tmp_path / "custom.mcap"
    with BagWriter(bag_path) as bag:
        bag.add_topic("/custom", "my_msgs/msg/Custom", msgdef="int32 a\n")
        bag.add_topic("/note", "std_msgs/msg/String")
        bag.write("/custom", 1, bag.typestore.types["my_msgs/msg/Custom"](a=1))
        bag.write("/note", 2, TS.types["std_msgs/msg/String"](data="still played"))
    with Listener({"/note": String}) as listener:
        done = run_replay(str(bag_path), "--fast", "--wait-for-subscribers", "1", "-q")
        assert done.returncode == 0, done.stderr
        assert wait_for(lambda: listener.count("/note") == 1, 10)
        assert listener.received["/note"][0].data == "still played"
    assert "skipping /custom: message type my_msgs/msg/Custom is not installed" in done.stderr
    only_custom = run_replay(str(bag_path), "--topics", "/custom", "-q")
    assert only_custom.returncode == 2
    assert "none of the selected topics can be published" in only_custom.stderr


def test_replay_window_rate_and_clock(tmp_path: Path) -> None:
    from rosgraph_msgs.msg import Clock
    from std_msgs.msg import String

    bag_path = tmp_path / "dir_bag"
    write_cloud_bag(bag_path)
    with Listener({"/note": String, "/clock": Clock}) as listener:
        # bag time [0.25 s, 0.55 s] from the start holds notes 3, 4 and 5
        done = run_replay(str(bag_path), "--topics", "/note", "--start-offset", "0.25", "--playback-duration",
                          "0.3", "--rate", "5", "--clock", "100", "--wait-for-subscribers", "1")
        assert done.returncode == 0, done.stderr
        assert wait_for(lambda: listener.count("/note") == 3, 10)
        with listener.lock:
            notes = [m.data for m in listener.received["/note"]]
            clock_ns = [m.clock.sec * 1_000_000_000 + m.clock.nanosec for m in listener.received["/clock"]]
    assert notes == ["n3", "n4", "n5"]
    assert clock_ns, "/clock was requested"
    assert clock_ns == sorted(clock_ns), "/clock must not go backwards within one pass"
    assert BAG_T0 + 250_000_000 <= clock_ns[0] and clock_ns[-1] <= BAG_T0 + 550_000_001


def test_replay_ros1_bag_as_ros2_messages(tmp_path: Path) -> None:
    from rosbags.rosbag1 import Writer as Ros1Writer
    from rosbags.typesys import Stores, get_typestore
    from sensor_msgs.msg import PointCloud2

    ros1 = get_typestore(Stores.ROS1_NOETIC)
    path = tmp_path / "old.bag"
    pts = np.arange(60, dtype=np.float32).reshape(20, 3)
    ros2_msg = make_cloud(BAG_T0, pts, frame_id="velodyne")
    types = ros1.types
    ros1_msg = types[CLOUD](
        header=types["std_msgs/msg/Header"](seq=9, stamp=types["builtin_interfaces/msg/Time"](
            sec=ros2_msg.header.stamp.sec, nanosec=ros2_msg.header.stamp.nanosec), frame_id="velodyne"),
        height=1, width=20,
        fields=[types["sensor_msgs/msg/PointField"](name=n, offset=4 * i, datatype=7, count=1) for i,
                n in enumerate("xyz")],
        is_bigendian=False, point_step=12, row_step=240, data=ros2_msg.data, is_dense=True)
    with Ros1Writer(path) as writer:
        conn = writer.add_connection("/velodyne_points", CLOUD, typestore=ros1)
        for i in range(3):
            writer.write(conn, BAG_T0 + i, ros1.serialize_ros1(ros1_msg, CLOUD))
    with Listener({"/velodyne_points": PointCloud2}) as listener:
        done = run_replay(str(path), "--fast", "--wait-for-subscribers", "1")
        assert done.returncode == 0, done.stderr
        assert wait_for(lambda: listener.count("/velodyne_points") == 3, 10)
        msg = listener.received["/velodyne_points"][0]
    assert msg.header.frame_id == "velodyne"
    assert msg.width == 20
    np.testing.assert_array_equal(cloud_points(msg), pts)


def test_replay_loop_stops_cleanly_on_ctrl_c(tmp_path: Path) -> None:
    from std_msgs.msg import String

    bag_path = tmp_path / "loop.mcap"
    write_cloud_bag(bag_path, frames=5)
    with Listener({"/note": String}) as listener:
        proc = subprocess.Popen(dsmnet("replay", str(bag_path), "--loop", "--rate", "2", "--topics", "/note",
                                       "--wait-for-subscribers", "1"),
                                env=ros_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            # 5 notes per pass: more than 5 received means it looped
            assert wait_for(lambda: listener.count("/note") > 6, 30), "replay did not loop"
        finally:
            rc, _ = interrupt(proc, timeout_s=30)
        out, err = proc.communicate()
    assert rc == 0, err
    assert "Traceback" not in err
    assert "interrupted after" in out
    with listener.lock:
        data = [m.data for m in listener.received["/note"]]
    assert data[:7] == ["n0", "n1", "n2", "n3", "n4", "n0", "n1"]


def test_replay_stops_on_sigint_even_when_started_with_sigint_ignored(tmp_path: Path) -> None:
    """A shell script's background job ('dsmnet replay bag &') inherits SIGINT ignored; Python
    then installs no KeyboardInterrupt handler, and the replay used to ignore Ctrl-C / kill -INT."""
    from std_msgs.msg import String

    bag_path = tmp_path / "bg.mcap"
    write_cloud_bag(bag_path, frames=5)

    def ignore_sigint() -> None:
        signal.signal(signal.SIGINT, signal.SIG_IGN)

    with Listener({"/note": String}) as listener:
        proc = subprocess.Popen(dsmnet("replay", str(bag_path), "--loop", "--rate", "2", "--topics", "/note",
                                       "--wait-for-subscribers", "1"),
                                env=ros_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                preexec_fn=ignore_sigint)
        try:
            assert wait_for(lambda: listener.count("/note") >= 2, 30), "replay published nothing"
        finally:
            rc, _ = interrupt(proc, timeout_s=30)
        out, err = proc.communicate()
    assert rc == 0, f"replay did not stop on SIGINT (rc {rc}): {err}"
    assert "interrupted after" in out


@pytest.mark.parametrize("case", ["missing_bag", "corrupt_bag", "missing_topic", "bad_remap", "bad_rate"])
def test_replay_user_errors_are_one_line(tmp_path: Path, case: str) -> None:
    bag_path = tmp_path / "ok.mcap"
    write_cloud_bag(bag_path, frames=1)
    (tmp_path / "corrupt.mcap").write_bytes(b"\x89MCAP0\r\n" + b"\0" * 100)
    args, expected = {
        "missing_bag": ([str(tmp_path / "nope.mcap")], "does not exist"),
        "corrupt_bag": ([str(tmp_path / "corrupt.mcap")], "cannot be read"),
        "missing_topic": ([str(bag_path), "--topics", "/lidar"], "no topic '/lidar'"),
        "bad_remap": ([str(bag_path), "--remap", "/points=/x"], "FROM:=TO"),
        "bad_rate": ([str(bag_path), "--rate", "0"], "--rate must be > 0"),
    }[case]
    done = run_replay(*args)
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1, done.stderr
    assert expected in lines[0]
    assert lines[0].startswith("dsmnet replay: error:")



@pytest.mark.parametrize("qos_option,expected", [(None, "RELIABLE"), ("bag", "BEST_EFFORT")])
def test_replay_qos_reliable_by_default_or_as_recorded(tmp_path: Path, qos_option: str | None,
                                                       expected: str) -> None:
    from rosbags.interfaces import QosReliability

    from dsmnet_ros.io.bags import reliable_qos

    bag_path = tmp_path / "be.mcap"
    best_effort = reliable_qos()._replace(reliability=QosReliability.BEST_EFFORT)
    with BagWriter(bag_path) as bag:
        bag.add_topic("/sensor", "std_msgs/msg/String", qos=best_effort)
        bag.write("/sensor", 1, TS.types["std_msgs/msg/String"](data="x"))
    args = [str(bag_path), "--delay", "30", "-q"] + (["--qos", qos_option] if qos_option else [])
    proc = subprocess.Popen(dsmnet("replay", *args), env=ros_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    with Listener({}) as probe:
        try:
            assert wait_for(lambda: len(probe.node.get_publishers_info_by_topic("/sensor")) == 1, 30)
            (info,) = probe.node.get_publishers_info_by_topic("/sensor")
        finally:
            rc, _ = interrupt(proc, timeout_s=30)
            proc.communicate()
    assert info.qos_profile.reliability.name == expected
    assert rc == 0
