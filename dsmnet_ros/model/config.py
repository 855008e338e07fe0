"""Typed configuration of the DSMNet network (architecture dimensions) and its validation.

The config travels inside every weights file, so a checkpoint always rebuilds the network it was
trained as. All lengths are in *normalised* units: each cloud is centred and divided by the RMS
radius of the registration target (PCR) or of the union (PCS) before it enters the network.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from dsmnet_ros.errors import ConfigError


@dataclass
class PCRConfig:
    """Density-aware registration. n_points: every frame is brought to this size (distinct
    points, FPS or repeats) before PCR, in training and inference. refine_*: the inference-only
    nearest-neighbour weighted-SVD refinement (at most refine_points FPS points per frame; the
    gate starts at refine_max_distance in cycle iteration 1, at refine_max_distance_later after).
    hypothesis_margin: how much better (alignment score) RANSAC's refined model must be than the
    refined prior. max_correction_deg: refined corrections rotating more are discarded (the
    prior is kept); raise it to 180 for global registration (the large-rotation evaluation).
    horizons: neighbourhood sizes k of the local encoder (one cross-attention per horizon);
    n_centres/centre_k: the global set abstraction.
    global_*: the classical coarse stage (:mod:`dsmnet_ros.geometry.features`: FPFH matches +
    RANSAC, no prior needed), whose ``global_models`` best distinct models join the prior and the
    learned RANSAC model as refinement candidates whenever ``max_correction_deg`` is at least
    ``global_min_correction_deg`` (so never with the refiner's default 10 deg); radii and
    distances in normalised units, deterministic for ``global_seed``."""

    n_points: int = 512
    feat_dim: int = 32
    horizons: tuple[int, ...] = (8, 16, 32)
    n_centres: int = 128
    centre_k: int = 32
    top_k_significance: int = 5
    temperature_init: float = 0.05
    ransac_hypotheses: int = 256
    ransac_threshold: float = 0.08
    refine_iterations: int = 30
    refine_points: int = 1024
    hypothesis_margin: float = 0.05
    max_correction_deg: float = 10.0
    refine_max_distance: float = 0.6
    refine_max_distance_later: float = 0.25
    refine_min_distance: float = 0.1
    d_map_samples: int = 4
    global_min_correction_deg: float = 30.0
    global_models: int = 3
    global_normal_radius: float = 0.3
    global_feature_radius: float = 0.75
    global_hypotheses: int = 10000
    global_edge_ratio: float = 0.9
    global_inlier_distance: float = 0.1
    global_points: int = 1024
    global_seed: int = 0


@dataclass
class PCSConfig:
    """Geometry-aware sampling. resolutions: neighbourhood sizes k of the per-seed encoders (one
    seed self-attention per resolution); attention_k: seeds each seed attends to."""

    feat_dim: int = 32
    resolutions: tuple[int, ...] = (8, 16, 32)
    attention_k: int = 16
    n_input: int = 4096
    n_output: int = 2048
    max_offset: float = 0.15


@dataclass
class ModelConfig:
    pcr: PCRConfig = field(default_factory=PCRConfig)
    pcs: PCSConfig = field(default_factory=PCSConfig)

    def validate(self) -> ModelConfig:
        for name, value in (("pcr.feat_dim", self.pcr.feat_dim), ("pcs.feat_dim", self.pcs.feat_dim),
                            ("pcr.n_centres", self.pcr.n_centres), ("pcs.n_output", self.pcs.n_output),
                            ("pcs.n_input", self.pcs.n_input), ("pcs.attention_k", self.pcs.attention_k)):
            if int(value) < 1:
                raise ConfigError(f"model.{name} must be >= 1, got {value}")
        for name, ks in (("pcr.horizons", self.pcr.horizons), ("pcs.resolutions", self.pcs.resolutions)):
            if not ks or any(int(k) < 2 for k in ks):
                raise ConfigError(f"model.{name} must be non-empty neighbourhood sizes >= 2, got {ks}")
        if self.pcs.n_output > self.pcs.n_input:
            raise ConfigError(f"model.pcs.n_output={self.pcs.n_output} exceeds pcs.n_input={self.pcs.n_input}")
        return self

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> ModelConfig:
        def build(sub_cls: type, sub: dict[str, Any], prefix: str):
            known = {f.name for f in dataclasses.fields(sub_cls)}
            unknown = set(sub) - known
            if unknown:
                raise ConfigError(f"model.{prefix}: unknown key(s) {sorted(unknown)}")
            fixed = {k: tuple(v) if isinstance(v, list) else v for k, v in sub.items()}
            return sub_cls(**fixed)

        unknown = set(values) - {"pcr", "pcs"}
        if unknown:
            raise ConfigError(f"model: unknown key(s) {sorted(unknown)}")
        return cls(pcr=build(PCRConfig, values.get("pcr", {}), "pcr"),
                   pcs=build(PCSConfig, values.get("pcs", {}), "pcs")).validate()


def tiny_config() -> ModelConfig:
    """A very small network for tests (trains/infers in milliseconds)."""
    return ModelConfig(
        pcr=PCRConfig(n_points=128, feat_dim=8, horizons=(4, 8), n_centres=16, centre_k=8, ransac_hypotheses=64),
        pcs=PCSConfig(feat_dim=8, resolutions=(4, 8), attention_k=4, n_input=256, n_output=128),
    ).validate()
