"""Test session set-up: DDS on the loopback profile with a random domain id, before rclpy loads.

Every test process (and every subprocess it starts, through ``ros_env()``) uses
launch_scripts/fastdds_loopback.xml, so no DDS traffic leaves 127.0.0.1.
"""
from __future__ import annotations

import os
import random
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PROFILE = REPO / "launch_scripts" / "fastdds_loopback.xml"

os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(PROFILE)
os.environ["FASTDDS_DEFAULT_PROFILES_FILE"] = str(PROFILE)
# SUBNET, not LOCALHOST: LOCALHOST makes rmw_fastrtps bind the external interface beside the
# profile's transports (measured; see test_dds_loopback.py). The profile alone keeps 127.0.0.1.
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SUBNET"
os.environ.pop("ROS_LOCALHOST_ONLY", None)
os.environ.pop("ROS_STATIC_PEERS", None)
os.environ.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
# One random domain per test session, so parallel sessions on one machine never cross-talk.
os.environ["ROS_DOMAIN_ID"] = str(random.SystemRandom().randint(101, 200))
os.environ.setdefault("PYTHONUNBUFFERED", "1")
# numpy's OpenBLAS at one thread, as the refiner and dsmnet entry points set it (dsmnet_ros.threads):
# its idle threads spin on the other core after every call, beside the node processes under test
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

sys.path.insert(0, str(Path(__file__).resolve().parent))
