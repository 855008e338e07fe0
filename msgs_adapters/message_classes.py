"""Resolving message classes for both flavours: rclpy (rosidl-generated) and rosbags dataclasses.

Builders in this package take a ``msg_cls`` (the outer class the caller wants, e.g.
``nav_msgs.msg.Odometry`` or ``typestore.types['nav_msgs/msg/Odometry']``) and need the nested
classes (Header, Time, Pose, PointField, ...) of the *same* flavour. They are found as follows:

* rclpy class (it has ``get_fields_and_field_types``): ``importlib.import_module('<pkg>.msg')``
  and the class name, e.g. ``std_msgs.msg.Header``. This imports the message package only, never
  rclpy itself.
* rosbags class (it has ``__msgtype__``): ``typestore.types['<pkg>/msg/<Name>']`` when a
  ``typestore`` is passed; otherwise the module that defines ``msg_cls``, which for the built-in
  stores (``get_typestore(Stores.ROS2_JAZZY)``) also defines every class it refers to, under the
  name ``<pkg>__msg__<Name>``. Classes registered at run time may not be found that way: pass
  ``typestore=``.
* a rosbags ``Typestore`` itself (anything with a ``types`` mapping) may stand in for ``msg_cls``.

Constructors are called with keyword arguments for every field, which both flavours accept
(rosbags dataclasses have no defaults, so nothing may be left out).
"""
from __future__ import annotations

import array
import importlib
import sys
from typing import Any

import numpy as np

from msgs_adapters.errors import MessageClassError

RCLPY = "rclpy"
ROSBAGS = "rosbags"


def flavour_of(obj: Any) -> str:
    """Return ``'rclpy'`` or ``'rosbags'`` for a message class, a message instance or a typestore."""
    cls = obj if isinstance(obj, type) else type(obj)
    if hasattr(cls, "__msgtype__"):
        return ROSBAGS
    if hasattr(cls, "get_fields_and_field_types"):
        return RCLPY
    if hasattr(obj, "types") and hasattr(obj, "fielddefs"):
        return ROSBAGS
    raise MessageClassError(
        f"msg_cls={obj!r} is neither an rclpy message class, a rosbags message class nor a rosbags "
        "typestore")


def type_name_of(cls: type) -> str:
    """ROS type name ``'<pkg>/msg/<Name>'`` of a message class of either flavour."""
    msgtype = getattr(cls, "__msgtype__", None)
    if isinstance(msgtype, str):
        return msgtype
    module = getattr(cls, "__module__", "")
    if hasattr(cls, "get_fields_and_field_types") and module:
        return f"{module.split('.')[0]}/msg/{cls.__name__}"
    raise MessageClassError(f"msg_cls={cls!r} has no ROS type name (no __msgtype__, not rosidl)")


class ClassResolver:
    """Finds message classes of the same flavour as a reference class (see module docstring).

    Args:
        reference: an rclpy or rosbags message class (or instance), or a rosbags typestore.
        typestore: optional rosbags typestore; takes precedence for rosbags classes.
    """

    def __init__(self, reference: Any, typestore: Any = None) -> None:
        if reference is None and typestore is None:
            raise MessageClassError("msg_cls=None: pass a message class or typestore=")
        if reference is None:
            reference = typestore
        self.flavour = flavour_of(reference)
        self.typestore = typestore
        if self.typestore is None and not isinstance(reference, type) and hasattr(reference, "types") \
                and hasattr(reference, "fielddefs"):
            self.typestore = reference
        self.reference_cls = reference if isinstance(reference, type) else (
            None if self.typestore is reference else type(reference))

    def get(self, type_name: str) -> type:
        """Return the class for ``type_name`` ('<pkg>/msg/<Name>'), e.g. 'std_msgs/msg/Header'."""
        if self.reference_cls is not None:
            try:
                if type_name_of(self.reference_cls) == type_name:
                    return self.reference_cls
            except MessageClassError:
                pass
        pkg, _, name = type_name.partition("/msg/")
        if self.flavour == RCLPY:
            try:
                return getattr(importlib.import_module(f"{pkg}.msg"), name)
            except (ImportError, AttributeError) as err:
                raise MessageClassError(
                    f"message type {type_name!r}: cannot import {pkg}.msg.{name} ({err})") from err
        if self.typestore is not None:
            try:
                return self.typestore.types[type_name]
            except KeyError as err:
                raise MessageClassError(
                    f"message type {type_name!r} is not in typestore={self.typestore!r}") from err
        module = sys.modules.get(getattr(self.reference_cls, "__module__", ""), None)
        found = getattr(module, type_name.replace("/", "__"), None) if module else None
        if isinstance(found, type):
            return found
        raise MessageClassError(
            f"message type {type_name!r} not found beside msg_cls={self.reference_cls!r}: pass "
            "typestore=get_typestore(Stores.ROS2_JAZZY) (or the typestore that defines it)")

    def make(self, type_name: str, *, uint8_fields: dict[str, np.ndarray] | None = None,
             owned: bool = False, **fields: Any) -> Any:
        """Construct ``type_name`` with keyword ``fields`` (all of them, for rosbags).

        ``uint8_fields`` (name -> contiguous uint8 array) are byte payloads such as
        ``PointCloud2.data``, stored in the flavour's container with at most one copy: rclpy gets
        an ``array.array('B')`` filled in place after construction (its constructor and setter
        would copy again, element by element when ``ROS_PYTHON_CHECK_FIELDS`` is off); rosbags
        gets a numpy uint8 array, the given one itself when ``owned`` (made for this message)
        and a copy otherwise, so the message never aliases the caller's data.
        """
        cls = self.get(type_name)
        payloads = uint8_fields or {}
        if self.flavour == ROSBAGS:
            fields.update({name: (data if owned else data.copy()) for name, data in payloads.items()})
        try:
            msg = cls(**fields)
        except (TypeError, AssertionError) as err:
            raise MessageClassError(
                f"cannot construct {type_name} ({cls!r}) with fields {sorted(fields)}: {err}") from err
        if self.flavour == RCLPY:
            for name, data in payloads.items():
                buffer = getattr(msg, name)
                if not isinstance(buffer, array.array) or buffer.typecode != "B":
                    raise MessageClassError(
                        f"{type_name}.{name} is {type(buffer).__name__}, not array.array('B')")
                del buffer[:]
                buffer.frombytes(memoryview(data))
        return msg

    def float64_array(self, values: Any, length: int) -> np.ndarray:
        """A float64 fixed-size array (e.g. a covariance): both flavours take numpy."""
        return np.ascontiguousarray(np.asarray(values, dtype=np.float64).reshape(length))
