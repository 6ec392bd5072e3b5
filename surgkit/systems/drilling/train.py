"""Training HECO and the VAE on drilling demonstrations (seed 003 §III-D, Algorithm 1; §IV-B, IV-C).

Read top to bottom: :class:`TrainConfig` holds the options; :func:`train` reads the
demonstrations, takes the period T from them (:func:`surgkit.systems.drilling.data.estimate_period`),
sets the normalisation, builds the model and Adam (2e-4, §IV-B), and runs a fixed number of
steps.  The budget is the step count; ``max_minutes`` is only a safety net that fails loudly.

HECO's step.  Eq. 8 conditions z_t on the same phase of *every* earlier period, so each
training sequence is a whole demonstration.  Encoding all of its ~290 frames with gradients
at every step would cost ~6 s on a 2-core CPU, so the trainer keeps a cache of every frame's
encoder mean (filled once at the start, refreshed whenever a frame is encoded again).  A step
runs the LSTM and both heads over ``seq_batch`` whole demonstrations whose z^q come from the
cache, with ``image_batch`` of their frames encoded afresh and spliced in, so that eq. 8's
L_z, the a^q half of L_a and L_x (decoded from z^p) reach the encoder and decoder through
those frames, and the a^p half of L_a is taken over every tick.  The VAE's step is
``image_batch`` frames drawn at random.  Both models see the same number of frames with
gradients per step.

Fine-tuning (§IV-C) is ``init_from``: the run starts from another run's weights, normalisation
and period, on the new demonstrations.  ``resume`` continues a run exactly (optimiser, random
states, cache and step).
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Literal

import numpy as np

from surgkit.core.errors import SurgkitError

MODELS = ("heco", "vae")


@dataclass
class TrainConfig:
    """Training options.

    :param steps: optimiser steps in all (also on ``resume``): the run's budget.
    :param lr: Adam learning rate (seed 003 §IV-B: 2e-4).
    :param seq_batch: HECO: whole demonstrations per step for the LSTM and the heads.
    :param image_batch: frames encoded (and decoded) with gradients per image step.
    :param image_every: HECO: every this many steps is an image step (L_z, the a^q part of L_a and
        L_x through freshly encoded frames); the steps between train the LSTM and a^p on the cached
        latents alone, at about a tenth of the cost.  The VAE has image steps only.
    :param freeze_encoder_at: HECO: from this step on (0: never) the encoder and decoder are frozen:
        every frame is encoded afresh into the cache once, and the remaining steps train the LSTM
        and a^p on latents that are exactly the final encoder's (no image steps).
    :param huber: HECO: L_a as a Huber loss of this width in step sds (0: the squared error).
    :param action_noise_m: HECO: the largest sd of a lateral offset added to a_{t-1} (the LSTM's
        input and the base of the step) while the target a_t is kept, so the heads learn to steer
        a drifted burr back onto the demonstrated path; per sequence the sd is drawn in
        [0, action_noise_m] and the offset is an AR(1) process of ``noise_ticks`` correlation.
    :param noise_ticks: correlation time of that offset, ticks.
    :param log_every: steps per line of ``loss.csv``.
    :param save_every: steps between checkpoints of the running state (0: only at the end).
    :param threads: torch CPU threads.
    :param device: ``cpu`` or ``cuda``.
    :param max_minutes: a safety net, not a budget: a run that would pass it stops, keeps its
        state (continue with ``resume``) and fails (0: none).
    """

    steps: int = 2000
    lr: float = 2e-4
    seq_batch: int = 8
    image_batch: int = 32
    image_every: int = 1
    freeze_encoder_at: int = 0
    huber: float = 1.0
    action_noise_m: float = 0.0
    noise_ticks: float = 10.0
    log_every: int = 50
    save_every: int = 0
    threads: int = 1
    device: Literal["cpu", "cuda"] = "cpu"
    max_minutes: float = 0.0


def _norm(demos) -> dict[str, list[float]]:
    """Action mean and sd, and the step scale: a robust sd (1.4826 x the median absolute deviation),
    because the sd of the vertical steps is set by the approach's three 0.33 mm steps (34 um) and
    not by the helix's (1.5 um mean, 3.6 um robust sd)."""
    a = np.concatenate(demos.actions)
    start = np.mean([b[0] for b in demos.burr], axis=0)
    d = np.concatenate([np.diff(np.vstack([start, x]), axis=0) for x in demos.actions])
    mad = 1.4826 * np.median(np.abs(d - np.median(d, axis=0)), axis=0)
    return {"a_mean": a.mean(0).tolist(), "a_std": np.maximum(a.std(0), 1e-6).tolist(),
            "d_std": np.maximum(mad, 1e-7).tolist(), "a_start": start.tolist()}


