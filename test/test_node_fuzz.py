"""Fuzzing the refiner's ingestion (issue 12): generated PointCloud2 and Odometry messages, many
malformed, through the node's own callbacks (conversion, frame rule, queue, worker, core) and,
in a smaller run, over DDS. Nothing may crash the node, and every input is accounted for: taken
by the core, or dropped and counted by reason.

In-process part: 200 hypothesis examples of 50 messages each (10,000 messages) into one
RefinerNode, calling its subscription callbacks directly (the same code DDS callbacks run).
"""
from __future__ import annotations

import math
import time

import numpy as np
import pytest
import rclpy
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from nav_msgs.msg import Odometry
from node_harness import Driver, cloud_xyz, odometry
from rclpy.parameter import Parameter
from ros_helpers import interrupt, start_refiner
from sensor_msgs.msg import PointCloud2, PointField

MESSAGES_PER_EXAMPLE = 50
EXAMPLES = 200
NS = 1_000_000_000
FLOATS = st.one_of(st.floats(-50, 50, allow_nan=False, width=32), st.sampled_from([math.nan, math.inf, -math.inf,
                                                                                   1e30]))


def _stamp(msg, stamp_ns: int) -> None:
    sec, nsec = divmod(int(stamp_ns), NS)
    msg.header.stamp.sec = int(max(min(sec, 2**31 - 1), -(2**31)))
    msg.header.stamp.nanosec = int(nsec)


