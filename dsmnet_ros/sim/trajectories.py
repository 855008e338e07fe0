"""Sensor trajectories: the HPMB rail-and-turntable protocol, a driving trajectory and a corridor walk.

HPMB protocol (see docs/SIMULATOR.md). The world frame is the object's (turntable) frame: the
object stands on z = 0 around the turntable axis (the world z axis). In the lab, the sensor
looks along +x at the axis from ``distance_m`` away, at height ``sensor_height_m``, and slides on
a rail parallel to the lab y axis, centred in front of the object. Frame k belongs to rail group
g = k // turns_per_group; the turntable has turned k * turn_step_deg when frame k is taken.
Turning the object by +a about z is, in the object frame, the sensor orbiting by -a:
``T_world_sensor = Rz(-a) @ T_lab_sensor``.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from dsmnet_ros.errors import ConfigError
from dsmnet_ros.geometry.se3 import make_T


def rot_z(angle_deg: float) -> np.ndarray:
    """(4, 4) rotation about z by ``angle_deg``."""
    return make_T(Rotation.from_euler("z", angle_deg, degrees=True).as_matrix())


def hpmb_viewpoint(*, turn_deg: float, rail_offset_m: float, distance_m: float, sensor_height_m: float,
                   ) -> np.ndarray:
    """(4, 4) T_world_sensor of one HPMB-like viewpoint (world = turntable/object frame)."""
    T_lab_sensor = make_T(translation=np.array([-distance_m, rail_offset_m, sensor_height_m]))
    return rot_z(-turn_deg) @ T_lab_sensor


def hpmb_poses(*, n_groups: int = 18, turns_per_group: int = 5, rail_step_m: float = 0.05,
               turn_step_deg: float = 5.0, distance_m: float = 2.0, sensor_height_m: float = 0.5,
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The HPMB capture protocol.

    Returns:
        T_world_sensor (K, 4, 4) with K = n_groups * turns_per_group,
        group (K,) int rail group index, turn_deg (K,) turntable angle of each frame.
    """
    if n_groups < 1 or turns_per_group < 1:
        raise ConfigError(f"n_groups={n_groups} and turns_per_group={turns_per_group} must be >= 1")
    if distance_m <= 0:
        raise ConfigError(f"distance_m={distance_m} must be > 0")
    k = np.arange(n_groups * turns_per_group)
    group = k // turns_per_group
    rail = (group - (n_groups - 1) / 2.0) * rail_step_m
    turn = k * turn_step_deg
    poses = np.stack([hpmb_viewpoint(turn_deg=float(a), rail_offset_m=float(y), distance_m=distance_m,
                                     sensor_height_m=sensor_height_m) for a, y in zip(turn, rail)])
    return poses, group, turn.astype(np.float64)


def drive_distances(n_frames: int, *, speed_mps: float, rate_hz: float = 10.0,
                    start_accel_mps2: float = 2.5) -> np.ndarray:
    """(n_frames,) distance along the road at each frame: constant acceleration from rest up to
    ``speed_mps``, then constant speed (``start_accel_mps2 = 0``: constant speed throughout)."""
    t = np.arange(n_frames) / rate_hz
    if start_accel_mps2 <= 0:
        return t * speed_mps
    t_ramp = speed_mps / start_accel_mps2
    return np.where(t < t_ramp, 0.5 * start_accel_mps2 * t**2, speed_mps * (t - t_ramp / 2))


