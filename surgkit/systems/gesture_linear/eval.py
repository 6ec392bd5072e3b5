"""``surgkit eval --metric f1-linear``: the linear gesture baseline scored as ``--metric f1`` scores GRACE.

For every scored episode each model labels every frame (frame t reads frames t and t-1 only, so
the offline pass equals an online one). JSON (scores in [0, 1]):

* ``right``, ``left`` (GRACE labels) or ``gesture`` (JIGSAWS): pooled over the scored frames,
  ``macro_f1``, ``accuracy``, ``n``, ``confusion_normalised``, ``labels``, ``edit``,
  ``f1@10/25/50``, ``n_trials``;
* ``fused``: the 4-class GRACE gesture from both arms, by the ``joint`` rule of
  :mod:`surgkit.systems.gestures.online` (when both arms are scored);
* top-level ``macro_f1``, ``accuracy``, ``n``: copied from ``fused`` (or the only model);
* ``baselines.majority``: the same blocks for a model that always predicts its arm's most
  frequent training class.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from surgkit.core.errors import SurgkitError
from surgkit.data.format import open_file
from surgkit.models import checkpoint as ckpt
from surgkit.systems.gesture_linear import data as D
from surgkit.systems.gesture_linear.train import MANIFEST, MODEL_NAME
from surgkit.systems.gestures import features as G
from surgkit.systems.gestures.eval import block  # the same frame-wise and segmental scores
from surgkit.systems.gestures.online import FUSED_NAMES, fuse, fused_truth


def model_paths(checkpoint: str | Path) -> dict[str, Path]:
    """key -> model.pt for a run directory (its manifest), or one checkpoint file or folder."""
    p = Path(checkpoint)
    if p.is_dir() and (p / MANIFEST).exists():
        try:
            man = json.loads((p / MANIFEST).read_text())
            return {k: p / v for k, v in man["models"].items()}
        except (json.JSONDecodeError, KeyError, AttributeError):
            raise SurgkitError("corrupt gesture_linear run manifest", path=p / MANIFEST) from None
    f = ckpt.resolve(p)
    return {f.parent.name: f}


def evaluate(checkpoint: str | Path, data: str | Path, split: str | None = None,
             episodes: Sequence[str] | None = None, json_out: str | Path | None = None,
             plot: str | Path | None = None, seed: int = 0, device: str = "cpu", **kwargs) -> dict[str, Any]:
    """Score a gesture_linear run on ``data``; see the module docstring for the JSON.

    :param checkpoint: run directory (``gesture_linear_run.json``) or one model's checkpoint.
    :param data: surgkit HDF5 file with the same streams and labels.
    :param split: episodes to score (e.g. ``louo:3/test``); default every episode.
    :param episodes: explicit episode ids instead of a split.
    :param json_out: unused here (the eval command writes the JSON).
    :param plot: not supported: this metric draws no plot.
    :param seed: unused (nothing is stochastic).
    :param device: ``cpu`` or ``cuda``.
    """
    import torch

    from surgkit.core.device import resolve_device

    if plot is not None:
        raise SurgkitError("--metric f1-linear draws no plot", field="--plot")
    dev = resolve_device(device)
    models = {}
    for key, path in model_paths(checkpoint).items():
        payload = ckpt.load(path, expect_model=MODEL_NAME)
        _, module = ckpt.build_model(payload)
        models[key] = (payload, module.to(dev), G.FeatureSpec.from_dict(payload["extra"]["feature_spec"]))
    f = open_file(data)
    eids = D.episodes(f, split, episodes)
    trials: dict[str, list] = {}
    majority: dict[str, list] = {}
    probs: dict[str, list] = {}
    for eid in eids:
        for key, (payload, module, spec) in models.items():
            w, y = D.windows_and_labels(f, eid, spec, payload["extra"]["label"])
            with torch.no_grad():
                logits = module(torch.from_numpy(G.normalise(w, spec)).to(dev)).cpu()
            p = torch.softmax(logits, -1).numpy().astype(np.float64)
            trials.setdefault(key, []).append((y, p.argmax(1)))
            majority.setdefault(key, []).append((y, np.full(len(y), payload["extra"]["majority_code"])))
            probs.setdefault(key, []).append(p)
    names = {k: m[0]["extra"]["label_names"] for k, m in models.items()}
    result: dict[str, Any] = {"metric": "f1-linear", "causal": True, "checkpoint": str(checkpoint),
                              "data": str(data), "episodes": len(eids), "fusion": "joint"}
    result.update({k: block(v, names[k]) for k, v in trials.items()})
    base = {k: block(v, names[k]) for k, v in majority.items()}
    if {"left", "right"} <= set(models):
        fused, fused_major = [], []
        for i in range(len(eids)):
            truth = fused_truth(trials["left"][i][0], trials["right"][i][0])
            pl, pr = probs["left"][i], probs["right"][i]
            fused.append((truth, np.array([fuse(a, b, "joint") for a, b in zip(pl, pr)], dtype=np.int64)))
            ml, mr = majority["left"][i][1], majority["right"][i][1]
            fused_major.append((truth, np.array([fuse(np.eye(2)[a], np.eye(3)[b], "joint")
                                                 for a, b in zip(ml, mr)], dtype=np.int64)))
        result["fused"] = block(fused, FUSED_NAMES)
        base["fused"] = block(fused_major, FUSED_NAMES)
    head = result.get("fused") or result[next(iter(trials))]
    result["macro_f1"], result["accuracy"], result["n"] = head["macro_f1"], head["accuracy"], head["n"]
    result["baselines"] = {"majority": base}
    return result
