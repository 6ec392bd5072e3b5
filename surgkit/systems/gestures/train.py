"""Training GRACE's gesture LSTMs (seed 001 §II-A.2), one model per arm, per LOUO fold.

Run directory layout::

    RUN/gesture_run.json          manifest: data file, folds, model paths, timings
    RUN/<fold>/<key>/model.pt     best weights (+ config, feature spec with norm stats, labels)
    RUN/<fold>/<key>/last.pt      state after the last finished epoch (for --resume)
    RUN/<fold>/<key>/loss.csv|png training and validation loss per epoch

``<fold>`` is ``louo_<user>`` or ``all``; ``<key>`` is ``right`` (psm1, {NH,NP,TB}),
``left`` (psm2, {NH,ST}) or ``gesture`` (one model over both arms' features, used
for JIGSAWS G1..G15).

Schedule: the paper trains with Adam (lr 1e-3), halves the learning rate after
40 epochs without improvement (down to 1e-5) and stops after 200. Those counts
assume a GPU and hundreds of epochs; on two shared CPU cores we train at most
``epochs`` (default 30) with the same 1:5 ratio between the two patiences
(``lr_patience`` 3, ``es_patience`` 8 epochs, on held-out 10 s blocks),
restore the best-validation weights, and use large batches (512).
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from surgkit.data import streams as S
from surgkit.data.format import SurgFile, open_file
from surgkit.core.device import resolve_device
from surgkit.core.errors import SurgkitError
from surgkit.systems.gestures import features as G
from surgkit.metrics.classification import macro_f1
from surgkit.models import checkpoint as ckpt
from surgkit.train.distributed import world
from surgkit.train.resume import check_data, check_manifest, check_settings, merge_folds

MANIFEST = "gesture_run.json"
MODEL_NAME = "gesture_lstm"


@dataclass
class TrainConfig:
    """Optimisation settings (paper values where the paper gives one).

    :param epochs: maximum epochs (paper: until early stopping with patience 200).
    :param batch_size: windows per step.
    :param lr: Adam learning rate (paper: 1e-3).
    :param lr_patience: epochs without validation improvement before halving lr (paper: 40).
    :param lr_min: floor of the learning rate (paper: 1e-5).
    :param es_patience: epochs without improvement before stopping (paper: 200).
    :param val_fraction: share of 10 s blocks of each training episode held out for early stopping.
    :param stride: step between training window ends (1 = every frame).
    :param threads: torch CPU threads.
    :param monitor: what early stopping and the kept weights follow: validation ``loss``
        (the paper) or validation macro ``f1``; the lr schedule always follows the loss.
    :param device: ``cpu`` or ``cuda``.
    """

    epochs: int = 30
    batch_size: int = 512
    lr: float = 1e-3
    lr_patience: int = 3
    lr_min: float = 1e-5
    es_patience: int = 8
    val_fraction: float = 0.15
    stride: int = 2
    threads: int = 1
    monitor: str = "loss"
    device: str = "cpu"


def model_keys(f: SurgFile, eids: Sequence[str], arm: str) -> dict[str, tuple[tuple[str, ...], str]]:
    """Which models to train: key -> (arms, label stream)."""
    g = f.group(eids[0])
    labels = set(g["labels"].keys()) if "labels" in g else set()
    if arm == "both" and S.GESTURE in labels and not ({S.GESTURE_LEFT, S.GESTURE_RIGHT} & labels):
        arm = "joint"
    if arm == "joint":
        if S.GESTURE not in labels:
            raise SurgkitError(f"episode {eids[0]!r} has no label stream {S.GESTURE!r} for a joint model "
                               "(per-arm labels train with --arm both)", path=f.path, field=S.GESTURE)
        return {"gesture": (S.ARMS, S.GESTURE)}
    sides = ["right", "left"] if arm == "both" else [arm]
    out = {}
    for side in sides:
        lab = G.DEFAULT_LABEL[side]
        if lab not in labels:
            raise SurgkitError(f"episode {eids[0]!r} has no label stream {lab!r} for the {side} arm",
                               path=f.path, field=lab)
        out[side] = ((G.ARM_OF_SIDE[side],), lab)
    return out


def folds_of(f: SurgFile) -> dict[str, dict[str, list[str]]]:
    """LOUO folds ``user -> {train, test}`` from ``mask/louo`` or, failing that, the episodes' ``user`` attrs."""
    splits = f.splits()
    users = sorted({s.split("/")[1] for s in splits if s.startswith("louo/") and s.endswith("/test")})
    if users:
        return {u: {"train": f.split(f"louo:{u}"), "test": f.split(f"louo:{u}/test")} for u in users}
    by_user: dict[str, list[str]] = {}
    for eid in f.episode_ids():
        by_user.setdefault(str(f.episode_attrs(eid).get("user", "")), []).append(eid)
    if len(by_user) < 2:
        raise SurgkitError("LOUO needs at least two users (mask/louo or episode attr 'user')", path=f.path, field="user")
    return {u: {"test": ids, "train": [e for v, es in by_user.items() if v != u for e in es]}
            for u, ids in by_user.items()}