@st.composite
def cloud_messages(draw: st.DrawFn, stamp_ns: int) -> PointCloud2:
    n = draw(st.integers(0, 60))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    points = rng.uniform(-20, 20, size=(n, 3)).astype(np.float32)
    if n and draw(st.booleans()):
        points[rng.integers(0, n, size=max(1, n // 4))] = draw(FLOATS)
    msg = cloud_xyz(points, 0, frame_id=draw(st.sampled_from(["lidar", "lidar", "lidar", "odom", "map", "", "x"])))
    _stamp(msg, stamp_ns)
    fault = draw(st.sampled_from(["none"] * 6 + ["truncate", "point_step", "no_z", "datatype", "count",
                                                 "offset", "width", "bigendian", "row_step", "extra_data"]))
    if fault == "truncate":
        msg.data = msg.data[:draw(st.integers(0, max(len(msg.data) - 1, 0)))]
    elif fault == "point_step":
        msg.point_step = draw(st.integers(0, 64))
    elif fault == "no_z":
        msg.fields = msg.fields[:2]
    elif fault == "datatype":
        field = msg.fields[draw(st.integers(0, 2))]
        msg.fields[draw(st.integers(0, 2))] = PointField(name=field.name, offset=field.offset,
                                                          datatype=draw(st.integers(0, 255)), count=1)
    elif fault == "count":
        msg.fields[0].count = draw(st.integers(0, 5))
    elif fault == "offset":
        msg.fields[2].offset = draw(st.integers(0, 4096))
    elif fault == "width":
        msg.width = draw(st.integers(0, 10_000))
    elif fault == "bigendian":
        msg.is_bigendian = True
    elif fault == "row_step":
        msg.row_step = draw(st.integers(0, 100_000))
    elif fault == "extra_data":
        msg.data = bytes(msg.data) + bytes(draw(st.integers(1, 64)))
    return msg


@st.composite
def odometry_messages(draw: st.DrawFn, stamp_ns: int) -> Odometry:
    T = np.eye(4)
    T[:3, 3] = [draw(st.floats(-100, 100)), draw(st.floats(-100, 100)), 0.0]
    msg = odometry(T, 0, frame_id=draw(st.sampled_from(["odom"] * 5 + ["map", ""])),
                   child=draw(st.sampled_from(["lidar"] * 5 + ["base", ""])))
    _stamp(msg, stamp_ns)
    fault = draw(st.sampled_from(["none"] * 6 + ["zero_q", "nan_q", "nan_p", "inf_p", "unnormalized"]))
    q, p = msg.pose.pose.orientation, msg.pose.pose.position
    if fault == "zero_q":
        q.x = q.y = q.z = q.w = 0.0
    elif fault == "nan_q":
        q.w = math.nan
    elif fault == "nan_p":
        p.x = math.nan
    elif fault == "inf_p":
        p.y = math.inf
    elif fault == "unnormalized":
        q.w = draw(st.floats(2.0, 1e6))
    return msg


@st.composite
def message_batches(draw: st.DrawFn) -> list[tuple[str, object]]:
    """A stream of mostly 10 Hz stamps with jitter, repeats, jumps back, gaps and stamps of 0."""
    stamp = draw(st.integers(1, 50)) * NS
    batch = []
    for _ in range(MESSAGES_PER_EXAMPLE):
        step = draw(st.sampled_from(["next"] * 8 + ["same", "back", "far_back", "gap", "zero", "negative"]))
        stamp = {"next": stamp + 50_000_000 + draw(st.integers(-5_000_000, 5_000_000)),
                 "same": stamp, "back": stamp - draw(st.integers(1, 300_000_000)),
                 "far_back": max(stamp - draw(st.integers(1, 100)) * NS, 1),
                 "gap": stamp + draw(st.integers(1, 20)) * NS, "zero": 0, "negative": -NS}[step]
        if draw(st.booleans()):
            batch.append(("cloud", draw(cloud_messages(stamp))))
        else:
            batch.append(("odom", draw(odometry_messages(stamp))))
        if stamp <= 0:
            stamp = NS
    return batch


@pytest.fixture(scope="module")
def fuzz_node():
    from dsmnet_ros.nodes.refiner import RefinerNode

    context = rclpy.Context()
    rclpy.init(context=context)
    overrides = [Parameter("backend.name", value="passthrough"), Parameter("window.size", value=2),
                 Parameter("window.stride", value=1), Parameter("keyframes.min_translation_m", value=0.0),
                 Parameter("input.cloud_queue_size", value=10000), Parameter("input.odom_queue_size", value=10000),
                 Parameter("output.diagnostics_period_s", value=0.0), Parameter("map.publish_period_s", value=0.0),
                 Parameter("output.log_throttle_s", value=3600.0)]
    # its own namespace: its topics never meet the DDS test's node in this process
    node = RefinerNode(context=context, namespace="fuzz", parameter_overrides=overrides)
    node.sent = {"cloud": 0, "odom": 0}
    yield node
    node.stop_worker()
    node.destroy_node()
    rclpy.try_shutdown(context=context)


def _settle(node, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        depth = node._queues.depth()
        if depth["cloud"] + depth["odom"] + depth["command"] == 0 and not node._worker_busy:
            return
        time.sleep(0.005)
    raise AssertionError(f"the worker did not settle: {node._queues.depth()}")


@settings(max_examples=EXAMPLES, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.function_scoped_fixture])
@given(batch=message_batches())
def test_fuzzed_ingestion_never_crashes_and_counts_every_drop(fuzz_node, batch):
    node = fuzz_node
    for kind, msg in batch:
        if kind == "cloud":
            node._on_points(msg)
        else:
            node._on_odom(msg)
        node.sent[kind] += 1
    _settle(node)
    counts = node.counters()
    # nothing escaped the worker: no exception was swallowed as worker_error
    assert counts["drops"].get("worker_error", 0) == 0, counts["drops"]
    assert counts["frames_in"] == node.sent["cloud"] and counts["odom_received"] == node.sent["odom"]
    # every message is accounted for: in the core, dropped by the session before the core
    # (decode, frame rule, queue; counted), or held for the first odometry by the frame rule
    with node._core_lock:
        session_drops = node.session.transport_drops()
        core = node.session.core_counters()
        held = node.session.held_clouds
    accounted = core.frames_in + core.odom_in + sum(session_drops.values()) + held
    assert node.sent["cloud"] + node.sent["odom"] == accounted, \
        (node.sent, core.frames_in, core.odom_in, session_drops, held)
    # and the core's own drops never exceed what it was given
    assert sum(core.drops.values()) - core.drops.get("transport_gap", 0) <= core.frames_in + core.odom_in


def test_fuzz_totals(fuzz_node):
    """Runs after the property test in this module: the 10,000 messages went through."""
    assert fuzz_node.sent["cloud"] + fuzz_node.sent["odom"] >= EXAMPLES * MESSAGES_PER_EXAMPLE
    assert fuzz_node._worker.is_alive()


def test_fuzzed_messages_over_dds(tmp_path):
    """A smaller stream of generated messages over real DDS: the node survives, counts everything
    it received (reliable QoS: nothing is lost on loopback) and exits 0."""
    from hypothesis import find  # noqa: F401 - only to make sure hypothesis' data API is present

    log_path = tmp_path / "refiner.log"
    proc = start_refiner("-p", "backend.name:=passthrough", "-p", "input.qos_depth:=1000",
                         "-p", "input.cloud_queue_size:=10000", "-p", "output.diagnostics_period_s:=0.05",
                         "-p", "output.log_throttle_s:=3600.0", log_path=log_path)
    driver = Driver()
    sent = {"cloud": 0, "odom": 0}
    try:
        assert driver.wait_connected()
        examples = []

        @settings(max_examples=8, deadline=None, derandomize=True, database=None,
                  suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
        @given(batch=message_batches())
        def collect(batch):
            examples.append(batch)

        collect()
        for batch in examples:
            for kind, msg in batch:
                (driver.pub_points if kind == "cloud" else driver.pub_odom).publish(msg)
                sent[kind] += 1
            driver.pace(0.02)
        assert driver.wait(lambda: int(driver.diagnostics().get("frames_in", -1)) == sent["cloud"]
                           and int(driver.diagnostics().get("odom_received", -1)) == sent["odom"]
                           and driver.diagnostics().get("queue_depth_clouds") == "0",
                           30.0), (sent, driver.diagnostics())
        assert "drops.worker_error" not in driver.diagnostics()
    finally:
        driver.close()
        rc, _ = interrupt(proc, timeout_s=20.0)
        proc.communicate()
    log = log_path.read_text(errors="replace")
    assert rc == 0, log
    assert "Traceback" not in log, log
