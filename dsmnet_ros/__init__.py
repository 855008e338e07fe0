"""dsmnet_ros: DSMNet LiDAR map refinement for ROS 2 Jazzy.

The core (geometry, model, pipeline, sim, eval, io) is ROS-free; only ``dsmnet_ros.nodes``
imports rclpy, and ``msgs_adapters`` converts messages to and from numpy.
"""
__version__ = "0.1.0"
