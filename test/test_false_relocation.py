"""A registration that slides is not a jump of the input. In a corridor the scan says little
about where along the axis a keyframe is, and a step registration of a white-noise input
(5 cm / 0.5 deg) once slid 0.57 m there, 38 spreads off the steps before: the refiner took that
for a jump of the input and re-localised the keyframe, which then stayed 0.38 m off (train
corridor#2 gt+noise: ATE 0.089 -> 0.091 m). The input was on its own motion there: a jump of an
odometry stack is a jump of its own motion (``RefinerCore._input_left_its_motion``)."""
from __future__ import annotations

import numpy as np
from pipeline_scene import refine_sim_capture

from dsmnet_ros.eval import suite
from dsmnet_ros.geometry.se3 import exp_se3


def _moved(T: np.ndarray, x: float = 0.0, y: float = 0.0, yaw_deg: float = 0.0) -> np.ndarray:
    return exp_se3(np.array([0.0, 0.0, np.radians(yaw_deg), x, y, 0.0])) @ T


def test_left_the_motion_tells_a_jump_of_the_input_from_a_sliding_registration():
    from dsmnet_ros.pipeline.core import _left_the_motion

    predicted = exp_se3(np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0]))
    # the input jumped 0.5 m sideways; the registration found the keyframe where the motion goes
    assert _left_the_motion(predicted, _moved(predicted, y=0.5), _moved(predicted, x=0.03))
    # the input is on its motion (8 cm of noise); the registration slid 0.57 m along the axis
    assert not _left_the_motion(predicted, _moved(predicted, x=0.05, y=0.06), _moved(predicted, x=-0.52))
    # by rotation alone where the two are within 10 cm: a 3 deg yaw jump of the input ...
    assert _left_the_motion(predicted, _moved(predicted, yaw_deg=3.0), _moved(predicted, yaw_deg=0.2))
    # ... and a registration turned 3 deg off an input on its motion
    assert not _left_the_motion(predicted, _moved(predicted, yaw_deg=0.3), _moved(predicted, yaw_deg=-2.7))
    # within 10 cm and 1 deg of each other: nothing to tell them apart by
    assert _left_the_motion(predicted, _moved(predicted, x=0.04), _moved(predicted, x=-0.04))


def test_a_white_noise_input_in_the_corridor_is_not_re_localised():
    from dsmnet_ros.eval.metrics import ate_rmse
    capture, _ = suite.simulate_scene("corridor", 2, "train", "gt+noise")
    r = refine_sim_capture(capture, "corridor")
    events = r.relocate_events
    assert any("on its own motion" in text and "not re-localised" in text for text in events), events
    assert r.session.counters().relocations == 0, events
    # never harm, both halves (before: ATE 0.0888 -> 0.0913 m, F 0.549 -> 0.685; now 0.083 m, 0.733)
    ate_in, ate_out = ate_rmse(r.T_in, r.T_gt), ate_rmse(r.T_out, r.T_gt)
    assert ate_out <= 0.97 * ate_in, (ate_in, ate_out)
    f_in, f_out = r.raw_fscore(capture, "corridor")
    assert f_out >= f_in + 0.1, (f_in, f_out)
    # no keyframe left far off (the false re-localisation left one 0.38 m off)
    assert np.linalg.norm(r.T_out[:, :3, 3] - r.T_gt[:, :3, 3], axis=1).max() < 0.2
