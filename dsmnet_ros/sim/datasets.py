"""Training-set generators for the model: registration pairs (MVP-RG-like) and sampling sets (MVP-SP-like).

Both draw object instances (name, seed) with names balanced over OBJECT_NAMES and seeds from
``seeds`` (TRAIN_SEEDS by default), view them from HPMB-like viewpoints (2 m +- 0.3 m, a rail
offset and any turntable angle) with the chosen sensor's real ray pattern and noise, and write
one ``.npz`` plus ``manifest.json``. Coordinates are in metres in the object frame shifted so
the object's bounding-box centre is the origin.

Clouds are resampled to a fixed size: a random subset without replacement when a view has
enough points, else every point plus random repeats (``*_n_unique`` records how many distinct
points there were; a VLP-16 at 2 m sees a few hundred points of an object).
"""
from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from dsmnet_ros.errors import ConfigError
from dsmnet_ros.geometry.se3 import invert, make_T, transform_points
from dsmnet_ros.io.atomic import atomic_path, atomic_write_text
from dsmnet_ros.sim.objects import OBJECT_NAMES, make_object
from dsmnet_ros.sim.raycast import RayScene, scan, xyz
from dsmnet_ros.sim.sensors import get_sensor
from dsmnet_ros.sim.splits import EVAL_SEEDS, TRAIN_SEEDS, split_of
from dsmnet_ros.sim.trajectories import hpmb_viewpoint

DATASET_VERSION = 1
Progress = Callable[[int, int], None]

#: the noise-free reference scanner used for sampling-set targets: 0.25 deg grids (9 mm at 2 m)
#: are dense enough for a 2048-point FPS target and ~6x cheaper than the 0.1 deg capture reference
TARGET_REFERENCE_STEP_DEG = 0.25

#: regime -> (max rotation deg, max translation m, max turntable difference between the views deg)
REGIMES: dict[str, tuple[float, float, float]] = {
    "small": (5.0, 0.2, 20.0),
    "large": (180.0, 0.5, 60.0),
}


@dataclass
class _Instance:
    name: str
    seed: int
    scene: RayScene
    centre: np.ndarray  # (3,) bounding-box centre in the object frame
    height: float


def _instance(name: str, seed: int) -> _Instance:
    mesh = make_object(name, seed)
    lo, hi = mesh.bounds
    return _Instance(name, seed, RayScene(mesh), (lo + hi) / 2.0, float(hi[2] - lo[2]))


def _random_viewpoint(rng: np.random.Generator, inst: _Instance, turn_deg: float) -> np.ndarray:
    return hpmb_viewpoint(turn_deg=turn_deg, rail_offset_m=float(rng.uniform(-0.45, 0.45)),
                          distance_m=float(rng.uniform(1.7, 2.3)),
                          sensor_height_m=float(inst.centre[2] + rng.uniform(-0.15, 0.15) * inst.height))


def _scan_world(inst: _Instance, sensor, T_world_sensor: np.ndarray, rng: np.random.Generator,
                *, noise: bool = True) -> np.ndarray:
    """(N, 3) float64 points of one scan, in the object frame."""
    return transform_points(T_world_sensor, xyz(scan(inst.scene, sensor, T_world_sensor, rng, noise=noise,
                                                     dropout=noise)))


