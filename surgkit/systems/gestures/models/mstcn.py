"""A multi-stage temporal convolutional network for gesture segmentation (MS-TCN style).

After Farha and Gall, "MS-TCN: Multi-Stage Temporal Convolutional Network for Action
Segmentation" (CVPR 2019): each stage is a 1x1 input convolution, ``layers`` dilated
residual layers (kernel 3, dilation 1, 2, 4, ... 2^(layers-1), ReLU, 1x1, dropout, skip)
and a 1x1 classifier; every stage after the first reads the softmax of the previous
stage's output and refines it. The loss (in :mod:`surgkit.systems.gestures.seqtrain`) is
cross-entropy on every stage plus the truncated smoothing term of that paper's eq. 4.

``causal=True`` pads every dilated convolution on the left only (2d zeros), so the output
at step t reads steps <= t: the online variant, with a look-ahead of zero. Otherwise the
padding is d on each side (the offline variant, which sees the whole trial).

The network runs on kinematics downsampled by ``downsample`` (see :mod:`seqtrain`).
:class:`Streamer` runs a causal model one step at a time with a ring buffer per layer and
gives, up to float rounding, the outputs of :meth:`Model.forward` over the whole sequence.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F


@dataclass
class Config:
    """Architecture of the MS-TCN.

    :param n_features: input columns per step.
    :param n_classes: gestures.
    :param channels: feature maps of every layer (MS-TCN: 64; 32 suffices for kinematics).
    :param layers: dilated residual layers per stage (dilations 1 .. 2^(layers-1)).
    :param stages: stages, the first on the features, the others refining (MS-TCN: 4).
    :param dropout: dropout inside each residual layer (MS-TCN: 0.5).
    :param causal: left padding only (online); otherwise symmetric (offline).
    """

    n_features: int = 31
    n_classes: int = 15
    channels: int = 32
    layers: int = 10
    stages: int = 4
    dropout: float = 0.5
    causal: bool = False


class DilatedResidual(nn.Module):
    def __init__(self, dilation: int, channels: int, dropout: float, causal: bool):
        super().__init__()
        self.dilation, self.causal = dilation, causal
        self.conv = nn.Conv1d(channels, channels, 3, dilation=dilation)
        self.out = nn.Conv1d(channels, channels, 1)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        d = self.dilation
        h = F.relu(self.conv(F.pad(x, (2 * d, 0) if self.causal else (d, d))))
        y = x + self.drop(self.out(h))
        return y if mask is None else y * mask


class Stage(nn.Module):
    def __init__(self, n_in: int, cfg: Config):
        super().__init__()
        self.inp = nn.Conv1d(n_in, cfg.channels, 1)
        self.layers = nn.ModuleList([DilatedResidual(2 ** i, cfg.channels, cfg.dropout, cfg.causal)
                                     for i in range(cfg.layers)])
        self.cls = nn.Conv1d(cfg.channels, cfg.n_classes, 1)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """``mask`` (B, 1, T), 1 on real steps, zeroes every layer's output past a trial's end, so
        a padded batch gives each trial what it gets alone (the zero padding of the convolutions)."""
        h = self.inp(x) if mask is None else self.inp(x) * mask
        for layer in self.layers:
            h = layer(h, mask)
        return self.cls(h)


class Model(nn.Module):
    sequence = True  # whole trials in, one output per step (not windows)

    def __init__(self, cfg: Config):
        super().__init__()
        self.cfg = cfg
        self.stages = nn.ModuleList([Stage(cfg.n_features, cfg)]
                                    + [Stage(cfg.n_classes, cfg) for _ in range(cfg.stages - 1)])

    def forward(self, x: torch.Tensor, lengths: torch.Tensor | None = None) -> torch.Tensor:
        """(B, D, T) features -> (stages, B, n_classes, T) logits; the last stage is the prediction.
        ``lengths`` (B,): real steps of each padded trial (default: all T)."""
        mask = step_mask(lengths, x.shape[-1])
        outs = [self.stages[0](x, mask)]
        for st in self.stages[1:]:
            outs.append(st(F.softmax(outs[-1], dim=1), mask))
        return torch.stack(outs)


def step_mask(lengths: torch.Tensor | None, t: int) -> torch.Tensor | None:
    """(B, 1, T) float mask of the steps before each trial's length (None: no padding)."""
    if lengths is None:
        return None
    return (torch.arange(t, device=lengths.device)[None] < lengths[:, None]).unsqueeze(1).float()


class StageStreamer:
    """One causal :class:`Stage` one step at a time (eval mode, no grad).

    Each dilated layer keeps its last 2d+1 inputs in a ring, so a step costs the same at
    any point of a trial, however long. A slot not yet written holds zeros, which is the
    causal zero padding of :meth:`Stage.forward`.
    """

    def __init__(self, stage: Stage):
        with torch.no_grad():
            # input 1x1, then per layer (the three taps side by side, bias, 1x1, bias, d), classifier
            self.w_in, self.b_in = stage.inp.weight[:, :, 0].contiguous(), stage.inp.bias.clone()
            self.layers = [(torch.cat([L.conv.weight[:, :, j] for j in range(3)], dim=1).contiguous(),
                            L.conv.bias.clone(), L.out.weight[:, :, 0].contiguous(), L.out.bias.clone(), L.dilation)
                           for L in stage.layers]
            self.w_cls, self.b_cls = stage.cls.weight[:, :, 0].contiguous(), stage.cls.bias.clone()
        self.channels = self.w_in.shape[0]
        self.reset()

    def reset(self) -> None:
        self.rings = [torch.zeros(self.channels, 2 * d + 1) for *_, d in self.layers]

    @torch.no_grad()
    def step(self, x: torch.Tensor, t: int) -> torch.Tensor:
        """The stage's (n_classes,) logits at step ``t`` from its input ``x`` at that step."""
        h = torch.addmv(self.b_in, self.w_in, x)
        for (w3, b3, w_out, b_out, d), ring in zip(self.layers, self.rings):
            size = ring.shape[1]
            ring[:, t % size] = h
            taps = ring[:, [(t - 2 * d) % size, (t - d) % size, t % size]].T.reshape(-1)
            h = h + torch.addmv(b_out, w_out, torch.relu(torch.addmv(b3, w3, taps)))
        return torch.addmv(self.b_cls, self.w_cls, h)


class Streamer:
    """One step at a time through a causal :class:`Model`: its stages' :class:`StageStreamer`
    in a chain, each reading the softmax of the one before, as :meth:`Model.forward` does."""

    def __init__(self, model: Model):
        if not model.cfg.causal:
            raise ValueError("only a causal MS-TCN can run step by step")
        self.model = model
        self.stages = [StageStreamer(st) for st in model.stages]
        self.reset()

    def reset(self) -> None:
        self.t = 0
        for s in self.stages:
            s.reset()

    @torch.no_grad()
    def step(self, x: torch.Tensor) -> torch.Tensor:
        """(D,) features of the next step -> (n_classes,) logits of the last stage."""
        logits = refine_step(self.stages, self.stages[0].step(x, self.t), self.t)
        self.t += 1
        return logits


def refine_step(stages: list[StageStreamer], logits: torch.Tensor, t: int) -> torch.Tensor:
    """Logits of the first stage at step ``t`` through the refinement stages ``stages[1:]``."""
    for st in stages[1:]:
        logits = st.step(torch.softmax(logits, dim=0), t)
    return logits
