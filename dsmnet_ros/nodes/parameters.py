"""ROS parameters mirroring :class:`dsmnet_ros.config.RefinerConfig` with dotted names.

Every config leaf becomes one parameter declared with a ``ParameterDescriptor`` (description,
read-only flag, integer/floating-point range), all read from the leaf's field
(:mod:`dsmnet_ros.options`): nothing here names a section or an option. Backend options become
``backend.<name>.<field>`` for every backend whose module imports, described and ranged by their
options dataclass's fields the same way. Values are validated by building a candidate config and
calling its ``validate()``, the one place config checks live.
"""
from __future__ import annotations

import dataclasses
from typing import Any

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType
from rclpy.node import Node

from dsmnet_ros.config import TOP_LEVEL_NAMES, RefinerConfig, apply_flat, iter_leaves
from dsmnet_ros.errors import ConfigError
from dsmnet_ros.options import describe, is_leaf, ros_range
from dsmnet_ros.pipeline.backend import available_backends, backend_options_cls

_TYPES = {bool: ParameterType.PARAMETER_BOOL, int: ParameterType.PARAMETER_INTEGER,
          float: ParameterType.PARAMETER_DOUBLE, str: ParameterType.PARAMETER_STRING}


def _descriptor(name: str, default: Any, f: dataclasses.Field, description: str) -> ParameterDescriptor:
    desc = ParameterDescriptor(name=name, type=_TYPES[type(default)], description=description,
                               read_only=bool(f.metadata.get("read_only", False)))
    bounds = ros_range(f)
    if bounds is not None:
        lo, hi = bounds
        if isinstance(default, int):
            desc.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=0)]
        else:
            desc.floating_point_range = [FloatingPointRange(from_value=float(lo), to_value=float(hi), step=0.0)]
    return desc


def parameter_specs(defaults: RefinerConfig) -> tuple[dict[str, tuple[Any, ParameterDescriptor]], list[str]]:
    """{dotted name: (default, descriptor)} and the notes about skipped backend options."""
    specs: dict[str, tuple[Any, ParameterDescriptor]] = {}
    notes: list[str] = []
    for name, value, f in iter_leaves(defaults):
        specs[name] = (value, _descriptor(name, value, f, describe(f)))
    for backend in available_backends():
        try:
            options_cls = backend_options_cls(backend)
        except Exception as err:  # noqa: BLE001 - a backend that cannot load has no parameters
            notes.append(f"backend {backend!r} unavailable ({type(err).__name__}: {err})")
            continue
        if not dataclasses.is_dataclass(options_cls):
            continue
        options = options_cls()
        for f in dataclasses.fields(options_cls):
            value = getattr(options, f.name)
            pname = f"backend.{backend}.{f.name}"
            if type(value) not in _TYPES:
                notes.append(f"{pname} ({type(value).__name__}) is not a scalar: not a ROS parameter")
                continue
            # a custom backend's plain field has no description of its own
            what = describe(f) if is_leaf(f) else f"option {f.name!r}"
            description = f"{backend} backend: {what} (see {options_cls.__module__}.{options_cls.__name__})"
            specs[pname] = (value, _descriptor(pname, value, f, description))
    return specs, notes


def declare_config_parameters(node: Node, defaults: RefinerConfig) -> list[str]:
    """Declare every parameter on ``node``; returns notes worth logging."""
    specs, notes = parameter_specs(defaults)
    node.declare_parameters("", [(name, default, desc) for name, (default, desc) in specs.items()])
    return notes


def check_parameter_overrides(node: Node) -> None:
    """Raise ConfigError for a parameter given at start (``-p``, ``--params-file``) that the node
    does not declare, naming the closest declared one: a typo must not be ignored silently.

    Call after :func:`declare_config_parameters`. rclpy keeps the overrides of the context's
    arguments in ``Node._parameter_overrides`` (there is no public accessor in Jazzy).
    """
    import difflib

    given = getattr(node, "_parameter_overrides", {}) or {}
    unknown = sorted(name for name in given
                     if not node.has_parameter(name) and not name.startswith("qos_overrides."))
    if not unknown:
        return
    known = sorted(node._parameters) if hasattr(node, "_parameters") else []
    parts = []
    for name in unknown:
        close = difflib.get_close_matches(name, known, n=1, cutoff=0.6)
        parts.append(f"{name!r}" + (f" (did you mean {close[0]!r}?)" if close else ""))
    raise ConfigError(f"unknown parameter{'s' if len(unknown) > 1 else ''} {', '.join(parts)}; "
                      "the node's parameters are listed in docs/NODE.md")


def config_from_parameters(node: Node, overrides: dict[str, Any] | None = None) -> RefinerConfig:
    """Build and validate a config from the node's parameters (plus not-yet-set ``overrides``)."""
    flat: dict[str, Any] = {}
    for name, param in node.get_parameters_by_prefix("").items():
        if name.split(".")[0] in TOP_LEVEL_NAMES:
            flat[name] = param.value
    flat.update(overrides or {})
    config = RefinerConfig()
    apply_flat(config, flat)
    config.validate()
    changed_backends = {key.split(".")[1] for key in overrides or {}
                        if key.startswith("backend.") and key.count(".") == 2}
    for name in changed_backends:
        config.backend.options_for(name)  # a changed option of another backend is checked too
    return config
