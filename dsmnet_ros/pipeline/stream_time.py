"""Per-stream stamp rules: bad stamps, out-of-order messages, loops (time jumps back) and
transport gaps, judged from the stamps alone and the stream's own estimated period.

One :class:`StreamClock` per input stream (clouds, odometry). The core uses it to decide what
to drop or reset; the node uses another one to keep the stamps of ``~/odometry`` monotonic.
No rclpy, no wall clock: the same stamps give the same verdicts online and offline.
"""
from __future__ import annotations

import collections
from dataclasses import dataclass

#: a stamp at or below this is unset (ROS drivers that send 0, or garbage)
MIN_VALID_STAMP_NS = 0
#: a jump back by more than this many periods is a loop (reset), less is out of order
LOOP_PERIODS = 5
#: a forward step longer than this many periods means messages went missing in transport
GAP_PERIODS = 1.5
#: stamp steps kept for the period estimate (median), and the least needed before judging gaps
PERIOD_HISTORY = 32
MIN_PERIOD_SAMPLES = 8
#: a forward step longer than the jump-back threshold and this many periods is held for one
#: message: one stamp far ahead (a driver's garbage time) is dropped instead of becoming the
#: newest, which made every later message 'behind' and reset the state (a 'loop')
AHEAD_PERIODS = 20


@dataclass(frozen=True)
class StampVerdict:
    """What to do with one stamp.

    kind: 'ok' (newer than the newest), 'first' (first of the stream since a reset), 'loop'
    (jumped back: reset, then take it), 'out_of_order' (drop), 'bad_stamp' (drop), 'ahead'
    (drop: far ahead of the stream; taken as a time jump if the next message follows it).
    missing: messages estimated lost in transport just before an 'ok' stamp (0 if none).
    behind_ns: how far a 'loop' / 'out_of_order' stamp is behind the newest one.
    period_ns: the stream's estimated period (0 while unknown).
    """

    kind: str
    missing: int = 0
    behind_ns: int = 0
    period_ns: int = 0


class StreamClock:
    """The stamp history of one stream: its start, its estimated period, its verdicts."""

    def __init__(self, jump_back_ns: int) -> None:
        self.jump_back_ns = int(jump_back_ns)
        self.start_ns: int | None = None
        self.newest_ns: int | None = None
        self._steps_ns: collections.deque[int] = collections.deque(maxlen=PERIOD_HISTORY)
        self._taken_since_start = 0
        self._ahead_ns: int | None = None  # a stamp held as 'ahead', waiting for the next one

    @property
    def period_ns(self) -> int:
        """Median stamp step of the recent messages (0 until ``MIN_PERIOD_SAMPLES`` are seen)."""
        if len(self._steps_ns) < MIN_PERIOD_SAMPLES:
            return 0
        steps = sorted(self._steps_ns)
        return int(steps[len(steps) // 2])

    def judge(self, stamp_ns: int, newest_ns: int | None = None, *, use_own_newest: bool = True) -> StampVerdict:
        """Classify ``stamp_ns`` and, unless it is dropped, take it as the stream's newest.

        ``newest_ns``: the caller's newest stamp of this stream when it keeps its own (the core
        forgets it on a reset: None then starts the stream afresh); otherwise this clock's own.
        """
        stamp_ns = int(stamp_ns)
        newest = self.newest_ns if use_own_newest else newest_ns
        period = self.period_ns
        if stamp_ns <= MIN_VALID_STAMP_NS:
            return StampVerdict("bad_stamp", period_ns=period)
        ahead, self._ahead_ns = self._ahead_ns, None
        if newest is None or self.start_ns is None:
            self.start_ns = self.newest_ns = stamp_ns
            self._taken_since_start = 1
            return StampVerdict("first", period_ns=period)
        if stamp_ns > newest:
            step = stamp_ns - newest
            far_ns = max(self.jump_back_ns, AHEAD_PERIODS * period)
            if self.jump_back_ns > 0 and period > 0 and step > far_ns:
                if ahead is not None and ahead <= stamp_ns <= ahead + far_ns:
                    # the stream goes on from the stamp held before: a real jump ahead (a pause,
                    # a clock set forward), not messages lost in transport
                    self.newest_ns = stamp_ns
                    self._taken_since_start += 1
                    return StampVerdict("ok", period_ns=period)
                self._ahead_ns = stamp_ns
                return StampVerdict("ahead", period_ns=period)
            missing = 0
            if period > 0 and step > GAP_PERIODS * period:
                missing = max(int(round(step / period)) - 1, 0)
            self._steps_ns.append(step)
            self.newest_ns = stamp_ns
            self._taken_since_start += 1
            return StampVerdict("ok", missing=missing, period_ns=period)
        behind = newest - stamp_ns
        # back to (or before) the stream's first stamp is a loop once the stream has run a few
        # messages (a short bag replayed); right after the start it is jitter or a repeat
        to_start = stamp_ns <= self.start_ns and self._taken_since_start >= 3
        loop = to_start or behind > self.jump_back_ns or (period > 0 and behind > LOOP_PERIODS * period)
        if loop:
            self.start_ns = self.newest_ns = stamp_ns
            self._taken_since_start = 1
            return StampVerdict("loop", behind_ns=behind, period_ns=period)
        return StampVerdict("out_of_order", behind_ns=behind, period_ns=period)
