"""Third-party packages are used through their public API only, checked on the source with ast.

Every ``import`` in dsmnet_ros/ and msgs_adapters/ counts, at module level or inside a function:

* rosbags: only the modules and names of :data:`ROSBAGS_PUBLIC` (its documented API), whether
  imported (``from rosbags.x import Y``, ``import rosbags.x``) or reached as an attribute of an
  imported rosbags module (``rosbags.x.Y``);
* any third-party package: no module or name starting with ``_`` (``from pkg import _x``,
  ``import pkg._x``, ``pkg._x`` on an imported module), dunders (``__version__``) aside, except the
  documented :data:`WAIVED` uses.
"""
from __future__ import annotations

import ast
import sys
from pathlib import Path

from conftest import REPO

ROOTS = ("dsmnet_ros", "msgs_adapters")
FIRST_PARTY = {"dsmnet_ros", "msgs_adapters"}

#: rosbags' public modules and the names they export (None: any name not starting with '_')
ROSBAGS_PUBLIC: dict[str, set[str] | None] = {
    "rosbags.highlevel": {"AnyReader", "AnyReaderError"},
    "rosbags.rosbag2": {"Reader", "ReaderError", "Writer", "WriterError", "StoragePlugin",
                        "CompressionFormat", "CompressionMode"},
    "rosbags.typesys": {"Stores", "TypesysError", "get_typestore", "get_types_from_msg", "get_types_from_idl"},
    "rosbags.typesys.store": {"Typestore"},
    "rosbags.interfaces": None,
    "rosbags.serde": {"SerdeError"},
}

#: (file, imported module) private uses kept on purpose, each with its reason
WAIVED = {
    # Ray has no public switch for "keep a local cluster on loopback" once it is imported; the
    # environment variable set before the import covers the usual case (see eval/batch.py).
    ("dsmnet_ros/eval/batch.py", "ray._private.ray_constants"),
}


def _private(part: str) -> bool:
    return part.startswith("_") and not (part.startswith("__") and part.endswith("__"))


def _third_party(module: str) -> bool:
    top = module.split(".")[0]
    return bool(top) and top not in FIRST_PARTY and top not in sys.stdlib_module_names


def _rosbags_problem(dotted: str) -> str | None:
    """Why the rosbags module or ``module.name`` path ``dotted`` is not public API, or None."""
    if dotted == "rosbags" or any(module.startswith(dotted + ".") for module in ROSBAGS_PUBLIC):
        return None  # a package on the way to a public module
    for module in sorted(ROSBAGS_PUBLIC, key=len, reverse=True):
        if dotted == module:
            return None
        if dotted.startswith(module + "."):
            name = dotted[len(module) + 1:].split(".")[0]
            names = ROSBAGS_PUBLIC[module]
            if _private(name) or (names is not None and name not in names):
                return f"{module}.{name} is not in rosbags' public API ({module} exports {sorted(names or [])})"
            return None
    return f"{dotted} is not a public rosbags module (public: {sorted(ROSBAGS_PUBLIC)})"


def problems(source: str, filename: str) -> list[str]:
    """Non-public third-party uses in one file's source, as 'file:line: what' strings."""
    tree = ast.parse(source, filename)
    found: list[str] = []
    aliases: dict[str, str] = {}   # local name -> third-party module it is bound to

    def check(module: str, name: str | None, line: int) -> None:
        dotted = f"{module}.{name}" if name else module
        if not _third_party(module) or (filename, dotted) in WAIVED or (filename, module) in WAIVED:
            return
        if module.split(".")[0] == "rosbags":
            why = _rosbags_problem(dotted)
            if why:
                found.append(f"{filename}:{line}: {why}")
        elif any(_private(part) for part in dotted.split(".")[1:]):
            found.append(f"{filename}:{line}: {dotted} is private (a name starting with '_')")

    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                check(alias.name, None, node.lineno)
                if alias.asname:
                    aliases[alias.asname] = alias.name
                else:
                    top = alias.name.split(".")[0]
                    aliases[top] = top
        elif isinstance(node, ast.ImportFrom) and not node.level and node.module:
            for alias in node.names:
                check(node.module, alias.name, node.lineno)
    # attributes of imported third-party modules: np._x, rosbags.convert.converter.f (whole chains only)
    inner = {id(node.value) for node in ast.walk(tree) if isinstance(node, ast.Attribute)}
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and id(node) not in inner:
            parts: list[str] = []
            value: ast.expr = node
            while isinstance(value, ast.Attribute):
                parts.append(value.attr)
                value = value.value
            if isinstance(value, ast.Name) and value.id in aliases:
                module = aliases[value.id]
                check(module, ".".join(reversed(parts)), node.lineno)
    return sorted(set(found), key=lambda f: (int(f.split(":")[1]), f))


def _sources() -> list[Path]:
    return sorted(p for root in ROOTS for p in (REPO / root).rglob("*.py"))


def test_sources_are_found():
    files = {p.relative_to(REPO).as_posix() for p in _sources()}
    assert "dsmnet_ros/io/bags.py" in files and any(f.startswith("msgs_adapters/") for f in files)


def test_only_public_third_party_apis_are_used():
    found = []
    for path in _sources():
        found += problems(path.read_text(), path.relative_to(REPO).as_posix())
    assert not found, "non-public third-party API used:\n" + "\n".join(found)


def test_waivers_are_still_needed():
    """A waiver whose import is gone is removed from WAIVED, so the list never hides a new use."""
    for filename, module in WAIVED:
        source = (REPO / filename).read_text()
        assert module in source, f"{filename} no longer uses {module}: drop it from WAIVED"


def test_the_check_catches_internals():
    bad = "\n".join([
        "from rosbags.convert.converter import migrate_bytes",
        "from rosbags.rosbag2.metadata import dump_qos_v9",
        "from rosbags.rosbag2.enums import CompressionMode",
        "from rosbags.typesys import base",
        "from rosbags.rosbag2 import _private_thing",
        "import rosbags.convert",
        "import rosbags",
        "x = rosbags.convert.converter.is_same_wireformat",
        "from numpy import _core",
        "import numpy._core.multiarray",
        "import numpy as np",
        "y = np._NoValue",
    ])
    found = problems(bad, "bad.py")
    assert [f.split(":")[1] for f in found] == [str(n) for n in (1, 2, 3, 4, 5, 6, 8, 9, 10, 12)], found


def test_the_check_passes_public_uses():
    good = "\n".join([
        "from rosbags.highlevel import AnyReader",
        "from rosbags.rosbag2 import CompressionFormat, StoragePlugin, Writer",
        "from rosbags.typesys import Stores, get_types_from_msg, get_typestore",
        "from rosbags.typesys.store import Typestore",
        "from rosbags.interfaces import Connection, Nodetype, Qos",
        "import rosbags.typesys",
        "import numpy as np",
        "s = rosbags.typesys.get_typestore(rosbags.typesys.Stores.ROS2_JAZZY)",
        "v = np.__version__",
        "import os._x_is_stdlib",
        "from dsmnet_ros.io import bags",
        "from . import _local",
    ])
    assert problems(good, "good.py") == []
