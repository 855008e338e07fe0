"""small_gicp inputs prepared once and reused across registrations.

``small_gicp.align(target_points, source_points, ...)`` on numpy arrays downsamples both clouds,
builds a KD-tree and estimates covariances on every call. A registration tried from several
initial guesses (the loop closure's coarse yaw search), or a cloud registered more than once,
can prepare them once with :func:`prepare` and call :func:`align` instead. With one thread and
GICP this is exactly what the numpy overload does inside (voxel-grid sampling, a KD-tree,
covariances of 10 neighbours), so the result is bit-identical (``test/test_geometry_gicp_prep.py``).
"""
from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

#: neighbours for the covariances: the numpy overload of small_gicp.align uses 10
NUM_NEIGHBORS = 10


class PreparedCloud(NamedTuple):
    """A small_gicp PointCloud (downsampled, with covariances) and its KdTree."""

    cloud: Any
    tree: Any


def prepare(points: np.ndarray, downsampling_m: float) -> PreparedCloud:
    """(N, 3) float64 points -> the downsampled cloud with covariances and its KD-tree (1 thread)."""
    import small_gicp

    down = small_gicp.voxelgrid_sampling(np.asarray(points, dtype=np.float64), downsampling_m, num_threads=1)
    tree = small_gicp.KdTree(down, num_threads=1)
    small_gicp.estimate_covariances(down, tree, num_neighbors=NUM_NEIGHBORS, num_threads=1)
    return PreparedCloud(down, tree)


def align(target: PreparedCloud, source: PreparedCloud, init_T_target_source: np.ndarray, *,
          max_correspondence_m: float, max_iterations: int) -> Any:
    """GICP of prepared clouds on one thread: small_gicp's RegistrationResult."""
    import small_gicp

    return small_gicp.align(target.cloud, source.cloud, target.tree, init_T_target_source,
                            registration_type="GICP", max_correspondence_distance=max_correspondence_m,
                            num_threads=1, max_iterations=max_iterations)
