"""`ros2 run dsmnet_ros refiner`, done by hand: ament index lookup, graph check, clean SIGINT."""
from __future__ import annotations

import rclpy
from rclpy.node import Node
from ros_helpers import interrupt, refiner_executable, start_refiner, wait_for


def test_refiner_is_installed_where_ros2_run_looks():
    exe = refiner_executable()
    assert exe.is_file(), f"{exe} missing: run launch_scripts/bootstrap.sh"
    assert exe.stat().st_mode & 0o111, f"{exe} is not executable"
    assert exe.parent.name == "dsmnet_ros" and exe.parent.parent.name == "lib"


def test_refiner_appears_in_graph_and_exits_cleanly_on_sigint():
    proc = start_refiner()
    context = rclpy.Context()
    rclpy.init(context=context)
    probe = Node("graph_probe", context=context)
    try:
        def refiner_subscriptions() -> dict[str, list[str]]:
            names = probe.get_node_names_and_namespaces()
            if ("refiner", "/") not in names:
                return {}
            return dict(probe.get_subscriber_names_and_types_by_node("refiner", "/"))

        seen = wait_for(lambda: {"/points", "/odom"} <= set(refiner_subscriptions()), timeout_s=30.0)
        assert seen, f"refiner not in graph with its subscriptions; graph: {probe.get_node_names_and_namespaces()}"
        subs = refiner_subscriptions()
        assert subs["/points"] == ["sensor_msgs/msg/PointCloud2"]
        assert subs["/odom"] == ["nav_msgs/msg/Odometry"]
    finally:
        probe.destroy_node()
        rclpy.try_shutdown(context=context)
        rc, took = interrupt(proc, timeout_s=5.0)
        _, stderr = proc.communicate()
    assert rc == 0, f"refiner exit status {rc} after SIGINT; stderr:\n{stderr.decode(errors='replace')}"
    assert took < 5.0
    assert b"terminate called" not in stderr
