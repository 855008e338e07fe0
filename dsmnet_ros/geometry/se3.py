"""SE(3) helpers on float64 4x4 matrices named ``T_target_source``.

Quaternions are (x, y, z, w) as in ROS messages and TUM files. Rotations go through
scipy.spatial.transform.Rotation, whose conventions match; output quaternions come from
:func:`msgs_adapters.quaternion_from_rotation` (numpy only), as in every message msgs_adapters builds.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from dsmnet_ros.errors import DsmnetError
from msgs_adapters.quaternion import quaternion_from_rotation


class PoseError(DsmnetError):
    """A pose, quaternion or transform is malformed (non-finite, zero-norm, wrong shape)."""


def make_T(rotation: np.ndarray | None = None, translation: np.ndarray | None = None) -> np.ndarray:
    """Build a 4x4 from a (3, 3) rotation and a (3,) translation (identity by default)."""
    T = np.eye(4)
    if rotation is not None:
        T[:3, :3] = rotation
    if translation is not None:
        T[:3, 3] = translation
    return T


def check_T(T: np.ndarray, name: str = "T") -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise PoseError(f"{name} must be 4x4, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise PoseError(f"{name} has non-finite entries")
    return T


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform (exact, no general matrix inverse)."""
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    out = np.zeros_like(T, dtype=np.float64)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -(Rt @ t[..., None])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply T (4, 4) to points (N, 3); keeps the points' float dtype."""
    R = T[:3, :3].astype(points.dtype, copy=False)
    t = T[:3, 3].astype(points.dtype, copy=False)
    return points @ R.T + t


def quat_to_R(quat_xyzw: np.ndarray, name: str = "quaternion") -> np.ndarray:
    """(x, y, z, w) -> (3, 3). Non-unit quaternions are normalized; zero or non-finite raise."""
    q = np.asarray(quat_xyzw, dtype=np.float64)
    norm = float(np.linalg.norm(q))
    if not np.all(np.isfinite(q)) or norm < 1e-12:
        raise PoseError(f"{name} {q.tolist()} is zero or non-finite")
    return Rotation.from_quat(q / norm).as_matrix()


def R_to_quat(R: np.ndarray) -> np.ndarray:
    """(3, 3) -> (x, y, z, w) with w >= 0: :func:`msgs_adapters.quaternion_from_rotation`, the one
    function every output quaternion (messages, /tf, TUM files) is built with."""
    return quaternion_from_rotation(R)


def T_from_xyz_quat(xyz: np.ndarray, quat_xyzw: np.ndarray) -> np.ndarray:
    return make_T(quat_to_R(quat_xyzw), np.asarray(xyz, dtype=np.float64))


