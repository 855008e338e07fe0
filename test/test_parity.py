"""Online/offline parity: the refiner node fed by ``dsmnet replay`` and ``dsmnet refine-bag`` on the
same bag give the same refined keyframe poses (within 1e-6 m) and the same map.

Everything is real: the colcon-installed ``refiner`` executable, ``dsmnet replay`` publishing the
bag over loopback DDS (reliable, at recorded speed, which the node keeps up with: the test checks
that it dropped nothing), and ``dsmnet refine-bag`` in a subprocess.
"""
from __future__ import annotations

import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
from ros_helpers import interrupt, ros_env, start_refiner, wait_for
from test_refine_bag import write_drive_bag

from dsmnet_ros.io.ply import read_ply
from dsmnet_ros.io.trajectory import read_tum

PARAMS = """\
refiner:
  ros__parameters:
    input:
      reliability: "reliable"
      qos_depth: 200
      cloud_queue_size: 200
    window:
      size: 4
      stride: 2
    backend:
      name: "gicp"
    output:
      output_dir: "{out_dir}"
      save_on_shutdown: true
      diagnostics_period_s: 0.2
      publish_tf: false
"""


class DiagnosticsProbe:
    """Keeps the newest refiner /diagnostics values (own context + executor thread)."""

    def __init__(self) -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.executors import SingleThreadedExecutor

        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node("parity_probe", context=self.context)
        self.values: dict[str, str] = {}
        self.lock = threading.Lock()
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, 10)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self.executor.spin, daemon=True)
        self.thread.start()

    def _on_diag(self, msg) -> None:
        for status in msg.status:
            if status.name.startswith("refiner"):
                with self.lock:
                    self.values = {kv.key: kv.value for kv in status.values}

    def get(self, key: str, default: str = "") -> str:
        with self.lock:
            return self.values.get(key, default)

    def close(self) -> None:
        import rclpy

        self.executor.shutdown()
        self.thread.join(timeout=5)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


def test_node_fed_by_replay_equals_refine_bag(tmp_path: Path, monkeypatch) -> None:
    # a crash of the node then leaves its Python stacks in refiner.log
    monkeypatch.setenv("PYTHONFAULTHANDLER", "1")
    bag_path = tmp_path / "drive.mcap"
    data = write_drive_bag(bag_path, frames=14)
    n_clouds, n_odom = len(data["cloud_stamps"]), len(data["odom_stamps"])
    node_out = tmp_path / "node_out"
    params = tmp_path / "params.yaml"
    params.write_text(PARAMS.format(out_dir=node_out))

    # offline
    offline = tmp_path / "offline.mcap"
    done = subprocess.run([sys.executable, "-m", "dsmnet_ros.tools.cli", "refine-bag", str(bag_path),
                           "--out", str(offline), "--config", str(params), "-q"],
                          env=ros_env(), capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "dropped by policy: none" in done.stdout

    # online
    probe = DiagnosticsProbe()
    node = start_refiner("--params-file", str(params), log_path=tmp_path / "refiner.log")
    try:
        assert wait_for(lambda: probe.get("backend") == "gicp", 60), "refiner /diagnostics never seen"
        replay = subprocess.run(
            [sys.executable, "-m", "dsmnet_ros.tools.cli", "replay", str(bag_path),
             "--remap", "/velodyne_points:=/points", "--wait-for-subscribers", "1", "-q"],
            env=ros_env(), capture_output=True, text=True, timeout=120)
        assert replay.returncode == 0, replay.stderr
        assert f"published {n_clouds + n_odom} messages" in replay.stdout

        def all_processed() -> bool:
            return (probe.get("frames_processed") == str(n_clouds) and probe.get("odom_in") == str(n_odom)
                    and probe.get("queue_depth_clouds") == "0" and probe.get("queue_depth_odom") == "0")

        assert wait_for(all_processed, 60), f"node did not process the whole bag: {probe.values}"
        assert probe.get("dropped") == "0", f"the node dropped input: {probe.values}"
    finally:
        rc, took_s = interrupt(node, timeout_s=30)
        probe.close()
    log = (tmp_path / "refiner.log").read_text(errors="replace")
    assert rc == 0, f"refiner exit status {rc} after SIGINT; log tail:\n{log[-3000:]}"
    assert "save_on_shutdown: wrote" in log, f"refiner wrote no files on SIGINT; log tail:\n{log[-3000:]}"

    # same refined keyframe poses
    online_stamps, online_poses = read_tum(node_out / "trajectory.tum")
    offline_stamps, offline_poses = read_tum(tmp_path / "offline_trajectory.tum")
    assert len(offline_stamps) >= 10
    np.testing.assert_array_equal(online_stamps, offline_stamps)
    assert np.abs(online_poses[:, :3, 3] - offline_poses[:, :3, 3]).max() < 1e-6
    assert np.abs(online_poses[:, :3, :3] - offline_poses[:, :3, :3]).max() < 1e-6

    # same map: identical voxel points and per-voxel counts
    online_map, offline_map = read_ply(node_out / "map.ply"), read_ply(tmp_path / "offline_map.ply")
    assert len(offline_map["points"]) > 1000
    order_on = np.lexsort(online_map["points"].T)
    order_off = np.lexsort(offline_map["points"].T)
    np.testing.assert_allclose(online_map["points"][order_on], offline_map["points"][order_off], atol=1e-6)
    np.testing.assert_array_equal(online_map["count"][order_on], offline_map["count"][order_off])
