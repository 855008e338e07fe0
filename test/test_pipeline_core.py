"""RefinerCore end to end on synthetic captures: accuracy, determinism, robustness, resets."""
from __future__ import annotations

import numpy as np
import pytest
from pipeline_scene import ate_m, make_capture

from dsmnet_ros.config import RefinerConfig
from dsmnet_ros.geometry.se3 import transform_points
from dsmnet_ros.pipeline.backend import Backend, Window, WindowResult
from dsmnet_ros.pipeline.backends.passthrough import PassthroughOptions
from dsmnet_ros.pipeline.core import RefinerCore


def _config(backend: str = "gicp", **flat) -> RefinerConfig:
    config = RefinerConfig()
    config.backend.name = backend
    config.keyframes.min_translation_m = 0.3
    for key, value in flat.items():
        section, name = key.split("__")
        setattr(getattr(config, section), name, value)
    return config.validate()


def _feed(core: RefinerCore, cap, *, odom_first: bool = True, frame: str = "sensor") -> list:
    outputs = []
    for i in range(len(cap.stamps_ns)):
        cloud = cap.clouds_sensor[i]
        if frame == "odom":
            cloud = transform_points(cap.T_odom_sensor[i], cloud.astype(np.float64)).astype(np.float32)
        steps = [lambda i=i: core.add_odometry(cap.stamps_ns[i], cap.T_odom_sensor[i]),
                 lambda i=i, cloud=cloud: core.add_cloud(cap.stamps_ns[i], cloud, frame=frame)]
        for step in steps if odom_first else steps[::-1]:
            outputs += step()
    return outputs + core.flush()


@pytest.fixture(scope="module")
def capture():
    return make_capture(40)


def test_gicp_refinement_beats_drifting_odometry(capture):
    core = RefinerCore(_config("gicp"))
    outputs = _feed(core, capture)
    stamps, T_map_sensor = core.trajectory()
    idx = np.searchsorted(capture.stamps_ns, stamps)
    assert np.array_equal(capture.stamps_ns[idx], stamps)
    ate_refined = ate_m(T_map_sensor, capture.T_world_sensor_gt[idx])
    ate_odom = ate_m(capture.T_odom_sensor[idx], capture.T_world_sensor_gt[idx])
    assert ate_odom > 0.05, "the synthetic odometry should drift"
    assert ate_refined < 0.3 * ate_odom, (ate_refined, ate_odom)
    c = core.counters
    assert c.frames_in == 40 and c.keyframes == len(stamps) and c.windows == len(outputs) >= 3
    assert c.dropped == 0
    R = T_map_sensor[:, :3, :3]
    assert np.max(np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(3))) < 1e-12, "refined poses stay rigid"
    # the correction maps the newest odometry pose onto its refined pose
    newest = np.searchsorted(capture.stamps_ns, stamps[-1])
    np.testing.assert_allclose(core.correct(capture.T_odom_sensor[newest]), T_map_sensor[-1], atol=1e-9)
    points = core.map_points()
    assert points.dtype == np.float32 and points.shape[1] == 3 and len(points) > 1000


def test_passthrough_keeps_the_odometry_poses(capture):
    core = RefinerCore(_config("passthrough"))
    _feed(core, capture)
    stamps, T_map_sensor = core.trajectory()
    idx = np.searchsorted(capture.stamps_ns, stamps)
    np.testing.assert_allclose(T_map_sensor, capture.T_odom_sensor[idx], atol=1e-12)
    np.testing.assert_allclose(core.T_map_odom, np.eye(4), atol=1e-12)


def test_same_input_gives_identical_output_whatever_the_interleaving(capture):
    a, b = RefinerCore(_config("gicp")), RefinerCore(_config("gicp"))
    out_a = _feed(a, capture, odom_first=True)
    out_b = _feed(b, capture, odom_first=False)
    assert len(out_a) == len(out_b)
    for x, y in zip(out_a, out_b):
        assert np.array_equal(x.stamps_ns, y.stamps_ns)
        assert np.array_equal(x.T_map_sensor, y.T_map_sensor)
        assert np.array_equal(x.points_map, y.points_map)
    assert np.array_equal(a.map_points(), b.map_points())


def test_odom_frame_clouds_give_the_same_poses_as_sensor_frame_clouds(capture):
    sensor, odom = RefinerCore(_config("gicp")), RefinerCore(_config("gicp"))
    _feed(sensor, capture)
    _feed(odom, capture, frame="odom")
    _, T_a = sensor.trajectory()
    _, T_b = odom.trajectory()
    assert np.max(np.abs(T_a[:, :3, 3] - T_b[:, :3, 3])) < 1e-3  # float32 round trip of the clouds


