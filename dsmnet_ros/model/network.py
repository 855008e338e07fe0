"""The DSMNet network: one PCR and one PCS module (weights shared across cycle iterations)."""
from __future__ import annotations

from torch import nn

from dsmnet_ros.model.config import ModelConfig
from dsmnet_ros.model.pcr import PCRNet
from dsmnet_ros.model.pcs import PCSNet


class DSMNet(nn.Module):
    def __init__(self, config: ModelConfig | None = None) -> None:
        super().__init__()
        self.config = (config or ModelConfig()).validate()
        self.pcr = PCRNet(self.config.pcr)
        self.pcs = PCSNet(self.config.pcs)

    def n_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())
