"""The import rule of docs/ARCHITECTURE.md, checked on the source with ast (nothing is imported).

Every ``import`` counts, at module level or inside a function (a lazy import hides a cycle, it
does not remove it):

* no import cycles between modules of dsmnet_ros;
* the ROS-free layers (pipeline, geometry, model, eval, sim, io, odometry) import neither rclpy
  nor ROS message packages, nor dsmnet_ros.tools or dsmnet_ros.nodes;
* model never imports sim;
* rclpy (and the ROS message packages) only under dsmnet_ros/nodes/;
* no module imports another module's private (``_name``) objects.
"""
from __future__ import annotations

import ast
from pathlib import Path

from conftest import REPO

PACKAGE = REPO / "dsmnet_ros"
ROS_FREE = ("pipeline", "geometry", "model", "eval", "sim", "io", "odometry")
#: ROS client and message packages: only dsmnet_ros/nodes may import them
ROS_MODULES = {"rclpy", "sensor_msgs", "nav_msgs", "geometry_msgs", "std_msgs", "std_srvs", "diagnostic_msgs",
               "tf2_msgs", "tf2_ros", "rcl_interfaces", "rosgraph_msgs", "builtin_interfaces", "ament_index_python"}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


MODULES = {module_name(p): p for p in PACKAGE.rglob("*.py")}


def _resolve(current: str, is_package: bool, node: ast.ImportFrom) -> str:
    if not node.level:
        return node.module or ""
    base = current.split(".")
    base = base if is_package else base[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def imports_of(name: str) -> list[tuple[str, str | None, int]]:
    """(imported module, imported name or None, line) of every import statement in ``name``."""
    path = MODULES[name]
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found += [(alias.name, None, node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            module = _resolve(name, path.name == "__init__.py", node)
            for alias in node.names:
                submodule = f"{module}.{alias.name}"
                if submodule in MODULES:
                    found.append((submodule, None, node.lineno))
                else:
                    found.append((module, alias.name, node.lineno))
    return found


def internal_edges() -> dict[str, set[str]]:
    edges: dict[str, set[str]] = {name: set() for name in MODULES}
    for name in MODULES:
        for module, _, _ in imports_of(name):
            if module in MODULES and module != name and MODULES[module].name != "__init__.py":
                edges[name].add(module)
    return edges


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in sorted(edges[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(sorted(component))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return out


def test_the_scan_sees_the_whole_package():
    assert {"dsmnet_ros.pipeline.core", "dsmnet_ros.pipeline.session", "dsmnet_ros.nodes.refiner",
            "dsmnet_ros.tools.replay", "dsmnet_ros.config"} <= set(MODULES)
    edges = internal_edges()
    assert "dsmnet_ros.pipeline.session" in edges["dsmnet_ros.nodes.refiner"]
    assert "dsmnet_ros.pipeline.core" in edges["dsmnet_ros.pipeline.session"]
    # the cycle finder finds a planted cycle
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_no_import_cycles():
    found = cycles(internal_edges())
    assert not found, "import cycles (lazy imports included): " + "; ".join(" <-> ".join(c) for c in found)


def _violations(rule) -> list[str]:
    bad = []
    for name in sorted(MODULES):
        for module, _, line in imports_of(name):
            problem = rule(name, module)
            if problem:
                bad.append(f"{MODULES[name].relative_to(REPO)}:{line}: {module} ({problem})")
    return bad


def test_ros_free_layers_import_no_ros_no_tools_no_nodes():
    def rule(name: str, module: str) -> str | None:
        layer = name.split(".")[1] if name.count(".") >= 1 else ""
        if layer not in ROS_FREE:
            return None
        top = module.split(".")[0]
        if top in ROS_MODULES:
            return f"{layer}/ must not import ROS"
        if module.startswith(("dsmnet_ros.tools", "dsmnet_ros.nodes")):
            return f"{layer}/ must not import tools or nodes"
        return None

    assert not _violations(rule), "\n".join(_violations(rule))


def test_model_never_imports_sim():
    def rule(name: str, module: str) -> str | None:
        if name.startswith("dsmnet_ros.model") and module.startswith("dsmnet_ros.sim"):
            return "model/ must not import sim/"
        return None

    assert not _violations(rule), "\n".join(_violations(rule))


def test_rclpy_only_under_nodes():
    def rule(name: str, module: str) -> str | None:
        if module.split(".")[0] in ROS_MODULES - {"ament_index_python"} and not name.startswith("dsmnet_ros.nodes"):
            return "ROS client/message imports belong under dsmnet_ros/nodes/"
        return None

    assert not _violations(rule), "\n".join(_violations(rule))


def test_no_private_cross_module_imports():
    bad = []
    for name in sorted(MODULES):
        for module, imported, line in imports_of(name):
            if imported and imported.startswith("_") and not imported.startswith("__") and module != name \
                    and module.startswith(("dsmnet_ros", "msgs_adapters")):
                bad.append(f"{MODULES[name].relative_to(REPO)}:{line}: from {module} import {imported}")
    assert not bad, "private names imported across modules:\n" + "\n".join(bad)
