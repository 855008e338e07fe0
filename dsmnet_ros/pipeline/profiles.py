"""Settings profiles: one set of keyframe, voxel, window, map and backend values per scale.

A profile is a YAML file in ROS ``ros__parameters`` form, ``config/profiles/<name>.yaml``
(installed under ``share/dsmnet_ros/config/profiles``), so it also serves as a ``--params-file``:

=========  ==================================================================================
profile    for
=========  ==================================================================================
object     an object of about 1 m seen from about 2 m by a sparse LiDAR (the HPMB protocol)
vehicle    a street drive or a KITTI-like sequence
auto       (the default) one of the two, chosen from the first cloud: :func:`choose_profile`
=========  ==================================================================================

Precedence, lowest first: the built-in defaults (:class:`~dsmnet_ros.config.RefinerConfig`,
``config/refiner.yaml``), the profile, the values the user set. A value counts as set by the
user when it differs from the built-in default (:func:`user_set_keys`), or when its key is
passed in ``keep`` or marked with :func:`mark_user_set` (``dsmnet refine-bag --set``). Apply
profiles to a config as the user gave it, never to one that a profile has already changed.

:class:`ProfileHook` is what :class:`~dsmnet_ros.pipeline.core.RefinerCore` calls: it resolves
a named profile up front, makes the ``auto`` choice on the first cloud (reported once as a
``profile`` event and kept across resets), and reports settings that cannot work as
``settings`` events (:func:`settings_warnings`, :class:`KeyframeRateMonitor`).
"""
from __future__ import annotations

import copy
import dataclasses
import functools
import os
import sys
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dsmnet_ros.config import PROFILE_CHOICES, RefinerConfig, apply_flat, flatten, iter_leaves, ros_parameters_section
from dsmnet_ros.errors import ConfigError, InputFileError
from dsmnet_ros.geometry.se3 import invert, rotation_angle_deg

#: the profiles that have a file (``auto`` picks one of them)
PROFILE_NAMES: tuple[str, ...] = tuple(p for p in PROFILE_CHOICES if p != "auto")
#: ``auto`` takes ``object`` when 95% of the first cloud's points lie within this range ...
OBJECT_MAX_RANGE_M = 6.0
#: ... and the scene's bounding-box diagonal (2nd to 98th percentile per axis) is at most this
OBJECT_MAX_DIAGONAL_M = 5.0
#: a map (or keyframe) voxel larger than this fraction of the scene's extent cannot work
MAX_VOXEL_FRACTION_OF_EXTENT = 0.1
#: the keyframe-rate warning: fewer keyframes than this fraction of the moving frames ...
MIN_KEYFRAME_FRACTION = 1.0 / 3.0
#: ... once this many frames were seen while the sensor moved
RATE_CHECK_AFTER_FRAMES = 30
#: a frame moved when its pose is this far (m) or this much turned (deg) from the previous one
MOVING_TRANSLATION_M = 1e-3
MOVING_ROTATION_DEG = 0.05


class ProfileError(ConfigError):
    """A profile is unknown, or its file is missing or invalid (the message names it)."""


# ---- the files -------------------------------------------------------------------------------
def _candidate_dirs() -> list[Path]:
    here = Path(__file__).resolve()
    dirs = []
    if os.environ.get("DSMNET_PROFILES_DIR"):
        dirs.append(Path(os.environ["DSMNET_PROFILES_DIR"]))
    dirs.append(here.parents[2] / "config" / "profiles")  # a source checkout (or symlink install)
    if len(here.parents) > 5:  # <prefix>/lib/pythonX.Y/site-packages/dsmnet_ros/pipeline/profiles.py
        dirs.append(here.parents[5] / "share" / "dsmnet_ros" / "config" / "profiles")
    for prefix in [*os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep), sys.prefix]:
        if prefix:
            dirs.append(Path(prefix) / "share" / "dsmnet_ros" / "config" / "profiles")
    return dirs


def profiles_dir() -> Path:
    """The folder holding ``<profile>.yaml``: ``$DSMNET_PROFILES_DIR``, the source checkout's
    ``config/profiles``, or an install prefix's ``share/dsmnet_ros/config/profiles``."""
    for candidate in _candidate_dirs():
        if all((candidate / f"{name}.yaml").is_file() for name in PROFILE_NAMES):
            return candidate
    raise ProfileError("no profile files found (looked for object.yaml and vehicle.yaml in "
                       + ", ".join(str(d) for d in _candidate_dirs()) + "); set DSMNET_PROFILES_DIR")


