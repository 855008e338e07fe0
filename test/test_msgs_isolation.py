"""msgs_adapters stands alone: numpy only at import, and its rclpy messages pass rclpy's strict
field checks (ROS_PYTHON_CHECK_FIELDS=1, read when a message module is first imported, hence the
subprocesses)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def run_python(code: str, **env: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], cwd=REPO, env={**os.environ, **env},
                          capture_output=True, text=True, timeout=120, check=False)


def test_import_pulls_in_numpy_only():
    result = run_python(
        "import json, sys; import msgs_adapters; "
        "print(json.dumps(sorted({m.split('.')[0] for m in sys.modules})))")
    assert result.returncode == 0, result.stderr
    top_level = set(json.loads(result.stdout))
    for forbidden in ("rclpy", "dsmnet_ros", "scipy", "torch", "rosbags", "sensor_msgs", "std_msgs"):
        assert forbidden not in top_level, forbidden
    assert "numpy" in top_level


STRICT_BUILD = """
import numpy as np
import msgs_adapters as ma
from sensor_msgs.msg import PointCloud2
from nav_msgs.msg import Odometry, Path
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped, TransformStamped, Pose
from std_msgs.msg import Header
assert PointCloud2()._check_fields, "ROS_PYTHON_CHECK_FIELDS did not take effect"
T = np.eye(4); T[:3, 3] = [1, 2, 3]
points = np.zeros(4, dtype=ma.XYZIRT_DTYPE); points["ring"] = [0, 1, 2, 3]
cloud = ma.create_cloud_structured(points, frame_id="v", stamp_ns=10**18 + 5, msg_cls=PointCloud2)
xyz32 = ma.create_cloud_xyz32(ma.header_from("v", 1, Header), np.ones((3, 3)))
fields = [ma.point_field("x", 0, ma.FLOAT32, msg_cls=PointCloud2),
          ma.point_field("y", 4, ma.FLOAT32, msg_cls=PointCloud2),
          ma.point_field("z", 8, ma.FLOAT32, msg_cls=PointCloud2)]
generic = ma.create_cloud(ma.header_from("v", 1, Header), fields, [(1.0, 2.0, 3.0)])
odom = ma.odometry_from_T(T, stamp_ns=3, frame_id="o", child_frame_id="c", msg_cls=Odometry,
                          covariance=np.eye(6), twist=np.arange(6.0), twist_covariance=np.eye(6))
path = ma.path_from_poses([(1, T), (2, T)], frame_id="map", msg_cls=Path)
ps = ma.pose_stamped_from_T(T, stamp_ns=4, frame_id="map", msg_cls=PoseStamped)
pwc = ma.pose_with_covariance_stamped_from_T(T, stamp_ns=4, frame_id="map", msg_cls=PoseWithCovarianceStamped,
                                             covariance=np.eye(6))
tf = ma.transform_stamped_from_T(T, stamp_ns=4, frame_id="map", child_frame_id="b", msg_cls=TransformStamped)
pose = ma.pose_from_T(T, Pose)
print(int(ma.read_points(cloud)["ring"].sum()), ma.read_xyz(xyz32).shape[0], ma.read_xyz(generic).tolist(),
      ma.T_from_odometry(odom)[0, 3], len(ma.poses_from_path(path)), ma.T_from_pose_stamped(ps)[1, 3],
      ma.covariance6x6(pwc)[5, 5], ma.T_from_transform_stamped(tf)[2, 3], ma.T_from_pose(pose)[2, 3])
"""


def test_rclpy_messages_pass_strict_field_checks():
    result = run_python(STRICT_BUILD, ROS_PYTHON_CHECK_FIELDS="1")
    assert result.returncode == 0, result.stderr
    assert result.stdout.split() == ["6", "3", "[[1.0,", "2.0,", "3.0]]", "1.0", "2", "2.0", "1.0", "3.0", "3.0"]
