"""Sensor models against their specifications, and range statistics on a flat wall."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from dsmnet_ros.errors import ConfigError
from dsmnet_ros.geometry.se3 import make_T
from dsmnet_ros.sim.raycast import RayScene, scan, xyz
from dsmnet_ros.sim.sensors import SENSOR_NAMES, get_sensor

SPECS = {
    # name: (beams, lowest deg, highest deg, azimuth step deg, range sigma m, max range m)
    "vlp16": (16, -15.0, 15.0, 0.2, 0.03, 100.0),
    "xt32": (32, -16.0, 15.0, 0.18, 0.01, 120.0),
    "hdl64": (64, -24.333, 2.0, 0.18, 0.02, 120.0),
}


@pytest.mark.parametrize("name", sorted(SPECS))
def test_beam_layout_matches_specification(name):
    beams, lo, hi, step, sigma, max_range = SPECS[name]
    sensor = get_sensor(name)
    assert sensor.n_beams == beams
    assert min(sensor.elevations_deg) == pytest.approx(lo, abs=1e-3)
    assert max(sensor.elevations_deg) == pytest.approx(hi, abs=1e-3)
    assert list(sensor.elevations_deg) == sorted(sensor.elevations_deg)  # ring 0 is the lowest laser
    assert sensor.azimuth_step_deg == step and sensor.range_sigma_m == sigma and sensor.max_range_m == max_range
    assert sensor.rate_hz == 10.0
    assert sensor.n_azimuths == round(360 / step)
    if name == "vlp16":
        assert np.allclose(sensor.elevations_deg, np.arange(-15, 16, 2))
    if name == "xt32":
        assert np.allclose(np.diff(sensor.elevations_deg), 1.0)


@pytest.mark.parametrize("name", SENSOR_NAMES)
def test_rays_ring_ids_and_times(name):
    sensor = get_sensor(name)
    window = None if name != "reference" else (-10.0, 10.0)  # the dense scanner has 3.2e7 rays per turn
    directions, ring, time_s = sensor.rays(window)
    n_columns = sensor.n_azimuths if window is None else len(np.unique(np.round(np.degrees(
        np.arctan2(directions[:, 1], directions[:, 0])), 6)))
    assert len(directions) == sensor.n_beams * n_columns
    assert np.allclose(np.linalg.norm(directions, axis=1), 1.0)
    elevation = np.degrees(np.arcsin(directions[:, 2]))
    assert np.allclose(elevation, np.asarray(sensor.elevations_deg)[ring], atol=1e-9)
    assert np.bincount(ring, minlength=sensor.n_beams).min() == n_columns
    assert time_s.min() >= 0.0 and time_s.max() < sensor.period_s
    # firing order: time grows with azimuth, all lasers of a column fire together
    assert np.all(np.diff(time_s) >= 0)


def _room(half_size: float) -> RayScene:
    # a closed box around the sensor: every ray hits a wall (normals point inwards or outwards:
    # intensity uses |cos| so either is fine)
    return RayScene(trimesh.creation.box(extents=[2 * half_size] * 3))


@pytest.mark.parametrize("name", ["vlp16", "xt32", "hdl64"])
def test_full_revolution_point_count_and_rings_inside_a_room(name):
    sensor = get_sensor(name)
    rng = np.random.default_rng(0)
    cloud = scan(_room(8.0), sensor, np.eye(4), rng, dropout=False, windowed=False)
    assert len(cloud) == sensor.n_rays  # nothing lost without dropout, every ray hits a wall
    assert cloud.dtype.names == ("x", "y", "z", "intensity", "ring", "time")
    assert np.bincount(cloud["ring"], minlength=sensor.n_beams).tolist() == [sensor.n_azimuths] * sensor.n_beams
    points = xyz(cloud)
    elevation = np.degrees(np.arctan2(points[:, 2], np.hypot(points[:, 0], points[:, 1])))
    # range noise moves points along their rays, never across: the elevation gives the ring back
    assert np.allclose(elevation, np.asarray(sensor.elevations_deg)[cloud["ring"]], atol=1e-4)
    with_dropout = scan(_room(8.0), sensor, np.eye(4), np.random.default_rng(0))
    lost = 1 - len(with_dropout) / sensor.n_rays
    assert abs(lost - sensor.dropout_prob) < 5 * np.sqrt(sensor.dropout_prob / sensor.n_rays) + 1e-3


@pytest.mark.parametrize("name", ["vlp16", "xt32"])
def test_flat_wall_range_mean_and_sigma(name):
    sensor = get_sensor(name)
    distance = 6.0
    wall = RayScene(trimesh.creation.box(extents=[0.1, 40.0, 40.0],
                                         transform=make_T(translation=np.array([distance + 0.05, 0, 0]))))
    rng = np.random.default_rng(1234)
    cloud = scan(wall, sensor, np.eye(4), rng, dropout=False)
    points = xyz(cloud)
    ranges = np.linalg.norm(points, axis=1)
    true_ranges = distance / (points[:, 0] / ranges)  # plane x = d along each ray's direction
    residual = ranges - true_ranges
    n = len(residual)
    assert n > 2000
    assert abs(residual.mean()) < 4 * sensor.range_sigma_m / np.sqrt(n)
    # sample std of n Gaussian draws: relative standard error 1 / sqrt(2 (n - 1))
    assert residual.std(ddof=1) == pytest.approx(sensor.range_sigma_m, rel=5 / np.sqrt(2 * (n - 1)))
    # the points lie on the wall up to noise along rays that meet it nearly head-on
    assert np.abs(points[:, 0] - distance).max() < 6 * sensor.range_sigma_m


def test_max_range_drops_far_walls():
    sensor = get_sensor("vlp16")
    far_wall = RayScene(trimesh.creation.box(extents=[0.1, 400.0, 400.0],
                                             transform=make_T(translation=np.array([150.0, 0, 0]))))
    near_wall = RayScene(trimesh.creation.box(extents=[0.1, 400.0, 400.0],
                                              transform=make_T(translation=np.array([90.0, 0, 0]))))
    assert len(scan(far_wall, sensor, np.eye(4), np.random.default_rng(0))) == 0
    assert len(scan(near_wall, sensor, np.eye(4), np.random.default_rng(0))) > 1000


def test_noise_is_seeded_and_configurable():
    sensor = get_sensor("vlp16")
    room = _room(5.0)
    a = scan(room, sensor, np.eye(4), np.random.default_rng(7))
    b = scan(room, sensor, np.eye(4), np.random.default_rng(7))
    c = scan(room, sensor, np.eye(4), np.random.default_rng(8))
    assert a.tobytes() == b.tobytes()
    assert len(a) != len(c) or a.tobytes() != c.tobytes()
    quiet = scan(room, sensor.with_overrides(range_sigma_m=0.0), np.eye(4), np.random.default_rng(7), dropout=False)
    r = np.linalg.norm(xyz(quiet), axis=1)
    assert r.min() >= 5.0 - 1e-4  # noise-free points on the walls: the nearest wall is 5 m away


def test_windowed_scan_gives_the_same_hits():
    sensor = get_sensor("xt32").with_overrides(dropout_prob=0.0, range_sigma_m=0.0)
    box = RayScene(trimesh.creation.box(extents=[0.5, 0.8, 0.6],
                                        transform=make_T(translation=np.array([3.0, 0.5, 0.0]))))
    full = scan(box, sensor, np.eye(4), np.random.default_rng(0), windowed=False)
    windowed = scan(box, sensor, np.eye(4), np.random.default_rng(0), windowed=True)
    assert len(full) == len(windowed) > 100
    order_full = np.lexsort((full["ring"], full["time"]))
    order_win = np.lexsort((windowed["ring"], windowed["time"]))
    assert np.allclose(xyz(full)[order_full], xyz(windowed)[order_win], atol=1e-6)


def test_bad_sensor_inputs_raise_config_errors():
    with pytest.raises(ConfigError, match="sensor='vlp32'"):
        get_sensor("vlp32")
    with pytest.raises(ConfigError, match="dropout_prob"):
        get_sensor("vlp16").with_overrides(dropout_prob=1.5)
    with pytest.raises(ConfigError, match="unknown fields"):
        get_sensor("vlp16").with_overrides(beams=3)


@pytest.mark.parametrize("name", ["bicycle", "lamp", "plant"])
def test_occupancy_mask_keeps_every_hit_of_thin_objects(name):
    # the fast path (window + surface-sample occupancy mask) against casting every ray of the turn
    from dsmnet_ros.sim.objects import make_object
    from dsmnet_ros.sim.trajectories import hpmb_viewpoint

    scene = RayScene(make_object(name, 11))
    dense = get_sensor("reference").with_overrides(
        elevations_deg=tuple(float(e) for e in np.arange(-30.0, 30.01, 0.2)), azimuth_step_deg=0.2)
    from dsmnet_ros.sim.raycast import _occupied_rays

    for turn in (0.0, 130.0):
        T = hpmb_viewpoint(turn_deg=turn, rail_offset_m=0.3, distance_m=2.0, sensor_height_m=0.5)
        full = scan(scene, dense, T, np.random.default_rng(0), noise=False, dropout=False, windowed=False)
        fast = scan(scene, dense, T, np.random.default_rng(0), noise=False, dropout=False)
        assert len(full) > 1000 and full.tobytes() == fast.tobytes()
        mask = _occupied_rays(scene, T, dense.rays()[0])
        assert mask is not None and mask.mean() < 0.1  # the fast path did skip most rays
