"""GRACE's per-arm gesture classifier (seed 001 §II-A.2, Fig. 1(b)).

Two stacked LSTMs (128 then 64 units) read a k x D window; each is followed by
dropout (0.2, 0.3) and batch normalisation (Keras momentum 0.99, i.e. torch
momentum 0.01); a dense layer gives one logit per gesture (softmax at inference).
The paper's L1 kernel regulariser (0.001) is applied to the LSTM input kernels,
as Keras' ``kernel_regularizer`` does (the recurrent kernels are not penalised);
see :meth:`Model.l1_penalty`.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn


@dataclass
class Config:
    """Architecture of the gesture LSTM.

    :param n_features: columns per time step (17 per GRACE arm, 31 for JIGSAWS both arms).
    :param n_classes: gestures this model separates.
    :param hidden1: units of the first LSTM (paper: 128).
    :param hidden2: units of the second LSTM (paper: 64).
    :param dropout1: dropout after the first LSTM (paper: 0.2).
    :param dropout2: dropout after the second LSTM (paper: 0.3).
    :param l1: L1 weight on the LSTM input kernels (paper: 0.001).
    :param bn_momentum_keras: batch-norm momentum in Keras' convention (paper: 0.99).
    """

    n_features: int = 17
    n_classes: int = 3
    hidden1: int = 128
    hidden2: int = 64
    dropout1: float = 0.2
    dropout2: float = 0.3
    l1: float = 0.001
    bn_momentum_keras: float = 0.99


class Model(nn.Module):
    def __init__(self, cfg: Config):
        super().__init__()
        self.cfg = cfg
        self.lstm1 = nn.LSTM(cfg.n_features, cfg.hidden1, batch_first=True)
        self.drop1 = nn.Dropout(cfg.dropout1)
        mom = 1.0 - cfg.bn_momentum_keras  # Keras keeps `momentum` of the old average
        self.bn1 = nn.BatchNorm1d(cfg.hidden1, momentum=mom, eps=1e-3)
        self.lstm2 = nn.LSTM(cfg.hidden1, cfg.hidden2, batch_first=True)
        self.drop2 = nn.Dropout(cfg.dropout2)
        self.bn2 = nn.BatchNorm1d(cfg.hidden2, momentum=mom, eps=1e-3)
        self.fc = nn.Linear(cfg.hidden2, cfg.n_classes)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, k, D) windows -> (B, n_classes) logits."""
        h, _ = self.lstm1(x)
        h = self.drop1(h)
        # batch norm over the feature axis of every time step
        h = self.bn1(h.transpose(1, 2)).transpose(1, 2)
        h, _ = self.lstm2(h)
        h = self.drop2(h[:, -1])  # the second LSTM returns its last state only
        h = self.bn2(h)
        return self.fc(h)

    def l1_penalty(self) -> torch.Tensor:
        return self.cfg.l1 * (self.lstm1.weight_ih_l0.abs().sum() + self.lstm2.weight_ih_l0.abs().sum())
