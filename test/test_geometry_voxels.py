"""geometry.voxels: keys, downsampling and VoxelHashMap against a naive dict reference."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dsmnet_ros.errors import ConfigError
from dsmnet_ros.geometry.voxels import VoxelHashMap, key_cells, voxel_downsample, voxel_keys

_LIMIT = 1 << 20  # voxels either side of the origin that a key can hold


class DictVoxelMap:
    """The reference: one dict entry per voxel, point by point, written for clarity."""

    def __init__(self, voxel_m: float, max_voxels: int | None) -> None:
        self.voxel_m, self.max_voxels = voxel_m, max_voxels
        self.voxels: dict[tuple[int, int, int], list] = {}
        self.stamp = 0
        self.evicted = 0

    def _key(self, point) -> tuple[int, int, int] | None:
        cell = tuple(int(np.floor(float(c) / self.voxel_m)) for c in point)
        return cell if all(-_LIMIT <= c < _LIMIT for c in cell) else None

    def insert(self, points) -> None:
        self.stamp += 1
        for point in points:
            key = self._key(point)
            if key is None:
                continue
            entry = self.voxels.setdefault(key, [np.zeros(3), 0, 0])
            entry[0] = entry[0] + np.asarray(point, dtype=np.float64)
            entry[1] += 1
            entry[2] = self.stamp
        while self.max_voxels is not None and len(self.voxels) > self.max_voxels:
            # least recently touched first; among equals, the larger key
            victim = min(self.voxels, key=lambda k: (self.voxels[k][2], tuple(-c for c in k)))
            del self.voxels[victim]
            self.evicted += 1

    def remove(self, points) -> None:
        for point in points:
            key = self._key(point)
            if key in self.voxels:
                entry = self.voxels[key]
                entry[0] = entry[0] - np.asarray(point, dtype=np.float64)
                entry[1] -= 1
                if entry[1] <= 0:
                    del self.voxels[key]

    def sorted_items(self):
        keys = sorted(self.voxels)
        means = np.array([self.voxels[k][0] / self.voxels[k][1] for k in keys]).reshape(-1, 3)
        counts = np.array([self.voxels[k][1] for k in keys], dtype=np.int64)
        return np.array(keys, dtype=np.int64).reshape(-1, 3), means, counts


def _assert_same(fast: VoxelHashMap, ref: DictVoxelMap) -> None:
    cells, means, counts = ref.sorted_items()
    assert len(fast) == len(ref.voxels)
    assert np.array_equal(key_cells(fast.keys()), cells)
    assert np.array_equal(fast.counts(), counts)
    np.testing.assert_allclose(fast.points(), means.astype(np.float32), rtol=1e-5, atol=1e-6)
    assert fast.evicted == ref.evicted


coordinates = st.floats(min_value=-3.0, max_value=3.0, allow_nan=False, width=32)
clouds = st.lists(st.tuples(coordinates, coordinates, coordinates), min_size=0, max_size=120).map(
    lambda rows: np.array(rows, dtype=np.float64).reshape(-1, 3))
operations = st.lists(st.tuples(st.sampled_from(["insert", "insert", "remove"]), clouds, st.integers(0, 10**6)),
                      min_size=1, max_size=25)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(operations=operations, max_voxels=st.one_of(st.none(), st.integers(1, 40)),
       voxel_m=st.sampled_from([0.5, 1.0]))
def test_hash_map_matches_the_dict_reference(operations, max_voxels, voxel_m):
    fast = VoxelHashMap(voxel_m, max_voxels, initial_capacity=16)  # small: growth and rehash happen
    fast._log_slack = 4  # and the eviction log is compacted often
    ref = DictVoxelMap(voxel_m, max_voxels)
    inserted: list[np.ndarray] = []
    for op, cloud, pick in operations:
        if op == "insert":
            fast.insert(cloud)
            ref.insert(cloud)
            inserted.append(cloud)
        elif inserted:  # take back an earlier insert (a keyframe being re-fused)
            cloud = inserted.pop(pick % len(inserted))
            fast.remove(cloud)
            ref.remove(cloud)
        _assert_same(fast, ref)
        if max_voxels is not None:
            assert len(fast) <= max_voxels
    assert fast.stamp == ref.stamp


def test_insert_then_remove_everything_leaves_an_empty_map_through_many_rehashes():
    rng = np.random.default_rng(0)
    fast = VoxelHashMap(0.1, None, initial_capacity=16)
    clouds = [rng.uniform(-5, 5, (int(rng.integers(1, 4000)), 3)) for _ in range(40)]
    for cloud in clouds:
        fast.insert(cloud)
    total = sum(len(c) for c in clouds)
    assert fast.counts().sum() == total
    for k, cloud in enumerate(clouds):
        fast.remove(cloud)
        assert fast.counts().sum() == total - sum(len(c) for c in clouds[: k + 1])
        # the table's own bookkeeping agrees with its contents
        assert fast._live == int(np.count_nonzero(fast._keys >= 0)) == len(fast.keys())
        assert fast._tombs == int(np.count_nonzero(fast._keys == -2))
    assert len(fast) == 0 and fast.points().shape == (0, 3) and fast.points().dtype == np.float32
    # tombstones are reused: refilling does not grow the table
    capacity = fast.capacity
    fast.insert(clouds[0])
    assert fast.capacity == capacity and len(fast) == len(np.unique(voxel_keys(clouds[0], 0.1)[0]))


def test_eviction_keeps_the_most_recent_voxels_under_the_bound():
    rng = np.random.default_rng(1)
    bound = 5000
    fast = VoxelHashMap(0.1, bound)
    windows = [rng.uniform([k * 2.0, 0, 0], [k * 2.0 + 6.0, 6.0, 0.5], (3000, 3)) for k in range(30)]
    for window in windows:  # a drive along x: each window mostly new voxels
        fast.insert(window)
        assert len(fast) <= bound
    stamps = fast.stamps()
    assert stamps.max() == 30 and len(fast) == bound and fast.evicted > 0
    assert fast.nbytes >= 16 * fast.capacity + 56 * len(fast)
    # the newest window survives whole, the oldest are gone
    newest = np.unique(voxel_keys(windows[-1], 0.1)[0])
    assert np.isin(newest, fast.keys()).all() and np.count_nonzero(stamps == 30) == len(newest)
    assert not np.isin(np.unique(voxel_keys(windows[0], 0.1)[0]), fast.keys()).any()
    assert key_cells(fast.keys())[:, 0].min() * 0.1 > 30.0
    # the eviction log stays bounded while the map is at its cap, however long it runs
    assert fast._log_len - fast._log_head <= 2 * len(fast) + 65536
    fast._log_slack = 0
    for k in range(30, 200):
        fast.insert(rng.uniform([k * 2.0, 0, 0], [k * 2.0 + 6.0, 6.0, 0.5], (3000, 3)))
    assert len(fast) == bound and len(fast._log_rows) <= 4 * (bound + 3000)


def test_read_orders_are_deterministic_and_agree():
    rng = np.random.default_rng(2)
    clouds = [rng.uniform(-4, 4, (2000, 3)) for _ in range(6)]
    a, b = VoxelHashMap(0.25, 3000), VoxelHashMap(0.25, 3000)
    for m in (a, b):
        for k, cloud in enumerate(clouds):
            m.insert(cloud)
            if k == 3:
                m.remove(clouds[1])
    ra, rb = a.read(by_key=False), b.read(by_key=False)
    assert all(np.array_equal(x, y) for x, y in zip(ra, rb))
    by_key = a.read()
    assert np.all(np.diff(by_key.keys) > 0)
    order = np.argsort(ra.keys)
    assert all(np.array_equal(x[order], y) for x, y in zip(ra, by_key))
    assert np.array_equal(by_key.points, a.points()) and np.array_equal(by_key.counts, a.counts())


def test_keys_round_trip_and_out_of_range_points_are_dropped():
    points = np.array([[0.05, -0.05, 1.0], [-0.15, 0.25, -2.0], [np.nan, 0, 0], [1e6, 0, 0], [0, -2e5, 0],
                       [104857.55, -104857.55, 0.0]])
    keys, idx = voxel_keys(points, 0.1)
    assert idx.tolist() == [0, 1, 5]
    assert key_cells(keys).tolist() == [[0, -1, 10], [-2, 2, -20], [1048575, -1048576, 0]]
    # keys sort like (x, y, z) tuples
    grid = np.array([[x, y, z] for x in (-1, 0, 1) for y in (-1, 0, 1) for z in (-1, 0, 1)], dtype=np.float64)
    grid_keys, _ = voxel_keys(grid + 0.5, 1.0)
    assert np.all(np.diff(grid_keys) > 0)
    with pytest.raises(ConfigError, match="voxel_m=0"):
        voxel_keys(points, 0.0)
    with pytest.raises(ConfigError, match="points must be"):
        voxel_keys(np.zeros((3, 2)), 0.1)
    with pytest.raises(ConfigError, match="max_voxels=0"):
        VoxelHashMap(0.1, 0)


def test_downsample_centroid_and_first():
    rng = np.random.default_rng(3)
    points = rng.uniform(-2, 2, (5000, 3)).astype(np.float32)
    centroids = voxel_downsample(points, 0.5)
    ref = DictVoxelMap(0.5, None)
    ref.insert(points)
    _, means, _ = ref.sorted_items()
    assert centroids.dtype == np.float32
    np.testing.assert_allclose(centroids, means, rtol=1e-5, atol=1e-6)
    first = voxel_downsample(points, 0.5, reduce="first")
    seen: dict = {}
    for i, p in enumerate(points):
        seen.setdefault(tuple(np.floor(p.astype(np.float64) / 0.5).astype(int)), i)
    assert np.array_equal(first, points[sorted(seen.values())])
    assert voxel_downsample(points, 0.0) is points
    with pytest.raises(ConfigError, match="reduce='median'"):
        voxel_downsample(points, 0.5, reduce="median")


def test_hash_map_is_a_drop_in_for_the_sorted_voxel_map():
    from dsmnet_ros.pipeline.map_fusion import VoxelMap

    rng = np.random.default_rng(4)
    old, new = VoxelMap(0.2, 4000), VoxelHashMap(0.2, 4000)
    for k in range(12):
        cloud = rng.uniform([k, 0, 0], [k + 8.0, 5.0, 1.0], (3000, 3))
        old.insert(cloud)
        new.insert(cloud)
    assert len(old) == len(new) and old.evicted == new.evicted
    assert np.array_equal(old.counts(), new.counts())
    np.testing.assert_allclose(old.points(), new.points(), rtol=1e-6, atol=1e-6)


def test_voxel_first_and_voxel_index_match_the_copies_they_replaced():
    """voxel_first (MLS thinning) and voxel_index (DSMNet's frame downsampling) give exactly what
    the per-module grids they replaced gave: the first point per voxel in input order, and every
    point's voxel numbered lexicographically from a grid corner."""
    from dsmnet_ros.geometry.voxels import voxel_first, voxel_index

    rng = np.random.default_rng(7)
    points = rng.uniform(-20.0, 20.0, size=(5000, 3))
    for voxel in (0.05, 0.5, 3.0):
        cells = np.floor(points / voxel).astype(np.int64)
        _, first = np.unique(cells, axis=0, return_index=True)
        np.testing.assert_array_equal(voxel_first(points, voxel), np.sort(first))
        corner = points.min(0) - 0.01
        rel = np.floor((points - corner) / voxel).astype(np.int64)
        dims = rel.max(0) + 1
        _, inverse, counts = np.unique((rel[:, 0] * dims[1] + rel[:, 1]) * dims[2] + rel[:, 2],
                                       return_inverse=True, return_counts=True)
        got_inverse, got_counts = voxel_index(points, voxel, origin=corner)
        np.testing.assert_array_equal(got_inverse, inverse.reshape(-1))
        np.testing.assert_array_equal(got_counts, counts)
    # 'first' keeps input order: the same voxel's later points are skipped, not the earlier
    assert voxel_first(np.array([[0.5, 0, 0], [0.1, 0, 0], [2.0, 0, 0]]), 1.0).tolist() == [0, 2]
    with pytest.raises(ConfigError, match="not finite"):
        voxel_index(np.array([[0.0, 0.0, np.nan]]), 1.0)
