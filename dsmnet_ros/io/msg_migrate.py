"""ROS 1 -> ROS 2 message conversion onto a target typestore, on rosbags' public API only.

A ROS 1 message whose type also exists in the target store (ROS 2 Jazzy by default) is converted
to that type. When both have the same wire format (the same field types in the same order, names
aside: ``Header.seq`` is dropped by rosbags' own ``ros1_to_cdr``) the bytes are converted directly;
otherwise the message is decoded and rebuilt field by field under the target's definition
(:func:`migrate_message`), the rule ``rosbags-convert`` follows:

* a field of the same name is copied when its kind matches (a number onto a number, a string onto
  a string, a message onto a message, migrated recursively; arrays element-wise, cut or padded to
  a fixed size); of another kind it gets the target's default;
* a field only the target has takes the value of a field only the source has, of the same type,
  if there is one, else its default (zero, ``''``, an empty or zero-filled array, default messages).

Only ``Typestore.fielddefs``/``types``/``deserialize_ros1``/``ros1_to_cdr``/``serialize_cdr`` and
``rosbags.interfaces.Nodetype`` are used. This module is ROS-free.
"""
from __future__ import annotations

import copy
import functools
import keyword
from collections.abc import Callable
from typing import Any

import numpy as np
from rosbags.interfaces import Nodetype
from rosbags.typesys.store import Typestore

#: a field description of ``Typestore.fielddefs``: (Nodetype, argument)
FieldDesc = tuple[Any, Any]
#: (target field, its description, source field or None, its description or None)
MigrationPlan = list[tuple[str, FieldDesc, str | None, FieldDesc | None]]

_ARRAYS = (Nodetype.SEQUENCE, Nodetype.ARRAY)


def attribute_name(field_name: str) -> str:
    """The dataclass attribute of a message field (a Python keyword gets a trailing ``_``)."""
    return f"{field_name}_" if keyword.iskeyword(field_name) else field_name


def same_wireformat(source: Typestore, target: Typestore, src_msgtype: str, dst_msgtype: str) -> bool:
    """Whether the two types serialize alike: the same field types in the same order, recursively."""
    if src_msgtype == "std_msgs/msg/Header":
        return True  # ROS 1's seq is handled by ros1_to_cdr
    src_fields: list[tuple[str, Any]] = source.fielddefs[src_msgtype][1]
    dst_fields: list[tuple[str, Any]] = target.fielddefs[dst_msgtype][1]
    if len(src_fields) != len(dst_fields):
        return False
    for (_, src), (_, dst) in zip(src_fields, dst_fields):
        if src != dst:
            return False
        sub_src: FieldDesc = src[1][0] if src[0] in _ARRAYS else src
        sub_dst: FieldDesc = dst[1][0] if dst[0] in _ARRAYS else dst
        if sub_src[0] == Nodetype.NAME and not same_wireformat(source, target, sub_src[1], sub_dst[1]):
            return False
    return True


def default_message(typestore: Typestore, msgtype: str) -> Any:
    """A message of ``msgtype`` with every field at its default (zero, '', empty or zero-filled)."""
    values: list[Any] = []
    for _, typ in typestore.fielddefs[msgtype][1]:
        if typ[0] == Nodetype.BASE:
            values.append("" if typ[1][0] == "string" else 0)
        elif typ[0] == Nodetype.NAME:
            values.append(default_message(typestore, typ[1]))
        else:
            sub = typ[1][0]
            size = 0 if typ[0] == Nodetype.SEQUENCE else typ[1][1]
            if sub[0] == Nodetype.BASE:
                if sub[1][0] == "string":
                    values.append([""] * size)
                else:
                    values.append(np.zeros(size, dtype=np.dtype("uint8" if sub[1][0] == "char" else sub[1][0])))
            else:
                values.append([default_message(typestore, sub[1]) for _ in range(size)])
    return typestore.types[msgtype](*values)


def migration_plan(src_def: list[tuple[str, FieldDesc]], dst_def: list[tuple[str, FieldDesc]]) -> MigrationPlan:
    """For each target field, the source field it is taken from (same name, or a renamed same-type one)."""
    src_map = dict(src_def)
    dst_map = dict(dst_def)
    dst_src: dict[str, str | None] = {name: name for name in dst_map if name in src_map}
    removed = [name for name, _ in src_def if name not in dst_map]
    for dst_name in [name for name, _ in dst_def if name not in src_map]:
        for src_name in removed:
            if src_map[src_name] == dst_map[dst_name]:
                dst_src[dst_name] = src_name
                removed.remove(src_name)
                break
        else:
            dst_src[dst_name] = None
    return [(name, typ, dst_src[name], src_map.get(dst_src[name] or "")) for name, typ in dst_map.items()]


