"""The inference API the pipeline calls: K frames + prior poses in, corrected poses and a refined
surface (with per-point confidence and the weighting maps) out.

    model = DSMNetInference.from_weights()            # shipped weights, CPU, T = 2, 1 thread
    model = DSMNetInference.from_weights(options=DsmnetOptions(iterations=1))   # or field=value
    out = model.refine(points_sensor, T_world_sensor, n_fixed=1)
    out.T_world_sensor, out.points_world, out.confidence, out.maps, out.timings_s

Its settings are the ``dsmnet`` backend's options, :class:`~dsmnet_ros.model.options.DsmnetOptions`
(``backend.dsmnet.*``), taken as one object and validated by it; the field names below are its.

Object-level windows run as one patch; windows whose union spans more than ``patch_extent_m``
metres are sampled in spatial patches (see :func:`dsmnet_ros.model.cycle.sample_surface`), and
PCR always runs on ``pcr.n_points`` points per frame.

Vehicle-scale windows (union bounding-box diagonal above ``patch_extent_m``) are first voxel
downsampled, frame by frame, to at most ``max_frame_points`` voxel centroids: PCR only ever reads
``pcr.n_points`` / ``pcr.refine_points`` points of a frame and the patched PCS output is about
``n_output`` points for the whole window, so the raw 30k-point scans only cost time (kNN trees,
distinct-row tests, FPS and, above all, the number of PCS patches). The per-point maps are
carried back to every input point through the voxel each point fell in. The weighted-SVD
refinement still reads the raw frames (its sources are FPS points of them, its iteration-1
target the dense anchor frames), because aligning to voxel centroids is biased by the voxel size.
Such windows run ``vehicle_iterations`` cycle iterations (1 by default): in a second iteration
PCR would register to the patched PCS output O, about n_output points over tens of metres, a
target far sparser than the anchor scans (measured once on the benchmark hall, 2048 points per
frame: median E_t 6.6 cm with T = 2 vs 1.0 cm with T = 1, from 18 cm priors).
The patched PCS of such windows uses patches of ``patch_points`` (512) points rather than
pcs.n_input: PCS offsets are bounded in units of a patch's radius, and 4096 sparse points span
most of the window (median distance of the refined points to the true surface of
benchmarks/bench_node.py's hall, 2048 points per frame: 3.5 cm with 512-point patches, 4.4 cm
with 1024; 3.3 cm before any downsampling; the raw scans: 2 cm, their noise; 4096 points per
frame reach 3.0 cm for about 35 ms more per window).
Object-level windows never take this path, so their results are unchanged.
"""
from __future__ import annotations

import dataclasses
import os
import time
from typing import Any, NamedTuple

import numpy as np
import torch

from dsmnet_ros.errors import DsmnetError
from dsmnet_ros.geometry.voxels import voxel_index
from dsmnet_ros.model.cycle import CycleSettings, run_cycle
from dsmnet_ros.model.network import DSMNet
from dsmnet_ros.model.options import DsmnetOptions
from dsmnet_ros.model.weights import load_weights, resolve_device


class RefineInputError(DsmnetError):
    """Frames or poses handed to :meth:`DSMNetInference.refine` are malformed."""


class RefineOutput(NamedTuple):
    """T_world_sensor: (K, 4, 4) float64 corrected poses. points_world: (M, 3) float32 refined
    surface (world frame). confidence: (M,) float32 in [0, 1]. maps: per input point, frames
    concatenated in order: 'R', 'D', 'S' (float32) and 'frame' (int64). timings_s: per stage."""

    T_world_sensor: np.ndarray
    points_world: np.ndarray
    confidence: np.ndarray
    maps: dict[str, np.ndarray]
    timings_s: dict[str, float]


