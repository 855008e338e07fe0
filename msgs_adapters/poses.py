"""Pose-like messages <-> float64 4x4 transforms, for rclpy and rosbags messages.

A pose message in frame ``header.frame_id`` (the parent) describing ``child_frame_id`` (or the
body) is the transform ``T_parent_child``: it maps points in the child frame into the parent
frame, ``p_parent = T_parent_child @ p_child``. Quaternions are (x, y, z, w); non-unit ones are
normalized, zero or non-finite ones raise :class:`PoseMessageError`. Covariances are 6x6
row-major over (x, y, z, roll, pitch, yaw), as in geometry_msgs.
"""
from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np

from msgs_adapters.errors import PoseMessageError
from msgs_adapters.header import header_from, split_stamp_ns, stamp_ns_from_header
from msgs_adapters.message_classes import ClassResolver
from msgs_adapters.quaternion import (
    ROTATION_TOLERANCE,
    checked_transform,
    quaternion_from_rotation,
    quaternions_from_rotations,
    rotation_from_quaternion,
)


def _vector(obj: Any, field: str) -> np.ndarray:
    try:
        values = np.array([float(obj.x), float(obj.y), float(obj.z)], dtype=np.float64)
    except (AttributeError, TypeError, ValueError) as err:
        raise PoseMessageError(f"{field}={obj!r} has no numeric x, y, z") from err
    if not np.isfinite(values).all():
        raise PoseMessageError(f"{field}=(x, y, z)={tuple(values.tolist())} is not finite")
    return values


def _quaternion(obj: Any, field: str) -> np.ndarray:
    try:
        return np.array([float(obj.x), float(obj.y), float(obj.z), float(obj.w)], dtype=np.float64)
    except (AttributeError, TypeError, ValueError) as err:
        raise PoseMessageError(f"{field}={obj!r} has no numeric x, y, z, w") from err


def _matrix(translation: np.ndarray, quaternion_xyzw: np.ndarray, field: str) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = rotation_from_quaternion(quaternion_xyzw, field)
    T[:3, 3] = translation
    return T


# --- Pose / Transform ------------------------------------------------------------------------

def T_from_pose(pose: Any) -> np.ndarray:
    """(4, 4) float64 ``T_parent_body`` of a geometry_msgs/Pose (``position``, ``orientation``)."""
    return _matrix(_vector(pose.position, "pose.position"), _quaternion(pose.orientation, "pose.orientation"),
                   "pose.orientation")


def T_from_transform(transform: Any) -> np.ndarray:
    """(4, 4) float64 of a geometry_msgs/Transform (``translation``, ``rotation``)."""
    return _matrix(_vector(transform.translation, "transform.translation"),
                   _quaternion(transform.rotation, "transform.rotation"), "transform.rotation")


def _translation_quaternion(T: np.ndarray, name: str) -> tuple[np.ndarray, np.ndarray]:
    matrix = checked_transform(T, name)
    return matrix[:3, 3], quaternion_from_rotation(matrix[:3, :3])


def _pose_msg(resolver: ClassResolver, T: np.ndarray, name: str) -> Any:
    translation, q = _translation_quaternion(T, name)
    x, y, z = (float(v) for v in translation)
    qx, qy, qz, qw = (float(v) for v in q)
    return resolver.make(
        "geometry_msgs/msg/Pose",
        position=resolver.make("geometry_msgs/msg/Point", x=x, y=y, z=z),
        orientation=resolver.make("geometry_msgs/msg/Quaternion", x=qx, y=qy, z=qz, w=qw))


def pose_from_T(T: np.ndarray, msg_cls: Any, *, typestore: Any = None) -> Any:
    """geometry_msgs/Pose of a (4, 4) rigid transform; ``msg_cls`` is the Pose class or any
    message class (or typestore) of the wanted flavour."""
    return _pose_msg(ClassResolver(msg_cls, typestore), T, "T")


