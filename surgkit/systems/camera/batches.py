"""The GRU's batch sources: each one ``sample()`` that a training step fits.

The GRU trains by truncated back-propagation through time with its state carried over:
a *segment* of ``segment_len`` consecutive rows (6 s) starts from a zero state at a random
time of a random episode and is fed in chunks of ``tbptt`` (50) rows, the state detached
between chunks. The first ``window - 1`` rows of a segment only warm the state up; every
later row is a scored target with at least ``window`` (50) rows of context. So the step
right after the warm-up is exactly the paper's 50-step window, later steps see up to 6 s,
and the streaming policy (state carried for a whole episode) runs the net the way it was
trained. ``--windows-per-epoch`` counts scored targets, drawn as random segments.

In a live loop the GRU's own outputs become its ECM history, so from the second epoch on
(from the first when fine-tuning) a fraction ``rollout_p`` of batches comes from a rollout
source instead of the recording. Like a replay buffer the algorithm samples from, each
source is one class with one ``sample()``; none is a branch of the training loop:

* :class:`TeacherForced`: the recording, its ECM as history and label (seed 000's).
* :class:`DaggerGap` (``--rollout-label gap``): the model's own leashed free run as
  history, labelled with the recorded step plus ``rollout_gain`` of the gap back to the
  recording; it works on any recording, the teacher need not be known.
* :class:`DaggerExpert` (``expert``): the same free run over autocamera segments, each row
  labelled with what the autocamera would command from the model's own camera
  (:func:`~surgkit.systems.camera.teacher.expert_labels`).
* :class:`ExpertRun` (``expert-run``): a closed-loop batch, fitted with gradients through
  the model's own feedback (:func:`~surgkit.systems.camera.rollouts.free_run_chunks`).

:class:`Segments` are fitted by :func:`fit_segments` (TBPTT), :class:`ClosedLoop` batches by
``free_run_chunks``; :func:`fit` picks the one a batch needs. :class:`GRUBatches` draws an
epoch's batches from the sources.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterator

import numpy as np

from surgkit.systems.camera.data import GRUData
from surgkit.systems.camera.losses import frame_loss, loss_sum
from surgkit.systems.camera.rollouts import free_run_chunks, self_rollout
from surgkit.systems.camera.teacher import expert_labels
from surgkit.train.distributed import shard, world


@dataclass
class Segments:
    """Rows to fit teacher-forced (TBPTT): ``x`` (B, S, 9) as fed, ``y`` (B, S, 3) float32 residual
    targets in the head's output units, ``w`` (B, S) float32 loss weights (None: unweighted)."""

    x: np.ndarray
    y: np.ndarray
    w: np.ndarray | None


@dataclass
class ClosedLoop:
    """Segments to fit in closed loop: recorded rows ``x`` (B, S, 9), their teacher context
    ``ctx`` (B, S, 8) and recorded ECM ``target`` (B, S, 3, the leash's anchor)."""

    x: np.ndarray
    ctx: np.ndarray
    target: np.ndarray