def profile_path(name: str) -> Path:
    """Path of profile ``name``'s YAML file."""
    _check_name(name)
    return profiles_dir() / f"{name}.yaml"


def _check_name(name: str) -> None:
    if name not in PROFILE_NAMES:
        raise ProfileError(f"profile={name!r} is unknown (choose from {', '.join(PROFILE_CHOICES)})")


@functools.lru_cache(maxsize=16)
def _read_profile(path: str, mtime_ns: int) -> tuple[tuple[str, Any], ...]:
    import yaml

    try:
        data = yaml.safe_load(Path(path).read_text()) or {}
    except (OSError, yaml.YAMLError) as err:
        raise InputFileError(f"profile file {path} cannot be read: {err}") from err
    flat = flatten(ros_parameters_section(data))
    if "profile" in flat or "backend.name" in flat:
        raise ProfileError(f"profile file {path}: a profile may not set "
                           f"{'profile' if 'profile' in flat else 'backend.name'}")
    try:
        apply_flat(RefinerConfig(), flat).validate()
    except ConfigError as err:
        raise ProfileError(f"profile file {path}: {err}") from err
    return tuple(flat.items())


def load_profile(name: str) -> dict[str, Any]:
    """Profile ``name`` as {dotted config key: value} (checked against the config tree)."""
    path = profile_path(name)
    return dict(_read_profile(str(path), path.stat().st_mtime_ns))


def backend_options(name: str) -> dict[str, dict[str, Any]]:
    """{backend: {option: value}} of profile ``name`` (what the benchmark passes per method)."""
    out: dict[str, dict[str, Any]] = {}
    for key, value in load_profile(name).items():
        parts = key.split(".")
        if parts[0] == "backend" and len(parts) == 3:
            out.setdefault(parts[1], {})[parts[2]] = value
    return out


# ---- applying one ------------------------------------------------------------------------------
#: the attribute of a RefinerConfig that holds keys marked by :func:`mark_user_set`
_USER_SET_ATTR = "_profile_user_set"


def mark_user_set(config: RefinerConfig, keys: Iterable[str]) -> RefinerConfig:
    """Record that the user set ``keys`` (dotted) on ``config``, even where a value equals the
    built-in default, so that no profile replaces them (refine-bag's ``--set``). Kept by copies."""
    setattr(config, _USER_SET_ATTR, set(getattr(config, _USER_SET_ATTR, set())) | set(keys))
    return config


def user_set_keys(config: RefinerConfig) -> set[str]:
    """Dotted keys whose value differs from the built-in default (backend options included),
    plus those marked with :func:`mark_user_set`."""
    from dsmnet_ros.pipeline.backend import make_options

    defaults = {name: value for name, value, _ in iter_leaves(RefinerConfig())}
    out = {name for name, value, _ in iter_leaves(config) if value != defaults.get(name)}
    out |= set(getattr(config, _USER_SET_ATTR, set()))
    for backend in config.backend.options:
        current, default = config.backend.options_for(backend), make_options(backend, None)
        for f in dataclasses.fields(current):
            if getattr(current, f.name) != getattr(default, f.name):
                out.add(f"backend.{backend}.{f.name}")
    return out


def apply_profile(config: RefinerConfig, name: str, *, keep: Iterable[str] = ()) -> RefinerConfig:
    """A validated copy of ``config`` with profile ``name``'s values, except for the keys the user
    set (:func:`user_set_keys`, plus ``keep``). ``config.profile`` is left as it was."""
    protected = user_set_keys(config) | set(keep)
    values = {key: value for key, value in load_profile(name).items() if key not in protected}
    out = copy.deepcopy(config)
    apply_flat(out, values)
    return out.validate()


# ---- choosing one ------------------------------------------------------------------------------
@dataclass(frozen=True)
class SceneStats:
    """What the first cloud says about the scale.

    Attributes:
        n_points: finite points within the input range.
        range_p95_m: 95th percentile of their distance to the sensor.
        extent_m: (3,) 2nd-to-98th percentile extent along x, y, z of the sensor frame.
    """

    n_points: int
    range_p95_m: float
    extent_m: tuple[float, float, float]

    @property
    def diagonal_m(self) -> float:
        return float(np.linalg.norm(self.extent_m))

    @property
    def scene_extent_m(self) -> float:
        """The scene's width: the middle of the three axis extents (a street's height or a
        single wall's thickness does not shrink it)."""
        return float(sorted(self.extent_m)[1])


