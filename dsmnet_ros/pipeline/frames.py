"""The one cloud-frame rule of the node and of ``refine-bag``: how to read a cloud's frame_id.

The core reads a cloud either in the odometry's child frame (``'sensor'``: ``T_odom_sensor`` of
the odometry places it) or in the odometry frame (``'odom'``, FAST-LIO-style registered clouds).
A cloud in any other frame must be brought into one of those first, with a static extrinsic;
this module decides which, from the cloud's frame_id, the odometry's frame_id/child_frame_id,
``frames.*`` and the static transforms (``/tf_static``), or says why the cloud must be dropped.

``frames.cloud_frame='auto'`` (the default), for a cloud in frame F, with the odometry in O and
its child frame C (REP-105: ``map -> odom -> base_link -> velodyne``)::

    F in {frames.odom_frame, O}                 -> 'odom'
    no odometry seen yet                        -> wait (held, bounded; released by the first one)
    F == C, or F or C empty (nothing to check)  -> 'sensor'
    frames.cloud_extrinsic set                  -> 'sensor', points_C = T_C_F @ points_F (given)
    /tf_static chains C .. F                    -> 'sensor', points_C = T_C_F @ points_F
    /tf_static chains O .. F                    -> 'odom',   points_O = T_O_F @ points_F
    otherwise (e.g. a cloud in 'map')           -> dropped: drops.frame, naming the missing link

``'sensor'`` and ``'odom'`` force the reading (``'sensor'`` still applies
``frames.cloud_extrinsic``); a frame that contradicts it gets one warning. Each mismatch that is
resolved (an extrinsic applied, an odometry frame that differs from ``frames.odom_frame``) is
reported once through :meth:`CloudFramePolicy.drain_notes`.

No ROS here: the node feeds it from rclpy messages and refine-bag from a bag, so both read
every cloud the same way (``test/test_frames.py`` checks the rule, ``test/test_tf_node.py`` and
``test/test_tf_refine_bag.py`` the two transports).
"""
from __future__ import annotations

import collections
import threading
from typing import Any, NamedTuple, Protocol

import numpy as np

from dsmnet_ros.errors import ConfigError, DsmnetError
from dsmnet_ros.geometry.se3 import check_T, invert, make_T, transform_points

#: the drop reason of a cloud whose frame cannot be resolved
FRAME_DROP = "frame"
#: the drop reason of a cloud that waited for the first odometry while too many newer ones came
WAIT_OVERFLOW_DROP = "pending_overflow"


class FrameLookupError(DsmnetError):
    """No chain of static transforms links two frames; the message names the missing link."""


class _FramesSettings(Protocol):  # dsmnet_ros.config.FramesConfig, duck-typed (no config import)
    odom_frame: str
    cloud_frame: str
    cloud_extrinsic: str


def parse_xyz_rpy(text: str, name: str = "frames.cloud_extrinsic") -> np.ndarray | None:
    """``"x y z roll pitch yaw"`` (metres, radians; commas allowed) -> (4, 4) T, or None if blank.

    Rotation as tf2's ``setRPY``: ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``.
    """
    parts = str(text).replace(",", " ").split()
    if not parts:
        return None
    try:
        values = [float(p) for p in parts]
    except ValueError as err:
        raise ConfigError(f"{name}={text!r}: expected 6 numbers 'x y z roll pitch yaw'") from err
    if len(values) != 6 or not all(np.isfinite(values)):
        raise ConfigError(f"{name}={text!r}: expected 6 finite numbers 'x y z roll pitch yaw' "
                          f"(metres, radians), got {len(values)}")
    from scipy.spatial.transform import Rotation

    rotation = Rotation.from_euler("xyz", values[3:]).as_matrix()  # extrinsic x, y, z = Rz Ry Rx
    return make_T(rotation, np.array(values[:3]))


