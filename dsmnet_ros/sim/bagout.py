"""Writing a :class:`~dsmnet_ros.sim.capture.Capture` as a rosbag2 bag plus ground-truth side files.

Bag contents (record time = header stamp):

| topic      | type                     | frame_id | child_frame_id | content                         |
|------------|--------------------------|----------|----------------|---------------------------------|
| /points    | sensor_msgs/PointCloud2  | lidar    |                | XYZIRT frame in the sensor frame |
| /odom      | nav_msgs/Odometry        | odom     | lidar          | the chosen odometry source      |
| /gt/odom   | nav_msgs/Odometry        | map      | lidar          | ground truth                    |

'odom' and 'map' coincide at the first frame (every odometry source starts from the true first
pose). Odometry twists and covariances are zero.

Beside the bag, for ``out = DIR/<stem>.mcap`` (or a bag directory ``DIR/<stem>``):
``<stem>_gt_surface.ply`` (noise-free dense surface, world frame), ``<stem>_gt.tum``,
``<stem>_odom.tum`` (TUM trajectories of T_world_sensor) and ``<stem>_meta.json``.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from dsmnet_ros.errors import ConfigError
from dsmnet_ros.io.atomic import atomic_write_text
from dsmnet_ros.io.bags import BagWriter, default_typestore
from dsmnet_ros.io.ply import write_ply
from dsmnet_ros.io.trajectory import write_tum
from dsmnet_ros.sim.capture import Capture
from msgs_adapters import create_cloud_structured, odometry_from_T

POINTS_TOPIC, ODOM_TOPIC, GT_ODOM_TOPIC = "/points", "/odom", "/gt/odom"
SENSOR_FRAME, ODOM_FRAME, WORLD_FRAME = "lidar", "odom", "map"


def capture_paths(out_path: str | os.PathLike[str]) -> dict[str, Path]:
    """Where :func:`write_capture` puts the bag and its side files for ``out_path``."""
    out = Path(out_path)
    stem = out.name[: -len(".mcap")] if out.name.endswith(".mcap") else out.name
    parent = out.parent
    return {"bag": out, "gt_surface": parent / f"{stem}_gt_surface.ply", "gt_tum": parent / f"{stem}_gt.tum",
            "odom_tum": parent / f"{stem}_odom.tum", "meta": parent / f"{stem}_meta.json"}


def write_capture(capture: Capture, out_path: str | os.PathLike[str], *, storage: str = "mcap",
                  overwrite: bool = False) -> dict[str, Path]:
    """Write the bag and its side files; return their paths (see :func:`capture_paths`).

    ``out_path`` ending in ``.mcap`` gives one MCAP file; any other path gives a rosbag2
    directory with ``storage`` 'mcap' or 'sqlite3'. Every file is written atomically.
    """
    out = Path(out_path)
    if storage not in ("mcap", "sqlite3"):
        raise ConfigError(f"storage={storage!r} must be 'mcap' or 'sqlite3'")
    if storage == "sqlite3" and out.name.endswith(".mcap"):
        raise ConfigError(f"out_path={str(out)!r} ends in .mcap but storage is 'sqlite3' (give a directory name)")
    paths = capture_paths(out)
    typestore = default_typestore()
    cloud_cls = typestore.types["sensor_msgs/msg/PointCloud2"]
    odom_cls = typestore.types["nav_msgs/msg/Odometry"]
    with BagWriter(out, storage=storage, typestore=typestore, overwrite=overwrite) as bag:
        bag.add_topic(POINTS_TOPIC, "sensor_msgs/msg/PointCloud2")
        bag.add_topic(ODOM_TOPIC, "nav_msgs/msg/Odometry")
        bag.add_topic(GT_ODOM_TOPIC, "nav_msgs/msg/Odometry")
        for k, stamp in enumerate(capture.stamps_ns):
            stamp = int(stamp)
            bag.write(POINTS_TOPIC, stamp, create_cloud_structured(
                capture.points[k], frame_id=SENSOR_FRAME, stamp_ns=stamp, msg_cls=cloud_cls, typestore=typestore))
            bag.write(ODOM_TOPIC, stamp, odometry_from_T(
                capture.T_world_sensor_odom[k], stamp_ns=stamp, frame_id=ODOM_FRAME, child_frame_id=SENSOR_FRAME,
                msg_cls=odom_cls, typestore=typestore))
            bag.write(GT_ODOM_TOPIC, stamp, odometry_from_T(
                capture.T_world_sensor_gt[k], stamp_ns=stamp, frame_id=WORLD_FRAME, child_frame_id=SENSOR_FRAME,
                msg_cls=odom_cls, typestore=typestore))
    write_ply(paths["gt_surface"], np.asarray(capture.gt_surface, dtype=np.float32))
    write_tum(paths["gt_tum"], capture.stamps_ns, capture.T_world_sensor_gt)
    write_tum(paths["odom_tum"], capture.stamps_ns, capture.T_world_sensor_odom)
    meta = dict(capture.metadata)
    meta["bag"] = {"path": paths["bag"].name, "storage": storage,
                   "topics": {POINTS_TOPIC: {"type": "sensor_msgs/msg/PointCloud2", "frame_id": SENSOR_FRAME,
                                             "fields": "x y z intensity ring time (msgs_adapters.XYZIRT_DTYPE)"},
                              ODOM_TOPIC: {"type": "nav_msgs/msg/Odometry", "frame_id": ODOM_FRAME,
                                           "child_frame_id": SENSOR_FRAME},
                              GT_ODOM_TOPIC: {"type": "nav_msgs/msg/Odometry", "frame_id": WORLD_FRAME,
                                              "child_frame_id": SENSOR_FRAME}}}
    meta["files"] = {key: p.name for key, p in paths.items()}
    atomic_write_text(paths["meta"], json.dumps(meta, indent=2, default=_jsonable) + "\n")
    return paths


def _jsonable(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON serializable: {type(value).__name__}")