def transform_from_T(T: np.ndarray, msg_cls: Any, *, typestore: Any = None) -> Any:
    """geometry_msgs/Transform of a (4, 4) rigid transform."""
    resolver = ClassResolver(msg_cls, typestore)
    translation, q = _translation_quaternion(T, "T")
    x, y, z = (float(v) for v in translation)
    qx, qy, qz, qw = (float(v) for v in q)
    return resolver.make(
        "geometry_msgs/msg/Transform",
        translation=resolver.make("geometry_msgs/msg/Vector3", x=x, y=y, z=z),
        rotation=resolver.make("geometry_msgs/msg/Quaternion", x=qx, y=qy, z=qz, w=qw))


# --- Stamped -----------------------------------------------------------------------------------

def T_from_pose_stamped(msg: Any) -> np.ndarray:
    """(4, 4) ``T_frame_body`` of a geometry_msgs/PoseStamped (frame = ``msg.header.frame_id``)."""
    return T_from_pose(msg.pose)


def pose_stamped_from_T(T_frame_body: np.ndarray, *, stamp_ns: int, frame_id: str, msg_cls: Any,
                        typestore: Any = None) -> Any:
    """geometry_msgs/PoseStamped of ``T_frame_body`` in ``frame_id`` at ``stamp_ns``."""
    resolver = ClassResolver(msg_cls, typestore)
    return resolver.make("geometry_msgs/msg/PoseStamped",
                         header=header_from(frame_id, stamp_ns, msg_cls, typestore=typestore),
                         pose=_pose_msg(resolver, T_frame_body, "T_frame_body"))


def pose_stamped_list_from_T(T_frame_body: np.ndarray, stamps_ns: Iterable[int], *, frame_id: str, msg_cls: Any,
                             typestore: Any = None) -> list[Any]:
    """geometry_msgs/PoseStamped of each of ``T_frame_body`` (N, 4, 4) at ``stamps_ns`` (N,) in
    ``frame_id``: the messages :func:`pose_stamped_from_T` gives one by one, built about 10x
    faster (the poses checked in one vectorised pass, the classes resolved once). A bad pose is
    refused with :func:`pose_stamped_from_T`'s own error."""
    poses = list(T_frame_body)
    stamps = [int(s) for s in stamps_ns]
    if not poses and not stamps:
        return []
    try:
        T = np.asarray(poses, dtype=np.float64)
    except ValueError:  # poses of different shapes
        T = np.zeros((0,))
    if T.ndim != 3 or T.shape[1:] != (4, 4) or len(T) != len(stamps) or not _all_rigid(T):
        if len(poses) == len(stamps):
            for pose, stamp in zip(poses, stamps):  # the first bad one raises, as one by one would
                pose_stamped_from_T(pose, stamp_ns=stamp, frame_id=frame_id, msg_cls=msg_cls, typestore=typestore)
        raise PoseMessageError(f"{len(poses)} poses for {len(stamps)} stamps; expected one (4, 4) per stamp")
    resolver = ClassResolver(msg_cls, typestore)
    names = ("geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/Pose", "geometry_msgs/msg/Point",
             "geometry_msgs/msg/Quaternion", "std_msgs/msg/Header", "builtin_interfaces/msg/Time")
    stamped_cls, pose_cls, point_cls, quaternion_cls, header_cls, time_cls = (resolver.get(n) for n in names)
    header_from(frame_id, stamps[0], msg_cls, typestore=typestore)  # frame_id and stamp checks, once
    out = []
    quaternions = quaternions_from_rotations(T[:, :3, :3]).tolist()
    for (x, y, z), (qx, qy, qz, qw), stamp in zip(T[:, :3, 3].tolist(), quaternions, stamps):
        sec, nanosec = split_stamp_ns(stamp)
        out.append(stamped_cls(
            header=header_cls(stamp=time_cls(sec=sec, nanosec=nanosec), frame_id=frame_id),
            pose=pose_cls(position=point_cls(x=x, y=y, z=z), orientation=quaternion_cls(x=qx, y=qy, z=qz, w=qw))))
    return out