def scene_stats(points_sensor: np.ndarray, *, min_range_m: float = 0.0,
                max_range_m: float = float("inf")) -> SceneStats:
    """Scale figures of one cloud ``points_sensor`` (N, 3) in its sensor frame."""
    points = np.asarray(points_sensor, dtype=np.float64).reshape(-1, 3)
    points = points[np.all(np.isfinite(points), axis=1)]
    ranges = np.linalg.norm(points, axis=1)
    points = points[(ranges >= min_range_m) & (ranges <= max_range_m)]
    if len(points) == 0:
        return SceneStats(0, 0.0, (0.0, 0.0, 0.0))
    ranges = np.linalg.norm(points, axis=1)
    extent = np.percentile(points, 98, axis=0) - np.percentile(points, 2, axis=0)
    return SceneStats(int(len(points)), float(np.percentile(ranges, 95)),
                      (float(extent[0]), float(extent[1]), float(extent[2])))


def choose_profile(points_sensor: np.ndarray, *, min_range_m: float = 0.0,
                   max_range_m: float = float("inf")) -> tuple[str, str]:
    """(profile name, reason) for a capture whose first cloud is ``points_sensor`` (N, 3).

    ``object`` when 95% of the points are within :data:`OBJECT_MAX_RANGE_M` and the scene's
    diagonal is at most :data:`OBJECT_MAX_DIAGONAL_M`, else ``vehicle``. An HPMB capture (an
    object at 2 m) has a 95th-percentile range of about 2.2 m, a diagonal of about 1.2 m and
    500 to 1000 points a frame; a simulated street about 30 m, 60 m and 18k to 110k points.
    """
    stats = scene_stats(points_sensor, min_range_m=min_range_m, max_range_m=max_range_m)
    figures = (f"95% of the points within {stats.range_p95_m:.1f} m, scene diagonal "
               f"{stats.diagonal_m:.1f} m, {stats.n_points} points in the first cloud")
    if stats.range_p95_m <= OBJECT_MAX_RANGE_M and stats.diagonal_m <= OBJECT_MAX_DIAGONAL_M:
        return "object", f"{figures} (object: range <= {OBJECT_MAX_RANGE_M:g} m and " \
                         f"diagonal <= {OBJECT_MAX_DIAGONAL_M:g} m)"
    return "vehicle", f"{figures} (vehicle: range > {OBJECT_MAX_RANGE_M:g} m or " \
                      f"diagonal > {OBJECT_MAX_DIAGONAL_M:g} m)"


@dataclass(frozen=True)
class ProfileChoice:
    """The profile in force: its name, why, and whether ``auto`` chose it."""

    name: str
    reason: str
    auto: bool

    def describe(self) -> str:
        """One line for logs, /diagnostics and refine-bag's summary."""
        return f"{self.name} (auto: {self.reason})" if self.auto else f"{self.name} ({self.reason})"


# ---- settings that cannot work -------------------------------------------------------------------
def settings_warnings(config: RefinerConfig, stats: SceneStats) -> list[str]:
    """Warnings for voxels too coarse for the scene seen in the first cloud."""
    if stats.n_points == 0:
        return []
    limit = MAX_VOXEL_FRACTION_OF_EXTENT * stats.scene_extent_m
    out = []
    for key, value in (("map.voxel_size_m", config.map.voxel_size_m),
                       ("keyframes.voxel_size_m", config.keyframes.voxel_size_m)):
        if value > limit:
            out.append(f"{key}={value:g} is larger than a tenth of the scene's extent "
                       f"({stats.scene_extent_m:.2f} m): the map keeps too few points of it; "
                       f"use profile 'object' or {key} <= {limit:.3g}")
    return out