def lateral_noise(rng: np.random.Generator, shape: tuple[int, int], sd_max: float, tau_ticks: float) -> np.ndarray:
    """(B, N, 3) offsets: per sequence an AR(1) path in x and y of correlation ``tau_ticks`` and an
    sd drawn in U[0, sd_max]; zero in depth, whose small steps the heads must keep integrating."""
    B, N = shape
    sd = sd_max * rng.uniform(0.0, 1.0, size=(B, 1, 1))
    rho = float(np.exp(-1.0 / max(tau_ticks, 1e-6)))
    xi = rng.normal(size=(N, B, 2)) * np.sqrt(1 - rho * rho)
    e = np.empty((N, B, 2))
    e[0] = rng.normal(size=(B, 2))
    for t in range(1, N):
        e[t] = rho * e[t - 1] + xi[t]
    out = np.zeros((B, N, 3))
    out[..., :2] = e.transpose(1, 0, 2) * sd
    return out


class _Batches:
    """Demonstrations as flat tensors, and the random draws of one step."""

    def __init__(self, demos, a_start: np.ndarray, device):
        import torch

        self.torch, self.device = torch, device
        self.lengths = np.array([len(a) for a in demos.actions])
        self.offsets = np.concatenate([[0], np.cumsum(self.lengths)])
        self.images = torch.from_numpy(np.concatenate(demos.images))  # (F, 64, 64, 3) uint8, on the CPU
        acts = [torch.as_tensor(a, dtype=torch.float32) for a in demos.actions]
        start = torch.as_tensor(a_start, dtype=torch.float32)
        self.actions = torch.cat(acts)
        self.a_prev = torch.cat([torch.vstack([start, a[:-1]]) for a in acts])

    def frames(self, idx: np.ndarray):
        x = self.images[self.torch.as_tensor(idx)].to(self.device)
        return x

    def sequences(self, eps: np.ndarray):
        """Padded (B, N, .) a_prev, actions, mask, and the flat frame index of every (b, t)."""
        torch = self.torch
        N = int(self.lengths[eps].max())
        B = len(eps)
        idx = np.zeros((B, N), np.int64)
        mask = np.zeros((B, N), bool)
        for j, e in enumerate(eps):
            L = self.lengths[e]
            idx[j, :L] = self.offsets[e] + np.arange(L)
            idx[j, L:] = self.offsets[e] + L - 1
            mask[j, :L] = True
        ti = torch.as_tensor(idx)
        return (self.a_prev[ti].to(self.device), self.actions[ti].to(self.device),
                torch.as_tensor(mask, device=self.device), idx, mask)


def _refresh_cache(cache, flat: np.ndarray, mine: np.ndarray, mu) -> None:
    """Write the fresh means of the frames ``flat`` (a step's global draw) into ``cache``; this rank
    encoded those where ``mine`` is true (``mu``, in draw order), the other ranks the rest."""
    import torch

    from surgkit.train import distributed

    full = cache.new_zeros((len(flat), cache.shape[1]))
    if mu is not None:
        full[torch.as_tensor(np.nonzero(mine)[0], device=cache.device)] = mu.detach()
    distributed.all_sum_(full)
    cache[torch.as_tensor(flat, device=cache.device)] = full


def _encode_all(model, batches: _Batches, chunk: int = 256):
    import torch

    out = []
    with torch.no_grad():
        for s in range(0, len(batches.images), chunk):
            out.append(model.encode(batches.images[s:s + chunk].to(batches.device))[0])
    return torch.cat(out)


