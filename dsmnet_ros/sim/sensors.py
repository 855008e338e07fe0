"""Spinning-LiDAR sensor models with the manufacturers' beam layouts.

A :class:`SensorModel` describes one rotating multi-beam LiDAR: the elevation of each laser
(ring), the azimuth step of one revolution, the rotation rate, range noise, dropout and range
limits. Its rays are expressed in the sensor frame (x forward, y left, z up, as in ROS REP 103):
a ray of elevation ``e`` and azimuth ``a`` points along
``(cos e cos a, cos e sin a, sin e)``.

The ray order mimics a firing sequence: azimuth-major (one column of all lasers per azimuth
step), azimuth increasing from -180 deg, so the per-ray ``time`` offset grows with the ray index
over one revolution period.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from dsmnet_ros.errors import ConfigError


@dataclass(frozen=True)
class SensorModel:
    """One spinning LiDAR.

    Attributes:
        name: registry name ('vlp16', 'xt32', 'hdl64', 'reference').
        elevations_deg: (B,) elevation of each laser in degrees; index = ring id.
        azimuth_step_deg: horizontal angular step of one revolution in degrees.
        rate_hz: revolutions per second (the frame rate).
        range_sigma_m: standard deviation of the Gaussian range noise in metres.
        max_range_m / min_range_m: returns outside [min, max] are dropped.
        dropout_prob: probability that a return is lost independently of geometry.
        grazing_dropout_cos: returns whose |cos(incidence)| is below this value are dropped
            (very grazing hits rarely return in real sensors).
    """

    name: str
    elevations_deg: tuple[float, ...]
    azimuth_step_deg: float
    rate_hz: float = 10.0
    range_sigma_m: float = 0.03
    max_range_m: float = 100.0
    min_range_m: float = 0.3
    dropout_prob: float = 0.0
    grazing_dropout_cos: float = 0.0
    description: str = ""
    _cache: dict = field(default_factory=dict, repr=False, compare=False, hash=False)

    def __post_init__(self) -> None:
        if len(self.elevations_deg) == 0:
            raise ConfigError(f"sensor {self.name!r}: elevations_deg is empty")
        if not 0.0 < self.azimuth_step_deg <= 360.0:
            raise ConfigError(f"sensor {self.name!r}: azimuth_step_deg={self.azimuth_step_deg} not in (0, 360]")
        if self.rate_hz <= 0:
            raise ConfigError(f"sensor {self.name!r}: rate_hz={self.rate_hz} must be > 0")
        if self.range_sigma_m < 0:
            raise ConfigError(f"sensor {self.name!r}: range_sigma_m={self.range_sigma_m} must be >= 0")
        if not 0.0 <= self.dropout_prob < 1.0:
            raise ConfigError(f"sensor {self.name!r}: dropout_prob={self.dropout_prob} not in [0, 1)")
        if not 0.0 <= self.min_range_m < self.max_range_m:
            raise ConfigError(
                f"sensor {self.name!r}: need 0 <= min_range_m ({self.min_range_m}) < max_range_m ({self.max_range_m})")

    # ------------------------------------------------------------------ geometry
    @property
    def n_beams(self) -> int:
        return len(self.elevations_deg)

    @property
    def n_azimuths(self) -> int:
        """Azimuth steps per revolution (360 / step, rounded)."""
        return int(round(360.0 / self.azimuth_step_deg))

    @property
    def n_rays(self) -> int:
        return self.n_beams * self.n_azimuths

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz

    def azimuths_deg(self) -> np.ndarray:
        """(A,) azimuth of each firing column in degrees, from -180 upwards."""
        return -180.0 + np.arange(self.n_azimuths) * (360.0 / self.n_azimuths)

    def rays(self, azimuth_window_deg: tuple[float, float] | None = None,
             elevation_window_deg: tuple[float, float] | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Ray directions of one revolution in the sensor frame.

        Args:
            azimuth_window_deg: optional (lo, hi) in degrees, lo < hi, each within [-540, 540];
                only columns whose azimuth (mod 360) falls in it are returned. Rays outside a
                window that covers the whole scene would miss anyway, so windowing is a pure
                speed-up that leaves the hits unchanged.
            elevation_window_deg: optional (lo, hi) keeping only lasers inside it.

        Returns:
            directions (R, 3) float64 unit vectors in the sensor frame,
            ring (R,) uint16 laser index, time_s (R,) float32 offset from the revolution start.
        """
        key = (azimuth_window_deg, elevation_window_deg)
        if key in self._cache:
            return self._cache[key]
        az = np.radians(self.azimuths_deg())
        col = np.arange(self.n_azimuths)
        if azimuth_window_deg is not None:
            lo, hi = azimuth_window_deg
            if not hi > lo:
                raise ConfigError(f"azimuth_window_deg={azimuth_window_deg}: need lo < hi")
            rel = np.mod(self.azimuths_deg() - lo, 360.0)
            keep = rel <= (hi - lo)
            az, col = az[keep], col[keep]
        el = np.radians(np.asarray(self.elevations_deg, dtype=np.float64))
        ring = np.arange(self.n_beams)
        if elevation_window_deg is not None:
            lo, hi = elevation_window_deg
            keep = (np.degrees(el) >= lo) & (np.degrees(el) <= hi)
            el, ring = el[keep], ring[keep]
        az_grid, el_grid = np.meshgrid(az, el, indexing="ij")  # (A, B): azimuth-major firing order
        ring_grid = np.broadcast_to(ring[None, :], az_grid.shape)
        col_grid = np.broadcast_to(col[:, None], az_grid.shape)
        cos_el = np.cos(el_grid)
        directions = np.stack([cos_el * np.cos(az_grid), cos_el * np.sin(az_grid), np.sin(el_grid)], axis=-1)
        out = (directions.reshape(-1, 3),
               ring_grid.reshape(-1).astype(np.uint16),
               (col_grid.reshape(-1) * (self.period_s / self.n_azimuths)).astype(np.float32))
        for arr in out:
            arr.setflags(write=False)
        if len(self._cache) < 64:
            self._cache[key] = out
        return out

    def with_overrides(self, **changes) -> SensorModel:
        """A copy with some fields changed (e.g. ``range_sigma_m=0`` for a noise-free scan)."""
        unknown = set(changes) - {f.name for f in dataclasses.fields(self)}
        if unknown:
            raise ConfigError(f"sensor {self.name!r}: unknown fields {sorted(unknown)}")
        return dataclasses.replace(self, _cache={}, **changes)

    def describe(self) -> dict:
        """JSON-friendly summary for metadata files."""
        return {
            "name": self.name, "n_beams": self.n_beams,
            "elevation_min_deg": float(min(self.elevations_deg)),
            "elevation_max_deg": float(max(self.elevations_deg)),
            "azimuth_step_deg": self.azimuth_step_deg, "rate_hz": self.rate_hz,
            "range_sigma_m": self.range_sigma_m, "max_range_m": self.max_range_m,
            "min_range_m": self.min_range_m, "dropout_prob": self.dropout_prob,
            "grazing_dropout_cos": self.grazing_dropout_cos, "description": self.description,
        }