def voxel_centroids(points: np.ndarray, max_points: int, voxel_m: float, origin: np.ndarray | None = None,
                    representatives: bool = False) -> tuple[np.ndarray, np.ndarray, float]:
    """Voxel-grid downsampling of one frame to at most ``max_points`` centroids.

    The voxel edge starts at ``voxel_m`` and grows (by the square root of the overshoot, as for
    a surface, and at least 5 % a step) until the frame fits, so the result depends only on
    the inputs (deterministic).

    Args:
        points: (N, 3) float64, any frame (the window-local world frame here).
        max_points: the cap on the output size (>= 1).
        voxel_m: the initial voxel edge in metres (> 0).
        origin: (3,) a corner of the grid (default: the points' minimum), so that the frames
            of one window can share one grid.
        representatives: return, per voxel, the input point nearest to the centroid instead of
            the centroid (a point on the scanned surface: coarse voxels put the centroids of
            edges and corners off the surface).
    Returns:
        (centroids (V, 3) float64 in the same frame, voxel_of_point (N,) int64 index into the
        centroids, the voxel edge used in metres; 0.0 when the frame already fits).
    """
    if len(points) <= max_points:
        return points, np.arange(len(points), dtype=np.int64), 0.0
    corner = points.min(0) if origin is None else np.minimum(np.asarray(origin, dtype=np.float64), points.min(0))
    edge = float(voxel_m)
    while True:
        voxel_of_point, counts = voxel_index(points, edge, origin=corner)
        if len(counts) <= max_points:
            break
        # a surface fills voxels about as 1 / edge^2: jump near the fitting edge, then creep up
        # (a bolder secant step overshoots: the count falls faster as voxels grow past the
        # point spacing)
        edge *= max(1.05, 0.98 * float(np.sqrt(len(counts) / max_points)))
    sums = np.empty((len(counts), 3))
    for axis in range(3):
        sums[:, axis] = np.bincount(voxel_of_point, weights=points[:, axis], minlength=len(counts))
    centroids = sums / counts[:, None]
    if not representatives:
        return centroids, voxel_of_point, edge
    # the input point nearest to its voxel's centroid (ties: lowest index)
    d2 = ((points - centroids[voxel_of_point]) ** 2).sum(1)
    order = np.lexsort((np.arange(len(points)), d2, voxel_of_point))
    first = order[np.r_[0, np.flatnonzero(np.diff(voxel_of_point[order])) + 1]]
    return points[first], voxel_of_point, edge


