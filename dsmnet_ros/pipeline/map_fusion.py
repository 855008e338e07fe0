"""Voxel grids: per-cloud downsampling and the bounded, voxel-fused global map.

Voxels are indexed by ``floor(p / voxel_size)`` packed into one int64 (21 bits per axis, so
+-2^20 voxels from the origin: +-105 km at 0.1 m); points outside that range are discarded.
Everything here is deterministic (sorted keys, no hashing order, no random numbers).
"""
from __future__ import annotations

import numpy as np

_BITS = 21
_OFFSET = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1


def voxel_keys(points: np.ndarray, voxel_size_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) points -> (int64 keys (M,), indices (M,) of the points that are in range)."""
    cells = np.floor(np.asarray(points, dtype=np.float64) / voxel_size_m).astype(np.int64) + _OFFSET
    inside = np.all((cells >= 0) & (cells <= _MASK), axis=1)
    idx = np.nonzero(inside)[0]
    cells = cells[idx]
    keys = (cells[:, 0] << (2 * _BITS)) | (cells[:, 1] << _BITS) | cells[:, 2]
    return keys, idx


def voxel_downsample(points: np.ndarray, voxel_size_m: float) -> np.ndarray:
    """Centroid of the points in each voxel: (N, 3) -> (M, 3), same float dtype, voxel-key order.

    ``voxel_size_m <= 0`` returns the points unchanged.
    """
    if voxel_size_m <= 0 or len(points) == 0:
        return points
    keys, idx = voxel_keys(points, voxel_size_m)
    unique, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
    sums = np.zeros((len(unique), 3), dtype=np.float64)
    np.add.at(sums, inverse, points[idx].astype(np.float64))
    return (sums / counts[:, None]).astype(points.dtype)


def even_subsample(points: np.ndarray, max_points: int) -> np.ndarray:
    """At most ``max_points`` rows, picked at even strides (deterministic, order-preserving)."""
    if len(points) <= max_points:
        return points
    pick = np.linspace(0, len(points) - 1, max_points).round().astype(np.int64)
    return points[pick]


class VoxelMap:
    """The refined global map: a running mean of the points in each voxel, bounded in size.

    Each voxel keeps the sum of its points (float64), their count and the number of the last
    insertion that touched it. Beyond ``max_voxels`` the least recently updated voxels are
    evicted (ties by key), so memory stays bounded by ``max_voxels * 48`` bytes.
    """

    def __init__(self, voxel_size_m: float, max_voxels: int) -> None:
        self.voxel_size_m = float(voxel_size_m)
        self.max_voxels = int(max_voxels)
        self.clear()

    def clear(self) -> None:
        self._keys = np.zeros(0, dtype=np.int64)
        self._sums = np.zeros((0, 3), dtype=np.float64)
        self._counts = np.zeros(0, dtype=np.int64)
        self._touched = np.zeros(0, dtype=np.int64)
        self._insertions = 0
        self.evicted = 0

    def __len__(self) -> int:
        return len(self._keys)

    def insert(self, points_map: np.ndarray) -> None:
        """Fuse (N, 3) map-frame points into the map."""
        points_map = np.asarray(points_map)
        self._insertions += 1
        if len(points_map) == 0:
            return
        keys, idx = voxel_keys(points_map, self.voxel_size_m)
        all_keys = np.concatenate([self._keys, keys])
        unique, inverse = np.unique(all_keys, return_inverse=True)
        sums = np.zeros((len(unique), 3), dtype=np.float64)
        counts = np.zeros(len(unique), dtype=np.int64)
        touched = np.zeros(len(unique), dtype=np.int64)
        old, new = inverse[: len(self._keys)], inverse[len(self._keys):]
        sums[old] = self._sums
        counts[old] = self._counts
        touched[old] = self._touched
        np.add.at(sums, new, points_map[idx].astype(np.float64))
        np.add.at(counts, new, 1)
        touched[new] = self._insertions
        if len(unique) > self.max_voxels:
            # stable sort on recency keeps the newest voxels, ties broken by key order
            keep = np.sort(np.argsort(-touched, kind="stable")[: self.max_voxels])
            self.evicted += len(unique) - len(keep)
            unique, sums, counts, touched = unique[keep], sums[keep], counts[keep], touched[keep]
        self._keys, self._sums, self._counts, self._touched = unique, sums, counts, touched

    def remove(self, points_map: np.ndarray) -> None:
        """Take back an earlier :meth:`insert` of the same points (a keyframe being re-fused).

        Voxels whose count reaches zero disappear; points of evicted voxels are ignored.
        """
        points_map = np.asarray(points_map)
        if len(points_map) == 0 or len(self._keys) == 0:
            return
        keys, idx = voxel_keys(points_map, self.voxel_size_m)
        pos = np.searchsorted(self._keys, keys)
        pos_c = np.minimum(pos, len(self._keys) - 1)
        found = self._keys[pos_c] == keys
        pos_c, idx = pos_c[found], idx[found]
        np.subtract.at(self._sums, pos_c, points_map[idx].astype(np.float64))
        np.subtract.at(self._counts, pos_c, 1)
        alive = self._counts > 0
        if not alive.all():
            self._keys, self._sums = self._keys[alive], self._sums[alive]
            self._counts, self._touched = self._counts[alive], self._touched[alive]

    def points(self) -> np.ndarray:
        """(M, 3) float32 voxel means, in key order."""
        if len(self._keys) == 0:
            return np.zeros((0, 3), dtype=np.float32)
        return (self._sums / self._counts[:, None]).astype(np.float32)

    def counts(self) -> np.ndarray:
        """(M,) int64 points fused into each voxel, aligned with :meth:`points`."""
        return self._counts.copy()

    @property
    def nbytes(self) -> int:
        return self._keys.nbytes + self._sums.nbytes + self._counts.nbytes + self._touched.nbytes
