"""TF for the refiner node: the map->odom broadcast on ``/tf`` and the ``/tf_static`` listener.

REP-105: the odometry stack publishes ``odom -> base_link`` (and the robot ``base_link ->
velodyne`` on ``/tf_static``); the refiner publishes ``map -> odom``. The message type,
``tf2_msgs/msg/TFMessage``, comes from a ROS install or from the package that
``launch_scripts/build_tf2_msgs.sh`` builds at set-up (the PyPI wheels have none).

* :class:`MapOdomBroadcaster` uses ``tf2_ros.TransformBroadcaster`` where tf2_ros imports (a ROS
  workspace), else a plain publisher with the QoS tf2 listeners expect: reliable, keep_last 100,
  volatile (tf2_ros's ``DynamicBroadcasterQoS``).
* :func:`subscribe_static` feeds every ``/tf_static`` transform (reliable, transient local,
  keep_last 100: tf2_ros's ``StaticListenerQoS``, so a late-joining node still gets them) into a
  callback as ``(parent, child, T_parent_child)``. The frame rule that uses them is ROS-free:
  :mod:`dsmnet_ros.pipeline.frames`.
"""
from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from dsmnet_ros.geometry.se3 import xyz_quat_from_T
from msgs_adapters import MsgsAdapterError, T_from_transform

TF_TOPIC = "/tf"
TF_STATIC_TOPIC = "/tf_static"
#: what tf2_ros's TransformBroadcaster and TransformListener use on /tf
TF_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE,
                    durability=DurabilityPolicy.VOLATILE)
#: what tf2_ros's StaticTransformBroadcaster and the static listener use on /tf_static
TF_STATIC_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE,
                           durability=DurabilityPolicy.TRANSIENT_LOCAL)


def tf_message_class() -> Any:
    """``tf2_msgs.msg.TFMessage``; raises ImportError with the fix when it is not built."""
    try:
        from tf2_msgs.msg import TFMessage
    except ImportError as err:
        raise ImportError("tf2_msgs is not importable: run `make setup` (launch_scripts/build_tf2_msgs.sh "
                          "builds it) or source a ROS install") from err
    return TFMessage


def fill_transform(transform: Any, T_parent_child: np.ndarray) -> None:
    """Write a (4, 4) transform into a geometry_msgs/Transform in place."""
    xyz, q = xyz_quat_from_T(np.asarray(T_parent_child, dtype=np.float64))
    transform.translation.x, transform.translation.y, transform.translation.z = (float(v) for v in xyz)
    (transform.rotation.x, transform.rotation.y, transform.rotation.z,
     transform.rotation.w) = (float(v) for v in q)


class MapOdomBroadcaster:
    """Publishes ``T_parent_child`` (map -> odom) on /tf, stamped as asked.

    ``via`` says which path it took: 'tf2_ros' or 'publisher'.
    """

    def __init__(self, node: Node) -> None:
        from geometry_msgs.msg import TransformStamped

        self._TransformStamped = TransformStamped
        try:
            from tf2_ros import TransformBroadcaster  # a ROS workspace: its broadcaster
        except ImportError:
            self._TFMessage = tf_message_class()
            self._publisher = node.create_publisher(self._TFMessage, TF_TOPIC, TF_QOS)
            self._broadcaster = None
            self.via = "publisher"
        else:
            self._broadcaster = TransformBroadcaster(node, qos=TF_QOS)
            self._publisher = None
            self.via = "tf2_ros"

    def send(self, parent: str, child: str, stamp: Any, T_parent_child: np.ndarray) -> None:
        """``stamp``: a builtin_interfaces/Time (e.g. the odometry message's header.stamp)."""
        tf = self._TransformStamped()
        tf.header.frame_id = parent
        tf.header.stamp = stamp
        tf.child_frame_id = child
        fill_transform(tf.transform, T_parent_child)
        if self._broadcaster is not None:
            self._broadcaster.sendTransform(tf)
        else:
            self._publisher.publish(self._TFMessage(transforms=[tf]))


def subscribe_static(node: Node, on_transform: Callable[[str, str, np.ndarray], None],
                     on_error: Callable[[str], None], *, callback_group: Any = None) -> list[Any]:
    """Subscribe to /tf_static; call ``on_transform(parent, child, T_parent_child)`` for each
    transform, ``on_error(message)`` for one that is malformed (it is skipped). Returns the
    subscriptions."""
    TFMessage = tf_message_class()

    def callback(msg: Any) -> None:
        for tf in msg.transforms:
            try:
                T = T_from_transform(tf.transform)
            except (MsgsAdapterError, ValueError, TypeError, AttributeError) as err:
                on_error(f"skipped a malformed /tf_static transform {tf.header.frame_id!r} -> "
                         f"{tf.child_frame_id!r}: {err}")
                continue
            on_transform(tf.header.frame_id, tf.child_frame_id, T)

    from rclpy.event_handler import SubscriptionEventCallbacks

    # Two readers: the transient-local one gets what static publishers sent before the node
    # started; the volatile one also matches volatile writers (``dsmnet replay`` by default, a
    # bag played without QoS overrides), which the first one cannot. A transform that arrives
    # twice is set twice: harmless. The expected incompatibility of the first with volatile
    # writers is not worth a warning.
    quiet = SubscriptionEventCallbacks(incompatible_qos=lambda _status: None)
    volatile = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.VOLATILE)
    return [node.create_subscription(TFMessage, TF_STATIC_TOPIC, callback, TF_STATIC_QOS,
                                     callback_group=callback_group, event_callbacks=quiet),
            node.create_subscription(TFMessage, TF_STATIC_TOPIC, callback, volatile,
                                     callback_group=callback_group)]
