"""Losses of the seed 000 camera networks, and how they are reported.

The training loss works in the head's output units (1 mm for the GRU's residual, the
normalised target for the dense net); the reported losses are in SI: squared metres per
coordinate for ``mse``, metres per frame for ``euclid``.
"""
from __future__ import annotations

import math

import numpy as np

LOSSES = ("mse", "euclid")
LOSS_UNITS = {"mse": "m2", "euclid": "m"}
EUCLID_SMOOTH = 1e-2  # output units (0.01 mm): rounds the distance's kink at zero so its gradient is defined


def frame_loss(err, kind: str = "mse", weight=None):
    """Training loss of errors ``err`` (..., 3) in output units, optionally frame-weighted (...,).

    ``mse``: the mean squared coordinate error (the paper's); ``euclid``: the mean distance
    per frame, smoothed within :data:`EUCLID_SMOOTH` of zero. Under uncertainty MSE predicts
    the mean (a 5 % chance of a 1 mm zoom step becomes a steady 0.05 mm creep), the distance
    a median-like value.

    :param err: torch tensor of errors.
    :param kind: ``mse`` or ``euclid``.
    :param weight: optional per-frame weights, same leading shape.
    """
    import torch

    if kind == "mse":
        per = torch.mean(err ** 2, -1)
    else:
        per = torch.sqrt(torch.sum(err ** 2, -1) + EUCLID_SMOOTH ** 2) - EUCLID_SMOOTH
    if weight is None:
        return torch.mean(per)
    return torch.sum(weight * per) / torch.sum(weight)


def loss_sum(err_m, kind: str = "mse") -> tuple[float, int]:
    """(sum, count) of the reported loss of errors in metres (..., 3): squared coordinates
    (m^2, per coordinate) for ``mse``, distances (m, per frame) for ``euclid``.

    :param err_m: numpy array or torch tensor (any device).
    """
    e = np.asarray(err_m.detach().double().cpu() if hasattr(err_m, "detach") else err_m, float)
    if kind == "mse":
        return float(np.sum(e ** 2)), e.size
    return float(np.sum(np.linalg.norm(e, axis=-1))), e.size // 3


def loss_mm(value: float, kind: str) -> float:
    """A validation loss in mm: the rms distance for ``mse`` (3 coordinates), the mean for ``euclid``."""
    return 1000 * math.sqrt(value * 3) if kind == "mse" else 1000 * value
