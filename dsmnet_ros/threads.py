"""The BLAS thread pool under numpy (and scipy), capped for the refiner's processes.

numpy's wheels bundle OpenBLAS with one thread per core. After each multi-threaded BLAS call
(``points @ R.T`` on a 20k-point cloud is one) its worker threads spin for a while before they
sleep. Measured on the street drive through :class:`~dsmnet_ros.pipeline.core.RefinerCore`
(2 cores, 60 clouds): 3.79 s wall and 5.88 s CPU with the default pool, 3.50 s wall and 3.50 s
CPU with one thread: a whole second core was burnt spinning, the core that the node's DDS
threads and the odometry stack beside it need. Nothing in the refiner multiplies matrices large
enough for BLAS threads to pay.

:func:`limit_blas_threads` caps every OpenBLAS already loaded in the process (through
``<prefix>openblas_set_num_threads<suffix>``, found in ``/proc/self/maps``) and sets
``OPENBLAS_NUM_THREADS`` for the ones loaded later and for child processes. The entry points
(``refiner``, ``dsmnet``, the benchmark scripts) call it first. ``DSMNET_BLAS_THREADS`` sets the
count (default 1); torch's own pool is set apart (``num_threads`` options).
"""
from __future__ import annotations

import ctypes
import os

from dsmnet_ros.errors import ConfigError

#: the environment variable that sets the BLAS thread count of the refiner's processes
ENV_VAR = "DSMNET_BLAS_THREADS"
_SETTERS = ("openblas_set_num_threads", "openblas_set_num_threads64_",
            "scipy_openblas_set_num_threads", "scipy_openblas_set_num_threads64_")
_GETTERS = tuple(name.replace("_set_", "_get_") for name in _SETTERS)


def blas_threads_wanted() -> int:
    """The thread count from ``DSMNET_BLAS_THREADS`` (default 1); a bad value is refused with a
    message that names it."""
    text = os.environ.get(ENV_VAR, "1").strip()
    try:
        count = int(text)
    except ValueError:
        count = 0
    if count < 1:
        raise ConfigError(f"{ENV_VAR}={text!r} is not a positive integer")
    return count


def _loaded_openblas() -> list[str]:
    try:
        with open("/proc/self/maps", encoding="utf-8", errors="replace") as maps:
            paths = {line.split()[-1] for line in maps if "openblas" in line.lower() and "/" in line}
    except OSError:  # not Linux: only the environment variable below applies
        return []
    return sorted(p for p in paths if ".so" in os.path.basename(p))


def _openblas_functions(names: tuple[str, ...]):
    """(library path, its first function of ``names``) of each OpenBLAS loaded in this process
    that has one."""
    for path in _loaded_openblas():
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        found = next((getattr(lib, name) for name in names if hasattr(lib, name)), None)
        if found is not None:
            yield path, found


def openblas_threads() -> dict[str, int]:
    """{library path: its current thread count} of the OpenBLAS libraries loaded in this process."""
    return {path: int(get()) for path, get in _openblas_functions(_GETTERS)}


def limit_blas_threads(count: int | None = None) -> int:
    """Cap the loaded OpenBLAS pools at ``count`` threads (default :func:`blas_threads_wanted`)
    and set ``OPENBLAS_NUM_THREADS`` (unless already set) for later ones and child processes.
    Returns how many loaded libraries were capped."""
    count = blas_threads_wanted() if count is None else int(count)
    os.environ.setdefault("OPENBLAS_NUM_THREADS", str(count))
    capped = 0
    for _, set_threads in _openblas_functions(_SETTERS):
        set_threads(ctypes.c_int(count))
        capped += 1
    return capped