def _all_rigid(T: np.ndarray) -> bool:
    """Every (4, 4) of ``T`` passes :func:`checked_transform` (vectorised)."""
    if not np.isfinite(T).all():
        return False
    bottom = np.abs(T[:, 3] - np.array([0.0, 0.0, 0.0, 1.0])).max(initial=0.0) <= ROTATION_TOLERANCE
    R = T[:, :3, :3]
    orthogonality = np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max(initial=0.0)
    determinant = np.abs(np.linalg.det(R) - 1.0).max(initial=0.0) if len(R) else 0.0
    return bool(bottom and orthogonality <= ROTATION_TOLERANCE and determinant <= ROTATION_TOLERANCE)


def T_from_transform_stamped(msg: Any) -> np.ndarray:
    """(4, 4) ``T_parent_child`` of a geometry_msgs/TransformStamped
    (parent = ``header.frame_id``, child = ``child_frame_id``)."""
    return T_from_transform(msg.transform)


def transform_stamped_from_T(T_parent_child: np.ndarray, *, stamp_ns: int, frame_id: str,
                             child_frame_id: str, msg_cls: Any, typestore: Any = None) -> Any:
    """geometry_msgs/TransformStamped (a TF edge) of ``T_parent_child``, parent = ``frame_id``."""
    resolver = ClassResolver(msg_cls, typestore)
    return resolver.make("geometry_msgs/msg/TransformStamped",
                         header=header_from(frame_id, stamp_ns, msg_cls, typestore=typestore),
                         child_frame_id=str(child_frame_id),
                         transform=transform_from_T(T_parent_child, msg_cls, typestore=typestore))


# --- Covariance ----------------------------------------------------------------------------------

def checked_covariance(covariance: Any, name: str = "covariance") -> np.ndarray:
    """``covariance`` ((36,) or (6, 6), row-major) as a finite (6, 6) float64 array."""
    values = np.asarray(covariance, dtype=np.float64)
    if values.size != 36:
        raise PoseMessageError(f"{name} has {values.size} values (shape {values.shape}); expected 36 / (6, 6)")
    if not np.isfinite(values).all():
        raise PoseMessageError(f"{name} has non-finite entries: {values.reshape(-1).tolist()}")
    return values.reshape(6, 6).copy()


def covariance6x6(msg: Any, which: str = "pose") -> np.ndarray:
    """(6, 6) float64 covariance (a copy) of an Odometry, PoseWithCovarianceStamped,
    PoseWithCovariance or TwistWithCovariance message.

    Args:
        which: for Odometry, ``'pose'`` (in ``header.frame_id``) or ``'twist'`` (in ``child_frame_id``).
    """
    if which not in ("pose", "twist"):
        raise PoseMessageError(f"which={which!r}; expected 'pose' or 'twist'")
    holder = msg
    if not hasattr(holder, "covariance"):
        holder = getattr(msg, which, None)
    if holder is None or not hasattr(holder, "covariance"):
        raise PoseMessageError(f"{type(msg).__name__} has no {which}.covariance field")
    return checked_covariance(holder.covariance, f"{which}.covariance")


def _pose_with_covariance(resolver: ClassResolver, T: np.ndarray, covariance: Any, name: str) -> Any:
    cov = np.zeros((6, 6)) if covariance is None else checked_covariance(covariance)
    return resolver.make("geometry_msgs/msg/PoseWithCovariance", pose=_pose_msg(resolver, T, name),
                         covariance=resolver.float64_array(cov, 36))


def T_from_pose_with_covariance_stamped(msg: Any) -> np.ndarray:
    """(4, 4) ``T_frame_body`` of a geometry_msgs/PoseWithCovarianceStamped (see :func:`covariance6x6`)."""
    return T_from_pose(msg.pose.pose)


def pose_with_covariance_stamped_from_T(T_frame_body: np.ndarray, *, stamp_ns: int, frame_id: str,
                                        msg_cls: Any, covariance: Any = None, typestore: Any = None) -> Any:
    """geometry_msgs/PoseWithCovarianceStamped; ``covariance`` (6, 6) or (36,), default zeros."""
    resolver = ClassResolver(msg_cls, typestore)
    return resolver.make("geometry_msgs/msg/PoseWithCovarianceStamped",
                         header=header_from(frame_id, stamp_ns, msg_cls, typestore=typestore),
                         pose=_pose_with_covariance(resolver, T_frame_body, covariance, "T_frame_body"))


