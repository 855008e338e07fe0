"""The training loop: PCR and PCS steps alternate on the simulator's training sets.

* PCR step: a batch of registration pairs -> soft-correspondence weighted SVD ->
  L_R (Eq. 2) + beta * KL + gamma * correspondence NLL (our addition: it gives the similarity
  matrix a direct signal, which a 40-minute CPU budget needs).
* PCS step: a batch of sampling sets -> O -> L_S (Chamfer, Eq. 3, with the target->output
  half restricted to the target surface the input observed; see losses.sampling_loss). The input weights are all
  ones in half the steps (first cycle iteration) and random in [0.2, 1] otherwise, so the network
  learns to use the R*D channel without trusting it blindly.

The loop is seeded (torch, numpy), logs every step to CSV, draws the loss curves to PNG,
checkpoints (model + optimizer + RNG state) and resumes from a checkpoint.
"""
from __future__ import annotations

import csv
import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dsmnet_ros.errors import ConfigError, InputFileError
from dsmnet_ros.geometry.fps import farthest_point_sample
from dsmnet_ros.io.atomic import atomic_path
from dsmnet_ros.model.config import ModelConfig
from dsmnet_ros.model.data import RegistrationData, SamplingData, registration_batch, sampling_batch
from dsmnet_ros.model.losses import correspondence_loss, registration_loss, sampling_loss
from dsmnet_ros.model.network import DSMNet
from dsmnet_ros.model.weights import save_weights

CSV_FIELDS = ["step", "elapsed_s", "module", "loss", "l_r", "kl", "corr", "chamfer", "lr"]


@dataclass
class TrainSettings:
    steps: int = 2000
    max_minutes: float | None = None
    pcr_batch: int = 8
    pcs_batch: int = 4
    lr: float = 2e-3
    weight_decay: float = 1e-4
    beta_kl: float = 1e-3
    gamma_corr: float = 1.0
    corr_max_distance: float = 0.15
    observable_distance: float = 0.25
    seed: int = 0
    num_threads: int = 1
    checkpoint_every: int = 100
    #: stop (checkpoint and write weights) once this step is reached, keeping the schedule of
    #: ``steps``: a run can be split across sessions and resumed bit-identically
    stop_at_step: int | None = None

    def validate(self) -> TrainSettings:
        if self.steps < 1:
            raise ConfigError(f"train.steps must be >= 1, got {self.steps}")
        if self.pcr_batch < 1 or self.pcs_batch < 1:
            raise ConfigError(f"train batch sizes must be >= 1, got {self.pcr_batch}, {self.pcs_batch}")
        if not self.lr > 0:
            raise ConfigError(f"train.lr must be > 0, got {self.lr}")
        return self


def _lr_at(step: int, settings: TrainSettings) -> float:
    warmup = min(50, settings.steps // 10 + 1)
    if step < warmup:
        return settings.lr * (step + 1) / warmup
    progress = (step - warmup) / max(settings.steps - warmup, 1)
    return settings.lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(progress, 1.0))))


def pcr_step(model: DSMNet, data: RegistrationData, rng: np.random.Generator, settings: TrainSettings
             ) -> dict[str, torch.Tensor]:
    idx = rng.choice(len(data), settings.pcr_batch, replace=len(data) < settings.pcr_batch)
    src, tgt, T_gt = registration_batch(data, idx, model.config.pcr.n_points, rng)
    T_pred, sim, enc_s, enc_t = model.pcr.soft_registration(src, tgt)
    l_r = registration_loss(src.double(), T_pred.double(), T_gt).float()
    kl = 0.5 * (model.pcr.kl(enc_s) + model.pcr.kl(enc_t))
    corr = correspondence_loss(sim, src, tgt, T_gt.float(), settings.corr_max_distance)
    loss = l_r + settings.beta_kl * kl + settings.gamma_corr * corr
    return {"loss": loss, "l_r": l_r, "kl": kl, "corr": corr}


