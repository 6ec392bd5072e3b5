"""Training of the seed 000 camera networks (dense and GRU): one loop for both.

Read it top to bottom: :class:`TrainConfig` holds the options, :func:`train` builds the
data, model and optimiser, then runs the epochs. What differs between the two networks
(samples, batches, validation) is a task of :mod:`surgkit.systems.camera.tasks`; the GRU's
batch sources (teacher-forced, DAgger, closed loop) are in :mod:`surgkit.systems.camera.batches`;
what every trainer repeats (lr schedule, weight averaging, selection with patience, resume
state, curves, the wall-clock safety net) comes from :mod:`surgkit.train.engine`.

Adam; the kept epoch is the one with the best validation score, the loss or (GRU,
``select='rollout'``) the free run over whole validation episodes; early stopping after
``patience`` epochs without a better one (seed 000 §3.3-3.4). The budget of a run is its
epochs, never the wall clock: ``max_minutes`` only stops a run that has gone wrong, and then
the run fails (:class:`SurgkitError`) with its last checkpoint kept.
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Literal

import numpy as np

from surgkit.core.errors import SurgkitError
from surgkit.systems.camera.data import load_episodes, resolve_splits
from surgkit.systems.camera.losses import LOSS_UNITS, LOSSES, loss_mm
from surgkit.systems.camera.rollouts import free_rollout_mm
from surgkit.systems.camera.teacher import episode_keyhole

ROLLOUT_LABELS = ("gap", "expert", "expert-run")


@dataclass
class TrainConfig:
    """Training options (defaults: the paper's, except where the docs say otherwise).

    :param lr: Adam learning rate (paper: 1e-5).
    :param lr_final: with > 0, the rate decays geometrically from ``lr`` at epoch 1 to this at
        ``epochs`` (a function of the epoch alone, so ``--resume`` follows it exactly); 0: constant.
    :param epochs: most epochs to run (early stopping usually ends sooner): the run's budget.
    :param batch_size: samples per step: frames (dense) or 6 s segments (GRU) (paper: 50).
    :param patience: epochs without a better validation score before stopping (paper: 10).
    :param normalize: standardise inputs (and dense targets) with training-split statistics.
    :param windows_per_epoch: training targets drawn per epoch (0: every training frame once).
    :param valid_windows: most validation targets scored per epoch (fixed subset; 0: all).
    :param segment_len: GRU segment length in rows (state carried through it).
    :param tbptt: GRU back-propagation chunk in rows (state detached between chunks); also the
        closed-loop chunk of ``expert-run``.
    :param rollout_p: fraction of GRU segments (after the first epoch; from the first when
        fine-tuning) drawn from the rollout source (:mod:`surgkit.systems.camera.batches`).
    :param rollout_batch_size: GRU segments per rollout batch (0: ``batch_size``). A closed loop
        runs one row at a time, so its cost per tick hardly grows with the batch: 64 segments
        cost about 1.3x what 16 do. ``expert-run`` fits such a batch at once; a DAgger rollout
        is split into ``batch_size`` fits.
    :param rollout_gain: ``gap``: fraction of the gap to the recording the label closes per tick.
    :param rollout_leash_mm: the free run is kept within this distance of the recording (mm).
    :param rollout_label: the rollout source: ``gap`` (the recorded step plus ``rollout_gain`` of
        the gap back to the recording; any recording), ``expert`` (what the autocamera would command
        from the model's own camera; autocamera episodes of a synth file) or ``expert-run``
        (closed loop: gradients through the model's own feedback, each ``tbptt`` chunk matched to
        the autocamera's run from the model's state).
    :param rollout_weight: ``expert-run``: loss weight of the closed-loop batches.
    :param rollout_noise_mm: ``expert-run``: std of the white noise on the fed-back ECM history
        (the synthetic recordings carry 0.02 mm), so closed-loop and recorded inputs look alike.
    :param start_p: fraction of GRU training segments (teacher-forced and rollout) that start at
        their episode's first frame, from the cold, padded state the policies start in. Uniform
        starts score an episode's first second about 1 % as often as its middle, yet a free run
        carries any error made there (a zoom before the teacher's 0.3 s stillness timer has run)
        to the episode's end.
    :param active_weight: GRU loss weight of frames where the teacher acts (``teacher_active``:
        re-aim or zoom); 1 is plain MSE. These few frames are where copying the history fails.
    :param loss: ``mse`` (the paper's) or ``euclid``: the mean Euclidean distance per frame,
        the quantity the scores report (:func:`surgkit.systems.camera.losses.frame_loss`).
    :param ema: with > 0, validate and keep an exponential moving average of the weights,
        updated after every optimizer step with this decay (Polyak averaging); 0: the raw weights.
    :param select: which validation score picks the kept epoch (and drives ``patience``):
        ``loss`` or (GRU) ``rollout``: the mean distance of a free run over whole autocamera
        validation episodes to their recorded ECM (:func:`free_rollout_mm`, eval's ``rollout``
        score on validation episodes). The loss mixes teacher-forced and leashed 6 s free runs;
        it does not see the drift a whole minute integrates.
    :param select_from: the first epoch that may be kept; earlier epochs are trained and their
        validation loss logged, but not scored or kept. With ``select='rollout'`` this skips the
        free runs (a serial pass over every validation episode, about a fifth of an epoch) of the
        epochs that are never kept: the recipe's free runs keep an epoch from the last third.
    :param max_minutes: a safety net, not a budget: when the next epoch would overrun this
        wall-clock limit the run stops, keeps its last checkpoint and fails (0: none).
    :param threads: torch CPU threads.
    :param device: ``cpu`` or ``cuda``: where the model and its batches live.
    """

    lr: float = 1e-5
    lr_final: float = 0.0
    epochs: int = 1000
    batch_size: int = 50
    patience: int = 10
    normalize: bool = False
    windows_per_epoch: int = 0
    valid_windows: int = 100_000
    segment_len: int = 600
    tbptt: int = 50
    rollout_p: float = 0.5
    rollout_batch_size: int = 0
    rollout_gain: float = 0.1
    rollout_leash_mm: float = 3.0
    rollout_label: Literal["gap", "expert", "expert-run"] = "gap"
    rollout_weight: float = 1.0
    rollout_noise_mm: float = 0.0
    start_p: float = 0.0
    active_weight: float = 1.0
    loss: Literal["mse", "euclid"] = "mse"
    ema: float = 0.0
    select: Literal["loss", "rollout"] = "loss"
    select_from: int = 1
    max_minutes: float = 0.0
    threads: int = 1
    device: Literal["cpu", "cuda"] = "cpu"


# options of older checkpoints that no recipe used, with the value under which each did nothing;
# a run stored with that value (or with a setting of a feature that was off) still resumes
_RETIRED = {"ecm_noise_p": 0.0, "rollout_kicks": 0.0, "restart_p": 0.0, "warp_p": 0.0, "decision_weight": 1.0,
            "expert_weights": "recording", "loss_frame": "tip", "select_episodes": 0}
_RETIRED_SETTINGS = ("ecm_noise_mm", "ecm_noise_jitter_mm", "restart_mm")


def config_from_saved(saved: dict, path: Path | None = None) -> TrainConfig:
    """The :class:`TrainConfig` a checkpoint's ``train_config`` stored (``--resume``).

    :raises SurgkitError: the run used an option this version no longer has.
    """
    known = {f.name for f in fields(TrainConfig)}
    for k, v in saved.items():
        if k not in known and k not in _RETIRED_SETTINGS and _RETIRED.get(k, object()) != v:
            raise SurgkitError(f"the run used the option {k}={v!r}, which this version no longer has; "
                               "retrain with --force", path=path, field="train_state.train_config")
    return TrainConfig(**{k: v for k, v in saved.items() if k in known})


def check_config(cfg: TrainConfig, model_name: str) -> None:
    """One-line errors for option values :func:`train` cannot run."""
    if cfg.loss not in LOSSES:
        raise SurgkitError(f"must be one of {', '.join(LOSSES)}, got {cfg.loss!r}", field="--loss")
    if not 0.0 <= cfg.ema < 1.0:
        raise SurgkitError(f"must be in [0, 1), got {cfg.ema!r}", field="--ema")
    if cfg.rollout_label not in ROLLOUT_LABELS:
        raise SurgkitError(f"must be 'gap', 'expert' or 'expert-run', got {cfg.rollout_label!r}",
                           field="--rollout-label")
    if not 0.0 <= cfg.start_p <= 1.0:
        raise SurgkitError(f"must be in [0, 1], got {cfg.start_p!r}", field="--start-p")
    if cfg.select not in ("loss", "rollout"):
        raise SurgkitError(f"must be 'loss' or 'rollout', got {cfg.select!r}", field="--select")
    if not 1 <= cfg.select_from <= cfg.epochs:
        raise SurgkitError(f"must be between 1 and --epochs ({cfg.epochs}), got {cfg.select_from!r}",
                           field="--select-from")
    if cfg.select == "rollout" and model_name != "gru":
        raise SurgkitError("--select rollout scores a GRU's free run; the dense network has no ECM history",
                           field="--select")


def best_scores(history: list[dict], best_epoch: int, best: float, select: str) -> dict:
    """The kept epoch's validation loss (and, with ``select='rollout'``, its free-run score)."""
    if select == "loss":
        return {"best_valid_loss": best}
    h = next((h for h in history if h["epoch"] == best_epoch), {})
    return {"best_valid_loss": h.get("valid_loss"), "best_valid_rollout_mm": best}


CSV_COLUMNS = ("epoch", "lr", "train_loss", "valid_loss", "valid_mm", "valid_rollout_mm", "windows_per_s", "seconds")


def write_curves(out: Path, history: list[dict], model_name: str, loss: str = "mse") -> None:
    """``loss.csv`` (one row per epoch) and ``loss.png`` (train and validation loss, seed 000 Figs. 4/8)."""
    from surgkit.train import engine

    cols = [c for c in CSV_COLUMNS if c != "valid_rollout_mm" or any(c in h for h in history)]
    engine.write_csv(out / "loss.csv", history, cols)
    engine.plot_curves(out / "loss.png", history, [engine.Curve("train_loss", "train", "tab:red"),
                                                   engine.Curve("valid_loss", "validation", "tab:blue")],
                       ylabel="MSE (m$^2$)" if loss == "mse" else "mean distance (m)",
                       title=f"{model_name}: train and validation loss", logy=True, figsize=(6, 4))


def train(model_name: str, data: str | Path, out: str | Path, *, seed: int = 0, split: str | None = None,
          cfg: TrainConfig | None = None, resume: bool = False, force: bool = False,
          model_config: dict | None = None, log=None, init_from: str | Path | None = None) -> dict:
    """Train ``dense`` or ``gru`` on ``data``; write ``<out>/model.pt`` and loss curves; return a summary.

    :param seed: seeds the initialisation, the split of a file without one, sampling and noise.
    :param split: training split (its ``...valid`` partner validates); None: the model's default.
    :param resume: continue the run in ``out`` exactly (only the epochs, ``max_minutes`` and the
        device may change).
    :param model_config: the model's options (``input_frame``, ``out_axes``, ...).
    :param log: called with one line per epoch.
    :param init_from: fine-tune: start from this run's kept weights, model options and statistics.
    :raises SurgkitError: for a bad option or file, and when ``max_minutes`` stopped the run.
    """
    import torch

    from surgkit.core.device import resolve_device
    from surgkit.models import checkpoint as ckpt
    from surgkit.models import registry
    from surgkit.systems.camera.tasks import DenseTask, GRUTask
    from surgkit.train import distributed, engine

    if model_name not in ("dense", "gru"):
        raise SurgkitError(f"unknown camera model {model_name!r}; choose dense or gru", field="model")
    cfg = cfg or TrainConfig()
    out = Path(out)
    model_path = out / "model.pt"
    state = payload = None
    if resume and not model_path.exists():  # killed before its first checkpoint: start from the beginning
        resume = False
    if resume:
        payload = ckpt.load(model_path, expect_model=model_name)
        from surgkit.train.resume import check_data

        check_data(payload, data, model_path)
        state = payload.get("train_state")
        if not state:
            raise SurgkitError("checkpoint has no training state to resume", path=model_path, field="train_state")
        cfg = replace(config_from_saved(state["train_config"], model_path), epochs=cfg.epochs,
                      max_minutes=cfg.max_minutes, device=cfg.device)
        seed, split = payload["seed"], payload["split"]
        model_config = payload["config"]
    elif model_path.exists() and not force:
        raise SurgkitError("run directory already has a model.pt; pass --force to overwrite or --resume", path=out)
    device = resolve_device(cfg.device)
    world = distributed.init(device)  # one process unless started by torchrun
    device = distributed.rank_device(device)
    torch.set_num_threads(max(1, cfg.threads))
    log = log if log is not None and world.main else (lambda msg: None)
    init = None
    if init_from is not None and not resume:  # fine-tune: start from another run's best weights
        init = ckpt.load(init_from, expect_model=model_name)
        model_config = init["config"]

    torch.manual_seed(seed)
    try:
        mcfg, model = registry.build(model_name, model_config or {})
    except (TypeError, ValueError) as e:
        raise SurgkitError(f"bad model option ({e})", field="model") from None
    train_ids, valid_ids, split_name = resolve_splits(data, model_name, split, seed)
    if resume:
        train_ids, valid_ids = payload["extra"]["train_episodes"], payload["extra"]["valid_episodes"]
    check_config(cfg, model_name)
    # the expert is the autocamera: its labels need the teacher's own command stream
    expert = model_name == "gru" and cfg.rollout_label != "gap" and cfg.rollout_p > 0
    extras = (("teacher_active",) if cfg.active_weight != 1.0 else ()) + (("ecm_cmd_m",) if expert else ())
    tr_eps = load_episodes(data, train_ids, extras=extras)
    va_eps = load_episodes(data, valid_ids, extras=("ecm_cmd_m",) if expert else ())
    if expert and not all(any(e.operator == "autocamera" for e in eps) for eps in (tr_eps, va_eps)):
        raise SurgkitError("--rollout-label expert needs autocamera episodes in both training and validation "
                           "splits", path=data, field="operator")
    sel_eps = [e for e in va_eps if e.operator == "autocamera"]
    if cfg.select == "rollout" and not sel_eps:
        raise SurgkitError("--select rollout needs autocamera episodes in the validation split", path=data,
                           field="operator")

    rng = np.random.default_rng(seed)
    if model_name == "dense":
        task = DenseTask(model, cfg, tr_eps, va_eps)
    else:
        task = GRUTask(model, cfg, tr_eps, va_eps, expert=expert, keyhole=episode_keyhole(tr_eps[0]) if expert else None,
                       fine_tune=init is not None, seed=seed, data_path=data)
    norm = task.norm
    with torch.no_grad():
        for k, v in norm.items():
            getattr(model, k).copy_(torch.tensor(v))
    if init is not None:
        try:
            model.load_state_dict(init["state_dict"])
        except Exception as e:
            raise SurgkitError(f"weights do not fit the model ({e.__class__.__name__})", path=init.get("path"),
                               field="--init-from") from None
        norm = init.get("norm") or {}  # the weights were trained with these statistics: keep them
    model.to(device)
    distributed.broadcast_weights(model)

    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    task.sync = distributed.GradientSync(model, opt)  # a pre-step hook: the EMA (post-step) averages synced steps
    ema = engine.EMA(model, opt, cfg.ema) if cfg.ema > 0 else None  # the average is validated and kept
    selector = engine.Selector("min", cfg.patience, initial_state=model.state_dict())
    history: list[dict] = []
    epoch0 = 0
    if state is not None:
        epoch0, history = engine.restore_train_state(state, optimizer=opt, model=model, selector=selector, ema=ema,
                                                     np_rng=rng, device=device, path=model_path)
    # a fixed validation subset, drawn from its own seed so resume and epoch count do not change it
    task.setup_validation(np.random.default_rng(seed + 7919), device)

    def valid_loss() -> float:
        with engine.averaged(ema):  # the weights that would be kept
            return task.valid_loss()

    def valid_rollout() -> float:
        with engine.averaged(ema):
            return free_rollout_mm(model, sel_eps)[0]

    n_target = cfg.windows_per_epoch or task.n_train_total
    summary_extra = {"train_episodes": list(train_ids), "valid_episodes": list(valid_ids),
                     "train_config": asdict(cfg), "n_train_frames": int(task.n_train_total),
                     "init_from": payload["extra"].get("init_from") if resume else
                     (None if init is None else init.get("path"))}

    def save(epoch: int) -> None:
        if not world.main:  # one writer: rank 0 takes the lock and publishes
            return
        # the curves first, the checkpoint last: a kill between the two leaves the previous
        # checkpoint, and --resume reruns this epoch and writes both again; in the other order a
        # kill after the last checkpoint would leave curves a finished run never rewrites
        write_curves(out, history, model_name, cfg.loss)
        ts = engine.train_state(epoch=epoch, history=history, optimizer=opt, model=model, selector=selector,
                                ema=ema, np_rng=rng, device=device, train_config=asdict(cfg))
        extra = dict(summary_extra, best_epoch=selector.best_epoch, loss=cfg.loss, select=cfg.select,
                     **best_scores(history, selector.best_epoch, selector.best, cfg.select),
                     valid_persistence_loss=task.valid_zero,
                     windows_per_s=history[-1]["windows_per_s"] if history else None)
        ckpt.save(model_path, model_name=model_name, config=mcfg, state_dict=selector.best_state, data_file=data,
                  split=split_name, seed=seed, norm=norm or None, features=task.features, extra=extra,
                  train_state=ts, force=True)

    if world.main:
        out.mkdir(parents=True, exist_ok=True)
    if not resume and world.main:  # --force: the old run's model.pt must not be resumed after this run is killed early
        model_path.unlink(missing_ok=True)
    model.train()
    budget = engine.TimeBudget(cfg.max_minutes)
    out_of_time = None
    unit = LOSS_UNITS[cfg.loss]
    for epoch in range(epoch0 + 1, cfg.epochs + 1):
        if selector.stopped:
            break
        if budget.would_overrun(epoch - epoch0 - 1):
            out_of_time = epoch
            break
        t0 = time.perf_counter()
        lr_now = engine.geometric_lr(epoch, lr=cfg.lr, lr_final=cfg.lr_final, epochs=cfg.epochs)
        engine.set_lr(opt, lr_now)
        tot, cnt, n_windows = task.train_epoch(opt, rng, epoch, n_target)
        tot, cnt = distributed.all_sum(tot, cnt)  # each rank fitted its rows of every batch
        t_train = time.perf_counter() - t0
        vl = valid_loss()
        candidate = epoch >= cfg.select_from
        vr = valid_rollout() if cfg.select == "rollout" and candidate else None
        improved = candidate and selector.update(vl if cfg.select == "loss" else vr, epoch,
                                                 model.state_dict() if ema is None else ema.weights)
        history.append({"epoch": epoch, "lr": lr_now, "train_loss": tot / max(cnt, 1), "valid_loss": vl,
                        "valid_mm": loss_mm(vl, cfg.loss), "windows_per_s": n_windows / t_train,
                        "seconds": time.perf_counter() - t0, **({} if vr is None else {"valid_rollout_mm": vr})})
        vz = task.valid_zero
        log(f"epoch {epoch} (lr {lr_now:.2g}): train {tot / max(cnt, 1):.3g} {unit}, valid {vl:.3g} {unit} "
            f"({loss_mm(vl, cfg.loss):.3f} mm {'rms' if cfg.loss == 'mse' else 'mean'}), "
            + ("" if vr is None else f"free run {vr:.2f} mm, ")
            + f"{n_windows / t_train:,.0f} windows/s"
            + (f" (persistence {vz:.3g})" if vz is not None else "") + ("  *" if improved else ""))
        save(epoch)
    if out_of_time is not None:
        raise SurgkitError(f"stopped before epoch {out_of_time} of {cfg.epochs}: it would overrun --max-minutes "
                           f"{cfg.max_minutes:g}, so the result would depend on this machine's speed; the checkpoint "
                           f"of epoch {out_of_time - 1} is kept (continue it with --resume and a larger "
                           "--max-minutes)", path=out, field="--max-minutes")
    if not history:
        raise SurgkitError("no epochs ran (the run had already finished; raise --epochs to continue)", path=out,
                           field="--epochs")
    return {"run": str(out), "model": model_name, "epochs": history[-1]["epoch"], "best_epoch": selector.best_epoch,
            "loss": cfg.loss, **best_scores(history, selector.best_epoch, selector.best, cfg.select),
            "select": cfg.select, "early_stopped": bool(selector.stopped), "out_of_time": False,
            "windows_per_s": float(np.median([h["windows_per_s"] for h in history])),
            "train_seconds": float(sum(h["seconds"] for h in history)), "split": split_name, "device": str(device)}
