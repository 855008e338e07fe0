"""Matching clouds to odometry by stamp: a time-ordered pose buffer with SLERP/lerp lookup.

A cloud stamped ``t`` takes the pose interpolated between the two odometry poses bracketing
``t`` (SLERP on rotation, linear on translation) when they are at most ``max_gap_ns`` apart; if
it is not bracketed, the nearest pose within ``tolerance_ns`` is used. The answer depends only
on the poses around ``t``, not on the order in which clouds and poses arrived, which keeps the
pipeline deterministic whether it is fed by a bag reader or by DDS callbacks.
"""
from __future__ import annotations

import bisect
from dataclasses import dataclass

import numpy as np

from dsmnet_ros.geometry.se3 import interpolate


@dataclass(frozen=True)
class PoseLookup:
    """The outcome of :meth:`OdometryBuffer.lookup`.

    Attributes:
        status: 'ok', 'pending' (odometry has not reached the stamp yet), 'no_odom' (nothing
            within tolerance) or 'odom_gap' (bracketed only across a gap).
        T_odom_sensor: (4, 4) float64 when status is 'ok', else None.
    """

    status: str
    T_odom_sensor: np.ndarray | None = None


class OdometryBuffer:
    """Time-ordered odometry poses ``T_odom_sensor`` at integer-ns stamps, bounded by age."""

    def __init__(self, *, tolerance_ns: int, max_gap_ns: int, history_ns: int) -> None:
        self.tolerance_ns = int(tolerance_ns)
        self.max_gap_ns = int(max_gap_ns)
        self.history_ns = int(history_ns)
        self._stamps: list[int] = []
        self._poses: list[np.ndarray] = []

    def __len__(self) -> int:
        return len(self._stamps)

    @property
    def newest_ns(self) -> int | None:
        return self._stamps[-1] if self._stamps else None

    def clear(self) -> None:
        self._stamps.clear()
        self._poses.clear()

    def add(self, stamp_ns: int, T_odom_sensor: np.ndarray) -> bool:
        """Append a pose; returns False (and stores nothing) when ``stamp_ns`` is not newer."""
        if self._stamps and stamp_ns <= self._stamps[-1]:
            return False
        self._stamps.append(int(stamp_ns))
        self._poses.append(np.array(T_odom_sensor, dtype=np.float64))
        horizon = stamp_ns - self.history_ns
        if self._stamps[0] < horizon:
            cut = bisect.bisect_left(self._stamps, horizon)
            cut = min(cut, len(self._stamps) - 2) if len(self._stamps) >= 2 else 0
            if cut > 0:
                del self._stamps[:cut]
                del self._poses[:cut]
        return True

    def lookup(self, stamp_ns: int, *, final: bool = False) -> PoseLookup:
        """The pose at ``stamp_ns``. ``final`` (end of input) resolves 'pending' by tolerance."""
        if not self._stamps:
            return PoseLookup("no_odom" if final else "pending")
        i = bisect.bisect_left(self._stamps, stamp_ns)
        if i < len(self._stamps) and self._stamps[i] == stamp_ns:
            return PoseLookup("ok", self._poses[i].copy())
        if 0 < i < len(self._stamps):
            before, after = self._stamps[i - 1], self._stamps[i]
            if after - before <= self.max_gap_ns:
                pair = np.stack([self._poses[i - 1], self._poses[i]])
                T = interpolate(np.array([before, after]), pair, np.array([stamp_ns]))[0]
                return PoseLookup("ok", T)
            nearest = i - 1 if stamp_ns - before <= after - stamp_ns else i
            if abs(self._stamps[nearest] - stamp_ns) <= self.tolerance_ns:
                return PoseLookup("ok", self._poses[nearest].copy())
            return PoseLookup("odom_gap")
        if i == len(self._stamps) and not final:
            return PoseLookup("pending")
        nearest = 0 if i == 0 else len(self._stamps) - 1
        if abs(self._stamps[nearest] - stamp_ns) <= self.tolerance_ns:
            return PoseLookup("ok", self._poses[nearest].copy())
        return PoseLookup("no_odom")

    def lookup_many(self, stamps_ns: np.ndarray) -> np.ndarray | None:
        """Poses (Q, 4, 4) at ``stamps_ns`` (Q,), or None unless all are bracketed gap-free
        (used for deskewing, where extrapolation would do more harm than good)."""
        if len(self._stamps) < 2:
            return None
        stamps = np.asarray(self._stamps, dtype=np.int64)
        query = np.asarray(stamps_ns, dtype=np.int64)
        lo, hi = int(query.min()), int(query.max())
        if lo < stamps[0] or hi > stamps[-1]:
            return None
        a = max(bisect.bisect_right(self._stamps, lo) - 1, 0)
        b = min(bisect.bisect_left(self._stamps, hi), len(stamps) - 1)
        if b == a:
            b = min(a + 1, len(stamps) - 1)
        if np.any(np.diff(stamps[a:b + 1]) > self.max_gap_ns):
            return None
        return interpolate(stamps[a:b + 1], np.stack(self._poses[a:b + 1]), query)
