"""Procedural complex objects (0.5 to 2 m) and user mesh loading.

Every object is a union of overlapping primitives (boxes, cylinders, ellipsoids, tori). A ray's
first hit on a union of solids always lies on the union's outer boundary, so the interior faces
of overlapping parts are never seen by the simulated sensors; that is why no mesh booleans are
needed. Objects stand on the ground plane: min z = 0, centred on the z axis (the turntable's).

``make_object(name, seed)`` is deterministic: the same (name, seed) gives the same mesh, and
different seeds vary proportions, counts and poses of the parts.
"""
from __future__ import annotations

import os
import zlib
from collections.abc import Callable
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from dsmnet_ros.errors import ConfigError, InputFileError

_Parts = list[trimesh.Trimesh]


# ---------------------------------------------------------------------------- primitives
def box(extents, centre, yaw_deg: float = 0.0, pitch_deg: float = 0.0, roll_deg: float = 0.0) -> trimesh.Trimesh:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("zyx", [yaw_deg, pitch_deg, roll_deg], degrees=True).as_matrix()
    T[:3, 3] = centre
    return trimesh.creation.box(extents=np.asarray(extents, dtype=float), transform=T)


def rod(p0, p1, radius: float, sections: int = 12) -> trimesh.Trimesh:
    return trimesh.creation.cylinder(radius=radius, segment=np.array([p0, p1], dtype=float), sections=sections)


def ellipsoid(radii, centre, yaw_deg: float = 0.0, pitch_deg: float = 0.0, subdivisions: int = 2) -> trimesh.Trimesh:
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    mesh.apply_scale(np.asarray(radii, dtype=float))
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("zy", [yaw_deg, pitch_deg], degrees=True).as_matrix()
    T[:3, 3] = centre
    mesh.apply_transform(T)
    return mesh


def _torus(major: float, minor: float, centre, axis=(0, 0, 1)) -> trimesh.Trimesh:
    mesh = trimesh.creation.torus(major_radius=major, minor_radius=minor, major_sections=48, minor_sections=10)
    axis = np.asarray(axis, dtype=float)
    align = trimesh.geometry.align_vectors([0, 0, 1], axis / np.linalg.norm(axis))
    mesh.apply_transform(align)
    mesh.apply_translation(centre)
    return mesh


def _tube(radius_outer: float, radius_inner: float, z0: float, z1: float) -> trimesh.Trimesh:
    mesh = trimesh.creation.annulus(r_min=radius_inner, r_max=radius_outer, height=z1 - z0, sections=32)
    mesh.apply_translation([0, 0, (z0 + z1) / 2])
    return mesh


