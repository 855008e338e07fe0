"""The refinement backend interface: one window of keyframes in, refined poses and points out.

Every refinement method (DSMNet, GICP, passthrough, MLS, BALM-style BA) implements
:class:`Backend` and registers itself with :func:`register_backend`; the pipeline, the node, the
offline tools and the benchmark build backends only through :func:`make_backend`, so they all
drive the same code.

Each backend has a typed options dataclass (``options_cls``) whose fields are
:func:`dsmnet_ros.options.leaf` fields (description, range) on a :class:`dsmnet_ros.options.Options`
base: from those fields alone come the ROS parameters ``backend.<name>.<field>`` (with their
descriptions and ranges), the YAML keys and the validation (``validate()``). Inference code that
a backend wraps takes the options object itself (``DSMNetInference(model, DsmnetOptions)``).
"""
from __future__ import annotations

import importlib
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dsmnet_ros.errors import ConfigError
from dsmnet_ros.options import build as build_options


@dataclass
class Window:
    """K keyframes handed to a backend.

    Attributes:
        stamps_ns: (K,) int64 keyframe stamps.
        points_sensor: K arrays (N_k, 3) float32, each in its sensor frame.
        T_world_sensor: (K, 4, 4) float64 prior poses (from odometry, or already refined).
        index: running window number (for logs).
        n_fixed: the first ``n_fixed`` keyframes overlap the previous window and are already
            refined; a backend should keep them (near) fixed and anchor the rest to them.
    """

    stamps_ns: np.ndarray
    points_sensor: list[np.ndarray]
    T_world_sensor: np.ndarray
    index: int = 0
    n_fixed: int = 0

    def __post_init__(self) -> None:
        K = len(self.points_sensor)
        if self.T_world_sensor.shape != (K, 4, 4) or len(self.stamps_ns) != K:
            raise ValueError(
                f"Window: {K} clouds, {len(self.stamps_ns)} stamps, poses {self.T_world_sensor.shape}")

    def __len__(self) -> int:
        return len(self.points_sensor)


@dataclass
class WindowResult:
    """What a backend returns for a :class:`Window`.

    Attributes:
        T_world_sensor: (K, 4, 4) float64 refined poses.
        points_world: (M, 3) float32 refined window surface, in the world frame.
        confidence: (M,) float32 per-point confidence in [0, 1].
        timings_s: per-stage wall times in seconds.
        info: free-form diagnostics (e.g. maps, iteration counts).
    """

    T_world_sensor: np.ndarray
    points_world: np.ndarray
    confidence: np.ndarray
    timings_s: dict[str, float] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)


class Backend(ABC):
    """A refinement method. Subclasses set ``name`` and ``options_cls`` and implement refine()."""

    name: str = ""
    options_cls: type = type(None)
    #: False for backends that leave the poses as they are (passthrough, mls): the pose graph
    #: then adds no registration and no loop-closure factors, so the input poses come out
    refines_poses: bool = True

    def __init__(self, options: Any = None) -> None:
        self.options = options if options is not None else self.options_cls()

    @abstractmethod
    def refine(self, window: Window) -> WindowResult:
        """Refine one window. Must not keep references to the window's arrays."""

    def reset(self) -> None:  # noqa: B027 - optional hook
        """Forget any state carried between windows."""

    @property
    def device(self) -> str:
        return "cpu"


@dataclass(frozen=True)
class _Registration:
    factory: Callable[[Any], Backend]
    options_cls: type


_REGISTRY: dict[str, _Registration] = {}
#: built-in backends and the modules that register them (imported on first use)
_BUILTIN_MODULES = {
    "passthrough": "dsmnet_ros.pipeline.backends.passthrough",
    "gicp": "dsmnet_ros.pipeline.backends.gicp",
    "dsmnet": "dsmnet_ros.pipeline.backends.dsmnet",
    "mls": "dsmnet_ros.pipeline.backends.mls",
    "balm": "dsmnet_ros.pipeline.backends.balm",
}


def register_backend(cls: type[Backend]) -> type[Backend]:
    """Class decorator: ``@register_backend class GicpBackend(Backend): name = "gicp" ...``."""
    if not cls.name:
        raise TypeError(f"{cls.__name__} has no name")
    _REGISTRY[cls.name] = _Registration(factory=cls, options_cls=cls.options_cls)
    return cls


def _ensure_loaded(name: str) -> _Registration:
    if name not in _REGISTRY and name in _BUILTIN_MODULES:
        importlib.import_module(_BUILTIN_MODULES[name])
    if name not in _REGISTRY:
        raise ConfigError(f"backend {name!r} is unknown; choose from {sorted(available_backends())}")
    return _REGISTRY[name]


def available_backends() -> list[str]:
    return sorted(set(_REGISTRY) | set(_BUILTIN_MODULES))


def backend_options_cls(name: str) -> type:
    return _ensure_loaded(name).options_cls


def make_options(name: str, values: Mapping[str, Any] | None = None) -> Any:
    """Build and validate the options dataclass of backend ``name`` from a mapping (values
    coerced to the fields' types; unknown keys raise ConfigError)."""
    return build_options(backend_options_cls(name), values, f"backend.{name}")


def make_backend(name: str, options: Any = None) -> Backend:
    """Instantiate backend ``name`` with an options dataclass (or a mapping, or None for defaults)."""
    reg = _ensure_loaded(name)
    if options is None or isinstance(options, Mapping):
        options = make_options(name, options)
    return reg.factory(options)
