"""Voxel grids: integer voxel keys, downsampling, and a hash map of voxels whose insert cost does
not grow with the map. The one voxel module: the map, the keyframe and surface downsampling,
the backends (MLS thinning), DSMNet's frame downsampling and the evaluation all use it.

**Keys.** A point p falls in the voxel of integer coordinates ``floor(p / voxel_m)``. The three
coordinates are packed into one non-negative int64, 21 bits per axis after an offset of 2^20
(x in the high bits, then y, then z), so keys sort like (x, y, z) tuples. That covers +-2^20
voxels from the origin (+-105 km at 0.1 m); points outside are discarded, and so are non-finite
ones. :func:`voxel_keys` computes them (optionally from a grid ``origin``: ``floor((p - origin)
/ voxel_m)``), :func:`key_cells` unpacks them. Keys are computed in float64.

**Semantics.** Three reductions, each deterministic:

* *centroid* -- the mean of a voxel's points (float64 sums, in input order), voxels in key
  order: :func:`voxel_downsample` (``reduce="centroid"``), :class:`VoxelHashMap`'s points;
* *count* -- how many points fell in each voxel: :func:`voxel_index` (with every point's voxel,
  for reductions of one's own), :meth:`VoxelHashMap.counts`;
* *first* -- a voxel's first point in input order, voxels in input order (a cloud's scan order
  survives): :func:`voxel_first` (indices), :func:`voxel_downsample` (``reduce="first"``).

**VoxelHashMap.** The fused map. Each voxel holds the float64 sum of its points, an int64 count
and the stamp of the last insertion that touched it; :meth:`~VoxelHashMap.points` reads out the
means. The table is open addressing with linear probing over the int64 keys (Fibonacci
hashing), written as vectorised numpy: a batch of keys probes one slot per round, all keys at
once, until each has found its key or an empty slot (``_probe``). So an insert of N points costs
O(N log N) in the window alone (a sort of its N keys to reduce them first, then a few probing
rounds), whatever the size of the map; the table doubles when it would be more than half full
(a rehash of the keys, O(M), once per doubling). :meth:`~VoxelHashMap.remove` subtracts what an
insert of the same points added and deletes voxels whose count reaches zero (tombstones, reused by later inserts). With
``max_voxels``, the least recently touched voxels are evicted after each insert, ties broken by
key (the larger keys go first): exactly the rule of the sort-based ``pipeline.map_fusion.VoxelMap``
it replaces, whose API it keeps (``insert``, ``remove``, ``points``, ``counts``, ``clear``,
``len``, ``nbytes``, ``evicted``). Eviction finds the oldest voxels through a log of the rows
each insert touched, so it costs O(evicted + N) amortised. Reading out (``points``, ``counts``,
``keys``, ``read()``) sorts by key, O(M log M); ``read(by_key=False)`` is O(M) in the map's own
deterministic order. Both are meant for publishing and saving, not for every window.
Measured in docs/bench_voxel_map.md (``benchmarks/bench_voxel_map.py``).
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from dsmnet_ros.errors import ConfigError

_BITS = 21
_OFFSET = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1
_EMPTY, _TOMB = -1, -2  # packed keys are >= 0
_FIBONACCI = np.uint64(0x9E3779B97F4A7C15)


def _check_voxel(voxel_m: float, name: str = "voxel_m") -> float:
    if not np.isfinite(voxel_m) or voxel_m <= 0:
        raise ConfigError(f"{name}={voxel_m} must be a finite number > 0")
    return float(voxel_m)


def voxel_keys(points: np.ndarray, voxel_m: float, *, origin: np.ndarray | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
    """Packed voxel keys of the points in range.

    Args:
        points: (N, 3) float array.
        voxel_m: voxel edge in metres (> 0).
        origin: (3,) a corner of the grid (default: the coordinate origin).

    Returns:
        keys (M,) int64 and idx (M,) int64, the rows of ``points`` they belong to (M <= N: points
        outside +-2^20 voxels, or not finite, are left out).
    """
    voxel_m = _check_voxel(voxel_m)
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ConfigError(f"points must be (N, 3), got {points.shape}")
    coords = points.astype(np.float64, copy=False)
    if origin is not None:
        coords = coords - np.asarray(origin, dtype=np.float64)
    scaled = np.floor(coords / voxel_m)
    if len(scaled) and scaled.min() >= -_OFFSET and scaled.max() <= _MASK - _OFFSET:  # NaN fails both
        idx = np.arange(len(points), dtype=np.int64)
    else:
        with np.errstate(invalid="ignore"):
            inside = np.all((scaled >= -_OFFSET) & (scaled <= _MASK - _OFFSET), axis=1)
        idx = np.nonzero(inside)[0]
        scaled = scaled[idx]
    cells = scaled.astype(np.int64) + _OFFSET
    keys = (cells[:, 0] << (2 * _BITS)) | (cells[:, 1] << _BITS) | cells[:, 2]
    return keys, idx


def key_cells(keys: np.ndarray) -> np.ndarray:
    """(M,) packed keys -> (M, 3) int64 integer voxel coordinates ``floor(p / voxel_m)``."""
    keys = np.asarray(keys, dtype=np.int64)
    return np.stack([(keys >> (2 * _BITS)) & _MASK, (keys >> _BITS) & _MASK, keys & _MASK], axis=1) - _OFFSET


def voxel_downsample(points: np.ndarray, voxel_m: float, reduce: str = "centroid") -> np.ndarray:
    """One point per ``voxel_m`` cube: (N, 3) -> (M, 3), same dtype.

    ``reduce="centroid"``: the mean of each voxel's points, in key order. ``reduce="first"``: the
    first point of each voxel, in input order. ``voxel_m <= 0`` returns the points unchanged.
    """
    if reduce not in ("centroid", "first"):
        raise ConfigError(f"reduce={reduce!r} must be 'centroid' or 'first'")
    points = np.asarray(points)
    if voxel_m <= 0 or len(points) == 0:
        return points
    if reduce == "first":
        return points[voxel_first(points, voxel_m)]
    keys, idx = voxel_keys(points, voxel_m)
    unique, inverse = np.unique(keys, return_inverse=True)
    inside = points[idx].astype(np.float64, copy=False)
    counts = np.bincount(inverse, minlength=len(unique)).astype(np.float64)
    means = np.stack([np.bincount(inverse, weights=inside[:, d], minlength=len(unique)) for d in range(3)], axis=1)
    return (means / counts[:, None]).astype(points.dtype)


def voxel_first(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """Indices (M,) int64 of the first point (input order) of each occupied voxel, in input order
    (points out of range or not finite are in no voxel)."""
    keys, idx = voxel_keys(points, voxel_m)
    _, first = np.unique(keys, return_index=True)
    return idx[np.sort(first)]


def voxel_index(points: np.ndarray, voxel_m: float, *, origin: np.ndarray | None = None
                ) -> tuple[np.ndarray, np.ndarray]:
    """Every point's voxel: ``inverse`` (N,) int64 into the occupied voxels, numbered in key order
    (lexicographic in the integer cell (x, y, z)), and ``counts`` (V,) int64 points per voxel.

    Every point must be finite and in range (ConfigError otherwise): each gets a voxel."""
    keys, idx = voxel_keys(points, voxel_m, origin=origin)
    if len(idx) != len(points):
        raise ConfigError(f"voxel_index: {len(points) - len(idx)} of {len(points)} points are not finite or "
                          f"beyond +-2^20 voxels of {voxel_m} m")
    _, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
    return inverse.reshape(-1).astype(np.int64), counts.astype(np.int64)


def _reduce(points: np.ndarray, voxel_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(unique keys (U,) sorted, float64 sums (U, 3), int64 counts (U,)) of a batch of points."""
    keys, idx = voxel_keys(points, voxel_m)
    if len(keys) == 0:
        return keys, np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
    points = np.asarray(points)
    inside = points if len(idx) == len(points) else points[idx]
    order = np.argsort(keys)
    sorted_keys = keys[order]
    first = np.empty(len(keys), dtype=bool)
    first[0] = True
    np.not_equal(sorted_keys[1:], sorted_keys[:-1], out=first[1:])
    group = np.cumsum(first) - 1
    inverse = np.empty_like(group)
    inverse[order] = group
    n = int(group[-1]) + 1
    sums = np.stack([np.bincount(inverse, weights=inside[:, d], minlength=n) for d in range(3)], axis=1)
    return sorted_keys[first], sums, np.bincount(inverse, minlength=n).astype(np.int64)


