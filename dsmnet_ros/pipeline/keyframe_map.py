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

The stored clouds (about 240 kB per 20k-point keyframe: 2.4 MB/s when every 10 Hz cloud is a
keyframe) would make memory grow without bound over a long drive. Only the newest
:data:`RESIDENT_KEYFRAMES` stay in memory; every cloud is also appended, as raw float32 bytes,
to an anonymous temporary file (deleted when closed) and read back from it when an older
keyframe is needed (a loop submap, a re-fusion): the same bytes, so the same results, and the
OS page cache, not the process, holds the rest.
"""
from __future__ import annotations

import collections
import os
import tempfile
import typing

import numpy as np

from dsmnet_ros.geometry.se3 import transform_points
from dsmnet_ros.geometry.voxels import VoxelHashMap
from dsmnet_ros.pipeline.map_fusion import voxel_downsample

#: keyframe clouds kept in memory (the newest); older ones are read back from the spill file
RESIDENT_KEYFRAMES = 64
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
        self._clouds = _CloudStore(RESIDENT_KEYFRAMES)
        # the pose each keyframe was fused with, in arrays (not a list): the per-window test of
        # which keyframes moved stays vectorised over thousands of keyframes
        self._fused_T = np.zeros((0, 4, 4))
        self._is_fused = np.zeros(0, dtype=bool)
        self.refused = 0  # keyframes re-fused after their pose moved (since the last clear)
        self.pending_refuse = 0  # moved keyframes the last update left for later (max_refuse)
        self.version = 0  # changes with every change of the voxels

    def clear(self) -> None:
        self.voxels.clear()
        self._clouds.clear()
        self._fused_T = np.zeros((0, 4, 4))
        self._is_fused = np.zeros(0, dtype=bool)
        self.refused = 0
        self.pending_refuse = 0
        self.version += 1

    def __len__(self) -> int:
        return len(self.voxels)

    @property
    def keyframes(self) -> int:
        return len(self._clouds)

    def add_keyframe(self, points_sensor: np.ndarray) -> int:
        """Store a keyframe's (N, 3) sensor-frame cloud (thinned to the map voxel); not fused yet."""
        cloud = voxel_downsample(np.asarray(points_sensor, dtype=np.float32), self.voxel_size_m)
        self._clouds.append(cloud)
        if len(self._clouds) > len(self._is_fused):  # grow by doubling
            size = max(2 * len(self._is_fused), 64)
            self._fused_T = np.concatenate([self._fused_T, np.zeros((size - len(self._fused_T), 4, 4))])
            self._is_fused = np.concatenate([self._is_fused, np.zeros(size - len(self._is_fused), dtype=bool)])
        return len(self._clouds) - 1

    def cloud(self, index: int) -> np.ndarray:
        return self._clouds[index]

    def update(self, T_map_sensor: np.ndarray, upto: int | None = None, max_refuse: int = 0) -> int:
        """Bring the map in line with poses (N, 4, 4) of keyframes ``0..upto-1`` (default: all
        stored); returns how many keyframes were fused or re-fused. New keyframes are always
        fused; of the moved ones at most ``max_refuse`` (0: all; negative: none), the most moved
        first, are re-fused now (:attr:`pending_refuse` says how many wait for a later update)."""
        n = len(self._clouds) if upto is None else min(int(upto), len(self._clouds))
        if n == 0:
            return 0
        T_new_all = np.asarray(T_map_sensor[:n], dtype=np.float64)
        fused = self._is_fused[:n]
        todo = np.nonzero(~fused)[0].tolist()
        self.pending_refuse = 0
        if fused.any():
            idx = np.nonzero(fused)[0]
            T_old = self._fused_T[idx]
            # relative motion of every fused keyframe, vectorised: R_old^T R_new and the offset
            R_rel = np.einsum("nji,njk->nik", T_old[:, :3, :3], T_new_all[idx, :3, :3])
            moved_m = np.linalg.norm(T_new_all[idx, :3, 3] - T_old[:, :3, 3], axis=1)
            cos = np.clip((np.trace(R_rel, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
            moved_deg = np.degrees(np.arccos(cos))
            moved = (moved_m > self.refuse_translation_m) | (moved_deg > self.refuse_rotation_deg)
            candidates = idx[moved]
            if max_refuse < 0:
                self.pending_refuse = len(candidates)
                candidates = candidates[:0]
            elif max_refuse > 0 and len(candidates) > max_refuse:
                # the most moved first, in units of the thresholds
                score = np.maximum(moved_m[moved] / max(self.refuse_translation_m, 1e-12),
                                   moved_deg[moved] / max(self.refuse_rotation_deg, 1e-12))
                keep = np.argsort(-score, kind="stable")[:max_refuse]
                self.pending_refuse = len(candidates) - max_refuse
                candidates = candidates[keep]
            todo += candidates.tolist()
        for i in sorted(todo):
            if self._is_fused[i]:
                self.voxels.remove(transform_points(self._fused_T[i], self._clouds[i]))
                self.refused += 1
            self.voxels.insert(transform_points(T_new_all[i], self._clouds[i]))
            self._fused_T[i] = T_new_all[i]
            self._is_fused[i] = True
        if todo:
            self.version += 1
        return len(todo)

    def points(self) -> np.ndarray:
        return self.voxels.points()

    def counts(self) -> np.ndarray:
        return self.voxels.counts()


class _CloudStore:
    """Append-only (N_i, 3) float32 clouds: the newest ``resident`` in memory, all of them in an
    anonymous temporary file (written as each cloud arrives)."""

    def __init__(self, resident: int) -> None:
        self._resident = int(resident)
        self._memory: collections.OrderedDict[int, np.ndarray] = collections.OrderedDict()
        self._offsets: list[tuple[int, int]] = []  # (byte offset, points) of every cloud
        self._file: typing.IO[bytes] | None = None
        self._end = 0

    def __len__(self) -> int:
        return len(self._offsets)

    def append(self, cloud: np.ndarray) -> None:
        cloud = np.ascontiguousarray(cloud, dtype=np.float32).reshape(-1, 3)
        index = len(self._offsets)
        if self._file is None:
            self._file = tempfile.TemporaryFile(prefix="dsmnet_keyframes_")
        assert self._file is not None
        os.pwrite(self._file.fileno(), cloud.tobytes(), self._end)
        self._offsets.append((self._end, len(cloud)))
        self._end += cloud.nbytes
        self._memory[index] = cloud
        while len(self._memory) > self._resident:
            self._memory.popitem(last=False)

    def __getitem__(self, index: int) -> np.ndarray:
        if index < 0:
            index += len(self._offsets)
        cloud = self._memory.get(index)
        if cloud is not None:
            return cloud
        offset, n = self._offsets[index]
        assert self._file is not None  # every appended cloud is in the file
        data = os.pread(self._file.fileno(), 12 * n, offset)
        return np.frombuffer(data, dtype=np.float32).reshape(n, 3)

    def clear(self) -> None:
        self._memory.clear()
        self._offsets.clear()
        self._end = 0
        if self._file is not None:
            self._file.close()
            self._file = None

    def __del__(self) -> None:
        if self._file is not None:
            self._file.close()