def fold_plan(f: SurgFile, fold: str | None, all_folds: bool) -> dict[str, dict]:
    """What to train: ``{"all": every episode}``, one ``louo_<user>`` fold, or every LOUO fold."""
    if fold is not None and all_folds:
        raise SurgkitError("give either --fold or --all-folds, not both", field="--fold")
    if fold is None and not all_folds:
        return {"all": {"train": f.episode_ids(), "test": [], "user": None}}
    folds = folds_of(f)
    if all_folds:
        chosen = list(folds)
    else:
        if not fold.startswith("louo:"):
            raise SurgkitError(f"--fold must look like louo:USER, got {fold!r}", field="--fold")
        u = fold[len("louo:"):]
        if u not in folds:
            raise SurgkitError(f"no LOUO fold for user {u!r}; users are {sorted(folds)}", path=f.path, field="--fold")
        chosen = [u]
    return {f"louo_{u}": {**folds[u], "user": u} for u in chosen}


def load_arrays(f: SurgFile, eids: Sequence[str], spec: G.FeatureSpec, label: str
                ) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """[(episode id, raw features (N, D), label codes (N,))] for the given episodes."""
    out = []
    for eid in eids:
        x = G.raw_features(G.episode_streams(f, eid, spec), spec, where=f"{f.path}:{eid}")
        y = f.labels(eid, label).astype(np.int64)
        if len(y) != len(x):
            raise SurgkitError(f"label has {len(y)} frames, streams {len(x)}", path=f"{f.path}:{eid}", field=label)
        out.append((eid, x, y))
    return out


VAL_BLOCK = 300  # frames (10 s at 30 Hz) per validation block


def make_windows(arrays, spec: G.FeatureSpec, stride: int, val_fraction: float, seed: int = 0):
    """Train/validation windows.

    Each episode is cut into 10 s blocks and about ``val_fraction`` of them (drawn
    with ``seed``) go to validation, so validation covers every phase of the task
    (a tail would hold only the last gestures). Windows that start in the previous
    block are dropped so no frame is in both sets.
    """
    import zlib

    tr_x, tr_y, va_x, va_y = [], [], [], []
    for eid, x, y in arrays:
        n = len(x)
        nb = n // VAL_BLOCK + 1
        rng = np.random.default_rng([seed, zlib.crc32(str(eid).encode())])
        val_block = rng.random(nb) < val_fraction
        if val_fraction > 0 and nb >= 2 and not val_block.any():
            val_block[rng.integers(nb)] = True
        ends = np.arange(0, n, stride)
        ends = ends[y[ends] >= 0]
        b = ends // VAL_BLOCK
        inside = (ends % VAL_BLOCK >= spec.window - 1) | (b == 0)
        ends, b = ends[inside], b[inside]
        w = G.windows(x, spec, ends)
        va = val_block[b]
        tr_x.append(w[~va]), tr_y.append(y[ends[~va]])
        va_x.append(w[va]), va_y.append(y[ends[va]])
    cat = lambda a, d: np.concatenate(a) if a else np.zeros((0,) + d)  # noqa: E731
    return (cat(tr_x, (spec.window, spec.n_features)), cat(tr_y, ()).astype(np.int64),
            cat(va_x, (spec.window, spec.n_features)), cat(va_y, ()).astype(np.int64))


def recalibrate_bn(model, x, batch_size: int) -> None:
    """Replace the batch-norm running statistics by exact averages over ``x`` (dropout off).

    With the paper's Keras momentum of 0.99 the running averages need hundreds of
    steps to settle, far more than a CPU-sized epoch has, so validation (and the
    final model) would otherwise see stale statistics. One forward pass over the
    training windows fixes that at a fraction of an epoch's cost.
    """
    import torch

    bns = [m for m in model.modules() if isinstance(m, torch.nn.BatchNorm1d)]
    saved = [m.momentum for m in bns]
    model.eval()
    for m in bns:
        m.reset_running_stats()
        m.momentum = None  # cumulative average
        m.train()
    with torch.no_grad():
        for i in range(0, len(x), 4 * batch_size):
            model(x[i:i + 4 * batch_size])
    for m, mom in zip(bns, saved):
        m.momentum = mom
    model.eval()


