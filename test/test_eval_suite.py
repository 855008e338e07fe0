"""The pose-graph scenario suite: one case scored end to end, and the never-harm verdicts."""
from __future__ import annotations

import numpy as np
from pipeline_scene import make_loop_capture, room_points

from dsmnet_ros.eval import suite
from dsmnet_ros.eval.benchmark import EvalCapture


def _room_case() -> EvalCapture:
    cap = make_loop_capture(60)
    return EvalCapture(name="room-lap", stamps_ns=cap.stamps_ns, points_sensor=cap.clouds_sensor,
                       T_world_sensor_odom=cap.T_odom_sensor, T_world_sensor_gt=cap.T_world_sensor_gt,
                       gt_points=room_points(0).astype(np.float32))


def test_a_case_is_scored_through_the_core_and_the_graph_helps():
    row = suite.run_case(_room_case(), "loop", "gicp", seed=0, odometry="synthetic",
                         overrides={"keyframes.min_translation_m": 0.3})
    assert row.status == "ok" and row.keyframes > 10
    assert row.ate_out_m < 0.5 * row.ate_in_m, suite.format_row(row)
    assert row.f_raw_out > row.f_raw_in, suite.format_row(row)
    assert np.isfinite(row.end_to_start_in_m) and row.end_to_start_out_m < row.end_to_start_in_m
    passthrough = suite.run_case(_room_case(), "loop", "passthrough", seed=0, odometry="synthetic",
                                 overrides={"keyframes.min_translation_m": 0.3})
    assert abs(passthrough.ate_out_m - passthrough.ate_in_m) < 1e-9 and passthrough.loops == 0


def test_verdicts_flag_harm_and_measure_the_gain():
    good = suite.SuiteRow("a", "loop", "gt+drift", "gicp", 0, ate_in_m=1.0, ate_out_m=0.2,
                          f_raw_in=0.3, f_raw_out=0.6, end_to_start_in_m=2.0, end_to_start_out_m=0.1)
    harmful = suite.SuiteRow("b", "corridor", "gt+noise", "gicp", 0, ate_in_m=0.1, ate_out_m=0.103,
                             f_raw_in=0.5, f_raw_out=0.5)
    blurred = suite.SuiteRow("c", "object", "kiss", "gicp", 0, ate_in_m=0.5, ate_out_m=0.5,
                             f_raw_in=0.5, f_raw_out=0.48)
    # a good input (gt+small) is never-harm checked but left out of the drift gain
    small = suite.SuiteRow("d", "street", "gt+small", "gicp", 0, ate_in_m=0.017, ate_out_m=0.02,
                           f_raw_in=0.9, f_raw_out=0.9)
    # an input that failed once (a jump) has its own gain, out of the drift gain
    jumped = suite.SuiteRow("e", "street", "gt+jump", "gicp", 0, ate_in_m=2.0, ate_out_m=0.1,
                            f_raw_in=0.5, f_raw_out=0.8)
    v = suite.verdicts([good, harmful, blurred, small, jumped], "gicp")
    assert v["harmed"] == ["b", "c", "d"]
    assert abs(v["drift_gain"] - (1 - 0.7 / 1.5)) < 1e-12
    assert abs(v["failure_gain"] - 0.95) < 1e-12
    assert abs(v["loop_gain"] - 0.95) < 1e-12
    text = suite.suite_markdown([good, harmful, blurred], "dsmnet benchmark --suite train")
    assert "harmed (ATE > 1.02x input or raw F down > 0.01): b, c" in text
