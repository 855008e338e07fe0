"""``dsmnet refine-bags`` and the batch engine on Ray (dsmnet_ros.eval.batch).

Real bags (simulated HPMB captures, a few frames each) written into ``tmp_path``, a real local Ray
with two workers. Checked: each bag's outputs are byte for byte those of a serial
``refine_bag`` run, a broken bag fails alone and is reported, a re-run skips the bags that are
done, a worker that dies is one failed job, and the local Ray binds nothing beyond 127.0.0.1.
"""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from ros_helpers import ros_env

from dsmnet_ros.tools.refine_bags import BagOptions, RefineBagsError, bag_stem, find_bags, settings_digest

pytest.importorskip("ray")


@pytest.fixture(scope="module")
def sim_bags(tmp_path_factory) -> Path:
    """Two small simulated captures (with /gt/odom) and one corrupt bag, in one directory."""
    from dsmnet_ros.sim.bagout import write_capture
    from dsmnet_ros.sim.capture import simulate_hpmb

    folder = tmp_path_factory.mktemp("bags")
    for seed in (1, 2):
        capture = simulate_hpmb("chair", sensor="vlp16", seed=seed, odometry="gt+drift", n_groups=2)
        write_capture(capture, folder / f"chair{seed}.mcap")
    (folder / "broken.mcap").write_bytes(b"\x89MCAP0\r\n" + os.urandom(2000))
    return folder


def _refine_bags(pattern: str, out: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "dsmnet_ros.tools.cli", "refine-bags", pattern, "--out", str(out),
                           "-q", *extra], env=ros_env(), capture_output=True, text=True, timeout=240)


def test_find_bags_takes_files_and_rosbag2_dirs_and_refuses_clashes(tmp_path: Path) -> None:
    (tmp_path / "a.mcap").write_bytes(b"")
    (tmp_path / "b.db3").write_bytes(b"")
    (tmp_path / "notes.txt").write_text("x")
    rosbag2 = tmp_path / "c"
    rosbag2.mkdir()
    (rosbag2 / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
    (rosbag2 / "c_0.mcap").write_bytes(b"")
    out = tmp_path / "out"
    (out / "a").mkdir(parents=True)
    (out / "a" / "refined.mcap").write_bytes(b"")
    bags = find_bags(str(tmp_path / "**" / "*"), exclude=out)
    assert [b.name for b in bags] == ["a.mcap", "b.db3", "c"]  # not c/c_0.mcap, nor the outputs
    assert [bag_stem(b) for b in bags] == ["a", "b", "c"]
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "a.db3").write_bytes(b"")
    with pytest.raises(RefineBagsError, match="same stem.*a:"):
        find_bags(str(tmp_path / "**" / "*.*"), exclude=out)
    with pytest.raises(RefineBagsError, match="no bag matches"):
        find_bags(str(tmp_path / "*.bag"))


def test_settings_digest_changes_with_the_settings() -> None:
    from dsmnet_ros.config import RefinerConfig, apply_flat

    base = settings_digest(RefinerConfig(), BagOptions())
    changed = RefinerConfig()
    apply_flat(changed, {"window.size": 3})
    assert settings_digest(RefinerConfig(), BagOptions()) == base
    assert settings_digest(changed, BagOptions()) != base
    assert settings_digest(RefinerConfig(), BagOptions(odom_topic="/odom")) != base


def test_batch_equals_serial_isolates_failures_and_resumes(sim_bags: Path, tmp_path: Path) -> None:
    from dsmnet_ros.tools.refine_bag import refine_bag

    out = tmp_path / "out"
    done = _refine_bags(str(sim_bags / "*.mcap"), out, "--workers", "2")
    assert done.returncode == 1, done.stderr  # one bag failed
    assert "broken: FAILED: BagError" in done.stderr
    table = done.stdout
    assert re.search(r"\| chair1 \| ok \| 10 \| 10 \| 0 \| 0\.\d{4} \|", table), table
    assert re.search(r"\| chair2 \| ok \| 10 \| 10 \| 0 \| 0\.\d{4} \|", table), table
    assert "| broken | failed: BagError: " in table
    assert "2 refined, 0 skipped (done), 1 failed; 2 workers" in table
    summary = json.loads((out / "summary.json").read_text())
    by_stem = {b["stem"]: b for b in summary["bags"]}
    assert by_stem["broken"]["status"] == "failed" and "cannot be read" in by_stem["broken"]["error"]
    assert not (out / "broken" / "done.json").exists() and not (out / "broken" / "refined.mcap").exists()

    # each bag exactly as refine-bag: the same bytes
    for stem in ("chair1", "chair2"):
        serial = tmp_path / "serial" / stem
        serial.mkdir(parents=True)
        ref = refine_bag(sim_bags / f"{stem}.mcap", serial / "refined.mcap")
        for name in ("refined.mcap", "refined_map.ply", "refined_trajectory.tum"):
            assert (out / stem / name).read_bytes() == (serial / name).read_bytes(), f"{stem}/{name} differs"
        marker = json.loads((out / stem / "done.json").read_text())
        assert marker["keyframes"] == ref.keyframes == 10 and marker["clouds"] == ref.clouds
        # ATE against /gt/odom: the simulator's gt+drift priors are off by centimetres
        assert 0.0 < marker["ate_m"] < 0.5 and marker["ate_keyframes"] == 10

    # re-run: done bags skipped (untouched), the rest refined; Ray is not even started when
    # nothing is left to do
    (sim_bags / "broken.mcap").unlink()
    kept = (out / "chair2" / "refined.mcap").stat().st_mtime_ns
    (out / "chair1" / "done.json").unlink()  # as if chair1's run was cut before its marker
    again = _refine_bags(str(sim_bags / "*.mcap"), out, "--workers", "2")
    assert again.returncode == 0, again.stderr
    assert "| chair1 | ok |" in again.stdout and "| chair2 | skipped |" in again.stdout
    assert "1 refined, 1 skipped (done), 0 failed" in again.stdout
    assert (out / "chair2" / "refined.mcap").stat().st_mtime_ns == kept
    serial1 = tmp_path / "serial" / "chair1" / "refined_trajectory.tum"
    assert (out / "chair1" / "refined_trajectory.tum").read_bytes() == serial1.read_bytes()
    third = _refine_bags(str(sim_bags / "*.mcap"), out)
    assert third.returncode == 0 and "0 refined, 2 skipped (done)" in third.stdout, third.stderr


