"""Running a trained sequence model (``--model mstcn|gru``) over a trial, and one tick at a time.

:func:`run_trial` labels a whole trial at once (:func:`seqtrain.predict`). For a causal model
that is the same computation as stepping it frame by frame, which :class:`TickRunner` does:
each 30 Hz tick feeds the frame to the model's ``Streamer``
of its phase (tick t belongs to phase t mod ``downsample``) and averages the latest
probabilities of the phases that have started. Evaluation uses :func:`run_trial` for the
scores and :class:`TickRunner` for the time per tick; a test holds the two equal.
"""
from __future__ import annotations

import time
from typing import Any

import numpy as np

from surgkit.core.errors import SurgkitError
from surgkit.systems.gestures import features as G
from surgkit.systems.gestures import seqtrain as Q


def trial_input(m: Any, f, eid: str) -> np.ndarray:
    """Normalised (N, D) features of one trial for the loaded sequence model ``m``."""
    x = Q.trial_features(f, eid, m.spec, m.tip_origin)[:, m.columns]
    return Q.normalised(Q.trial_normalise(x, m.trial_norm, m.norm_prior, m.norm_prior_frames), m.spec)


def run_trial(m: Any, f, eid: str) -> np.ndarray:
    """(N, n_classes) probabilities of every frame of ``eid``."""
    return Q.predict(m.module, trial_input(m, f, eid), m.downsample, m.causal)


class TickRunner:
    """A causal sequence model fed one frame of raw feature rows at a time."""

    def __init__(self, m: Any):
        import torch

        from surgkit.systems.gestures.models import gru, mstcn

        if not m.causal:
            raise SurgkitError("an offline (acausal) model cannot run tick by tick", path=m.path, field="causal")
        self.m, self.torch = m, torch
        streamer = gru.Streamer if isinstance(m.module, gru.Model) else mstcn.Streamer
        self.streamers = [streamer(m.module) for _ in range(m.downsample)]
        self.reset()

    def reset(self) -> None:
        for s in self.streamers:
            s.reset()
        self.latest: list[np.ndarray | None] = [None] * len(self.streamers)
        self.t = 0
        self.origin: np.ndarray | None = None
        self.sums: list | None = None

    def step(self, row: np.ndarray) -> np.ndarray:
        """One raw feature row (D,) of :func:`features.raw_features` -> probabilities (n_classes,)."""
        x = np.asarray(row, dtype=np.float64).copy()
        tips = self.m.spec.tip_columns
        if self.m.tip_origin == "first":
            if self.origin is None:
                self.origin = x[tips].copy()
            x[tips] -= self.origin
        x = x[self.m.columns]
        if self.m.trial_norm == "running":  # the running mean and std of Q.trial_normalise, one frame on
            mu, sd = self.m.norm_prior
            k = self.m.norm_prior_frames
            if self.sums is None:
                self.sums = [k * mu, k * (sd * sd + mu * mu), k]
            self.sums[0] = self.sums[0] + x
            self.sums[1] = self.sums[1] + x * x
            self.sums[2] += 1
            mean = self.sums[0] / self.sums[2]
            x = (x - mean) / np.sqrt(np.maximum(self.sums[1] / self.sums[2] - mean * mean, 0.0) + 1e-12)
        xn = Q.normalised(x[None], self.m.spec)[0]
        o = self.t % len(self.streamers)
        logits = self.streamers[o].step(self.torch.from_numpy(xn))
        self.latest[o] = self.torch.softmax(logits, dim=0).numpy().astype(np.float64)
        self.t += 1
        have = [p for p in self.latest if p is not None]
        return np.mean(have, axis=0)


def tick_times(m: Any, f, eid: str, ticks: int = 300) -> np.ndarray:
    """Seconds per 30 Hz tick over the first ``ticks`` frames of ``eid``: the frame's feature row
    (from its stream values, as a live system gets them) plus the model step."""
    if not m.causal:
        return np.zeros(0)
    runner = TickRunner(m)
    window = G.OnlineWindow(m.spec)
    arrays = {k: f.stream(eid, k) for k in f.stream_names(eid)}
    n = min(ticks, f.n_frames(eid))
    out = np.zeros(n)
    for t in range(n):
        obs = {k: a[t] for k, a in arrays.items()}
        t0 = time.perf_counter()
        runner.step(window._row(obs))
        out[t] = time.perf_counter() - t0
    return out
