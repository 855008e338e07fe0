"""Odometry-residual training pairs (icp / gicp / kiss on simulated captures), several registration
sets drawn as one, and fine-tuning from a weights file that survives a resume."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from dsmnet_ros.errors import ConfigError, InputFileError
from dsmnet_ros.geometry.se3 import invert, transform_points
from dsmnet_ros.model.config import tiny_config
from dsmnet_ros.model.data import RegistrationData
from dsmnet_ros.model.training import TrainSettings, train
from dsmnet_ros.model.weights import load_weights
from dsmnet_ros.sim.datasets import (
    generate_odometry_registration_set,
    generate_registration_set,
    generate_sampling_set,
)
from dsmnet_ros.sim.splits import EVAL_SEEDS

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def odometry_set(tmp_path_factory):
    out = tmp_path_factory.mktemp("odo")
    generate_odometry_registration_set(out, object_seeds=[3], street_seeds=[11], object_names=["chair"],
                                       hpmb_groups=2, street_frames=8, pairs_per_capture=3,
                                       street_pairs_per_capture=2, n_points=256, rng_seed=4)
    return out


def test_odometry_pairs_carry_the_runners_residuals(odometry_set):
    with np.load(odometry_set / "pairs.npz") as npz:
        data = {k: npz[k] for k in npz.files}
    manifest = json.loads((odometry_set / "manifest.json").read_text())
    assert manifest["split"] == "train"
    assert set(data["method"]) == {"icp", "gicp", "kiss"}
    assert set(data["scale"]) == {"object", "street"}
    assert data["source"].shape[1:] == (256, 3) and data["T_target_source"].shape[1:] == (4, 4)
    assert set(data["offset"]) <= {1, 2, 3, 4}
    # the recorded prior error is the correction's size, and it is within the divergence limits
    for T, e_r, e_t, scale in zip(data["T_target_source"], data["prior_E_R_deg"], data["prior_E_t_m"],
                                  data["scale"]):
        angle = np.degrees(np.arccos(np.clip((np.trace(T[:3, :3]) - 1) / 2, -1, 1)))
        assert angle == pytest.approx(e_r, abs=1e-6)
        assert e_r <= 15.0 and e_t <= (0.3 if scale == "object" else 2.0)
    assert manifest["residuals"]["object/kiss"]["pairs"] == int(np.sum((data["method"] == "kiss")
                                                                       & (data["scale"] == "object")))
    assert manifest["counts"]["pairs"] == len(data["source"])


def test_odometry_pairs_align_under_the_correction():
    """On a synthetic capture (every frame sees the same world points, odometry poses off the truth),
    moving each pair's source by its T_target_source lands it exactly on its target."""
    from types import SimpleNamespace

    from scipy.spatial import cKDTree
    from scipy.spatial.transform import Rotation

    from dsmnet_ros.geometry.se3 import make_T
    from dsmnet_ros.sim.datasets import _odometry_pairs_of_capture

    rng = np.random.default_rng(0)
    world = rng.uniform(-1, 1, (200, 3)) + [0.0, 0.0, 1.0]
    gt = np.stack([make_T(Rotation.from_euler("z", 5 * k, degrees=True).as_matrix(), [2.0, 0.1 * k, 1.0])
                   for k in range(6)])
    odom = np.stack([T @ make_T(Rotation.from_rotvec(rng.normal(0, 0.02, 3)).as_matrix(), rng.normal(0, 0.03, 3))
                     for T in gt])
    frames = [transform_points(invert(T), world) for T in gt]
    capture = SimpleNamespace(T_world_sensor_gt=gt, T_world_sensor_odom=odom, frames_xyz=lambda: frames)
    pairs, counts = _odometry_pairs_of_capture(capture, "icp", (1, 2), 50, 200, rng, scale="object",
                                               centre=np.array([0.0, 0.0, 1.0]), max_frame_points=None)
    assert len(pairs) == 5 + 4 and counts == {"diverged": 0, "empty": 0}
    for p in pairs:
        tree = cKDTree(p["target"])
        assert tree.query(transform_points(p["T"], p["source"]))[0].max() < 1e-9
        assert tree.query(p["source"])[0].max() > 1e-3  # the prior is off


def test_odometry_pairs_refuse_eval_seeds(tmp_path):
    with pytest.raises(ConfigError, match=r"\[10000\] are not train seeds"):
        generate_odometry_registration_set(tmp_path, object_seeds=[EVAL_SEEDS[0]], street_seeds=[])
    with pytest.raises(ConfigError, match=r"\[1\] are not eval seeds"):
        generate_odometry_registration_set(tmp_path, object_seeds=[1], street_seeds=[], split="eval")
    with pytest.raises(ConfigError, match="split="):
        generate_odometry_registration_set(tmp_path, object_seeds=[1], street_seeds=[], split="val")
    with pytest.raises(ConfigError, match="methods"):
        generate_odometry_registration_set(tmp_path, object_seeds=[1], street_seeds=[], methods=("ndt",))


