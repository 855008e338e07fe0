"""Options of the DSMNet inference, which are the ``dsmnet`` backend's options (``backend.dsmnet.*``).

They live here, beside the model, because :class:`~dsmnet_ros.model.inference.DSMNetInference`
takes this object itself (model/ does not import pipeline/, which imports model/);
:mod:`dsmnet_ros.pipeline.backends.dsmnet` registers it as the backend's options. No torch here.
"""
from __future__ import annotations

from dataclasses import dataclass

from dsmnet_ros.errors import ConfigError
from dsmnet_ros.options import Options, leaf

DEVICES = ("cpu", "cuda", "auto")


@dataclass
class DsmnetOptions(Options):
    """Options of the dsmnet backend and of :class:`~dsmnet_ros.model.inference.DSMNetInference`.

    Vehicle-scale windows (union wider than ``patch_extent_m``) are voxel downsampled per frame
    to at most ``max_frame_points`` centroids, the voxel edge starting at ``voxel_m`` metres and
    growing until the frame fits (object-level windows are not touched), and run
    ``vehicle_iterations`` cycle iterations; see model/inference.py.
    """

    prefix = "backend.dsmnet"

    weights: str = leaf("", "path of a weights file ('' = the weights shipped in the package)")
    device: str = leaf("cpu", "torch device: 'cpu', 'cuda', 'cuda:<n>' or 'auto'")
    iterations: int = leaf(2, "T: PCR+PCS cycle iterations", lo=1, hi=10)
    num_threads: int = leaf(1, "torch CPU threads during refine (0 = leave torch's setting)", lo=0, hi=64)
    n_output: int = leaf(0, "refined points per window (0 = the model's default; patched windows: "
                         "the approximate total)", lo=0)
    patch_extent_m: float = leaf(8.0, "windows whose union spans more than this are sampled in spatial "
                                 "patches (and are vehicle-scale windows)", gt=0.0)
    patch_batch: int = leaf(8, "patches per forward pass", lo=1, hi=256)
    seed: int = leaf(0, "RNG seed of the sampling steps (RANSAC, D map), so a window always gives one answer")
    max_frame_points: int = leaf(2048, "vehicle-scale windows: at most this many voxel centroids per frame",
                                 lo=16, hi=1_000_000)
    voxel_m: float = leaf(0.1, "vehicle-scale windows: the initial voxel edge of that downsampling (m)", gt=0.0)
    vehicle_iterations: int = leaf(1, "vehicle-scale windows: cycle iterations (0 = iterations)", lo=0, hi=10)
    patch_points: int = leaf(512, "points per PCS patch of patched windows (0 = the model's pcs.n_input)",
                             lo=32, hi=65536, zero_ok=True)

    def check(self) -> None:
        if self.device not in DEVICES and not self.device.startswith("cuda:"):
            raise ConfigError(f"{self.prefix}.device={self.device!r} must be one of {list(DEVICES)} or 'cuda:<n>'")
