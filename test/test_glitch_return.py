"""A glitch of the input in a corridor: one frame in 50 is 0.5 m / 5 deg off, then the input is
right again. The corridor's axis leaves the scan unable to say where along it a keyframe is, so
the return from a glitch must be recognised from the motion and the odometry itself
(``RefinerCore._relocate_return``, ``_relocate_past_glitch``, ``_odometry_glitch``), and the
glitch's own input dropped (``PoseGraph.drop_input``). Before that, the return kept the glitch's
offset for the rest of the walk (train corridor#1 1.7 m, #3 0.5 m; ATE 0.37 -> 0.63 / 1.09 m)."""
from __future__ import annotations

import numpy as np
import pytest
from pipeline_scene import refine_sim_capture

from dsmnet_ros.eval import suite
from dsmnet_ros.geometry.se3 import exp_se3, invert
from dsmnet_ros.odometry.drift import PoseNoiseModel, noisy_poses


def glitched(capture, seed: int):
    T = noisy_poses(capture.T_world_sensor_gt, seed=seed + 77, model=PoseNoiseModel(0.01, 0.1))
    glitches = list(range(25, len(T), 50))
    for k in glitches:
        T[k] = exp_se3(np.array([0.0, 0.0, np.radians(5.0), 0.5, -0.3, 0.1])) @ T[k]
    capture.T_world_sensor_odom = T
    return capture, glitches


@pytest.mark.parametrize("seed", [1, 3])  # 1: a return inside the glitch's window; 3: along the axis
def test_the_keyframes_after_a_corridor_glitch_come_back_to_the_input(seed):
    capture, _ = suite.simulate_scene("corridor", seed, "train", "gt")
    capture, glitches = glitched(capture, seed)
    r = refine_sim_capture(capture, "corridor")
    events = r.relocate_events
    assert any("came back from a glitch" in text for text in events), events
    # seed 1: the glitch at frame 25 moved along the axis only, seen from the odometry alone
    assert r.session.counters().glitches_dropped >= 2, events
    frame, T_out, gt, prior = r.frame, r.T_out, r.T_gt, r.T_in
    err_out = np.linalg.norm(T_out[:, :3, 3] - gt[:, :3, 3], axis=1)
    err_in = np.linalg.norm(prior[:, :3, 3] - gt[:, :3, 3], axis=1)
    # every keyframe that is not a glitch: the input is within about 3 cm there, and the refined
    # pose must stay near it (before the fix: 0.5-1.8 m for every keyframe after a glitch)
    clean = ~np.isin(frame, glitches)
    assert err_in[clean].max() < 0.1
    assert err_out[clean].max() < 0.1, (frame[clean][np.argmax(err_out[clean])], err_out[clean].max())
    # the glitches themselves (0.6-1.7 m off) are held by the motion across them and their scans
    assert err_out[~clean].max() < 0.15, err_out[~clean]
    ate_in, ate_out = np.sqrt(np.mean(err_in ** 2)), np.sqrt(np.mean(err_out ** 2))
    assert ate_out < 0.25 * ate_in, (ate_out, ate_in)


def _straight(n: int, step_m: float = 0.5) -> np.ndarray:
    return np.array([exp_se3(np.array([0.0, 0.0, 0.0, step_m * k, 0.0, 0.0])) for k in range(n)])


def test_came_back_follows_the_prediction_and_refuses_what_it_cannot_tell():
    from dsmnet_ros.pipeline.core import _came_back

    gt = _straight(3)
    T_cv = gt[2]
    glitched = exp_se3(np.array([0.0, 0.0, 0.0, 0.0, 0.6, 0.0])) @ gt[2]  # 0.6 m to the side
    assert _came_back(T_cv, gt[2], glitched)      # the prediction sits at the return
    assert not _came_back(T_cv, glitched, gt[2])  # ... not at the glitch
    # the two hypotheses 5 cm / 0.5 deg apart: the prediction's own error would decide
    near = exp_se3(np.array([0.0, 0.0, np.radians(0.5), 0.0, 0.05, 0.0])) @ gt[2]
    assert not _came_back(T_cv, gt[2], near)
    # a prediction half-way between the two is not a return either
    half = exp_se3(np.array([0.0, 0.0, 0.0, 0.0, 0.3, 0.0])) @ gt[2]
    assert not _came_back(half, gt[2], glitched)
    # by rotation alone (a 5 deg yaw glitch about the sensor)
    turned = gt[2] @ exp_se3(np.array([0.0, 0.0, np.radians(5.0), 0.0, 0.0, 0.0]))
    assert _came_back(T_cv, gt[2], turned) and not _came_back(T_cv, turned, gt[2])