@dataclass
class SegmentSpec:
    """What every source shares: the data, the segment length, the warm-up window, the head's
    output scale (m per unit), whether frames are weighted, and the segments' start rule."""

    data: GRUData
    seg: int
    window: int
    scale: float
    weighted: bool
    start_p: float = 0.0

    def weights(self, starts: np.ndarray) -> np.ndarray | None:
        return self.data.seg_weight(starts, self.seg) if self.weighted else None

    def auto_starts(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """Fresh starts in autocamera episodes (the expert is the autocamera)."""
        return self.data.sample_starts(rng, n, self.seg, only_auto=True, start_p=self.start_p)


class TeacherForced:
    """The recording: its ECM as history, the residual to its next position as label."""

    def __init__(self, spec: SegmentSpec):
        self.spec = spec

    def sample(self, model, rng: np.random.Generator, starts: np.ndarray) -> Segments:
        s = self.spec
        x, y = s.data.segments(starts, s.seg)
        return Segments(x, ((y - x[..., 6:9]) / s.scale).astype(np.float32), s.weights(starts))


class DaggerGap:
    """``gap``: the model's leashed free run as history; label: the recorded step plus ``gain``
    of the gap back to the recording.

    :param leash_m: the free run is kept within this distance of the recording.
    :param gain: fraction of the gap the label closes per tick.
    """

    autocamera_only = False

    def __init__(self, spec: SegmentSpec, leash_m: float, gain: float):
        self.spec, self.leash_m, self.gain = spec, leash_m, gain

    def relabel(self, model, x: np.ndarray, y: np.ndarray, ctx: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """(free-run rows, residual labels in m) for recorded rows ``x`` and ECM ``y``."""
        clean = x[..., 6:9]
        xr = self_rollout(model, x, self.spec.window, y, self.leash_m)
        return xr, y - clean + self.gain * (clean - xr[..., 6:9])

    def sample(self, model, rng: np.random.Generator, starts: np.ndarray) -> Segments:
        s = self.spec
        x, y = s.data.segments(starts, s.seg)
        xr, step = self.relabel(model, x, y, None)
        return Segments(xr, (step / s.scale).astype(np.float32), s.weights(starts))


class DaggerExpert:
    """``expert``: the model's leashed free run over autocamera segments; each free row labelled
    with the autocamera's next step from the model's own camera (the warm-up rows keep the
    recording's).

    :param keyhole: the scene's keyhole (m).
    """

    autocamera_only = True

    def __init__(self, spec: SegmentSpec, leash_m: float, keyhole: np.ndarray):
        self.spec, self.leash_m, self.keyhole = spec, leash_m, keyhole

    def relabel(self, model, x: np.ndarray, y: np.ndarray, ctx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(free-run rows, residual labels in m) for recorded rows ``x``, ECM ``y`` and context ``ctx``."""
        w = self.spec.window
        xr = self_rollout(model, x, w, y, self.leash_m)
        lab = expert_labels(xr, ctx, self.keyhole)
        lab[:, :w] = y[:, :w]
        return xr, lab - xr[..., 6:9]

    def sample(self, model, rng: np.random.Generator, starts: np.ndarray) -> Segments:
        s = self.spec
        st = s.auto_starts(rng, len(starts))
        x, y = s.data.segments(st, s.seg)
        xr, step = self.relabel(model, x, y, s.data.seg_ctx(st, s.seg))
        return Segments(xr, (step / s.scale).astype(np.float32), s.weights(st))


class ExpertRun:
    """``expert-run``: autocamera segments to fit in closed loop (see :class:`ClosedLoop`)."""

    autocamera_only = True

    def __init__(self, spec: SegmentSpec):
        self.spec = spec

    def sample(self, model, rng: np.random.Generator, starts: np.ndarray) -> ClosedLoop:
        s = self.spec
        st = s.auto_starts(rng, len(starts))
        x, y = s.data.segments(st, s.seg)
        return ClosedLoop(x, s.data.seg_ctx(st, s.seg), y)


def _slices(n: int, bs: int):
    for i in range(0, n, bs):
        yield slice(i, min(n, i + bs))


class GRUBatches:
    """An epoch's batches: ``n`` segment starts drawn up front, then batch by batch, once rollouts
    are live, a rollout batch of ``rollout_batch`` segments with probability ``p_batch``, else a
    teacher-forced batch of ``batch_size``, until the epoch's segments are used. Sampling is lazy:
    each batch is drawn after the previous one was fitted, so a rollout runs the model as it is
    at that step.

    A per-tick closed loop costs about the same for 16 segments as for 64 (its cost is the
    per-op overhead of one row), so a rollout batch may be larger than a teacher-forced one:
    an ``expert-run`` batch is then fitted at once, and a DAgger rollout is split into
    ``batch_size`` fits after it. ``p_batch`` keeps the share of the
    epoch's segments that rollouts take at ``rollout_p``, whatever the two sizes; with equal
    sizes it is ``rollout_p`` and the draws are those of one batch size.

    :param rollout: the rollout source (None: teacher forcing only).
    :param rollout_p: its share of the epoch's segments.
    :param first_rollout_epoch: the first epoch with rollouts (2; 1 when fine-tuning).
    :param rollout_batch: segments per rollout batch (0: ``batch_size``).
    """

    def __init__(self, spec: SegmentSpec, batch_size: int, rollout=None, rollout_p: float = 0.0,
                 first_rollout_epoch: int = 2, rollout_batch: int = 0):
        self.spec, self.batch_size = spec, batch_size
        self.teacher = TeacherForced(spec)
        self.rollout, self.rollout_p, self.first_rollout_epoch = rollout, rollout_p, first_rollout_epoch
        self.rollout_batch = rollout_batch or batch_size
        b, r, p = batch_size, self.rollout_batch, rollout_p
        self.p_batch = p if r == b else p * b / (p * b + (1.0 - p) * r)

    def n_segments(self, n_targets: int, k_scored: int) -> int:
        return max(1, math.ceil(n_targets / k_scored))

    def epoch(self, model, rng: np.random.Generator, epoch: int, n_segments: int) -> Iterator[Segments | ClosedLoop]:
        starts = self.spec.data.sample_starts(rng, n_segments, self.spec.seg, start_p=self.spec.start_p)
        live = self.rollout is not None and epoch >= self.first_rollout_epoch
        i = 0
        while i < n_segments:
            if live and rng.random() < self.p_batch:
                sl = slice(i, min(n_segments, i + self.rollout_batch))
                got = self.rollout.sample(model, rng, starts[sl])
                if isinstance(got, Segments) and len(got.x) > self.batch_size:
                    yield from _split(got, self.batch_size)
                else:
                    yield got
            else:
                sl = slice(i, min(n_segments, i + self.batch_size))
                yield self.teacher.sample(model, rng, starts[sl])
            i = sl.stop


def _split(b: Segments, bs: int) -> Iterator[Segments]:
    """A large rollout's rows as fits of ``bs`` segments each (their free run used the weights of
    the step before the first of them)."""
    for sl in _slices(len(b.x), bs):
        yield Segments(b.x[sl], b.y[sl], None if b.w is None else b.w[sl])


@dataclass
class FitOptions:
    """How a batch is fitted: the loss, the TBPTT chunk, the scored rows (S,) bool, and the
    closed loop's settings (``keyhole``, leash and fed-back noise in m, batch weight)."""

    loss: str
    tbptt: int
    scored: np.ndarray
    window: int
    keyhole: np.ndarray | None = None
    leash_m: float = 0.0
    noise_m: float = 0.0
    rollout_weight: float = 1.0


def fit_segments(model, opt, b: Segments, o: FitOptions, sync=None) -> tuple[float, int]:
    """One TBPTT pass over a segment batch, an optimizer step per chunk, the state carried and
    detached between chunks; the loss on the scored rows, frame-weighted. Returns the reported
    loss's (sum, count).

    :param sync: the trainer's :class:`~surgkit.train.distributed.GradientSync` (its weight is
        the batch's row count, or its frame weights' sum).
    """
    import torch

    dev = next(model.parameters()).device
    scale = model.cfg.out_scale_m
    xb = torch.from_numpy(b.x.astype(np.float32)).to(dev)
    yb = torch.from_numpy(b.y).to(dev)
    wb = None if b.w is None else torch.from_numpy(b.w).to(dev)
    scored = torch.from_numpy(o.scored).to(dev)
    seg = b.x.shape[1]
    tot, cnt = 0.0, 0
    st = None
    for c0 in range(0, seg, o.tbptt):
        c1 = min(seg, c0 + o.tbptt)
        raw, st = model.forward_seq_raw(xb[:, c0:c1], st)
        st = tuple(h.detach() for h in st)
        m = scored[c0:c1]
        if not bool(m.any()):
            continue
        err = (raw - yb[:, c0:c1])[:, m]
        loss = frame_loss(err, o.loss, None if wb is None else wb[:, c0:c1][:, m])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if sync is not None:  # the loss is a (weighted) mean: weigh the rank by what it averaged
            sync.weight = len(b.x) if wb is None else float(wb[:, c0:c1][:, m].sum())
        opt.step()
        t_, c_ = loss_sum(err.detach() * scale, o.loss)
        tot += t_
        cnt += c_
    return tot, cnt


def fit(model, opt, batch: Segments | ClosedLoop, o: FitOptions, rng: np.random.Generator,
        sync=None) -> tuple[float, int]:
    """Fit one batch the way its kind needs; returns the reported loss's (sum, count).

    Under ``torchrun`` (:mod:`surgkit.train.distributed`) each rank fits its rows of a segment
    batch, and a rank left without rows takes part in each of the batch's steps idle. A
    closed-loop batch runs whole on every rank (its fed-back noise is drawn for the whole
    batch from the shared stream), so its steps are the same everywhere and only rank 0
    reports its loss.
    """
    if isinstance(batch, ClosedLoop):
        if sync is not None:
            sync.weight = 1.0
        tot, cnt = free_run_chunks(model, opt, batch.x, batch.ctx, o.window, o.tbptt, o.keyhole, batch.target,
                                   o.leash_m, weight=o.rollout_weight, noise_m=o.noise_m, rng=rng, loss_kind=o.loss)
        return (tot, cnt) if world().main else (0.0, 0)
    rows = shard(len(batch.x))
    if len(rows) < len(batch.x):
        if len(rows) == 0:
            for _ in range(int(sum(bool(o.scored[c:c + o.tbptt].any()) for c in range(0, batch.x.shape[1], o.tbptt)))):
                sync.idle_step(opt)
            return 0.0, 0
        batch = Segments(batch.x[rows], batch.y[rows], None if batch.w is None else batch.w[rows])
    return fit_segments(model, opt, batch, o, sync)