def driving_poses(centreline_xy: np.ndarray, *, n_frames: int, speed_mps: float, rate_hz: float = 10.0,
                  sensor_height_m: float = 1.73, sway_deg: float = 0.5, seed: int = 0,
                  start_accel_mps2: float = 2.5) -> np.ndarray:
    """Poses of a vehicle driving along a polyline at constant speed.

    Args:
        centreline_xy: (P, 2) polyline in the world frame (metres), long enough for the drive.

        start_accel_mps2: the drive starts from rest and accelerates at this rate up to
            ``speed_mps`` (0: start at full speed). Odometry starts from a zero-velocity
            prediction, as on a real car leaving the kerb.
        sway_deg: amplitude of the body's pitch and roll on its suspension (two seeded sinusoids
            of 1.2 to 2.5 s period each, plus 2 cm of heave). A perfectly rigid, level platform
            over flat ground would give identical ground rings in every scan, which pins
            point-to-point odometry to zero motion; real vehicles sway.

    Returns:
        T_world_sensor (n_frames, 4, 4): the sensor near ``sensor_height_m``, x along the
        direction of travel, z up.
    """
    pts = np.asarray(centreline_xy, dtype=np.float64)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    arclen = np.concatenate([[0.0], np.cumsum(seg)])
    s = drive_distances(n_frames, speed_mps=speed_mps, rate_hz=rate_hz, start_accel_mps2=start_accel_mps2)
    if s[-1] > arclen[-1] - 1.0:
        raise ConfigError(f"n_frames={n_frames} at {speed_mps} m/s needs {s[-1]:.0f} m of road, "
                          f"the scene has {arclen[-1]:.0f} m")
    x = np.interp(s, arclen, pts[:, 0])
    y = np.interp(s, arclen, pts[:, 1])
    ahead = np.minimum(s + 1.0, arclen[-1])
    yaw = np.arctan2(np.interp(ahead, arclen, pts[:, 1]) - y, np.interp(ahead, arclen, pts[:, 0]) - x)
    rng = np.random.default_rng([0x5A7, int(seed)])
    t = np.arange(n_frames) / rate_hz
    def sway(amplitude: float) -> np.ndarray:
        return amplitude * np.sin(2 * np.pi * t / rng.uniform(1.2, 2.5) + rng.uniform(0, 2 * np.pi))
    pitch, roll, heave = sway(sway_deg), sway(sway_deg * 0.7), sway(0.02)
    return np.stack([make_T(Rotation.from_euler("zyx", [a, p, r], degrees=False).as_matrix(),
                            np.array([xi, yi, sensor_height_m + h]))
                     for xi, yi, a, p, r, h in zip(x, y, yaw, np.radians(pitch), np.radians(roll), heave)])


def corridor_poses(*, n_frames: int, speed_mps: float, rate_hz: float = 10.0, start_x_m: float = 5.0,
                   sensor_height_m: float = 0.8, wobble_m: float = 0.05, wobble_yaw_deg: float = 0.5,
                   sway_deg: float = 0.2, seed: int = 0, start_accel_mps2: float = 1.0) -> np.ndarray:
    """Poses of a robot (or a walking person) going down a corridor along +x.

    The platform starts from rest at ``x = start_x_m`` on the corridor's axis (y = 0), accelerates
    at ``start_accel_mps2`` up to ``speed_mps`` and keeps that speed. It wobbles sideways: the
    lateral offset is two seeded sinusoids of the distance travelled (wavelengths 6 to 12 m and 4
    to 8 m, amplitudes ``wobble_m`` and half of it), the heading follows that path and adds a
    seeded yaw wobble of ``wobble_yaw_deg`` (period 1.5 to 4 s); pitch and roll sway by
    ``sway_deg``.

    Returns:
        T_world_sensor (n_frames, 4, 4): the sensor near ``sensor_height_m``, x forward, z up.
    """
    if n_frames < 1:
        raise ConfigError(f"n_frames={n_frames} must be >= 1")
    if not speed_mps > 0:
        raise ConfigError(f"speed_mps={speed_mps} must be > 0")
    s = drive_distances(n_frames, speed_mps=speed_mps, rate_hz=rate_hz, start_accel_mps2=start_accel_mps2)
    t = np.arange(n_frames) / rate_hz
    rng = np.random.default_rng([0xC0A, int(seed)])
    waves = [(wobble_m, rng.uniform(6.0, 12.0), rng.uniform(0, 2 * np.pi)),
             (wobble_m / 2, rng.uniform(4.0, 8.0), rng.uniform(0, 2 * np.pi))]
    y = sum(a * np.sin(2 * np.pi * s / lam + phase) for a, lam, phase in waves)
    dy_ds = sum(a * 2 * np.pi / lam * np.cos(2 * np.pi * s / lam + phase) for a, lam, phase in waves)

    def sway(amplitude: float, lo: float, hi: float) -> np.ndarray:
        return amplitude * np.sin(2 * np.pi * t / rng.uniform(lo, hi) + rng.uniform(0, 2 * np.pi))

    yaw = np.arctan(dy_ds) + np.radians(sway(wobble_yaw_deg, 1.5, 4.0))
    pitch, roll, heave = np.radians(sway(sway_deg, 1.0, 2.0)), np.radians(sway(sway_deg, 1.0,
                                                                               2.0)), sway(0.01, 0.5, 1.0)
    return np.stack([make_T(Rotation.from_euler("zyx", [a, p, r]).as_matrix(),
                            np.array([start_x_m + si, yi, sensor_height_m + h]))
                     for si, yi, a, p, r, h in zip(s, y, yaw, pitch, roll, heave)])
