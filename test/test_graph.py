"""The pose graph on hand-built cases: loops straighten drift, wrong loops are removed, a
corridor's free axis stays with the odometry; the keyframe map follows the optimised poses."""
from __future__ import annotations

import numpy as np

from dsmnet_ros.config import GraphConfig
from dsmnet_ros.geometry.se3 import exp_se3, invert, transform_points
from dsmnet_ros.pipeline.graph import PoseGraph
from dsmnet_ros.pipeline.information import align, prepare_target
from dsmnet_ros.pipeline.keyframe_map import KeyframeMap


def _square(n_side: int = 10, side_m: float = 10.0) -> np.ndarray:
    """(4 n_side + 1, 4, 4) ground-truth poses around a square, ending where it started."""
    poses, T = [np.eye(4)], np.eye(4)
    step = exp_se3(np.array([0.0, 0.0, 0.0, side_m / n_side, 0.0, 0.0]))
    turn = exp_se3(np.array([0.0, 0.0, np.pi / 2, 0.0, 0.0, 0.0]))
    for _side in range(4):
        for i in range(n_side):
            T = T @ step
            if i == n_side - 1:
                T = T @ turn
            poses.append(T.copy())
    return np.array(poses)


def _drifted(gt: np.ndarray, yaw_deg_per_step: float = 0.2, scale: float = 1.01) -> np.ndarray:
    """Odometry with a constant yaw bias and scale error per step (a drifting stack)."""
    out = [gt[0].copy()]
    bias = exp_se3(np.array([0.0, 0.0, np.radians(yaw_deg_per_step), 0.0, 0.0, 0.0]))
    for a, b in zip(gt[:-1], gt[1:]):
        step = invert(a) @ b
        step[:3, 3] *= scale
        out.append(out[-1] @ step @ bias)
    return np.array(out)


def _graph_over(odom: np.ndarray, config: GraphConfig | None = None) -> PoseGraph:
    graph = PoseGraph(config or GraphConfig())
    for T in odom:
        graph.add_keyframe(T)
    graph.update()
    return graph


def _strong_info(sigma_m: float = 0.01, sigma_deg: float = 0.1) -> np.ndarray:
    return np.diag([1 / np.radians(sigma_deg) ** 2] * 3 + [1 / sigma_m ** 2] * 3)


def test_square_loop_with_known_drift_is_straightened():
    gt = _square()
    odom = _drifted(gt)
    graph = _graph_over(odom)
    end_err_before = np.linalg.norm(graph.estimate(len(gt) - 1)[:3, 3] - gt[-1][:3, 3])
    assert end_err_before > 0.5, "the drifted square should not close by itself"
    graph.add_loop(0, len(gt) - 1, invert(gt[0]) @ gt[-1], _strong_info())
    graph.update()
    est = graph.estimates()
    end_err_after = np.linalg.norm(est[-1][:3, 3] - gt[-1][:3, 3])
    ate_before = np.sqrt(np.mean(np.sum((odom[:, :3, 3] - gt[:, :3, 3]) ** 2, axis=1)))
    ate_after = np.sqrt(np.mean(np.sum((est[:, :3, 3] - gt[:, :3, 3]) ** 2, axis=1)))
    assert graph.stats.loop_factors == 1 and graph.stats.rejected_loops == 0
    assert end_err_after < 0.05 * end_err_before, (end_err_before, end_err_after)
    # the input anchors (graph.anchor_*) hold the middle of the path near a drifting input a
    # little: the ends meet, the whole path improves by less than the end (0.83x with the
    # anchors' heading lever, whose translation sigma grows with path^2; 0.70x without it. No
    # registration here measures the drift rate, so the anchors loosen at their caps)
    assert ate_after < 0.85 * ate_before, (ate_before, ate_after)