def test_concat_and_fine_tune_resume(odometry_set, tmp_path):
    reg = tmp_path / "reg"
    generate_registration_set(reg, n_pairs=4, regime="small", n_points=256, rng_seed=1)
    generate_sampling_set(tmp_path / "samp", n_sets=2, n_input=512, n_target=128, rng_seed=2)
    both = RegistrationData.concat([RegistrationData.load(reg), RegistrationData.load(odometry_set)])
    assert len(both) == 4 + len(RegistrationData.load(odometry_set)) and both.manifest["split"] == "train"
    with pytest.raises(InputFileError):
        RegistrationData.concat([])

    def settings(stop=None):
        return TrainSettings(steps=6, pcr_batch=2, pcs_batch=2, lr=1e-3, seed=3, checkpoint_every=2,
                             stop_at_step=stop)

    kwargs = {"registration_dir": [reg, odometry_set], "sampling_dir": tmp_path / "samp", "config": tiny_config()}
    train(out_path=tmp_path / "init.pt", log_dir=tmp_path / "l0", settings=TrainSettings(steps=2, pcr_batch=2,
          pcs_batch=2), **kwargs)
    init, _ = load_weights(tmp_path / "init.pt")
    train(out_path=tmp_path / "a.pt", log_dir=tmp_path / "la", settings=settings(), init=tmp_path / "init.pt",
          **kwargs)
    train(out_path=tmp_path / "b.pt", log_dir=tmp_path / "lb", settings=settings(4), init=tmp_path / "init.pt",
          **kwargs)
    train(out_path=tmp_path / "b.pt", log_dir=tmp_path / "lb", settings=settings(),
          resume=tmp_path / "lb" / "checkpoint.pt", **kwargs)
    a, meta_a = load_weights(tmp_path / "a.pt")
    b, meta_b = load_weights(tmp_path / "b.pt")
    for (name, pa), (_, pb) in zip(a.state_dict().items(), b.state_dict().items()):
        assert torch.equal(pa, pb), name
    assert meta_a["init_weights"] == meta_b["init_weights"] == "init.pt"
    assert meta_b["init_trained_steps"] == 2
    record = json.loads((tmp_path / "b.json").read_text())
    assert record["data"]["registration"]["counts"]["by_part"][0] == 4
    # fine-tuning started from the init weights, not from a fresh initialisation
    fresh = train(out_path=tmp_path / "c.pt", log_dir=tmp_path / "lc", settings=settings(), **kwargs)
    assert "init_weights" not in fresh
    c, _ = load_weights(tmp_path / "c.pt")
    dist = {n: float((p - init.state_dict()[n]).abs().max()) for n, p in a.state_dict().items()}
    dist_c = {n: float((p - init.state_dict()[n]).abs().max()) for n, p in c.state_dict().items()}
    assert sum(dist.values()) < sum(dist_c.values())


def test_train_cli_arguments():
    import argparse

    from dsmnet_ros.tools import train as train_tool

    parser = argparse.ArgumentParser()
    train_tool.add_arguments(parser)
    args = parser.parse_args(["--registration", "a", "b", "--init", "w.pt", "--odometry-object-seeds", "1", "2",
                              "--odometry-street-seeds", "11", "--min-points", "32"])
    assert args.registration == ["a", "b"] and args.init == "w.pt" and args.min_points == 32
    assert args.odometry_object_seeds == [1, 2] and args.odometry_street_seeds == [11]
    defaults = parser.parse_args([])
    assert defaults.registration is None and defaults.init is None and defaults.odometry_object_seeds == []


def test_the_held_out_odometry_pairs_are_scored_per_scale_and_runner(tmp_path):
    # the held-out counterpart of the training pairs (dsmnet evaluate --regimes odometry): built
    # from EVAL_SEEDS, split 'eval', and scored per scale / runner as well as in all
    from dsmnet_ros.eval.model_eval import evaluate_registration, group_table, odometry_pair_groups
    from dsmnet_ros.model.data import RegistrationData
    from dsmnet_ros.model.inference import DSMNetInference

    out = tmp_path / "odo_eval"
    generate_odometry_registration_set(out, object_seeds=[EVAL_SEEDS[1]], street_seeds=[EVAL_SEEDS[11]],
                                       object_names=["chair"], methods=("icp",), hpmb_groups=2, street_frames=8,
                                       pairs_per_capture=2, street_pairs_per_capture=2, n_points=256,
                                       rng_seed=5, split="eval")
    data = RegistrationData.load(out)
    assert data.manifest["split"] == "eval"
    groups = odometry_pair_groups(out)
    with np.load(out / "pairs.npz") as z:
        prior = z["prior_E_R_deg"]
    summary = evaluate_registration(DSMNetInference.from_weights(None, iterations=1), data, groups=groups)
    by = summary["by_group"]
    assert set(by) == {"object/icp", "street/icp"}
    assert sum(g["identity"]["n"] for g in by.values()) == summary["identity"]["n"] == len(data)
    # identity is the runner's own prior: its error is the residual the generator recorded
    sel = groups == "object/icp"
    assert by["object/icp"]["identity"]["E_R_deg_median"] == pytest.approx(float(np.median(prior[sel])), abs=1e-6)
    table = group_table(summary)
    assert "| object/icp |" in table and "| street/icp |" in table and "dsmnet median" in table
