"""tf2_msgs built at set-up (launch_scripts/build_tf2_msgs.sh): the same type as upstream Jazzy.

The type hash is what DDS peers compare; equal to upstream means RViz and tf2 on a normal ROS
install accept the node's /tf and send it /tf_static.
"""
from __future__ import annotations

import json
import subprocess
from pathlib import Path

import rclpy
from rclpy.node import Node

REPO = Path(__file__).resolve().parents[1]
#: tf2_msgs/msg/TFMessage in ROS 2 Jazzy (geometry_msgs/TransformStamped[] transforms)
UPSTREAM_JAZZY_HASH = "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087"


def test_built_tfmessage_has_the_upstream_jazzy_type_hash_on_the_wire():
    from tf2_msgs.msg import TFMessage

    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        node = Node("tf2_msgs_hash_probe", context=context)
        node.create_publisher(TFMessage, "/tf_hash_probe", 10)
        infos = node.get_publishers_info_by_topic("/tf_hash_probe")
        assert [i.topic_type for i in infos] == ["tf2_msgs/msg/TFMessage"]
        assert str(infos[0].topic_type_hash) == UPSTREAM_JAZZY_HASH
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)


def test_installed_type_description_carries_the_same_hash():
    import tf2_msgs

    prefix = Path(tf2_msgs.__path__[0]).parents[3]  # <prefix>/lib/python3.X/site-packages/tf2_msgs
    description = json.loads((prefix / "share" / "tf2_msgs" / "msg" / "TFMessage.json").read_text())
    hashes = {h["type_name"]: h["hash_string"] for h in description["type_hashes"]}
    assert hashes["tf2_msgs/msg/TFMessage"] == UPSTREAM_JAZZY_HASH


def test_message_round_trips_through_serialization():
    from geometry_msgs.msg import TransformStamped
    from rclpy.serialization import deserialize_message, serialize_message
    from tf2_msgs.msg import TFMessage

    tf = TransformStamped()
    tf.header.frame_id, tf.child_frame_id = "base_link", "velodyne"
    tf.transform.translation.x, tf.transform.rotation.z, tf.transform.rotation.w = 1.5, 0.6, 0.8
    back = deserialize_message(serialize_message(TFMessage(transforms=[tf, tf])), TFMessage)
    assert len(back.transforms) == 2
    assert back.transforms[1].child_frame_id == "velodyne"
    assert back.transforms[1].transform.translation.x == 1.5


def test_build_script_is_idempotent():
    """A second run finds the stamp and builds nothing (the bootstrap runs it every time)."""
    out = subprocess.run(["bash", str(REPO / "launch_scripts" / "build_tf2_msgs.sh")], capture_output=True,
                         text=True, timeout=120, check=True)
    assert "up to date" in out.stdout or "importable already" in out.stdout, out.stdout + out.stderr
