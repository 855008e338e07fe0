"""Vehicle-scale and indoor scenes: a street (KITTI-like sequences), a city block with a closed
road around it (drives that return to their start), and a long corridor (a weak direction).

Street: the road follows a gently curving centreline ``y = A sin(2 pi x / P)`` along +x.
Buildings line both sides 8 to 12 m from the centreline (front faces), parked cars stand at 4 to
5 m, poles, trees, bollards, bins and low walls on the pavement at 6 to 7.5 m; 15 cm kerbs at
5.5 m. The loop reuses the same building blocks along a rounded rectangle
(:func:`make_loop_scene`); the corridor is plane walls with a few door recesses
(:func:`make_corridor_scene`). Everything is seeded and deterministic.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import trimesh

from dsmnet_ros.errors import ConfigError
from dsmnet_ros.sim.objects import box, ellipsoid, rod


@dataclass
class StreetScene:
    """mesh: the scene in the world frame; centreline_xy: (P, 2) road centreline; reflectivity: (F,)."""

    mesh: trimesh.Trimesh
    centreline_xy: np.ndarray
    reflectivity: np.ndarray
    counts: dict


def _heightfield(rng: np.random.Generator, gx: np.ndarray, gy: np.ndarray,
                 lateral: Callable[[np.ndarray, np.ndarray], np.ndarray]) -> trimesh.Trimesh:
    """Heightfield ground over the grid ``gx x gy``: 15 cm kerbs where ``lateral(X, Y)`` (the
    distance to the road's centreline) passes 5.5 m, gentle undulation and 1 cm roughness.

    A perfectly flat, featureless ground makes every scan's ground rings identical in the
    sensor frame, which pins point-to-point odometry to zero motion; real roads are not flat.
    """
    X, Y = np.meshgrid(gx, gy, indexing="ij")
    kerb = 0.15 * np.clip((lateral(X, Y) - 5.4) / 0.2, 0.0, 1.0)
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


def _ground(rng: np.random.Generator, x0: float, x1: float, amplitude: float, period: float,
            half_width: float = 60.0, step: float = 0.5) -> trimesh.Trimesh:
    """The straight street's ground: its centreline is ``y = amplitude sin(2 pi x / period)``."""
    return _heightfield(rng, np.arange(x0, x1 + step, step), np.arange(-half_width, half_width + step, step),
                        lambda X, Y: np.abs(Y - amplitude * np.sin(2 * np.pi * X / period)))


#: ``at(s, offset) -> (xy, yaw_deg)``: the point ``offset`` metres left of the road's centreline
#: at arclength ``s``, and the road's heading there
RoadFrame = Callable[[float, float], tuple[np.ndarray, float]]
_Parts = list[tuple[trimesh.Trimesh, float]]


def _facade_relief(rng: np.random.Generator, at: RoadFrame, side: int, s: float, width: float, setback: float,
                   height: float, yaw: float, parts: _Parts) -> None:
    # pilasters every 2.5-5 m and a ground-floor step, so that a facade is not a plane that
    # slides freely along the street under ICP
    u = s + rng.uniform(0.3, 1.5)
    while u < s + width - 0.3:
        pxy, _ = at(u, side * (setback - 0.15))
        parts.append((box([0.4, 0.3, height], [pxy[0], pxy[1], height / 2], yaw_deg=yaw), 0.5))
        u += rng.uniform(2.5, 5.0)
    if rng.random() < 0.6:
        sxy, _ = at(s + width / 2, side * (setback - 0.4))
        parts.append((box([width * rng.uniform(0.3, 0.8), 0.8, rng.uniform(2.5, 3.5)],
                           [sxy[0], sxy[1], 1.5], yaw_deg=yaw), 0.4))


def _line_street(rng: np.random.Generator, at: RoadFrame, side: int, length_m: float, parts: _Parts, counts: dict,
                 *, buildings: bool = True) -> None:
    """One side (``side`` = +1 left, -1 right) of a road of ``length_m``: building blocks with
    gaps, parked cars, poles and trees, kerbside clutter; in that order of random draws."""
    if buildings:
        s = -5.0
        while s < length_m + 5:  # building blocks with gaps (alleys)
            width = rng.uniform(8.0, 20.0)
            depth, height = rng.uniform(8.0, 15.0), rng.uniform(5.0, 20.0)
            setback = rng.uniform(8.0, 12.0)
            xy, yaw = at(s + width / 2, side * (setback + depth / 2))
            parts.append((box([width, depth, height], [xy[0], xy[1], height / 2], yaw_deg=yaw), 0.6))
            counts["buildings"] += 1
            _facade_relief(rng, at, side, s, width, setback, height, yaw, parts)
            s += width + rng.uniform(1.0, 6.0)
    s = rng.uniform(0.0, 10.0)
    while s < length_m:
        xy, yaw = at(s, side * rng.uniform(4.0, 5.0))
        L, W, H = rng.uniform(3.8, 4.8), rng.uniform(1.7, 1.9), rng.uniform(0.9, 1.1)
        parts.append((box([L, W, H], [xy[0], xy[1], 0.35 + H / 2], yaw_deg=yaw), 0.8))
        parts.append((box([L * 0.5, W * 0.9, 0.5], [xy[0], xy[1], 0.35 + H + 0.25], yaw_deg=yaw), 0.2))
        for dx in (-L * 0.32, L * 0.32):
            for dy in (-W / 2, W / 2):
                c = xy + np.array([np.cos(np.radians(yaw)) * dx - np.sin(np.radians(yaw)) * dy,
                                   np.sin(np.radians(yaw)) * dx + np.cos(np.radians(yaw)) * dy])
                parts.append((box([0.65, 0.25, 0.65], [c[0], c[1], 0.33], yaw_deg=yaw), 0.1))
        counts["cars"] += 1
        s += rng.uniform(5.5, 14.0)
    s = rng.uniform(0.0, 8.0)
    while s < length_m:
        xy, _ = at(s, side * rng.uniform(6.0, 7.0))
        if rng.random() < 0.5:
            h = rng.uniform(4.0, 8.0)
            parts.append((rod([xy[0], xy[1], 0.0], [xy[0], xy[1], h], rng.uniform(0.06, 0.12), sections=10), 0.7))
            counts["poles"] += 1
        else:
            trunk = rng.uniform(2.0, 3.5)
            parts.append((rod([xy[0], xy[1], 0.0], [xy[0], xy[1], trunk], rng.uniform(0.12, 0.25), sections=10), 0.4))
            r = rng.uniform(1.2, 2.5)
            parts.append((ellipsoid([r, r, r * 1.2], [xy[0], xy[1], trunk + r], subdivisions=2), 0.3))
            counts["trees"] += 1
        s += rng.uniform(4.0, 12.0)
    s = rng.uniform(0.0, 5.0)
    while s < length_m:  # kerbside clutter: bollards, bins and low garden walls
        xy, yaw = at(s, side * rng.uniform(5.8, 7.5))
        kind = rng.random()
        if kind < 0.4:
            parts.append((rod([xy[0], xy[1], 0.0], [xy[0], xy[1], rng.uniform(0.6, 1.1)], 0.08, sections=8), 0.6))
        elif kind < 0.7:
            parts.append((box([0.6, 0.6, rng.uniform(0.9, 1.2)], [xy[0], xy[1], 0.5],
                              yaw_deg=yaw + rng.uniform(-30, 30)), 0.5))
        else:
            L = rng.uniform(2.0, 6.0)
            parts.append((box([L, 0.3, rng.uniform(0.5, 1.2)], [xy[0], xy[1], 0.4], yaw_deg=yaw), 0.4))
        counts["clutter"] += 1
        s += rng.uniform(3.0, 9.0)


def _assemble(parts: _Parts) -> tuple[trimesh.Trimesh, np.ndarray]:
    mesh = trimesh.util.concatenate([m for m, _ in parts])
    reflectivity = np.concatenate([np.full(len(m.faces), r) for m, r in parts])
    return mesh, reflectivity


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

    parts: _Parts = []
    parts.append((_ground(rng, xs[0] - 30.0, xs[-1] + 30.0, amplitude, period), 0.3))
    counts = {"buildings": 0, "cars": 0, "poles": 0, "trees": 0, "clutter": 0}

    def at(s: float, offset: float) -> tuple[np.ndarray, float]:
        i = int(np.clip(np.searchsorted(xs, s), 0, len(xs) - 1))
        return centre[i] + normal[i] * offset, float(np.degrees(heading[i]))

    for side in (-1, 1):
        _line_street(rng, at, side, length_m, parts, counts)
    mesh, reflectivity = _assemble(parts)
    return StreetScene(mesh=mesh, centreline_xy=centre, reflectivity=reflectivity, counts=counts)


@dataclass
class LoopScene(StreetScene):
    """A street scene around a closed rounded-rectangle road (see :func:`make_loop_scene`).

    ``centreline_xy`` is the closed loop sampled every 0.25 m, counter-clockwise from its start
    (0, -half_y) heading +x, with its first point repeated at the end.
    """

    half_size_m: tuple[float, float] = (0.0, 0.0)
    corner_radius_m: float = 0.0
    perimeter_m: float = 0.0


def loop_perimeter(half_x: float, half_y: float, radius: float) -> float:
    """Length of the rounded rectangle with half sizes ``half_x, half_y`` and corner ``radius``."""
    return 4.0 * (half_x - radius) + 4.0 * (half_y - radius) + 2.0 * np.pi * radius


def rounded_rectangle(s: np.ndarray, half_x: float, half_y: float, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Points and headings at arclengths ``s`` (wrapped) along a rounded rectangle centred at the
    origin, counter-clockwise from (0, -half_y) heading +x.

    Returns:
        xy (N, 2), heading (N,) in radians.
    """
    s = np.mod(np.asarray(s, dtype=np.float64), loop_perimeter(half_x, half_y, radius))
    ax, ay = half_x - radius, half_y - radius  # the corner arcs' centres are at (+-ax, +-ay)
    # (start point, direction angle) of the straights, (centre, start angle) of the arcs, in order
    pieces = [("line", ax, (0.0, -half_y), 0.0), ("arc", np.pi * radius / 2, (ax, -ay), -np.pi / 2),
              ("line", 2 * ay, (half_x, -ay), np.pi / 2), ("arc", np.pi * radius / 2, (ax, ay), 0.0),
              ("line", 2 * ax, (ax, half_y), np.pi), ("arc", np.pi * radius / 2, (-ax, ay), np.pi / 2),
              ("line", 2 * ay, (-half_x, ay), -np.pi / 2), ("arc", np.pi * radius / 2, (-ax, -ay), np.pi),
              ("line", ax + 1e-9, (-ax, -half_y), 0.0)]
    xy = np.zeros((len(s), 2))
    heading = np.zeros(len(s))
    start = 0.0
    for kind, length, (px, py), angle in pieces:
        inside = (s >= start) & (s < start + length)
        u = s[inside] - start
        if kind == "line":
            xy[inside] = np.stack([px + u * np.cos(angle), py + u * np.sin(angle)], axis=1)
            heading[inside] = angle
        else:
            phi = angle + u / radius
            xy[inside] = np.stack([px + radius * np.cos(phi), py + radius * np.sin(phi)], axis=1)
            heading[inside] = phi + np.pi / 2
        start += length
    return xy, np.arctan2(np.sin(heading), np.cos(heading))


def _rounded_rectangle_distance(X: np.ndarray, Y: np.ndarray, half_x: float, half_y: float,
                                radius: float) -> np.ndarray:
    """Unsigned distance from (X, Y) to the rounded rectangle's outline."""
    qx, qy = np.abs(X) - (half_x - radius), np.abs(Y) - (half_y - radius)
    outside = np.hypot(np.maximum(qx, 0.0), np.maximum(qy, 0.0))
    return np.abs(outside + np.minimum(np.maximum(qx, qy), 0.0) - radius)


def make_loop_scene(*, seed: int = 0, size_m: tuple[float, float] = (44.0, 32.0),
                    corner_radius_m: float = 10.0) -> LoopScene:
    """A city block: a closed road around it, for drives that return to their start.

    The road's centreline is a rounded rectangle of ``size_m`` (x, y) metres, centred at the
    origin, with ``corner_radius_m`` corners. Outside the loop the street building blocks line the
    road (buildings 8 to 12 m from the centreline, with facade relief, parked cars, poles and
    trees, kerbside clutter); inside it stand parked cars, poles, trees and clutter on the
    pavement, and the block itself: one to three buildings with alleys between them, their
    facades 8 to 11 m from the centreline. The ground is the street's heightfield with its kerbs
    at 5.5 m from the loop. Seeded and deterministic.
    """
    half_x, half_y = float(size_m[0]) / 2, float(size_m[1]) / 2
    if min(half_x, half_y) < 10.0:
        raise ConfigError(f"size_m={tuple(size_m)} must be at least 20 m in x and y")
    if not 0 < corner_radius_m <= min(half_x, half_y):
        raise ConfigError(f"corner_radius_m={corner_radius_m} must be in (0, {min(half_x, half_y)}]")
    radius = float(corner_radius_m)
    perimeter = loop_perimeter(half_x, half_y, radius)
    rng = np.random.default_rng([0x100F, int(seed)])
    parts: _Parts = []
    margin, step = 40.0, 0.5
    parts.append((_heightfield(rng, np.arange(-half_x - margin, half_x + margin + step, step),
                               np.arange(-half_y - margin, half_y + margin + step, step),
                               lambda X, Y: _rounded_rectangle_distance(X, Y, half_x, half_y, radius)), 0.3))
    counts = {"buildings": 0, "cars": 0, "poles": 0, "trees": 0, "clutter": 0}

    def at(s: float, offset: float) -> tuple[np.ndarray, float]:
        xy, heading = rounded_rectangle(np.array([s]), half_x, half_y, radius)
        normal = np.array([-np.sin(heading[0]), np.cos(heading[0])])  # left = inside the loop
        return xy[0] + normal * offset, float(np.degrees(heading[0]))

    _line_street(rng, at, -1, perimeter - 6.0, parts, counts)  # outside; the 6 m keep the ends apart
    _line_street(rng, at, +1, perimeter - 6.0, parts, counts, buildings=False)
    # the block: its facades at least 6.5 m from the centreline at the corners too
    inset = max(rng.uniform(8.0, 11.0), radius - (radius - 6.5) / np.sqrt(2.0))
    bx, by = half_x - inset, half_y - inset
    if bx > 2.0 and by > 2.0:
        n_buildings = int(np.clip(round(2 * bx / 15.0), 1, 3))
        gaps = rng.uniform(2.0, 5.0, n_buildings - 1)
        widths = (2 * bx - gaps.sum()) * rng.dirichlet(np.full(n_buildings, 4.0))
        x0 = -bx
        for i in range(n_buildings):
            x1 = x0 + widths[i]
            y0, y1 = -by + rng.uniform(0.0, 1.5), by - rng.uniform(0.0, 1.5)
            height = rng.uniform(5.0, 20.0)
            parts.append((box([x1 - x0, y1 - y0, height], [(x0 + x1) / 2, (y0 + y1) / 2, height / 2]), 0.6))
            counts["buildings"] += 1
            faces = [((x0, y0), (1.0, 0.0), (0.0, -1.0)), ((x0, y1), (1.0, 0.0), (0.0, 1.0))]
            if i == 0:
                faces.append(((x0, y0), (0.0, 1.0), (-1.0, 0.0)))
            if i == n_buildings - 1:
                faces.append(((x1, y0), (0.0, 1.0), (1.0, 0.0)))
            for (px, py), (dx, dy), (nx, ny) in faces:  # pilasters facing the road
                face_len = (x1 - x0) if dx else (y1 - y0)
                u = rng.uniform(0.3, 1.5)
                while u < face_len - 0.3:
                    c = (px + dx * u + nx * 0.15, py + dy * u + ny * 0.15)
                    parts.append((box([0.4, 0.3, height], [c[0], c[1], height / 2],
                                       yaw_deg=float(np.degrees(np.arctan2(dy, dx)))), 0.5))
                    u += rng.uniform(2.5, 5.0)
            x0 = x1 + (gaps[i] if i < n_buildings - 1 else 0.0)
    mesh, reflectivity = _assemble(parts)
    s = np.arange(0.0, perimeter, 0.25)
    centre = rounded_rectangle(s, half_x, half_y, radius)[0]
    centre = np.concatenate([centre, centre[:1]])
    return LoopScene(mesh=mesh, centreline_xy=centre, reflectivity=reflectivity, counts=counts,
                     half_size_m=(half_x, half_y), corner_radius_m=radius, perimeter_m=float(perimeter))


@dataclass
class CorridorScene:
    """An indoor corridor along +x (see :func:`make_corridor_scene`).

    mesh: the scene in the world frame; reflectivity: (F,); doors: one dict per door recess
    (``x_m`` centre along the corridor, ``side`` +1 left / -1 right, ``width_m``, ``height_m``,
    ``depth_m``).
    """

    mesh: trimesh.Trimesh
    reflectivity: np.ndarray
    length_m: float
    width_m: float
    height_m: float
    doors: list[dict]
    counts: dict


def make_corridor_scene(*, seed: int = 0, length_m: float = 50.0, width_m: float = 2.5, height_m: float = 3.0,
                        n_doors: int = 4) -> CorridorScene:
    """A long corridor whose axis scans barely constrain: floor, ceiling and two plane walls.

    The corridor runs along +x from x = 0 to ``length_m``, between y = -width/2 and +width/2,
    from the floor at z = 0 to the ceiling at ``height_m``; both ends are open (nothing to see
    along the axis). The only features along the axis are ``n_doors`` door recesses (0.9 to
    1.2 m wide, 2.0 to 2.2 m high, 15 to 35 cm deep), one in each of ``n_doors`` equal stretches
    of the corridor, on a seeded side. Seeded and deterministic.
    """
    if length_m < 10.0:
        raise ConfigError(f"length_m={length_m} must be >= 10")
    if not 1.0 <= width_m <= 10.0:
        raise ConfigError(f"width_m={width_m} must be in [1, 10]")
    if not 2.3 <= height_m <= 10.0:
        raise ConfigError(f"height_m={height_m} must be in [2.3, 10]")
    if n_doors < 0 or n_doors > length_m / 3.0:
        raise ConfigError(f"n_doors={n_doors} must be in [0, {int(length_m / 3.0)}]")
    rng = np.random.default_rng([0xC0DD, int(seed)])
    wall = 0.4  # wall thickness, deeper than any recess
    parts: _Parts = [(box([length_m, width_m + 2 * wall, 0.2], [length_m / 2, 0.0, -0.1]), 0.3),
                     (box([length_m, width_m + 2 * wall, 0.2], [length_m / 2, 0.0, height_m + 0.1]), 0.5)]
    doors = []
    stretch = (length_m - 4.0) / max(n_doors, 1)
    for i in range(n_doors):
        door_width = rng.uniform(0.9, 1.2)
        lo = 2.0 + i * stretch + door_width / 2 + 0.5
        x = rng.uniform(lo, max(lo, 2.0 + (i + 1) * stretch - door_width / 2 - 0.5))
        doors.append({"x_m": float(x), "side": int(rng.choice([-1, 1])), "width_m": float(door_width),
                      "height_m": float(rng.uniform(2.0, 2.2)), "depth_m": float(rng.uniform(0.15, 0.35))})
    for side in (-1, 1):
        y_wall = side * (width_m / 2 + wall / 2)
        x0 = 0.0
        for door in sorted((d for d in doors if d["side"] == side), key=lambda d: d["x_m"]):
            a, b = door["x_m"] - door["width_m"] / 2, door["x_m"] + door["width_m"] / 2
            parts.append((box([a - x0, wall, height_m], [(x0 + a) / 2, y_wall, height_m / 2]), 0.6))
            lintel = height_m - door["height_m"]
            parts.append((box([b - a, wall, lintel], [door["x_m"], y_wall, door["height_m"] + lintel / 2]), 0.6))
            back = wall - door["depth_m"]  # the door leaf at the recess's back
            parts.append((box([b - a, back, door["height_m"]],
                               [door["x_m"], side * (width_m / 2 + door["depth_m"] + back / 2), door["height_m"] / 2]),
                          0.4))
            x0 = b
        parts.append((box([length_m - x0, wall, height_m], [(x0 + length_m) / 2, y_wall, height_m / 2]), 0.6))
    mesh, reflectivity = _assemble(parts)
    return CorridorScene(mesh=mesh, reflectivity=reflectivity, length_m=float(length_m), width_m=float(width_m),
                         height_m=float(height_m), doors=doors,
                         counts={"doors": len(doors), "walls": 2, "open_ends": 2})
