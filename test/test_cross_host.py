"""Across hosts over DDS: the installed ``refiner`` in one network namespace, ``dsmnet replay`` in
another, joined by a veth pair, both on launch_scripts/fastdds_network.xml (unicast peers + an
interface allow-list). The two namespaces stand in for the GPU host and the robot.

Traffic stays inside the two namespaces: the veth addresses (10.200.N.1/30, 10.200.N.2/30) exist
only there, there is no route out, and the namespaces are deleted in a ``finally``. Only the
processes this test starts use the network profile; everything else keeps the loopback one
(conftest). Skipped, with the reason, where namespaces cannot be made (not root, no ``ip``).

What it checks: the replay's clouds and odometry cross the veth (its byte counters), the node
refines every cloud with nothing dropped, a subscriber in the refiner's namespace receives
``/refiner/path`` and ``/refiner/cloud``, and the trajectory the node saves equals offline
``dsmnet refine-bag`` on the same bag (as test_parity does over loopback).
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from ros_helpers import interrupt, refiner_executable, ros_env
from test_parity import PARAMS
from test_refine_bag import write_drive_bag

from dsmnet_ros.io.trajectory import read_tum

REPO = Path(__file__).resolve().parents[1]
NETWORK_PROFILE = REPO / "launch_scripts" / "fastdds_network.xml"

#: runs in the refiner's namespace: counts the node's outputs and waits for its diagnostics to
#: say the whole bag was processed; prints one JSON line and exits
PROBE = r"""
import json, sys, threading, time
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Path
from rclpy.executors import SingleThreadedExecutor
from sensor_msgs.msg import PointCloud2

n_clouds, timeout_s = int(sys.argv[1]), float(sys.argv[2])
rclpy.init()
node = rclpy.create_node("cross_host_probe")
counts = {"path": 0, "cloud": 0}
diag = {}
lock = threading.Lock()

def on_diag(msg):
    for status in msg.status:
        if status.name.startswith("refiner"):
            with lock:
                diag.clear(); diag.update({kv.key: kv.value for kv in status.values})

def counter(key):
    def on_msg(msg):
        with lock:
            counts[key] += 1
    return on_msg

node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 10)
node.create_subscription(Path, "/refiner/path", counter("path"), 50)
node.create_subscription(PointCloud2, "/refiner/cloud", counter("cloud"), 50)
executor = SingleThreadedExecutor()
executor.add_node(node)
thread = threading.Thread(target=executor.spin, daemon=True)
thread.start()
deadline = time.monotonic() + timeout_s
# ready once this node has matched the refiner's outputs (discovery across the veth)
while time.monotonic() < deadline and not (node.count_publishers("/refiner/path") and
                                           node.count_publishers("/refiner/cloud") and diag):
    time.sleep(0.1)
print("probe: ready", flush=True)
done = False
while time.monotonic() < deadline and not done:
    time.sleep(0.1)
    with lock:
        done = (diag.get("frames_processed") == str(n_clouds) and diag.get("queue_depth_clouds") == "0"
                and counts["path"] > 0)
time.sleep(0.5)  # the last window's outputs
with lock:
    print(json.dumps({"done": done, "counts": counts, "diagnostics": diag}), flush=True)
executor.shutdown()
thread.join(timeout=5)
node.destroy_node()
rclpy.try_shutdown()
"""


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check, timeout=30)


class VethPair:
    """Two network namespaces joined by a veth pair with /30 addresses private to the pair."""

    def __init__(self) -> None:
        tag = os.getpid() % 100_000
        self.ns = (f"dsmnet_xh{tag}_a", f"dsmnet_xh{tag}_b")
        self.dev = (f"dxh{tag}a", f"dxh{tag}b")
        subnet = 1 + tag % 250
        self.addr = (f"10.200.{subnet}.1", f"10.200.{subnet}.2")

    def create(self) -> None:
        for ns in self.ns:
            _ip("netns", "add", ns)
        _ip("link", "add", self.dev[0], "type", "veth", "peer", "name", self.dev[1])
        for ns, dev, addr in zip(self.ns, self.dev, self.addr):
            _ip("link", "set", dev, "netns", ns)
            _ip("-n", ns, "addr", "add", f"{addr}/30", "dev", dev)
            _ip("-n", ns, "link", "set", dev, "up")
            _ip("-n", ns, "link", "set", "lo", "up")

    def delete(self) -> None:
        for ns in self.ns:  # deleting a namespace deletes its end of the veth, and so the pair
            _ip("netns", "del", ns, check=False)

    def rx_bytes(self, side: int) -> int:
        stats = _ip("-n", self.ns[side], "-j", "-s", "link", "show", self.dev[side]).stdout
        return int(json.loads(stats)[0]["stats64"]["rx"]["bytes"])

    def env(self, side: int) -> dict[str, str]:
        """The environment of a process in namespace ``side``: the network profile, this side's
        address as the only interface, the other side's as the unicast peer."""
        return ros_env(FASTRTPS_DEFAULT_PROFILES_FILE=str(NETWORK_PROFILE),
                       FASTDDS_DEFAULT_PROFILES_FILE=str(NETWORK_PROFILE),
                       DSMNET_DDS_INTERFACE=self.addr[side], DSMNET_DDS_PEER=self.addr[1 - side],
                       PYTHONFAULTHANDLER="1")

    def exec(self, side: int) -> list[str]:
        return ["ip", "netns", "exec", self.ns[side]]


