"""Declared dependencies match: every runtime requirement in requirements.txt has its package.xml
key and the other way round, and every third-party module the package imports is declared."""
from __future__ import annotations

import ast
import re
import sys
from xml.etree import ElementTree

from conftest import REPO

#: requirements that only build or test the package (no package.xml exec_depend)
BUILD_OR_TEST = {"colcon-common-extensions", "setuptools", "pytest", "hypothesis", "ruff", "mypy"}
#: the ROS interface-generation wheels build tf2_msgs at set-up (package.xml: tf2_msgs)
ROS_BUILD_WHEELS = {"ament-cmake", "ament-package", "ament-cmake-include-directories", "ament-cmake-ros",
                    "ament-cmake-gtest", "ament-cmake-gmock", "ament-cmake-pytest", "python-cmake-module",
                    "rosidl-default-generators", "rosidl-core-generators"}
#: import name -> requirement name, where they differ
IMPORT_NAMES = {"yaml": "pyyaml", "small_gicp": "small-gicp", "kiss_icp": "kiss-icp", "mcap_ros2": "mcap-ros2-support",
                "ruamel": "ruamel.yaml"}


def _requirements() -> set[str]:
    names = set()
    for line in (REPO / "requirements.txt").read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            names.add(re.split(r"[\[<>=!~ ]", line, maxsplit=1)[0].lower())
    return names


def _exec_depends() -> set[str]:
    root = ElementTree.parse(REPO / "package.xml").getroot()
    return {e.text.strip() for e in root.iter("exec_depend") if e.text}


#: requirement -> its rosdep key, where it is not python3-<name>[-pip]
ROSDEP_KEYS = {"pyyaml": "python3-yaml", "ruamel.yaml": "python3-ruamel.yaml"}


def _keys(requirement: str) -> set[str] | None:
    """The package.xml keys a requirement may be declared as (None: build or test only)."""
    if requirement in BUILD_OR_TEST:
        return None
    if requirement.startswith("ros-jazzy-"):
        ros = requirement[len("ros-jazzy-"):]
        return None if ros in ROS_BUILD_WHEELS else {ros.replace("-", "_")}
    if requirement in ROSDEP_KEYS:
        return {ROSDEP_KEYS[requirement]}
    return {f"python3-{requirement}", f"python3-{requirement}-pip"}


def test_requirements_and_package_xml_declare_the_same_runtime_dependencies():
    depends = _exec_depends()
    covered: set[str] = set()
    for requirement in sorted(_requirements()):
        keys = _keys(requirement)
        if keys is None:
            continue
        assert keys & depends, f"{requirement} (requirements.txt) is not in package.xml (as {sorted(keys)})"
        covered |= keys & depends
    python_keys = {d for d in depends if d.startswith("python3-")}
    assert python_keys <= covered, f"package.xml declares {sorted(python_keys - covered)}, not in requirements.txt"


def _third_party_imports() -> set[str]:
    stdlib = set(sys.stdlib_module_names)
    own = {"dsmnet_ros", "msgs_adapters"}
    found = set()
    for path in list((REPO / "dsmnet_ros").rglob("*.py")) + list((REPO / "msgs_adapters").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            for name in names:
                top = name.split(".")[0]
                if top not in stdlib and top not in own:
                    found.add(top)
    return found


def test_every_third_party_import_is_declared():
    requirements = _requirements()
    ros_messages = {r[len("ros-jazzy-"):].replace("-", "_") for r in requirements if r.startswith("ros-jazzy-")}
    ros_messages |= {"rclpy", "builtin_interfaces", "rosgraph_msgs", "rcl_interfaces", "tf2_msgs", "tf2_ros"}
    for top in sorted(_third_party_imports()):
        if top in ros_messages:
            continue
        requirement = IMPORT_NAMES.get(top, top.replace("_", "-"))
        assert requirement in requirements, f"module {top!r} is imported but {requirement!r} is not in requirements.txt"


def test_every_declared_ros_interface_package_is_used():
    sources = "\n".join(p.read_text() for p in list((REPO / "dsmnet_ros").rglob("*.py"))
                        + list((REPO / "msgs_adapters").rglob("*.py")) + list((REPO / "test").rglob("*.py")))
    for requirement in sorted(_requirements()):
        if requirement.startswith("ros-jazzy-") and requirement.endswith(("-msgs", "-srvs")):
            module = requirement[len("ros-jazzy-"):].replace("-", "_")
            assert re.search(rf"\b{module}\b", sources), f"{requirement} is declared but {module} is never used"


def test_constraints_pin_every_requirement_within_its_range():
    """constraints.txt (launch_scripts/freeze_constraints.py) pins each requirement, except torch
    (bootstrap.sh installs TORCH_SPEC first), at a version its requirements.txt range allows."""
    from packaging.requirements import Requirement

    def canonical(name: str) -> str:
        return re.sub(r"[-_.]+", "-", name).lower()

    pins = {}
    for line in (REPO / "constraints.txt").read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            name, sep, version = line.partition("==")
            assert sep and version, f"constraints.txt: {line!r} is not NAME==VERSION"
            pins[canonical(name)] = version
    assert "torch" not in pins, "torch is TORCH_SPEC's (bootstrap.sh), not constraints.txt's"
    for line in (REPO / "requirements.txt").read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        requirement = Requirement(line)
        name = canonical(requirement.name)
        if name == "torch":
            continue
        assert name in pins, f"{requirement.name} (requirements.txt) has no pin in constraints.txt"
        assert requirement.specifier.contains(pins[name], prereleases=True), \
            f"constraints.txt pins {name}=={pins[name]}, outside requirements.txt's {requirement}"
    bootstrap = (REPO / "launch_scripts" / "bootstrap.sh").read_text()
    assert "-c constraints.txt -r requirements.txt" in bootstrap