class StaticTransforms:
    """Static transforms (what ``/tf_static`` carries) as a tf tree: each child has one parent.

    :meth:`lookup` chains them both ways, as tf2's ``lookupTransform`` does for static frames.
    Thread-safe (the node's /tf_static callback writes while the cloud callback reads).
    """

    def __init__(self) -> None:
        self._parent: dict[str, tuple[str, np.ndarray]] = {}  # child -> (parent, T_parent_child)
        self._lock = threading.Lock()

    def set(self, parent: str, child: str, T_parent_child: np.ndarray) -> bool:
        """Add or replace ``parent -> child``; False (ignored) for an empty or self link."""
        if not parent or not child or parent == child:
            return False
        T = check_T(T_parent_child, f"static transform {parent} -> {child}")
        with self._lock:
            self._parent[child] = (parent, T.copy())
        return True

    def __len__(self) -> int:
        with self._lock:
            return len(self._parent)

    def edges(self) -> list[tuple[str, str]]:
        """(parent, child) of every transform held."""
        with self._lock:
            return [(parent, child) for child, (parent, _) in self._parent.items()]

    def _chain_up(self, frame: str) -> list[tuple[str, np.ndarray]]:
        """[(ancestor, T_ancestor_frame)] from ``frame`` itself (identity) up to its root."""
        chain = [(frame, np.eye(4))]
        seen, current, T_current_frame = {frame}, frame, np.eye(4)
        while current in self._parent:
            parent, T_parent_current = self._parent[current]
            if parent in seen:  # a loop in what was published: stop at the repeat
                break
            T_current_frame = T_parent_current @ T_current_frame  # now T_parent_frame
            chain.append((parent, T_current_frame))
            seen.add(parent)
            current = parent
        return chain

    def lookup(self, target: str, source: str) -> np.ndarray:
        """``T_target_source`` (4, 4) float64; raises :class:`FrameLookupError` naming the gap."""
        if target == source:
            return np.eye(4)
        with self._lock:
            up_source = self._chain_up(source)
            up_target = self._chain_up(target)
            anything = bool(self._parent)
        T_ancestor_target = dict(up_target)
        for ancestor, T_ancestor_source in up_source:  # lowest common ancestor first
            if ancestor in T_ancestor_target:
                return invert(T_ancestor_target[ancestor]) @ T_ancestor_source
        source_root, target_root = up_source[-1][0], up_target[-1][0]
        raise FrameLookupError(
            f"no static transform links {source!r} to {target!r}: the missing link is between "
            f"{source_root!r} (the top of {source!r}'s tree) and {target_root!r} (the top of "
            f"{target!r}'s tree); publish {target_root} -> {source_root} on /tf_static"
            if anything else
            f"no static transform links {source!r} to {target!r}: nothing was received on /tf_static")


class CloudFrame(NamedTuple):
    """How to hand a cloud to the core.

    ``frame``: 'sensor' or 'odom' (the core's ``add_cloud(frame=...)``). ``T_target_cloud``:
    (4, 4) extrinsic from the cloud's frame into the odometry child frame (sensor) or the
    odometry frame (odom), or None for identity. ``via``: 'same', 'tf_static', 'parameter' or
    'forced' (an explicit ``frames.cloud_frame``).
    """

    frame: str
    T_target_cloud: np.ndarray | None
    via: str

    def apply(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) points of the cloud's frame, in the frame the core reads (dtype kept)."""
        if self.T_target_cloud is None:
            return points
        return transform_points(self.T_target_cloud, points)


class FrameDrop(NamedTuple):
    """A cloud that must be dropped: ``reason`` (a drop counter), ``kind`` (a throttle key, one
    per frame pair) and the ``message`` to warn with."""

    reason: str
    kind: str
    message: str


class Resolved(NamedTuple):
    """A cloud's payload (whatever the caller submitted) and what to do with it."""

    payload: Any
    decision: CloudFrame | FrameDrop


