"""Closed-loop runs of the GRU: its own outputs become its ECM history.

In a live loop the GRU's outputs come back as inputs, so small errors feed back. Three
runs use that loop:

* :func:`self_rollout`: a segment's rows with the ECM column replaced by the model's own
  free run (no gradients), kept on a leash to the recording; DAgger batches label them.
* :func:`free_run_chunks`: closed-loop training, gradients through the model's own
  feedback within each chunk, each chunk matched to the autocamera's run from there.
* :func:`free_rollout_mm`: whole episodes run free from their first tick, scored against
  the recording (eval's ``rollout`` score, batched), for selection.
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from surgkit.systems.camera.data import CameraEpisode
from surgkit.systems.camera.losses import frame_loss, loss_sum
from surgkit.systems.camera.teacher import expert_run


def _device(model):
    return next(model.parameters()).device


def _tensor(a: np.ndarray, dev):
    import torch

    return torch.from_numpy(a.astype(np.float32)).to(dev)


def _numpy(t) -> np.ndarray:
    return t.detach().double().cpu().numpy()


def self_rollout(model, x: np.ndarray, start: int, target: np.ndarray | None = None,
                 leash_m: float = 0.005) -> np.ndarray:
    """Rows (B, S, 9) whose ECM column from row ``start`` on is the model's own previous output.

    Rows before ``start`` keep the recorded history (they warm the state up); from
    there the model runs free, as in a live loop, and its outputs become its ECM history.
    With ``target`` (the recorded ECM, (B, S, 3)) the free run is kept within
    ``leash_m`` of it, so an early, poor model visits states near the teacher's
    rather than diverging into ones no label can repair.
    """
    import torch

    x = x.copy()
    was = model.training
    model.eval()
    dev = _device(model)
    with torch.no_grad():
        xt = _tensor(x, dev)
        raw, st = model.forward_seq_raw(xt[:, :start])
        prev = x[:, start - 1, 6:9] + _numpy(raw[:, -1]) * model.cfg.out_scale_m
        for k in range(start, x.shape[1]):
            x[:, k, 6:9] = prev
            xt[:, k, 6:9] = _tensor(prev, dev)
            raw, st = model.forward_seq_raw(xt[:, k:k + 1], st)
            prev = prev + _numpy(raw[:, 0]) * model.cfg.out_scale_m
            if target is not None:
                dev_m = prev - target[:, k]
                n = np.linalg.norm(dev_m, axis=1, keepdims=True)
                prev = target[:, k] + dev_m * np.minimum(1.0, leash_m / np.maximum(n, 1e-12))
    model.train(was)
    return x


def free_run_chunks(model, opt, x: np.ndarray, ctx: np.ndarray, start: int, chunk: int,
                    keyhole: np.ndarray, target: np.ndarray | None = None, leash_m: float = 0.0,
                    weight: float = 1.0, train: bool = True, noise_m: float = 0.0,
                    rng: np.random.Generator | None = None, loss_kind: str = "mse") -> tuple[float, int]:
    """Closed-loop training on one batch of segments (``--rollout-label expert-run``).

    Rows before ``start`` warm the state up on the recorded history. From there the
    model runs free, its own output becoming its ECM history, with gradients flowing
    through that feedback within each ``chunk`` of rows. Each chunk's target is the
    autocamera's own run (:func:`~surgkit.systems.camera.teacher.expert_run`) from the state
    the model is in at the chunk's start, so the loss sees how a small per-tick bias integrates
    over the chunk (a one-step loss barely does: a 0.05 mm/tick creep is a 2 cm drift in 4 s)
    and never asks the net to close a gap to a run it cannot see. The state and the
    history are detached between chunks (optionally leashed to ``target``).
    With ``noise_m`` the history the model reads carries white noise of that std per axis
    (the recording's encoder noise), while its state and the targets stay clean: the
    closed-loop inputs then look like the recorded ones the teacher-forced batches use.

    :param opt: the optimizer (unused with ``train=False``).
    :param x: (B, S, 9) recorded rows; ``ctx`` (B, S, 8) their teacher context.
    :param weight: loss weight of this batch.
    :returns: the loss's (sum, count) (:func:`~surgkit.systems.camera.losses.loss_sum`).
    """
    import torch

    if noise_m > 0 and rng is None:
        raise ValueError("free_run_chunks: noise_m needs an rng (runs must be seeded)")

    scale = model.cfg.out_scale_m
    dev = _device(model)
    xt = _tensor(x, dev)
    with torch.no_grad():
        _, st = model.forward_seq_raw(xt[:, :start - 1])
    # row k0 = start - 1 is fed the recorded ecm(k0 - 1); from its output on, the model's
    # outputs are its history. e_in, e_in2: the ECM fed to the chunk's first row and the one before.
    k0 = start - 1
    e_in, e_in2 = x[:, k0, 6:9].copy(), x[:, k0 - 1, 6:9].copy()
    tot, cnt = 0.0, 0
    S = x.shape[1]
    was = model.training
    model.train(train)
    for c0 in range(k0, S, chunk):
        c1 = min(S, c0 + chunk)
        tgt = expert_run(e_in, e_in2, x[:, c0:c1, 0:6], ctx[:, c0:c1], keyhole)
        tools = _tensor(x[:, c0:c1, 0:6], dev)
        e = _tensor(e_in, dev)
        st = tuple(h.detach() for h in st)
        nz = None if noise_m <= 0 else _tensor(rng.normal(0.0, noise_m, (len(x), c1 - c0, 3)), dev)
        outs = []
        with torch.set_grad_enabled(train):
            for k in range(c1 - c0):
                fed = e if nz is None else e + nz[:, k]
                row = torch.cat([tools[:, k], fed], -1)[:, None]
                raw, st = model.forward_seq_raw(row, st)
                e = e + raw[:, 0] * scale
                outs.append(e)
            pred = torch.stack(outs, 1)
            err = (pred - _tensor(tgt, dev)) / scale
            loss = frame_loss(err, loss_kind)
            if train:
                opt.zero_grad(set_to_none=True)
                (weight * loss).backward()
                opt.step()
        t_, c_ = loss_sum(err.detach() * scale, loss_kind)
        tot += t_
        cnt += c_
        p = _numpy(pred)
        e_in2 = p[:, -2] if c1 - c0 >= 2 else e_in
        e_in = p[:, -1]
        if target is not None and leash_m > 0:
            dev_m = e_in - target[:, c1 - 1]
            n = np.linalg.norm(dev_m, axis=1, keepdims=True)
            f = np.minimum(1.0, leash_m / np.maximum(n, 1e-12))
            if np.any(f < 1.0):
                e_in, e_in2 = target[:, c1 - 1] + dev_m * f, target[:, c1 - 2] + (e_in2 - target[:, c1 - 2]) * f
                zl = st[2].clone()  # the input frame's "previous row" must see the leashed history too
                zl[:, :, 6:9] = _tensor(e_in2, dev)[:, None]
                st = (st[0], st[1], zl)
    model.train(was)
    return tot, cnt


def free_rollout_mm(model, episodes: Sequence[CameraEpisode]) -> tuple[float, int]:
    """The ``rollout`` score of :func:`surgkit.systems.camera.eval.evaluate`, batched: every episode run
    free from its first tick (the streaming policy's cold start, primed with ``window`` copies of
    the first row), its own output becoming its ECM history, the insertion held in the teacher's
    view range as the policy holds it; returns (mean distance to the recorded ECM in mm, frames scored).

    Episodes of equal length run as one batch, so a validation set of 36 one-minute episodes
    costs one 6,000-step loop rather than 36 (the per-tick policy is exact but serial)."""
    import torch

    from surgkit.core.geometry import KEYHOLE_M
    from surgkit.systems.camera.policies.autocamera import VIEW_INSERTION_RANGE_M

    if not episodes:
        return math.nan, 0
    dev = _device(model)
    K = _tensor(np.asarray(KEYHOLE_M), dev)
    ins_lo, ins_hi = (float(v) for v in VIEW_INSERTION_RANGE_M)
    scale = model.cfg.out_scale_m
    w = model.cfg.window
    was = model.training
    model.eval()
    tot, cnt = 0.0, 0
    by_len: dict[int, list[CameraEpisode]] = {}
    for ep in episodes:
        by_len.setdefault(ep.n, []).append(ep)
    try:
        with torch.inference_mode():
            for n, eps in by_len.items():
                tools = _tensor(np.stack([np.concatenate([e.psm1, e.psm2], 1) for e in eps]), dev)
                true = np.stack([e.ecm for e in eps])
                e = _tensor(true[:, 0], dev)
                out = np.empty((len(eps), n, 3))
                st = None
                for t in range(n):
                    row = torch.cat([tools[:, t], e], -1)[:, None]
                    raw, st = model.forward_seq_raw(row.expand(-1, w, -1) if st is None else row, st)
                    e = e + raw[:, -1] * scale if model.cfg.residual else raw[:, -1] * scale
                    v = e - K
                    ins = torch.linalg.norm(v, dim=1, keepdim=True)
                    e = K + v * (ins.clamp(ins_lo, ins_hi) / ins.clamp_min(1e-12))
                    out[:, t] = _numpy(e)
                d = 1000.0 * np.linalg.norm(out - true, axis=-1)
                tot += float(d.sum())
                cnt += int(d.size)
    finally:
        model.train(was)
    return tot / cnt, cnt
