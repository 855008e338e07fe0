"""Bounded, drop-oldest input queues shared by the subscription callbacks and the worker.

Clouds and odometry have separate bounds (a cloud is ~100x an odometry message) but one arrival
sequence: :meth:`InputQueues.get` hands items to the worker in the order the callbacks enqueued
them, so the core sees the same interleaving as the wire, except that the worker holds clouds
back (``get(hold_clouds=True)``) for a moment while the core already waits for odometry for as
many clouds as it may (``sync.max_pending_clouds``). In the shutdown drain
(:meth:`InputQueues.merge_by_stamp`) clouds and odometry are merged by stamp instead, odometry
first on a tie: under load the odometry can trail the clouds on the wire, and the clouds queued
behind it would otherwise overflow the core's wait for odometry (``pending_overflow``). No rclpy
import here.
"""
from __future__ import annotations

import collections
import itertools
import threading
import time
from dataclasses import dataclass, field
from typing import Any


@dataclass
class QueueItem:
    """One converted message: ``kind`` is 'cloud', 'odom' or 'command'; ``payload`` its data."""

    kind: str
    payload: Any
    seq: int = 0
    received_s: float = field(default_factory=time.monotonic)
    #: the message stamp (clouds and odometry), for :meth:`InputQueues.merge_by_stamp`
    stamp_ns: int | None = None

#: dropped stamps held for the worker at most (a flood of malformed messages cannot grow it)
MAX_SKIPPED = 10_000
#: on a stamp tie, odometry goes first (it lets a cloud of the same stamp resolve)
_TIE_RANK = {"command": 0, "odom": 1, "cloud": 2}


class InputQueues:
    """Two bounded FIFOs with drop-oldest overflow, consumed in global arrival order."""

    def __init__(self, cloud_capacity: int, odom_capacity: int) -> None:
        self._cond = threading.Condition()
        self._queues: dict[str, collections.deque[QueueItem]] = {
            "cloud": collections.deque(), "odom": collections.deque(), "command": collections.deque()}
        self._capacity = {"cloud": int(cloud_capacity), "odom": int(odom_capacity), "command": 1000}
        self._seq = itertools.count()
        self.dropped = {"cloud": 0, "odom": 0, "command": 0}
        self._closed = False
        self._merge_skew_ns: int | None = None
        self._newest_odom_out_ns: int | None = None  # the newest odometry stamp handed out
        # (kind, stamp) of the items dropped to make room, until the consumer takes them: the
        # core must not read the gaps they leave in a stream as messages lost in transport
        self._skipped: collections.deque[tuple[str, int]] = collections.deque(maxlen=MAX_SKIPPED)

    def set_capacity(self, cloud_capacity: int, odom_capacity: int) -> None:
        with self._cond:
            self._capacity["cloud"], self._capacity["odom"] = int(cloud_capacity), int(odom_capacity)

    def merge_by_stamp(self, max_skew_ns: int) -> None:
        """From now on hand out clouds and odometry in stamp order (odometry first on a tie), as a
        bag is read, while their heads are at most ``max_skew_ns`` apart (further apart, e.g.
        across a bag loop, arrival order holds). A command goes when it is the oldest item by
        arrival, so odometry that arrived after it may be handed out before it."""
        with self._cond:
            self._merge_skew_ns = int(max_skew_ns)

    def put(self, item: QueueItem) -> QueueItem | None:
        """Enqueue; returns the item dropped to make room (the oldest of its kind), if any."""
        with self._cond:
            item.seq = next(self._seq)
            queue = self._queues[item.kind]
            queue.append(item)
            dropped = None
            while len(queue) > self._capacity[item.kind]:
                dropped = queue.popleft()
                self.dropped[item.kind] += 1
                if dropped.stamp_ns is not None:
                    self._skipped.append((dropped.kind, int(dropped.stamp_ns)))
            self._cond.notify()
            return dropped

    def get(self, timeout_s: float, *, hold_clouds: bool = False) -> QueueItem | None:
        """The oldest item over all kinds, waiting up to ``timeout_s``; None on timeout or close.

        ``hold_clouds``: hand out only odometry and commands (the consumer cannot take another
        cloud until odometry catches up); clouds stay queued, under their own bound. The hold
        lets odometry overtake clouds only while it goes forward in time: an odometry stamp
        behind the newest one handed out (the stream looped, e.g. a bag replayed) waits behind
        the clouds that arrived before it, which belong to the pass before the loop."""
        with self._cond:
            deadline = time.monotonic() + timeout_s
            while not self._closed:
                hold = hold_clouds and not self._odom_jumps_back_past_clouds()
                heads = [q[0] for kind, q in self._queues.items() if q and not (hold and kind == "cloud")]
                if heads:
                    first = min(heads, key=lambda it: it.seq)
                    first = self._by_stamp(first)
                    item = self._queues[first.kind].popleft()
                    if item.kind == "odom" and item.stamp_ns is not None:
                        self._newest_odom_out_ns = item.stamp_ns
                    return item
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
                self._cond.wait(remaining)
            return None

    def _odom_jumps_back_past_clouds(self) -> bool:
        """The odometry head arrived after the cloud head and is older than the newest odometry
        handed out: holding the clouds back would hand a new pass's odometry to the consumer
        before the old pass's clouds."""
        cloud, odom = self._queues["cloud"], self._queues["odom"]
        if not cloud or not odom or self._newest_odom_out_ns is None or odom[0].stamp_ns is None:
            return False
        return odom[0].seq > cloud[0].seq and odom[0].stamp_ns < self._newest_odom_out_ns

    def _by_stamp(self, first: QueueItem) -> QueueItem:
        """The head to hand out in stamp-merge mode (``first``: the oldest by arrival)."""
        cloud, odom = self._queues["cloud"], self._queues["odom"]
        if self._merge_skew_ns is None or first.kind == "command" or not cloud or not odom:
            return first
        a, b = cloud[0], odom[0]
        if a.stamp_ns is None or b.stamp_ns is None or abs(a.stamp_ns - b.stamp_ns) > self._merge_skew_ns:
            return first
        return min((a, b), key=lambda it: (it.stamp_ns, _TIE_RANK[it.kind]))

    def note_skipped(self, kind: str, stamp_ns: int) -> None:
        """A message of ``kind`` the transport dropped before queueing it (malformed): reported
        with the queue's own drops by :meth:`take_skipped`."""
        with self._cond:
            self._skipped.append((kind, int(stamp_ns)))

    def take_skipped(self) -> list[tuple[str, int]]:
        """(kind, stamp) of every item dropped since the last call, oldest first. Called after
        :meth:`get`, it holds every drop older than the item just handed out: an item is dropped
        (under the lock) before any newer item of its kind can be handed out."""
        with self._cond:
            skipped = list(self._skipped)
            self._skipped.clear()
            return skipped

    def depth(self) -> dict[str, int]:
        with self._cond:
            return {k: len(q) for k, q in self._queues.items()}

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()
