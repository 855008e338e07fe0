"""Pipeline parts: stamp sync (SLERP/lerp, gaps, tolerance), keyframes, windows, voxel map."""
from __future__ import annotations

import numpy as np
import pytest

from dsmnet_ros.config import KeyframeConfig, WindowConfig
from dsmnet_ros.geometry.se3 import exp_se3, pose_error
from dsmnet_ros.pipeline.keyframes import Keyframe, KeyframeSelector
from dsmnet_ros.pipeline.map_fusion import VoxelMap, even_subsample, voxel_downsample
from dsmnet_ros.pipeline.sync import OdometryBuffer
from dsmnet_ros.pipeline.window import SlidingWindow

MS = 1_000_000


def _buffer(**kw) -> OdometryBuffer:
    args = {"tolerance_ns": 20 * MS, "max_gap_ns": 300 * MS, "history_ns": 10_000 * MS} | kw
    return OdometryBuffer(**args)


def test_lookup_interpolates_slerp_and_lerp_between_bracketing_poses():
    buf = _buffer()
    T0 = exp_se3(np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0]))
    T1 = exp_se3(np.array([0.0, 0.0, np.radians(40.0), 2.0, -1.0, 0.5]))
    buf.add(1000 * MS, T0)
    buf.add(1100 * MS, T1)
    quarter = buf.lookup(1025 * MS)
    assert quarter.status == "ok"
    expected = exp_se3(np.array([0.0, 0.0, np.radians(10.0), 0.5, -0.25, 0.125]))
    dR, dt = pose_error(quarter.T_odom_sensor, expected)
    assert dR < 1e-9 and dt < 1e-12
    exact = buf.lookup(1100 * MS)
    assert np.array_equal(exact.T_odom_sensor, T1)


def test_lookup_pending_tolerance_gap_and_no_odom():
    buf = _buffer()
    buf.add(1000 * MS, np.eye(4))
    buf.add(2000 * MS, exp_se3(np.array([0, 0, 0, 1.0, 0, 0])))  # a 1 s gap > max_gap 0.3 s
    assert buf.lookup(2050 * MS).status == "pending"
    assert buf.lookup(2010 * MS, final=True).status == "ok"      # nearest within 20 ms at the end
    assert buf.lookup(2050 * MS, final=True).status == "no_odom"
    assert buf.lookup(1500 * MS).status == "odom_gap"
    near_gap = buf.lookup(1015 * MS)                              # across the gap but within tolerance
    assert near_gap.status == "ok" and np.array_equal(near_gap.T_odom_sensor, np.eye(4))
    assert buf.lookup(900 * MS).status == "no_odom"
    assert not buf.add(1500 * MS, np.eye(4)), "an older pose must not be stored"


def test_history_is_bounded_by_age():
    buf = _buffer(history_ns=1000 * MS)
    for i in range(100):
        buf.add(i * 100 * MS, np.eye(4))
    assert len(buf) <= 12
    assert buf.lookup(0, final=True).status == "no_odom"


def test_keyframe_selector_thresholds():
    sel = KeyframeSelector(KeyframeConfig(min_translation_m=1.0, min_rotation_deg=15.0, max_interval_s=5.0))
    assert sel.is_keyframe(0, np.eye(4))
    sel.accept(0, np.eye(4))
    assert not sel.is_keyframe(100 * MS, exp_se3(np.array([0, 0, 0, 0.9, 0, 0])))
    assert sel.is_keyframe(100 * MS, exp_se3(np.array([0, 0, 0, 1.0, 0, 0])))
    assert not sel.is_keyframe(100 * MS, exp_se3(np.array([0, 0, np.radians(14.0), 0, 0, 0])))
    assert sel.is_keyframe(100 * MS, exp_se3(np.array([0, 0, np.radians(16.0), 0, 0, 0])))
    assert sel.is_keyframe(5000 * MS, np.eye(4))


def test_sliding_window_size_stride_and_flush():
    win = SlidingWindow(WindowConfig(size=4, stride=2))
    due = []
    for i in range(9):
        kf = Keyframe(i, np.zeros((1, 3), np.float32), np.eye(4), np.eye(4))
        out = win.push(kf)
        if out is not None:
            due.append([k.stamp_ns for k in out])
            for k in out:
                k.refined = True
    assert due == [[0, 1, 2, 3], [2, 3, 4, 5], [4, 5, 6, 7]]
    last = win.flush()
    assert [k.stamp_ns for k in last] == [5, 6, 7, 8]
    assert win.flush() is None


def test_voxel_downsample_matches_a_naive_reference():
    rng = np.random.default_rng(3)
    points = rng.uniform(-2, 2, size=(3000, 3)).astype(np.float32)
    fast = voxel_downsample(points, 0.5)
    groups: dict[tuple[int, int, int], list[np.ndarray]] = {}
    for p in points.astype(np.float64):
        groups.setdefault(tuple(np.floor(p / 0.5).astype(int)), []).append(p)
    naive = np.array([np.mean(v, axis=0) for _, v in sorted(groups.items())])
    assert len(fast) == len(naive)
    order = np.lexsort(fast.T[::-1])
    naive_order = np.lexsort(naive.T[::-1])
    np.testing.assert_allclose(fast[order], naive[naive_order], atol=1e-6)
    assert len(even_subsample(points, 100)) == 100


def test_voxel_map_fuses_by_mean_and_stays_bounded():
    vmap = VoxelMap(voxel_size_m=1.0, max_voxels=1000)
    vmap.insert(np.array([[0.2, 0.2, 0.2]], np.float32))
    vmap.insert(np.array([[0.4, 0.6, 0.8], [5.5, 5.5, 5.5]], np.float32))
    pts = vmap.points()
    assert len(vmap) == 2
    np.testing.assert_allclose(pts[0], [0.3, 0.4, 0.5], atol=1e-6)
    assert vmap.counts().tolist() == [2, 1]
    for i in range(30):  # 30 insertions of 100 new voxels each: evicts the oldest
        vmap.insert(np.stack([np.arange(100) + 0.5, np.full(100, 10.5 + i), np.full(100, 0.5)], axis=1))
    assert len(vmap) == 1000
    assert vmap.evicted == 2 + 30 * 100 - 1000
    assert vmap.points()[:, 1].min() >= 10.5 + 20, "the most recently updated voxels are kept"


@pytest.mark.parametrize("value", [1e7, -1e7])
def test_points_outside_the_key_range_are_ignored(value):
    vmap = VoxelMap(voxel_size_m=0.01, max_voxels=1000)
    vmap.insert(np.array([[value, 0, 0], [0.005, 0.005, 0.005]], np.float32))
    assert len(vmap) == 1