def _crash_or_square(x: int) -> int:
    if x < 0:
        os._exit(3)  # the worker process dies, as on a segfault or the OOM killer
    if x == 0:
        raise ValueError("zero is not allowed")
    return x * x


def _listeners_of(pids: set[int]) -> list[str]:
    """Local addresses of the TCP/UDP sockets listening in processes ``pids``."""
    lines = subprocess.run(["ss", "-Hltunp"], capture_output=True, text=True, check=True).stdout.splitlines()
    found = []
    for line in lines:
        owners = {int(p) for p in re.findall(r"pid=(\d+)", line)}
        if owners & pids:
            found.append(line.split()[4])
    return found


def _descendants(root: int) -> set[int]:
    children: dict[int, set[int]] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, set()).add(int(entry.name))
    found, todo = {root}, [root]
    while todo:
        for child in children.get(todo.pop(), ()):
            if child not in found:
                found.add(child)
                todo.append(child)
    return found


def test_engine_isolates_a_dead_worker_and_stays_on_loopback() -> None:
    import ray.cloudpickle

    from dsmnet_ros.eval.batch import run_jobs

    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # workers do not see test/
    listeners: list[str] = []

    def look(outcome) -> None:
        if not listeners:
            listeners.extend(_listeners_of(_descendants(os.getpid())))

    try:
        report = run_jobs(_crash_or_square, [("a", (3,)), ("dies", (-1,)), ("raises", (0,)), ("b", (4,))],
                          workers=2, on_done=look)
    finally:
        ray.cloudpickle.unregister_pickle_by_value(sys.modules[__name__])
    outcomes = {o.key: o for o in report.outcomes}
    assert [o.key for o in report.outcomes] == ["a", "dies", "raises", "b"]
    assert outcomes["a"].ok and outcomes["a"].value == 9 and outcomes["b"].value == 16
    assert not outcomes["dies"].ok and outcomes["dies"].error.startswith("worker died")
    assert not outcomes["raises"].ok and outcomes["raises"].error == "ValueError: zero is not allowed"
    assert "ValueError" in outcomes["raises"].traceback
    assert report.workers == 2 and report.startup_s > 0
    # Ray's gRPC servers, raylet, GCS and agents: several listeners, every one on loopback
    assert len(listeners) >= 3, listeners
    assert all(re.fullmatch(r"(127\.0\.0\.1|\[::ffff:127\.0\.0\.1\]|\[::1\]):\d+", a) for a in listeners), listeners
    assert "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER" not in os.environ  # restored after the session
    assert np.isfinite(sum(o.wall_s for o in report.outcomes))


def test_benchmark_grid_on_the_engine_gives_the_serial_rows(capsys) -> None:
    import ray.cloudpickle
    import test_eval_benchmark as synthetic

    from dsmnet_ros.eval import benchmark as bench
    from dsmnet_ros.tools import cli

    config = bench.BenchmarkConfig(objects=["sphere", "ball"], seeds=[10_001], sensors=["xt32"],
                                   odometries=["icp", "kiss"], methods=["none", "mls"], vehicle=False)

    def figures(results):  # repr: NaN figures (not computed) compare equal
        return [repr({k: v for k, v in r.items() if k != "s_per_window"})
                for r in bench.rows_as_dicts(results.object_rows)]

    serial = bench.run_benchmark(config, capture_loader=synthetic._sphere_capture,
                                 odometry_runner=synthetic._noisy_odometry)
    lines: list[str] = []
    ray.cloudpickle.register_pickle_by_value(synthetic)  # workers do not see test/
    try:
        batch = bench.run_benchmark(config, log=lines.append, capture_loader=synthetic._sphere_capture,
                                    odometry_runner=synthetic._noisy_odometry, workers=2)
    finally:
        ray.cloudpickle.unregister_pickle_by_value(synthetic)
    assert len(serial.object_rows) == 8 and figures(batch) == figures(serial)
    assert {r.status for r in batch.object_rows} == {"ok", "error: odometry diverged (3 non-finite poses)"}
    assert any("batch engine: 2 captures on 2 workers" in line for line in lines), lines
    assert any(line.startswith("[benchmark] ball#10001/xt32: 6 frames") for line in lines), lines  # workers' logs
    assert cli.main(["benchmark", "--workers", "0", "--quiet"]) == 2
    assert "--workers must be >= 1, got 0" in capsys.readouterr().err
