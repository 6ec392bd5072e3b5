"""Training the linear gesture baseline: one softmax regression per arm, fitted by full-batch L-BFGS.

Run directory layout::

    RUN/gesture_linear_run.json   manifest: data file and digest, split, models, per-model summary
    RUN/<key>/model.pt            weights + config, feature spec with norm stats, labels, majority class

``<key>`` is ``right`` (psm1, {NH, NP, TB}) and ``left`` (psm2, {NH, ST}) for GRACE labels, or
``gesture`` (both arms, JIGSAWS G1..G15).

The loss is a convex cross-entropy with an L2 penalty, so full-batch L-BFGS reaches its minimum
in a few hundred iterations without a learning rate to tune or an epoch count to size; the result
depends only on the data and the seed (which sets the initial weights).
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from surgkit.core.errors import SurgkitError
from surgkit.core.fileio import write_text_atomic
from surgkit.data.format import open_file
from surgkit.models import checkpoint as ckpt
from surgkit.systems.gesture_linear import data as D
from surgkit.train import distributed
from surgkit.systems.gestures import features as G

MANIFEST = "gesture_linear_run.json"
MODEL_NAME = "gesture_linear"


@dataclass
class TrainConfig:
    """Settings of the linear baseline.

    :param window: frames per input (1: per-frame, the baseline).
    :param relative: make tip positions relative to the window's first frame, as GRACE does
        (with one frame the tip columns are then zero and the model reads velocities, orientation,
        jaw and tool distance only; positions differ between users, which LOUO must not learn).
    :param l2: weight of the L2 penalty on the weights (not the biases).
    :param balanced: weight each class by the inverse of its frequency, because macro F1 counts
        every class equally and the rare gestures (TB, ST) would otherwise be given up.
    :param max_iter: L-BFGS iterations.
    :param threads: torch CPU threads.
    """

    window: int = 1
    relative: bool = True
    l2: float = 1e-3
    balanced: bool = True
    max_iter: int = 300
    threads: int = 1


def fit_one(xtr: np.ndarray, ytr: np.ndarray, n_classes: int, tc: TrainConfig, seed: int, device: str):
    """Fit one model on standardised windows ``xtr`` (M, k, D) and codes ``ytr`` (M,); return it and its loss."""
    import torch

    from surgkit.core.device import resolve_device
    from surgkit.systems.gesture_linear.models import linear as M

    dev = resolve_device(device)
    distributed.init(dev)  # one process unless started by torchrun
    dev = distributed.rank_device(dev)
    torch.manual_seed(seed)
    model = M.Model(M.Config(n_features=xtr.shape[2], n_classes=n_classes, window=xtr.shape[1])).to(dev)
    distributed.broadcast_weights(model)
    counts = np.bincount(ytr, minlength=n_classes).astype(np.float64)
    w = np.where(counts > 0, len(ytr) / (n_classes * np.maximum(counts, 1)), 0.0) if tc.balanced else np.ones(n_classes)
    rows = distributed.shard(len(ytr))  # under torchrun each rank evaluates the full-batch loss on its rows
    x = torch.from_numpy(xtr[rows]).to(dev)
    y = torch.from_numpy(ytr[rows]).to(dev)
    w_rows = float(w[ytr[rows]].sum())  # the class-weighted mean's denominator on this rank
    lossf = torch.nn.CrossEntropyLoss(weight=torch.tensor(w, dtype=torch.float32, device=dev))
    opt = torch.optim.LBFGS(model.parameters(), max_iter=tc.max_iter, line_search_fn="strong_wolfe",
                            tolerance_grad=1e-7, tolerance_change=1e-10)
    # no step hook: L-BFGS evaluates the closure several times per step, so the closure averages
    sync = distributed.GradientSync(model)

    def data_loss(value: float) -> float:
        tot, wt = distributed.all_sum(value * w_rows, w_rows)
        return tot / wt

    def closure():
        opt.zero_grad()
        fit = lossf(model(x), y)
        penalty = tc.l2 * model.fc.weight.pow(2).sum()
        (fit + penalty).backward()
        sync.weight = w_rows
        sync.reduce()
        return torch.tensor(data_loss(float(fit.detach())) + float(penalty.detach()))

    opt.step(closure)
    with torch.no_grad():
        final = data_loss(float(lossf(model(x), y)))
    return model.cpu().eval(), final


def train(data: str | Path, out: str | Path, *, split: str | None = None, arm: str = "both",
          tc: TrainConfig | None = None, seed: int = 0, device: str = "cpu", force: bool = False) -> dict:
    """Train the per-arm linear models on ``split`` (default every episode) and write ``out``.

    :param data: surgkit HDF5 file with per-arm (GRACE) or JIGSAWS gesture labels.
    :param out: run directory to write.
    :param split: training split, e.g. ``louo:3`` (every episode when None).
    :param arm: ``both`` (every labelled arm), ``right`` or ``left``.
    :param tc: settings (defaults: :class:`TrainConfig`).
    :param seed: initial-weight seed.
    :param device: ``cpu`` or ``cuda``.
    :param force: overwrite an existing run in ``out``.
    :returns: the manifest (also written to ``out/gesture_linear_run.json``).
    """
    import torch

    data, out, tc = Path(data), Path(out), tc or TrainConfig()
    if arm not in ("both", "right", "left"):
        raise SurgkitError(f"--arm must be both, right or left, got {arm!r}", field="--arm")
    if (out / MANIFEST).exists() and not force:
        raise SurgkitError("run directory already holds a gesture_linear run; pass --force", path=out)
    torch.set_num_threads(max(1, tc.threads))
    f = open_file(data)
    eids = D.episodes(f, split)
    plan = D.arm_models(f, eids[0])
    if arm != "both":
        if arm not in plan:
            raise SurgkitError(f"the file has no labels for the {arm} arm", path=data, field="--arm")
        plan = {arm: plan[arm]}
    manifest = {"kind": "gesture_linear_run", "data": str(data.resolve()), "digest": ckpt.file_digest(data),
                "split": split, "seed": seed, "train_config": asdict(tc), "models": {}, "summary": {}}
    for key, (arms, label) in plan.items():
        t0 = time.perf_counter()
        names = f.label_names(eids[0], label)
        if not names:
            raise SurgkitError("label stream carries no class names", path=data, field=label)
        spec = D.feature_spec(f, eids[0], arms, tc.window, tc.relative)
        pairs = [D.windows_and_labels(f, e, spec, label) for e in eids]
        x = np.concatenate([w for w, _ in pairs])
        y = np.concatenate([c for _, c in pairs])
        x, y = x[y >= 0], y[y >= 0]
        if len(y) == 0:
            raise SurgkitError("no labelled frames to train on", path=data, field=label)
        G.fit_norm(x, spec)
        model, loss = fit_one(G.normalise(x, spec), y, len(names), tc, seed, device)
        majority = int(np.bincount(y, minlength=len(names)).argmax())
        summary = {"frames": int(len(y)), "train_loss": round(loss, 6), "majority_class": names[majority],
                   "train_seconds": round(time.perf_counter() - t0, 3), "label_names": list(names)}
        manifest["models"][key] = f"{key}/model.pt"
        manifest["summary"][key] = summary
        if not distributed.world().main:  # under torchrun rank 0 alone writes
            continue
        ckpt.save(out / key / "model.pt", model_name=MODEL_NAME, config=model.cfg, state_dict=model.state_dict(),
                  data_file=data, split=split, seed=seed, norm={"mean": spec.mean, "std": spec.std},
                  features=spec.columns, force=True,
                  extra={"label": label, "label_names": list(names), "feature_spec": spec.to_dict(),
                         "majority_code": majority, "train_episodes": list(eids), "train_config": asdict(tc),
                         "summary": summary})
    if not distributed.world().main:
        return manifest
    write_text_atomic(out / MANIFEST, json.dumps(manifest, indent=2) + "\n", force=True)
    return manifest
