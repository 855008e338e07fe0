"""ament_python packaging for dsmnet_ros.

colcon installs the console scripts into ``<prefix>/lib/dsmnet_ros`` (see setup.cfg), which is
where ``ros2 run dsmnet_ros <exe>`` looks, and the data files under ``share/dsmnet_ros``.
"""
from __future__ import annotations

from glob import glob
from pathlib import Path

from setuptools import find_packages, setup

PACKAGE = "dsmnet_ros"
HERE = Path(__file__).resolve().parent


def _files(pattern: str) -> list[str]:
    return sorted(p for p in glob(pattern, root_dir=HERE) if (HERE / p).is_file())


setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(include=[PACKAGE, f"{PACKAGE}.*", "msgs_adapters", "msgs_adapters.*"]),
    package_data={PACKAGE: ["model/weights/*.pt", "model/weights/*.json"]},
    include_package_data=True,
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", _files("config/*.yaml")),
        (f"share/{PACKAGE}/config/profiles", _files("config/profiles/*.yaml")),
        (f"share/{PACKAGE}/launch", _files("launch_scripts/*.launch.py")),
        (f"share/{PACKAGE}/launch_scripts", _files("launch_scripts/*.xml") + _files("launch_scripts/*.sh")),
    ],
    install_requires=["setuptools", "numpy>=1.24", "scipy>=1.10", "pyyaml>=6"],
    zip_safe=False,
    maintainer="dsmnet_ros developers",
    maintainer_email="dev@dsmnet-ros.invalid",
    description="Online LiDAR map refinement with DSMNet (PCR + PCS) for ROS 2 Jazzy",
    license="Apache-2.0",
    tests_require=["pytest"],
    entry_points={
        "console_scripts": [
            "refiner = dsmnet_ros.nodes.refiner:main",
            "dsmnet = dsmnet_ros.tools.cli:main",
        ],
    },
)