def train(model_name: str, data: str | Path, out: str | Path, *, cfg: TrainConfig | None = None,
          model_config: dict | None = None, seed: int = 0, init_from: str | Path | None = None,
          resume: bool = False, force: bool = False, log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Train ``heco`` or ``vae`` on the demonstrations in ``data``; writes ``out/model.pt``, ``loss.csv``, ``loss.png``.

    :returns: a summary (steps, losses, wall time, period, frames).
    """
    import torch

    from surgkit.core.device import resolve_device
    from surgkit.models import checkpoint, registry
    from surgkit.systems.drilling.data import check_period, estimate_period, load_demos
    from surgkit.systems.drilling.models.blocks import to_input
    from surgkit.train import distributed
    from surgkit.train.engine import Curve, plot_curves, restore_train_state, train_state, write_csv

    cfg = cfg or TrainConfig()
    if model_name not in MODELS:
        raise SurgkitError(f"unknown drilling model {model_name!r}; choose one of {MODELS}", field="model")
    if cfg.steps < 1:
        raise SurgkitError(f"steps must be at least 1, got {cfg.steps}", field="steps")
    out = Path(out)
    ckpt_path = out / "model.pt"
    if resume and init_from is not None:
        raise SurgkitError("give --resume or --init-from, not both", field="--resume")
    if resume and not ckpt_path.exists():
        raise SurgkitError("nothing to resume (no model.pt)", path=out, field="--resume")
    if not resume and ckpt_path.exists() and not force:
        raise SurgkitError("run exists (use --force to overwrite, or --resume)", path=out)
    if min(cfg.seq_batch, cfg.image_batch) < distributed.world_size():
        raise SurgkitError(f"seq_batch and image_batch must be at least the {distributed.world_size()} torchrun "
                           "processes", field="seq_batch")
    device = resolve_device(cfg.device)
    world = distributed.init(device)  # one process unless started by torchrun
    device = distributed.rank_device(device)
    log = log if world.main else None
    torch.set_num_threads(max(1, cfg.threads))
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)

    demos = load_demos(data)
    lengths = [len(a) for a in demos.actions]
    base = checkpoint.load(init_from, expect_model=model_name) if init_from is not None else None
    prior = checkpoint.load(ckpt_path, expect_model=model_name) if resume else None
    src = prior or base
    mcfg = dict(src["config"]) if src is not None else dict(model_config or {})
    if model_name == "heco":
        if src is not None:
            T = int(mcfg["period"])
        elif int(mcfg.get("period", 0) or 0) > 0:
            T = int(mcfg["period"])
        else:
            T = estimate_period([b[:, :2] for b in demos.burr])
        mcfg["period"] = check_period(T, lengths, data)
    norm = src["norm"] if src is not None else _norm(demos)
    mod_cfg, model = registry.build(model_name, mcfg)
    model.set_norm(**norm)
    if src is not None:
        model.load_state_dict(src["state_dict"])
    model.to(device).train()
    distributed.broadcast_weights(model)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    sync = distributed.GradientSync(model, opt)
    batches = _Batches(demos, np.asarray(norm["a_start"]), device)
    n_frames = len(batches.images)

    history: list[dict] = []
    step0 = 0
    cache = None
    if model_name == "heco" and prior is None and cfg.freeze_encoder_at != 1:  # else step 1 fills it
        cache = _encode_all(model, batches)
    if prior is not None:
        step0, history = restore_train_state(prior["train_state"], optimizer=opt, np_rng=rng, device=device,
                                             path=ckpt_path)
        if model_name == "heco":
            cache = prior["train_state"]["cache"].to(device)
        if step0 >= cfg.steps:
            raise SurgkitError(f"the run already has {step0} steps; raise steps to continue", path=out, field="steps")
    if world.main:
        out.mkdir(parents=True, exist_ok=True)

    def save(step: int) -> None:
        if not world.main:  # one writer: rank 0 takes the lock and publishes
            return
        ts = train_state(epoch=step, history=history, optimizer=opt, np_rng=rng, device=device,
                         cache=None if cache is None else cache.detach().cpu())
        checkpoint.save(ckpt_path, model_name=model_name, config=mod_cfg, state_dict=model.state_dict(),
                        data_file=data, seed=seed, norm=norm, features=["images/side", "action_m"],
                        extra={"system": "drilling", "period": mcfg.get("period"),
                               "init_from": None if init_from is None else str(init_from),
                               "train": asdict(cfg), "frames": n_frames, "episodes": len(lengths)},
                        train_state=ts)

    from surgkit.core.progress import Bar

    t0 = time.perf_counter()
    acc: dict[str, float] = {}
    bar = Bar(cfg.steps - step0, f"train {model_name}")
    try:
        for step in range(step0 + 1, cfg.steps + 1):
            if model_name == "heco" and step == cfg.freeze_encoder_at:
                cache = _encode_all(model, batches)  # the final encoder's latents, every frame
            frozen = model_name == "heco" and 0 < cfg.freeze_encoder_at <= step
            if model_name == "heco":
                eps = rng.choice(len(lengths), size=min(cfg.seq_batch, len(lengths)), replace=False)
                rows = distributed.shard(len(eps))  # this rank's sequences of the global batch
                a_prev, acts, mask_t, idx, mask = batches.sequences(eps)
                if cfg.action_noise_m > 0:  # drawn for the global batch, so every rank draws alike
                    e = lateral_noise(rng, mask.shape, cfg.action_noise_m, cfg.noise_ticks)
                    a_prev = a_prev + torch.as_tensor(e, dtype=a_prev.dtype, device=device)
                fresh = pick = None
                if step % max(1, cfg.image_every) == 0 and not frozen:  # frames drawn over the global batch
                    bb, tt = np.nonzero(mask)
                    pick = rng.choice(len(bb), size=min(cfg.image_batch, len(bb)), replace=False)
                local = np.full(len(eps), -1)
                local[rows] = np.arange(len(rows))
                idx_all = idx
                rt = torch.as_tensor(rows, device=device)
                a_prev, acts, mask_t, idx = a_prev[rt], acts[rt], mask_t[rt], idx[rows]
                z = cache[torch.as_tensor(idx, device=device)].clone()
                if pick is not None:
                    mine = local[bb[pick]] >= 0  # the drawn frames in this rank's sequences
                    b, t = local[bb[pick][mine]], tt[pick][mine]
                    mu = None
                    if len(b):
                        imgs = batches.frames(idx[b, t])
                        mu, logvar = model.encode(imgs)
                        bt, tt_ = torch.as_tensor(b, device=device), torch.as_tensor(t, device=device)
                        z[bt, tt_] = mu
                        fresh = {"b": bt, "t": tt_, "mu": mu, "logvar": logvar, "x": to_input(imgs)}
                    with torch.no_grad():  # every rank's cache takes every rank's fresh means
                        _refresh_cache(cache, idx_all[bb[pick], tt[pick]], mine, mu)
                losses = model.sequence_losses(z, a_prev, acts, mask_t, fresh, huber=cfg.huber)
                sync.weight = len(rows)
            else:
                flat = rng.choice(n_frames, size=min(cfg.image_batch, n_frames), replace=False)
                flat = flat[distributed.shard(len(flat))]  # this rank's frames of the global batch
                imgs = batches.frames(flat)
                losses = model.losses(model(imgs), imgs, batches.actions[torch.as_tensor(flat)].to(device))
                sync.weight = len(flat)
            opt.zero_grad(set_to_none=True)
            losses["loss"].backward()
            opt.step()
            for k in ("loss", "l_z", "l_a", "l_x"):
                acc[k] = acc.get(k, 0.0) + float(losses[k].detach())
            acc["n"] = acc.get("n", 0) + 1
            if step % cfg.log_every == 0 or step == cfg.steps:
                row = {"epoch": step, "step": step, **{k: acc[k] / acc["n"] for k in ("loss", "l_z", "l_a", "l_x")},
                       "wall_s": time.perf_counter() - t0}
                history.append(row)
                acc = {}
                if log is not None:
                    log(f"step {step}/{cfg.steps}: loss {row['loss']:.4g} (L_z {row['l_z']:.3g}, "
                        f"L_a {row['l_a']:.3g}, L_x {row['l_x']:.3g})")
            if cfg.save_every and step % cfg.save_every == 0 and step < cfg.steps:
                save(step)
            bar.update(1)
            spent = time.perf_counter() - t0
            done = step - step0
            if cfg.max_minutes and spent + spent / done > 60 * cfg.max_minutes and step < cfg.steps:
                save(step)
                raise SurgkitError(f"stopped at step {step} of {cfg.steps}: the next step would pass "
                                   f"max_minutes = {cfg.max_minutes:g} (state kept; continue with --resume)",
                                   path=out, field="max_minutes")
    finally:
        bar.close()
    save(cfg.steps)
    write_csv(out / "loss.csv", history, ["step", "loss", "l_z", "l_a", "l_x", "wall_s"])
    plot_curves(out / "loss.png", history, [Curve("loss", "J = L_z + L_a + L_x"), Curve("l_a", "L_a"),
                                            Curve("l_x", "L_x"), Curve("l_z", "L_z")],
                ylabel="loss (eq. 8)", title=f"{model_name} (x axis: step)", logy=True)
    wall = time.perf_counter() - t0
    last = history[-1] if history else {}
    return {"model": model_name, "out": str(out), "steps": cfg.steps, "resumed_from": step0,
            "period": mcfg.get("period"), "episodes": len(lengths), "frames": n_frames,
            "final": {k: last.get(k) for k in ("loss", "l_z", "l_a", "l_x")}, "wall_s": wall,
            "init_from": None if init_from is None else str(init_from)}