# --- Odometry --------------------------------------------------------------------------------------

def T_from_odometry(msg: Any) -> np.ndarray:
    """(4, 4) ``T_parent_child`` of a nav_msgs/Odometry (parent = ``header.frame_id``, child =
    ``child_frame_id``)."""
    return T_from_pose(msg.pose.pose)


def twist_from_odometry(msg: Any) -> np.ndarray:
    """(6,) float64 twist (vx, vy, vz, wx, wy, wz) of a nav_msgs/Odometry, in ``child_frame_id``."""
    twist = msg.twist.twist
    return np.concatenate([_vector(twist.linear, "twist.linear"), _vector(twist.angular, "twist.angular")])


def odometry_from_T(T_parent_child: np.ndarray, *, stamp_ns: int, frame_id: str, child_frame_id: str,
                    msg_cls: Any, covariance: Any = None, twist: Any = None,
                    twist_covariance: Any = None, typestore: Any = None) -> Any:
    """nav_msgs/Odometry of ``T_parent_child``.

    Args:
        T_parent_child: (4, 4) pose of ``child_frame_id`` in ``frame_id``.
        covariance: pose covariance (6, 6) or (36,), default zeros.
        twist: (6,) (vx, vy, vz, wx, wy, wz) in ``child_frame_id``, default zeros.
        twist_covariance: (6, 6) or (36,), default zeros.
    """
    resolver = ClassResolver(msg_cls, typestore)
    velocity = np.zeros(6) if twist is None else np.asarray(twist, dtype=np.float64).reshape(-1)
    if velocity.shape != (6,) or not np.isfinite(velocity).all():
        raise PoseMessageError(f"twist={velocity.tolist()}; expected 6 finite values (vx, vy, vz, wx, wy, wz)")
    twist_cov = np.zeros((6, 6)) if twist_covariance is None else checked_covariance(
        twist_covariance, "twist_covariance")

    def vector3(values: np.ndarray) -> Any:
        return resolver.make("geometry_msgs/msg/Vector3", x=float(values[0]), y=float(values[1]),
                             z=float(values[2]))

    twist_msg = resolver.make(
        "geometry_msgs/msg/TwistWithCovariance",
        twist=resolver.make("geometry_msgs/msg/Twist", linear=vector3(velocity[:3]), angular=vector3(velocity[3:])),
        covariance=resolver.float64_array(twist_cov, 36))
    return resolver.make("nav_msgs/msg/Odometry",
                         header=header_from(frame_id, stamp_ns, msg_cls, typestore=typestore),
                         child_frame_id=str(child_frame_id),
                         pose=_pose_with_covariance(resolver, T_parent_child, covariance, "T_parent_child"),
                         twist=twist_msg)


# --- Path ---------------------------------------------------------------------------------------------

def path_from_poses(poses: Iterable[tuple[int, np.ndarray]], *, frame_id: str, msg_cls: Any,
                    typestore: Any = None, stamp_ns: int | None = None) -> Any:
    """nav_msgs/Path from ``(stamp_ns, T_frame_body)`` pairs, each pose stamped and in ``frame_id``.

    Args:
        stamp_ns: the Path's own stamp; default: the last pose's (0 for an empty path).
    """
    resolver = ClassResolver(msg_cls, typestore)
    pairs = list(poses)
    stamped = pose_stamped_list_from_T([T for _, T in pairs], [s for s, _ in pairs], frame_id=frame_id,
                                       msg_cls=msg_cls, typestore=typestore)
    if stamp_ns is None:
        stamp_ns = stamp_ns_from_header(stamped[-1].header) if stamped else 0
    return resolver.make("nav_msgs/msg/Path", header=header_from(frame_id, stamp_ns, msg_cls, typestore=typestore),
                         poses=stamped)


def poses_from_path(msg: Any) -> list[tuple[int, np.ndarray]]:
    """``(stamp_ns, T_frame_body)`` pairs of a nav_msgs/Path, in message order."""
    return [(stamp_ns_from_header(pose.header), T_from_pose(pose.pose)) for pose in msg.poses]