def pcs_step(model: DSMNet, data: SamplingData, rng: np.random.Generator, settings: TrainSettings
             ) -> dict[str, torch.Tensor]:
    idx = rng.choice(len(data), settings.pcs_batch, replace=len(data) < settings.pcs_batch)
    x, y, _ = sampling_batch(data, idx, rng)
    if rng.random() < 0.5:
        weights = torch.ones(x.shape[:2])
    else:
        weights = torch.from_numpy(rng.uniform(0.2, 1.0, x.shape[:2])).float()
    n_out = min(model.config.pcs.n_output, y.shape[1])
    # seeds by (compiled) unweighted FPS: the weighted torch FPS loop took a quarter of the step
    # time; the weights still reach the network through its input channel
    seed_idx = farthest_point_sample(x, n_out, start_index=int(rng.integers(x.shape[1])))
    out = model.pcs(x, weights, n_output=n_out, seed_idx=seed_idx)
    chamfer = sampling_loss(out.points, y, observed=x, observable_distance=settings.observable_distance)
    return {"loss": chamfer, "chamfer": chamfer}


def _save_checkpoint(path: Path, model: DSMNet, optimizer: torch.optim.Optimizer, step: int,
                     rng: np.random.Generator, elapsed_s: float, settings: TrainSettings,
                     init_meta: dict[str, Any] | None = None) -> None:
    state = rng.bit_generator.state
    payload = {
        "format": "dsmnet_ros.checkpoint.v1", "step": step, "elapsed_s": elapsed_s,
        "config": model.config.to_dict(), "settings": dataclasses.asdict(settings),
        "model": model.state_dict(), "optimizer": optimizer.state_dict(), "init_meta": dict(init_meta or {}),
        "torch_rng": torch.get_rng_state(),
        "numpy_rng": {"bit_generator": state["bit_generator"], "state": str(state["state"]["state"]),
                      "inc": str(state["state"]["inc"]), "has_uint32": state["has_uint32"],
                      "uinteger": state["uinteger"]},
    }
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)


def _restore_numpy_rng(saved: dict[str, Any]) -> np.random.Generator:
    rng = np.random.default_rng()
    rng.bit_generator.state = {"bit_generator": saved["bit_generator"],
                               "state": {"state": int(saved["state"]), "inc": int(saved["inc"])},
                               "has_uint32": saved["has_uint32"], "uinteger": saved["uinteger"]}
    return rng


