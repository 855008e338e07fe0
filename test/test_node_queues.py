"""The node's bounded drop-oldest input queues (ROS-free part of the node)."""
from __future__ import annotations

import threading

from dsmnet_ros.nodes.queues import InputQueues, QueueItem


def test_drop_oldest_per_kind_and_global_arrival_order():
    queues = InputQueues(cloud_capacity=2, odom_capacity=3)
    order = []
    for i in range(4):
        assert queues.put(QueueItem("odom", ("odom", i))) is None or i >= 3
        dropped = queues.put(QueueItem("cloud", ("cloud", i)))
        if i >= 2:
            assert dropped is not None and dropped.payload == ("cloud", i - 2)
    assert queues.dropped == {"cloud": 2, "odom": 1, "command": 0}
    assert queues.depth() == {"cloud": 2, "odom": 3, "command": 0}
    while (item := queues.get(timeout_s=0.0)) is not None:
        order.append(item.payload)
    assert order == [("odom", 1), ("odom", 2), ("cloud", 2), ("odom", 3), ("cloud", 3)]


def test_get_waits_for_a_producer_and_close_releases_it():
    queues = InputQueues(cloud_capacity=4, odom_capacity=4)
    got = []
    consumer = threading.Thread(target=lambda: got.append(queues.get(timeout_s=10.0)))
    consumer.start()
    queues.put(QueueItem("command", "reset"))
    consumer.join(timeout=5.0)
    assert got and got[0].payload == "reset"
    waiting = threading.Thread(target=lambda: got.append(queues.get(timeout_s=30.0)))
    waiting.start()
    queues.close()
    waiting.join(timeout=5.0)
    assert not waiting.is_alive() and got[-1] is None


def test_shutdown_drain_merges_by_stamp_with_odometry_first():
    """Under load odometry can trail the clouds on the wire; in the shutdown drain the queued
    clouds must not wait behind it (they overflowed the core's wait: drops.pending_overflow)."""
    queues = InputQueues(cloud_capacity=100, odom_capacity=100)
    for i in range(5):  # every cloud arrived before any odometry
        queues.put(QueueItem("cloud", ("cloud", i), stamp_ns=100 * i))
    queues.put(QueueItem("command", "reset"))
    for i in range(5):
        queues.put(QueueItem("odom", ("odom", i), stamp_ns=100 * i))
    queues.merge_by_stamp(max_skew_ns=1000)
    order = []
    while (item := queues.get(timeout_s=0.0)) is not None:
        order.append(item.payload)
    # by stamp, odometry first on a tie; the command goes once everything older than it has
    assert order[:2] == [("odom", 0), ("cloud", 0)]
    assert [p for p in order if p != "reset"] == [(k, i) for i in range(5) for k in ("odom", "cloud")]
    assert order.index("reset") > order.index(("cloud", 4))

    # heads further apart than the skew (a bag loop: the odometry restarted) keep arrival order
    queues = InputQueues(cloud_capacity=10, odom_capacity=10)
    queues.put(QueueItem("cloud", ("cloud", "late"), stamp_ns=50_000))
    queues.put(QueueItem("odom", ("odom", "loop"), stamp_ns=0))
    queues.merge_by_stamp(max_skew_ns=1000)
    assert queues.get(timeout_s=0.0).payload == ("cloud", "late")


def test_held_clouds_let_odometry_overtake_them_only_while_it_goes_forward():
    """The worker holds clouds back while the core waits for odometry. When the odometry loops
    (a short bag replayed), the old pass's clouds must reach the core before the new pass's
    odometry: handed after it, they started the new pass and a second, spurious reset followed."""
    queues = InputQueues(cloud_capacity=10, odom_capacity=10)
    for i in range(5, 8):  # the first pass ends: odometry and clouds 5..7
        queues.put(QueueItem("odom", ("odom", i), stamp_ns=100 * i))
        queues.put(QueueItem("cloud", ("cloud", i), stamp_ns=100 * i))
    queues.put(QueueItem("odom", ("odom", 8), stamp_ns=800))
    queues.put(QueueItem("odom", ("odom", 0), stamp_ns=0))  # the replay starts over
    queues.put(QueueItem("cloud", ("cloud", 0), stamp_ns=0))
    queues.put(QueueItem("odom", ("odom", 1), stamp_ns=100))
    order = []
    while (item := queues.get(timeout_s=0.0, hold_clouds=True)) is not None:
        order.append(item.payload)
    # forward odometry overtakes the held clouds; the looped odometry waits behind them
    assert order[:4] == [("odom", 5), ("odom", 6), ("odom", 7), ("odom", 8)]
    assert order[4:7] == [("cloud", 5), ("cloud", 6), ("cloud", 7)]
    assert order[7] == ("odom", 0)
    # after the loop, holding works again: odometry 1 overtakes cloud 0 of the new pass
    assert order[8:] == [("odom", 1)]
    assert queues.get(timeout_s=0.0, hold_clouds=False).payload == ("cloud", 0)


def test_dropped_items_are_reported_once_with_their_stamps():
    queues = InputQueues(cloud_capacity=2, odom_capacity=10)
    for i in range(5):
        queues.put(QueueItem("cloud", i, stamp_ns=100 + i))
    queues.put(QueueItem("odom", "o", stamp_ns=200))
    item = queues.get(timeout_s=0.0)
    assert item.payload == 3  # the oldest left; 0, 1, 2 were dropped before it could be taken
    assert queues.take_skipped() == [("cloud", 100), ("cloud", 101), ("cloud", 102)]
    assert queues.take_skipped() == []
    assert queues.dropped["cloud"] == 3
