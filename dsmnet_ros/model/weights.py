"""Weight I/O. A weights file is a plain dict {"format", "config", "state_dict", "meta"} saved with
``torch.save`` and read back with ``torch.load(..., weights_only=True)`` (tensors and primitives
only, so loading runs no pickled code). A JSON with the same stem records data, seed and config.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import torch

from dsmnet_ros.errors import InputFileError
from dsmnet_ros.io.atomic import atomic_path, atomic_write_text
from dsmnet_ros.model.config import ModelConfig
from dsmnet_ros.model.network import DSMNet

FORMAT = "dsmnet_ros.weights.v1"
#: the weights shipped inside the package
SHIPPED_WEIGHTS = Path(__file__).resolve().parent / "weights" / "dsmnet_small.pt"


def resolve_device(device: str) -> torch.device:
    """'cpu' | 'cuda' | 'cuda:N' | 'auto' -> torch.device ('auto' picks CUDA when available)."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device == "cpu" or device.startswith("cuda"):
        if device.startswith("cuda") and not torch.cuda.is_available():
            raise InputFileError(f"device={device!r} requested but CUDA is not available")
        return torch.device(device)
    raise InputFileError(f"device must be 'cpu', 'cuda' or 'auto', got {device!r}")


def save_weights(model: DSMNet, path: str | os.PathLike[str], meta: dict[str, Any] | None = None) -> Path:
    """Write the weights (atomically) and the JSON record beside them."""
    path = Path(path)
    state = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
    payload = {"format": FORMAT, "config": model.config.to_dict(), "state_dict": state,
               "meta": json.loads(json.dumps(meta or {}))}
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)
    record = {"weights": path.name, "config": model.config.to_dict(), "n_parameters": model.n_parameters(),
              **(meta or {})}
    atomic_write_text(path.with_suffix(".json"), json.dumps(record, indent=2, sort_keys=True) + "\n")
    return path


def load_weights(path: str | os.PathLike[str] | None = None, *, device: str | torch.device = "cpu"
                 ) -> tuple[DSMNet, dict[str, Any]]:
    """Rebuild the network from a weights file (default: the shipped weights).

    Returns (model in eval mode on ``device``, meta dict).
    """
    path = Path(path) if path is not None else SHIPPED_WEIGHTS
    if not path.is_file():
        raise InputFileError(f"weights file {str(path)!r} does not exist")
    dev = device if isinstance(device, torch.device) else resolve_device(device)
    try:
        payload = torch.load(path, map_location=dev, weights_only=True)
    except Exception as err:  # torch raises several types for corrupt/unsafe files
        raise InputFileError(f"weights file {str(path)!r} could not be read: {err}") from err
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise InputFileError(f"weights file {str(path)!r} is not a {FORMAT} file")
    model = DSMNet(ModelConfig.from_dict(payload["config"]))
    model.load_state_dict(payload["state_dict"])
    return model.to(dev).eval(), dict(payload.get("meta", {}))