def test_odometry_far_from_its_origin_is_refined_as_near_it(capture):
    """A UTM-like odom frame (600 km, 5000 km): GICP's voxel grid and the map's voxel keys cannot
    hold such coordinates (before, the map came out empty and the poses 2 m off). The core works
    in a local frame and moves every output back: the same poses as the capture near the origin."""
    offset = np.array([600_000.0, 5_000_000.0, 0.0])  # on the local-origin grid: same arithmetic
    far_cap = make_capture(40)
    far_cap.T_odom_sensor = far_cap.T_odom_sensor.copy()
    far_cap.T_odom_sensor[:, :3, 3] += offset
    near, far = RefinerCore(_config("gicp")), RefinerCore(_config("gicp"))
    out_near, out_far = _feed(near, capture), _feed(far, far_cap)
    far_odom = RefinerCore(_config("gicp"))
    _feed(far_odom, far_cap, frame="odom")
    (_, T_near), (_, T_far), (_, T_far_odom) = near.trajectory(), far.trajectory(), far_odom.trajectory()
    assert len(T_near) == len(T_far) >= 10
    np.testing.assert_allclose(T_far[:, :3, 3] - offset, T_near[:, :3, 3], atol=1e-6)
    np.testing.assert_allclose(T_far[:, :3, :3], T_near[:, :3, :3], atol=1e-9)
    # odom-frame clouds that far out are float32 (0.5 m steps): only the order of magnitude holds
    assert np.max(np.abs(T_far_odom[:, :3, 3] - offset - T_near[:, :3, 3])) < 1.0
    # the correction, the window outputs and the map are in the odom frame's own coordinates
    newest = len(far_cap.stamps_ns) - 1
    np.testing.assert_allclose(far.correct(far_cap.T_odom_sensor[newest])[:3, 3] - offset,
                               near.correct(capture.T_odom_sensor[newest])[:3, 3], atol=1e-6)
    np.testing.assert_allclose(out_far[-1].T_map_sensor[:, :3, 3] - offset, out_near[-1].T_map_sensor[:, :3, 3],
                               atol=1e-6)
    map_near, map_far = near.map_points(), far.map_points()
    assert len(map_far) == len(map_near) > 1000
    assert np.max(np.abs(np.median(map_far.astype(np.float64), axis=0) - offset
                         - np.median(map_near, axis=0))) < 1.0
    assert any(kind == "origin" for kind, _ in far.drain_events())


def test_bad_clouds_and_odometry_are_dropped_and_counted(capture):
    core = RefinerCore(_config("passthrough"))
    s = capture.stamps_ns
    core.add_odometry(s[0], capture.T_odom_sensor[0])
    core.add_odometry(s[1], capture.T_odom_sensor[1])
    nan_cloud = capture.clouds_sensor[0].copy()
    nan_cloud[::3] = np.nan
    assert core.add_cloud(s[0], nan_cloud) == []
    core.add_cloud(s[0] + 1, np.zeros((5, 4), np.float32))          # malformed shape
    core.add_cloud(s[0] + 2, np.full((50, 3), np.nan, np.float32))  # all NaN -> empty
    core.add_cloud(s[0] + 3, np.zeros((0, 3), np.float32))          # empty
    core.add_cloud(s[0] - 10_000_000, capture.clouds_sensor[0])      # 10 ms older: out of order
    core.add_odometry(s[0], capture.T_odom_sensor[0])                # repeated odometry stamp
    bad_pose = np.eye(4)
    bad_pose[0, 3] = np.inf
    core.add_odometry(s[2], bad_pose)
    core.add_cloud(s[1], capture.clouds_sensor[1], point_times_s=np.zeros(3))  # times mis-sized
    core.flush()
    d = core.counters.drops
    assert d["malformed"] == 2 and d["empty"] == 2 and d["out_of_order"] == 2
    assert core.counters.clouds_with_nan == 2
    assert core.counters.keyframes == 1  # nan_cloud became the first keyframe; cloud 1 is too close
    kinds = {kind for kind, _ in core.drain_events()}
    assert {"malformed", "empty", "out_of_order", "nan"} <= kinds
    assert core.drain_events() == []