def _hdl64_elevations() -> tuple[float, ...]:
    # HDL-64E S2: upper block of 32 lasers from +2.0 to -8.33 deg (1/3 deg spacing), lower block
    # of 32 from -8.83 to -24.33 deg (1/2 deg spacing); vertical FOV 26.9 deg.
    upper = np.linspace(2.0, -8.333, 32)
    lower = np.linspace(-8.833, -24.333, 32)
    return tuple(float(v) for v in np.sort(np.concatenate([upper, lower])))


_SENSORS: dict[str, SensorModel] = {
    "vlp16": SensorModel(
        name="vlp16", elevations_deg=tuple(float(e) for e in np.arange(-15.0, 15.0 + 1e-9, 2.0)),
        azimuth_step_deg=0.2, rate_hz=10.0, range_sigma_m=0.03, max_range_m=100.0, min_range_m=0.3,
        dropout_prob=0.01, grazing_dropout_cos=0.05,
        description="Velodyne VLP-16: 16 lasers -15..+15 deg every 2 deg, 0.2 deg at 10 Hz, +-3 cm, 100 m"),
    "xt32": SensorModel(
        name="xt32", elevations_deg=tuple(float(e) for e in np.arange(-16.0, 15.0 + 1e-9, 1.0)),
        azimuth_step_deg=0.18, rate_hz=10.0, range_sigma_m=0.01, max_range_m=120.0, min_range_m=0.05,
        dropout_prob=0.01, grazing_dropout_cos=0.05,
        description="Hesai XT32: 32 lasers -16..+15 deg every 1 deg, 0.18 deg at 10 Hz, +-1 cm, 120 m"),
    "hdl64": SensorModel(
        name="hdl64", elevations_deg=_hdl64_elevations(), azimuth_step_deg=0.18, rate_hz=10.0,
        range_sigma_m=0.02, max_range_m=120.0, min_range_m=0.9, dropout_prob=0.02, grazing_dropout_cos=0.03,
        description="HDL-64E-like: 64 lasers +2..-24.3 deg (KITTI layout), 0.18 deg at 10 Hz, +-2 cm, 120 m"),
    "reference": SensorModel(
        name="reference", elevations_deg=tuple(float(e) for e in np.arange(-45.0, 45.0 + 1e-9, 0.1)),
        azimuth_step_deg=0.1, rate_hz=10.0, range_sigma_m=0.001, max_range_m=50.0, min_range_m=0.05,
        dropout_prob=0.0, grazing_dropout_cos=0.0,
        description="dense reference scanner: 901 lasers -45..+45 deg every 0.1 deg, 0.1 deg azimuth, +-1 mm"),
}

#: registry names accepted by :func:`get_sensor`
SENSOR_NAMES: tuple[str, ...] = tuple(_SENSORS)


def get_sensor(name: str | SensorModel) -> SensorModel:
    """The sensor model registered as ``name`` ('vlp16', 'xt32', 'hdl64', 'reference')."""
    if isinstance(name, SensorModel):
        return name
    try:
        return _SENSORS[name]
    except KeyError:
        raise ConfigError(f"sensor={name!r} is unknown (choose from {', '.join(SENSOR_NAMES)})") from None
