"""The batch engine: independent jobs (one bag, one benchmark capture) on Ray workers.

``dsmnet refine-bags`` and ``dsmnet benchmark --workers N`` run on it. Each job is a call
``fn(*args)`` of a module-level function, run in a Ray worker process (``num_cpus=1`` each, so
Ray sets ``OMP_NUM_THREADS=1`` there); what the call returns, or the exception it raised, comes
back as a :class:`JobOutcome`. One job's failure -- an exception, or its worker dying (a
segfault, the OOM killer) -- is that job's outcome and never stops the others.

Ray itself: local by default (``ray.init`` with ``workers`` CPUs, a small object store, no
dashboard, no usage statistics, the node's address 127.0.0.1), or an existing cluster with
``address`` ('auto', 'HOST:PORT', 'ray://HOST:10001'); there ``workers`` caps the jobs in
flight. Every node of a cluster needs dsmnet_ros installed, and paths that all of them see.
"""
from __future__ import annotations

import contextlib
import logging
import os
import time
import traceback
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

from dsmnet_ros.errors import DsmnetError

#: object store of a local Ray: jobs pass paths and small summaries, never clouds (Ray's minimum
#: is 75 MiB; its default, 30% of RAM, would take GiBs from a 2-core machine's other users)
OBJECT_STORE_BYTES = 96 * 1024 * 1024
_RAY_CLUSTER_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"


class BatchError(DsmnetError):
    """The batch engine cannot run as asked (Ray missing, a bad worker count or address)."""


@dataclass
class JobOutcome:
    """What one job did. ``wall_s``: seconds ``fn`` ran in its worker (0 when the worker died)."""

    key: str
    ok: bool
    value: Any = None
    error: str = ""          # one line, ``ExceptionType: message``
    traceback: str = ""
    wall_s: float = 0.0


@dataclass
class BatchReport:
    """Every job's outcome, in the order the jobs were given, and the engine's own times."""

    outcomes: list[JobOutcome] = field(default_factory=list)
    workers: int = 0
    startup_s: float = 0.0   # ray.init (0 when Ray was already initialised)
    wall_s: float = 0.0      # first submission to last result, start-up excluded

    @property
    def failed(self) -> list[JobOutcome]:
        return [o for o in self.outcomes if not o.ok]


def _run_job(fn: Callable[..., Any], key: str, args: tuple[Any, ...]) -> JobOutcome:
    """In the worker: call ``fn(*args)`` and catch whatever it raises."""
    started = time.perf_counter()
    try:
        value = fn(*args)
    except BaseException as err:  # noqa: BLE001 - a job's failure is its outcome, whatever it is
        return JobOutcome(key, False, error=f"{type(err).__name__}: {' '.join(str(err).split())}",
                          traceback=traceback.format_exc(), wall_s=time.perf_counter() - started)
    return JobOutcome(key, True, value=value, wall_s=time.perf_counter() - started)


def _import_ray() -> Any:
    try:
        import ray
    except ImportError as err:
        raise BatchError("the batch engine needs the 'ray' package: pip install ray") from err
    return ray


@contextlib.contextmanager
def ray_session(workers: int, address: str | None = None) -> Iterator[tuple[Any, int, float]]:
    """Ray, started here (and shut down after) unless it already runs in this process.

    Yields ``(ray, workers, startup_s)``; ``workers`` is resolved against the cluster's CPUs
    when ``address`` joins one (``0``: all of them).
    """
    if workers < 0:
        raise BatchError(f"--workers must be >= 1, got {workers}")
    # never phone home (Ray reports usage statistics over the internet unless told not to)
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    previous_cluster_env = os.environ.get(_RAY_CLUSTER_ENV)
    if not address:
        # a local Ray stays on 127.0.0.1: with "clusters" enabled (Linux's default) Ray turns the
        # node address 127.0.0.1 into this host's external address (found by routing towards
        # 8.8.8.8) and binds its gRPC servers and agents there; disabled, it keeps loopback.
        # Read at import by Ray and inherited by its processes, hence the environment as well.
        os.environ[_RAY_CLUSTER_ENV] = "0"
    ray = _import_ray()
    if not address:
        import ray._private.ray_constants as ray_constants

        ray_constants.ENABLE_RAY_CLUSTER = False  # in case ray was imported before
    started_here = not ray.is_initialized()
    t0 = time.perf_counter()
    if started_here:
        common = {"include_dashboard": False, "log_to_driver": False, "configure_logging": True,
                  "logging_level": logging.ERROR}
        try:
            if address:
                ray.init(address=address, **common)
            else:
                ray.init(num_cpus=max(1, workers or os.cpu_count() or 1), object_store_memory=OBJECT_STORE_BYTES,
                         _node_ip_address="127.0.0.1", **common)
        except (ConnectionError, RuntimeError, ValueError) as err:
            where = f"the Ray cluster at {address!r}" if address else "a local Ray"
            raise BatchError(f"cannot start {where}: {' '.join(str(err).split())}") from err
    startup_s = time.perf_counter() - t0
    if not workers:
        workers = max(1, int(ray.cluster_resources().get("CPU", 1)))
    try:
        yield ray, workers, startup_s
    finally:
        if started_here:
            ray.shutdown()
        if previous_cluster_env is None:
            os.environ.pop(_RAY_CLUSTER_ENV, None)
        else:
            os.environ[_RAY_CLUSTER_ENV] = previous_cluster_env


def run_jobs(fn: Callable[..., Any], jobs: Sequence[tuple[str, tuple[Any, ...]]], *, workers: int,
             address: str | None = None, on_done: Callable[[JobOutcome], None] | None = None) -> BatchReport:
    """Run ``fn(*args)`` for every ``(key, args)`` of ``jobs`` on Ray, at most ``workers`` at once.

    ``fn`` must be a module-level function (workers import it by name). ``on_done`` is called in
    this process for each outcome as it arrives (progress bars, logs). Returns the outcomes in
    the order of ``jobs``.
    """
    report = BatchReport()
    if not jobs:
        return report
    with ray_session(workers, address) as (ray, workers, startup_s):
        report.workers, report.startup_s = workers, startup_s
        remote = ray.remote(num_cpus=1, max_retries=0)(_run_job)
        t0 = time.perf_counter()
        results: dict[int, JobOutcome] = {}
        in_flight: dict[Any, int] = {}
        queue = list(enumerate(jobs))
        queue.reverse()
        while queue or in_flight:
            while queue and len(in_flight) < workers:
                index, (key, args) = queue.pop()
                in_flight[remote.remote(fn, key, tuple(args))] = index
            ready, _ = ray.wait(list(in_flight), num_returns=1)
            index = in_flight.pop(ready[0])
            try:
                outcome = ray.get(ready[0])
            except Exception as err:  # noqa: BLE001 - the worker died (crash, OOM kill): this job failed
                outcome = JobOutcome(jobs[index][0], False,
                                     error=f"worker died: {type(err).__name__}: {' '.join(str(err).split())[:300]}")
            results[index] = outcome
            if on_done is not None:
                on_done(outcome)
        report.wall_s = time.perf_counter() - t0
    report.outcomes = [results[i] for i in range(len(jobs))]
    return report
