"""A vehicle-scale street scene (ground, buildings, parked cars, poles, trees) for KITTI-like sequences.

The road follows a gently curving centreline ``y = A sin(2 pi x / P)`` along +x. Buildings line
both sides 8 to 12 m from the centreline (front faces), parked cars stand at 4 to 5 m, poles,
trees, bollards, bins and low walls on the pavement at 6 to 7.5 m; 15 cm kerbs at 5.5 m. Everything is seeded and deterministic.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from dsmnet_ros.errors import ConfigError
from dsmnet_ros.sim.objects import _box, _ellipsoid, _rod


@dataclass
class StreetScene:
    """mesh: the scene in the world frame; centreline_xy: (P, 2) road centreline; reflectivity: (F,)."""

    mesh: trimesh.Trimesh
    centreline_xy: np.ndarray
    reflectivity: np.ndarray
    counts: dict


def _ground(rng: np.random.Generator, x0: float, x1: float, amplitude: float, period: float,
            half_width: float = 60.0, step: float = 0.5) -> trimesh.Trimesh:
    """Heightfield ground: a road with 15 cm kerbs at +-5.5 m, gentle undulation and 1 cm roughness.

    A perfectly flat, featureless ground makes every scan's ground rings identical in the
    sensor frame, which pins point-to-point odometry to zero motion; real roads are not flat.
    """
    gx = np.arange(x0, x1 + step, step)
    gy = np.arange(-half_width, half_width + step, step)
    X, Y = np.meshgrid(gx, gy, indexing="ij")
    lateral = np.abs(Y - amplitude * np.sin(2 * np.pi * X / period))
    kerb = 0.15 * np.clip((lateral - 5.4) / 0.2, 0.0, 1.0)
    waves = sum(rng.uniform(0.01, 0.04) * np.sin(2 * np.pi * (X * np.cos(a) + Y * np.sin(a)) / rng.uniform(4.0, 25.0)
                                                  + rng.uniform(0, 2 * np.pi))
                for a in rng.uniform(0, np.pi, 4))
    Z = kerb + waves + rng.normal(0.0, 0.01, X.shape)
    vertices = np.stack([X, Y, Z], axis=-1).reshape(-1, 3)
    nx, ny = X.shape
    idx = np.arange(nx * ny).reshape(nx, ny)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return trimesh.Trimesh(vertices=vertices, faces=faces, process=False)


def make_street_scene(*, seed: int = 0, length_m: float = 120.0) -> StreetScene:
    """Build a street of ``length_m`` metres (>= 20) along +x starting at x = -10."""
    if length_m < 20:
        raise ConfigError(f"length_m={length_m} must be >= 20")
    rng = np.random.default_rng([0x57EE7, int(seed)])
    amplitude = rng.uniform(2.0, 6.0)
    period = rng.uniform(80.0, 160.0)
    xs = np.linspace(-10.0, length_m + 10.0, int(length_m) + 21)
    centre = np.stack([xs, amplitude * np.sin(2 * np.pi * xs / period)], axis=1)
    heading = np.arctan2(np.gradient(centre[:, 1]), np.gradient(centre[:, 0]))
    normal = np.stack([-np.sin(heading), np.cos(heading)], axis=1)

    parts: list[tuple[trimesh.Trimesh, float]] = []
    parts.append((_ground(rng, xs[0] - 30.0, xs[-1] + 30.0, amplitude, period), 0.3))
    counts = {"buildings": 0, "cars": 0, "poles": 0, "trees": 0, "clutter": 0}

    def at(s: float, offset: float) -> tuple[np.ndarray, float]:
        i = int(np.clip(np.searchsorted(xs, s), 0, len(xs) - 1))
        return centre[i] + normal[i] * offset, float(np.degrees(heading[i]))

    for side in (-1, 1):
        s = -5.0
        while s < length_m + 5:  # building blocks with gaps (alleys)
            width = rng.uniform(8.0, 20.0)
            depth, height = rng.uniform(8.0, 15.0), rng.uniform(5.0, 20.0)
            setback = rng.uniform(8.0, 12.0)
            xy, yaw = at(s + width / 2, side * (setback + depth / 2))
            parts.append((_box([width, depth, height], [xy[0], xy[1], height / 2], yaw_deg=yaw), 0.6))
            counts["buildings"] += 1
            # facade relief: pilasters every 2.5-5 m and a ground-floor step, so that a facade is
            # not a plane that slides freely along the street under ICP
            u = s + rng.uniform(0.3, 1.5)
            while u < s + width - 0.3:
                pxy, _ = at(u, side * (setback - 0.15))
                parts.append((_box([0.4, 0.3, height], [pxy[0], pxy[1], height / 2], yaw_deg=yaw), 0.5))
                u += rng.uniform(2.5, 5.0)
            if rng.random() < 0.6:
                sxy, _ = at(s + width / 2, side * (setback - 0.4))
                parts.append((_box([width * rng.uniform(0.3, 0.8), 0.8, rng.uniform(2.5, 3.5)],
                                   [sxy[0], sxy[1], 1.5], yaw_deg=yaw), 0.4))
            s += width + rng.uniform(1.0, 6.0)
        s = rng.uniform(0.0, 10.0)
        while s < length_m:
            xy, yaw = at(s, side * rng.uniform(4.0, 5.0))
            L, W, H = rng.uniform(3.8, 4.8), rng.uniform(1.7, 1.9), rng.uniform(0.9, 1.1)
            parts.append((_box([L, W, H], [xy[0], xy[1], 0.35 + H / 2], yaw_deg=yaw), 0.8))
            parts.append((_box([L * 0.5, W * 0.9, 0.5], [xy[0], xy[1], 0.35 + H + 0.25], yaw_deg=yaw), 0.2))
            for dx in (-L * 0.32, L * 0.32):
                for dy in (-W / 2, W / 2):
                    c = xy + np.array([np.cos(np.radians(yaw)) * dx - np.sin(np.radians(yaw)) * dy,
                                       np.sin(np.radians(yaw)) * dx + np.cos(np.radians(yaw)) * dy])
                    parts.append((_box([0.65, 0.25, 0.65], [c[0], c[1], 0.33], yaw_deg=yaw), 0.1))
            counts["cars"] += 1
            s += rng.uniform(5.5, 14.0)
        s = rng.uniform(0.0, 8.0)
        while s < length_m:
            xy, _ = at(s, side * rng.uniform(6.0, 7.0))
            if rng.random() < 0.5:
                h = rng.uniform(4.0, 8.0)
                parts.append((_rod([xy[0], xy[1], 0.0], [xy[0], xy[1], h], rng.uniform(0.06, 0.12), sections=10), 0.7))
                counts["poles"] += 1
            else:
                trunk = rng.uniform(2.0, 3.5)
                parts.append((_rod([xy[0], xy[1], 0.0], [xy[0], xy[1], trunk], rng.uniform(0.12, 0.25), sections=10), 0.4))
                r = rng.uniform(1.2, 2.5)
                parts.append((_ellipsoid([r, r, r * 1.2], [xy[0], xy[1], trunk + r], subdivisions=2), 0.3))
                counts["trees"] += 1
            s += rng.uniform(4.0, 12.0)
        s = rng.uniform(0.0, 5.0)
        while s < length_m:  # kerbside clutter: bollards, bins and low garden walls
            xy, yaw = at(s, side * rng.uniform(5.8, 7.5))
            kind = rng.random()
            if kind < 0.4:
                parts.append((_rod([xy[0], xy[1], 0.0], [xy[0], xy[1], rng.uniform(0.6, 1.1)], 0.08, sections=8), 0.6))
            elif kind < 0.7:
                parts.append((_box([0.6, 0.6, rng.uniform(0.9, 1.2)], [xy[0], xy[1], 0.5], yaw_deg=yaw + rng.uniform(-30, 30)), 0.5))
            else:
                L = rng.uniform(2.0, 6.0)
                parts.append((_box([L, 0.3, rng.uniform(0.5, 1.2)], [xy[0], xy[1], 0.4], yaw_deg=yaw), 0.4))
            counts["clutter"] += 1
            s += rng.uniform(3.0, 9.0)
    mesh = trimesh.util.concatenate([m for m, _ in parts])
    reflectivity = np.concatenate([np.full(len(m.faces), r) for m, r in parts])
    return StreetScene(mesh=mesh, centreline_xy=centre, reflectivity=reflectivity, counts=counts)