def plot_curves(csv_path: Path, png_path: Path) -> None:
    """Loss curves (PCR total and L_R, PCS Chamfer) from the CSV log, smoothed, to a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = list(csv.DictReader(csv_path.open()))
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for ax, module, keys in ((axes[0], "pcr", ("loss", "l_r", "corr")), (axes[1], "pcs", ("chamfer",))):
        sel = [r for r in rows if r["module"] == module]
        steps = np.array([int(r["step"]) for r in sel])
        for key in keys:
            vals = np.array([float(r[key]) if r[key] else np.nan for r in sel])
            if len(vals) == 0:
                continue
            w = max(1, len(vals) // 50)
            smooth = np.convolve(vals, np.ones(w) / w, mode="valid")
            ax.plot(steps[w - 1:], smooth, label=key)
        ax.set_title(f"{module.upper()} training loss")
        ax.set_xlabel("step")
        if ax.lines:  # a very short run may have no step of one module
            ax.set_yscale("log")
            ax.legend()
    fig.tight_layout()
    with atomic_path(png_path) as tmp:
        fig.savefig(tmp, format="png", dpi=90)
    plt.close(fig)


def train(*, registration_dir: str | Path | list[str | Path], sampling_dir: str | Path, out_path: str | Path,
          log_dir: str | Path, config: ModelConfig | None = None, settings: TrainSettings | None = None,
          resume: str | Path | None = None, init: str | Path | None = None,
          extra_meta: dict[str, Any] | None = None,
          log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Train and write the weights (``out_path``) with their JSON record; return the record.

    ``registration_dir`` may list several sets; batches draw pairs uniformly from their union.
    ``init`` (a weights file) starts from those weights and their config (fine-tuning, with a
    fresh optimizer and schedule) instead of a random initialisation; ``resume`` overrides it.
    ``log_dir`` receives train_log.csv, loss_curves.png and checkpoint.pt.
    """
    settings = (settings or TrainSettings()).validate()
    torch.set_num_threads(settings.num_threads)
    log_dir = Path(log_dir)
    log_dir.mkdir(parents=True, exist_ok=True)
    reg_dirs = registration_dir if isinstance(registration_dir, list | tuple) else [registration_dir]
    reg_data = RegistrationData.concat([RegistrationData.load(d) for d in reg_dirs])
    samp_data = SamplingData.load(sampling_dir)
    for name, manifest in (("registration", reg_data.manifest), ("sampling", samp_data.manifest)):
        if manifest.get("split") not in (None, "train"):
            raise InputFileError(f"{name} set split is {manifest.get('split')!r}; training needs TRAIN_SEEDS data")
    torch.manual_seed(settings.seed)
    rng = np.random.default_rng(settings.seed)
    init_meta: dict[str, Any] = {}
    if init is not None and resume is None:
        from dsmnet_ros.model.weights import load_weights

        model, loaded_meta = load_weights(init)
        init_meta = {"init_weights": Path(init).name, "init_trained_steps": loaded_meta.get("trained_steps"),
                     "init_training_time_min": loaded_meta.get("training_time_min")}
    else:
        model = DSMNet(config)
    optimizer = torch.optim.AdamW(model.parameters(), lr=settings.lr, weight_decay=settings.weight_decay)
    start_step, elapsed_before = 0, 0.0
    csv_path = log_dir / "train_log.csv"
    ckpt_path = log_dir / "checkpoint.pt"
    if resume is not None:
        ckpt = torch.load(resume, map_location="cpu", weights_only=True)
        if ckpt.get("format") != "dsmnet_ros.checkpoint.v1":
            raise InputFileError(f"{str(resume)!r} is not a dsmnet_ros training checkpoint")
        model = DSMNet(ModelConfig.from_dict(ckpt["config"]))
        optimizer = torch.optim.AdamW(model.parameters(), lr=settings.lr, weight_decay=settings.weight_decay)
        model.load_state_dict(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])
        torch.set_rng_state(ckpt["torch_rng"])
        rng = _restore_numpy_rng(ckpt["numpy_rng"])
        start_step, elapsed_before = int(ckpt["step"]), float(ckpt["elapsed_s"])
        init_meta = dict(ckpt.get("init_meta", {}))
        # keep only the log rows the checkpoint had seen
        if csv_path.is_file():
            rows = [r for r in csv.DictReader(csv_path.open()) if int(r["step"]) < start_step]
            with csv_path.open("w", newline="") as fh:
                writer = csv.DictWriter(fh, CSV_FIELDS)
                writer.writeheader()
                writer.writerows(rows)
    if start_step == 0 or not csv_path.is_file():
        with csv_path.open("w", newline="") as fh:
            csv.DictWriter(fh, CSV_FIELDS).writeheader()
    model.train()
    t_start = time.perf_counter()
    step = start_step
    last: dict[str, dict[str, float]] = {}
    with csv_path.open("a", newline="") as fh:
        writer = csv.DictWriter(fh, CSV_FIELDS)
        while step < settings.steps:
            elapsed = elapsed_before + time.perf_counter() - t_start
            if settings.max_minutes is not None and elapsed > settings.max_minutes * 60:
                break
            if settings.stop_at_step is not None and step >= settings.stop_at_step:
                break
            lr = _lr_at(step, settings)
            for group in optimizer.param_groups:
                group["lr"] = lr
            module = "pcr" if step % 2 == 0 else "pcs"
            terms = pcr_step(model, reg_data, rng, settings) if module == "pcr" else pcs_step(model, samp_data, rng,
                                                                                              settings)
            optimizer.zero_grad(set_to_none=True)
            terms["loss"].backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
            optimizer.step()
            values = {k: float(v.detach()) for k, v in terms.items()}
            last[module] = values
            writer.writerow({"step": step, "elapsed_s": round(elapsed, 2), "module": module, "lr": f"{lr:.3g}",
                             **{k: f"{v:.6g}" for k, v in values.items()}})
            step += 1
            if step % settings.checkpoint_every == 0:
                fh.flush()
                _save_checkpoint(ckpt_path, model, optimizer, step, rng,
                                 elapsed_before + time.perf_counter() - t_start, settings, init_meta)
                if log is not None:
                    log(f"step {step}/{settings.steps} {elapsed / 60:.1f} min pcr={last.get('pcr')} "
                        f"pcs={last.get('pcs')}")
    elapsed_total = elapsed_before + time.perf_counter() - t_start
    _save_checkpoint(ckpt_path, model, optimizer, step, rng, elapsed_total, settings, init_meta)
    plot_curves(csv_path, log_dir / "loss_curves.png")
    meta = {
        "trained_steps": step, "training_time_min": round(elapsed_total / 60, 2),
        "settings": dataclasses.asdict(settings), "final_losses": last,
        "data": {"registration": reg_data.manifest, "sampling": samp_data.manifest},
        "torch": torch.__version__, **init_meta, **(extra_meta or {}),
    }
    model.eval()
    save_weights(model, out_path, meta)
    return meta
