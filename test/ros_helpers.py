"""Helpers for tests that talk to real nodes over rclpy/DDS (loopback profile, see conftest)."""
from __future__ import annotations

import os
import signal
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

from ament_index_python.packages import get_package_prefix


def refiner_executable() -> Path:
    """Resolve the refiner exactly as ``ros2 run dsmnet_ros refiner`` does."""
    return Path(get_package_prefix("dsmnet_ros")) / "lib" / "dsmnet_ros" / "refiner"


def ros_env(**extra: str) -> dict[str, str]:
    env = dict(os.environ)
    env.update(extra)
    return env


def start_refiner(*ros_args: str, log_path: Path | None = None) -> subprocess.Popen:
    exe = refiner_executable()
    cmd = [str(exe)]
    if ros_args:
        cmd += ["--ros-args", *ros_args]
    stderr = open(log_path, "wb") if log_path else subprocess.PIPE  # noqa: SIM115
    return subprocess.Popen(cmd, env=ros_env(), stdout=subprocess.PIPE, stderr=stderr)


def wait_for(predicate: Callable[[], bool], timeout_s: float, spin: Callable[[], None] | None = None,
             period_s: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if spin is not None:
            spin()
        if predicate():
            return True
        time.sleep(period_s)
    return predicate()


#: the node drains its queue for up to output.shutdown_drain_s (10 s) before it saves and exits:
#: never give up on it sooner (a test that wants a quick exit asserts on the time taken)
MIN_EXIT_WAIT_S = 30.0


def interrupt(proc: subprocess.Popen, timeout_s: float = 5.0) -> tuple[int | None, float]:
    """Send SIGINT; return (exit status or None if it did not exit, seconds taken). Waits at
    least MIN_EXIT_WAIT_S, whatever ``timeout_s`` says."""
    t0 = time.monotonic()
    proc.send_signal(signal.SIGINT)
    try:
        rc = proc.wait(timeout=max(timeout_s, MIN_EXIT_WAIT_S))
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        return None, time.monotonic() - t0
    return rc, time.monotonic() - t0


def stop_refiner(proc: subprocess.Popen, log_path: Path, timeout_s: float = 10.0) -> tuple[int | None, str]:
    """SIGINT a refiner started with ``log_path``; (exit status, its log)."""
    rc, _ = interrupt(proc, timeout_s=timeout_s)
    proc.communicate()
    return rc, log_path.read_text(errors="replace")


class GraphProbe:
    """A throw-away rclpy context + node for looking at the ROS graph from a test."""

    def __init__(self, name: str = "graph_probe") -> None:
        import rclpy
        from rclpy.node import Node

        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = Node(name, context=self.context)

    def has_node(self, name: str, namespace: str = "/") -> bool:
        return (name, namespace) in self.node.get_node_names_and_namespaces()

    def wait_for_node(self, name: str, timeout_s: float = 30.0) -> bool:
        return wait_for(lambda: self.has_node(name), timeout_s)

    def close(self) -> None:
        import rclpy

        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)

    def __enter__(self) -> GraphProbe:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
