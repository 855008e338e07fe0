"""Lint: ``ruff check .`` (the version pinned in requirements.txt, the rules in ruff.toml)
reports nothing. Run ``ruff check --fix .`` for the fixable findings."""
from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

from conftest import REPO


def _ruff() -> str:
    beside = Path(sys.executable).with_name("ruff")
    found = str(beside) if beside.is_file() else shutil.which("ruff")
    assert found, "ruff is not installed: run make setup (requirements.txt pins it)"
    return found


def test_ruff_is_the_pinned_version():
    pin = re.search(r"^ruff==(\S+)", (REPO / "requirements.txt").read_text(), re.M)
    assert pin, "requirements.txt must pin ruff (ruff==X.Y.Z): a new ruff brings new findings"
    version = subprocess.run([_ruff(), "--version"], capture_output=True, text=True, check=True).stdout
    assert version.split()[-1] == pin.group(1), (version, pin.group(1))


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
