"""The global map, rebuilt from the stored keyframe clouds under the optimised poses.

Each keyframe's cloud (sensor frame, at the map's voxel size) is kept with the pose it was
fused with. After every graph update :meth:`KeyframeMap.update` fuses the keyframes that were
never fused, and re-fuses (removes at the old pose, inserts at the new one) only those whose
optimised pose moved by more than ``graph.refuse_translation_m`` / ``refuse_rotation_deg``.
So each keyframe is in the map exactly once, and a loop closure straightens the whole map.

The voxels live in a :class:`~dsmnet_ros.geometry.voxels.VoxelHashMap`, so fusing or re-fusing a
keyframe costs O(its points), whatever the size of the map (``benchmarks/bench_keyframe_map.py``,
docs/bench_keyframe_map.md). :attr:`KeyframeMap.version` changes whenever the voxels do, so
readers (the node's map publication) read the map out again only when it changed.
"""
from __future__ import annotations

import numpy as np

from dsmnet_ros.geometry.se3 import transform_points
from dsmnet_ros.geometry.voxels import VoxelHashMap
from dsmnet_ros.pipeline.map_fusion import voxel_downsample

#: hash-table slots to start with, at most: 16 MB of table and 28 MB of rows; a larger map
#: doubles the table (a rehash, O(voxels), once per doubling)
MAX_INITIAL_SLOTS = 1 << 20


def make_voxel_map(voxel_size_m: float, max_voxels: int) -> VoxelHashMap:
    """A voxel map sized ahead for ``max_voxels`` (two slots per voxel), up to
    :data:`MAX_INITIAL_SLOTS`, so that a bounded map rarely or never rehashes."""
    return VoxelHashMap(voxel_size_m, max_voxels, initial_capacity=min(2 * int(max_voxels), MAX_INITIAL_SLOTS))


class KeyframeMap:
    """Keyframe clouds + their fused poses + the voxel map they add up to."""

    def __init__(self, voxel_size_m: float, max_voxels: int, *, refuse_translation_m: float,
                 refuse_rotation_deg: float) -> None:
        self.voxels = make_voxel_map(voxel_size_m, max_voxels)
        self.voxel_size_m = float(voxel_size_m)
        self.refuse_translation_m = float(refuse_translation_m)
        self.refuse_rotation_deg = float(refuse_rotation_deg)
        self._clouds: list[np.ndarray] = []
        self._fused: list[np.ndarray | None] = []
        self.refused = 0  # keyframes re-fused after their pose moved (since the last clear)
        self.version = 0  # changes with every change of the voxels

    def clear(self) -> None:
        self.voxels.clear()
        self._clouds.clear()
        self._fused.clear()
        self.refused = 0
        self.version += 1

    def __len__(self) -> int:
        return len(self.voxels)

    @property
    def keyframes(self) -> int:
        return len(self._clouds)

    def add_keyframe(self, points_sensor: np.ndarray) -> int:
        """Store a keyframe's (N, 3) sensor-frame cloud (thinned to the map voxel); not fused yet."""
        cloud = voxel_downsample(np.asarray(points_sensor, dtype=np.float32), self.voxel_size_m)
        self._clouds.append(np.ascontiguousarray(cloud, dtype=np.float32))
        self._fused.append(None)
        return len(self._clouds) - 1

    def cloud(self, index: int) -> np.ndarray:
        return self._clouds[index]

    def update(self, T_map_sensor: np.ndarray, upto: int | None = None) -> int:
        """Bring the map in line with poses (N, 4, 4) of keyframes ``0..upto-1`` (default: all
        stored); returns how many keyframes were fused or re-fused."""
        n = len(self._clouds) if upto is None else min(int(upto), len(self._clouds))
        if n == 0:
            return 0
        T_new_all = np.asarray(T_map_sensor[:n], dtype=np.float64)
        fused = np.array([f is not None for f in self._fused[:n]])
        todo = np.nonzero(~fused)[0].tolist()
        if fused.any():
            idx = np.nonzero(fused)[0]
            T_old = np.stack([self._fused[i] for i in idx])
            # relative motion of every fused keyframe, vectorised: R_old^T R_new and the offset
            R_rel = np.einsum("nji,njk->nik", T_old[:, :3, :3], T_new_all[idx, :3, :3])
            moved_m = np.linalg.norm(T_new_all[idx, :3, 3] - T_old[:, :3, 3], axis=1)
            cos = np.clip((np.trace(R_rel, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
            moved = (moved_m > self.refuse_translation_m) | (np.degrees(np.arccos(cos)) > self.refuse_rotation_deg)
            todo += idx[moved].tolist()
        for i in sorted(todo):
            T_old_i = self._fused[i]
            if T_old_i is not None:
                self.voxels.remove(transform_points(T_old_i, self._clouds[i]))
                self.refused += 1
            self.voxels.insert(transform_points(T_new_all[i], self._clouds[i]))
            self._fused[i] = T_new_all[i].copy()
        if todo:
            self.version += 1
        return len(todo)

    def points(self) -> np.ndarray:
        return self.voxels.points()

    def counts(self) -> np.ndarray:
        return self.voxels.counts()