class VoxelReadout(NamedTuple):
    """The voxels of a :class:`VoxelHashMap`, aligned: keys (M,) int64, points (M, 3) float32
    means, counts (M,) int64, stamps (M,) int64 (last insert that touched each)."""

    keys: np.ndarray
    points: np.ndarray
    counts: np.ndarray
    stamps: np.ndarray


class VoxelHashMap:
    """A voxel map with O(points) inserts and removals, bounded by ``max_voxels`` (module docstring).

    Args:
        voxel_size_m: voxel edge in metres.
        max_voxels: the most voxels kept (None: unbounded); beyond it the least recently
            touched voxels are evicted, ties by key (larger keys first).
        initial_capacity: table slots to start with (rounded up to a power of two); the table
            doubles whenever it would be more than half full.

    Layout: the hash table holds, per slot, a key and beside it the voxel's row in dense
    per-voxel arrays (key, slot, float64 sum (3,), int64 count, int64 stamp). Rows are handed out in insertion
    order (freed rows are reused first), so the voxels of one window sit close together in
    memory and a later window over the same place touches few cache lines; a rehash moves only
    the table, not the rows. Memory (``nbytes``): 16 bytes per slot (2 to 4 slots per voxel),
    56 bytes per row, and with ``max_voxels`` an eviction log of 16 bytes per logged touch (kept
    under 2 x voxels + 64k entries).
    """

    def __init__(self, voxel_size_m: float, max_voxels: int | None = None, *,
                 initial_capacity: int = 1 << 16) -> None:
        self.voxel_size_m = _check_voxel(voxel_size_m, "voxel_size_m")
        if max_voxels is not None and int(max_voxels) < 1:
            raise ConfigError(f"max_voxels={max_voxels} must be >= 1 (or None)")
        self.max_voxels = None if max_voxels is None else int(max_voxels)
        self._initial_capacity = 1 << max(4, int(np.ceil(np.log2(max(int(initial_capacity), 16)))))
        self._log_slack = 1 << 16  # log entries allowed beyond 2 x voxels before it is compacted
        self.clear()

    # ----------------------------------------------------------------- state
    def clear(self) -> None:
        self._allocate_table(self._initial_capacity)
        rows = self._initial_capacity // 2
        self._row_key = np.full(rows, _EMPTY, dtype=np.int64)
        self._row_slot = np.zeros(rows, dtype=np.int64)
        self._sums = np.zeros((rows, 3), dtype=np.float64)
        self._counts = np.zeros(rows, dtype=np.int64)
        self._stamps = np.zeros(rows, dtype=np.int64)
        self._rows_used = 0  # rows [0, _rows_used) have been handed out at least once
        self._free_rows = np.zeros(0, dtype=np.int64)
        self._live = 0
        self._stamp = 0
        self.evicted = 0
        self._log_rows = np.zeros(1024, dtype=np.int64)
        self._log_stamps = np.zeros(1024, dtype=np.int64)
        self._log_len = 0
        self._log_head = 0
        self._sorted_block_end = -1  # end of the log block at the head once sorted by key (see _evict)

    def _allocate_table(self, capacity: int) -> None:
        self._capacity = capacity
        self._shift = np.uint64(64 - int(np.log2(capacity)))
        # key and row side by side: the row of a key just found is in the same cache line
        self._table = np.full((capacity, 2), _EMPTY, dtype=np.int64)
        self._keys, self._rows = self._table[:, 0], self._table[:, 1]
        self._tombs = 0

    def __len__(self) -> int:
        return self._live

    @property
    def capacity(self) -> int:
        """Table slots (a power of two)."""
        return self._capacity

    @property
    def stamp(self) -> int:
        """Number of :meth:`insert` calls since the last :meth:`clear` (the current stamp)."""
        return self._stamp

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in (self._table, self._row_key, self._row_slot, self._sums,
                                      self._counts, self._stamps, self._free_rows, self._log_rows,
                                      self._log_stamps))

    # --------------------------------------------------------------- updates
    def insert(self, points_world: np.ndarray) -> None:
        """Fuse (N, 3) points (map frame) into the map; one insertion stamp per call."""
        self._stamp += 1
        keys, sums, counts = _reduce(points_world, self.voxel_size_m)
        if len(keys) == 0:
            return
        self._reserve(len(keys))
        slots, new = self._probe(keys, claim=True)
        rows = self._rows[slots]
        if new.any():
            fresh = self._new_rows(int(np.count_nonzero(new)))
            rows[new] = fresh
            self._rows[slots[new]] = fresh
            self._row_key[fresh] = keys[new]
            self._row_slot[fresh] = slots[new]
            self._live += len(fresh)
        self._sums[rows] += sums  # rows are distinct: no unbuffered add needed
        self._counts[rows] += counts
        self._stamps[rows] = self._stamp
        if self.max_voxels is not None:
            self._log(rows)
            if self._live > self.max_voxels:
                self._evict(self._live - self.max_voxels)

    def remove(self, points_world: np.ndarray) -> None:
        """Take back an earlier :meth:`insert` of the same (N, 3) points.

        Each voxel loses the points' sum and count; a voxel whose count reaches zero (or below,
        when it was evicted and refilled since) is deleted. Points whose voxel is not in the map
        are ignored. The touched stamps are left as they were.
        """
        keys, sums, counts = _reduce(points_world, self.voxel_size_m)
        if len(keys) == 0 or self._live == 0:
            return
        slots, _ = self._probe(keys, claim=False)
        found = slots >= 0
        rows = self._rows[slots[found]]
        self._sums[rows] -= sums[found]
        self._counts[rows] -= counts[found]
        self._delete(rows[self._counts[rows] <= 0])

    # --------------------------------------------------------------- reading
    def read(self, *, by_key: bool = True) -> VoxelReadout:
        """Everything about the voxels in one pass (what publishing or saving the map needs).

        ``by_key=True`` sorts by key, O(M log M); ``by_key=False`` gives the map's internal order,
        O(M), which is also deterministic (it depends only on the sequence of calls).
        """
        rows = self._read(by_key)
        return VoxelReadout(self._row_key[rows], (self._sums[rows] / self._counts[rows, None]).astype(np.float32),
                            self._counts[rows], self._stamps[rows])

    def keys(self) -> np.ndarray:
        """(M,) int64 keys of the voxels, sorted (the order of :meth:`points` and :meth:`counts`)."""
        return self._row_key[self._read(True)]

    def points(self) -> np.ndarray:
        """(M, 3) float32 means of the voxels' points, in key order."""
        rows = self._read(True)
        return (self._sums[rows] / self._counts[rows, None]).astype(np.float32)

    def counts(self) -> np.ndarray:
        """(M,) int64 points fused into each voxel, aligned with :meth:`points`."""
        return self._counts[self._read(True)]

    def stamps(self) -> np.ndarray:
        """(M,) int64 stamp of the last insert that touched each voxel, aligned with :meth:`points`."""
        return self._stamps[self._read(True)]

    def _read(self, by_key: bool) -> np.ndarray:
        """Rows of the live voxels, in key order (or row order)."""
        live = np.flatnonzero(self._row_key[: self._rows_used] >= 0)
        return live[np.argsort(self._row_key[live])] if by_key else live

    # -------------------------------------------------------------- the rows
    def _new_rows(self, n: int) -> np.ndarray:
        reused = self._free_rows[len(self._free_rows) - min(n, len(self._free_rows)):]
        self._free_rows = self._free_rows[: len(self._free_rows) - len(reused)]
        extra = n - len(reused)
        needed = self._rows_used + extra
        if needed > len(self._row_key):
            size = len(self._row_key) * 3 // 2
            if self.max_voxels is not None:  # rows beyond the cap plus one window would stay unused
                size = min(size, self.max_voxels + (1 << 16))
            size = max(size, needed)
            grown = len(self._row_key)
            self._row_key = np.concatenate([self._row_key, np.full(size - grown, _EMPTY, dtype=np.int64)])
            for name in ("_row_slot", "_counts", "_stamps"):
                setattr(self, name, np.concatenate([getattr(self, name), np.zeros(size - grown, dtype=np.int64)]))
            self._sums = np.concatenate([self._sums, np.zeros((size - grown, 3))])
        fresh = np.arange(self._rows_used, self._rows_used + extra, dtype=np.int64)
        self._rows_used += extra
        if len(reused):
            self._sums[reused] = 0.0
            self._counts[reused] = 0
            return np.concatenate([reused, fresh])
        return fresh

    def _delete(self, rows: np.ndarray) -> None:
        if len(rows) == 0:
            return
        # a freed row keeps its old sum, count and stamp: _new_rows hands it out zeroed again
        self._keys[self._row_slot[rows]] = _TOMB
        self._row_key[rows] = _EMPTY
        self._free_rows = np.concatenate([self._free_rows, rows])
        self._live -= len(rows)
        self._tombs += len(rows)

    # ------------------------------------------------------------- the table
    def _home(self, keys: np.ndarray) -> np.ndarray:
        return ((keys.view(np.uint64) * _FIBONACCI) >> self._shift).view(np.int64)

    def _probe(self, keys: np.ndarray, *, claim: bool) -> tuple[np.ndarray, np.ndarray]:
        """Slots of (U,) distinct keys: found, or (``claim``) newly taken.

        Returns slots (U,) int64 (-1: absent and not claimed) and new (U,) bool (claimed now).
        Linear probing, vectorised: each round every pending key looks at one slot. A key that
        reaches an empty slot is absent; it takes the first tombstone it passed, or that empty
        slot, if still free. Keys that race for one slot write it together and read back who
        won; the losers (and those whose tombstone was taken meanwhile) probe again from home.
        """
        table = self._keys
        mask = self._capacity - 1
        slots = np.full(len(keys), -1, dtype=np.int64)
        new = np.zeros(len(keys), dtype=bool)
        home = self._home(keys)
        pending, pos, wanted = np.arange(len(keys)), home, keys
        track_tombs = claim and self._tombs > 0
        first_tomb = np.full(len(keys) if track_tombs else 0, -1, dtype=np.int64)  # used only when tracking
        while len(pending):
            seen = table[pos]
            hit = seen == wanted
            slots[pending[hit]] = pos[hit]
            empty = seen == _EMPTY
            go_on = ~(hit | empty)
            lost = None
            if claim:
                if track_tombs:
                    passed = (seen == _TOMB) & (first_tomb < 0)
                    first_tomb[passed] = pos[passed]
                at = np.flatnonzero(empty)
                if len(at):
                    target = pos[at]
                    if track_tombs:
                        target = np.where(first_tomb[at] >= 0, first_tomb[at], target)
                        current = table[target]
                        free = current < 0  # a tombstone passed earlier may be taken since
                        lost = at[~free]
                        at, target, was_tomb = at[free], target[free], current[free] == _TOMB
                    table[target] = wanted[at]
                    won = table[target] == wanted[at]
                    slots[pending[at[won]]] = target[won]
                    new[pending[at[won]]] = True
                    if track_tombs:  # one winner per slot, so each reused tombstone counts once
                        self._tombs -= int(np.count_nonzero(was_tomb & won))
                    if not won.all():
                        lost = at[~won] if lost is None else np.concatenate([lost, at[~won]])
            next_pos = (pos + 1) & mask
            if lost is not None and len(lost):
                go_on[lost] = True
                next_pos[lost] = home[pending[lost]]
                if track_tombs:
                    first_tomb[lost] = -1
            pending, pos, wanted = pending[go_on], next_pos[go_on], wanted[go_on]
            if track_tombs:
                first_tomb = first_tomb[go_on]
        return slots, new

    def _reserve(self, incoming: int) -> None:
        """Room for ``incoming`` more keys: double when half full, rehash when tombstones crowd."""
        capacity = self._capacity
        while 2 * (self._live + incoming) > capacity:
            capacity *= 2
        if capacity != self._capacity or 4 * (self._live + self._tombs + incoming) > 3 * capacity:
            self._rehash(capacity)

    def _rehash(self, capacity: int) -> None:
        live = np.flatnonzero(self._row_key[: self._rows_used] >= 0)
        self._allocate_table(capacity)
        slots, _ = self._probe(self._row_key[live], claim=True)
        self._rows[slots] = live
        self._row_slot[live] = slots

    # -------------------------------------------------------------- eviction
    def _log(self, rows: np.ndarray) -> None:
        if self._log_len + len(rows) > len(self._log_rows):
            # full: drop the consumed and stale entries first; grow only if that frees too little
            self._compact_log()
            if 4 * (self._log_len + len(rows)) > 3 * len(self._log_rows):
                size = max(self._log_len + len(rows), len(self._log_rows) * 3 // 2)
                self._log_rows = np.resize(self._log_rows, size)
                self._log_stamps = np.resize(self._log_stamps, size)
        end = self._log_len + len(rows)
        self._log_rows[self._log_len:end] = rows
        self._log_stamps[self._log_len:end] = self._stamp
        self._log_len = end
        if self._log_len - self._log_head > 2 * self._live + self._log_slack:
            self._compact_log()

    def _valid(self, rows: np.ndarray, stamps: np.ndarray | int) -> np.ndarray:
        """Log entries that still name a live voxel last touched at the entry's stamp (a row freed
        and handed out again is touched later, so its old entries no longer match)."""
        return (self._row_key[rows] >= 0) & (self._stamps[rows] == stamps)

    def _compact_log(self) -> None:
        rows = self._log_rows[self._log_head:self._log_len]
        stamps = self._log_stamps[self._log_head:self._log_len]
        keep = self._valid(rows, stamps)
        n = int(np.count_nonzero(keep))
        self._log_rows[:n] = rows[keep]
        self._log_stamps[:n] = stamps[keep]
        self._log_len, self._log_head = n, 0
        self._sorted_block_end = -1

    def _evict(self, excess: int) -> None:
        """Delete the ``excess`` least recently touched voxels (ties: larger keys first).

        The log's oldest block (one insert's rows) is checked once: if it is no larger than what
        must go, all of it goes; otherwise its live rows are sorted by key, largest first, and
        written back in place, so this and later evictions take them from the front, checking
        only as many as they delete.
        """
        while excess > 0 and self._log_head < self._log_len:
            head = self._log_head
            stamp = int(self._log_stamps[head])
            end = head + int(np.searchsorted(self._log_stamps[head:self._log_len], stamp, side="right"))
            if self._sorted_block_end != end:
                block = self._log_rows[head:end]
                block = block[self._valid(block, stamp)]
                if len(block) <= excess:
                    self._delete(block)
                    self.evicted += len(block)
                    excess -= len(block)
                    self._log_head = end
                    continue
                block = block[np.argsort(self._row_key[block])[::-1]]
                head = end - len(block)
                self._log_rows[head:end] = block
                self._sorted_block_end = end
            chunk = self._log_rows[head:min(end, head + excess)]
            victims = chunk[self._valid(chunk, stamp)]
            self._delete(victims)
            self.evicted += len(victims)
            excess -= len(victims)
            self._log_head = head + len(chunk)