def resample(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """(N, 3) -> (n, 3): random subset, or every point plus random repeats when N < n."""
    if len(points) == 0:
        raise ConfigError("resample: cannot resample an empty cloud")
    if len(points) >= n:
        return points[rng.choice(len(points), n, replace=False)]
    extra = rng.choice(len(points), n - len(points), replace=True)
    return np.concatenate([points, points[extra]])[rng.permutation(n)]


def _fps_points(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """(N, 3) -> (n, 3) by farthest point sampling (:func:`dsmnet_ros.geometry.fps.farthest_point_sample`)
    from a seeded start; repeats points when N < n."""
    if len(points) <= n:
        return resample(points, n, rng)
    from dsmnet_ros.geometry.fps import farthest_point_sample  # torch: only the sampling sets need it

    idx = farthest_point_sample(np.ascontiguousarray(points, dtype=np.float32), n,
                                start_index=int(rng.integers(len(points))))
    return points[idx]


def overlap_ratio(source: np.ndarray, target: np.ndarray, tau: float) -> float:
    """Fraction of ``source`` (N, 3) points within ``tau`` metres of a ``target`` (M, 3) point."""
    from scipy.spatial import cKDTree

    distance, _ = cKDTree(target).query(source, distance_upper_bound=tau)
    return float(np.mean(np.isfinite(distance)))


def random_transform(rng: np.random.Generator, max_angle_deg: float, max_translation_m: float) -> np.ndarray:
    """(4, 4) rotation of uniform random axis and angle U(0, max), translation of random direction
    and norm U(0, max)."""
    axis = rng.standard_normal(3)
    axis /= np.linalg.norm(axis)
    angle = np.radians(rng.uniform(0.0, max_angle_deg))
    direction = rng.standard_normal(3)
    direction /= np.linalg.norm(direction)
    return make_T(Rotation.from_rotvec(axis * angle).as_matrix(), direction * rng.uniform(0.0, max_translation_m))


def _check_common(n: int, label: str, seeds: Sequence[int], sensor: str) -> list[int]:
    if int(n) < 1:
        raise ConfigError(f"{label}={n} must be >= 1")
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ConfigError("seeds is empty")
    if any(s < 0 for s in seeds):
        raise ConfigError(f"seeds must be >= 0 (got min {min(seeds)})")
    get_sensor(sensor)
    return seeds


def _seeds_repr(seeds: Sequence[int]) -> dict:
    if isinstance(seeds, range):
        return {"start": seeds.start, "stop": seeds.stop, "step": seeds.step}
    seeds = list(seeds)
    return {"values": seeds} if len(seeds) <= 64 else {"count": len(seeds), "min": min(seeds), "max": max(seeds)}


def _write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)


def _instances(rng: np.random.Generator, seeds: list[int], count: int, per_instance: int):
    """Yield (instance, k) for ``count`` samples, ``per_instance`` samples per object instance."""
    produced = 0
    index = 0
    while produced < count:
        name = OBJECT_NAMES[index % len(OBJECT_NAMES)]
        index += 1
        inst = _instance(name, int(rng.choice(seeds)))
        for _ in range(min(per_instance, count - produced)):
            yield inst
            produced += 1


def generate_registration_set(out_dir: str | os.PathLike[str], *, n_pairs: int, regime: str = "small",
                              sensor: str = "vlp16", seeds: Sequence[int] = TRAIN_SEEDS, n_points: int = 2048,
                              rng_seed: int = 0, pairs_per_object: int = 4, min_points: int = 64,
                              min_overlap: float = 0.3, progress: Progress | None = None) -> Path:
    """Write ``out_dir/pairs.npz`` and ``out_dir/manifest.json``; return the npz path.

    Each pair is two noisy partial views of one object from two HPMB-like viewpoints whose
    turntable angles differ by at most 20 deg (small) or 60 deg (large). The target view stays in
    the (centred) object frame; the source view is moved by the inverse of a random
    ``T_target_source`` with rotation up to 5 deg and translation up to 0.2 m (small) or rotation
    up to 180 deg and translation up to 0.5 m (large), so
    ``target ~ source @ R.T + t`` on the overlap.

    Views are redrawn until both have ``min_points`` points and the overlap (fraction of source
    points within tau = 5 cm + 2 sigma of a target point, in the true alignment) is at least
    ``min_overlap``.

    npz arrays: source (N, n_points, 3) float32, target (N, n_points, 3) float32,
    T_target_source (N, 4, 4) float64, object_name (N,) str, object_seed (N,) int64,
    source_n_unique / target_n_unique (N,) int64 distinct points before resampling,
    overlap (N,) float32.
    """
    if regime not in REGIMES:
        raise ConfigError(f"regime={regime!r} is unknown (choose from {', '.join(REGIMES)})")
    seeds_list = _check_common(n_pairs, "n_pairs", seeds, sensor)
    if n_points < 16:
        raise ConfigError(f"n_points={n_points} must be >= 16")
    sensor_model = get_sensor(sensor)
    max_angle, max_trans, max_turn = REGIMES[regime]
    overlap_tau = 0.05 + 2 * sensor_model.range_sigma_m
    rng = np.random.default_rng(rng_seed)
    t_start = time.perf_counter()
    source = np.empty((n_pairs, n_points, 3), np.float32)
    target = np.empty((n_pairs, n_points, 3), np.float32)
    T_all = np.empty((n_pairs, 4, 4))
    names, obj_seeds, n_src, n_tgt, overlaps = [], [], [], [], []
    retries = 0
    for i, inst in enumerate(_instances(rng, seeds_list, n_pairs, pairs_per_object)):
        for _attempt in range(20):
            turn_a = float(rng.uniform(0.0, 360.0))
            turn_b = turn_a + float(rng.uniform(-max_turn, max_turn))
            view_a = _scan_world(inst, sensor_model, _random_viewpoint(rng, inst, turn_a), rng) - inst.centre
            view_b = _scan_world(inst, sensor_model, _random_viewpoint(rng, inst, turn_b), rng) - inst.centre
            if len(view_a) >= min_points and len(view_b) >= min_points:
                overlap = overlap_ratio(view_a, view_b, overlap_tau)
                if overlap >= min_overlap:
                    break
            retries += 1
        else:
            raise ConfigError(f"object {inst.name!r} seed {inst.seed}: no pair of views with >= {min_points} "
                              f"points and overlap >= {min_overlap} from sensor {sensor!r} in 20 tries")
        T_target_source = random_transform(rng, max_angle, max_trans)
        source[i] = resample(transform_points(invert(T_target_source), view_a), n_points, rng)
        target[i] = resample(view_b, n_points, rng)
        T_all[i] = T_target_source
        names.append(inst.name)
        obj_seeds.append(inst.seed)
        n_src.append(len(view_a))
        n_tgt.append(len(view_b))
        overlaps.append(overlap)
        if progress is not None:
            progress(i + 1, n_pairs)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    npz_path = out / "pairs.npz"
    _write_npz(npz_path, {
        "source": source, "target": target, "T_target_source": T_all,
        "object_name": np.array(names, dtype="<U16"), "object_seed": np.array(obj_seeds, dtype=np.int64),
        "source_n_unique": np.array(n_src, dtype=np.int64), "target_n_unique": np.array(n_tgt, dtype=np.int64),
        "overlap": np.array(overlaps, dtype=np.float32),
    })
    manifest = {
        "kind": "registration", "version": DATASET_VERSION, "file": npz_path.name,
        "generator": "dsmnet_ros.sim.datasets.generate_registration_set",
        "args": {"n_pairs": n_pairs, "regime": regime, "sensor": sensor, "n_points": n_points,
                 "rng_seed": rng_seed, "pairs_per_object": pairs_per_object, "min_points": min_points,
                 "min_overlap": min_overlap},
        "overlap_tau_m": overlap_tau, "overlap_median": float(np.median(overlaps)),
        "seeds": _seeds_repr(seeds), "split": split_of(set(obj_seeds)),
        "regime_limits": {"max_rotation_deg": max_angle, "max_translation_m": max_trans,
                          "max_view_turn_difference_deg": max_turn},
        "sensor": sensor_model.describe(),
        "noise": {"range_sigma_m": sensor_model.range_sigma_m, "dropout_prob": sensor_model.dropout_prob},
        "frame": "object frame, origin at the object's bounding-box centre; T_target_source maps source into target",
        "counts": {"pairs": n_pairs, "objects": {n: names.count(n) for n in sorted(set(names))},
                   "distinct_instances": len(set(zip(names, obj_seeds))), "view_retries": retries},
        "points_unique_median": {"source": float(np.median(n_src)), "target": float(np.median(n_tgt))},
        "elapsed_s": round(time.perf_counter() - t_start, 2),
    }
    atomic_write_text(out / "manifest.json", json.dumps(manifest, indent=2) + "\n")
    return npz_path


def generate_sampling_set(out_dir: str | os.PathLike[str], *, n_sets: int, frames_per_set: int = 5,
                          n_input: int = 4096, n_target: int = 2048, sensor: str = "vlp16",
                          seeds: Sequence[int] = TRAIN_SEEDS, rng_seed: int = 0, sets_per_object: int = 4,
                          residual_rotation_deg: float = 0.3, residual_translation_m: float = 0.005,
                          turn_step_deg: float = 5.0, target_views: str = "same",
                          progress: Progress | None = None) -> Path:
    """Write ``out_dir/sampling.npz`` and ``out_dir/manifest.json``; return the npz path.

    Each set is one HPMB-like group: ``frames_per_set`` noisy frames from one rail position with
    the turntable turning ``turn_step_deg`` between frames. Every frame is put into the object
    frame with its true pose times a small residual error (rotation N(0, residual_rotation_deg)
    per axis, translation N(0, residual_translation_m) per axis), as if registered; the frames
    are stacked and resampled to ``n_input`` points.

    The target is the clean surface: noise-free reference scans (0.25 deg grid, no dropout)
    from the same viewpoints (``target_views='same'``, the HPMB ground-truth definition) or from
    12 viewpoints all around the object (``'complete'``), reduced to ``n_target`` points by FPS.

    npz arrays: input (N, n_input, 3) float32, target (N, n_target, 3) float32,
    object_name (N,) str, object_seed (N,) int64, input_n_unique (N,) int64.
    """
    seeds_list = _check_common(n_sets, "n_sets", seeds, sensor)
    if frames_per_set < 1:
        raise ConfigError(f"frames_per_set={frames_per_set} must be >= 1")
    if n_input < 16 or n_target < 16:
        raise ConfigError(f"n_input={n_input} and n_target={n_target} must be >= 16")
    if target_views not in ("same", "complete"):
        raise ConfigError(f"target_views={target_views!r} must be 'same' or 'complete'")
    sensor_model = get_sensor(sensor)
    reference = get_sensor("reference").with_overrides(
        elevations_deg=tuple(float(e) for e in np.arange(-45.0, 45.0 + 1e-9, TARGET_REFERENCE_STEP_DEG)),
        azimuth_step_deg=TARGET_REFERENCE_STEP_DEG, range_sigma_m=0.0, dropout_prob=0.0)
    rng = np.random.default_rng(rng_seed)
    t_start = time.perf_counter()
    inputs = np.empty((n_sets, n_input, 3), np.float32)
    targets = np.empty((n_sets, n_target, 3), np.float32)
    names, obj_seeds, n_unique = [], [], []
    for i, inst in enumerate(_instances(rng, seeds_list, n_sets, sets_per_object)):
        for _attempt in range(20):
            turn0 = float(rng.uniform(0.0, 360.0))
            rail = float(rng.uniform(-0.45, 0.45))
            distance = float(rng.uniform(1.7, 2.3))
            height = float(inst.centre[2] + rng.uniform(-0.15, 0.15) * inst.height)
            poses = [hpmb_viewpoint(turn_deg=turn0 + j * turn_step_deg, rail_offset_m=rail, distance_m=distance,
                                    sensor_height_m=height) for j in range(frames_per_set)]
            frames = []
            for T_world_sensor in poses:
                residual = make_T(Rotation.from_euler("xyz", rng.normal(0.0, residual_rotation_deg, 3),
                                                      degrees=True).as_matrix(),
                                  rng.normal(0.0, residual_translation_m, 3))
                frame_sensor = xyz(scan(inst.scene, sensor_model, T_world_sensor, rng))
                frames.append(transform_points(T_world_sensor @ residual, frame_sensor))
            stacked = np.concatenate(frames) - inst.centre
            if len(stacked) >= 16:
                break
        else:
            raise ConfigError(f"object {inst.name!r} seed {inst.seed}: sensor {sensor!r} saw < 16 points in 20 tries")
        if target_views == "same":
            ref_poses = poses
        else:
            ref_poses = [hpmb_viewpoint(turn_deg=a, rail_offset_m=0.0, distance_m=2.0, sensor_height_m=h)
                         for a in np.arange(0.0, 360.0, 30.0)
                         for h in [inst.centre[2] + (0.35 if a % 60 else -0.2) * inst.height]]
        surface = np.concatenate([_scan_world(inst, reference, T, rng, noise=False) for T in ref_poses]) - inst.centre
        inputs[i] = resample(stacked, n_input, rng)
        targets[i] = _fps_points(surface, n_target, rng)
        names.append(inst.name)
        obj_seeds.append(inst.seed)
        n_unique.append(len(stacked))
        if progress is not None:
            progress(i + 1, n_sets)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    npz_path = out / "sampling.npz"
    _write_npz(npz_path, {
        "input": inputs, "target": targets, "object_name": np.array(names, dtype="<U16"),
        "object_seed": np.array(obj_seeds, dtype=np.int64), "input_n_unique": np.array(n_unique, dtype=np.int64),
    })
    manifest = {
        "kind": "sampling", "version": DATASET_VERSION, "file": npz_path.name,
        "generator": "dsmnet_ros.sim.datasets.generate_sampling_set",
        "args": {"n_sets": n_sets, "frames_per_set": frames_per_set, "n_input": n_input, "n_target": n_target,
                 "sensor": sensor, "rng_seed": rng_seed, "sets_per_object": sets_per_object,
                 "residual_rotation_deg": residual_rotation_deg, "residual_translation_m": residual_translation_m,
                 "turn_step_deg": turn_step_deg, "target_views": target_views},
        "seeds": _seeds_repr(seeds), "split": split_of(set(obj_seeds)),
        "sensor": sensor_model.describe(),
        "noise": {"range_sigma_m": sensor_model.range_sigma_m, "dropout_prob": sensor_model.dropout_prob,
                  "residual_rotation_deg": residual_rotation_deg, "residual_translation_m": residual_translation_m},
        "target": {"scanner": "reference (noise-free)", "grid_step_deg": TARGET_REFERENCE_STEP_DEG,
                   "views": target_views, "reduction": "farthest point sampling"},
        "frame": "object frame, origin at the object's bounding-box centre",
        "counts": {"sets": n_sets, "objects": {n: names.count(n) for n in sorted(set(names))},
                   "distinct_instances": len(set(zip(names, obj_seeds)))},
        "input_points_unique_median": float(np.median(n_unique)),
        "elapsed_s": round(time.perf_counter() - t_start, 2),
    }
    atomic_write_text(out / "manifest.json", json.dumps(manifest, indent=2) + "\n")
    return npz_path


#: scale -> (rotation deg, translation m) beyond which an odometry residual counts as a divergence
#: and is left out of the odometry pairs (the refiner's max_correction_deg is 10)
ODOMETRY_RESIDUAL_LIMITS: dict[str, tuple[float, float]] = {"object": (15.0, 0.3), "street": (15.0, 2.0)}


def _rotation_deg(T: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(T[:3, :3]) - 1.0) / 2.0, -1.0, 1.0))))


