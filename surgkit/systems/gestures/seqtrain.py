"""Training whole-trial gesture segmentation models (``train gesture --model mstcn|gru``).

A sequence model reads a trial's kinematics at once and labels every step, where GRACE's
LSTMs label one 5-frame window at a time. The recipe (:class:`SeqTrainConfig`,
:class:`SeqModelRecipe`; the defaults are the measured best, see docs/GESTURES.md):

- **Features:** the gesture feature columns of :mod:`features` (per slave arm: tip xyz, rotation
  as a quaternion, linear and angular velocity, gripper angle and rate; plus the tip distance),
  one row per frame. Tip positions are taken relative to an origin per trial (``tip_origin``:
  the trial's mean, offline only; its first frame, causal; or none), so a gesture does not
  depend on where in the workspace it happens; then z-scored with training statistics.
- **Rate:** the network runs at 30 Hz / ``downsample``. Training draws one random phase
  (frames ``o, o + ds, ...``) per trial and epoch; inference runs every phase and averages
  their probabilities at the full rate (:func:`predict`): a frame t takes, from each phase,
  its latest step at or before t (a causal model skips the phases that have not started).
- **Loss:** cross-entropy on every stage plus MS-TCN's smoothing term (eq. 4 of Farha and
  Gall 2019: the squared difference of consecutive log-probabilities, truncated at tau^2,
  weight lambda), Adam, a fixed number of epochs, one trial per step.
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Callable, Literal, Sequence

import numpy as np

from surgkit.core.errors import SurgkitError
from surgkit.models import checkpoint as ckpt
from surgkit.systems.gestures import features as G

MODELS = {"mstcn": "gesture_mstcn", "gru": "gesture_gru"}  # --model name -> registered model name
TIP_ORIGINS = ("mean", "first", "none")
TRIAL_NORMS = ("none", "trial", "running")


@dataclass
class SeqTrainConfig:
    """Optimisation of a sequence model.

    :param epochs: passes over the training trials (fixed: the final weights are kept).
    :param lr: Adam learning rate (the peak, with ``lr_schedule`` ``cosine``).
    :param lr_schedule: ``constant``, or ``cosine``: epoch e trains at
        ``lr * (1 + cos(pi * e / epochs)) / 2``, a function of the epoch alone, so ``--resume`` needs
        no scheduler state.
    :param weight_decay: Adam L2 weight decay.
    :param smooth_weight: lambda of the smoothing loss (MS-TCN: 0.15).
    :param smooth_clip: tau, where the smoothing loss is truncated (MS-TCN: 4).
    :param downsample: the network's step in frames (6: 5 Hz from 30 Hz).
    :param time_warp: each trial and epoch is resampled at a speed drawn from [1 - w, 1 + w]
        (0: off), so surgeons who work faster or slower than the training ones look familiar.
    :param batch: trials per optimiser step.
    :param padded: run a batch as one forward, its trials zero-padded to the longest and masked
        (each trial's outputs are what it gets alone); the loss is then the mean over the batch's
        frames. Otherwise one forward per trial, the per-trial losses averaged. A GRU is
        sequential in time, so one padded batch costs about as much as one trial.
    :param threads: torch CPU threads.
    :param device: ``cpu`` or ``cuda``.
    """

    epochs: int = 60
    lr: float = 1e-3
    lr_schedule: str = "constant"
    weight_decay: float = 1e-4
    smooth_weight: float = 0.15
    smooth_clip: float = 4.0
    downsample: int = 6
    time_warp: float = 0.0
    batch: int = 1
    padded: bool = False
    threads: int = 1
    device: str = "cpu"

    def __post_init__(self) -> None:
        epoch_lr(self, 0)  # an unknown schedule fails when the recipe is read, before any training


def epoch_lr(tc: SeqTrainConfig, epoch: int) -> float:
    """The learning rate of 0-based ``epoch`` (see :attr:`SeqTrainConfig.lr_schedule`)."""
    if tc.lr_schedule == "constant":
        return tc.lr
    if tc.lr_schedule == "cosine":
        return tc.lr * 0.5 * (1.0 + math.cos(math.pi * epoch / max(tc.epochs, 1)))
    raise SurgkitError(f"unknown lr_schedule {tc.lr_schedule!r}; choose constant or cosine",
                       field="train.lr_schedule")


@dataclass
class SeqModelRecipe:
    """The ``[model]`` table of a sequence recipe.

    :param arm: ``both`` (one model per GRACE arm) or ``joint`` (one over both arms; JIGSAWS).
    :param offline: see the whole trial (acausal); otherwise causal, look-ahead zero.
    :param tip_origin: ``mean`` (offline only), ``first`` or ``none``; see the module docstring.
        ``auto`` (default): the measured best, ``mean`` offline and ``first`` online.
    :param trial_norm: z-score every column over the trial itself before the training statistics,
        so one surgeon's speed and workspace scale matter less: ``trial`` (the whole trial's mean
        and std; offline only), ``running`` (causal: the mean and std of the frames so far, with
        ``norm_prior_s`` seconds of the training statistics as a prior), or ``none``. ``auto``
        (default): the measured best, ``trial`` offline and ``running`` online.
    :param norm_prior_s: weight of the prior of ``running``, in seconds of frames.
    :param exclude: comma-separated feature groups left out, by stream suffix (e.g.
        ``quat_xyzw``: no absolute orientation; ``tool_distance_m``), for every arm.
    :param channels: feature maps per layer.
    :param layers: dilated layers per stage.
    :param stages: refinement stages.
    :param dropout: dropout in each residual layer (and, ``gru``, between and after its layers).
    :param rnn_hidden: ``--model gru``: GRU units per direction.
    :param rnn_layers: ``--model gru``: stacked GRU layers.
    :param fusion: fusion rule eval reports for per-arm models (``joint`` or ``max_conf``).
    :param smooth_s: causal EMA on the probabilities at eval, s (0: none).
    """

    arm: Literal["left", "right", "both", "joint"] = "both"
    offline: bool = False
    tip_origin: str = "auto"
    trial_norm: str = "auto"
    norm_prior_s: float = 10.0
    exclude: str = ""
    channels: int = 32
    layers: int = 10
    stages: int = 4
    dropout: float = 0.5
    rnn_hidden: int = 64
    rnn_layers: int = 2
    fusion: str = "joint"
    smooth_s: float = 0.0

    def __post_init__(self) -> None:
        if self.tip_origin == "auto":
            self.tip_origin = "mean" if self.offline else "first"
        if self.trial_norm == "auto":
            self.trial_norm = "trial" if self.offline else "running"
        if self.tip_origin not in TIP_ORIGINS:
            raise SurgkitError(f"tip_origin must be one of {', '.join(TIP_ORIGINS)}, got {self.tip_origin!r}",
                               field="model.tip_origin")
        if self.tip_origin == "mean" and not self.offline:
            raise SurgkitError("tip_origin 'mean' reads the whole trial: use it with --offline, or 'first'",
                               field="model.tip_origin")
        if self.trial_norm not in TRIAL_NORMS:
            raise SurgkitError(f"trial_norm must be one of {', '.join(TRIAL_NORMS)}, got {self.trial_norm!r}",
                               field="model.trial_norm")
        if self.trial_norm == "trial" and not self.offline:
            raise SurgkitError("trial_norm 'trial' reads the whole trial: use it with --offline, or 'running'",
                               field="model.trial_norm")


def kept_columns(spec: G.FeatureSpec, exclude: str) -> list[int]:
    """Indices of the feature columns outside the ``exclude`` groups (see :class:`SeqModelRecipe`)."""
    groups = [g.strip() for g in exclude.split(",") if g.strip()]
    stems = [c.split(".")[0] for c in spec.columns]
    known = {st.split("_", 1)[1] if st.startswith(("psm", "mtm")) else st for st in stems}
    bad = [g for g in groups if g not in known]
    if bad:
        raise SurgkitError(f"unknown feature group {bad[0]!r}; the groups are {sorted(known)}", field="model.exclude")
    keep = [i for i, st in enumerate(stems) if not any(st == g or st.endswith("_" + g) for g in groups)]
    if not keep:
        raise SurgkitError("model.exclude leaves no feature column", field="model.exclude")
    return keep


def trial_features(f, eid: str, spec: G.FeatureSpec, tip_origin: str) -> np.ndarray:
    """(N, D) feature rows of one trial with tip positions relative to ``tip_origin`` (unnormalised)."""
    x = G.raw_features(G.episode_streams(f, eid, spec), spec, where=f"{f.path}:{eid}").astype(np.float64)
    tips = spec.tip_columns
    if tip_origin == "mean":
        x[:, tips] -= x[:, tips].mean(0)
    elif tip_origin == "first":
        x[:, tips] -= x[:1, tips]
    return x


def trial_normalise(x: np.ndarray, mode: str, prior: tuple[np.ndarray, np.ndarray] | None = None,
                    prior_frames: float = 0.0) -> np.ndarray:
    """Per-trial z-scores of ``x`` (N, D): ``trial`` over all of it, ``running`` over the frames up
    to each one (the prior's mean and std count as ``prior_frames`` frames), ``none``: ``x``."""
    if mode == "none":
        return x
    if mode == "trial":
        return (x - x.mean(0)) / (x.std(0) + 1e-6)
    mu, sd = prior
    n = np.arange(1, len(x) + 1)[:, None] + prior_frames
    m = (np.cumsum(x, axis=0) + prior_frames * mu) / n
    v = (np.cumsum(x * x, axis=0) + prior_frames * (sd * sd + mu * mu)) / n - m * m
    return (x - m) / np.sqrt(np.maximum(v, 0.0) + 1e-12)


def normalised(x: np.ndarray, spec: G.FeatureSpec) -> np.ndarray:
    if not spec.standardise:
        return x.astype(np.float32)
    return ((x - np.asarray(spec.mean)) / np.asarray(spec.std)).astype(np.float32)


def predict(module, x: np.ndarray, downsample: int, causal: bool) -> np.ndarray:
    """(N, n_classes) probabilities of every frame from normalised features ``x`` (N, D)."""
    import torch

    n = len(x)
    total = None
    count = np.zeros(n)
    with torch.no_grad():
        for o in range(min(downsample, n)):
            xs = torch.from_numpy(np.ascontiguousarray(x[o::downsample].T[None]))
            q = torch.softmax(module(xs)[-1][0], dim=0).T.numpy().astype(np.float64)
            t = np.arange(n)
            idx = (t - o) // downsample
            use = idx >= 0 if causal else np.ones(n, bool)
            part = np.zeros((n, q.shape[1]))
            part[use] = q[np.clip(idx[use], 0, len(q) - 1)]
            total = part if total is None else total + part
            count += use
    return total / count[:, None]


def _pad(xs: list[np.ndarray], ys: list[np.ndarray]):
    """Trials (T_i, D) and labels (T_i,) -> (B, D, T) features, (B, T) labels (-1 past each end), lengths."""
    import torch

    t = max(len(x) for x in xs)
    x = np.zeros((len(xs), xs[0].shape[1], t), np.float32)
    y = np.full((len(xs), t), -1, np.int64)
    for i, (a, b) in enumerate(zip(xs, ys)):
        x[i, :, :len(a)], y[i, :len(b)] = a.T, b
    return torch.from_numpy(x), torch.from_numpy(y), torch.tensor([len(a) for a in xs])


def _loss(out, y, cfg: SeqTrainConfig):
    """MS-TCN's loss: cross-entropy on every stage + lambda * truncated smoothing (eq. 4)."""
    import torch
    from torch.nn import functional as F

    loss = out.new_zeros(())
    for o in out:  # (B, K, T) per stage
        loss = loss + F.cross_entropy(o, y, ignore_index=-1)
        if cfg.smooth_weight > 0 and o.shape[-1] > 1:
            lp = F.log_softmax(o, dim=1)
            d2 = (lp[:, :, 1:] - lp.detach()[:, :, :-1]) ** 2
            valid = ((y[:, 1:] >= 0) & (y[:, :-1] >= 0)).unsqueeze(1).expand_as(d2)
            if valid.any():
                loss = loss + cfg.smooth_weight * torch.clamp(d2, 0, cfg.smooth_clip ** 2)[valid].mean()
    return loss


def train_seq_model(data: Path, eids: Sequence[str], out_dir: Path, *, model: str, arms: tuple[str, ...],
                    label: str, recipe: SeqModelRecipe, tc: SeqTrainConfig, seed: int, split: str | None,
                    resume: bool, log: Callable[[str], None] | None = None) -> dict:
    """Train one sequence model on the trials ``eids``; write ``out_dir/model.pt``; return a summary."""
    import torch

    from surgkit.models import registry
    from surgkit.train import distributed as D
    from surgkit.train import engine as E
    from surgkit.train.resume import check_data, check_settings

    from surgkit.systems.gestures.train import start_model

    name = MODELS[model]
    device, world, f, names, rate = start_model(data, eids, label, tc.device, tc.threads)
    log = log if world.main else None
    spec = G.FeatureSpec(arms=arms, groups=G.detect_groups(f.stream_names(eids[0]), arms), window=1,
                         relative=False, standardise=True, rate_hz=rate)
    keep = kept_columns(spec, recipe.exclude)
    xs, ys = [], []
    for eid in eids:
        x = trial_features(f, eid, spec, recipe.tip_origin)[:, keep]
        y = f.labels(eid, label).astype(np.int64)
        if len(y) != len(x):
            raise SurgkitError(f"label has {len(y)} frames, streams {len(x)}", path=f"{data}:{eid}", field=label)
        xs.append(x), ys.append(y)
    allx = np.concatenate(xs)
    prior = (allx.mean(0), allx.std(0) + 1e-6)
    prior_frames = recipe.norm_prior_s * rate
    xs = [trial_normalise(x, recipe.trial_norm, prior, prior_frames) for x in xs]
    allx = np.concatenate(xs)
    spec.mean, spec.std = allx.mean(0).tolist(), (allx.std(0) + 1e-6).tolist()
    xs = [normalised(x, spec) for x in xs]
    mod = registry.get(name)
    arch = {k: getattr(recipe, k) for k in ("channels", "layers", "stages", "dropout", "rnn_hidden", "rnn_layers")
            if k in {fl.name for fl in fields(mod.Config)}}
    cfg = mod.Config(n_features=len(keep), n_classes=len(names), causal=not recipe.offline, **arch)
    torch.manual_seed(seed)
    net = mod.Model(cfg).to(device)
    opt = torch.optim.Adam(net.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
    sync = D.GradientSync(net, opt)
    if world.main:
        out_dir.mkdir(parents=True, exist_ok=True)
    last_path = out_dir / "last.pt"
    epoch, history, train_s = 0, [], 0.0
    settings = {"seed": seed, "split": split, "train_episodes": list(eids), "recipe": asdict(recipe)}
    if not resume and world.main:
        last_path.unlink(missing_ok=True)
    if resume and last_path.exists():
        p = ckpt.load(last_path, expect_model=name)
        check_data(p, data, last_path)
        check_settings(p["extra"].get("train_config", {}), asdict(tc), last_path, may_change=("epochs",))
        check_settings(p["extra"].get("settings", {}), ckpt.plain(settings), last_path, may_change=(), what="run")
        net.load_state_dict(p["state_dict"])
        epoch, history = E.restore_train_state(p["train_state"] or {}, optimizer=opt, device=device, path=last_path)
        train_s = float((p["train_state"] or {}).get("train_s", 0.0))
        done = out_dir / "model.pt"
        if epoch >= tc.epochs and done.exists():
            return ckpt.load(done, expect_model=name)["extra"]["summary"]
    D.broadcast_weights(net)
    extra = {"label": label, "label_names": names, "feature_spec": spec.to_dict(), "tip_origin": recipe.tip_origin, "trial_norm": recipe.trial_norm,
             "norm_prior": {"mean": prior[0].tolist(), "std": prior[1].tolist(), "frames": prior_frames},
             "columns": keep,
             "downsample": tc.downsample, "train_episodes": list(eids), "train_config": asdict(tc),
             "settings": settings, "n_train_frames": int(len(allx))}
    common = dict(model_name=name, config=cfg, data_file=data, split=split, seed=seed,
                  norm={"mean": spec.mean, "std": spec.std}, features=[spec.columns[i] for i in keep])
    ds = tc.downsample
    with E.EpochProgress(tc.epochs, f"{out_dir.parent.name}/{out_dir.name}", done=epoch, log=log) as progress:
        while epoch < tc.epochs:
            t0 = time.perf_counter()
            net.train()
            lr = epoch_lr(tc, epoch)
            for g in opt.param_groups:
                g["lr"] = lr
            rng = np.random.default_rng([seed, epoch])
            order = rng.permutation(len(xs))
            phases = rng.integers(ds, size=len(xs))
            speeds = 1.0 + tc.time_warp * rng.uniform(-1.0, 1.0, size=len(xs)) if tc.time_warp > 0 else None
            tot, frames = 0.0, 0
            for i in range(0, len(order), tc.batch):
                rows = order[i:i + tc.batch][D.shard(len(order[i:i + tc.batch]))]
                if len(rows) == 0:
                    sync.idle_step(opt)
                    continue
                opt.zero_grad()
                loss_sum = 0.0
                picks = []
                for r in rows:
                    step = ds if speeds is None else ds * speeds[r]
                    picks.append(np.round(np.arange(phases[r], len(xs[r]) - 0.5, step)).astype(int))
                if tc.padded:  # one padded forward for the whole batch (see SeqTrainConfig.padded)
                    torch.manual_seed(int(np.random.SeedSequence([seed, epoch, *map(int, rows)]).generate_state(1)[0]))
                    x, y, lengths = _pad([xs[r][idx] for r, idx in zip(rows, picks)],
                                         [ys[r][idx] for r, idx in zip(rows, picks)])
                    loss = _loss(net(x.to(device), lengths.to(device)), y.to(device), tc)
                    loss.backward()
                    loss_sum += float(loss.detach()) * len(rows)
                    frames += int(lengths.sum())
                for r, idx in ([] if tc.padded else zip(rows, picks)):  # one forward per trial, gradients summed
                    # dropout masks seeded per trial and epoch: the same after --resume and on any rank
                    torch.manual_seed(int(np.random.SeedSequence([seed, epoch, int(r)]).generate_state(1)[0]))
                    x = torch.from_numpy(np.ascontiguousarray(xs[r][idx].T[None])).to(device)
                    y = torch.from_numpy(ys[r][idx][None]).to(device)
                    loss = _loss(net(x), y, tc)
                    (loss / len(rows)).backward()
                    loss_sum += float(loss.detach())
                    frames += y.shape[1]
                sync.weight = len(rows)
                opt.step()
                tot += loss_sum
            (tot,) = D.all_sum(tot)
            dt = time.perf_counter() - t0
            train_s += dt
            epoch += 1
            row = {"epoch": epoch, "train_loss": tot / len(xs), "lr": lr, "seconds": dt}
            history.append(row)
            progress.epoch(E.format_epoch(epoch, tc.epochs, {"train_loss": row["train_loss"]}))
            if world.main:
                ckpt.save(last_path, state_dict=net.state_dict(), extra=extra, **common,
                          train_state=E.train_state(epoch=epoch, history=history, optimizer=opt, device=device,
                                                    train_s=train_s))
    summary = {"epochs": epoch, "best_epoch": epoch, "final_train_loss": history[-1]["train_loss"] if history else None,
               "train_seconds": round(train_s, 2), "n_train_frames": int(len(allx)), "n_trials": len(xs),
               "label_names": names, "offline": recipe.offline}
    if not world.main:
        return summary
    E.write_csv(out_dir / "loss.csv", history, ["epoch", "train_loss", "seconds"],
                {"train_loss": ".6f", "seconds": ".3f"})
    if history:
        E.plot_curves(out_dir / "loss.png", history, [E.Curve("train_loss", "train")],
                      ylabel="cross-entropy + smoothing")
    ckpt.save(out_dir / "model.pt", state_dict=net.state_dict(), extra={**extra, "summary": summary}, **common)
    return summary