class Migrator:
    """Rebuilds messages of a source typestore as messages of a target typestore (see the module doc)."""

    def __init__(self, source: Typestore, target: Typestore) -> None:
        self.source = source
        self.target = target
        self._plans: dict[tuple[str, str], MigrationPlan] = {}
        self._defaults: dict[str, Any] = {}

    def migrate(self, src_msgtype: str, dst_msgtype: str, src_msg: Any) -> Any:
        key = (src_msgtype, dst_msgtype)
        plan = self._plans.get(key)
        if plan is None:
            plan = migration_plan(self.source.fielddefs[src_msgtype][1], self.target.fielddefs[dst_msgtype][1])
            self._plans[key] = plan
        defaults = self._defaults.get(dst_msgtype)
        if defaults is None:
            defaults = self._defaults[dst_msgtype] = default_message(self.target, dst_msgtype)
        values = [self._field(defaults, dst_field, dst_type, src_msg, src_field, src_type)
                  for dst_field, dst_type, src_field, src_type in plan]
        return self.target.types[dst_msgtype](*values)

    def _field(self, defaults: Any, dst_field: str, dst_type: FieldDesc, src_msg: Any,
               src_field: str | None, src_type: FieldDesc | None) -> Any:
        dst_name = attribute_name(dst_field)
        if src_field is None or src_type is None:
            return copy.deepcopy(getattr(defaults, dst_name))
        value = getattr(src_msg, attribute_name(src_field))
        if dst_type[0] == Nodetype.BASE:
            if src_type[0] == Nodetype.BASE and (dst_type[1][0] == "string") == (src_type[1][0] == "string"):
                return value
            return copy.deepcopy(getattr(defaults, dst_name))
        if dst_type[0] == Nodetype.NAME:
            if src_type[0] == Nodetype.NAME:
                return self.migrate(src_type[1], dst_type[1], value)
            return copy.deepcopy(getattr(defaults, dst_name))
        # a sequence or fixed-size array
        if src_type[0] not in _ARRAYS:
            return copy.deepcopy(getattr(defaults, dst_name))
        src_sub, dst_sub = src_type[1][0], dst_type[1][0]
        if src_sub[0] != dst_sub[0] or (
                dst_sub[0] == Nodetype.BASE and (src_sub[1][0] == "string") != (dst_sub[1][0] == "string")):
            return copy.deepcopy(getattr(defaults, dst_name))
        size = dst_type[1][1]
        if size and size < len(value):
            value = value[:size]
        if dst_sub[0] == Nodetype.BASE and dst_sub[1][0] != "string":
            value = value.astype("uint8" if dst_sub[1][0] == "char" else dst_sub[1][0])
        elif dst_sub[0] == Nodetype.NAME:
            value = [self.migrate(src_sub[1], dst_sub[1], item) for item in value]
        if dst_type[0] == Nodetype.ARRAY and len(value) != size:
            old_size = len(value)
            if isinstance(value, np.ndarray):
                value = np.resize(value, size)
                value[old_size:] = 0
            else:
                value = [*value, *copy.deepcopy(getattr(defaults, dst_name)[old_size:])]
        elif isinstance(value, list):
            value = value.copy()
        return value


def ros1_to_cdr_converter(source: Typestore, target: Typestore, msgtype: str) -> Callable[[bytes | memoryview], Any]:
    """A function turning ROS 1 bytes of ``msgtype`` (defined in ``source``) into little-endian CDR bytes.

    The target's definition is used when ``target`` has ``msgtype`` (converted directly when the wire
    formats match, migrated otherwise); else the source's, field for field.
    ``KeyError`` if ``source`` lacks ``msgtype``.
    """
    if msgtype not in source.fielddefs:
        raise KeyError(msgtype)
    if msgtype not in target.fielddefs:
        return functools.partial(source.ros1_to_cdr, typename=msgtype)
    if same_wireformat(source, target, msgtype, msgtype):
        return functools.partial(target.ros1_to_cdr, typename=msgtype)
    migrator = Migrator(source, target)

    def convert(rawdata: bytes | memoryview) -> Any:
        message = migrator.migrate(msgtype, msgtype, source.deserialize_ros1(rawdata, msgtype))
        return target.serialize_cdr(message, msgtype, little_endian=True)

    return convert