def _u(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(rng.uniform(lo, hi))


# ---------------------------------------------------------------------------- objects
def _quadruped(rng: np.random.Generator) -> _Parts:
    length = _u(rng, 0.8, 1.4)
    leg_h = _u(rng, 0.35, 0.6) * length
    body_r = _u(rng, 0.14, 0.2) * length
    leg_r = _u(rng, 0.025, 0.045)
    body_z = leg_h + body_r * 0.6
    parts = [ellipsoid([length / 2, body_r * 0.9, body_r], [0, 0, body_z])]
    spread = _u(rng, -0.15, 0.15)
    for sx in (-1, 1):
        for sy in (-1, 1):
            top = [sx * length * 0.33, sy * body_r * 0.55, body_z - body_r * 0.3]
            knee = [sx * length * (0.33 + 0.05 * spread), sy * body_r * 0.6, leg_h * 0.5]
            foot = [sx * length * (0.33 + spread * 0.1), sy * body_r * 0.65, 0.0]
            parts += [rod(top, knee, leg_r), rod(knee, foot, leg_r * 0.85)]
            parts.append(ellipsoid([leg_r * 1.8, leg_r * 1.3, leg_r * 0.8], [foot[0] + sx * 0.01, foot[1],
                                                                             leg_r * 0.8]))
    neck_base = np.array([length * 0.42, 0, body_z + body_r * 0.3])
    neck_angle = np.radians(_u(rng, 30, 70))
    neck_len = _u(rng, 0.25, 0.45) * length
    head_c = neck_base + neck_len * np.array([np.cos(neck_angle), 0, np.sin(neck_angle)])
    parts.append(rod(neck_base, head_c, body_r * 0.45))
    head_r = body_r * _u(rng, 0.55, 0.8)
    parts.append(ellipsoid([head_r * 1.5, head_r * 0.8, head_r * 0.8], head_c + [head_r * 0.6, 0, 0], pitch_deg=20))
    for sy in (-1, 1):  # ears: thin flaps
        parts.append(box([0.02, head_r * 0.5, head_r * 0.9], head_c + [0, sy * head_r * 0.5, head_r * 0.8],
                         roll_deg=sy * 20))
    tail_base = np.array([-length * 0.48, 0, body_z + body_r * 0.3])
    tail_dir = np.array([-np.cos(np.radians(_u(rng, 20, 70))), 0, -np.sin(np.radians(_u(rng, -30, 40)))])
    parts.append(rod(tail_base, tail_base + tail_dir * _u(rng, 0.2, 0.45) * length, _u(rng, 0.012, 0.025)))
    return parts


def _chair(rng: np.random.Generator) -> _Parts:
    w, d = _u(rng, 0.4, 0.55), _u(rng, 0.4, 0.55)
    seat_h, seat_t = _u(rng, 0.42, 0.5), _u(rng, 0.03, 0.06)
    leg_r = _u(rng, 0.015, 0.025)
    parts = [box([d, w, seat_t], [0, 0, seat_h])]
    for sx in (-1, 1):
        for sy in (-1, 1):
            parts.append(rod([sx * (d / 2 - 0.03), sy * (w / 2 - 0.03), seat_h], [sx * (d / 2 - 0.01),
                                                                                  sy * (w / 2 - 0.01), 0], leg_r))
    back_h = _u(rng, 0.35, 0.5)
    tilt = _u(rng, 5, 15)
    x_back = -d / 2 + 0.02
    for sy in (-1, 1):
        parts.append(rod([x_back, sy * (w / 2 - 0.02), seat_h], [x_back - back_h * np.sin(np.radians(tilt)),
                                                                 sy * (w / 2 - 0.02), seat_h + back_h], leg_r))
    n_slats = int(rng.integers(2, 6))
    for i in range(n_slats):
        y = -w / 2 + 0.05 + (w - 0.1) * (i + 0.5) / n_slats
        z = seat_h + back_h * 0.5
        parts.append(box([0.015, 0.025, back_h * 0.85], [x_back - back_h * 0.5 * np.sin(np.radians(tilt)), y, z],
                         pitch_deg=-tilt))
    parts.append(box([0.03, w, 0.06], [x_back - back_h * np.sin(np.radians(tilt)), 0, seat_h + back_h],
                     pitch_deg=-tilt))
    if rng.random() < 0.6:  # stretchers between the legs
        for sy in (-1, 1):
            parts.append(rod([-d / 2 + 0.02, sy * (w / 2 - 0.02), 0.15], [d / 2 - 0.02, sy * (w / 2 - 0.02), 0.15],
                             leg_r * 0.6))
    return parts


def _sofa(rng: np.random.Generator) -> _Parts:
    w, d = _u(rng, 1.4, 2.0), _u(rng, 0.75, 0.95)
    base_h, arm_w = _u(rng, 0.3, 0.42), _u(rng, 0.12, 0.22)
    parts = [box([d, w, base_h - 0.08], [0, 0, 0.08 + (base_h - 0.08) / 2])]
    for sx in (-1, 1):  # short feet
        for sy in (-1, 1):
            parts.append(rod([sx * (d / 2 - 0.06), sy * (w / 2 - 0.06), 0], [sx * (d / 2 - 0.06), sy * (w / 2 - 0.06),
                                                                             0.09], 0.025))
    back_h = _u(rng, 0.35, 0.5)
    parts.append(box([0.2, w, back_h], [-d / 2 + 0.1, 0, base_h + back_h / 2 - 0.05], pitch_deg=-8))
    arm_h = _u(rng, 0.18, 0.3)
    for sy in (-1, 1):
        parts.append(box([d, arm_w, base_h + arm_h], [0, sy * (w / 2 - arm_w / 2), (base_h + arm_h) / 2]))
    n_cush = int(rng.integers(2, 4))
    inner = w - 2 * arm_w
    for i in range(n_cush):  # seat cushions with gaps between them: concavities
        cw = inner / n_cush - 0.02
        parts.append(box([d - 0.25, cw, 0.12], [0.08, -inner / 2 + (i + 0.5) * inner / n_cush, base_h + 0.05]))
        parts.append(box([0.14, cw, back_h * 0.7], [-d / 2 + 0.26, -inner / 2 + (i + 0.5) * inner / n_cush,
                                                    base_h + back_h * 0.4], pitch_deg=-12))
    return parts


def _cabinet(rng: np.random.Generator) -> _Parts:
    w, d, h = _u(rng, 0.6, 1.0), _u(rng, 0.35, 0.55), _u(rng, 0.9, 1.8)
    t = _u(rng, 0.018, 0.03)
    parts = [
        box([d, t, h], [0, -w / 2 + t / 2, h / 2]), box([d, t, h], [0, w / 2 - t / 2, h / 2]),
        box([d, w, t], [0, 0, h - t / 2]), box([d, w, t], [0, 0, 0.06 + t / 2]),
        box([t, w, h], [-d / 2 + t / 2, 0, h / 2]),
        box([t, w - 2 * t, 0.06], [d / 2 - 0.03, 0, 0.03]),  # plinth
    ]
    n_shelves = int(rng.integers(2, 5))
    for i in range(1, n_shelves + 1):
        parts.append(box([d - t, w - 2 * t, t], [t / 2, 0, 0.06 + (h - 0.06) * i / (n_shelves + 1)]))
    # one open door hinged on the +y side, standing at an angle: a deep concavity behind it
    angle = _u(rng, 30, 110)
    door_w = w / 2
    hinge = np.array([d / 2, w / 2, 0])
    centre = hinge + door_w / 2 * np.array([np.sin(np.radians(angle)), -np.cos(np.radians(angle)), 0]) + [0, 0, h / 2]
    parts.append(box([t, door_w, h - 0.07], centre, yaw_deg=angle))
    parts.append(box([t, w / 2, h - 0.07], [d / 2 - t / 2, -w / 4, h / 2]))  # the closed door
    parts.append(rod([d / 2 + 0.03, -0.04, h * 0.5], [d / 2 + 0.03, -0.04, h * 0.6], 0.008))  # handle
    return parts


def _table(rng: np.random.Generator) -> _Parts:
    round_top = rng.random() < 0.4
    h, t = _u(rng, 0.65, 0.8), _u(rng, 0.025, 0.05)
    if round_top:
        r = _u(rng, 0.4, 0.6)
        parts = [trimesh.creation.cylinder(radius=r, height=t, sections=48)]
        parts[0].apply_translation([0, 0, h - t / 2])
        n_legs = int(rng.integers(3, 5))
        corners = [r * 0.7 * np.array([np.cos(a), np.sin(a)]) for a in np.linspace(0, 2 * np.pi, n_legs,
                                                                                   endpoint=False)]
    else:
        L, W = _u(rng, 0.9, 1.6), _u(rng, 0.6, 0.9)
        parts = [box([L, W, t], [0, 0, h - t / 2])]
        corners = [np.array([sx * (L / 2 - 0.06), sy * (W / 2 - 0.06)]) for sx in (-1, 1) for sy in (-1, 1)]
    leg_r = _u(rng, 0.015, 0.035)
    for c in corners:
        parts.append(rod([c[0], c[1], h - t], [c[0] * 1.05, c[1] * 1.05, 0], leg_r))
    for a, b in zip(corners, corners[1:] + corners[:1]):  # apron / stretchers
        parts.append(rod([a[0], a[1], h - t - 0.04], [b[0], b[1], h - t - 0.04], leg_r * 0.7))
    return parts


def _lamp(rng: np.random.Generator) -> _Parts:
    base_r, pole_h = _u(rng, 0.12, 0.2), _u(rng, 0.9, 1.6)
    parts = [trimesh.creation.cylinder(radius=base_r, height=0.03, sections=32)]
    parts[0].apply_translation([0, 0, 0.015])
    pole_r = _u(rng, 0.01, 0.018)
    parts.append(rod([0, 0, 0.03], [0, 0, pole_h], pole_r))
    arm_len, arm_angle = _u(rng, 0.2, 0.45), np.radians(_u(rng, 10, 50))
    tip = np.array([arm_len * np.cos(arm_angle), 0, pole_h + arm_len * np.sin(arm_angle)])
    parts.append(rod([0, 0, pole_h], tip, pole_r * 0.8))
    parts.append(ellipsoid([0.03, 0.03, 0.03], [0, 0, pole_h]))  # joint
    shade_r, shade_h = _u(rng, 0.12, 0.22), _u(rng, 0.12, 0.25)
    shade = _tube(shade_r, shade_r - 0.008, -shade_h / 2, shade_h / 2)  # hollow: seen from inside and out
    shade.apply_translation(tip - [0, 0, shade_h * 0.4])
    parts.append(shade)
    parts.append(ellipsoid([0.035, 0.035, 0.05], tip - [0, 0, shade_h * 0.3]))  # bulb
    return parts


def _statue(rng: np.random.Generator) -> _Parts:
    ped_h, ped_w = _u(rng, 0.2, 0.45), _u(rng, 0.35, 0.5)
    parts = [box([ped_w, ped_w, ped_h], [0, 0, ped_h / 2])]
    leg_len = _u(rng, 0.35, 0.55)
    stance = _u(rng, 0.06, 0.15)
    hip_z = ped_h + leg_len
    for sy in (-1, 1):
        parts.append(rod([_u(rng, -0.08, 0.08), sy * stance, ped_h], [0, sy * 0.08, hip_z], 0.045))
    torso_h = _u(rng, 0.35, 0.5)
    parts.append(ellipsoid([0.1, 0.16, torso_h / 2], [0, 0, hip_z + torso_h / 2]))
    shoulder_z = hip_z + torso_h * 0.9
    for sy in (-1, 1):
        elbow = np.array([_u(rng, -0.1, 0.2), sy * _u(rng, 0.22, 0.35), shoulder_z - _u(rng, -0.15, 0.2)])
        hand = elbow + np.array([_u(rng, -0.1, 0.25), sy * _u(rng, 0.0, 0.15), _u(rng, -0.25, 0.3)])
        parts += [rod([0, sy * 0.15, shoulder_z], elbow, 0.035), rod(elbow, hand, 0.03),
                  ellipsoid([0.035, 0.025, 0.045], hand)]
    parts.append(rod([0, 0, shoulder_z], [0, 0, shoulder_z + 0.08], 0.04))
    parts.append(ellipsoid([0.085, 0.075, 0.1], [0.01, 0, shoulder_z + 0.17]))
    if rng.random() < 0.5:  # a staff held upright: a thin full-height structure
        parts.append(rod([0.15, -0.3, ped_h], [0.15, -0.3, shoulder_z + 0.3], 0.012))
    return parts


def _vehicle(rng: np.random.Generator) -> _Parts:
    # a scale model car (a pedal car / ride-on toy) of 1.2 to 2 m
    L, W = _u(rng, 1.2, 2.0), _u(rng, 0.55, 0.85)
    wheel_r = _u(rng, 0.1, 0.16) * L / 1.5
    body_h = _u(rng, 0.25, 0.35) * L / 1.5
    clear = wheel_r * 0.6
    parts = [box([L, W, body_h], [0, 0, clear + body_h / 2])]
    cab_l = L * _u(rng, 0.35, 0.5)
    cab_h = body_h * _u(rng, 0.7, 1.0)
    cab_x = -L * _u(rng, 0.0, 0.12)
    pillar = 0.03
    for sx in (-1, 1):  # cabin pillars and roof: open windows (see-through structure)
        for sy in (-1, 1):
            parts.append(box([pillar, pillar, cab_h], [cab_x + sx * (cab_l / 2 - pillar), sy * (W / 2 - pillar),
                                                       clear + body_h + cab_h / 2]))
    parts.append(box([cab_l, W, 0.03], [cab_x, 0, clear + body_h + cab_h]))
    parts.append(box([0.03, W * 0.9, cab_h * 0.7], [cab_x + cab_l / 2 - 0.05, 0, clear + body_h + cab_h * 0.4],
                     pitch_deg=-25))
    for sx in (-1, 1):
        for sy in (-1, 1):
            centre = [sx * L * 0.32, sy * (W / 2 + 0.02), wheel_r]
            tyre = _torus(wheel_r * 0.75, wheel_r * 0.25, centre, axis=(0, 1, 0))
            hub = rod(np.add(centre, [0, -0.03, 0]), np.add(centre, [0, 0.03, 0]), wheel_r * 0.55, sections=16)
            parts += [tyre, hub]
    for sy in (-1, 1):  # mirrors
        parts.append(box([0.03, 0.08, 0.05], [cab_x + cab_l / 2, sy * (W / 2 + 0.05), clear + body_h + 0.05]))
    return parts


def _bicycle(rng: np.random.Generator) -> _Parts:
    wheel_r = _u(rng, 0.3, 0.36)
    base = _u(rng, 0.95, 1.1)
    tube = _u(rng, 0.012, 0.02)
    rear, front = np.array([-base / 2, 0, wheel_r]), np.array([base / 2, 0, wheel_r])
    parts = [_torus(wheel_r - 0.02, 0.02, rear, axis=(0, 1, 0)), _torus(wheel_r - 0.02, 0.02, front, axis=(0, 1, 0))]
    for centre in (rear, front):  # spokes: very thin structure
        for a in np.linspace(0, np.pi, int(rng.integers(4, 9)), endpoint=False):
            d = (wheel_r - 0.03) * np.array([np.cos(a), 0, np.sin(a)])
            parts.append(rod(centre - d, centre + d, 0.003, sections=6))
    crank = np.array([-base * 0.05, 0, wheel_r * 0.9])
    seat = np.array([-base * 0.18, 0, wheel_r + _u(rng, 0.45, 0.6)])
    head = np.array([base * 0.33, 0, wheel_r + _u(rng, 0.45, 0.6)])
    for a, b in [(rear, crank), (rear, seat), (crank, seat), (crank, head), (seat, head), (head, front)]:
        parts.append(rod(a, b, tube))
    parts.append(box([0.25, 0.1, 0.04], seat + [0, 0, 0.05]))
    bar = head + [0.05, 0, 0.12]
    parts.append(rod(head, bar, tube))
    parts.append(rod(bar + [0, -0.25, 0], bar + [0, 0.25, 0], tube * 0.9))
    parts.append(rod(crank + [0, -0.1, 0], crank + [0, 0.1, 0], 0.03))
    return parts


def _bookshelf(rng: np.random.Generator) -> _Parts:
    w, d, h = _u(rng, 0.7, 1.2), _u(rng, 0.25, 0.4), _u(rng, 1.0, 1.9)
    t = 0.02
    parts = [box([d, t, h], [0, -w / 2, h / 2]), box([d, t, h], [0, w / 2, h / 2]), box([t, w, h], [-d / 2, 0, h / 2])]
    n = int(rng.integers(3, 6))
    for i in range(n + 1):
        z = h * i / n
        parts.append(box([d, w, t], [0, 0, min(max(z, t / 2), h - t / 2)]))
        if i == n:
            break
        y = -w / 2 + t
        gap = h / n - 2 * t
        while y < w / 2 - 0.06:  # books of random widths and heights, some leaning
            bw = _u(rng, 0.02, 0.06)
            bh = gap * _u(rng, 0.55, 0.95)
            if rng.random() < 0.8:
                parts.append(box([d * _u(rng, 0.6, 0.9), bw, bh], [0, y + bw / 2, z + t / 2 + bh / 2]))
            y += bw + _u(rng, 0.0, 0.02)
    return parts


def _plant(rng: np.random.Generator) -> _Parts:
    pot_r, pot_h = _u(rng, 0.12, 0.22), _u(rng, 0.2, 0.35)
    parts = [_tube(pot_r, pot_r - 0.015, 0, pot_h),
             trimesh.creation.cylinder(radius=pot_r - 0.01, height=0.02, sections=32)]
    parts[1].apply_translation([0, 0, pot_h * 0.85])
    stem_h = _u(rng, 0.5, 1.2)
    parts.append(rod([0, 0, pot_h * 0.8], [0, 0, pot_h + stem_h], 0.015))
    for _ in range(int(rng.integers(8, 16))):
        z = pot_h + stem_h * _u(rng, 0.2, 1.0)
        yaw = _u(rng, 0, 360)
        length = _u(rng, 0.15, 0.35)
        pitch = _u(rng, -40, 10)
        direction = Rotation.from_euler("zy", [yaw, pitch], degrees=True).apply([1.0, 0, 0])
        parts.append(rod([0, 0, z], [0, 0, z] + direction * length * 0.3, 0.006, sections=6))
        parts.append(box([length, length * 0.35, 0.006], np.array([0, 0, z]) + direction * length * 0.65, yaw_deg=yaw,
                         pitch_deg=pitch))
    return parts


def _stool(rng: np.random.Generator) -> _Parts:
    r, h = _u(rng, 0.15, 0.22), _u(rng, 0.5, 0.8)
    parts = [trimesh.creation.cylinder(radius=r, height=0.04, sections=32)]
    parts[0].apply_translation([0, 0, h - 0.02])
    n = int(rng.integers(3, 5))
    feet = []
    for a in np.linspace(0, 2 * np.pi, n, endpoint=False):
        top = np.array([r * 0.6 * np.cos(a), r * 0.6 * np.sin(a), h - 0.04])
        foot = np.array([r * 1.3 * np.cos(a), r * 1.3 * np.sin(a), 0.0])
        parts.append(rod(top, foot, 0.015))
        feet.append(top + (foot - top) * 0.65)
    ring_z = feet[0][2]
    ring_r = float(np.hypot(feet[0][0], feet[0][1]))
    parts.append(_torus(ring_r, 0.01, [0, 0, ring_z]))  # foot ring
    return parts


def _tree(rng: np.random.Generator) -> _Parts:
    # a potted tree / coat-stand-like branching structure, recursively generated
    parts: _Parts = []

    def branch(start: np.ndarray, direction: np.ndarray, length: float, radius: float, depth: int) -> None:
        end = start + direction * length
        parts.append(rod(start, end, radius, sections=8))
        if depth == 0:
            parts.append(ellipsoid([0.06, 0.06, 0.05], end, subdivisions=1))
            return
        for _ in range(int(rng.integers(2, 4))):
            tilt = Rotation.from_euler("zy", [_u(rng, 0, 360), _u(rng, 20, 50)], degrees=True)
            branch(end, tilt.apply(direction), length * _u(rng, 0.55, 0.75), radius * 0.65, depth - 1)

    parts.append(trimesh.creation.cylinder(radius=0.18, height=0.05, sections=24))
    parts[0].apply_translation([0, 0, 0.025])
    branch(np.array([0, 0, 0.05]), np.array([0, 0, 1.0]), _u(rng, 0.5, 0.8), 0.03, 3)
    return parts


_BUILDERS: dict[str, Callable[[np.random.Generator], _Parts]] = {
    "quadruped": _quadruped, "chair": _chair, "sofa": _sofa, "cabinet": _cabinet, "table": _table,
    "lamp": _lamp, "statue": _statue, "vehicle": _vehicle, "bicycle": _bicycle, "bookshelf": _bookshelf,
    "plant": _plant, "stool": _stool, "tree": _tree,
}

#: names accepted by :func:`make_object`
OBJECT_NAMES: tuple[str, ...] = tuple(_BUILDERS)

#: size limits in metres of the largest bounding-box side
MIN_SIZE_M, MAX_SIZE_M = 0.5, 2.0


def make_object(name: str, seed: int = 0) -> trimesh.Trimesh:
    """Build the procedural object ``name`` for ``seed`` (deterministic).

    Returns a mesh in metres standing on z = 0, centred on the z axis (bounding-box centre at
    x = y = 0), whose largest bounding-box side lies in [0.5, 2] m.
    """
    if name not in _BUILDERS:
        raise ConfigError(f"object={name!r} is unknown (choose from {', '.join(OBJECT_NAMES)})")
    if int(seed) < 0:
        raise ConfigError(f"seed={seed} must be >= 0")
    rng = np.random.default_rng([zlib.crc32(name.encode()), int(seed)])
    mesh = trimesh.util.concatenate(_BUILDERS[name](rng))
    return _normalize(mesh, name)


def _normalize(mesh: trimesh.Trimesh, label: str) -> trimesh.Trimesh:
    lo, hi = mesh.bounds
    size = float(np.max(hi - lo))
    if size <= 0:
        raise ConfigError(f"mesh {label!r} is degenerate (zero size)")
    scale = 1.0
    if size > MAX_SIZE_M:
        scale = MAX_SIZE_M / size
    elif size < MIN_SIZE_M:
        scale = MIN_SIZE_M / size
    mesh.apply_scale(scale)
    lo, hi = mesh.bounds
    mesh.apply_translation([-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]])
    return mesh


_MESH_SUFFIXES = (".ply", ".obj", ".off", ".stl")


def load_mesh(path: str | os.PathLike[str], *, normalize: bool = True) -> trimesh.Trimesh:
    """Load a triangle mesh from a PLY, OBJ, OFF or STL file.

    Multi-part files are merged into one mesh. With ``normalize`` (default) the mesh is placed
    like the procedural objects (standing on z = 0, centred on the z axis) and scaled into
    [0.5, 2] m only if it lies outside that range; units are assumed to be metres.
    """
    p = Path(path)
    if not p.is_file():
        raise InputFileError(f"mesh file {p} does not exist")
    if p.suffix.lower() not in _MESH_SUFFIXES:
        raise InputFileError(f"mesh file {p}: suffix {p.suffix!r} is not one of {', '.join(_MESH_SUFFIXES)}")
    try:
        loaded = trimesh.load(p, force="mesh", process=True)
    except Exception as err:  # trimesh raises many unrelated types for corrupt files
        raise InputFileError(f"mesh file {p} could not be read: {err}") from err
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise InputFileError(f"mesh file {p} holds no triangles")
    return _normalize(loaded, str(p)) if normalize else loaded
