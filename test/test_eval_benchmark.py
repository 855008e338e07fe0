"""Benchmark engine: runs methods through the real RefinerCore, scores them, writes the tables."""
from __future__ import annotations

import json

import numpy as np
import pytest

from dsmnet_ros.errors import DsmnetError
from dsmnet_ros.eval import benchmark as bench
from dsmnet_ros.eval.results_doc import read_section, update_section
from dsmnet_ros.geometry.se3 import exp_se3, invert, transform_points


def _sphere_capture(object_name: str, seed: int, sensor: str, n_groups: int):
    """A small synthetic capture: a noisy 0.5 m sphere seen from 6 poses."""
    rng = np.random.default_rng(seed)
    K = 6
    T_gt = np.stack([exp_se3([0, 0, 0.2 * k, 0.02 * k, 0, 0]) for k in range(K)])
    gt = rng.normal(size=(20000, 3))
    gt = 0.5 * gt / np.linalg.norm(gt, axis=1, keepdims=True)
    clouds = []
    for T in T_gt:
        d = rng.normal(size=(1500, 3))
        world = d / np.linalg.norm(d, axis=1, keepdims=True) * (0.5 + rng.normal(scale=0.01, size=(1500, 1)))
        clouds.append(transform_points(invert(T), world).astype(np.float32))
    return bench.EvalCapture(f"{object_name}#{seed}/{sensor}",
                             1_000_000_000 + np.arange(K, dtype=np.int64) * 100_000_000, clouds, T_gt.copy(), T_gt,
                             gt.astype(np.float32))


def _noisy_odometry(capture: bench.EvalCapture, odometry: str) -> np.ndarray:
    """Ground truth perturbed by a seeded 3 mrad / 1 cm error per frame ('diverge': NaNs)."""
    rng = np.random.default_rng(7)
    T = np.stack([exp_se3(np.concatenate([rng.normal(scale=0.003, size=3), rng.normal(scale=0.01, size=3)])) @ T
                  for T in capture.T_world_sensor_gt])
    T[0] = capture.T_world_sensor_gt[0]
    if odometry == "kiss":
        T[3:] = np.nan
    return T


def test_run_benchmark_scores_every_method_and_writes_tables(tmp_path):
    config = bench.BenchmarkConfig(objects=["sphere"], seeds=[10_000], sensors=["vlp16"], odometries=["gicp"],
                                   methods=["none", "mls", "balm", "dsmnet"], vehicle=False)
    config.pipeline.map.voxel_size_m = 0.004
    results = bench.run_benchmark(config, capture_loader=_sphere_capture, odometry_runner=_noisy_odometry)
    rows = {r.method: r for r in results.object_rows}
    assert set(rows) == {"none", "mls", "balm", "dsmnet"}
    for method in ("none", "mls", "balm"):
        row = rows[method]
        assert row.status == "ok"
        assert 0.0 < row.fscore <= 1.0 and row.cd_l1_mm > 0 and row.n_windows >= 1
    # poses unchanged by passthrough and MLS: their pose errors equal the odometry's
    assert rows["none"].E_t_mm == pytest.approx(rows["mls"].E_t_mm)
    assert rows["none"].E_t_mm > 1.0
    # MLS smooths 1 cm noise on a sphere: a closer surface than the raw map
    assert rows["mls"].cd_l1_mm < rows["none"].cd_l1_mm
    # whether the dsmnet backend is built here or not, the row says so
    if "dsmnet" in results.pending:
        assert rows["dsmnet"].status == "pending" and np.isnan(rows["dsmnet"].fscore)
    md = bench.results_markdown(results, "dsmnet benchmark --test", "chart.png")
    assert "| vlp16 | gicp | mls |" in md and "dsmnet benchmark --test" in md
    checks = bench.claim_check(bench.summarize(results.object_rows))
    assert len(checks) == 1 and checks[0]["best_classical"] in bench.CLASSICAL
    chart = tmp_path / "chart.png"
    bench.plot_fscore_bars(results, chart)
    assert chart.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    json.dumps(bench.rows_as_dicts(results.object_rows), default=float)


def test_diverged_odometry_is_reported_not_scored():
    config = bench.BenchmarkConfig(objects=["sphere"], seeds=[10_000], sensors=["vlp16"], odometries=["gicp", "kiss"],
                                   methods=["none", "mls"], vehicle=False)
    results = bench.run_benchmark(config, capture_loader=_sphere_capture, odometry_runner=_noisy_odometry)
    by_key = {(r.odometry, r.method): r for r in results.object_rows}
    assert by_key[("gicp", "none")].status == "ok"
    assert by_key[("kiss", "none")].status.startswith("error: odometry diverged")
    assert np.isnan(by_key[("kiss", "mls")].fscore)
    md = bench.results_markdown(results, "cmd")
    assert "| vlp16 | kiss | none | failed |" in md and "odometry diverged" in md


