"""The `dsmnet` CLI entry point and the idempotent bootstrap, run as a user would."""
from __future__ import annotations

import subprocess
from pathlib import Path

from ament_index_python.packages import get_package_prefix, get_package_share_directory

from dsmnet_ros.tools.cli import SUBCOMMANDS

REPO = Path(__file__).resolve().parents[1]


def _run(*cmd: str) -> subprocess.CompletedProcess:
    return subprocess.run(list(cmd), capture_output=True, text=True, timeout=120, cwd=REPO)


def test_dsmnet_help_lists_every_subcommand():
    exe = Path(get_package_prefix("dsmnet_ros")) / "lib" / "dsmnet_ros" / "dsmnet"
    proc = _run(str(exe), "--help")
    assert proc.returncode == 0, proc.stderr
    for name in SUBCOMMANDS:
        assert name in proc.stdout


def test_dsmnet_unknown_subcommand_is_refused_with_its_name():
    proc = _run(str(REPO / ".venv" / "bin" / "dsmnet"), "frobnicate")
    assert proc.returncode == 2
    assert "frobnicate" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_share_directory_holds_package_xml_config_and_dds_profile():
    share = Path(get_package_share_directory("dsmnet_ros"))
    assert (share / "package.xml").is_file()
    assert (share / "config" / "refiner.yaml").is_file()
    assert (share / "launch_scripts" / "fastdds_loopback.xml").is_file()


def test_second_bootstrap_run_changes_nothing():
    proc = _run("bash", str(REPO / "launch_scripts" / "bootstrap.sh"))
    assert proc.returncode == 0, proc.stderr
    assert "Python dependencies up to date" in proc.stdout
    assert "install/ up to date" in proc.stdout