def test_drop_input_and_bridge_odometry_take_a_glitch_out_of_the_graph():
    """Odometry-only graph along a line, keyframe 5's input 0.5 m to the side: with its input
    dropped and keyframe 6's odometry bridged from 4, keyframe 5 sits on the motion across it
    and 6..9 are where their input says, not carried off by the step out of the glitch."""
    from dsmnet_ros.config import GraphConfig
    from dsmnet_ros.pipeline.graph import PoseGraph, odometry_sigmas

    gt = _straight(10)
    odom = gt.copy()
    odom[5] = exp_se3(np.array([0.0, 0.0, 0.0, 0.0, 0.5, 0.0])) @ odom[5]
    config = GraphConfig()
    graph = PoseGraph(config)
    for T in odom:
        graph.add_keyframe(T)
    graph.update()
    before = graph.estimates()
    assert np.linalg.norm(before[5][:3, 3] - gt[5][:3, 3]) > 0.3  # the glitch is in the graph
    graph.bridge_odometry(4, 6)
    across = invert(graph.estimate(4)) @ graph.estimate(6)
    half = exp_se3(0.5 * np.array([0.0, 0.0, 0.0, *across[:3, 3]]))
    graph.drop_input(5, 4, half, 3.0 * odometry_sigmas(across, config))
    after = graph.estimates()
    assert graph.dropped == {5}
    assert np.linalg.norm(after[5][:3, 3] - gt[5][:3, 3]) < 0.02, after[5][:3, 3]
    for k in range(6, 10):
        assert np.linalg.norm(after[k][:3, 3] - gt[k][:3, 3]) < 0.02, (k, after[k][:3, 3])


def test_a_yaw_glitch_about_the_sensor_is_dropped_where_the_vehicle_accelerates():
    """A good input (1 cm / 0.1 deg) whose frame 25, 75, ... is turned 3 deg about the sensor,
    then right again. Two keyframes out, the input's own constant-velocity prediction is 10-15 cm
    off while the car accelerates, so a return judged by translation too was missed, the return
    was taken for a jump, and the rest of the drive sat on a segment of its own (train street#2:
    ATE 0.018 -> 0.040 m; loop#2 0.018 -> 0.109 m). "Back" now allows a tenth of the input's
    path over the two steps more (``RefinerCore._input_out_and_back``)."""
    from dsmnet_ros.eval.metrics import ate_rmse

    capture, _ = suite.simulate_scene("street", 2, "train", "gt")
    T = noisy_poses(capture.T_world_sensor_gt, seed=2 + 77, model=PoseNoiseModel(0.01, 0.1))
    for k in range(25, len(T), 50):
        T[k] = T[k] @ exp_se3(np.array([0.0, 0.0, np.radians(3.0), 0.0, 0.0, 0.0]))
    capture.T_world_sensor_odom = T
    r = refine_sim_capture(capture, "street")
    assert any("a glitch of the input" in text for text in r.relocate_events), r.relocate_events
    assert r.session.counters().glitches_dropped >= 1, r.relocate_events
    ate_in, ate_out = ate_rmse(r.T_in, r.T_gt), ate_rmse(r.T_out, r.T_gt)
    assert ate_out <= 0.9 * ate_in, (ate_in, ate_out)  # now 0.0182 -> 0.0125 m
    f_in, f_out = r.raw_fscore(capture, "street")
    assert f_out >= f_in - 0.005, (f_in, f_out)
