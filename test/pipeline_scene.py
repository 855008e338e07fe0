"""Synthetic scenes for the pipeline and node tests: a room of planes seen by a moving sensor.

Everything is seeded and small (a few thousand points per frame) so the tests stay fast. The
odometry drifts by a constant yaw-rate and translation bias, so a refinement that registers
frames against each other ends closer to the ground truth than the odometry.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dsmnet_ros.geometry.se3 import exp_se3, invert, transform_points


def room_points(seed: int = 0, n_per_face: int = 3000) -> np.ndarray:
    """(M, 3) float64 points on a 12 x 8 x 3 m room with a few boxes inside (world frame)."""
    rng = np.random.default_rng(seed)
    faces = []
    lo, hi = np.array([-6.0, -4.0, 0.0]), np.array([6.0, 4.0, 3.0])
    for axis in range(3):
        for value in (lo[axis], hi[axis]):
            pts = rng.uniform(lo, hi, size=(n_per_face, 3))
            pts[:, axis] = value
            faces.append(pts)
    for center, size in (((2.0, 1.0, 0.5), (1.0, 0.6, 1.0)), ((-2.5, -1.5, 0.75), (0.8, 1.2, 1.5)),
                         ((0.5, -2.5, 0.4), (1.5, 0.5, 0.8))):
        c, s = np.array(center), np.array(size)
        for axis in range(3):
            for sign in (-1, 1):
                pts = rng.uniform(c - s / 2, c + s / 2, size=(n_per_face // 4, 3))
                pts[:, axis] = c[axis] + sign * s[axis] / 2
                faces.append(pts)
    return np.concatenate(faces)


@dataclass
class SyntheticCapture:
    """A capture: per frame a stamp, a sensor-frame cloud, the ground-truth and odometry poses."""

    stamps_ns: np.ndarray          # (F,) int64
    clouds_sensor: list[np.ndarray]  # F x (N, 3) float32
    T_world_sensor_gt: np.ndarray   # (F, 4, 4)
    T_odom_sensor: np.ndarray       # (F, 4, 4) drifting odometry


def make_capture(n_frames: int = 30, *, seed: int = 0, period_ns: int = 100_000_000,
                 speed_mps: float = 1.0, points_per_frame: int = 4000, noise_m: float = 0.005,
                 drift_yaw_deg_per_m: float = 1.5, drift_xy_per_m: float = 0.03,
                 start_ns: int = 1_000_000_000) -> SyntheticCapture:
    rng = np.random.default_rng(seed + 1)
    world = room_points(seed)
    stamps = start_ns + period_ns * np.arange(n_frames, dtype=np.int64)
    gt, odom, clouds = [], [], []
    for i in range(n_frames):
        s = speed_mps * i * period_ns / 1e9
        yaw = 0.4 * np.sin(0.3 * s)
        T_gt = exp_se3(np.array([0.0, 0.0, yaw, -3.0 + s, 0.5 * np.sin(0.5 * s), 1.2]))
        gt.append(T_gt)
        T_drift = exp_se3(np.array([0.0, 0.0, np.radians(drift_yaw_deg_per_m) * s,
                                    drift_xy_per_m * s, -drift_xy_per_m * s, 0.0]))
        odom.append(T_drift @ T_gt)
        local = transform_points(invert(T_gt), world)
        visible = np.linalg.norm(local, axis=1) < 8.0
        pick = rng.choice(np.nonzero(visible)[0], size=points_per_frame, replace=False)
        cloud = local[pick] + rng.normal(0.0, noise_m, size=(points_per_frame, 3))
        clouds.append(cloud.astype(np.float32))
    return SyntheticCapture(stamps, clouds, np.array(gt), np.array(odom))


def ate_m(T_est: np.ndarray, T_gt: np.ndarray) -> float:
    """RMSE of translation differences (no alignment: the frames are shared)."""
    return float(np.sqrt(np.mean(np.sum((T_est[:, :3, 3] - T_gt[:, :3, 3]) ** 2, axis=1))))


def make_loop_capture(n_frames: int = 90, *, seed: int = 0, period_ns: int = 100_000_000,
                      radius_m: float = 2.5, speed_mps: float = 2.0, points_per_frame: int = 3000,
                      noise_m: float = 0.005, drift_yaw_deg_per_m: float = 1.0,
                      start_ns: int = 1_000_000_000) -> SyntheticCapture:
    """A lap (and a bit) around a circle in the room, back past the start: a loop closure case.
    The odometry's yaw drifts, so it ends away from where it started."""
    rng = np.random.default_rng(seed + 7)
    world = room_points(seed)
    stamps = start_ns + period_ns * np.arange(n_frames, dtype=np.int64)
    gt, odom, clouds = [], [], []
    T_odom = None
    for i in range(n_frames):
        s = speed_mps * i * period_ns / 1e9
        a = s / radius_m
        T_gt = exp_se3(np.array([0.0, 0.0, a + np.pi / 2, 0.0, 0.0, 0.0]))
        T_gt[:3, 3] = [radius_m * np.cos(a), radius_m * np.sin(a), 1.2]
        if T_odom is None:
            T_odom = T_gt.copy()
        else:
            step = invert(gt[-1]) @ T_gt
            step_m = float(np.linalg.norm(step[:3, 3]))
            T_odom = T_odom @ step @ exp_se3(np.array([0.0, 0.0, np.radians(drift_yaw_deg_per_m) * step_m,
                                                       0.0, 0.0, 0.0]))
        gt.append(T_gt)
        odom.append(T_odom.copy())
        local = transform_points(invert(T_gt), world)
        visible = np.linalg.norm(local, axis=1) < 8.0
        pick = rng.choice(np.nonzero(visible)[0], size=points_per_frame, replace=False)
        clouds.append((local[pick] + rng.normal(0.0, noise_m, size=(points_per_frame, 3))).astype(np.float32))
    return SyntheticCapture(stamps, clouds, np.array(gt), np.array(odom))


