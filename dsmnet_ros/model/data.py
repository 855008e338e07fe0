"""Training/evaluation data: the simulator's registration pairs and sampling sets, as batches of
normalised tensors.

Normalisation (shared with inference, see :class:`dsmnet_ros.model.cycle.Normaliser`): a PCR pair
is centred on the target's centroid and divided by the target's RMS radius; a PCS set is centred
and scaled by its input. The transforms are conjugated accordingly.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from dsmnet_ros.errors import InputFileError
from dsmnet_ros.geometry.fps import farthest_point_sample


def fixed_size(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """(N, 3) -> (n, 3): distinct points first (duplicates removed), then FPS down to n, or
    every distinct point plus random repeats when there are fewer than n. Inference pads the
    same way (:func:`dsmnet_ros.model.cycle.fixed_size_torch`), so train and test clouds have
    the same density statistics."""
    unique = np.unique(np.asarray(points), axis=0)
    if len(unique) == 0:
        raise InputFileError("fixed_size: empty cloud")
    if len(unique) > n:
        return unique[farthest_point_sample(unique, n, start_index=int(rng.integers(len(unique))))]
    if len(unique) == n:
        return unique
    extra = rng.choice(len(unique), n - len(unique), replace=True)
    return np.concatenate([unique, unique[extra]])[rng.permutation(n)]


def _load_npz(directory: str | os.PathLike[str], name: str, keys: tuple[str, ...]) -> tuple[dict[str, np.ndarray],
                                                                                            dict]:
    path = Path(directory)
    npz = path / name if path.is_dir() else path
    if not npz.is_file():
        raise InputFileError(f"dataset {str(npz)!r} does not exist (expected {name} from dsmnet simulate)")
    with np.load(npz) as data:
        missing = [k for k in keys if k not in data]
        if missing:
            raise InputFileError(f"dataset {str(npz)!r} lacks array(s) {missing}")
        arrays = {k: data[k] for k in data.files}
    manifest_path = npz.parent / "manifest.json"
    manifest = json.loads(manifest_path.read_text()) if manifest_path.is_file() else {}
    return arrays, manifest


@dataclass
class RegistrationData:
    source: np.ndarray  # (P, N, 3) float32
    target: np.ndarray  # (P, N, 3) float32
    T_target_source: np.ndarray  # (P, 4, 4) float64
    manifest: dict[str, Any]

    @classmethod
    def load(cls, directory: str | os.PathLike[str]) -> RegistrationData:
        a, m = _load_npz(directory, "pairs.npz", ("source", "target", "T_target_source"))
        return cls(a["source"], a["target"], a["T_target_source"], m)

    def __len__(self) -> int:
        return len(self.source)

    @classmethod
    def concat(cls, parts: list[RegistrationData]) -> RegistrationData:
        """One set of several (same points per cloud); the manifest lists the parts' manifests
        under 'parts' and carries 'split' = 'train' only if every part is training data."""
        if not parts:
            raise InputFileError("RegistrationData.concat: no parts")
        if len(parts) == 1:
            return parts[0]
        sizes = {p.source.shape[1:] for p in parts} | {p.target.shape[1:] for p in parts}
        if len(sizes) != 1:
            raise InputFileError(f"registration sets differ in cloud shape: {sorted(sizes)}")
        splits = {p.manifest.get("split") for p in parts}
        manifest = {"kind": "registration", "parts": [p.manifest for p in parts],
                    "split": "train" if splits <= {"train", None} else "mixed",
                    "counts": {"pairs": sum(len(p) for p in parts), "by_part": [len(p) for p in parts]}}
        return cls(np.concatenate([p.source for p in parts]), np.concatenate([p.target for p in parts]),
                   np.concatenate([p.T_target_source for p in parts]), manifest)


@dataclass
class SamplingData:
    input: np.ndarray  # (S, N_in, 3)
    target: np.ndarray  # (S, N_t, 3)
    manifest: dict[str, Any]

    @classmethod
    def load(cls, directory: str | os.PathLike[str]) -> SamplingData:
        a, m = _load_npz(directory, "sampling.npz", ("input", "target"))
        return cls(a["input"], a["target"], m)

    def __len__(self) -> int:
        return len(self.input)


def normalise_pair(source: np.ndarray, target: np.ndarray, T_target_source: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centre/scale a pair by the target; returns (source_n, target_n, T_n) with
    target_n ~ source_n @ R.T + t_n on the overlap."""
    centre = target.mean(0)
    scale = float(np.sqrt(((target - centre) ** 2).sum(-1).mean())) or 1.0
    R = T_target_source[:3, :3]
    T_n = np.eye(4)
    T_n[:3, :3] = R
    T_n[:3, 3] = (R @ centre + T_target_source[:3, 3] - centre) / scale
    return (source - centre) / scale, (target - centre) / scale, T_n


def registration_batch(data: RegistrationData, indices: np.ndarray, n_points: int,
                       rng: np.random.Generator, *, augment: bool = True
                       ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(source (B, n, 3), target (B, n, 3), T_target_source (B, 4, 4) float64), normalised.

    Augmentation: one random rotation about the vertical axis applied to the whole pair (the
    transform is conjugated), so the network does not learn the objects' fixed headings."""
    src, tgt, Ts = [], [], []
    for i in indices:
        s = fixed_size(data.source[i], n_points, rng).astype(np.float64)
        t = fixed_size(data.target[i], n_points, rng).astype(np.float64)
        T = data.T_target_source[i]
        if augment:
            A = np.eye(4)
            A[:3, :3] = Rotation.from_euler("z", rng.uniform(0, 360), degrees=True).as_matrix()
            s, t = s @ A[:3, :3].T, t @ A[:3, :3].T
            T = A @ T @ A.T
        s_n, t_n, T_n = normalise_pair(s, t, T)
        src.append(s_n)
        tgt.append(t_n)
        Ts.append(T_n)
    return (torch.from_numpy(np.stack(src)).float(), torch.from_numpy(np.stack(tgt)).float(),
            torch.from_numpy(np.stack(Ts)))


def sampling_batch(data: SamplingData, indices: np.ndarray, rng: np.random.Generator, *, augment: bool = True
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(input (B, N_in, 3), target (B, N_t, 3), scale (B,)) normalised by each input's centroid
    and RMS radius; ``scale`` converts normalised lengths back to metres."""
    ins, tgts, scales = [], [], []
    for i in indices:
        x = data.input[i].astype(np.float64)
        y = data.target[i].astype(np.float64)
        if augment:
            A = Rotation.from_euler("z", rng.uniform(0, 360), degrees=True).as_matrix()
            x, y = x @ A.T, y @ A.T
        centre = x.mean(0)
        scale = float(np.sqrt(((x - centre) ** 2).sum(-1).mean())) or 1.0
        ins.append((x - centre) / scale)
        tgts.append((y - centre) / scale)
        scales.append(scale)
    return (torch.from_numpy(np.stack(ins)).float(), torch.from_numpy(np.stack(tgts)).float(),
            torch.tensor(scales))
