"""pipeline.keyframe_map: keyframe clouds beyond the resident ones come back from the spill file
bit for bit, and the map equals one built with every cloud in memory."""
from __future__ import annotations

import numpy as np

from dsmnet_ros.geometry.se3 import exp_se3
from dsmnet_ros.pipeline import keyframe_map
from dsmnet_ros.pipeline.keyframe_map import KeyframeMap


def _clouds(rng: np.random.Generator, n: int) -> list[np.ndarray]:
    return [rng.uniform(-20, 20, (int(rng.integers(500, 2000)), 3)).astype(np.float32) for _ in range(n)]


def test_spilled_clouds_read_back_exactly_and_the_map_is_unchanged(monkeypatch):
    rng = np.random.default_rng(0)
    clouds = _clouds(rng, 30)
    poses = np.stack([exp_se3(rng.normal(0, 0.5, 6)) for _ in range(30)])
    moved = poses.copy()
    moved[::3, :3, 3] += 0.5  # a loop closure moves every third keyframe

    def build(resident: int) -> KeyframeMap:
        monkeypatch.setattr(keyframe_map, "RESIDENT_KEYFRAMES", resident)
        kmap = KeyframeMap(0.2, 100_000, refuse_translation_m=0.02, refuse_rotation_deg=0.2)
        for c in clouds:
            kmap.add_keyframe(c)
        kmap.update(poses)
        kmap.update(moved)
        return kmap

    spilled, resident = build(4), build(1000)
    for i in range(30):
        assert np.array_equal(spilled.cloud(i), resident.cloud(i))
    assert spilled.refused == resident.refused == 10
    assert np.array_equal(spilled.points(), resident.points())
    assert np.array_equal(spilled.counts(), resident.counts())
    version = spilled.version
    spilled.update(moved)  # nothing moved: the voxels and the version stay
    assert spilled.version == version
    spilled.clear()
    assert spilled.keyframes == 0 and len(spilled) == 0 and spilled.version > version
