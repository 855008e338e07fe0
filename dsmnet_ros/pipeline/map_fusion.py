"""Even subsampling, and the sort-based voxel map kept as the reference of the hash map.

The voxels themselves (keys, centroid downsampling) are :mod:`dsmnet_ros.geometry.voxels`';
``voxel_downsample`` and ``voxel_keys`` are re-exported here for the modules that import them
from this place. :class:`VoxelMap` is the sort-based map that
:class:`~dsmnet_ros.geometry.voxels.VoxelHashMap` replaced in the refiner: same keys, same
centroids, same eviction rule; ``test_geometry_voxels.py`` and ``bench_voxel_map.py`` compare
the two. Everything here is deterministic (sorted keys, no hashing order, no random numbers).
"""
from __future__ import annotations

import numpy as np

from dsmnet_ros.geometry.voxels import voxel_downsample, voxel_keys

__all__ = ["VoxelMap", "even_subsample", "voxel_downsample", "voxel_keys"]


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