class CloudFramePolicy:
    """The cloud-frame rule (module docstring) with the state it needs: the odometry frames seen,
    the static transforms, and the clouds waiting for the first odometry.

    Usage, for every message in arrival order (thread-safe: node callbacks may run concurrently)::

        policy.statics.set(parent, child, T_parent_child)                  # each /tf_static transform
        for r in policy.observe_odometry(odom.header.frame_id, odom.child_frame_id): ...  # released
        for r in policy.submit(cloud.header.frame_id, payload): ...        # [] while waiting
        for note in policy.drain_notes(): warn(note)                       # one-time mismatch notes
    """

    def __init__(self, frames: _FramesSettings, *, max_waiting: int = 50,
                 statics: StaticTransforms | None = None) -> None:
        self.statics = statics if statics is not None else StaticTransforms()
        self._lock = threading.RLock()
        self._frames = frames
        self._T_manual = parse_xyz_rpy(frames.cloud_extrinsic)
        self.max_waiting = int(max_waiting)
        self._odom_frame = ""
        self._child_frame = ""
        self._odometry_seen = False
        self._waiting: collections.deque[tuple[str, Any]] = collections.deque()
        self._notes: list[str] = []
        self._noted: set[str] = set()

    # ---- configuration and odometry -------------------------------------------------------------
    def set_config(self, frames: _FramesSettings) -> None:
        """Follow a changed ``frames`` section (a live parameter update)."""
        with self._lock:
            if frames is not self._frames:
                self._T_manual = parse_xyz_rpy(frames.cloud_extrinsic)
                self._frames = frames

    def observe_odometry(self, frame_id: str, child_frame_id: str) -> list[Resolved]:
        """Record an odometry message's frames; returns the clouds that waited for the first one
        (hand them to the core before this odometry, in order)."""
        with self._lock:
            self._odom_frame, self._child_frame = str(frame_id), str(child_frame_id)
            self._odometry_seen = True
            configured = self._frames.odom_frame
            if configured and frame_id and frame_id != configured:
                self._note(f"odom:{frame_id}", (
                    f"odometry comes in frame {frame_id!r} but frames.odom_frame is {configured!r}: "
                    f"map->odom is published as {configured!r} -> its child, so the TF tree stays split "
                    f"until -p frames.odom_frame:={frame_id}; clouds in either frame read as odom-frame"))
            waiting, self._waiting = list(self._waiting), collections.deque()
            return [Resolved(payload, self._decide(frame)) for frame, payload in waiting]

    # ---- clouds ---------------------------------------------------------------------------------
    def submit(self, cloud_frame_id: str, payload: Any) -> list[Resolved]:
        """A cloud arrives: [its decision], or [] while it waits for the first odometry (plus the
        oldest waiting cloud as a drop when more than ``max_waiting`` wait)."""
        frame_id = str(cloud_frame_id)
        with self._lock:
            if self._must_wait(frame_id):
                self._waiting.append((frame_id, payload))
                out = []
                while len(self._waiting) > max(self.max_waiting, 1):
                    _, old = self._waiting.popleft()
                    out.append(Resolved(old, FrameDrop(
                        WAIT_OVERFLOW_DROP, "frame_wait",
                        f"no odometry yet to tell how to read clouds in {frame_id!r}: dropped the "
                        f"oldest of {self.max_waiting + 1} waiting clouds (sync.max_pending_clouds)")))
                return out
            return [Resolved(payload, self._decide(frame_id))]

    def decide(self, cloud_frame_id: str) -> CloudFrame | FrameDrop | None:
        """The decision for a cloud in ``cloud_frame_id`` now; None where it would wait."""
        with self._lock:
            if self._must_wait(str(cloud_frame_id)):
                return None
            return self._decide(str(cloud_frame_id))

    @property
    def waiting(self) -> int:
        """Clouds held until the first odometry."""
        with self._lock:
            return len(self._waiting)

    def take_waiting(self) -> list[Any]:
        """Remove and return the payloads of the clouds held for the first odometry (end of input:
        they will never get one)."""
        with self._lock:
            waiting, self._waiting = [payload for _, payload in self._waiting], collections.deque()
            return waiting

    def drain_notes(self) -> list[str]:
        """One-time warnings (frame mismatches that were resolved or forced) since the last call."""
        with self._lock:
            notes, self._notes = self._notes, []
            return notes

    # ---- the rule -------------------------------------------------------------------------------
    def _odom_frames(self) -> set[str]:
        return {self._frames.odom_frame, self._odom_frame} - {""}

    def _must_wait(self, frame_id: str) -> bool:
        return (self._frames.cloud_frame == "auto" and not self._odometry_seen
                and frame_id not in self._odom_frames())

    def _note(self, key: str, message: str) -> None:
        if key not in self._noted:
            self._noted.add(key)
            self._notes.append(message)

    def _decide(self, frame_id: str) -> CloudFrame | FrameDrop:
        mode, child = self._frames.cloud_frame, self._child_frame
        odom_frames = self._odom_frames()
        if mode == "odom":
            if frame_id and odom_frames and frame_id not in odom_frames:
                self._note(f"forced_odom:{frame_id}", (
                    f"clouds in {frame_id!r} are read as odometry-frame clouds "
                    f"(frames.cloud_frame='odom'), though the odometry frame is "
                    f"{' / '.join(sorted(odom_frames))!r}"))
            return CloudFrame("odom", None, "forced")
        if mode == "sensor":
            if self._T_manual is not None:
                return CloudFrame("sensor", self._T_manual, "parameter")
            if frame_id and child and frame_id != child:
                self._note(f"forced_sensor:{frame_id}", (
                    f"clouds in {frame_id!r} are read as if in the odometry's child frame {child!r} "
                    "(frames.cloud_frame='sensor', no frames.cloud_extrinsic): the map is wrong unless "
                    "the two frames coincide"))
            return CloudFrame("sensor", None, "forced")
        # auto
        if frame_id in odom_frames:
            return CloudFrame("odom", None, "same")
        if not frame_id or not child or frame_id == child:
            if not frame_id or not child:
                self._note("empty_frame", (
                    f"cloud frame_id {frame_id!r} / odometry child_frame_id {child!r}: one is empty, so "
                    "the cloud frame cannot be checked; clouds are read in the odometry's child frame"))
            return CloudFrame("sensor", None, "same")
        if self._T_manual is not None:
            self._note(f"manual:{frame_id}", (
                f"clouds in {frame_id!r} (odometry child frame {child!r}) are brought into {child!r} "
                "with frames.cloud_extrinsic"))
            return CloudFrame("sensor", self._T_manual, "parameter")
        try:
            T_child_cloud = self.statics.lookup(child, frame_id)
        except FrameLookupError as err:
            missing_child = err
        else:
            self._note(f"static:{frame_id}", (
                f"clouds in {frame_id!r} are brought into the odometry child frame {child!r} with the "
                f"/tf_static extrinsic (t = {np.round(T_child_cloud[:3, 3], 4).tolist()} m)"))
            return CloudFrame("sensor", T_child_cloud, "tf_static")
        odom_frame = self._odom_frame or self._frames.odom_frame
        try:
            T_odom_cloud = self.statics.lookup(odom_frame, frame_id)
        except FrameLookupError:
            pass
        else:
            self._note(f"static_odom:{frame_id}", (
                f"clouds in {frame_id!r} are brought into the odometry frame {odom_frame!r} with /tf_static"))
            return CloudFrame("odom", T_odom_cloud, "tf_static")
        return FrameDrop(FRAME_DROP, f"frame:{frame_id}", (
            f"dropped a cloud in frame {frame_id!r}: it is neither the odometry frame "
            f"{' / '.join(sorted(odom_frames))!r} nor its child frame {child!r}, and {missing_child}; "
            "or give the extrinsic by hand with frames.cloud_extrinsic"))