def test_a_wrong_loop_closure_is_removed_and_does_not_bend_the_graph():
    gt = _square()
    odom = _drifted(gt, yaw_deg_per_step=0.05, scale=1.0)  # good odometry
    graph = _graph_over(odom)
    before = graph.estimates()
    wrong = invert(gt[0]) @ gt[-1] @ exp_se3(np.array([0.0, 0.0, 0.3, 6.0, -4.0, 0.0]))  # 7 m, 17 deg off
    graph.add_loop(0, len(gt) - 1, wrong, _strong_info())
    graph.update()
    after = graph.estimates()
    assert graph.stats.rejected_loops == 1 and graph.stats.loop_factors == 0
    moved = np.max(np.linalg.norm(after[:, :3, 3] - before[:, :3, 3], axis=1))
    assert moved < 0.05, f"a rejected loop moved keyframes by {moved:.3f} m"


def _corridor(length_m: float = 30.0, width_m: float = 2.5, height_m: float = 3.0, n: int = 20000,
              seed: int = 0) -> np.ndarray:
    """Points on a featureless corridor along x: floor, ceiling and two walls."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-length_m / 2, length_m / 2, n)
    face = rng.integers(0, 4, n)
    y = np.where(face == 0, -width_m / 2, np.where(face == 1, width_m / 2, rng.uniform(-width_m / 2, width_m / 2, n)))
    z = np.where(face == 2, 0.0, np.where(face == 3, height_m, rng.uniform(0.0, height_m, n)))
    return np.column_stack([x, y, z])


def test_corridor_information_is_weak_along_its_axis():
    world = _corridor()
    target = prepare_target(world)
    T = exp_se3(np.array([0.0, 0.0, 0.0, 0.0, 0.0, 1.2]))
    scan = transform_points(invert(T), world[np.abs(world[:, 0]) < 8.0])
    a = align(scan, T, target, max_distance_m=0.3, point_sigma_m=0.03, effective_points=50.0)
    info_x, info_y, info_z = np.diag(a.information)[3:]
    assert a.inlier_ratio > 0.95 and a.residual_m < 0.01
    assert info_x < 1e-2 * min(info_y, info_z), (info_x, info_y, info_z)


def test_corridor_keeps_the_odometry_along_its_free_axis():
    """A registration that slid 0.5 m along the corridor (and fixed a 10 cm lateral error) moves the
    pose laterally but not along the axis: the axis has no information, so the odometry keeps it."""
    world = _corridor()
    target = prepare_target(world)
    gt = [exp_se3(np.array([0.0, 0.0, 0.0, x, 0.0, 1.2])) for x in (0.0, 1.0)]
    odom = [gt[0], gt[1] @ exp_se3(np.array([0.0, 0.0, 0.0, 0.0, 0.10, 0.0]))]  # 10 cm lateral error
    registered = gt[1] @ exp_se3(np.array([0.0, 0.0, 0.0, 0.5, 0.0, 0.0]))  # slid 0.5 m along x
    scan = transform_points(invert(gt[1]), world[np.abs(world[:, 0] - 1.0) < 8.0])
    info = align(scan, registered, target, max_distance_m=0.3, point_sigma_m=0.03,
                 effective_points=50.0).information
    graph = PoseGraph(GraphConfig())
    for T in odom:
        graph.add_keyframe(T)
    graph.add_registration(0, 1, invert(gt[0]) @ registered, info)
    assert graph.set_initial(1, registered)  # as the core does: start where the registration says
    graph.update()
    T1 = graph.estimate(1)
    assert abs(T1[0, 3] - odom[1][0, 3]) < 0.05, f"slid along the free axis to x={T1[0, 3]:.3f}"
    assert abs(T1[1, 3] - gt[1][1, 3]) < 0.02, f"lateral error not removed: y={T1[1, 3]:.3f}"


def test_corridor_roll_is_measured_although_yaw_is_pinned_far_better():
    """In a long corridor, yaw and pitch have the walls' length as lever arm and roll only the
    cross-section, so roll's information is a few percent of yaw's. It is still measured (to a
    fraction of a degree): a registration that fixes a 2 deg roll error must move the pose. A
    ratio test on rotations (``registration_degenerate_ratio_rot``, off by default) would call
    roll degenerate and keep the odometry's error: seen on a drifting corridor, where the graph
    kept 44 of 51 deg of accumulated roll."""
    world = _corridor(length_m=50.0, n=40000)
    target = prepare_target(world)
    gt = [exp_se3(np.array([0.0, 0.0, 0.0, x, 0.0, 1.2])) for x in (0.0, 1.0)]
    odom = [gt[0], gt[1] @ exp_se3(np.array([np.radians(2.0), 0.0, 0.0, 0.0, 0.0, 0.0]))]  # 2 deg roll error
    scan = transform_points(invert(gt[1]), world[np.abs(world[:, 0] - 1.0) < 20.0])
    info = align(scan, gt[1], target, max_distance_m=0.3, point_sigma_m=0.03, effective_points=200.0).information
    w, V = np.linalg.eigh(info)
    roll = int(np.argmax(np.abs(V[0])))
    rot = [k for k in range(6) if np.sum(V[:3, k] ** 2) > 0.5]
    assert w[roll] < 0.05 * max(w[k] for k in rot), "the case must have roll far weaker than yaw"

    def roll_left(config: GraphConfig) -> float:
        graph = PoseGraph(config)
        for T in odom:
            graph.add_keyframe(T)
        T_rel = graph.add_registration(0, 1, invert(gt[0]) @ gt[1], info)
        graph.set_initial(1, graph.estimate(0) @ T_rel)  # as the core does
        graph.update()
        R_err = invert(gt[1]) @ graph.estimate(1)
        return abs(float(np.degrees(np.arctan2(R_err[2, 1], R_err[2, 2]))))

    assert roll_left(GraphConfig()) < 1.0, "the measured roll must win over the odometry's 2 deg error"
    assert roll_left(GraphConfig(registration_degenerate_ratio_rot=0.05)) > 1.8  # the old rule kept it

def _fused_afresh(clouds, poses: np.ndarray, *, voxel_m: float) -> KeyframeMap:
    """A new map with ``clouds`` fused once under ``poses``: what an incremental map must equal."""
    fresh = KeyframeMap(voxel_m, 10**7, refuse_translation_m=0.01, refuse_rotation_deg=0.1)
    for c in clouds:
        fresh.add_keyframe(c)
    fresh.update(poses)
    return fresh


def test_keyframe_map_refuses_moved_keyframes_and_fuses_each_once():
    rng = np.random.default_rng(3)
    clouds = [rng.uniform(-1, 1, (500, 3)).astype(np.float32) for _ in range(4)]
    kmap = KeyframeMap(0.05, 10**6, refuse_translation_m=0.01, refuse_rotation_deg=0.1)
    for c in clouds:
        kmap.add_keyframe(c)
    poses = np.stack([exp_se3(np.array([0, 0, 0.1 * i, i * 0.5, 0, 0])) for i in range(4)])
    assert kmap.update(poses) == 4
    total = sum(len(kmap.cloud(i)) for i in range(4))
    assert kmap.counts().sum() == total
    moved = poses.copy()
    moved[2] = moved[2] @ exp_se3(np.array([0, 0, 0, 0.3, 0.2, 0.0]))
    moved[3] = moved[3] @ exp_se3(np.array([0, 0, 0, 0.001, 0.0, 0.0]))  # below the threshold
    assert kmap.update(moved) == 1 and kmap.refused == 1
    assert kmap.counts().sum() == total, "a re-fused keyframe must not be counted twice"
    expected_poses = moved.copy()
    expected_poses[3] = poses[3]  # the map keeps keyframe 3 where it was fused
    fresh = _fused_afresh(clouds, expected_poses, voxel_m=0.05)
    a, b = kmap.points(), fresh.points()
    assert a.shape == b.shape
    np.testing.assert_allclose(np.sort(a, axis=0), np.sort(b, axis=0), atol=1e-5)


def test_keyframe_map_refuse_budget_moves_the_most_moved_first_and_catches_up():
    """With ``max_refuse`` = 2, a loop closure that moves 5 keyframes re-fuses the 2 that moved
    most now, the rest at the next updates; then the map equals a fresh fusion at the new poses."""
    rng = np.random.default_rng(4)
    clouds = [rng.uniform(-1, 1, (400, 3)).astype(np.float32) for _ in range(6)]
    kmap = KeyframeMap(0.05, 10**6, refuse_translation_m=0.01, refuse_rotation_deg=0.1)
    for c in clouds:
        kmap.add_keyframe(c)
    poses = np.stack([exp_se3(np.array([0, 0, 0.1 * i, i * 0.5, 0, 0])) for i in range(6)])
    kmap.update(poses, max_refuse=2)
    assert kmap.pending_refuse == 0, "new keyframes are always fused, whatever the budget"
    moved = poses.copy()
    shifts = [0.0, 0.05, 0.30, 0.10, 0.40, 0.20]  # keyframe 4 moved most, then 2, then 5
    for i, d in enumerate(shifts):
        moved[i] = moved[i] @ exp_se3(np.array([0, 0, 0, d, 0, 0]))
    assert kmap.update(moved, max_refuse=2) == 2 and kmap.pending_refuse == 3
    assert np.allclose(kmap._fused_T[4], moved[4]) and np.allclose(kmap._fused_T[2], moved[2])
    assert np.allclose(kmap._fused_T[5], poses[5]), "a less moved keyframe waits"
    assert kmap.update(moved, max_refuse=2) == 2 and kmap.pending_refuse == 1
    assert kmap.update(moved, max_refuse=2) == 1 and kmap.pending_refuse == 0
    fresh = _fused_afresh(clouds, moved, voxel_m=0.05)
    np.testing.assert_allclose(np.sort(kmap.points(), axis=0), np.sort(fresh.points(), axis=0), atol=1e-5)
    assert kmap.counts().sum() == fresh.counts().sum()


def _blocks_world(seed: int = 5) -> np.ndarray:
    """A 60 m x 60 m yard: ground plus the walls of 14 random blocks (for loop registration)."""
    rng = np.random.default_rng(seed)
    parts = [np.column_stack([rng.uniform(-30, 30, 6000), rng.uniform(-30, 30, 6000), np.zeros(6000)])]
    for _ in range(14):
        cx, cy = rng.uniform(-25, 25, 2)
        sx, sy, h = rng.uniform(1.0, 4.0), rng.uniform(1.0, 4.0), rng.uniform(2.0, 5.0)
        n = 1500
        t, z, side = rng.uniform(-1, 1, n), rng.uniform(0, h, n), rng.integers(0, 4, n)
        x = np.where(side < 2, cx + np.where(side == 0, -sx, sx), cx + t * sx)
        y = np.where(side < 2, cy + t * sy, cy + np.where(side == 2, -sy, sy))
        parts.append(np.column_stack([x, y, z]))
    return np.concatenate(parts)


def test_a_drifted_revisit_is_tried_before_local_loops_and_closes():
    """Around a 20 m square whose odometry ends 3.8 m from where it started (a yaw bias), the
    return to the start must be tried as a loop although local candidates a few metres back are
    nearer (seen on a drifting street loop: the revisit was never tried, and 8 m of end-to-start
    error stayed), and it must verify."""
    from dsmnet_ros.pipeline.loops import LoopDetector

    world = _blocks_world()
    gt = _square(n_side=10, side_m=20.0)  # 41 poses, the last at the start
    odom = _drifted(gt, yaw_deg_per_step=0.4, scale=1.0)
    clouds = []
    for T in gt:
        local = transform_points(invert(T), world)
        clouds.append(local[np.linalg.norm(local[:, :2], axis=1) < 25.0].astype(np.float32))
    config = GraphConfig(loop_every_keyframes=1, loop_min_gap_keyframes=1, loop_min_path_m=1.5,
                         loop_coarse_min_path_m=30.0, loop_max_correspondence_m=2.0,
                         loop_downsampling_m=0.25, loop_inlier_distance_m=0.2)
    detector = LoopDetector(config)
    for k in range(len(odom)):
        detector.add_keyframe(odom[k - 1] if k else None, odom[k])
    query = len(odom) - 1
    assert np.linalg.norm(odom[query][:3, 3] - odom[0][:3, 3]) > 3.5, "the case needs a drifted return"
    d_revisit = np.linalg.norm(odom[0][:3, 3] - odom[query][:3, 3])
    assert np.linalg.norm(odom[query - 1][:3, 3] - odom[query][:3, 3]) < d_revisit, \
        "a local candidate (the keyframe before) must be nearer than the revisit"
    old = detector.candidate(query, odom)
    assert old is not None and old <= 2, f"the revisit must come first, got keyframe {old}"
    loop = detector.try_close(query, odom, lambda i: clouds[i])
    assert loop is not None, "the drifted revisit did not verify"
    T_true = invert(gt[loop.old]) @ gt[query]
    assert np.linalg.norm(loop.T_old_new[:3, 3] - T_true[:3, 3]) < 0.2


def test_a_loop_measures_the_input_where_the_input_fits_as_well_and_the_scan_where_it_drifted():
    """A perfect input must not be pulled away by loops: where the input's own relative pose of
    the two keyframes fits the old keyframes as well as the loop's registration, the loop
    measures the input (seen on train corridor and street captures with exact odometry: loops
    that measured GICP's result bent the map, F -0.03 to -0.05). A drifted input fits worse,
    and the loop measures the scan."""
    from dsmnet_ros.pipeline.loops import LoopDetector

    rng = np.random.default_rng(3)
    world = _blocks_world()
    gt = _square(n_side=10, side_m=20.0)[:16]
    clouds = []
    for T in gt:
        local = transform_points(invert(T), world)
        local = local[np.linalg.norm(local[:, :2], axis=1) < 25.0]
        clouds.append((local + rng.normal(0.0, 0.02, local.shape)).astype(np.float32))
    config = GraphConfig(loop_every_keyframes=1, loop_min_gap_keyframes=4, loop_min_path_m=5.0,
                         loop_coarse_min_path_m=1000.0, loop_max_correspondence_m=2.0,
                         loop_downsampling_m=0.25, loop_inlier_distance_m=0.2)
    # the graph's estimates: the truth, but the query walked off by a chain of registrations
    estimates = gt.copy()
    query = len(gt) - 1
    estimates[query] = estimates[query] @ exp_se3(np.array([0.0, 0.0, np.radians(0.5), 0.06, -0.04, 0.0]))
    drifted = _drifted(gt, yaw_deg_per_step=0.5, scale=1.03)

    def close(T_input: np.ndarray, margin: float):
        detector = LoopDetector(GraphConfig(**{**config.__dict__, "loop_input_margin": margin}))
        for k in range(len(gt)):
            detector.add_keyframe(estimates[k - 1] if k else None, estimates[k])
        loop = detector.try_close(query, estimates, lambda i: clouds[i], lambda i: T_input[i])
        assert loop is not None, "the loop did not verify"
        return loop, detector

    loop, detector = close(gt, 1.02)  # an exact input: the loop keeps it
    assert detector.input_kept == 1
    T_input_rel = invert(gt[loop.old]) @ gt[query]
    assert np.allclose(loop.T_old_new, T_input_rel, atol=1e-9)
    scan, detector = close(gt, 0.0)  # the test off: the registration's own result, a little off
    assert detector.input_kept == 0 and not np.allclose(scan.T_old_new, T_input_rel, atol=1e-4)
    loop, detector = close(drifted, 1.02)  # a drifted input fits worse: the scan decides
    assert detector.input_kept == 0
    T_drift_rel = invert(drifted[loop.old]) @ drifted[query]
    assert np.linalg.norm(T_drift_rel[:3, 3] - T_input_rel[:3, 3]) > 0.2, "the case needs a drifted input"
    assert np.linalg.norm(loop.T_old_new[:3, 3] - T_input_rel[:3, 3]) < 0.05


def test_the_surface_follows_the_optimised_poses_after_a_loop_closure():
    """Each window's backend surface hangs on its first keyframe: once a loop closure has moved
    the early keyframes, the surface output equals the window surfaces fused afresh under the
    final poses (not where they were placed when their windows ran)."""
    from pipeline_scene import make_loop_capture

    from dsmnet_ros.config import RefinerConfig, apply_flat
    from dsmnet_ros.pipeline.core import RefinerCore

    capture = make_loop_capture(90)
    params = {"keyframes.min_translation_m": 0.3, "backend.name": "gicp", "profile": "vehicle",
              "graph.refuse_translation_m": 0.001}
    core = RefinerCore(apply_flat(RefinerConfig(), params).validate())
    outputs = []
    for i in range(len(capture.stamps_ns)):
        outputs += core.add_odometry(capture.stamps_ns[i], capture.T_odom_sensor[i])
        outputs += core.add_cloud(capture.stamps_ns[i], capture.clouds_sensor[i])
    outputs += core.flush()
    assert core.counters.loop_closures >= 1
    stamps, final = core.trajectory()
    index = {int(s): i for i, s in enumerate(stamps)}
    moved = [np.linalg.norm(final[index[int(o.stamps_ns[0])]][:3, 3] - o.T_map_sensor[0][:3, 3]) for o in outputs]
    assert max(moved) > 0.0015, "the case needs a window whose anchor moved (beyond 1 mm) after it ran"
    assert core.surface.refused > 0, "surfaces whose keyframe moved must have been re-fused"
    anchors = final[np.asarray(core._surface_anchors)]
    fused = core.surface._fused_T[: core.surface.keyframes]
    # every surface sits at its keyframe's final pose, up to the re-fusion threshold (1 mm)
    assert np.abs(fused[:, :3, 3] - anchors[:, :3, 3]).max() <= 0.001 + 1e-9
    fresh = _fused_afresh([core.surface.cloud(i) for i in range(core.surface.keyframes)], fused,
                          voxel_m=core.surface.voxel_size_m)
    got, want = core.surface_points(), fresh.points()
    assert got.shape == want.shape
    np.testing.assert_allclose(np.sort(got, axis=0), np.sort(want, axis=0), atol=1e-4)


def test_relocation_splits_the_input_and_later_keyframes_follow_the_split():
    # a straight drive whose odometry jumps by (1.0, 0.6) m at keyframe 10; a re-localisation
    # measures the true step (x only weakly, as along a corridor: that direction gets the
    # odometry's information, not none); keyframe 10 and every later one, those added after the
    # re-localisation too, come out on the truth, and the input is split there
    gt = np.array([exp_se3(np.array([0.0, 0.0, 0.0, 0.8 * k, 0.0, 0.0])) for k in range(20)])
    odom = gt.copy()
    odom[10:] = exp_se3(np.array([0.0, 0.0, 0.0, 1.0, 0.6, 0.0])) @ odom[10:]
    graph = _graph_over(odom[:15])
    weak_x = _strong_info()
    weak_x[3, 3] = 0.0  # no information along x
    jump = graph.relocate(9, 10, invert(gt[9]) @ gt[10], weak_x)
    np.testing.assert_allclose(jump[:3, 3], [-1.0, -0.6, 0.0], atol=0.02)
    for T in odom[15:]:
        graph.add_keyframe(T)
    graph.update()
    est = graph.estimates()
    err = np.abs(est[:, :3, 3] - gt[:, :3, 3])
    assert err.max() < 0.02, err.max(axis=1)
    assert len(graph.relocations) == 1
    np.testing.assert_allclose(graph.T_input(19), est[19], atol=0.02)
    np.testing.assert_allclose(graph.T_input(5), odom[5], atol=1e-12)  # before the split: as given
    # the anchors' share of the graph error (the loop test's baseline), vectorised, is gtsam's
    # per-anchor sum, the anchors of the split-off segment included
    import gtsam

    from dsmnet_ros.pipeline.graph import key, matrix, pose3, segment_key

    estimate = graph._isam.calculateEstimate()
    expected = 0.0
    for index, T_input, sigmas, k, _, segment in graph._anchors:
        if segment:
            T_input = matrix(estimate.atPose3(segment_key(segment))) @ T_input
        xi = np.asarray(gtsam.Pose3.Logmap(pose3(invert(T_input) @ matrix(estimate.atPose3(key(index)))))).reshape(6)
        expected += 0.5 * k * k * np.log1p(np.sum((xi / sigmas) ** 2) / (k * k))
    assert any(a[5] for a in graph._anchors) and expected > 0.0
    assert abs(graph._anchor_error(estimate) - expected) <= 1e-9 * expected


def test_an_input_the_gate_prefers_on_most_keyframes_is_anchored_at_the_floor():
    # exact odometry: the quality gate finds the input fitting better than the registrations on
    # most keyframes, so no step errors come in to judge it by; it is then taken as drift-free
    # at the floor sigma instead of a drifting input's anchors that loosen along the path
    gt = np.array([exp_se3(np.array([0.0, 0.0, 0.0, 0.8 * k, 0.0, 0.0])) for k in range(40)])
    sigmas = {}
    for fraction in (0.7, 0.0):
        config = GraphConfig(anchor_gated_fraction=fraction)  # 0.7 in the vehicle profile
        graph = PoseGraph(config)
        for k, T in enumerate(gt):
            graph.add_keyframe(T)
            if k:
                graph.note_registration(k, gated=k % 4 != 0)  # 3 of 4 gated
        sigmas[fraction] = graph._anchor_sigmas()
    (sig_on, white_on), (sig_off, white_off) = sigmas[0.7], sigmas[0.0]
    assert white_on and not white_off
    assert sig_on[3] == GraphConfig().anchor_white_min_m
    assert sig_off[3] > 10 * sig_on[3]  # 31 m of path at the drift caps


def test_loop_closures_refute_a_drifting_input_taken_for_drift_free_and_loosen_its_anchors():
    # a drifting stack (0.2 deg yaw and 1% scale per step around a 40 m square) that the gate
    # happens to prefer on most keyframes, as an irregular keyframe stream made KISS-ICP look:
    # it is taken for drift-free and anchored tightly at its poses. Revisits then measure it
    # far off; two such loops refute it, and its anchors loosen like a drifting input's. (On the
    # drive the loops came first and were kept; here the chi-square test is opened so that both
    # are kept against the tight anchors)
    gt = _square()
    odom = _drifted(gt)
    n = len(gt)

    def ate(poses: np.ndarray) -> float:
        return float(np.sqrt(np.mean(np.sum((poses[:, :3, 3] - gt[:, :3, 3]) ** 2, axis=1))))

    out = {}
    for refute_loops in (2, 0):
        graph = PoseGraph(GraphConfig(anchor_gated_fraction=0.7, anchor_white_refute_loops=refute_loops,
                                      loop_max_chi2=1e9))
        for k, T in enumerate(odom):
            graph.add_keyframe(T)
            if k:
                graph.note_registration(k, gated=True)
        graph.update()
        assert graph._white, "the test needs the input taken for drift-free first"
        graph.add_loop(0, n - 1, invert(gt[0]) @ gt[n - 1], _strong_info())
        graph.update()
        assert graph._white and not graph.drift_proven, "one loop alone does not refute it"
        graph.add_loop(1, n - 2, invert(gt[1]) @ gt[n - 2], _strong_info())
        graph.update()
        assert graph.stats.loop_factors == 2
        assert graph.drift_proven == (refute_loops == 2)
        out[refute_loops] = ate(graph.estimates())
        if refute_loops:
            # every anchor, the earlier ones too, loosens with the path now: none is left at the floor
            assert min(a[2][3] for a in graph._anchors) > GraphConfig().anchor_white_min_m
            graph.add_keyframe(odom[-1] @ invert(odom[-2]) @ odom[-1])
            assert not graph._anchor_sigmas()[1], "later keyframes get a drifting input's anchors too"
    # held by the drift-free anchors, the middle of the square stays near the input (0.44 of
    # 0.48 m); refuted, it is straightened as a drifting input's is (0.22 m)
    assert out[0] > 0.8 * ate(odom), (ate(odom), out)
    assert out[2] < 0.6 * out[0], (ate(odom), out)


def test_an_agreed_revisit_skips_the_same_revisits_next_attempts_but_never_a_local_loop():
    from dsmnet_ros.pipeline.loops import LoopDetector

    # two laps of a 63 m circle, a keyframe per metre: from keyframe 63 on every attempt is a
    # revisit of the first lap (63 m of path back, within the loop radius)
    config = GraphConfig(loop_agreed_skip_keyframes=15, loop_every_keyframes=3, loop_radius_m=7.0)
    angles = np.arange(130) * (2.0 * np.pi / 63.0)
    poses = np.array([exp_se3(np.array([0.0, 0.0, a, 10.0 * np.cos(a), 10.0 * np.sin(a), 0.0])) for a in angles])
    detector = LoopDetector(config)
    for k, T in enumerate(poses):
        detector.add_keyframe(poses[k - 1] if k else None, T)
    asked = []

    def clouds(i):  # too few points to register: an attempt that runs asks for clouds and stops
        asked.append(i)
        return np.zeros((4, 3))

    def attempt(query: int) -> bool:
        """Whether the attempt for ``query`` ran (asked for clouds) rather than being skipped."""
        before = len(asked)
        detector._last_try = -10**9
        assert detector.try_close(query, poses, clouds) is None
        return len(asked) > before

    assert detector.candidate(70, poses) == 7  # a revisit comes first
    assert detector.candidate(20, poses) == 14  # first lap: a local loop, 6 m back
    detector.note_agreed(14, 20)  # an agreed local loop never starts a skip
    assert attempt(23) and attempt(26)
    assert attempt(73)
    detector.note_agreed(7, 70)  # the revisit agreed with the graph
    assert not attempt(73) and not attempt(82) and detector.skipped == 2
    assert attempt(88)  # 18 keyframes later: tried again


def test_a_reported_covariance_near_zero_is_floored_not_a_broken_solve():
    """A stack that reports 1e-30 pose covariance (zero plus rounding) would give information
    near 1e30: iSAM2 threw IndeterminateSystemException out of the window. The sigmas are
    floored at MIN_COVARIANCE_SIGMA and the refiner keeps going."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from pipeline_scene import make_capture

    from dsmnet_ros.config import RefinerConfig
    from dsmnet_ros.pipeline.core import RefinerCore
    from dsmnet_ros.pipeline.graph import MIN_COVARIANCE_SIGMA, sigmas_from_covariances

    sig = sigmas_from_covariances(None, np.eye(6) * 1e-30)
    assert sig is not None and np.all(sig == MIN_COVARIANCE_SIGMA)
    capture = make_capture(30, points_per_frame=2000, seed=2)
    config = RefinerConfig()
    config.backend.name = "gicp"
    core = RefinerCore(config)
    for i in range(30):
        core.add_odometry(capture.stamps_ns[i], capture.T_odom_sensor[i], covariance=np.eye(6) * 1e-30)
        core.add_cloud(capture.stamps_ns[i], capture.clouds_sensor[i])
    core.flush()
    stamps, T = core.trajectory()
    assert len(stamps) >= 5 and np.all(np.isfinite(T))
    assert core.counters.windows >= 2


def test_a_spike_of_the_input_is_relocated_away_and_back_into_the_segment_before_it():
    """A good input that glitches at one keyframe (0.5 m / 5 deg off, then right again): the
    jump away and the jump back are both re-localised, and the keyframes after the glitch rejoin
    the input segment from before it (pinned by all its anchors), not a new one hanging on one
    registered step (train street: 0.3 m off by the end of the drive)."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from pipeline_scene import make_capture

    from dsmnet_ros.config import RefinerConfig, apply_flat
    from dsmnet_ros.geometry.se3 import exp_se3
    from dsmnet_ros.pipeline.core import RefinerCore

    capture = make_capture(70, seed=3, drift_yaw_deg_per_m=0.0, drift_xy_per_m=0.0)
    T = capture.T_odom_sensor.copy()
    T[30] = exp_se3(np.array([0.0, 0.0, np.radians(5.0), 0.5, -0.3, 0.1])) @ T[30]
    core = RefinerCore(apply_flat(RefinerConfig(), {"backend.name": "gicp",
                                                    "keyframes.min_translation_m": 0.1}).validate())
    for i in range(70):
        core.add_odometry(capture.stamps_ns[i], T[i])
        core.add_cloud(capture.stamps_ns[i], capture.clouds_sensor[i])
    core.flush()
    assert core.counters.relocations == 2
    graph = core.graph
    assert len(graph._segment_T) == 2, "the return from the spike started a segment of its own"
    assert graph._segment[29] == 0 and graph._segment[30] == 1 and graph._segment[31:] == [0] * 39
    stamps, T_out = core.trajectory()
    idx = np.searchsorted(capture.stamps_ns, stamps)
    err = np.linalg.norm(T_out[:, :3, 3] - capture.T_world_sensor_gt[idx][:, :3, 3], axis=1)
    assert err[idx > 30].max() < 1.5 * err[idx < 30].max() + 1e-4, (err[idx > 30].max(), err[idx < 30].max())
