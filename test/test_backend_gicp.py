"""The gicp backend's prepared clouds: each keyframe downsampled and given its covariances once,
the cache bounded by the window, and the registrations as good as small_gicp's own preparation."""
from __future__ import annotations

import numpy as np
from pipeline_scene import make_capture

from dsmnet_ros.geometry import gicp_prep
from dsmnet_ros.geometry.se3 import exp_se3, pose_error
from dsmnet_ros.pipeline.backend import Window, make_backend


def _windows(cap, K: int = 5, stride: int = 2, seed: int = 0):
    """Sliding windows over the capture: the first keyframes at the truth (as refined), the new
    ones perturbed by 3 cm / 0.5 deg (what the backend corrects)."""
    rng = np.random.default_rng(seed)
    for start in range(0, len(cap.stamps_ns) - K + 1, stride):
        idx = np.arange(start, start + K)
        n_fixed = 0 if start == 0 else K - stride
        priors = cap.T_world_sensor_gt[idx].copy()
        for k in range(max(n_fixed, 1), K):
            xi = np.r_[rng.normal(0.0, np.radians(0.5), 3), rng.normal(0.0, 0.03, 3)]
            priors[k] = priors[k] @ exp_se3(xi)
        yield idx, Window(stamps_ns=cap.stamps_ns[idx], points_sensor=[cap.clouds_sensor[i] for i in idx],
                          T_world_sensor=priors, index=start // stride, n_fixed=n_fixed)


def test_each_keyframe_is_prepared_once_and_only_the_window_is_kept(monkeypatch):
    cap = make_capture(15)
    backend = make_backend("gicp", {"downsampling_m": 0.05})
    prepared = []
    original = gicp_prep.prepare

    def counting(points, downsampling_m):
        prepared.append(len(points))
        return original(points, downsampling_m)

    monkeypatch.setattr(gicp_prep, "prepare", counting)
    n_windows = 0
    for idx, window in _windows(cap):
        before = len(prepared)
        backend.refine(window)
        new = len(idx) if window.n_fixed == 0 else len(idx) - window.n_fixed
        targets = len(idx) - max(window.n_fixed, 1)
        # the new keyframes as sources, plus one target per registration
        assert len(prepared) - before == new + targets, (window.index, len(prepared) - before)
        assert len(backend._prepared) == len(idx)  # the keyframes that left the window are dropped
        n_windows += 1
    assert n_windows == 6
    backend.reset()
    assert not backend._prepared


def test_prepared_registration_corrects_as_small_gicps_own_preparation_does():
    cap = make_capture(15)
    cached = make_backend("gicp", {"downsampling_m": 0.05})
    errors = {"prepared": [], "small_gicp": [], "prior": []}
    for idx, window in _windows(cap, seed=1):
        refined = cached.refine(window).T_world_sensor
        # the same registrations through small_gicp's numpy overload (it prepares on every call)
        plain = window.T_world_sensor.copy()
        T_correction = np.eye(4)
        for k in range(max(window.n_fixed, 1), len(window)):
            init = T_correction @ window.T_world_sensor[k]
            result = cached._align(window, [], plain, k, init)
            plain[k] = np.array(result.T_target_source)
            T_correction = plain[k] @ np.linalg.inv(window.T_world_sensor[k])
        for k in range(max(window.n_fixed, 1), len(window)):
            gt = cap.T_world_sensor_gt[idx[k]]
            errors["prepared"].append(pose_error(refined[k], gt))
            errors["small_gicp"].append(pose_error(plain[k], gt))
            errors["prior"].append(pose_error(window.T_world_sensor[k], gt))
    med = {name: np.median(np.array(e), axis=0) for name, e in errors.items()}  # (deg, m)
    assert med["prior"][1] > 0.03 and med["prior"][0] > 0.5
    assert med["prepared"][1] < 0.2 * med["prior"][1] and med["prepared"][0] < 0.3 * med["prior"][0], med
    assert med["prepared"][1] <= med["small_gicp"][1] + 0.002, med
    assert med["prepared"][0] <= med["small_gicp"][0] + 0.05, med
