"""A recurrent prediction generator with temporal-convolution refinement (MS-TCRNet style).

After Goldbraikh et al., "MS-TCRNet: Multi-Stage Temporal Convolutional Recurrent Networks
for Action Segmentation Using Sensor-Augmented Kinematics" (2022): the first stage is a
recurrent network over the whole sequence, here a GRU (``rnn_layers`` layers of ``rnn_hidden``
units, dropout between them and before the linear classifier); every later stage is an
MS-TCN refinement stage (:class:`surgkit.systems.gestures.models.mstcn.Stage`: dilated
residual layers over the softmax of the stage before). The loss is MS-TCN's, on every stage.

``causal=True``: a one-directional GRU and causal refinement stages, so the output at step t
reads steps <= t (look-ahead zero; the online variant). Otherwise the GRU is bidirectional and
the refinement symmetric (offline). :class:`Streamer` steps a causal model one frame at a time,
carrying the GRU's hidden state and the refinement stages' rings.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from surgkit.systems.gestures.models import mstcn


@dataclass
class Config:
    """Architecture of the GRU + refinement network.

    :param n_features: input columns per step.
    :param n_classes: gestures.
    :param rnn_hidden: GRU units per direction.
    :param rnn_layers: stacked GRU layers.
    :param channels: feature maps of the refinement layers.
    :param layers: dilated residual layers per refinement stage.
    :param stages: the GRU stage plus ``stages - 1`` refinement stages.
    :param dropout: between GRU layers, before the classifier and in each residual layer.
    :param causal: one-directional GRU, left-padded refinement (online); otherwise bidirectional.
    """

    n_features: int = 31
    n_classes: int = 15
    rnn_hidden: int = 64
    rnn_layers: int = 2
    channels: int = 32
    layers: int = 10
    stages: int = 4
    dropout: float = 0.5
    causal: bool = False


class Model(nn.Module):
    sequence = True  # whole trials in, one output per step (not windows)

    def __init__(self, cfg: Config):
        super().__init__()
        self.cfg = cfg
        # one single-layer GRU per layer and direction (not nn.GRU's packed bidirectional path, whose
        # backward pass is several times slower on CPU): a padded batch reverses each trial within its
        # own length, so the backward direction starts at the trial's end
        dirs = 1 if cfg.causal else 2
        sizes = [cfg.n_features] + [cfg.rnn_hidden * dirs] * (cfg.rnn_layers - 1)
        self.fwd = nn.ModuleList([nn.GRU(n, cfg.rnn_hidden, batch_first=True) for n in sizes])
        self.bwd = nn.ModuleList([] if cfg.causal else [nn.GRU(n, cfg.rnn_hidden, batch_first=True) for n in sizes])
        self.drop = nn.Dropout(cfg.dropout)
        self.head = nn.Linear(cfg.rnn_hidden * dirs, cfg.n_classes)
        rcfg = mstcn.Config(n_features=cfg.n_classes, n_classes=cfg.n_classes, channels=cfg.channels,
                            layers=cfg.layers, dropout=cfg.dropout, causal=cfg.causal)
        self.refine = nn.ModuleList([mstcn.Stage(cfg.n_classes, rcfg) for _ in range(cfg.stages - 1)])

    def forward(self, x: torch.Tensor, lengths: torch.Tensor | None = None) -> torch.Tensor:
        """(B, D, T) features -> (stages, B, n_classes, T) logits; the last stage is the prediction.
        ``lengths`` (B,): real steps of each padded trial (default: all T)."""
        h = x.transpose(1, 2)
        rev = None if self.cfg.causal else _reverse_index(lengths, h.shape[0], h.shape[1], h.device)
        for i, f in enumerate(self.fwd):
            if i:
                h = self.drop(h)
            out = f(h)[0]
            if rev is not None:
                back = self.bwd[i](_take(h, rev))[0]
                out = torch.cat([out, _take(back, rev)], dim=2)
            h = out
        mask = mstcn.step_mask(lengths, x.shape[-1])
        outs = [self.head(self.drop(h)).transpose(1, 2)]
        for st in self.refine:
            outs.append(st(torch.softmax(outs[-1], dim=1), mask))
        return torch.stack(outs)


def _reverse_index(lengths: torch.Tensor | None, b: int, t: int, device) -> torch.Tensor:
    """(B, T) step order that reverses each trial within its length and leaves its padding in place."""
    steps = torch.arange(t, device=device).expand(b, t)
    if lengths is None:
        return steps.flip(1)
    n = lengths.to(device)[:, None]
    return torch.where(steps < n, n - 1 - steps, steps)


def _take(h: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    return torch.gather(h, 1, index[:, :, None].expand(-1, -1, h.shape[2]))


class Streamer:
    """One step at a time through a causal :class:`Model` (eval mode, no grad)."""

    def __init__(self, model: Model):
        if not model.cfg.causal:
            raise ValueError("only a causal GRU model can run step by step")
        self.model = model
        self.stages = [None] + [mstcn.StageStreamer(st) for st in model.refine]
        self.reset()

    def reset(self) -> None:
        self.t = 0
        self.h: list[torch.Tensor | None] = [None] * len(self.model.fwd)
        for s in self.stages[1:]:
            s.reset()

    @torch.no_grad()
    def step(self, x: torch.Tensor) -> torch.Tensor:
        """(D,) features of the next step -> (n_classes,) logits of the last stage."""
        m = self.model
        h = x.reshape(1, 1, -1)
        for i, f in enumerate(m.fwd):
            h, self.h[i] = f(h, self.h[i])
        logits = mstcn.refine_step(self.stages, m.head(h[0, 0]), self.t)
        self.t += 1
        return logits