def start_model(data: Path, eids: Sequence[str], label: str, device: str, threads: int):
    """What every gesture trainer does first: the device and torchrun world, the open file, the
    label names and the rate. Returns ``(device, world, file, names, rate_hz)``."""
    import torch

    from surgkit.train import distributed as D

    dev = resolve_device(device)
    w = D.init(dev)  # one process unless started by torchrun
    dev = D.rank_device(dev)
    torch.set_num_threads(max(1, threads))
    f = open_file(data)
    names = f.label_names(eids[0], label)
    if not names:
        raise SurgkitError("label stream carries no class names", path=data, field=label)
    rate = float(f.episode_attrs(eids[0]).get("rate_hz", 30.0) or 30.0)
    return dev, w, f, names, rate


def _finished_summary(model_path: Path, epoch: int) -> dict | None:
    """The summary stored in a run's final ``model.pt`` when it was written after ``epoch`` epochs."""
    if not model_path.exists():
        return None
    summary = ckpt.load(model_path, expect_model=MODEL_NAME)["extra"].get("summary")
    return summary if summary and summary.get("epochs") == epoch else None


def train_model(data: Path, eids: Sequence[str], out_dir: Path, *, arms: tuple[str, ...], label: str,
                window: int, standardise: bool, relative: bool, tc: TrainConfig, seed: int,
                split: str | None, resume: bool, log: Callable[[str], None] | None = None) -> dict:
    """Train one gesture LSTM on ``eids``; write ``out_dir/model.pt``; return a summary.

    :param log: called with one line per epoch (default: a progress bar on a terminal only).
    """
    import torch

    from surgkit.systems.gestures.models import lstm as M
    from surgkit.train import distributed as D
    from surgkit.train import engine as E

    device, world, f, names, rate = start_model(data, eids, label, tc.device, tc.threads)
    log = log if world.main else None
    spec = G.FeatureSpec(arms=arms, groups=G.detect_groups(f.stream_names(eids[0]), arms), window=window,
                         relative=relative, standardise=standardise, rate_hz=rate)
    arrays = load_arrays(f, eids, spec, label)
    xtr, ytr, xva, yva = make_windows(arrays, spec, tc.stride, tc.val_fraction, seed)
    if len(xtr) == 0:
        raise SurgkitError("no labelled training windows", path=data, field=label)
    if len(xva) == 0:  # tiny files: validate on the training windows
        xva, yva = xtr, ytr
    G.fit_norm(xtr, spec)
    xtr, xva = G.normalise(xtr, spec), G.normalise(xva, spec)
    cfg = M.Config(n_features=spec.n_features, n_classes=len(names))
    torch.manual_seed(seed)
    model = M.Model(cfg).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=tc.lr)
    sync = D.GradientSync(model, opt)
    sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, mode="min", factor=0.5, patience=tc.lr_patience,
                                                       min_lr=tc.lr_min)
    # early stopping and the kept weights follow the monitored quantity; the lr follows the loss
    select = E.Selector("min" if tc.monitor == "loss" else "max", patience=tc.es_patience, min_delta=1e-5)
    if world.main:
        out_dir.mkdir(parents=True, exist_ok=True)
    last_path = out_dir / "last.pt"
    epoch, history, train_s, seen = 0, [], 0.0, 0
    if not resume and world.main:  # --force (or a fresh directory): a last.pt of an earlier run must not be resumed later
        last_path.unlink(missing_ok=True)
    if resume and last_path.exists():  # killed before the first checkpoint: start from the beginning
        p = ckpt.load(last_path, expect_model=MODEL_NAME)
        check_data(p, data, last_path)
        check_settings(p["extra"].get("train_config", {}), asdict(tc), last_path)
        check_settings({"seed": p.get("seed"), "split": p.get("split"), "train_episodes": p["extra"].get(
            "train_episodes"), "feature_spec": p["extra"].get("feature_spec")},
            {"seed": seed, "split": split, "train_episodes": list(eids), "feature_spec": ckpt.plain(spec.to_dict())},
            last_path, may_change=(), what="run")
        ts = p["train_state"] or {}
        model.load_state_dict(p["state_dict"])
        epoch, history = E.restore_train_state(ts, optimizer=opt, scheduler=sched, selector=select, device=device,
                                               path=last_path)
        train_s, seen = ts.get("train_s", 0.0), ts.get("windows_seen", 0)
        done = _finished_summary(out_dir / "model.pt", epoch)
        if done is not None and (epoch >= tc.epochs or select.stopped):
            return done  # a finished run: nothing to train, nothing rewritten
    D.broadcast_weights(model)
    xt, yt = torch.from_numpy(xtr).to(device), torch.from_numpy(ytr).to(device)
    xv, yv = torch.from_numpy(xva).to(device), torch.from_numpy(yva).to(device)
    lossf = torch.nn.CrossEntropyLoss()
    extra = {"label": label, "label_names": names, "feature_spec": spec.to_dict(), "train_episodes": list(eids),
             "train_config": asdict(tc), "n_train_windows": int(len(xt)), "n_val_windows": int(len(xv))}
    common = dict(model_name=MODEL_NAME, config=cfg, data_file=data, split=split, seed=seed,
                  norm={"mean": spec.mean, "std": spec.std}, features=spec.columns)

    with E.EpochProgress(tc.epochs, f"{out_dir.parent.name}/{out_dir.name}", done=epoch, log=log) as progress:
        while epoch < tc.epochs and not select.stopped:
            t0 = time.perf_counter()
            model.train()
            perm = np.random.default_rng([seed, epoch]).permutation(len(xt))
            tot = 0.0
            for i in range(0, len(perm), tc.batch_size):
                rows = perm[i:i + tc.batch_size]
                if -(-len(rows) // world.size) < 2:  # batch norm needs two samples (on some rank)
                    continue
                rows = rows[D.shard(len(rows))]  # this rank's rows of the global batch
                if len(rows) < 2:
                    sync.idle_step(opt)
                    continue
                b = torch.from_numpy(rows).to(device)
                logits = model(xt[b])
                loss = lossf(logits, yt[b])
                tot += float(loss.detach()) * len(b)
                opt.zero_grad()
                # the L1 term is added on every rank, so the weighted mean keeps it once
                (loss + model.l1_penalty()).backward()
                sync.weight = len(b)
                opt.step()
            (tot,) = D.all_sum(tot)
            recalibrate_bn(model, xt, tc.batch_size)
            dt = time.perf_counter() - t0
            model.eval()
            with torch.no_grad():
                vlog = torch.cat([model(xv[i:i + 4096]) for i in range(0, len(xv), 4096)])
            vl = float(lossf(vlog, yv))
            vf1 = macro_f1(yva, vlog.argmax(1).cpu().numpy())
            sched.step(vl)
            train_s += dt
            seen += len(xt)
            epoch += 1
            row = {"epoch": epoch, "train_loss": tot / len(xt), "val_loss": vl, "val_macro_f1": vf1,
                   "lr": opt.param_groups[0]["lr"], "seconds": dt}
            history.append(row)
            improved = select.update(vl if tc.monitor == "loss" else vf1, epoch, model.state_dict())
            progress.epoch(E.format_epoch(epoch, tc.epochs, {k: row[k] for k in ("train_loss", "val_loss",
                                                                                  "val_macro_f1", "lr")}, improved))
            if world.main:  # one writer: rank 0 takes the lock and publishes
                ckpt.save(last_path, state_dict=model.state_dict(), extra=extra, **common,
                          train_state=E.train_state(epoch=epoch, history=history, optimizer=opt, scheduler=sched,
                                                    selector=select, device=device, train_s=train_s,
                                                    windows_seen=seen))
    if select.best_state is not None:
        model.load_state_dict(select.best_state)
    wps = seen / train_s if train_s else 0.0
    best_row = history[select.best_epoch - 1] if select.best_epoch else {}
    summary = {"epochs": epoch, "best_epoch": select.best_epoch, "monitor": tc.monitor,
               "best_val_loss": best_row.get("val_loss"), "best_val_macro_f1": best_row.get("val_macro_f1"),
               "train_seconds": round(train_s, 2), "train_windows_per_s": round(wps, 1),
               "n_train_windows": int(len(xt)), "n_val_windows": int(len(xv)), "label_names": names}
    if not world.main:
        return summary
    # model.pt is the last write: its summary marks the model finished, and --resume never writes a
    # finished model's files again, so curves written after it would be lost to a kill in between
    E.write_csv(out_dir / "loss.csv", history, ["epoch", "train_loss", "val_loss", "lr", "seconds"],
                {"train_loss": ".6f", "val_loss": ".6f", "lr": ".2e", "seconds": ".3f"})
    if history:
        E.plot_curves(out_dir / "loss.png", history,
                      [E.Curve("train_loss", "train"), E.Curve("val_loss", "validation")], ylabel="cross-entropy")
    ckpt.save(out_dir / "model.pt", state_dict=model.state_dict(), extra={**extra, "summary": summary}, **common)
    return summary


def train(data: str | Path, out: str | Path, *, fold: str | None = None, all_folds: bool = False,
          arm: str = "both", window: int = 5, standardise: bool = True, relative: bool = True,
          tc: TrainConfig | None = None, seed: int = 0, resume: bool = False, force: bool = False,
          fusion: str = "joint", smooth_s: float = 0.0, log: Callable[[str], None] | None = None,
          model: str = "lstm", seq_recipe: Any = None, seq_tc: Any = None) -> dict:
    """Train the gesture models of one fold, of every LOUO fold, or on the whole file.

    :param log: called with one line per epoch of every model (default: none).
    :param model: ``lstm`` (GRACE's windowed LSTMs, trained with ``tc``) or a sequence model of
        :data:`surgkit.systems.gestures.seqtrain.MODELS` (``seq_recipe``, ``seq_tc``; their ``arm``,
        ``fusion`` and ``smooth_s`` replace the arguments of those names).
    """
    from surgkit.systems.gestures import seqtrain as Q

    data, out = Path(data), Path(out)
    tc = tc or TrainConfig()
    if model != "lstm":
        if model not in Q.MODELS:
            raise SurgkitError(f"unknown gesture model {model!r}; choose lstm or {', '.join(Q.MODELS)}",
                               field="--model")
        seq_recipe, seq_tc = seq_recipe or Q.SeqModelRecipe(), seq_tc or Q.SeqTrainConfig()
        arm, fusion, smooth_s = seq_recipe.arm, seq_recipe.fusion, seq_recipe.smooth_s
        tc = TrainConfig(device=seq_tc.device)
    if arm not in ("left", "right", "both", "joint"):
        raise SurgkitError(f"--arm must be left, right, both or joint, got {arm!r}", field="--arm")
    from surgkit.systems.gestures.online import FUSIONS

    if fusion not in FUSIONS:
        raise SurgkitError(f"--fusion must be one of {', '.join(FUSIONS)}, got {fusion!r}", field="--fusion")
    resolve_device(tc.device)  # an unusable device fails before any training
    if tc.monitor not in ("loss", "f1"):
        raise SurgkitError(f"--monitor must be loss or f1, got {tc.monitor!r}", field="--monitor")
    mpath = out / MANIFEST
    if mpath.exists() and not (force or resume):
        raise SurgkitError("run directory already holds a gesture run; pass --force or --resume", path=out)
    f = open_file(data)
    plan = fold_plan(f, fold, all_folds)
    manifest = {"kind": "gesture_run", "data": str(data.resolve()), "digest": ckpt.file_digest(data),
                "seed": seed, "window": window, "standardise": standardise, "arm": arm,
                "fusion": fusion, "smooth_s": smooth_s,
                "train_config": asdict(tc), "folds": {}}
    if model != "lstm":
        manifest.update(model=model, model_recipe=asdict(seq_recipe), train_config=asdict(seq_tc))
        del manifest["window"], manifest["standardise"]
    if resume:
        check_manifest(mpath, manifest, data)  # refuse other data or settings before training anything
    for name, p in plan.items():
        if not p["train"]:
            raise SurgkitError(f"fold {name} has no training episodes", path=data, field="mask")
        keys = model_keys(f, p["train"], arm)
        entry = {"user": p["user"], "test": p["test"], "train": p["train"], "models": {}, "summary": {}}
        for key, (arms, label) in keys.items():
            d = out / name / key
            split = f"louo:{p['user']}" if p["user"] is not None else None
            lg = None if log is None else (lambda m, pre=f"{name}/{key} ": log(pre + m))
            if model == "lstm":
                s = train_model(data, p["train"], d, arms=arms, label=label, window=window, standardise=standardise,
                                relative=relative, tc=tc, seed=seed, split=split, resume=resume, log=lg)
            else:
                s = Q.train_seq_model(data, p["train"], d, model=model, arms=arms, label=label, recipe=seq_recipe,
                                      tc=seq_tc, seed=seed, split=split, resume=resume, log=lg)
            entry["models"][key] = str((d / "model.pt").relative_to(out))
            entry["summary"][key] = s
        manifest["folds"][name] = entry
        if world().main:  # under torchrun rank 0 alone writes
            manifest = merge_folds(mpath, manifest, name, resume)
    return manifest

