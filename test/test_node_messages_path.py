"""nodes.messages.PathCache: the same nav_msgs/Path as path_message, reusing unchanged poses."""
from __future__ import annotations

import numpy as np
from nav_msgs.msg import Path

from dsmnet_ros.geometry.se3 import exp_se3
from dsmnet_ros.nodes import messages


def test_path_cache_equals_a_fresh_path_and_reuses_unchanged_poses():
    rng = np.random.default_rng(1)
    poses = np.stack([exp_se3(rng.normal(0, 1, 6)) for _ in range(50)])
    stamps = 10**18 + np.arange(50, dtype=np.int64) * 100_000_000
    cache = messages.PathCache()
    first = cache.message(Path, "map", int(stamps[-1]), stamps, poses)
    assert first == messages.path_message(Path, "map", int(stamps[-1]), stamps, poses)
    moved = poses.copy()
    moved[-3:, :3, 3] += 0.01  # a window moved its last three keyframes
    second = cache.message(Path, "map", int(stamps[-1]), stamps, moved)
    assert second == messages.path_message(Path, "map", int(stamps[-1]), stamps, moved)
    assert all(a is b for a, b in zip(first.poses[:47], second.poses[:47]))  # reused
    assert all(a is not b for a, b in zip(first.poses[47:], second.poses[47:]))
    # a longer path, then a reset (shorter, other stamps) and another frame id
    longer_stamps, longer = np.r_[stamps, stamps[-1] + 100_000_000], np.r_[moved, poses[:1]]
    assert cache.message(Path, "map", 7, longer_stamps, longer) == messages.path_message(
        Path, "map", 7, longer_stamps, longer)
    assert cache.message(Path, "odom", 7, stamps[:5] + 1, poses[:5]) == messages.path_message(
        Path, "odom", 7, stamps[:5] + 1, poses[:5])
