"""Typed option leaves: one dataclass field carries its default, description and admissible range.

Every configurable value of the refiner is a field made by :func:`leaf`: the sections of
:class:`dsmnet_ros.config.RefinerConfig` and the options dataclass of each backend
(``pipeline/backends/*.py``, ``model/options.py``) alike. From those fields alone come

* the validation (:func:`check_leaf`, :meth:`Options.validate`): type, ``lo``/``hi``
  (inclusive), ``gt`` (exclusive lower bound), ``choices``, ``finite``, ``zero_ok``;
* the loading of YAML and dotted-key values (:func:`coerce`, :func:`build`);
* the ROS parameter declarations, with description, read-only flag and integer/floating-point
  range (:func:`describe` and :func:`ros_range`, used by ``dsmnet_ros/nodes/parameters.py``).

So one new option is one new field. This module imports nothing of dsmnet_ros but its errors.
"""
from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Mapping
from typing import Any, ClassVar

from dsmnet_ros.errors import ConfigError


def leaf(default: Any, help: str, *, lo: float | None = None, hi: float | None = None,
         gt: float | None = None, choices: tuple[str, ...] | None = None, read_only: bool = False,
         finite: bool = False, zero_ok: bool = False) -> Any:
    """A config field with its description and range.

    ``lo``/``hi``: inclusive bounds; ``gt``: an exclusive lower bound; ``choices``: the admissible
    strings; ``finite``: reject +-inf; ``zero_ok``: 0 is admissible besides the range (an
    'off' or 'default' value); ``read_only``: the ROS parameter cannot change at run time.
    """
    meta = {"help": help, "lo": lo, "hi": hi, "gt": gt, "choices": choices, "read_only": read_only,
            "finite": finite, "zero_ok": zero_ok}
    return dataclasses.field(default=default, metadata=meta)


def is_leaf(f: dataclasses.Field) -> bool:
    """Whether ``f`` was made by :func:`leaf` (it has a description)."""
    return "help" in f.metadata


def leaf_fields(obj: Any) -> list[dataclasses.Field]:
    """The :func:`leaf` fields of a dataclass (instance or class), in declaration order."""
    return [f for f in dataclasses.fields(obj) if is_leaf(f)]


def coerce(value: Any, f: dataclasses.Field) -> Any:
    """A YAML/ROS/numpy value to the field's type where that loses nothing: an integer for a
    float field, numpy scalars to Python ones. Anything else is returned as is (for
    :func:`check_leaf` to reject)."""
    expected = type(f.default) if f.default is not dataclasses.MISSING else None
    if isinstance(value, bool) or expected is bool:
        return value
    if expected is float and isinstance(value, numbers.Real):
        return float(value)
    if expected is int and isinstance(value, numbers.Integral):
        return int(value)
    return value


def check_leaf(name: str, value: Any, f: dataclasses.Field) -> None:
    """Raise ConfigError naming ``name`` when ``value`` does not fit field ``f``."""
    expected = type(f.default) if f.default is not dataclasses.MISSING else None
    if expected is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    wrong_type = expected is not None and (
        not isinstance(value, expected) or (expected in (int, float) and isinstance(value, bool)))
    if wrong_type:
        raise ConfigError(f"{name}={value!r} must be of type {expected.__name__}")
    meta = f.metadata
    if meta.get("choices") and value not in meta["choices"]:
        raise ConfigError(f"{name}={value!r} must be one of {list(meta['choices'])}")
    if not isinstance(value, (int, float)) or isinstance(value, bool):
        return
    if value != value:  # NaN
        raise ConfigError(f"{name}={value!r} is not a number")
    if meta.get("finite") and not math.isfinite(value):
        raise ConfigError(f"{name}={value!r} must be finite")
    if meta.get("zero_ok") and value == 0:
        return
    either = " (or 0)" if meta.get("zero_ok") else ""
    if meta.get("gt") is not None and not value > meta["gt"]:
        raise ConfigError(f"{name}={value!r} must be > {meta['gt']}{either}")
    if meta.get("lo") is not None and value < meta["lo"]:
        raise ConfigError(f"{name}={value!r} is below its minimum {meta['lo']}{either}")
    if meta.get("hi") is not None and value > meta["hi"]:
        raise ConfigError(f"{name}={value!r} is above its maximum {meta['hi']}{either}")


def check_fields(obj: Any, prefix: str) -> None:
    """:func:`check_leaf` on every leaf of dataclass instance ``obj``, named ``<prefix>.<field>``."""
    for f in leaf_fields(obj):
        check_leaf(f"{prefix}.{f.name}", getattr(obj, f.name), f)


def describe(f: dataclasses.Field) -> str:
    """The description of a leaf: its help, and its admissible values when they are not a
    closed interval the ROS range states."""
    meta = f.metadata
    text = meta.get("help", "")
    if meta.get("choices"):
        text += f" (one of: {', '.join(meta['choices'])})"
    bounds = []
    if meta.get("gt") is not None:
        bounds.append(f"> {meta['gt']:g}")
    if meta.get("lo") is not None and (meta.get("hi") is None or meta.get("zero_ok") or meta.get("gt") is not None):
        bounds.append(f">= {meta['lo']:g}")
    if meta.get("hi") is not None and (meta.get("lo") is None or meta.get("zero_ok")):
        bounds.append(f"<= {meta['hi']:g}")
    if bounds:
        text += f" ({', '.join(bounds)}{', or 0' if meta.get('zero_ok') else ''})"
    return text


def ros_range(f: dataclasses.Field) -> tuple[float, float] | None:
    """(from, to) of the ROS parameter range of a numeric leaf: only when the admissible values
    are exactly the closed interval [lo, hi] (no exclusive bound, no extra 0), else None."""
    meta = f.metadata
    if isinstance(f.default, bool) or not isinstance(f.default, (int, float)):
        return None
    if meta.get("lo") is None or meta.get("hi") is None or meta.get("gt") is not None or meta.get("zero_ok"):
        return None
    return meta["lo"], meta["hi"]


class Options:
    """Base of an options dataclass whose fields are :func:`leaf`\\ s (a backend's options).

    ``prefix`` names the fields in errors and parameters (``backend.gicp``). :meth:`validate`
    checks every leaf, then :meth:`check`, the cross-field rules a subclass may add.
    """

    prefix: ClassVar[str] = ""

    def validate(self) -> None:
        check_fields(self, self.prefix)
        self.check()

    def check(self) -> None:
        """Rules between fields, or beyond a leaf's range (raise ConfigError); none by default."""


def build(cls: type, values: Mapping[str, Any] | None, prefix: str) -> Any:
    """An options dataclass ``cls`` from a mapping of field values (coerced; unknown keys raise
    ConfigError naming ``prefix``), validated when it has ``validate()``."""
    values = dict(values or {})
    fields = {f.name: f for f in dataclasses.fields(cls)} if dataclasses.is_dataclass(cls) else {}
    unknown = set(values) - set(fields)
    if unknown:
        raise ConfigError(f"{prefix}: unknown option(s) {sorted(unknown)}; known: {sorted(fields)}")
    options = cls(**{key: coerce(value, fields[key]) for key, value in values.items()})
    validate = getattr(options, "validate", None)
    if callable(validate):
        validate()
    return options
