"""Quaternion <-> rotation matrix in numpy (ROS order x, y, z, w; Hamilton convention).

Kept here, numpy-only, so msgs_adapters depends on nothing but numpy.
"""
from __future__ import annotations

import numpy as np

from msgs_adapters.errors import PoseMessageError

#: Largest accepted ``|R^T R - I|`` (max abs entry) and ``|det R - 1|`` for a rotation block.
ROTATION_TOLERANCE = 1e-6
_NORM_FLOOR = 1e-12


def normalized_quaternion(quaternion_xyzw: np.ndarray | tuple[float, float, float, float],
                          field: str = "orientation") -> np.ndarray:
    """Unit (4,) float64 quaternion (x, y, z, w); raises on a zero or non-finite one."""
    q = np.asarray(quaternion_xyzw, dtype=np.float64).reshape(4)
    if not np.isfinite(q).all():
        raise PoseMessageError(f"{field}=(x, y, z, w)={tuple(q.tolist())} is not finite")
    norm = float(np.linalg.norm(q))
    if norm < _NORM_FLOOR:
        raise PoseMessageError(f"{field}=(x, y, z, w)={tuple(q.tolist())} has zero norm")
    return q / norm


def rotation_from_quaternion(quaternion_xyzw: np.ndarray, field: str = "orientation") -> np.ndarray:
    """(3, 3) float64 rotation matrix of a quaternion (x, y, z, w), normalized first."""
    x, y, z, w = normalized_quaternion(quaternion_xyzw, field)
    return np.array([
        [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - z * w), 2.0 * (x * z + y * w)],
        [2.0 * (x * y + z * w), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - x * w)],
        [2.0 * (x * z - y * w), 2.0 * (y * z + x * w), 1.0 - 2.0 * (x * x + y * y)],
    ])


def quaternion_from_rotation(rotation: np.ndarray) -> np.ndarray:
    """Unit (4,) quaternion (x, y, z, w) with w >= 0 of a (3, 3) rotation matrix.

    Uses the largest of the four diagonal combinations (Shepperd's method), so it is accurate
    for every angle, including 180 degrees.
    """
    m = np.asarray(rotation, dtype=np.float64)
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    candidates = (trace, m[0, 0], m[1, 1], m[2, 2])
    best = int(np.argmax(candidates))
    if best == 0:
        s = 2.0 * np.sqrt(max(1.0 + trace, 0.0))
        q = np.array([(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s])
    elif best == 1:
        s = 2.0 * np.sqrt(max(1.0 + m[0, 0] - m[1, 1] - m[2, 2], 0.0))
        q = np.array([0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s])
    elif best == 2:
        s = 2.0 * np.sqrt(max(1.0 - m[0, 0] + m[1, 1] - m[2, 2], 0.0))
        q = np.array([(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s])
    else:
        s = 2.0 * np.sqrt(max(1.0 - m[0, 0] - m[1, 1] + m[2, 2], 0.0))
        q = np.array([(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s])
    q /= np.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])  # as the batched version sums
    return -q if q[3] < 0.0 else q


def quaternions_from_rotations(rotations: np.ndarray) -> np.ndarray:
    """(N, 4) unit quaternions (x, y, z, w), w >= 0, of (N, 3, 3) rotations: exactly what
    :func:`quaternion_from_rotation` gives for each, in one vectorised pass."""
    m = np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
    m00, m01, m02 = m[:, 0, 0], m[:, 0, 1], m[:, 0, 2]
    m10, m11, m12 = m[:, 1, 0], m[:, 1, 1], m[:, 1, 2]
    m20, m21, m22 = m[:, 2, 0], m[:, 2, 1], m[:, 2, 2]
    trace = m00 + m11 + m22
    best = np.argmax(np.stack([trace, m00, m11, m22], axis=1), axis=1)
    q = np.empty((len(m), 4))
    with np.errstate(divide="ignore", invalid="ignore"):  # the rows another case takes
        s = 2.0 * np.sqrt(np.maximum(1.0 + trace, 0.0))
        cases = [np.stack([(m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s, 0.25 * s], axis=1)]
        s = 2.0 * np.sqrt(np.maximum(1.0 + m00 - m11 - m22, 0.0))
        cases.append(np.stack([0.25 * s, (m01 + m10) / s, (m02 + m20) / s, (m21 - m12) / s], axis=1))
        s = 2.0 * np.sqrt(np.maximum(1.0 - m00 + m11 - m22, 0.0))
        cases.append(np.stack([(m01 + m10) / s, 0.25 * s, (m12 + m21) / s, (m02 - m20) / s], axis=1))
        s = 2.0 * np.sqrt(np.maximum(1.0 - m00 - m11 + m22, 0.0))
        cases.append(np.stack([(m02 + m20) / s, (m12 + m21) / s, 0.25 * s, (m10 - m01) / s], axis=1))
    for k, case in enumerate(cases):
        q[best == k] = case[best == k]
    q /= np.sqrt(q[:, 0] * q[:, 0] + q[:, 1] * q[:, 1] + q[:, 2] * q[:, 2] + q[:, 3] * q[:, 3])[:, None]
    q[q[:, 3] < 0.0] *= -1.0
    return q


def checked_transform(T: np.ndarray, name: str = "T") -> np.ndarray:
    """``T`` as a (4, 4) float64 rigid transform, or :class:`PoseMessageError` naming what is wrong
    (shape, non-finite entries, bottom row, non-orthonormal or reflecting rotation block)."""
    matrix = np.asarray(T, dtype=np.float64)
    if matrix.shape != (4, 4):
        raise PoseMessageError(f"{name} has shape {matrix.shape}; expected (4, 4)")
    if not np.isfinite(matrix).all():
        raise PoseMessageError(f"{name} has non-finite entries: {matrix.tolist()}")
    if not np.allclose(matrix[3], (0.0, 0.0, 0.0, 1.0), atol=ROTATION_TOLERANCE, rtol=0.0):
        raise PoseMessageError(f"{name}[3]={matrix[3].tolist()}; expected [0, 0, 0, 1]")
    rotation = matrix[:3, :3]
    orthogonality = float(np.abs(rotation.T @ rotation - np.eye(3)).max())
    determinant = float(np.linalg.det(rotation))
    if orthogonality > ROTATION_TOLERANCE or abs(determinant - 1.0) > ROTATION_TOLERANCE:
        raise PoseMessageError(
            f"{name}[:3, :3] is not a rotation: max |R^T R - I| = {orthogonality:.3g}, det = {determinant:.6g}")
    return matrix
