"""What differs between the dense and the GRU camera networks inside one training loop.

A task owns its data (training samples, normalisation statistics, a fixed validation subset)
and answers four questions the loop in :mod:`surgkit.systems.camera.train` asks:
``norm``, ``train_epoch(...)``, ``valid_loss()`` and ``valid_zero`` (the loss of "no
change", for scale). The validation subset is drawn from its own generator (seed + 7919), so
``--resume`` and the epoch count do not change it.
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from surgkit.core.errors import SurgkitError
from surgkit.systems.camera.batches import (DaggerExpert, DaggerGap, ExpertRun, FitOptions, GRUBatches,
                                            SegmentSpec, fit)
from surgkit.systems.camera.data import ECM, TOOLS, CameraEpisode, GRUData
from surgkit.systems.camera.losses import frame_loss, loss_sum
from surgkit.systems.camera.rollouts import free_run_chunks
from surgkit.train.distributed import GradientSync, shard


def _slices(n: int, bs: int):
    for i in range(0, n, bs):
        yield slice(i, min(n, i + bs))


def _frames(eps: Sequence[CameraEpisode]) -> tuple[np.ndarray, np.ndarray]:
    x = np.concatenate([np.concatenate([e.psm1, e.psm2], 1) for e in eps]).astype(np.float32)
    y = np.concatenate([e.ecm for e in eps]).astype(np.float32)
    return x, y


class DenseTask:
    """Frames: the two tools at t -> the ECM at t (seed 000 §3.3), shuffled every epoch."""

    features = list(TOOLS)
    valid_zero = None
    sync = GradientSync()  # the trainer's, under torchrun

    def __init__(self, model, cfg, tr_eps: Sequence[CameraEpisode], va_eps: Sequence[CameraEpisode]):
        self.model, self.cfg = model, cfg
        self.xtr, self.ytr = _frames(tr_eps)
        self.xva, self.yva = _frames(va_eps)
        self.norm: dict[str, list[float]] = {}
        if cfg.normalize:
            self.norm = {"in_mean": self.xtr.mean(0).tolist(), "in_std": (self.xtr.std(0) + 1e-6).tolist(),
                         "out_mean": self.ytr.mean(0).tolist(), "out_std": (self.ytr.std(0) + 1e-6).tolist()}
        self.n_train_total = len(self.xtr)

    def setup_validation(self, vrng: np.random.Generator, device) -> None:
        import torch

        vsel = np.arange(len(self.xva))
        if self.cfg.valid_windows and len(vsel) > self.cfg.valid_windows:
            vsel = np.sort(vrng.choice(len(vsel), self.cfg.valid_windows, replace=False))
        self.device = device
        self.xv = torch.from_numpy(self.xva[vsel]).to(device)
        self.yv = torch.from_numpy(self.yva[vsel]).to(device)

    def train_epoch(self, opt, rng: np.random.Generator, epoch: int, n_target: int) -> tuple[float, int, int]:
        """One epoch of shuffled frames; returns (loss sum, count, frames)."""
        import torch

        model, cfg = self.model, self.cfg
        dev = self.device
        sel = rng.permutation(len(self.xtr))
        if n_target != len(sel):
            sel = np.resize(sel, n_target)
        tot, cnt = 0.0, 0
        for sl in _slices(len(sel), cfg.batch_size):
            i = sel[sl][shard(sl.stop - sl.start)]  # this rank's rows of the global batch (all of them alone)
            if len(i) == 0:
                self.sync.idle_step(opt)
                continue
            xb, yb = torch.from_numpy(self.xtr[i]).to(dev), torch.from_numpy(self.ytr[i]).to(dev)
            loss = frame_loss(model.raw(xb) - model.target_units(yb), cfg.loss)  # paper: MSE
            opt.zero_grad(set_to_none=True)
            loss.backward()
            self.sync.weight = len(i)
            opt.step()
            with torch.no_grad():
                t_, c_ = loss_sum(model(xb) - yb, cfg.loss)
            tot += t_
            cnt += c_
        return tot, cnt, len(sel)

    def valid_loss(self) -> float:
        """Validation loss of the model's current weights (m^2 for ``mse``, m for ``euclid``)."""
        import torch

        self.model.eval()
        tot, cnt = 0.0, 0
        with torch.inference_mode():
            for sl in _slices(len(self.xv), 2048):
                t_, c_ = loss_sum(self.model(self.xv[sl]) - self.yv[sl], self.cfg.loss)
                tot += t_
                cnt += c_
        self.model.train()
        return tot / cnt


