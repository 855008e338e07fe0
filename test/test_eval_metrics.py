"""Metrics against hand-computed cases (dsmnet_ros.eval.metrics)."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dsmnet_ros.errors import DsmnetError
from dsmnet_ros.eval import metrics
from dsmnet_ros.geometry.se3 import make_T


def test_fscore_hand_computed():
    gt = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], dtype=float)
    # two predictions on gt points, one 0.05 off, one 0.5 off (outside tau = 0.1)
    pred = np.array([[0, 0, 0], [1, 0, 0], [0, 1.05, 0], [1.5, 1, 0]], dtype=float)
    res = metrics.fscore(pred, gt, tau=0.1)
    assert res.precision == pytest.approx(3 / 4)
    # gt (1,1,0) is 0.5 from (1.5,1,0) and 1.0 from (1,0,0): unmatched; others matched
    assert res.recall == pytest.approx(3 / 4)
    assert res.fscore == pytest.approx(0.75)
    assert res.tau == 0.1


def test_fscore_default_tau_is_one_percent_of_gt_diagonal():
    gt = np.array([[0, 0, 0], [3, 4, 0], [0, 4, 12]], dtype=float)  # bbox 3 x 4 x 12, diag 13
    res = metrics.fscore(gt + [0.12, 0, 0], gt)
    assert res.tau == pytest.approx(0.13)
    assert res.fscore == pytest.approx(1.0)
    res_far = metrics.fscore(gt + [0.14, 0, 0], gt)
    assert res_far.precision == 0.0 and res_far.recall == 0.0 and res_far.fscore == 0.0


def test_fscore_asymmetric_precision_recall():
    gt = np.array([[0, 0, 0], [10, 0, 0]], dtype=float)
    pred = np.array([[0, 0, 0]], dtype=float)
    res = metrics.fscore(pred, gt, tau=0.5)
    assert res.precision == 1.0 and res.recall == 0.5
    assert res.fscore == pytest.approx(2 * 1.0 * 0.5 / 1.5)


def test_chamfer_hand_computed():
    gt = np.array([[0, 0, 0], [2, 0, 0]], dtype=float)
    pred = np.array([[0, 0.1, 0], [2, 0, 0.3], [2, 0, -0.2]], dtype=float)
    # pred->gt: 0.1, 0.3, 0.2 ; gt->pred: 0.1, 0.2
    cd = metrics.chamfer(pred, gt)
    assert cd.pred_to_gt == pytest.approx(0.2)
    assert cd.gt_to_pred == pytest.approx(0.15)
    assert cd.l1 == pytest.approx(0.35)
    assert cd.l2 == pytest.approx((0.01 + 0.09 + 0.04) / 3 + (0.01 + 0.04) / 2)
    assert metrics.chamfer_l2(pred, gt) == pytest.approx(cd.l2)
    assert metrics.chamfer_l1(pred, gt) == pytest.approx(cd.l1)
    assert metrics.chamfer_l2(gt, gt) == 0.0


def test_surface_metrics_matches_parts():
    rng = np.random.default_rng(3)
    gt = rng.uniform(-1, 1, size=(500, 3))
    pred = gt[:400] + rng.normal(scale=0.01, size=(400, 3))
    sm = metrics.surface_metrics(pred, gt)
    fs = metrics.fscore(pred, gt)
    assert sm.fscore == pytest.approx(fs.fscore) and sm.tau == pytest.approx(fs.tau)
    assert sm.cd_l1_mm == pytest.approx(1000 * metrics.chamfer_l1(pred, gt))
    assert sm.cd_l2 == pytest.approx(metrics.chamfer_l2(pred, gt))


def test_pose_errors_hand_computed():
    R = Rotation.from_euler("z", 10, degrees=True).as_matrix()
    T_gt = np.stack([np.eye(4), make_T(translation=[1, 0, 0])])
    T_est = np.stack([make_T(R, [0, 0, 0]), make_T(translation=[1, 0.3, 0.4])])
    pe = metrics.pose_errors(T_est, T_gt)
    np.testing.assert_allclose(pe.E_R_deg, [10.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(pe.E_t_m, [0.0, 0.5], atol=1e-12)
    assert pe.mean_E_R_deg == pytest.approx(5.0)
    assert pe.mean_E_t_m == pytest.approx(0.25)


def test_ate_rmse_no_alignment():
    T_gt = np.stack([make_T(translation=[k, 0, 0]) for k in range(3)])
    # a constant 1 m offset is NOT aligned away
    T_est = np.stack([make_T(translation=[k, 1, 0]) for k in range(3)])
    assert metrics.ate_rmse(T_est, T_gt) == pytest.approx(1.0)
    T_est2 = T_gt.copy()
    T_est2[2, :3, 3] += [0, 0, 3]
    assert metrics.ate_rmse(T_est2, T_gt) == pytest.approx(math.sqrt(9 / 3))


def test_rpe_ignores_constant_offset_and_sees_drift():
    T_gt = np.stack([make_T(translation=[k, 0, 0]) for k in range(5)])
    offset = make_T(Rotation.from_euler("z", 30, degrees=True).as_matrix(), [5, 5, 5])
    T_est = offset @ T_gt
    r = metrics.rpe(T_est, T_gt, delta=1)
    assert r.trans_rmse_m == pytest.approx(0.0, abs=1e-9)
    assert r.rot_mean_deg == pytest.approx(0.0, abs=1e-6)
    assert r.n_pairs == 4
    # steps of 1.1 m instead of 1 m: each relative motion is 0.1 m off, and 0.2 m at delta 2
    T_drift = np.stack([make_T(translation=[1.1 * k, 0, 0]) for k in range(5)])
    assert metrics.rpe(T_drift, T_gt, delta=1).trans_rmse_m == pytest.approx(0.1)
    assert metrics.rpe(T_drift, T_gt, delta=2).trans_rmse_m == pytest.approx(0.2)
    # a 2 degree yaw added between each frame
    T_rot = np.stack([make_T(Rotation.from_euler("z", 2 * k, degrees=True).as_matrix()) for k in range(5)])
    T_still = np.stack([np.eye(4)] * 5)
    assert metrics.rpe(T_rot, T_still, delta=1).rot_mean_deg == pytest.approx(2.0)


@pytest.mark.parametrize("call", [
    lambda: metrics.fscore(np.zeros((0, 3)), np.zeros((3, 3))),
    lambda: metrics.fscore(np.zeros((3, 2)), np.zeros((3, 3))),
    lambda: metrics.fscore(np.zeros((3, 3)), np.ones((3, 3)), tau=-1.0),
    lambda: metrics.chamfer(np.full((2, 3), np.nan), np.zeros((3, 3))),
    lambda: metrics.ate_rmse(np.stack([np.eye(4)] * 2), np.stack([np.eye(4)] * 3)),
    lambda: metrics.rpe(np.stack([np.eye(4)] * 3), np.stack([np.eye(4)] * 3), delta=3),
])
def test_bad_inputs_raise_typed_errors(call):
    with pytest.raises(DsmnetError):
        call()


def test_error_message_names_the_field():
    with pytest.raises(metrics.MetricError, match="pred must be"):
        metrics.fscore(np.zeros((4,)), np.zeros((3, 3)))