@dataclass
class RefinedCapture:
    """A simulated capture refined with the suite's settings for its scene, per keyframe."""

    session: object
    relocate_events: list[str]  # the text of every 'relocate' event
    stamps: np.ndarray  # (K,) keyframe stamps
    frame: np.ndarray  # (K,) their frame indices in the capture
    T_out: np.ndarray  # (K, 4, 4) refined poses
    T_gt: np.ndarray  # (K, 4, 4) ground truth
    T_in: np.ndarray  # (K, 4, 4) the input odometry

    def raw_fscore(self, capture, scene: str) -> tuple[float, float]:
        """F-score of the raw keyframe clouds under the input and the refined poses (the suite's
        tau for ``scene``)."""
        from dsmnet_ros.eval import suite

        tau = suite.FIXED_TAU_M[scene]
        return (suite.raw_fscore(capture, self.stamps, self.T_in, tau, tau / 4),
                suite.raw_fscore(capture, self.stamps, self.T_out, tau, tau / 4))


def refine_sim_capture(capture, scene: str) -> RefinedCapture:
    """Refine ``capture`` (a :class:`dsmnet_ros.eval.benchmark.EvalCapture`) with gicp and the
    suite's config for ``scene`` (:func:`dsmnet_ros.eval.suite.refine_capture`)."""
    from dsmnet_ros.eval import suite

    session, _ = suite.refine_capture(capture, suite.suite_config(scene, "gicp"))
    events = [text for kind, text in session.drain_events() if kind == "relocate"]
    stamps, T_out = session.trajectory()
    frame = np.searchsorted(capture.stamps_ns, stamps)
    return RefinedCapture(session, events, stamps, frame, T_out, capture.T_world_sensor_gt[frame],
                          capture.T_world_sensor_odom[frame])
