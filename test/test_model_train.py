"""Training on tiny simulated sets: seeded, resumable (bit-identical), logs CSV + PNG, and learns."""
from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch

from dsmnet_ros.model.config import tiny_config
from dsmnet_ros.model.data import RegistrationData, SamplingData, sampling_batch
from dsmnet_ros.model.training import TrainSettings, train
from dsmnet_ros.model.weights import load_weights
from dsmnet_ros.sim.datasets import generate_registration_set, generate_sampling_set

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def tiny_sets(tmp_path_factory):
    root = tmp_path_factory.mktemp("sets")
    generate_registration_set(root / "reg", n_pairs=8, regime="small", n_points=256, rng_seed=1)
    generate_sampling_set(root / "samp", n_sets=4, n_input=512, n_target=128, rng_seed=2)
    return root / "reg", root / "samp"


def _settings(steps: int, stop_at_step: int | None = None) -> TrainSettings:
    return TrainSettings(steps=steps, pcr_batch=2, pcs_batch=2, lr=3e-3, seed=5, num_threads=1, checkpoint_every=4,
                         stop_at_step=stop_at_step)


def test_resume_is_bit_identical_and_logs(tiny_sets, tmp_path):
    reg, samp = tiny_sets
    cfg = tiny_config()
    train(registration_dir=reg, sampling_dir=samp, out_path=tmp_path / "a.pt", log_dir=tmp_path / "a",
          config=cfg, settings=_settings(8))
    train(registration_dir=reg, sampling_dir=samp, out_path=tmp_path / "b.pt", log_dir=tmp_path / "b",
          config=cfg, settings=_settings(8, stop_at_step=4))
    train(registration_dir=reg, sampling_dir=samp, out_path=tmp_path / "b.pt", log_dir=tmp_path / "b",
          config=cfg, settings=_settings(8), resume=tmp_path / "b" / "checkpoint.pt")
    a, _ = load_weights(tmp_path / "a.pt")
    b, meta = load_weights(tmp_path / "b.pt")
    for (name, pa), (_, pb) in zip(a.state_dict().items(), b.state_dict().items()):
        assert torch.equal(pa, pb), name
    rows = list(csv.DictReader((tmp_path / "b" / "train_log.csv").open()))
    assert [int(r["step"]) for r in rows] == list(range(8))
    assert {r["module"] for r in rows} == {"pcr", "pcs"}
    assert (tmp_path / "b" / "loss_curves.png").read_bytes()[:4] == b"\x89PNG"
    record = json.loads((tmp_path / "b.json").read_text())
    assert record["settings"]["seed"] == 5 and record["trained_steps"] == 8 == meta["trained_steps"]
    assert record["data"]["registration"]["split"] == "train"


def test_pcs_training_reduces_chamfer(tiny_sets, tmp_path):
    reg, samp = tiny_sets
    data = SamplingData.load(samp)
    x, y, _ = sampling_batch(data, np.arange(len(data)), np.random.default_rng(0), augment=False)

    def chamfer_of(model):
        with torch.no_grad():
            from dsmnet_ros.model.losses import sampling_loss

            return float(sampling_loss(model.pcs(x, n_output=128).points, y))

    train(registration_dir=reg, sampling_dir=samp, out_path=tmp_path / "0.pt", log_dir=tmp_path / "l0",
          config=tiny_config(), settings=_settings(1))
    before = chamfer_of(load_weights(tmp_path / "0.pt")[0])
    train(registration_dir=reg, sampling_dir=samp, out_path=tmp_path / "1.pt", log_dir=tmp_path / "l1",
          config=tiny_config(), settings=_settings(60))
    after = chamfer_of(load_weights(tmp_path / "1.pt")[0])
    assert after < 0.93 * before  # deterministic (seeded); ~0.90 measured


def test_refuses_eval_split(tiny_sets, tmp_path):
    from dsmnet_ros.errors import InputFileError
    from dsmnet_ros.sim.splits import EVAL_SEEDS

    _, samp = tiny_sets
    generate_registration_set(tmp_path / "evalreg", n_pairs=2, n_points=64, seeds=EVAL_SEEDS)
    with pytest.raises(InputFileError, match="split"):
        train(registration_dir=tmp_path / "evalreg", sampling_dir=samp, out_path=tmp_path / "x.pt",
              log_dir=tmp_path / "x", config=tiny_config(), settings=_settings(1))
    assert RegistrationData.load(tmp_path / "evalreg").manifest["split"] == "eval"