def _odometry_pairs_of_capture(capture, method: str, offsets: Sequence[int], per_capture: int, n_points: int,
                               rng: np.random.Generator, *, scale: str, centre: np.ndarray,
                               max_frame_points: int | None) -> tuple[list[dict], dict]:
    """Pairs (anchor a, frame a + d) of one capture whose odometry ran with ``method``.

    The target is frame a at its true pose, the source frame a + d placed relative to it by the
    odometry (the refiner's prior); T_target_source is the correction from the prior to the truth,
    in the capture's world frame shifted by ``centre``. Returns (pairs, residual counts)."""
    from dsmnet_ros.geometry.se3 import invert as inv

    Tg, To = capture.T_world_sensor_gt, capture.T_world_sensor_odom
    frames = capture.frames_xyz()
    shift = make_T(np.eye(3), -np.asarray(centre, dtype=np.float64))
    max_r, max_t = ODOMETRY_RESIDUAL_LIMITS[scale]
    candidates = [(a, d) for d in offsets for a in range(len(frames) - d)]
    order = rng.permutation(len(candidates))
    pairs, diverged, empty = [], 0, 0
    for j in order:
        if len(pairs) >= per_capture:
            break
        a, d = candidates[j]
        k = a + d
        if len(frames[a]) < 16 or len(frames[k]) < 16:
            empty += 1
            continue
        G = inv(Tg[a]) @ Tg[k]  # true pose of k in a
        P = inv(To[a]) @ To[k]  # odometry's
        E_sensor = G @ inv(P)  # maps the prior-placed source onto the truth, in a's sensor frame
        if _rotation_deg(E_sensor) > max_r or np.linalg.norm(E_sensor[:3, 3]) > max_t:
            diverged += 1
            continue
        W = shift @ Tg[a]  # a's sensor frame -> the pair's frame
        T_target_source = W @ E_sensor @ inv(W)
        target = transform_points(W, frames[a])
        source = transform_points(W @ P, frames[k])
        if max_frame_points is not None:  # as the vehicle-scale backend does, per frame
            from dsmnet_ros.model.inference import voxel_centroids

            target = voxel_centroids(target, max_frame_points, 0.1)[0]
            source = voxel_centroids(source, max_frame_points, 0.1)[0]
        pairs.append({"source": resample(source, n_points, rng), "target": resample(target, n_points, rng),
                      "T": T_target_source, "n_src": len(source), "n_tgt": len(target), "offset": d,
                      "E_R_deg": _rotation_deg(E_sensor), "E_t_m": float(np.linalg.norm(E_sensor[:3, 3]))})
    return pairs, {"diverged": diverged, "empty": empty}


