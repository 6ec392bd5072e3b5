"""The dense camera network of seed 000 §3.3: two tool tips at t -> ECM tip at t.

6 -> 256 -> 256 -> 256 -> 3 with ReLU on the hidden layers: 134,147 trainable
parameters, as the paper states. The input is ``[psm1_tip_m, psm2_tip_m]`` in
metres, the output the ECM tip in metres (absolute: a dense net has no ECM
history to be a residual of).

Normalisation is a fixed affine map held in buffers (``in_mean``/``in_std``,
``out_mean``/``out_std``); they are the identity unless training ran with
``--normalize``. Buffers are not parameters, so the count stays the paper's.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn


@dataclass
class Config:
    """Architecture of the dense camera network.

    :param n_inputs: features per sample (xyz of PSM1 and PSM2).
    :param hidden: units per hidden layer (paper: 256).
    :param n_hidden_layers: hidden layers (paper: 3).
    :param n_outputs: xyz of the ECM tip.
    """

    n_inputs: int = 6
    hidden: int = 256
    n_hidden_layers: int = 3
    n_outputs: int = 3


class Model(nn.Module):
    def __init__(self, cfg: Config):
        super().__init__()
        self.cfg = cfg
        layers: list[nn.Module] = []
        width = cfg.n_inputs
        for _ in range(cfg.n_hidden_layers):
            layers += [nn.Linear(width, cfg.hidden), nn.ReLU()]
            width = cfg.hidden
        layers.append(nn.Linear(width, cfg.n_outputs))
        self.net = nn.Sequential(*layers)
        self.register_buffer("in_mean", torch.zeros(cfg.n_inputs))
        self.register_buffer("in_std", torch.ones(cfg.n_inputs))
        self.register_buffer("out_mean", torch.zeros(cfg.n_outputs))
        self.register_buffer("out_std", torch.ones(cfg.n_outputs))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 6) tool tips in m -> (B, 3) ECM tip in m."""
        return self.net((x - self.in_mean) / self.in_std) * self.out_std + self.out_mean

    def raw(self, x: torch.Tensor) -> torch.Tensor:
        """The network's output in its training units (what the MSE loss sees)."""
        return self.net((x - self.in_mean) / self.in_std)

    def target_units(self, y: torch.Tensor) -> torch.Tensor:
        return (y - self.out_mean) / self.out_std