def test_claim_check_verdicts():
    def stats(f):
        return {"fscore": f, "n": 1.0}

    summary = {("vlp16", "icp", "none"): stats(0.1), ("vlp16", "icp", "mls"): stats(0.2),
               ("vlp16", "icp", "balm"): stats(0.15), ("vlp16", "icp", "dsmnet"): stats(0.45),
               ("xt32", "icp", "none"): stats(0.2), ("xt32", "icp", "dsmnet"): stats(0.41)}
    checks = {(c["sensor"], c["odometry"]): c for c in bench.claim_check(summary)}
    # 0.45 >= 2 x 0.2 but < 0.5 absolute on VLP-16
    assert checks[("vlp16", "icp")]["verdict"] == "NOT met"
    assert checks[("vlp16", "icp")]["best_classical"] == "mls"
    assert checks[("xt32", "icp")]["verdict"] == "met"
    summary[("vlp16", "icp", "dsmnet")] = stats(float("nan"))
    assert bench.claim_check(summary)[0]["verdict"].startswith("pending")


def test_results_sections_are_replaced_in_place(tmp_path):
    doc = tmp_path / "RESULTS.md"
    update_section(doc, "benchmark", "first")
    update_section(doc, "demo", "demo table")
    text = doc.read_text() + "\nhand-written note\n"
    doc.write_text(text)
    update_section(doc, "benchmark", "second")
    assert read_section(doc, "benchmark") == "second"
    assert read_section(doc, "demo") == "demo table"
    assert "hand-written note" in doc.read_text() and "first" not in doc.read_text()


@pytest.mark.parametrize("change", [{"methods": ["nope"]}, {"sensors": ["hdl128"]}, {"odometries": ["loam"]},
                                    {"seeds": [3]}])
def test_bad_config_is_rejected(change):
    config = bench.BenchmarkConfig(**change)
    with pytest.raises(DsmnetError):
        config.validate()


def test_cli_quick_preset_end_to_end_on_the_simulator(tmp_path):
    """``dsmnet benchmark --preset quick`` on real simulated captures and odometry."""
    import subprocess
    import sys

    results = tmp_path / "RESULTS.md"
    proc = subprocess.run(
        [sys.executable, "-m", "dsmnet_ros.tools.cli", "benchmark", "--quick", "--methods", "none", "balm",
         "--results", str(results), "--json", str(tmp_path / "benchmark_results.json"), "--quiet"],
        capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    text = results.read_text()
    assert "<!-- benchmark:begin -->" in text and "| vlp16 | gicp | none |" in text
    assert "## Vehicle-scale" in text and "| hdl64 | gicp | balm |" in text
    assert (tmp_path / "benchmark_fscore.png").read_bytes()[:4] == b"\x89PNG"
    raw = json.loads((tmp_path / "benchmark_results.json").read_text())
    rows = {r["method"]: r for r in raw["object_rows"]}
    assert rows["none"]["status"] == "ok" and 0.0 < rows["none"]["fscore"] <= 1.0
    assert rows["none"]["n_windows"] >= 3
    vehicle = {r["method"]: r for r in raw["vehicle_rows"]}
    assert vehicle["none"]["status"] == "ok" and np.isfinite(vehicle["none"]["ate_m"])
    assert 0.0 < vehicle["none"]["fscore_fixed"] <= vehicle["none"]["fscore"] + 1e-9  # 10 cm < 1% of a street


def test_cli_rejects_a_training_seed(tmp_path):
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-m", "dsmnet_ros.tools.cli", "benchmark", "--seeds", "5",
                           "--results", str(tmp_path / "R.md")], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "seed=5 is not a held-out seed" in proc.stderr


def test_benchmark_is_reproducible_apart_from_times():
    config = bench.BenchmarkConfig(objects=["sphere"], seeds=[10_001], sensors=["xt32"], odometries=["icp"],
                                   methods=["none", "mls", "balm"], vehicle=False)

    def figures(results):
        return [{k: v for k, v in r.items() if k != "s_per_window"} for r in bench.rows_as_dicts(results.object_rows)]

    first = bench.run_benchmark(config, capture_loader=_sphere_capture, odometry_runner=_noisy_odometry)
    second = bench.run_benchmark(config, capture_loader=_sphere_capture, odometry_runner=_noisy_odometry)
    assert figures(first) == figures(second)


def test_backend_overrides_reach_both_scales():
    config = bench.BenchmarkConfig(backend_overrides={"mls": {"search_radius": 0.123}})
    assert config.options("object")["mls"]["search_radius"] == 0.123
    assert config.options("vehicle")["mls"]["search_radius"] == 0.123
    assert config.options("object")["balm"] == bench.OBJECT_OPTIONS["balm"]
    assert bench.OBJECT_OPTIONS["mls"]["search_radius"] != 0.123  # the module defaults are untouched
