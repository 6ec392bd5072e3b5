"""Softmax regression over a window of per-arm gesture features (one ``nn.Linear``).

With the default window of one frame this is a per-frame linear classifier: the logits are an
affine function of the frame's standardised features, and the softmax of those logits is the
class distribution. A longer window is flattened, so the model stays linear in its inputs.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn


@dataclass
class Config:
    """Shape of the linear gesture classifier.

    :param n_features: feature columns per frame (17 per GRACE arm, 16 per JIGSAWS arm).
    :param n_classes: gestures this model separates.
    :param window: frames per input (1: per-frame).
    """

    n_features: int = 17
    n_classes: int = 3
    window: int = 1


class Model(nn.Module):
    """``(B, window, n_features)`` windows -> ``(B, n_classes)`` logits."""

    def __init__(self, cfg: Config):
        super().__init__()
        self.cfg = cfg
        self.fc = nn.Linear(cfg.window * cfg.n_features, cfg.n_classes)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc(x.reshape(len(x), -1))