class KeyframeRateMonitor:
    """Warns once when fewer than a third of the frames become keyframes while the sensor moves:
    the keyframe thresholds are too coarse for the motion, and the windows skip most data."""

    def __init__(self) -> None:
        self.moving_frames = 0
        self.moving_keyframes = 0
        self.warned = False
        self._last_T: np.ndarray | None = None
        self._last_moving = False
        self._last_keyframes: int | None = None

    def observe(self, T_odom_sensor: np.ndarray, keyframes_so_far: int,
                config: RefinerConfig) -> str | None:
        """Called once per frame before keyframe selection; ``keyframes_so_far`` counts the
        keyframes taken before this frame. Returns the warning, once."""
        if self._last_keyframes is not None and self._last_moving and keyframes_so_far > self._last_keyframes:
            self.moving_keyframes += 1
        moving = False
        if self._last_T is not None:
            delta = invert(self._last_T) @ T_odom_sensor
            moving = bool(np.linalg.norm(delta[:3, 3]) > MOVING_TRANSLATION_M
                          or rotation_angle_deg(delta[:3, :3]) > MOVING_ROTATION_DEG)
        self.moving_frames += int(moving)
        self._last_T = np.array(T_odom_sensor, dtype=np.float64)
        self._last_moving, self._last_keyframes = moving, keyframes_so_far
        if self.warned or self.moving_frames < RATE_CHECK_AFTER_FRAMES:
            return None
        if self.moving_keyframes >= MIN_KEYFRAME_FRACTION * (self.moving_frames - 1):
            return None  # the newest moving frame is not decided yet
        self.warned = True
        k = config.keyframes
        return (f"only {self.moving_keyframes} of {self.moving_frames - 1} frames became keyframes while "
                f"the sensor moved (keyframes.min_translation_m={k.min_translation_m:g}, "
                f"min_rotation_deg={k.min_rotation_deg:g}): the windows skip most of the data; "
                f"lower the thresholds or use profile 'object' for an object capture")


# ---- the core's hook -----------------------------------------------------------------------------
class ProfileHook:
    """The profile logic of :class:`~dsmnet_ros.pipeline.core.RefinerCore`, kept out of it.

    ``resolve(config)`` gives the config to run with; ``observe(...)`` runs once per frame before
    keyframe selection and returns a new config when ``auto`` has just chosen; ``drain_events()``
    gives (kind, message) pairs for the core's event log.
    """

    def __init__(self) -> None:
        self._auto_choice: ProfileChoice | None = None
        self._profile = "auto"
        self._stats: SceneStats | None = None
        self._rate = KeyframeRateMonitor()
        self._events: list[tuple[str, str]] = []

    @property
    def choice(self) -> ProfileChoice | None:
        """The profile in force (None while ``auto`` has seen no cloud)."""
        if self._profile == "auto":
            return self._auto_choice
        return ProfileChoice(self._profile, "set by the profile parameter", auto=False)

    def resolve(self, config: RefinerConfig) -> RefinerConfig:
        """``config`` (as the user gave it) with its profile applied: a named one at once, ``auto``
        once it has chosen (before that ``config`` is returned unchanged)."""
        self._profile = config.profile
        name = self._auto_choice.name if config.profile == "auto" and self._auto_choice else config.profile
        return config if name == "auto" else apply_profile(config, name)

    def observe(self, config: RefinerConfig, points_sensor: np.ndarray, T_odom_sensor: np.ndarray,
                keyframes_so_far: int) -> RefinerConfig | None:
        """One frame (sensor frame, before keyframe selection). Returns the config to switch to
        when ``auto`` chooses on this (the first) frame, else None."""
        new_config = None
        if self._stats is None:
            self._stats = scene_stats(points_sensor, min_range_m=config.input.min_range_m,
                                      max_range_m=config.input.max_range_m)
            if config.profile == "auto" and self._auto_choice is None and self._stats.n_points:
                name, reason = choose_profile(points_sensor, min_range_m=config.input.min_range_m,
                                              max_range_m=config.input.max_range_m)
                try:
                    new_config = apply_profile(config, name)
                except ConfigError as err:  # the user's values conflict with the profile's
                    self._events.append(("settings", f"profile auto chose {name!r} but cannot apply it "
                                                     f"({err}); the settings stay as given"))
                else:
                    self._auto_choice = ProfileChoice(name, reason, auto=True)
                    self._events.append(("profile", f"profile auto -> {name}: {reason}"))
            for warning in settings_warnings(new_config or config, self._stats):
                self._events.append(("settings", warning))
        rate_warning = self._rate.observe(T_odom_sensor, keyframes_so_far, new_config or config)
        if rate_warning:
            self._events.append(("settings", rate_warning))
        return new_config

    def drain_events(self) -> list[tuple[str, str]]:
        events, self._events = self._events, []
        return events
