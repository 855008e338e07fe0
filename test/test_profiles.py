"""Settings profiles (issue 16): files, precedence, the auto choice and the settings warnings."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dsmnet_ros.config import RefinerConfig, config_from_dict, flatten, load_config, ros_parameters_section
from dsmnet_ros.errors import ConfigError
from dsmnet_ros.geometry.se3 import exp_se3
from dsmnet_ros.pipeline import profiles
from dsmnet_ros.pipeline.core import RefinerCore

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def hpmb():
    from dsmnet_ros.sim.capture import simulate_hpmb

    return simulate_hpmb("chair", sensor="vlp16", seed=10_000, odometry="gt", n_groups=2)


@pytest.fixture(scope="module")
def street():
    from dsmnet_ros.sim.capture import simulate_vehicle

    return simulate_vehicle(sensor="vlp16", seed=0, odometry="gt", n_frames=3)


def _drive(core: RefinerCore, capture) -> RefinerCore:
    for k, (stamp, points) in enumerate(zip(capture.stamps_ns, capture.frames_xyz())):
        core.add_odometry(int(stamp), capture.T_world_sensor_odom[k])
        core.add_cloud(int(stamp), points)
    core.flush()
    return core


def _config(**flat) -> RefinerConfig:
    return config_from_dict({"backend.name": "passthrough", "sync.max_pending_clouds": 1000, **flat})


# ---- files -------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", profiles.PROFILE_NAMES)
def test_profile_files_are_ros_parameter_files_of_the_config_tree(name):
    path = REPO / "config" / "profiles" / f"{name}.yaml"
    assert profiles.profile_path(name) == path
    import yaml

    data = yaml.safe_load(path.read_text())
    assert "ros__parameters" in data["refiner"]  # usable as --params-file
    config = load_config(path)  # every key is a config leaf with a valid value
    flat = profiles.load_profile(name)
    assert flat == flatten(ros_parameters_section(data))
    # the profile sets keyframes, voxels, window, map and per-backend options at once
    for key in ("keyframes.min_translation_m", "keyframes.min_rotation_deg", "keyframes.voxel_size_m",
                "window.size", "window.stride", "map.voxel_size_m", "backend.gicp.downsampling_m",
                "backend.mls.search_radius", "backend.balm.voxel_size", "backend.passthrough.voxel_size_m"):
        assert key in flat, key
    assert config.map.voxel_size_m == flat["map.voxel_size_m"]


def test_both_profiles_set_the_same_keys_and_differ_in_scale():
    obj, veh = profiles.load_profile("object"), profiles.load_profile("vehicle")
    assert set(obj) == set(veh)
    assert obj["map.voxel_size_m"] <= 0.01 < veh["map.voxel_size_m"]
    assert obj["keyframes.min_translation_m"] < 0.05 < veh["keyframes.min_translation_m"]


def test_unknown_profile_is_a_config_error():
    with pytest.raises(ConfigError, match="profile='street'"):
        config_from_dict({"profile": "street"})
    with pytest.raises(ConfigError, match="unknown"):
        profiles.load_profile("auto")


# ---- precedence ----------------------------------------------------------------------------------
def test_explicit_values_override_the_profile():
    user = _config(**{"map.voxel_size_m": 0.02, "backend.balm.voxel_size": 0.2})
    applied = profiles.apply_profile(user, "object")
    obj = profiles.load_profile("object")
    assert applied.map.voxel_size_m == 0.02                       # the user's
    assert applied.backend.options_for("balm").voxel_size == 0.2  # the user's
    assert applied.backend.options_for("balm").max_depth == obj["backend.balm.max_depth"]
    assert applied.keyframes.min_translation_m == obj["keyframes.min_translation_m"]
    assert user.map.voxel_size_m == 0.02 and user.keyframes.min_translation_m == 0.5  # not mutated
    # keep= protects a value equal to the built-in default (refine-bag --set)
    kept = profiles.apply_profile(_config(), "object", keep={"keyframes.min_translation_m"})
    assert kept.keyframes.min_translation_m == RefinerConfig().keyframes.min_translation_m


def test_named_profile_applies_in_the_core_at_once(hpmb):
    core = RefinerCore(_config(profile="object", **{"window.size": 7}))
    obj = profiles.load_profile("object")
    assert core.config.map.voxel_size_m == obj["map.voxel_size_m"]
    assert core.config.window.size == 7
    assert core.profile_choice.name == "object" and not core.profile_choice.auto
    _drive(core, hpmb)
    assert not [e for e in core.drain_events() if e[0] == "profile"]  # nothing to announce


# ---- auto ----------------------------------------------------------------------------------------
def test_choose_profile_object_for_hpmb_and_vehicle_for_a_street(hpmb, street):
    name, reason = profiles.choose_profile(hpmb.frames_xyz()[0])
    assert name == "object" and "m" in reason
    name, reason = profiles.choose_profile(street.frames_xyz()[0])
    assert name == "vehicle"


def test_auto_picks_object_for_an_hpmb_capture_in_the_core(hpmb):
    core = RefinerCore(_config())
    assert core.config.profile == "auto" and core.profile_choice is None
    _drive(core, hpmb)
    assert core.profile_choice.name == "object" and core.profile_choice.auto
    assert core.config.map.voxel_size_m == profiles.load_profile("object")["map.voxel_size_m"]
    # every rail/turntable step is a keyframe, and the map keeps thousands of points
    assert core.counters.keyframes == len(hpmb.stamps_ns)
    assert len(core.map_points()) > 2000
    events = core.drain_events()
    chosen = [m for k, m in events if k == "profile"]
    assert len(chosen) == 1 and "object" in chosen[0]
    assert not [m for k, m in events if k == "settings"]


def test_auto_picks_vehicle_for_a_street_drive_in_the_core(street):
    core = _drive(RefinerCore(_config()), street)
    assert core.profile_choice.name == "vehicle" and core.profile_choice.auto
    assert core.config.keyframes.min_rotation_deg == profiles.load_profile("vehicle")["keyframes.min_rotation_deg"]
    assert [k for k, _ in core.drain_events()].count("profile") == 1


def test_auto_choice_survives_a_reset_and_a_config_change(hpmb):
    core = _drive(RefinerCore(_config()), hpmb)
    core.reset("test")
    assert core.profile_choice.name == "object"
    core.set_config(_config(**{"output.log_throttle_s": 1.0}))  # a raw config, as the node sends
    assert core.config.map.voxel_size_m == profiles.load_profile("object")["map.voxel_size_m"]
    assert core.config.output.log_throttle_s == 1.0
    core.set_config(_config(profile="vehicle"))
    assert core.profile_choice.name == "vehicle"
    assert core.config.map.voxel_size_m == profiles.load_profile("vehicle")["map.voxel_size_m"]


# ---- warnings ------------------------------------------------------------------------------------
def test_a_map_voxel_too_large_for_the_scene_warns_once(hpmb):
    core = _drive(RefinerCore(_config(profile="vehicle")), hpmb)
    warnings = [m for k, m in core.drain_events() if k == "settings"]
    assert any(m.startswith("map.voxel_size_m=0.1 ") for m in warnings)
    assert len([m for m in warnings if m.startswith("map.voxel_size_m")]) == 1


def test_few_keyframes_while_moving_warns_once():
    """A sensor creeping 5 cm a frame with 0.5 m keyframes: one keyframe in ten frames."""
    rng = np.random.default_rng(0)
    wall = np.column_stack([rng.uniform(-20, 20, 3000), np.full(3000, 8.0), rng.uniform(0, 3, 3000)])
    core = RefinerCore(_config(profile="vehicle"))
    for i in range(60):
        T = exp_se3(np.array([0.0, 0.0, 0.0, 0.05 * i, 0.0, 0.0]))
        stamp = 1_000_000_000 + i * 100_000_000
        core.add_odometry(stamp, T)
        core.add_cloud(stamp, (wall - T[:3, 3]).astype(np.float32))
    core.flush()
    warnings = [m for k, m in core.drain_events() if k == "settings" and "keyframes while" in m]
    assert len(warnings) == 1
    assert "min_translation_m=0.5" in warnings[0]


def test_a_still_sensor_does_not_warn_about_keyframes():
    rng = np.random.default_rng(1)
    wall = np.column_stack([rng.uniform(-20, 20, 3000), np.full(3000, 8.0), rng.uniform(0, 3, 3000)])
    core = RefinerCore(_config(profile="vehicle", **{"keyframes.max_interval_s": 0.0}))
    for i in range(60):
        stamp = 1_000_000_000 + i * 100_000_000
        core.add_odometry(stamp, np.eye(4))
        core.add_cloud(stamp, wall.astype(np.float32))
    core.flush()
    assert core.counters.keyframes == 1
    assert not [m for k, m in core.drain_events() if k == "settings"]


# ---- the benchmark reads the same files -----------------------------------------------------------
def test_benchmark_settings_come_from_the_profile_files():
    from dsmnet_ros.config import to_flat
    from dsmnet_ros.eval import benchmark as bench

    backends = ["passthrough", "gicp", "mls", "balm"]
    for scale, options in (("object", bench.OBJECT_OPTIONS), ("vehicle", bench.VEHICLE_OPTIONS)):
        from_file = profiles.backend_options(scale)
        for backend in ("passthrough", "mls", "balm"):
            assert options[backend] == from_file[backend]
        # the benchmark's config of the scale holds every value of the profile file ...
        settings = to_flat(bench.scale_config(scale), backends=backends)
        for key, value in profiles.load_profile(scale).items():
            assert settings[key] == value, key
        # ... and the built-in default elsewhere
        defaults = to_flat(RefinerConfig(), backends=backends)
        assert {k for k in defaults if settings[k] != defaults[k]} - {"profile"} <= set(profiles.load_profile(scale))
    config = bench.BenchmarkConfig()
    assert to_flat(config.pipeline, backends=backends) == to_flat(bench.scale_config("object"), backends=backends)
    assert config.vehicle_pipeline.map.voxel_size_m == profiles.load_profile("vehicle")["map.voxel_size_m"]
    assert config.options("vehicle")["balm"] == bench.VEHICLE_OPTIONS["balm"]


def test_benchmark_hand_set_settings_are_used_as_given():
    """A hand-set value equal to the built-in default still beats the profile's (the core's
    profile counts it as set by the user)."""
    from dsmnet_ros.eval import benchmark as bench

    settings = bench.scale_config("object")
    settings.map.voxel_size_m = RefinerConfig().map.voxel_size_m  # 0.1, the profile says 0.004
    config = bench.refiner_config("none", {}, settings, "object")
    assert profiles.apply_profile(config, "object").map.voxel_size_m == 0.1
    auto = bench.refiner_config("none", {}, None, "object")
    assert profiles.apply_profile(auto, "object").map.voxel_size_m == 0.004


@pytest.mark.parametrize("method", ["none", "mls"])
def test_benchmark_auto_equals_the_hand_set_settings_on_an_hpmb_capture(hpmb, method):
    from dsmnet_ros.eval import benchmark as bench

    capture = bench.eval_capture(hpmb, "chair#10000/vlp16")
    backend = bench.METHOD_BACKENDS[method]
    hand = bench.run_method(capture, method, bench.OBJECT_OPTIONS[backend], bench.scale_config("object"), "object")
    auto = bench.run_method(capture, method, {}, None, "auto")
    assert auto.profile == "object"
    np.testing.assert_allclose(auto.T_world_sensor, hand.T_world_sensor)
    np.testing.assert_allclose(auto.points_world, hand.points_world)
