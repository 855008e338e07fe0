"""Lint and types: ``ruff check .`` (rules in ruff.toml) and ``mypy`` (mypy.ini: geometry/ and
pipeline/, leniently) report nothing, at the versions pinned in requirements.txt. Run
``ruff check --fix .`` for the fixable findings."""
from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import REPO


def _tool(name: str) -> str:
    beside = Path(sys.executable).with_name(name)
    found = str(beside) if beside.is_file() else shutil.which(name)
    assert found, f"{name} is not installed: run make setup (requirements.txt pins it)"
    return found


def _ruff() -> str:
    return _tool("ruff")


@pytest.mark.parametrize("tool", ["ruff", "mypy"])
def test_tools_are_the_pinned_versions(tool):
    pin = re.search(rf"^{tool}==(\S+)", (REPO / "requirements.txt").read_text(), re.M)
    assert pin, f"requirements.txt must pin {tool} ({tool}==X.Y.Z): a new version brings new findings"
    version = subprocess.run([_tool(tool), "--version"], capture_output=True, text=True, check=True).stdout
    assert pin.group(1) in version.split(), (version, pin.group(1))


def test_ruff_check_is_clean():
    done = subprocess.run([_ruff(), "check", "--no-cache", "--output-format", "concise", "."], cwd=REPO,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, f"ruff check found problems:\n{done.stdout}{done.stderr}"


def test_ruff_would_catch_a_finding(tmp_path):
    """The check fails on a finding (run on a copy of the config, outside the repository)."""
    shutil.copy(REPO / "ruff.toml", tmp_path / "ruff.toml")
    (tmp_path / "bad.py").write_text("import os\n")
    done = subprocess.run([_ruff(), "check", "--no-cache", "--output-format", "concise", "."], cwd=tmp_path,
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 1 and "F401" in done.stdout, done.stdout


def test_mypy_is_clean():
    done = subprocess.run([_tool("mypy"), "--no-incremental"], cwd=REPO, capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0, f"mypy found problems:\n{done.stdout}{done.stderr}"
    assert "Success" in done.stdout