def test_clouds_without_odometry_or_across_gaps_are_dropped(capture):
    config = _config("passthrough", sync__max_gap_s=0.15, sync__max_pending_clouds=3)
    core = RefinerCore(config)
    s, T, clouds = capture.stamps_ns, capture.T_odom_sensor, capture.clouds_sensor
    core.add_cloud(s[0], clouds[0])        # before any odometry: waits
    core.add_odometry(s[1], T[1])          # s[0] is 100 ms before the first pose: no odom
    assert core.counters.drops["no_odom"] == 1
    core.add_odometry(s[5], T[5])          # a 400 ms gap
    core.add_cloud(s[3], clouds[3])        # inside the gap, far from both ends
    assert core.counters.drops["odom_gap"] == 1
    for i in range(6, 10):                 # 4 clouds, no odometry: the oldest overflows
        core.add_cloud(s[i], clouds[i])
    assert core.counters.drops["pending_overflow"] == 1
    assert core.pending_clouds == 3
    core.flush()                           # the rest never got odometry within tolerance
    assert core.counters.drops["no_odom"] == 4
    assert core.pending_clouds == 0


def test_time_jumping_back_resets_the_state(capture):
    core = RefinerCore(_config("gicp"))
    _feed(core, capture)
    first_stamps, _ = core.trajectory()
    assert core.counters.resets == 0
    outputs = _feed(core, capture)  # the same capture again: a bag loop
    assert core.counters.resets == 1
    stamps, _ = core.trajectory()
    assert np.array_equal(stamps, first_stamps), "after the reset the trajectory starts again"
    assert len(outputs) > 0


class _FailingBackend(Backend):
    """A backend whose refine() always raises, to exercise the core's error path."""

    name = "failing"
    options_cls = PassthroughOptions

    def refine(self, window: Window) -> WindowResult:
        raise RuntimeError(f"cannot refine window {window.index}")


def test_a_failing_backend_keeps_priors_and_is_counted(capture):
    core = RefinerCore(_config("passthrough"), backend=_FailingBackend())
    outputs = _feed(core, capture)
    assert len(outputs) >= 3
    assert core.counters.drops["backend_error"] == len(outputs)
    stamps, T_map_sensor = core.trajectory()
    idx = np.searchsorted(capture.stamps_ns, stamps)
    np.testing.assert_allclose(T_map_sensor, capture.T_odom_sensor[idx], atol=1e-12)
    assert len(core.map_points()) > 0


def test_deskew_undoes_motion_during_the_sweep():
    rng = np.random.default_rng(0)
    wall_world = np.stack([np.full(2000, 5.0), rng.uniform(-3, 3, 2000), rng.uniform(-1, 1, 2000)], 1)
    period_ns, speed = 100_000_000, 2.0  # 2 m/s towards the wall, 0.1 s sweep
    stamps = 1_000_000_000 + period_ns * np.arange(4)
    poses = [np.eye(4) for _ in stamps]
    for T, s in zip(poses, stamps):
        T[0, 3] = speed * (s - stamps[0]) / 1e9
    times = np.sort(rng.uniform(0.0, 0.1, 2000))
    # point i is measured at stamp + times[i] from the sensor position at that instant
    skewed = wall_world.copy()
    skewed[:, 0] -= speed * (0.1 + times)  # taken in the sweep of stamps[1]
    config = _config("passthrough", input__deskew=True, keyframes__voxel_size_m=0.0)
    core = RefinerCore(config)
    for s, T in zip(stamps, poses):
        core.add_odometry(s, T)
    core.add_cloud(stamps[1], skewed.astype(np.float32), point_times_s=times)
    core.flush()
    assert core.counters.deskewed == 1
    kf_points = core.window.keyframes[0].points_sensor
    # in the sensor frame at stamps[1] the wall is at x = 5 - 0.2; bins of 3 ms leave < 4 mm
    assert np.max(np.abs(kf_points[:, 0] - (5.0 - speed * 0.1))) < 0.004
    assert np.ptp(skewed[:, 0]) > 0.19  # the raw cloud was smeared by 0.2 m


def _jumped(cap, at: int, jump):
    """The capture with its odometry off by ``jump`` (4x4, in the odom frame) from frame ``at``
    on: a stack that re-initialised, or a wheel slip it never saw."""
    import dataclasses

    odom = cap.T_odom_sensor.copy()
    odom[at:] = jump @ odom[at:]
    return dataclasses.replace(cap, T_odom_sensor=odom)


