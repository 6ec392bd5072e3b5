"""``surgkit train detector``: seed 004's Faster R-CNN, trained end to end from scratch.

Read it top to bottom: :class:`TrainConfig` holds the recipe, :func:`train` builds the data,
the model and the optimiser, then runs its epochs. The paper trains in four alternating stages
(RPN, Fast R-CNN, then each refined on the shared layers; seed 004 §2, MATLAB's schedule);
torchvision's ``FasterRCNN`` sums the RPN and head losses and trains everything at once, which
replaces that schedule.

AdamW with a linear warm-up and a cosine decay, both pure functions of the step (so ``--resume``
follows them exactly); an optional exponential moving average of the weights (validated and
kept when on). The budget of a run is its epochs; ``max_minutes`` only stops a run that has gone
wrong, and then the run fails with its last checkpoint kept. Validation (COCO mAP on the
``valid_fraction`` of the training images held out, through the same code as ``eval --metric
map``) is logged each ``valid_every`` epochs; the kept weights are the last epoch's
(``select = "last"``) or the best-scoring validated epoch's (``select = "map50"``).
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Callable, Literal

import numpy as np

from surgkit.core.errors import SurgkitError
from surgkit.systems.detection.data import AugmentConfig

MODEL = "detector"
STEM = "backbone.stem.0.0.weight"  # the first convolution, the only layer whose shape depends on the channels


@dataclass
class TrainConfig:
    """Training options of ``surgkit train detector``.

    :param epochs: passes over the training images: the run's budget.
    :param batch_size: images per step.
    :param lr: peak AdamW learning rate.
    :param weight_decay: AdamW weight decay.
    :param warmup_steps: steps of linear warm-up from 1 % of ``lr``.
    :param lr_final_frac: the cosine decay ends at this fraction of ``lr`` at the last step.
    :param ema: with > 0, validate and keep an exponential moving average of the weights with this
        decay per step; 0: the raw weights.
    :param depth: feed depth (metres) as a 4th input channel (the file must have depth maps).
    :param valid_fraction: share of the training split's images held out to validate (0: none).
    :param valid_every: validate every this many epochs (and after the last).
    :param select: ``last`` keeps the last epoch's weights; ``map50`` the validated epoch with the
        best mAP@0.5 (needs ``valid_fraction > 0``).
    :param grad_clip: clip the gradient norm to this (0: no clipping); steadies the first steps
        of a network trained from scratch.
    :param workers: DataLoader worker processes (0: decode in the training process).
    :param threads: torch CPU threads (1 when another job holds the other core; alone on a 2-core machine,
        2 ran a step 1.45x faster than 1).
    :param max_minutes: a safety net, not a budget: when the next epoch would overrun this
        wall-clock limit the run stops, keeps its last checkpoint and fails (0: none).
    :param device: ``cpu`` or ``cuda``.
    """

    epochs: int = 12
    batch_size: int = 8
    lr: float = 2e-3
    weight_decay: float = 1e-4
    warmup_steps: int = 100
    lr_final_frac: float = 0.02
    ema: float = 0.0
    depth: bool = False
    valid_fraction: float = 0.05
    valid_every: int = 4
    select: Literal["last", "map50"] = "last"
    grad_clip: float = 10.0
    workers: int = 0
    threads: int = 1
    max_minutes: float = 0.0
    device: Literal["cpu", "cuda"] = "cpu"


@dataclass
class ModelRecipe:
    """The ``[model]`` table of a recipe: the detector's options as TOML scalars (empty: the default).

    :param widths: channels of the stem and the stages at strides 4, 8, 16, e.g. ``"32,64,128,256"``.
    :param blocks: residual blocks of the stages at strides 4, 8, 16, e.g. ``"1,1,1"``.
    :param anchor_sizes: anchor sqrt-areas (px) per pyramid level, levels split by ``/``: ``"32,45/64,90"``.
    :param fpn_channels: channels of the feature pyramid (0: default).
    :param representation: width of the RoI head's layers (0: default).
    :param min_size: resize target of the shorter side in px (0: default 128).
    :param max_size: cap of the longer side in px (0: default 128).
    :param rpn_post_nms_test: proposals kept at inference (0: default).
    :param roi_batch: proposals sampled per image for the RoI head's loss (0: default).
    :param roi_positive_fraction: most share of those that overlap an object (0: default 0.25).
    :param detections_per_img: most detections per image (0: default).
    """

    widths: str = ""
    blocks: str = ""
    anchor_sizes: str = ""
    fpn_channels: int = 0
    representation: int = 0
    min_size: int = 0
    max_size: int = 0
    rpn_post_nms_test: int = 0
    roi_batch: int = 0
    roi_positive_fraction: float = 0.0
    detections_per_img: int = 0

    def to_config(self) -> dict:
        """The options that were set, as :class:`~surgkit.systems.detection.models.detector.Config` keywords."""
        def ints(text: str, name: str) -> list[int]:
            try:
                return [int(v) for v in text.split(",") if v.strip()]
            except ValueError:
                raise SurgkitError(f"expected comma-separated integers, got {text!r}", field=f"model.{name}") from None

        out: dict = {}
        for name in ("widths", "blocks"):
            if getattr(self, name):
                out[name] = ints(getattr(self, name), name)
        if self.anchor_sizes:
            out["anchor_sizes"] = [ints(level, "anchor_sizes") for level in self.anchor_sizes.split("/")]
        for name in ("fpn_channels", "representation", "min_size", "max_size", "rpn_post_nms_test", "roi_batch",
                     "roi_positive_fraction", "detections_per_img"):
            if getattr(self, name):
                out[name] = getattr(self, name)
        return out


def lr_at(step: int, cfg: TrainConfig, total_steps: int) -> float:
    """Learning rate of ``step`` (0-based): linear warm-up, then cosine from ``lr`` to ``lr * lr_final_frac``."""
    if step < cfg.warmup_steps:
        return cfg.lr * (0.01 + 0.99 * step / max(cfg.warmup_steps, 1))
    f = min(1.0, (step - cfg.warmup_steps) / max(total_steps - cfg.warmup_steps, 1))
    lo = cfg.lr * cfg.lr_final_frac
    return lo + 0.5 * (cfg.lr - lo) * (1 + math.cos(math.pi * f))


def _holdout(items: list, frac: float, seed: int) -> tuple[list, list]:
    if frac <= 0 or len(items) < 2:
        return list(items), []
    rng = np.random.default_rng(seed + 104729)
    k = max(1, int(round(frac * len(items))))
    pick = set(rng.choice(len(items), size=k, replace=False).tolist())
    return [x for j, x in enumerate(items) if j not in pick], [x for j, x in enumerate(items) if j in pick]


def _rgb_of(mc: dict, in_ch: int, path: str | Path | None) -> dict:
    """The model options that take an RGB-D run's architecture to ``in_ch`` = 3 channels (nothing else changes).

    Pre-training with depth and fine-tuning on photographs without it keeps the RGB channels' normalisation;
    the other way round (RGB to RGB-D) has no depth statistics to start from and is refused.
    """
    have = int(mc.get("in_channels", in_ch))
    if have == in_ch:
        return {}
    if have == 4 and in_ch == 3:
        return {"in_channels": 3, "image_mean": list(mc["image_mean"])[:3], "image_std": list(mc["image_std"])[:3]}
    raise SurgkitError(f"--init-from a {have}-channel run cannot start a {in_ch}-channel one", path=path,
                       field="in_channels")


def config_from_saved(saved: dict, path: Path | None = None) -> TrainConfig:
    """The :class:`TrainConfig` a checkpoint stored (``--resume``)."""
    try:
        return TrainConfig(**saved)
    except TypeError as e:
        raise SurgkitError(f"the run's training options do not fit this version ({e})", path=path,
                           field="train_config") from None


def train(data: str | Path, out: str | Path, *, cfg: TrainConfig | None = None, augment: AugmentConfig | None = None,
          model_config: dict | None = None,
          seed: int = 0, split: str | None = "train", resume: bool = False, force: bool = False,
          init_from: str | Path | None = None, log: Callable[[str], None] | None = None) -> dict:
    """Train the detector on the images of ``split``; write ``<out>/model.pt`` and loss curves.

    :param data: surgkit HDF5 file with boxes (``synth conveyor``, ``ingest images --labels ...``).
    :param out: run directory.
    :param cfg: the recipe's training options.
    :param augment: the ``transforms.v2`` augmentation of the training images (default :class:`AugmentConfig`).
    :param model_config: the model's options (:class:`surgkit.systems.detection.models.detector.Config`).
    :param seed: seeds the initialisation, the validation hold-out and the batch order.
    :param split: image split to train on (None: every annotated image).
    :param resume: continue the run in ``out`` exactly (only ``epochs``, ``max_minutes``, ``threads``
        and ``device`` may change).
    :param force: overwrite an existing run.
    :param init_from: start from this detector run's weights (pre-training, e.g. on the conveyor set);
        the model's architecture is taken from it, its classes from ``data``.
    :param log: called with one line per epoch.
    :raises SurgkitError: for a bad option or file, and when ``max_minutes`` stopped the run.
    """
    import torch
    from torch.utils.data import DataLoader

    from surgkit.core.device import resolve_device
    from surgkit.data.image_dataset import collate
    from surgkit.models import checkpoint as ckpt
    from surgkit.models import registry
    from surgkit.systems.detection import data as ddata
    from surgkit.systems.detection.predict import score_items
    from surgkit.train import distributed, engine

    cfg = cfg or TrainConfig()
    augment = augment or AugmentConfig()
    out = Path(out)
    model_path = out / "model.pt"
    log = log or (lambda m: None)
    state = payload = None
    if resume:
        payload = ckpt.load(model_path, expect_model=MODEL)
        state = payload.get("train_state")
        if not state:
            raise SurgkitError("checkpoint has no training state to resume", path=model_path, field="train_state")
        cfg = replace(config_from_saved(state["train_config"], model_path), epochs=cfg.epochs, max_minutes=cfg.max_minutes,
                      threads=cfg.threads, device=cfg.device)
        seed, split, model_config = payload["seed"], payload["split"], payload["config"]
        augment = AugmentConfig(**payload["extra"]["augment"])
    elif model_path.exists() and not force:
        raise SurgkitError("run directory already has a model.pt; pass --force to overwrite or --resume", path=out)
    if cfg.select == "map50" and cfg.valid_fraction <= 0:
        raise SurgkitError("select = 'map50' needs valid_fraction > 0", field="select")
    if cfg.epochs < 1 or cfg.batch_size < 1:
        raise SurgkitError("epochs and batch_size must be >= 1", field="epochs")
    if cfg.batch_size < distributed.world_size():
        raise SurgkitError(f"batch_size {cfg.batch_size} is smaller than the {distributed.world_size()} torchrun "
                           "processes", field="batch_size")
    device = resolve_device(cfg.device)
    world = distributed.init(device)  # one process unless started by torchrun
    device = distributed.rank_device(device)
    if not world.main:
        log = lambda m: None  # noqa: E731
    torch.set_num_threads(max(1, cfg.threads))

    items = ddata.split_items(data, split)
    names = ddata.class_names(data, items[0][0])
    train_items, valid_items = _holdout(items, cfg.valid_fraction, seed)
    if resume:
        train_items = [tuple(x) for x in payload["extra"]["train_images"]]
        valid_items = [tuple(x) for x in payload["extra"]["valid_images"]]
    init = None
    mc = dict(model_config or {})
    if init_from is not None and not resume:
        init = ckpt.load(init_from, expect_model=MODEL)
        mc = {**init["config"], **mc}
    mc.update(num_classes=len(names), class_names=names)
    in_ch = 4 if cfg.depth else 3
    if init is not None and "in_channels" not in (model_config or {}):
        mc.update(_rgb_of(mc, in_ch, init.get("path")))
    if int(mc.get("in_channels", in_ch)) != in_ch:
        raise SurgkitError(f"model.in_channels = {mc['in_channels']} but depth = {cfg.depth} gives {in_ch} channels",
                           field="in_channels")
    mc["in_channels"] = in_ch
    if not resume and init is None:  # normalisation measured on the training images, stored in the model
        mean, std = ddata.channel_stats(data, train_items, cfg.depth, seed=seed)
        mc.setdefault("image_mean", mean)
        mc.setdefault("image_std", std)
    torch.manual_seed(seed)
    try:
        mcfg, model = registry.build(MODEL, mc)
    except (TypeError, ValueError) as e:
        raise SurgkitError(f"bad model option ({e})", field="model") from None
    if init is not None:
        own = model.state_dict()
        # the box predictor's rows are per class: a set with other classes keeps only the layers that fit
        fit = {k: v for k, v in init["state_dict"].items() if k in own and own[k].shape == v.shape}
        src = init["state_dict"].get(STEM)
        if src is not None and STEM not in fit and src.shape[1] > own[STEM].shape[1]:
            fit[STEM] = src[:, :own[STEM].shape[1]]  # RGB-D pre-training, RGB fine-tuning: the RGB filters carry over
        model.load_state_dict(fit, strict=False)
        log(f"init from {init.get('path')}: {len(fit)}/{len(own)} tensors")
    model.to(device)

    ds = ddata.make_dataset(data, train_items, depth=cfg.depth, augment=augment)
    gen = torch.Generator().manual_seed(seed)
    loader = DataLoader(ds, batch_size=cfg.batch_size, shuffle=True, collate_fn=collate, num_workers=cfg.workers,
                        generator=gen, drop_last=len(ds) > cfg.batch_size, persistent_workers=cfg.workers > 0)
    steps_per_epoch = len(loader)
    total = steps_per_epoch * cfg.epochs
    params = [p for p in model.parameters() if p.requires_grad]
    decay = [p for p in params if p.ndim > 1]
    no_decay = [p for p in params if p.ndim <= 1]  # no decay on norms and biases
    opt = torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay},
                             {"params": no_decay, "weight_decay": 0.0}], lr=cfg.lr)
    sync = distributed.GradientSync(model, opt)
    ema = engine.EMA(model, opt, cfg.ema) if cfg.ema > 0 else None
    selector = engine.Selector("max", initial_state=model.state_dict())
    history: list[dict] = []
    epoch0 = 0
    if state is not None:
        epoch0, history = engine.restore_train_state(state, optimizer=opt, model=model, selector=selector, ema=ema,
                                                     device=device, path=model_path)
        gen.set_state(state["loader_rng"])
    distributed.broadcast_weights(model)

    def kept_weights() -> dict:
        if cfg.select == "map50":
            return selector.best_state
        return {k: v.detach().clone() for k, v in (ema.weights if ema is not None else model.state_dict()).items()}

    def save(epoch: int) -> None:
        if not world.main:  # one writer: rank 0 takes the lock and publishes
            return
        ts = engine.train_state(epoch=epoch, history=history, optimizer=opt, model=model, selector=selector,
                                ema=ema, device=device, train_config=asdict(cfg), loader_rng=gen.get_state())
        extra = {"train_images": [list(x) for x in train_items], "valid_images": [list(x) for x in valid_items],
                 "train_config": asdict(cfg), "augment": asdict(augment), "steps": epoch * steps_per_epoch, "best_epoch": selector.best_epoch,
                 "train_seconds": float(sum(h["seconds"] for h in history)),
                 "init_from": None if init is None else init.get("path"), "class_names": names}
        ckpt.save(model_path, model_name=MODEL, config=mcfg, state_dict=kept_weights(), data_file=data, split=split,
                  seed=seed, norm={"image_mean": list(mcfg.image_mean), "image_std": list(mcfg.image_std)},
                  features=["rgb", "depth"] if cfg.depth else ["rgb"], extra=extra, train_state=ts, force=True)
        cols = ["epoch", "lr", "loss", "loss_classifier", "loss_box_reg", "loss_objectness", "loss_rpn_box_reg",
                "valid_map50", "valid_map", "seconds", "cpu_seconds"]
        engine.write_csv(out / "loss.csv", history, cols)
        engine.plot_curves(out / "loss.png", history, [engine.Curve("loss", "training loss", "tab:red")],
                           ylabel="loss (sum of the four)", logy=True)

    if world.main:
        out.mkdir(parents=True, exist_ok=True)
    budget = engine.TimeBudget(cfg.max_minutes)
    out_of_time = None
    for epoch in range(epoch0 + 1, cfg.epochs + 1):
        if budget.would_overrun(epoch - epoch0 - 1):
            out_of_time = epoch
            break
        t0, c0 = time.perf_counter(), time.process_time()
        model.train()
        sums: dict[str, float] = {}
        n = 0
        for b, (imgs, targets) in enumerate(loader):
            step = (epoch - 1) * steps_per_epoch + b
            lr = lr_at(step, cfg, total)
            engine.set_lr(opt, lr)
            # every rank loads (and augments, from the shared stream) the global batch, then fits its images of it
            rows = distributed.shard(len(imgs))
            imgs = [imgs[i].to(device) for i in rows]
            targets = [targets[i] for i in rows]
            targets = [{"boxes": t["boxes"].as_subclass(torch.Tensor).to(device), "labels": t["labels"].to(device)}
                       for t in targets]
            losses = model(imgs, targets)
            loss = sum(losses.values())
            if not torch.isfinite(loss):
                raise SurgkitError(f"the loss is not finite at step {step} (lower lr)", field="lr")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            sync.weight = len(rows)
            sync.reduce()  # the mean gradient is the one clipped
            if cfg.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
            opt.step()
            for k, v in losses.items():
                sums[k] = sums.get(k, 0.0) + float(v.detach())
            sums["loss"] = sums.get("loss", 0.0) + float(loss.detach())
            n += 1
        row = {"epoch": epoch, "lr": lr, **{k: v / max(n, 1) for k, v in sums.items()}}
        improved = False
        if valid_items and (epoch % cfg.valid_every == 0 or epoch == cfg.epochs):
            with engine.averaged(ema):
                sc = score_items(model, data, valid_items, depth=cfg.depth, device=device)
                row.update(valid_map50=sc["map50"], valid_map=sc["map"])
                improved = selector.update(sc["map50"], epoch, model.state_dict())
        row["seconds"] = time.perf_counter() - t0
        row["cpu_seconds"] = time.process_time() - c0  # without the waits for a core that other jobs hold
        history.append(row)
        log(engine.format_epoch(epoch, cfg.epochs, {k: v for k, v in row.items() if k != "epoch"}, improved))
        save(epoch)
    if out_of_time is not None:
        raise SurgkitError(f"stopped before epoch {out_of_time} of {cfg.epochs}: it would overrun max_minutes "
                           f"{cfg.max_minutes:g}, so the result would depend on this machine's speed; the checkpoint "
                           f"of epoch {out_of_time - 1} is kept (continue it with --resume)", path=out,
                           field="max_minutes")
    if not history:
        raise SurgkitError("no epochs ran (the run had already finished; raise epochs to continue)", path=out,
                           field="epochs")
    last = history[-1]
    return {"run": str(out), "model": MODEL, "epochs": last["epoch"], "steps": last["epoch"] * steps_per_epoch,
            "steps_per_epoch": steps_per_epoch, "train_images": len(train_items), "valid_images": len(valid_items),
            "final_loss": last["loss"], "valid_map50": last.get("valid_map50"), "valid_map": last.get("valid_map"),
            "best_epoch": selector.best_epoch, "select": cfg.select, "depth": cfg.depth,
            "train_seconds": float(sum(h["seconds"] for h in history)),
            "train_cpu_seconds": float(sum(h.get("cpu_seconds", 0.0) for h in history)), "threads": cfg.threads,
            "parameters": int(sum(p.numel() for p in model.parameters())), "device": str(device), "split": split}
