"""Ray casting against triangle meshes with Embree (embreex, as trimesh's ray_pyembree uses), and LiDAR scans.

:func:`scan` turns a mesh, a :class:`~dsmnet_ros.sim.sensors.SensorModel` and a pose
``T_world_sensor`` into one LiDAR frame: a structured array in the sensor frame with the
XYZIRT layout (x, y, z, intensity, ring, time). Noise is drawn from the ``rng`` passed in, so a
frame is deterministic given the generator's state.

Model of one return (documented in docs/SIMULATOR.md):
- the first triangle hit along the ray gives the true range r;
- returns with r outside [min_range_m, max_range_m] are lost;
- a return is lost with probability ``dropout_prob``, and always when the incidence is grazing
  (|cos(angle between ray and face normal)| < ``grazing_dropout_cos``);
- the measured range is r + N(0, range_sigma_m^2) along the ray;
- intensity = 255 * reflectivity * |cos(incidence)| (reflectivity per mesh, default 0.5).

By default the sensor is static during one revolution (per-point time offsets are still written
as a real spinning sensor stamps them); ``scan(..., T_world_sensor_end=...)`` moves it during the
revolution instead (motion distortion).
"""
from __future__ import annotations

import numpy as np
import trimesh

from dsmnet_ros.errors import ConfigError
from dsmnet_ros.sim.sensors import SensorModel, get_sensor
from msgs_adapters import XYZIRT_DTYPE


def xyzirt_dtype() -> np.dtype:
    """The PointCloud2 XYZIRT record layout of msgs_adapters (x, y, z, intensity, ring, pad, time)."""
    return XYZIRT_DTYPE