def _split_ates(core: RefinerCore, cap, at: int) -> tuple[float, float, float]:
    """(refined ATE before frame ``at``, refined ATE from it on, input ATE from it on) over the
    core's keyframes."""
    stamps, T = core.trajectory()
    idx = np.searchsorted(cap.stamps_ns, stamps)
    after = idx >= at
    gt = cap.T_world_sensor_gt[idx]
    return (ate_m(T[~after], gt[~after]), ate_m(T[after], gt[after]),
            ate_m(cap.T_odom_sensor[idx[after]], gt[after]))


def test_a_jump_of_the_odometry_is_relocalised_and_the_input_after_it_rebased():
    from dsmnet_ros.geometry.se3 import exp_se3

    exact = make_capture(40, drift_yaw_deg_per_m=0.0, drift_xy_per_m=0.0)
    # 1.3 m and 4 deg: beyond what GICP corrects (max_correction_m 1.0), so no registration
    # factor bridges it, and the anchors alone would keep the offset for good
    jumped = _jumped(exact, 20, exp_se3(np.array([0.0, 0.0, np.radians(4.0), 1.2, -0.5, 0.0])))
    results = {}
    for relocate in (True, False):
        core = RefinerCore(_config("gicp", graph__relocate=relocate))
        _feed(core, jumped)
        ate_before, ate_after, ate_input = _split_ates(core, jumped, 20)
        results[relocate] = (core.counters.relocations, ate_after, ate_before, ate_input, core)
    n, ate_after, ate_before, ate_input, core = results[True]
    T = core.trajectory()[1]
    assert ate_input > 1.0
    assert n == 1, [m for kind, m in core.drain_events() if kind == "relocate"]
    assert ate_after < 0.1 * ate_input, (ate_after, ate_input)
    assert ate_before < 0.05
    # the correction maps the jumped odometry onto the refined pose: a node's ~/odometry follows
    newest = np.searchsorted(jumped.stamps_ns, core.trajectory()[0][-1])
    np.testing.assert_allclose(core.correct(jumped.T_odom_sensor[newest]), T[-1], atol=1e-9)
    # without re-localisation the jump stays (what the refiner did before)
    assert results[False][0] == 0 and results[False][1] > 0.5 * ate_input
    # and a drift-free input without a jump is never re-localised
    core = RefinerCore(_config("gicp"))
    _feed(core, exact)
    assert core.counters.relocations == 0


def test_a_stall_of_the_odometry_is_relocalised_where_the_motion_was_heading():
    import dataclasses

    from dsmnet_ros.geometry.se3 import invert

    exact = make_capture(40, drift_yaw_deg_per_m=0.0, drift_xy_per_m=0.0)
    # the stack reports no motion for 15 frames (1.5 m) while the sensor moves, then goes on
    odom = exact.T_odom_sensor.copy()
    odom[15:30] = odom[15]
    odom[30:] = odom[15] @ invert(exact.T_odom_sensor[29]) @ exact.T_odom_sensor[30:]
    stalled = dataclasses.replace(exact, T_odom_sensor=odom)
    core = RefinerCore(_config("gicp"))
    _feed(core, stalled)
    _, ate_after, ate_input = _split_ates(core, stalled, 30)
    assert ate_input > 1.0
    assert core.counters.relocations == 1, [m for kind, m in core.drain_events() if kind == "relocate"]
    assert ate_after < 0.1 * ate_input, (ate_after, ate_input)


def test_a_jump_the_registrations_bridge_splits_the_input_instead_of_being_held_by_its_anchors():
    import dataclasses

    from pipeline_scene import make_loop_capture

    from dsmnet_ros.geometry.se3 import exp_se3
    from dsmnet_ros.odometry.drift import PoseNoiseModel, noisy_poses

    # a good stack (1 cm / 0.1 deg white noise: its anchors are tight) that jumps by 0.45 m /
    # 2 deg, within what GICP corrects: the step's registration is many spreads off the steps
    # before it, so the input is split there, and the later anchors hold its shape only
    lap = make_loop_capture(120, drift_yaw_deg_per_m=0.0)
    odom = noisy_poses(lap.T_world_sensor_gt, seed=3, model=PoseNoiseModel(0.01, 0.1))
    odom[60:] = exp_se3(np.array([0.0, 0.0, np.radians(2.0), 0.4, -0.2, 0.0])) @ odom[60:]
    jumped = dataclasses.replace(lap, T_odom_sensor=odom)
    core = RefinerCore(_config("gicp"))
    _feed(core, jumped)
    ate_before, ate_after, ate_input = _split_ates(core, jumped, 60)
    assert core.counters.relocations == 1
    assert core.graph.stats.keyframes == len(core.trajectory()[0])
    assert ate_after < 0.03 * ate_input
    assert ate_before < 0.01