def episode_features(model, g: GRUData) -> list[np.ndarray]:
    """Each episode's features (T, 9), in episode order. Episodes of equal length run as one
    batch: the stillness cue is a per-row recursion, so a batch of 100 one-minute episodes
    costs one 6,000-step loop instead of 100 (the rows are the same; so are the numbers)."""
    import torch

    by_len: dict[int, list[int]] = {}
    for i, n in enumerate(g.ep_len):
        by_len.setdefault(int(n), []).append(i)
    out: list[np.ndarray | None] = [None] * len(g.ep_len)
    with torch.no_grad():
        for n, idx in by_len.items():
            x = np.stack([g.rows[g.ep_start[i]:g.ep_start[i] + n] for i in idx])
            f = model.features(torch.from_numpy(x)).numpy()
            for j, i in enumerate(idx):
                out[i] = f[j]
    return out


class GRUTask:
    """Segments with the state carried (see :mod:`surgkit.systems.camera.batches`).

    :param expert: the rollout source needs the autocamera's context (``expert``, ``expert-run``).
    :param keyhole: the scene's keyhole (m), for the expert labels.
    :param fine_tune: rollouts start at the first epoch (the weights are already trained).
    """

    features = [*TOOLS, ECM + "(t-1)"]
    sync = GradientSync()  # the trainer's, under torchrun

    def __init__(self, model, cfg, tr_eps: Sequence[CameraEpisode], va_eps: Sequence[CameraEpisode], *,
                 expert: bool, keyhole: np.ndarray | None, fine_tune: bool, seed: int, data_path=None):
        import torch

        self.model, self.cfg, self.seed, self.keyhole = model, cfg, seed, keyhole
        w = model.cfg.window
        self.window, self.scale = w, model.cfg.out_scale_m
        self.gtr = GRUData(tr_eps, w - 1, cfg.active_weight, expert=expert)
        self.gva = GRUData(va_eps, w - 1, expert=expert)
        self.seg = seg = min(cfg.segment_len, int(self.gtr.ep_len.min()), int(self.gva.ep_len.min()))
        if seg < w:
            raise SurgkitError(f"episodes are too short for a {w}-step window", path=data_path, field="episodes")
        self.scored = np.arange(seg) >= w - 1  # warm-up rows are not scored
        self.k_scored = int(self.scored.sum())
        self.norm: dict[str, list[float]] = {}
        if cfg.normalize:  # statistics of the features the layers see (after the input frame)
            fts = np.concatenate(episode_features(model, self.gtr))
            self.norm = {"in_mean": fts.mean(0).tolist(), "in_std": (fts.std(0) + 1e-6).tolist()}
        self.n_train_total = len(self.gtr.ends)
        leash = cfg.rollout_leash_mm * 1e-3
        spec = SegmentSpec(self.gtr, seg, w, self.scale, cfg.active_weight != 1.0, cfg.start_p)
        vspec = SegmentSpec(self.gva, seg, w, self.scale, False)
        if cfg.rollout_p <= 0:
            self.rollout = self.valid_rollout = None
        elif cfg.rollout_label == "expert-run":
            self.rollout, self.valid_rollout = ExpertRun(spec), ExpertRun(vspec)
        elif cfg.rollout_label == "expert":
            self.rollout, self.valid_rollout = DaggerExpert(spec, leash, keyhole), DaggerExpert(vspec, leash, keyhole)
        else:
            self.rollout = DaggerGap(spec, leash, cfg.rollout_gain)
            self.valid_rollout = DaggerGap(vspec, leash, cfg.rollout_gain)
        self.batches = GRUBatches(spec, cfg.batch_size, self.rollout, cfg.rollout_p, 1 if fine_tune else 2,
                                  cfg.rollout_batch_size)
        self.fit_options = FitOptions(cfg.loss, cfg.tbptt, self.scored, w, keyhole, leash,
                                      cfg.rollout_noise_mm * 1e-3, cfg.rollout_weight)

    def setup_validation(self, vrng: np.random.Generator, device) -> None:
        """The fixed validation segments: teacher-forced ones, and for an expert source as many
        autocamera ones as the split's share of autocamera episodes."""
        import torch

        g, seg, k = self.gva, self.seg, self.k_scored
        n_vseg = max(1, math.ceil((self.cfg.valid_windows or len(g.ends)) / k))
        n_vseg = min(n_vseg, max(1, math.ceil(len(g.ends) / k)))
        v_starts = np.sort(g.sample_starts(vrng, n_vseg, seg))
        self.xv_np, self.yv_np = g.segments(v_starts, seg)
        self.xv = torch.from_numpy(self.xv_np.astype(np.float32)).to(device)
        self.yv = torch.from_numpy(((self.yv_np - self.xv_np[..., 6:9]) / self.scale).astype(np.float32)).to(device)
        self.scored_t = torch.from_numpy(self.scored).to(device)
        self.rollout_set = None
        if self.valid_rollout is not None and self.valid_rollout.autocamera_only:
            n_auto = max(1, min(n_vseg, int(np.ceil(n_vseg * g.ep_auto.mean()))))
            vst = np.sort(g.sample_starts(vrng, n_auto, seg, only_auto=True))
            self.rollout_set = (*g.segments(vst, seg), g.seg_ctx(vst, seg))
        elif self.valid_rollout is not None:
            self.rollout_set = (self.xv_np, self.yv_np, None)
        t_, c_ = loss_sum(self.yv[:, self.scored_t].double() * self.scale, self.cfg.loss)
        self.valid_zero = t_ / c_

    def train_epoch(self, opt, rng: np.random.Generator, epoch: int, n_target: int) -> tuple[float, int, int]:
        """One epoch of segment batches from the sources; returns (loss sum, count, scored targets)."""
        n_seg = self.batches.n_segments(n_target, self.k_scored)
        tot, cnt = 0.0, 0
        for batch in self.batches.epoch(self.model, rng, epoch, n_seg):
            t_, c_ = fit(self.model, opt, batch, self.fit_options, rng, self.sync)
            tot += t_
            cnt += c_
        return tot, cnt, n_seg * self.k_scored

    def valid_loss(self) -> float:
        """Validation loss of the current weights; with rollouts, the same mix of teacher-forced and
        rollout batches that training optimises (``rollout_p`` of the latter), so selection by loss
        agrees with training."""
        import torch

        model, cfg, scale = self.model, self.cfg, self.scale
        model.eval()
        tot, cnt = 0.0, 0
        with torch.inference_mode():
            for sl in _slices(len(self.xv), 256):
                raw, _ = model.forward_seq_raw(self.xv[sl])
                t_, c_ = loss_sum((raw - self.yv[sl])[:, self.scored_t] * scale, cfg.loss)
                tot += t_
                cnt += c_
        loss = tot / cnt
        if self.valid_rollout is not None:
            x, y, ctx = self.rollout_set
            if isinstance(self.valid_rollout, ExpertRun):
                o = self.fit_options
                t_, c_ = free_run_chunks(model, None, x, ctx, self.window, cfg.tbptt, self.keyhole, y, o.leash_m,
                                         train=False, noise_m=o.noise_m, rng=np.random.default_rng(self.seed + 11),
                                         loss_kind=cfg.loss)
            else:
                xr, step = self.valid_rollout.relabel(model, x, y, ctx)
                with torch.inference_mode():
                    raw, _ = model.forward_seq_raw(torch.from_numpy(xr.astype(np.float32)).to(self.xv.device))
                err = (raw.double().cpu().numpy() - step / scale)[:, self.scored] * scale
                t_, c_ = loss_sum(err, cfg.loss)
            loss = (1 - cfg.rollout_p) * loss + cfg.rollout_p * t_ / max(c_, 1)
        model.train()
        return loss