@pytest.fixture
def veth_pair():
    if shutil.which("ip") is None:
        pytest.skip("no 'ip' command (iproute2): cannot make network namespaces")
    if os.geteuid() != 0:
        pytest.skip("network namespaces need root (CAP_SYS_ADMIN and CAP_NET_ADMIN)")
    pair = VethPair()
    try:
        pair.create()
    except subprocess.CalledProcessError as err:
        pair.delete()
        pytest.skip(f"cannot make network namespaces: {' '.join(err.cmd)}: {err.stderr.strip()}")
    try:
        yield pair
    finally:
        pair.delete()


def test_network_profile_is_unicast_udp_on_one_interface() -> None:
    text = NETWORK_PROFILE.read_text()
    assert "<useBuiltinTransports>false</useBuiltinTransports>" in text
    assert "<address>${DSMNET_DDS_INTERFACE}</address>" in text.split("</interfaceWhiteList>")[0]
    assert "${DSMNET_DDS_PEER}" in text.split("<initialPeersList>")[1]
    assert "<type>SHM</type>" not in text and "multicast" not in text.split("-->")[-1].lower()


def test_refiner_and_replay_in_two_namespaces(tmp_path: Path, veth_pair: VethPair) -> None:
    bag_path = tmp_path / "drive.mcap"
    data = write_drive_bag(bag_path, frames=14)
    n_clouds = len(data["cloud_stamps"])
    node_out = tmp_path / "node_out"
    params = tmp_path / "params.yaml"
    params.write_text(PARAMS.format(out_dir=node_out))

    offline = tmp_path / "offline.mcap"
    done = subprocess.run([sys.executable, "-m", "dsmnet_ros.tools.cli", "refine-bag", str(bag_path),
                           "--out", str(offline), "--config", str(params), "-q"],
                          env=ros_env(), capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr

    REFINER, ROBOT = 0, 1
    refiner_log = tmp_path / "refiner.log"
    with open(refiner_log, "wb") as log:
        node = subprocess.Popen([*veth_pair.exec(REFINER), str(refiner_executable()), "--ros-args",
                                 "--params-file", str(params)], env=veth_pair.env(REFINER),
                                stdout=log, stderr=subprocess.STDOUT)
    probe = subprocess.Popen([*veth_pair.exec(REFINER), sys.executable, "-c", PROBE, str(n_clouds), "120"],
                             env=veth_pair.env(REFINER), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True)
    rc = None
    try:
        assert probe.stdout.readline().strip() == "probe: ready", "the probe saw no refiner"
        rx_before = veth_pair.rx_bytes(REFINER)
        replay = subprocess.run(
            [*veth_pair.exec(ROBOT), sys.executable, "-m", "dsmnet_ros.tools.cli", "replay", str(bag_path),
             "--remap", "/velodyne_points:=/points", "--wait-for-subscribers", "1", "--wait-timeout", "60",
             "-q"], env=veth_pair.env(ROBOT), capture_output=True, text=True, timeout=150)
        assert replay.returncode == 0, f"replay in the robot's namespace failed:\n{replay.stderr[-3000:]}"
        assert f"published {n_clouds + len(data['odom_stamps'])} messages" in replay.stdout
        crossed = veth_pair.rx_bytes(REFINER) - rx_before
        probe_out, probe_err = probe.communicate(timeout=150)
    finally:
        if probe.poll() is None:
            probe.kill()
            probe.wait()
        rc, _ = interrupt(node, timeout_s=30)
    cloud_bytes = sum(c.nbytes for c in data["clouds"])
    assert crossed > cloud_bytes, f"only {crossed} B crossed the veth, the clouds alone are {cloud_bytes} B"
    result = json.loads(probe_out.strip().splitlines()[-1])
    assert result["done"], f"the refiner did not process the bag: {result}; probe stderr:\n{probe_err[-2000:]}"
    assert result["diagnostics"].get("dropped") == "0", result
    assert result["counts"]["path"] > 0 and result["counts"]["cloud"] > 0, result
    log_text = refiner_log.read_text(errors="replace")
    assert rc == 0, f"refiner exit status {rc} after SIGINT; log tail:\n{log_text[-3000:]}"

    online_stamps, online_poses = read_tum(node_out / "trajectory.tum")
    offline_stamps, offline_poses = read_tum(tmp_path / "offline_trajectory.tum")
    assert len(offline_stamps) >= 10
    np.testing.assert_array_equal(online_stamps, offline_stamps)
    assert np.abs(online_poses - offline_poses).max() < 1e-6