def xyz_quat_from_T(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return T[:3, 3].copy(), R_to_quat(T[:3, :3])


def exp_se3(xi: np.ndarray) -> np.ndarray:
    """Rotation-vector parametrisation: xi = (rx, ry, rz, tx, ty, tz) -> 4x4 (R = exp(r), t)."""
    xi = np.asarray(xi, dtype=np.float64)
    return make_T(Rotation.from_rotvec(xi[:3]).as_matrix(), xi[3:6])


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of a rotation matrix in degrees, clipped for numerical safety."""
    cos = (np.trace(R) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def pose_error(T_est: np.ndarray, T_gt: np.ndarray) -> tuple[float, float]:
    """(E_R in degrees, E_t in metres) as in the paper: arccos((tr(R_gt^T R) - 1)/2), ||t_gt - t||."""
    E_R = rotation_angle_deg(T_gt[:3, :3].T @ T_est[:3, :3])
    E_t = float(np.linalg.norm(T_gt[:3, 3] - T_est[:3, 3]))
    return E_R, E_t


def interpolate(stamps_ns: np.ndarray, poses: np.ndarray, query_ns: np.ndarray) -> np.ndarray:
    """SLERP rotations and lerp translations of ``poses`` (M, 4, 4) at ``query_ns`` (Q,).

    ``stamps_ns`` must be strictly increasing and the queries inside [first, last].
    """
    stamps = np.asarray(stamps_ns, dtype=np.int64)
    query = np.atleast_1d(np.asarray(query_ns, dtype=np.int64))
    if stamps.ndim != 1 or len(stamps) != len(poses) or len(stamps) == 0:
        raise PoseError(f"interpolate: {len(stamps)} stamps for {len(poses)} poses")
    if len(stamps) == 1:
        if np.any(query != stamps[0]):
            raise PoseError("interpolate: a single pose can only be queried at its own stamp")
        return np.repeat(poses[:1], len(query), axis=0)
    if np.any(np.diff(stamps) <= 0):
        raise PoseError("interpolate: stamps must be strictly increasing")
    if query.min() < stamps[0] or query.max() > stamps[-1]:
        raise PoseError(f"interpolate: query outside [{stamps[0]}, {stamps[-1]}] ns")
    t0 = stamps[0]
    rel = (stamps - t0).astype(np.float64)
    relq = (query - t0).astype(np.float64)
    slerp = Slerp(rel, Rotation.from_matrix(poses[:, :3, :3]))
    out = np.repeat(np.eye(4)[None], len(query), axis=0)
    out[:, :3, :3] = slerp(relq).as_matrix()
    for k in range(3):
        out[:, k, 3] = np.interp(relq, rel, poses[:, k, 3])
    return out


def orthonormalize(T: np.ndarray) -> np.ndarray:
    """The nearest rigid transform: the rotation block projected onto SO(3) (SVD), last row exact.

    Products of many float64 transforms (and small_gicp results, which carry their initial
    guess's rounding) drift off SO(3); compounded, that drift grows, and message builders that
    check rotations reject such poses.
    """
    U, _, Vt = np.linalg.svd(T[:3, :3])
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    out = np.eye(4)
    out[:3, :3] = R
    out[:3, 3] = T[:3, 3]
    return out


def log_se3_batch(T: np.ndarray) -> np.ndarray:
    """(N, 4, 4) poses -> (N, 6) tangent vectors ``[w, u]`` as gtsam's ``Pose3.Logmap`` gives them
    (rotation first; ``u`` the translation through the inverse left Jacobian of SO(3)), in one
    vectorised pass. Rotations within 1e-3 rad of pi, where the axis is ill-conditioned, are left
    to gtsam one by one."""
    T = np.asarray(T, dtype=np.float64).reshape(-1, 4, 4)
    R, t = T[:, :3, :3], T[:, :3, 3]
    cos = np.clip((np.trace(R, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    vee = 0.5 * np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], axis=1)
    theta = np.arctan2(np.linalg.norm(vee, axis=1), cos)  # |vee| = sin(theta): accurate near 0
    small = theta < 1e-4
    # theta / sin(theta), with its series near 0
    scale = np.where(small, 1.0 + theta ** 2 / 6.0, theta / np.where(small, 1.0, np.sin(theta)))
    w = vee * scale[:, None]
    # u = t - 0.5 [w]x t + (1 - theta / (2 tan(theta / 2))) / theta^2 [w]x^2 t
    wt = np.cross(w, t)
    wwt = np.cross(w, wt)
    half = 0.5 * theta
    coef = np.where(small, 1.0 / 12.0 + theta ** 2 / 720.0,
                    (1.0 - half / np.where(small, 1.0, np.tan(np.where(small, 1.0, half))))
                    / np.where(small, 1.0, theta ** 2))
    u = t - 0.5 * wt + coef[:, None] * wwt
    out = np.concatenate([w, u], axis=1)
    near_pi = np.nonzero(theta > np.pi - 1e-3)[0]
    if len(near_pi):
        import gtsam

        for i in near_pi:
            out[i] = np.asarray(gtsam.Pose3.Logmap(gtsam.Pose3(gtsam.Rot3(orthonormalize(T[i])[:3, :3]), t[i].copy())),
                                dtype=np.float64).reshape(6)
    return out
