"""The BLAS thread cap of the refiner's processes (dsmnet_ros.threads): numpy's OpenBLAS threads
spin on the other core after every multi-threaded call, so the entry points cap them."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from dsmnet_ros.errors import ConfigError
from dsmnet_ros.threads import blas_threads_wanted

PROBE = """
import json, sys
import numpy
from dsmnet_ros.threads import limit_blas_threads, openblas_threads
before = openblas_threads()
capped = limit_blas_threads()
import os
print(json.dumps({"before": before, "after": openblas_threads(), "capped": capped,
                  "env": os.environ.get("OPENBLAS_NUM_THREADS")}))
"""


def _probe(**env_extra: str) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")}
    env.update(env_extra)
    done = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_numpy_openblas_is_capped_at_one_thread_by_default():
    out = _probe()
    if not out["before"]:
        pytest.skip("this numpy is not built on OpenBLAS")
    assert out["capped"] == len(out["before"]) >= 1
    assert set(out["after"].values()) == {1}, out
    assert out["env"] == "1"  # for OpenBLAS libraries loaded later, and child processes


def test_blas_thread_count_is_set_by_the_environment_and_a_bad_one_is_refused(monkeypatch):
    out = _probe(DSMNET_BLAS_THREADS="2")
    if out["before"]:
        assert set(out["after"].values()) == {2}, out
    assert out["env"] == "2"
    for bad in ("0", "two", "-1"):
        monkeypatch.setenv("DSMNET_BLAS_THREADS", bad)
        with pytest.raises(ConfigError, match=f"DSMNET_BLAS_THREADS={bad!r}"):
            blas_threads_wanted()


def test_dsmnet_refuses_a_bad_blas_thread_count_in_one_line():
    env = dict(os.environ, DSMNET_BLAS_THREADS="lots")
    done = subprocess.run([sys.executable, "-m", "dsmnet_ros.tools.cli", "simulate", "--help"], env=env,
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2
    assert done.stderr.strip() == "dsmnet: error: DSMNET_BLAS_THREADS='lots' is not a positive integer"