def generate_odometry_registration_set(out_dir: str | os.PathLike[str], *, object_seeds: Sequence[int],
                                       street_seeds: Sequence[int], methods: Sequence[str] = ("icp", "gicp", "kiss"),
                                       object_names: Sequence[str] = OBJECT_NAMES, pairs_per_capture: int = 40,
                                       offsets: Sequence[int] = (1, 2, 3, 4), hpmb_groups: int = 18,
                                       street_frames: int = 60, street_pairs_per_capture: int = 60,
                                       sensor: str = "vlp16", n_points: int = 2048, rng_seed: int = 0,
                                       max_frame_points: int = 2048, progress: Progress | None = None,
                                       split: str = "train") -> Path:
    """Registration pairs whose prior errors are the real odometry runners' residuals.

    Object scale: one HPMB capture (``simulate_hpmb``, ``hpmb_groups`` rail positions x 5 turntable
    steps of 5 deg) per object name and seed in ``object_seeds``; street scale: one VLP-16 drive
    (``simulate_vehicle``, ``street_frames`` frames at 10 Hz) per seed in ``street_seeds``. Each
    capture's odometry is run with every method in ``methods`` (icp, gicp, kiss). A pair is a
    frame a (the target, at its true pose) and frame a + d, d in ``offsets`` (the source, placed
    relative to a by the odometry, as the refiner's window prior places it);
    ``T_target_source`` is the correction from that prior to the truth. Residuals beyond
    :data:`ODOMETRY_RESIDUAL_LIMITS` (divergences) are left out and counted. Street frames are
    voxel-downsampled to at most ``max_frame_points`` centroids first, as the vehicle-scale
    backend does. Both seed lists must lie in the ``split``'s seeds: TRAIN_SEEDS for training
    ('train', the default), EVAL_SEEDS for the held-out counterpart ('eval', ``dsmnet evaluate
    --regimes odometry``).

    npz arrays: those of :func:`generate_registration_set` (object_name is 'street' for drives)
    plus method (N,) str, scale (N,) str, offset (N,) int64, prior_E_R_deg / prior_E_t_m (N,).
    """
    from dsmnet_ros.odometry.runner import ODOMETRY_METHODS
    from dsmnet_ros.sim.capture import simulate_hpmb, simulate_vehicle

    object_seeds, street_seeds = [int(s) for s in object_seeds], [int(s) for s in street_seeds]
    if not object_seeds and not street_seeds:
        raise ConfigError("object_seeds and street_seeds are both empty")
    if split not in ("train", "eval"):
        raise ConfigError(f"split={split!r} must be 'train' or 'eval'")
    allowed, label = (TRAIN_SEEDS, "TRAIN_SEEDS") if split == "train" else (EVAL_SEEDS, "EVAL_SEEDS")
    outside = [s for s in object_seeds + street_seeds if s not in allowed]
    if outside:
        raise ConfigError(f"seeds {outside} are not {split} seeds ({label} = [{allowed.start}, {allowed.stop}))")
    unknown = [m for m in methods if m not in ODOMETRY_METHODS]
    if unknown or not methods:
        raise ConfigError(f"methods {list(methods)} must be among {ODOMETRY_METHODS}")
    if any(int(d) < 1 for d in offsets) or not offsets:
        raise ConfigError(f"offsets={list(offsets)} must be >= 1")
    get_sensor(sensor)
    rng = np.random.default_rng(rng_seed)
    t_start = time.perf_counter()
    jobs = [("object", name, s) for s in object_seeds for name in object_names] + \
           [("street", "street", s) for s in street_seeds]
    rows: list[dict] = []
    residual_counts: dict[str, dict[str, int]] = {}
    for j, (scale, name, seed) in enumerate(jobs):
        for method in methods:
            if scale == "object":
                cap = simulate_hpmb(name, sensor=sensor, seed=seed, n_groups=hpmb_groups, odometry=method,
                                    gt_max_views=1, gt_step_deg=1.0)
                lo, hi = (np.asarray(b) for b in cap.metadata["object_bounds_m"])
                centre, per, cap_points = (lo + hi) / 2.0, pairs_per_capture, None
            else:
                cap = simulate_vehicle(sensor=sensor, seed=seed, n_frames=street_frames, odometry=method,
                                       gt_max_views=1, gt_step_deg=2.0)
                centre, per, cap_points = np.zeros(3), street_pairs_per_capture, max_frame_points
            pairs, counts = _odometry_pairs_of_capture(cap, method, offsets, per, n_points, rng, scale=scale,
                                                       centre=centre, max_frame_points=cap_points)
            key = f"{scale}/{method}"
            acc = residual_counts.setdefault(key, {"pairs": 0, "diverged": 0, "empty": 0})
            acc["pairs"] += len(pairs)
            acc["diverged"] += counts["diverged"]
            acc["empty"] += counts["empty"]
            for p in pairs:
                rows.append({**p, "name": name, "seed": seed, "method": method, "scale": scale})
        if progress is not None:
            progress(j + 1, len(jobs))
    if not rows:
        raise ConfigError("no odometry pair within the residual limits")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    npz_path = out / "pairs.npz"
    _write_npz(npz_path, {
        "source": np.stack([r["source"] for r in rows]).astype(np.float32),
        "target": np.stack([r["target"] for r in rows]).astype(np.float32),
        "T_target_source": np.stack([r["T"] for r in rows]),
        "object_name": np.array([r["name"] for r in rows], dtype="<U16"),
        "object_seed": np.array([r["seed"] for r in rows], dtype=np.int64),
        "source_n_unique": np.array([r["n_src"] for r in rows], dtype=np.int64),
        "target_n_unique": np.array([r["n_tgt"] for r in rows], dtype=np.int64),
        "method": np.array([r["method"] for r in rows], dtype="<U8"),
        "scale": np.array([r["scale"] for r in rows], dtype="<U8"),
        "offset": np.array([r["offset"] for r in rows], dtype=np.int64),
        "prior_E_R_deg": np.array([r["E_R_deg"] for r in rows]),
        "prior_E_t_m": np.array([r["E_t_m"] for r in rows]),
    })

    def _stats(sel: list[dict]) -> dict:
        e_r = np.array([r["E_R_deg"] for r in sel])
        e_t = np.array([r["E_t_m"] for r in sel])
        return {"pairs": len(sel), "E_R_deg_median": round(float(np.median(e_r)), 3),
                "E_R_deg_p90": round(float(np.percentile(e_r, 90)), 3),
                "E_t_m_median": round(float(np.median(e_t)), 4), "E_t_m_p90": round(float(np.percentile(e_t, 90)), 4)}

    groups = sorted({(r["scale"], r["method"]) for r in rows})
    manifest = {
        "kind": "registration", "version": DATASET_VERSION, "file": npz_path.name,
        "generator": "dsmnet_ros.sim.datasets.generate_odometry_registration_set",
        "args": {"object_seeds": object_seeds, "street_seeds": street_seeds, "methods": list(methods),
                 "object_names": list(object_names), "pairs_per_capture": pairs_per_capture,
                 "offsets": [int(d) for d in offsets], "hpmb_groups": hpmb_groups, "street_frames": street_frames,
                 "street_pairs_per_capture": street_pairs_per_capture, "sensor": sensor, "n_points": n_points,
                 "rng_seed": rng_seed, "max_frame_points": max_frame_points},
        "prior": "odometry residuals: T_target_source = correction from the odometry's relative pose to the truth",
        "residual_limits": {k: {"max_rotation_deg": v[0], "max_translation_m": v[1]}
                            for k, v in ODOMETRY_RESIDUAL_LIMITS.items()},
        "residuals": {f"{s}/{m}": _stats([r for r in rows if r["scale"] == s and r["method"] == m])
                      for s, m in groups},
        "residual_counts": residual_counts,
        "seeds": {"object": object_seeds, "street": street_seeds},
        "split": split_of(set(object_seeds) | set(street_seeds)),
        "sensor": get_sensor(sensor).describe(),
        "frame": "object captures: object frame centred on the bounding box; drives: the anchor frame's pose "
                 "in the world; T_target_source maps source into target",
        "counts": {"pairs": len(rows),
                   "by_scale": {s: sum(r["scale"] == s for r in rows) for s in ("object", "street")},
                   "objects": {n: sum(r["name"] == n for r in rows) for n in sorted({r["name"] for r in rows})}},
        "points_unique_median": {"source": float(np.median([r["n_src"] for r in rows])),
                                 "target": float(np.median([r["n_tgt"] for r in rows]))},
        "elapsed_s": round(time.perf_counter() - t_start, 2),
    }
    atomic_write_text(out / "manifest.json", json.dumps(manifest, indent=2) + "\n")
    return npz_path
