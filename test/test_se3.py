"""SE(3) helpers against hand-computed cases (metres and degrees)."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dsmnet_ros.geometry.se3 import PoseError, exp_se3, interpolate, invert, orthonormalize, pose_error, quat_to_R


def test_orthonormalize_restores_so3_and_keeps_translation():
    T = exp_se3(np.array([0.1, -0.2, 0.3, 1.0, 2.0, 3.0]))
    drifted = T.copy()
    drifted[:3, :3] += 1e-4 * np.arange(9).reshape(3, 3)
    fixed = orthonormalize(drifted)
    R = fixed[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_array_equal(fixed[:3, 3], [1.0, 2.0, 3.0])
    assert pose_error(fixed, T)[0] < 0.05


def test_invert_and_pose_error():
    T = exp_se3(np.array([0.0, 0.0, np.radians(30.0), 1.0, 0.0, 0.0]))
    np.testing.assert_allclose(invert(T) @ T, np.eye(4), atol=1e-12)
    E_R, E_t = pose_error(T, np.eye(4))
    assert E_R == pytest.approx(30.0) and E_t == pytest.approx(1.0)


def test_interpolate_midpoint_is_half_rotation_and_half_translation():
    T0 = np.eye(4)
    T1 = exp_se3(np.array([0.0, 0.0, np.radians(40.0), 2.0, 0.0, 0.0]))
    mid = interpolate(np.array([0, 100]), np.stack([T0, T1]), np.array([50]))[0]
    assert Rotation.from_matrix(mid[:3, :3]).magnitude() == pytest.approx(np.radians(20.0))
    np.testing.assert_allclose(mid[:3, 3], [1.0, 0.0, 0.0])
    with pytest.raises(PoseError, match="outside"):
        interpolate(np.array([0, 100]), np.stack([T0, T1]), np.array([150]))


def test_zero_and_non_finite_quaternions_are_refused():
    np.testing.assert_allclose(quat_to_R([0, 0, 0, 2.0]), np.eye(3))
    for bad in ([0, 0, 0, 0], [np.nan, 0, 0, 1]):
        with pytest.raises(PoseError, match="zero or non-finite"):
            quat_to_R(bad)


def test_batched_se3_log_matches_gtsam_from_zero_to_half_a_turn():
    import gtsam

    from dsmnet_ros.geometry.se3 import exp_se3, log_se3_batch

    rng = np.random.default_rng(3)
    xis = []
    for angle in (0.0, 1e-9, 1e-5, 1e-3, 0.1, 1.0, 2.5, 3.1, np.pi - 1e-4, np.pi):
        axis = rng.normal(size=3)
        xis.append(np.r_[angle * axis / np.linalg.norm(axis), rng.normal(size=3) * 5.0])
    T = np.stack([exp_se3(xi) for xi in xis])
    expected = np.stack([np.asarray(gtsam.Pose3.Logmap(gtsam.Pose3(gtsam.Rot3(t[:3, :3]), t[:3, 3].copy())))
                         .reshape(6) for t in T])
    got = log_se3_batch(T)
    np.testing.assert_allclose(got[:-2], expected[:-2], atol=1e-12)
    # at pi the sign of the axis is a convention: the same rotation either way
    for g, e in zip(got[-2:], expected[-2:]):
        np.testing.assert_allclose(exp_se3(np.r_[g[:3], 0, 0, 0])[:3, :3], exp_se3(np.r_[e[:3], 0, 0, 0])[:3, :3],
                                   atol=1e-9)