class DSMNetInference:
    """A loaded DSMNet in eval mode, ready to refine windows, configured by one
    :class:`~dsmnet_ros.model.options.DsmnetOptions` (validated here; ``options.weights`` is
    :meth:`from_weights`' business)."""

    def __init__(self, model: DSMNet, options: DsmnetOptions | None = None, *,
                 device: torch.device | None = None, meta: dict | None = None) -> None:
        """``device``: the resolved device (default: ``options.device`` resolved)."""
        self.options = options if options is not None else DsmnetOptions()
        self.options.validate()
        self.device = device if device is not None else resolve_device(self.options.device)
        self.model = model.to(self.device).eval()
        self.meta = meta or {}

    @property
    def iterations(self) -> int:
        """T of object-level windows (``options.iterations``)."""
        return self.options.iterations

    @classmethod
    def from_weights(cls, path: str | os.PathLike[str] | None = None, *, options: DsmnetOptions | None = None,
                     **fields: Any) -> DSMNetInference:
        """Load weights with ``weights_only=True`` on ``options.device``: ``path``, else
        ``options.weights``, else the shipped ones. ``fields`` (DsmnetOptions field names, e.g.
        ``iterations=1``) replace those of ``options`` (default: DsmnetOptions())."""
        opts = options if options is not None else DsmnetOptions()
        if fields:
            opts = dataclasses.replace(opts, **fields)
        opts.validate()
        dev = resolve_device(opts.device)
        model, meta = load_weights(path if path is not None else (opts.weights or None), device=dev)
        return cls(model, opts, device=dev, meta=meta)

    def refine(self, points_sensor: list[np.ndarray], T_world_sensor: np.ndarray, *, n_fixed: int = 0,
               n_output: int | None = None) -> RefineOutput:
        """Refine one window.

        Args:
            points_sensor: K arrays (N_k, 3) float32, each in its sensor frame (N_k >= 3).
            T_world_sensor: (K, 4, 4) float64 prior poses.
            n_fixed: the first n_fixed frames are anchors (their poses are returned unchanged);
                with 0, frame 0 is the anchor of the registration but still counts as free.
            n_output: size of the refined surface (None: ``options.n_output``, whose 0 is the
                model's pcs.n_output; for patched windows the approximate total).
        Returns:
            RefineOutput.
        """
        t_start = time.perf_counter()
        opts = self.options
        if n_output is None:
            n_output = opts.n_output or None
        K = len(points_sensor)
        poses = np.asarray(T_world_sensor, dtype=np.float64)
        if K < 1 or poses.shape != (K, 4, 4):
            raise RefineInputError(f"refine: {K} frames but T_world_sensor has shape {poses.shape}")
        if not np.all(np.isfinite(poses)):
            raise RefineInputError("refine: T_world_sensor has non-finite entries")
        if not 0 <= n_fixed <= K:
            raise RefineInputError(f"refine: n_fixed={n_fixed} must be in [0, {K}]")
        if n_output is not None and int(n_output) < 1:
            raise RefineInputError(f"refine: n_output={n_output} must be >= 1")
        frames_world = []
        for k, pts in enumerate(points_sensor):
            arr = np.asarray(pts, dtype=np.float32)
            if arr.ndim != 2 or arr.shape[1] != 3 or len(arr) < 3:
                raise RefineInputError(f"refine: points_sensor[{k}] must be (N>=3, 3), got {arr.shape}")
            finite = np.all(np.isfinite(arr), axis=1)
            arr = arr[finite]
            if len(arr) < 3:
                raise RefineInputError(f"refine: points_sensor[{k}] has < 3 finite points")
            world = arr.astype(np.float64) @ poses[k, :3, :3].T + poses[k, :3, 3]
            frames_world.append(world)
        # work in a window-local frame: float32 world coordinates of a vehicle-scale map (km)
        # would lose millimetres
        origin = np.mean([f.mean(0) for f in frames_world], axis=0)
        frames_local = [f - origin for f in frames_world]
        t_voxel = time.perf_counter()
        voxel_of_point: list[np.ndarray] | None = None
        lo = np.min([f.min(0) for f in frames_local], axis=0)
        hi = np.max([f.max(0) for f in frames_local], axis=0)
        if float(np.linalg.norm(hi - lo)) > opts.patch_extent_m:
            # one grid for the window (shared corner; the edge found for a frame is where the
            # next one's search starts), so the frames of a window have the same density
            voxel_of_point = []
            edge = opts.voxel_m
            for k, f in enumerate(frames_local):
                frames_local[k], inverse, edge_k = voxel_centroids(f, opts.max_frame_points, edge, origin=lo)
                edge = max(edge, edge_k)
                voxel_of_point.append(inverse)
        t_voxel = time.perf_counter() - t_voxel
        frames_t = [torch.from_numpy(f.astype(np.float32)).to(self.device) for f in frames_local]
        dense_t = None
        if voxel_of_point is not None:
            dense_t = [torch.from_numpy((f - origin).astype(np.float32)).to(self.device) for f in frames_world]
        previous_threads = torch.get_num_threads()
        if opts.num_threads:
            torch.set_num_threads(opts.num_threads)
        try:
            generator = torch.Generator().manual_seed(opts.seed)
            iterations = opts.iterations
            if voxel_of_point is not None and opts.vehicle_iterations:
                iterations = opts.vehicle_iterations
            settings = CycleSettings(iterations=iterations, n_output=n_output, patch_extent=opts.patch_extent_m,
                                     patch_batch=opts.patch_batch, patch_points=opts.patch_points or None)
            with torch.inference_mode():
                out = run_cycle(self.model, frames_t, n_fixed=n_fixed, settings=settings, generator=generator,
                                dense_frames_world=dense_t)
        finally:
            if opts.num_threads:
                torch.set_num_threads(previous_threads)
        C_local = out.corrections.cpu().numpy()
        # C acts in window-local coordinates x_l = x_w - origin: C_world = Sh C_local Sh^-1
        C_world = C_local.copy()
        C_world[:, :3, 3] = C_local[:, :3, 3] + origin - np.einsum("kij,j->ki", C_local[:, :3, :3], origin)
        refined = np.einsum("kij,kjl->kil", C_world, poses)
        refined[:n_fixed] = poses[:n_fixed]
        points_world = (out.points.cpu().numpy().astype(np.float64) + origin).astype(np.float32)
        maps = {k: v.cpu().numpy().astype(np.int64 if k == "frame" else np.float32) for k, v in out.maps.items()}
        if voxel_of_point is not None:  # per voxel centroid -> per input point
            offsets = np.cumsum([0] + [len(f) for f in frames_local[:-1]])
            gather = np.concatenate([off + inv for off, inv in zip(offsets, voxel_of_point)])
            maps = {k: v[gather] for k, v in maps.items()}
        timings = dict(out.timings_s)
        timings["voxel"] = t_voxel
        timings["total"] = time.perf_counter() - t_start
        return RefineOutput(refined, points_world, out.confidence.cpu().numpy().astype(np.float32), maps, timings)