class RayScene:
    """A triangle mesh with a built Embree acceleration structure (build once, cast many times).

    Args:
        mesh: the scene geometry, in the world frame (metres).
        reflectivity: (F,) per-face reflectivity in [0, 1], or a scalar for every face.
    """

    def __init__(self, mesh: trimesh.Trimesh, reflectivity: float | np.ndarray = 0.5) -> None:
        if len(mesh.faces) == 0:
            raise ConfigError("RayScene: mesh has no faces")
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        self.mesh = mesh
        # Embree casts in float32: relative to the scene's centre, so that street-scale scenes
        # (coordinates of 100+ m) keep sub-millimetre resolution
        self._offset = np.asarray(mesh.bounds, dtype=np.float64).mean(axis=0)
        self._scene = rtcore_scene.EmbreeScene()
        self._vertices = np.ascontiguousarray(mesh.vertices - self._offset, dtype=np.float32)
        self._faces = np.ascontiguousarray(mesh.faces, dtype=np.int32)
        TriangleMesh(self._scene, self._vertices, self._faces)
        self.face_normals = np.asarray(mesh.face_normals, dtype=np.float64)
        refl = np.asarray(reflectivity, dtype=np.float64)
        self.reflectivity = np.broadcast_to(refl, (len(mesh.faces),)) if refl.ndim == 0 else refl
        if self.reflectivity.shape != (len(mesh.faces),):
            raise ConfigError(f"RayScene: reflectivity has shape {refl.shape}, expected ({len(mesh.faces)},)")

    def cast(self, origins_world: np.ndarray, directions_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """First hits of rays.

        Args:
            origins_world: (R, 3) or (3,) ray origins; directions_world: (R, 3) unit vectors.

        Returns:
            ranges (R,) float64 distance to the first hit (inf where the ray misses),
            face (R,) int64 index of the hit triangle (-1 where the ray misses).
        """
        directions = np.ascontiguousarray(directions_world, dtype=np.float32)
        origins = np.ascontiguousarray(np.broadcast_to(
            (np.asarray(origins_world, dtype=np.float64) - self._offset).astype(np.float32), directions.shape))
        if len(directions) == 0:
            return np.full(0, np.inf), np.full(0, -1, dtype=np.int64)
        result = self._scene.run(origins, directions, output=1)
        face = result["primID"].astype(np.int64)
        ranges = np.where(face >= 0, result["tfar"].astype(np.float64), np.inf)
        return ranges, face

    def surface_samples(self, spacing_m: float = 0.008) -> np.ndarray:
        """(S, 3) float32 points sampled on the mesh about ``spacing_m`` apart (seeded, cached)."""
        if getattr(self, "_samples", None) is None:
            count = int(np.clip(self.mesh.area / spacing_m**2, 10_000, 200_000))
            self._samples = np.asarray(trimesh.sample.sample_surface(self.mesh, count, seed=0)[0], dtype=np.float32)
        return self._samples

    def bounding_sphere(self) -> tuple[np.ndarray, float]:
        """(centre (3,), radius) of a sphere enclosing the mesh's bounding box."""
        lo, hi = self.mesh.bounds
        centre = (lo + hi) / 2.0
        return centre, float(np.linalg.norm(hi - lo) / 2.0)


def view_window(scene: RayScene, T_world_sensor: np.ndarray, margin_deg: float = 1.0,
                ) -> tuple[tuple[float, float] | None, tuple[float, float] | None]:
    """Azimuth/elevation windows (degrees, sensor frame) covering the scene's bounding sphere.

    Returns (None, None) when the sensor is inside or close to the sphere (no useful window).
    """
    centre_world, radius = scene.bounding_sphere()
    R = T_world_sensor[:3, :3]
    centre_sensor = R.T @ (centre_world - T_world_sensor[:3, 3])
    dist = float(np.linalg.norm(centre_sensor))
    if dist <= radius * 1.05:
        return None, None
    half = np.degrees(np.arcsin(min(1.0, radius / dist))) + margin_deg
    az = np.degrees(np.arctan2(centre_sensor[1], centre_sensor[0]))
    el = np.degrees(np.arcsin(centre_sensor[2] / dist))
    horizontal = float(np.hypot(centre_sensor[0], centre_sensor[1]))
    # the azimuth extent widens with elevation; fall back to a full turn near the poles
    az_half = 180.0 if horizontal <= radius else float(np.degrees(np.arcsin(radius / horizontal)) + margin_deg)
    az_window = None if az_half >= 180.0 else (az - az_half, az + az_half)
    return az_window, (el - half, el + half)


def scan(scene: RayScene, sensor: SensorModel | str, T_world_sensor: np.ndarray, rng: np.random.Generator,
         *, noise: bool = True, dropout: bool = True, windowed: bool = True,
         T_world_sensor_end: np.ndarray | None = None) -> np.ndarray:
    """Simulate one revolution of ``sensor`` at ``T_world_sensor`` (4, 4) against ``scene``.

    Args:
        noise: add Gaussian range noise of ``sensor.range_sigma_m``.
        dropout: apply random dropout (grazing-incidence loss and range limits always apply).
        windowed: cast only the rays that can reach the scene's bounding sphere (same hits, faster).
        T_world_sensor_end: pose one revolution later. When given, the sensor moves during the
            revolution (rotation slerped, translation interpolated over the column times) and
            each point is expressed in the sensor frame *at its own firing time*, as a real
            driver publishes it; deskewing with the ``time`` field then undoes the distortion.
            Without it the sensor is static for the whole revolution.

    Returns:
        (N,) structured array with dtype :func:`xyzirt_dtype`, points in the sensor frame, in
        firing order; ``ring`` is the laser index (0 = lowest), ``time`` the offset in seconds
        from the start of the revolution.
    """
    sensor = get_sensor(sensor)
    T_world_sensor = np.asarray(T_world_sensor, dtype=np.float64)
    az_window, el_window = view_window(scene, T_world_sensor) if windowed else (None, None)
    directions_sensor, ring, time_s = sensor.rays(
        _round_window(az_window), _round_window(el_window))
    R = T_world_sensor[:3, :3]
    if windowed and az_window is not None and len(directions_sensor) > _MASK_MIN_RAYS and T_world_sensor_end is None:
        occupied = _occupied_rays(scene, T_world_sensor, directions_sensor)
        if occupied is not None:
            directions_sensor, ring, time_s = directions_sensor[occupied], ring[occupied], time_s[occupied]
    if T_world_sensor_end is None:
        directions_world = directions_sensor @ R.T
        origins_world = T_world_sensor[:3, 3]
    else:
        origins_world, rotations = _sweep_poses(T_world_sensor, np.asarray(T_world_sensor_end, dtype=np.float64),
                                                time_s.astype(np.float64) / sensor.period_s)
        directions_world = np.einsum("rij,rj->ri", rotations, directions_sensor)
    ranges, face = scene.cast(origins_world, directions_world)
    n_rays = len(ranges)
    # draw the random numbers of every ray, so the stream (and thus the frame) does not depend on
    # which rays happened to hit; a noise-free, dropout-free scan draws nothing
    use_dropout = dropout and sensor.dropout_prob > 0
    use_noise = noise and sensor.range_sigma_m > 0
    keep_draw = rng.random(n_rays) if use_dropout or use_noise else None
    noise_draw = rng.standard_normal(n_rays) if use_dropout or use_noise else None
    # from here on, work on the hit rays only (most rays of an object scan miss)
    idx = np.flatnonzero(face >= 0)
    r = ranges[idx]
    idx = idx[(r >= sensor.min_range_m) & (r <= sensor.max_range_m)]
    cos_incidence = np.abs(np.einsum("ij,ij->i", scene.face_normals[face[idx]], directions_world[idx]))
    keep = cos_incidence >= sensor.grazing_dropout_cos
    if use_dropout:
        keep &= keep_draw[idx] >= sensor.dropout_prob
    idx, cos_incidence = idx[keep], cos_incidence[keep]
    measured = ranges[idx] + (noise_draw[idx] * sensor.range_sigma_m if use_noise else 0.0)
    measured = np.maximum(measured, 0.0)
    out = np.zeros(len(idx), dtype=xyzirt_dtype())  # zeros: padding bytes must be deterministic in bags
    xyz = directions_sensor[idx] * measured[:, None]
    out["x"], out["y"], out["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    out["intensity"] = 255.0 * scene.reflectivity[face[idx]] * cos_incidence
    out["ring"] = ring[idx]
    out["time"] = time_s[idx]
    return out


def _sweep_poses(T_start: np.ndarray, T_end: np.ndarray, fraction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-ray sensor origin (R, 3) and rotation (R, 3, 3) at ``fraction`` (R,) of the sweep from
    ``T_start`` to ``T_end``: slerp on the rotation, linear on the translation (evaluated once per
    distinct firing time)."""
    from scipy.spatial.transform import Rotation, Slerp

    unique, inverse = np.unique(fraction, return_inverse=True)
    slerp = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([T_start[:3, :3], T_end[:3, :3]])))
    rotations = slerp(np.clip(unique, 0.0, 1.0)).as_matrix()
    origins = T_start[:3, 3] + unique[:, None] * (T_end[:3, 3] - T_start[:3, 3])
    return origins[inverse], rotations[inverse]


#: below this many rays the occupancy mask costs more than it saves
_MASK_MIN_RAYS = 50_000
#: angular cell of the occupancy mask in degrees
_MASK_CELL_DEG = 0.5
#: nearest surface sample for which 8 mm sample spacing subtends less than one cell (0.46 deg)
_MASK_MIN_RANGE_M = 1.0


def _occupied_rays(scene: RayScene, T_world_sensor: np.ndarray, directions_sensor: np.ndarray) -> np.ndarray | None:
    """Boolean mask of the rays that can hit the scene, from surface samples seen by the sensor.

    Surface samples (8 mm apart) are projected to azimuth/elevation cells of 0.5 deg and the
    occupied cells dilated by one cell; a ray outside every occupied cell cannot meet the mesh as
    long as the sample spacing subtends less than a cell (ranges beyond 1 m). Returns None when
    the scene is closer than that. Dense reference scans of an object cast ~10x fewer
    rays this way, with the same hits.
    """
    samples = scene.surface_samples() - T_world_sensor[:3, 3].astype(np.float32)
    R = T_world_sensor[:3, :3].astype(np.float32)
    # samples @ R, written out: numpy's matmul is slow for an inner dimension of 3
    samples = (samples[:, :1] * R[0] + samples[:, 1:2] * R[1] + samples[:, 2:3] * R[2])
    distance = np.sqrt(np.einsum("ij,ij->i", samples, samples))
    if distance.min() < _MASK_MIN_RANGE_M:
        return None
    n_az, n_el = int(round(360 / _MASK_CELL_DEG)), int(round(180 / _MASK_CELL_DEG))

    def cells(points: np.ndarray, norms: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        az = np.degrees(np.arctan2(points[:, 1], points[:, 0]))
        el = np.degrees(np.arcsin(np.clip(points[:, 2] / norms, -1.0, 1.0)))
        ia = np.floor((az + 180.0) / _MASK_CELL_DEG).astype(np.int64) % n_az
        ie = np.clip(np.floor((el + 90.0) / _MASK_CELL_DEG).astype(np.int64), 0, n_el - 1)
        return ia, ie

    grid = np.zeros((n_az, n_el), dtype=bool)
    ia, ie = cells(samples, distance)
    grid[ia, ie] = True
    dilated = grid.copy()
    for shift_az in (-1, 0, 1):
        for shift_el in (-1, 0, 1):
            dilated |= np.roll(np.roll(grid, shift_az, axis=0), shift_el, axis=1)
    cached = _RAY_CELLS.get(id(directions_sensor))
    if cached is None or cached[0] is not directions_sensor:
        if len(_RAY_CELLS) >= 64:
            _RAY_CELLS.clear()
        cached = (directions_sensor, *cells(directions_sensor, np.ones(len(directions_sensor))))
        _RAY_CELLS[id(directions_sensor)] = cached
    return dilated[cached[1], cached[2]]


#: cells of the (cached, read-only) ray arrays of SensorModel.rays, keyed by array identity
_RAY_CELLS: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}


def _round_window(window: tuple[float, float] | None) -> tuple[float, float] | None:
    # widen to whole degrees so the ray cache is hit across nearby poses
    if window is None:
        return None
    return (float(np.floor(window[0])), float(np.ceil(window[1])))


def xyz(points: np.ndarray) -> np.ndarray:
    """(N, 3) float64 coordinates of an XYZIRT structured array."""
    return np.stack([points["x"], points["y"], points["z"]], axis=1).astype(np.float64)
