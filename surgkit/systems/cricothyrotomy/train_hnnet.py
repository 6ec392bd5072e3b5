"""``surgkit train hnnet``: seed 002's HNNet (or the whole-image baseline), in fixed step budgets.

Read it top to bottom. As in the paper (§2.1.2), the two ensembles train apart: first the region
proposal ensemble (``region_steps``, cross-entropy of the ROI logits against the labelled CTM's
cell on the 12 x 12 grid), then, with it frozen, the keypoint ensemble (``keypoint_steps``) on crops
around a ROI cell and the crops of its feature map F. The paper generates those crops with the
trained region model; here the ROI is the labelled cell moved by up to ``roi_jitter`` cells at
random, standing in for the region stage's errors (its P^PD=1: within one cell), so the keypoint
ensemble never learns that the CTM sits in the crop's centre. Every stage's heatmap is supervised
with eq. 2's Euclidean loss, ``1/2 sum (y_true - y_pred)^2``, against eq. 1's Gaussian targets; the
sum over stages is minimised. The whole-image baseline (``arch = "whole"``) trains its one
ensemble for ``keypoint_steps``.

Batches are drawn by a generator seeded by ``(seed, phase, step)``, so a run continued with
``--resume`` sees the batches an uninterrupted run would. Adam with a cosine decay; images are
flipped left-right with probability ``hflip`` (the CTM is on the midline).
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Literal

import numpy as np

from surgkit.core.errors import SurgkitError
from surgkit.systems.cricothyrotomy import heatmaps as hm

MODEL = "hnnet"


@dataclass
class TrainConfig:
    """Training options of ``surgkit train hnnet``.

    :param arch: ``hnnet`` or ``whole`` (the single multi-stage net over the whole image).
    :param stages: multi-stage blocks (HNNet^MS3 / MS4 / MS6: 3, 4, 6).
    :param region_steps: optimiser steps of the region ensemble (hnnet only).
    :param keypoint_steps: optimiser steps of the keypoint ensemble.
    :param batch_size: images per step.
    :param lr: peak Adam learning rate (cosine decay to 5 % over each phase).
    :param weight_decay: Adam's L2 weight decay.
    :param sigma_px: eq. 1's sigma in stored-image pixels.
    :param roi_jitter: the keypoint ensemble's ROI is the labelled cell moved by up to this many cells.
    :param hflip: probability of a left-right flip of a training image.
    :param save_every: write the checkpoint (with its resume state) every this many steps.
    :param threads: torch CPU threads.
    :param device: ``cpu`` or ``cuda``.
    """

    arch: Literal["hnnet", "whole"] = "hnnet"
    stages: int = 4
    region_steps: int = 600
    keypoint_steps: int = 1200
    batch_size: int = 8
    lr: float = 2e-3
    weight_decay: float = 1e-5
    sigma_px: float = 2.0
    roi_jitter: int = 1
    hflip: float = 0.5
    save_every: int = 200
    threads: int = 1
    device: Literal["cpu", "cuda"] = "cpu"


@dataclass
class ModelRecipe:
    """The ``[model]`` table of a recipe: architecture sizes (0: the model's default).

    :param region_width: channels of the hourglass's first level.
    :param feat_channels: channels of the feature map F.
    :param width: channels of the multi-stage blocks.
    :param crop_cells: cells per side of the image crop I_R.
    :param feat_cells: cells per side of the feature crop F_R.
    :param upsample: up-sampling of I_R before the backbone.
    """

    region_width: int = 0
    feat_channels: int = 0
    width: int = 0
    crop_cells: int = 0
    feat_cells: int = 0
    upsample: int = 0

    def to_config(self) -> dict:
        return {k: v for k, v in asdict(self).items() if v}


def lr_at(step: int, total: int, lr: float) -> float:
    """Cosine decay from ``lr`` to 5 % of it over ``total`` steps."""
    f = min(1.0, step / max(total, 1))
    return lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * f)))


def _batch(data, rng: np.random.Generator, size: int, hflip: float) -> tuple[np.ndarray, np.ndarray]:
    """Images (B, H, W, 3) and keypoints (B, 2) of a random batch, some flipped left-right."""
    pick = rng.integers(0, len(data.images), size)
    imgs, xy = data.images[pick].copy(), data.xy[pick].copy()
    flip = rng.uniform(size=size) < hflip
    imgs[flip] = imgs[flip, :, ::-1]
    xy[flip, 0] = imgs.shape[2] - 1 - xy[flip, 0]  # pixel centres: column j -> W - 1 - j
    return imgs, xy


def heat_targets(cfg, xy: np.ndarray, windows) -> np.ndarray:
    """(B, H_h, W_h) eq. 1 targets of keypoints ``xy`` in their windows."""
    return np.stack([hm.gaussian_target(p, w, cfg.k, cfg.heat_hw(), cfg.sigma_px) for p, w in zip(xy, windows)])


def euclid_loss(heats, target):
    """Eq. 2 summed over stages, averaged over the batch: ``sum_t 1/2 sum_x (S - H_t)^2 / B``."""
    return 0.5 * ((heats - target[None]) ** 2).sum() / target.shape[0]


def train(data: str | Path, out: str | Path, *, cfg: TrainConfig | None = None, model_config: dict | None = None,
          seed: int = 0, split: str | None = "train", resume: bool = False, force: bool = False,
          log: Callable[[str], None] | None = None) -> dict:
    """Train HNNet (or the baseline) on the labelled images of ``split``; write ``<out>/model.pt``.

    :param data: a surgkit file with one keypoint (``synth neck``).
    :param out: run directory (``model.pt``, ``loss.csv``).
    :param cfg: the recipe's training options.
    :param model_config: further :class:`~surgkit.systems.cricothyrotomy.models.hnnet.Config` fields.
    :param seed: seeds the initialisation and every batch.
    :param split: image split to train on (None: every labelled image).
    :param resume: continue the run in ``out`` (only the step budgets, threads and device may change).
    :param force: overwrite an existing run.
    :raises SurgkitError: a bad option or file.
    """
    import torch

    from surgkit.core.device import resolve_device
    from surgkit.models import checkpoint as ckpt
    from surgkit.models import registry
    from surgkit.systems.cricothyrotomy import predict as pr
    from surgkit.systems.cricothyrotomy.hnnet_data import load_images
    from surgkit.train import distributed, engine

    cfg = cfg or TrainConfig()
    out = Path(out)
    path = out / "model.pt"
    log = log or (lambda m: None)
    payload = None
    if resume:
        payload = ckpt.load(path, expect_model=MODEL)
        saved = payload.get("train_state") or {}
        if not saved:
            raise SurgkitError("checkpoint has no training state to resume", path=path, field="train_state")
        keep = {k: getattr(cfg, k) for k in ("region_steps", "keypoint_steps", "threads", "device", "save_every")}
        cfg = TrainConfig(**{**saved["train_config"], **keep})
        seed, split, model_config = payload["seed"], payload["split"], payload["config"]
    elif path.exists() and not force:
        raise SurgkitError("run directory already has a model.pt; pass --force to overwrite or --resume", path=out)
    if min(cfg.region_steps, cfg.keypoint_steps) < 0 or cfg.batch_size < 1:
        raise SurgkitError("steps must be >= 0 and batch_size >= 1", field="keypoint_steps")
    if cfg.batch_size < distributed.world_size():
        raise SurgkitError(f"batch_size {cfg.batch_size} is smaller than the {distributed.world_size()} "
                           "torchrun processes", field="batch_size")
    device = resolve_device(cfg.device)
    world = distributed.init(device)  # one process unless started by torchrun
    device = distributed.rank_device(device)
    if not world.main:
        log = lambda m: None  # noqa: E731
    torch.set_num_threads(max(1, cfg.threads))
    ds = load_images(data, split)
    mc = {**(model_config or {}), "arch": cfg.arch, "stages": cfg.stages, "sigma_px": cfg.sigma_px,
          "image_hw": list(ds.image_hw)}
    if not resume:
        px = ds.images.reshape(-1, 3).astype(np.float64) / 255.0
        mc["image_mean"], mc["image_std"] = px.mean(0).tolist(), np.maximum(px.std(0), 1e-3).tolist()
    torch.manual_seed(seed)
    try:
        mcfg, model = registry.build(MODEL, mc)
    except (TypeError, ValueError) as e:
        raise SurgkitError(f"bad model option ({e})", path=data, field="model") from None
    model.to(device)
    phases = ([("region", cfg.region_steps)] if cfg.arch == "hnnet" else []) + [("keypoint", cfg.keypoint_steps)]
    history: list[dict] = []
    done = {"region": 0, "keypoint": 0}
    opt_state = None
    if payload is not None:
        model.load_state_dict(payload["state_dict"])
        st = payload["train_state"]
        done, history, opt_state = dict(st["done"]), list(st["history"]), st.get("optimizer")
    distributed.broadcast_weights(model)
    t_start = time.perf_counter()
    for phase, total in phases:
        sub = model.region if phase == "region" else model.keypoint
        opt = torch.optim.Adam(sub.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        if opt_state is not None and opt_state.get("phase") == phase and done[phase] < total:
            opt.load_state_dict(opt_state["state"])
        sync = distributed.GradientSync(sub, opt)
        if model.region is not None:
            model.region.train(phase == "region")
        model.keypoint.train(phase == "keypoint")
        run_loss, n_run, t0 = 0.0, 0, time.perf_counter()
        for step in range(done[phase], total):
            rng = np.random.default_rng([int(seed), 0 if phase == "region" else 1, step])
            imgs, xy = _batch(ds, rng, cfg.batch_size, cfg.hflip)
            # the RoI jitter is drawn for the whole global batch, before each rank takes its rows of it
            jit = (rng.integers(-cfg.roi_jitter, cfg.roi_jitter + 1, (len(xy), 2))
                   if phase == "keypoint" and mcfg.arch == "hnnet" else None)
            rows = distributed.shard(len(xy))  # this rank's rows of the global batch
            imgs, xy = imgs[rows], xy[rows]
            engine.set_lr(opt, lr_at(step, total, cfg.lr))
            x = model.normalise(pr.to_tensor(imgs, device))
            if phase == "region":
                logits, _ = pr.run_region(model, x)
                cells = hm.cell_of(xy, ds.image_hw, mcfg.grid)
                tgt = torch.as_tensor(cells[:, 0] * mcfg.grid + cells[:, 1], device=device)
                loss = torch.nn.functional.cross_entropy(logits.flatten(1), tgt)
            else:
                if mcfg.arch == "hnnet":
                    with torch.no_grad():
                        _, feat = pr.run_region(model, x)
                    cells = hm.cell_of(xy, ds.image_hw, mcfg.grid)
                    cells = np.clip(cells + jit[rows], 0, mcfg.grid - 1)
                    crops, fr, wins = pr.crop_inputs(model, x, feat, cells)
                    heats = model.keypoint(crops, fr)
                else:
                    wins = [hm.Window(0, 0, *ds.image_hw)] * len(x)
                    heats = model.keypoint(x)
                loss = euclid_loss(heats, torch.as_tensor(heat_targets(mcfg, xy, wins), device=device))
            if not torch.isfinite(loss):
                raise SurgkitError(f"the loss is not finite at {phase} step {step} (lower lr)", field="lr")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            sync.weight = len(rows)
            opt.step()
            run_loss, n_run = run_loss + float(loss.detach()) * len(rows), n_run + len(rows)
            done[phase] = step + 1
            if done[phase] % cfg.save_every == 0 or done[phase] == total:
                run_loss, n_run = distributed.all_sum(run_loss, n_run)
                row = {"phase": phase, "step": done[phase], "loss": run_loss / n_run, "lr": lr_at(step, total, cfg.lr),
                       "seconds": time.perf_counter() - t0}
                history.append(row)
                if world.main:  # one writer: rank 0 takes the lock and publishes
                    _save(path, model, mcfg, data, split, seed, cfg, done, history,
                          {"phase": phase, "state": opt.state_dict()}, ds, ckpt, engine, out)
                log(f"{phase} step {done[phase]}/{total}  loss {row['loss']:.4g}  ({row['seconds']:.0f} s)")
                run_loss, n_run, t0 = 0.0, 0, time.perf_counter()
    if payload is None and not history and world.main:
        _save(path, model, mcfg, data, split, seed, cfg, done, history, None, ds, ckpt, engine, out)
    losses = {ph: [h["loss"] for h in history if h["phase"] == ph] for ph in ("region", "keypoint")}
    return {"run": str(out), "model": MODEL, "arch": cfg.arch, "stages": cfg.stages, "steps": dict(done),
            "train_images": int(len(ds.images)), "split": split, "seed": int(seed),
            "first_loss": {k: v[0] for k, v in losses.items() if v}, "final_loss": {k: v[-1] for k, v in losses.items() if v},
            "parameters": int(sum(p.numel() for p in model.parameters())),
            "parameters_region": int(sum(p.numel() for p in model.region.parameters())) if model.region is not None else 0,
            "train_seconds": round(time.perf_counter() - t_start, 1), "threads": cfg.threads, "device": str(device)}


def _save(path, model, mcfg, data, split, seed, cfg, done, history, opt_state, ds, ckpt, engine, out) -> None:
    state = {"done": dict(done), "history": list(history), "train_config": asdict(cfg), "optimizer": opt_state}
    ckpt.save(path, model_name=MODEL, config=mcfg, state_dict=model.state_dict(), data_file=data, split=split,
              seed=seed, norm={"image_mean": list(mcfg.image_mean), "image_std": list(mcfg.image_std)},
              features=["rgb"], extra={"steps": dict(done), "train_config": asdict(cfg),
                                       "train_images": [int(i) for i in ds.index]},
              train_state=state, force=True)
    engine.write_csv(out / "loss.csv", history, ["phase", "step", "loss", "lr", "seconds"])
