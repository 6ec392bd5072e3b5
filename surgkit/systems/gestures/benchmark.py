"""The gesture benchmark table of ``make reproduce-gestures``: one row per model, online and offline.

Rows, each scored per LOUO fold the same way (:func:`eval.evaluate` for the trained models,
the same metric functions for the baselines) and reported as mean ± std over folds with the
worst fold:

- ``majority``: the training folds' most frequent label on every frame (online);
- ``logreg``: per-frame logistic regression (scikit-learn) on the gesture feature columns (online);
- ``lstm``: GRACE's windowed LSTMs, the paper's recipe (online);
- ``mstcn``: the multi-stage TCN, causal (online) and ``--offline``;
- ``gru``: the GRU with MS-TCN refinement stages, causal (online) and ``--offline``.

Each sequence model trains with its recipe files (configs/gestures/<model>_{online,offline}.toml).
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from surgkit.data.format import open_file
from surgkit.metrics import classification as C

KEYS = ("accuracy", "macro_f1", "edit", "f1@10", "f1@25", "f1@50")


def _fold_block(trials: Sequence[tuple[np.ndarray, np.ndarray]], n_classes: int) -> dict:
    yt = np.concatenate([t for t, _ in trials])
    yp = np.concatenate([p for _, p in trials])
    out = C.frame_scores(yt, yp, n_classes)
    out.pop("confusion_normalised", None)
    out.update(C.segmental_scores(trials))
    return out


def _row(per_fold: dict[str, dict], online: bool, extra: dict | None = None) -> dict:
    worst = min(per_fold, key=lambda u: per_fold[u]["accuracy"])
    return {"online": online, "mean_std": {k: C.mean_std([b[k] for b in per_fold.values()]) for k in KEYS},
            "worst_fold": {"fold": worst, "accuracy": per_fold[worst]["accuracy"]},
            "per_fold": {u: {k: b[k] for k in (*KEYS, "n")} for u, b in per_fold.items()}, **(extra or {})}


def frame_baselines(data: Path, key: str = "gesture") -> dict[str, dict]:
    """``majority`` and ``logreg`` rows for one label block (``gesture``, ``right`` or ``left``)."""
    from sklearn.linear_model import LogisticRegression
    from sklearn.preprocessing import StandardScaler

    from surgkit.data import streams as S
    from surgkit.systems.gestures import features as G
    from surgkit.systems.gestures.train import folds_of

    f = open_file(data)
    arms = S.ARMS if key == "gesture" else (G.ARM_OF_SIDE[key],)
    label = G.DEFAULT_LABEL["both" if key == "gesture" else key]
    first = f.episode_ids()[0]
    spec = G.FeatureSpec(arms=arms, groups=G.detect_groups(f.stream_names(first), arms), window=1, relative=False)
    n_cls = len(f.label_names(first, label))
    feats = {e: G.raw_features(G.episode_streams(f, e, spec), spec) for e in f.episode_ids()}
    labs = {e: f.labels(e, label).astype(int) for e in f.episode_ids()}
    per: dict[str, dict[str, dict]] = {"majority": {}, "logreg": {}}
    for u, sp in folds_of(f).items():
        xtr = np.concatenate([feats[e] for e in sp["train"]])
        ytr = np.concatenate([labs[e] for e in sp["train"]])
        keep = ytr >= 0
        sc = StandardScaler().fit(xtr[keep])
        lr = LogisticRegression(max_iter=300).fit(sc.transform(xtr[keep]), ytr[keep])
        maj = int(np.bincount(ytr[keep]).argmax())
        tri = {"majority": [], "logreg": []}
        for e in sp["test"]:
            y = labs[e]
            tri["logreg"].append((y, lr.predict(sc.transform(feats[e])).astype(int)))
            tri["majority"].append((y, np.full(len(y), maj)))
        for kind, trials in tri.items():
            per[kind][u] = _fold_block(trials, n_cls)
    return {kind: _row(p, online=True) for kind, p in per.items()}


def eval_row(ev: dict, key: str, extra: dict | None = None) -> dict:
    """A benchmark row from an ``eval --metric f1`` result (block ``key``)."""
    per = {u: v[key] for u, v in ev["folds"].items() if key in v}
    row = _row(per, online=bool(ev["online"]), extra=extra)
    row["bootstrap"] = ev.get("bootstrap", {}).get(key)
    row["tick_ms"] = ev["timing"]["step_ms_mean"]
    return row


def row_recipe(model: str, mode: str, data_set: str | None = None) -> str:
    """The recipe name of a benchmark row: ``<model>_<data_set>_<mode>`` where that file exists
    (a data set's own budget), else the model's default ``<model>_<mode>``."""
    from surgkit.core.config import recipe_path
    from surgkit.core.errors import SurgkitError

    if data_set:
        try:
            recipe_path(f"gestures/{model}_{data_set}_{mode}.toml")
            return f"{model}_{data_set}_{mode}"
        except SurgkitError:
            pass
    return f"{model}_{mode}"


def seq_rows(data: Path, work: Path, model: str, *, seed: int, key: str, sets: Sequence[str] = (),
             modes: Sequence[str] = ("online", "offline"), data_set: str | None = None) -> dict[str, dict]:
    """Train and score one sequence model LOUO, causal (row ``model``) and offline (``model_offline``),
    with :func:`row_recipe`'s recipes."""
    from surgkit.core.config import recipe_path, resolve
    from surgkit.core.jsonio import write_json
    from surgkit.systems.gestures import seqtrain as Q
    from surgkit.systems.gestures.eval import evaluate
    from surgkit.systems.gestures.train import train

    out = {}
    for name, cfg in [(model if m == "online" else f"{model}_offline", row_recipe(model, m, data_set)) for m in modes]:
        rec = resolve({"train": Q.SeqTrainConfig, "model": Q.SeqModelRecipe},
                      config=recipe_path(f"gestures/{cfg}.toml"), sets=list(sets))
        t0 = time.time()
        run = work / name
        train(data, run, all_folds=True, seed=seed, force=True, model=model,
              seq_recipe=Q.SeqModelRecipe(**rec["model"]), seq_tc=Q.SeqTrainConfig(**rec["train"]))
        t1 = time.time()
        jpath = work / f"{name}_eval.json"
        ev = evaluate(run, data, json_out=jpath, seed=seed)
        write_json(ev, jpath, force=True)
        others = {k: {m: ev["mean_std"][k][m]["mean"] for m in ("accuracy", "macro_f1", "edit")}
                  for k in ev["mean_std"] if k != key}
        out[name] = eval_row(ev, key, {"recipe": f"configs/gestures/{cfg}.toml", "overrides": list(sets),
                                       "other_blocks_mean": others,
                                       "train_wall_s": round(t1 - t0, 1), "eval_wall_s": round(time.time() - t1, 1),
                                       "strip_png": ev.get("worst_trial", {}).get("strip_png")})
    return out


def table(title: str, rows: dict[str, dict]) -> str:
    """Markdown: one line per model, mean ± std over folds and the worst fold."""
    def ms(r: dict, k: str) -> str:
        v = r["mean_std"][k]
        return f"{v['mean']:.3f} ± {v['std']:.3f}"

    lines = [f"### {title}", "", "| model | online | accuracy | macro F1 | edit | F1@10 | F1@25 | F1@50 | worst fold "
             "(accuracy) | tick ms |", "|---|---|---|---|---|---|---|---|---|---|"]
    for name, r in rows.items():
        if not r or "mean_std" not in r:
            continue
        tick = r.get("tick_ms")
        lines.append(f"| {name} | {'yes' if r['online'] else 'no'} | " + " | ".join(ms(r, k) for k in KEYS)
                     + f" | {r['worst_fold']['fold']} ({r['worst_fold']['accuracy']:.3f}) | "
                     + (f"{tick:.2f}" if tick else "–") + " |")
    return "\n".join(lines)


def summary_any(rows: dict[str, Any]) -> dict[str, float]:
    """name -> mean accuracy, for the printed side-by-side."""
    return {n: r["mean_std"]["accuracy"]["mean"] for n, r in rows.items() if r and "mean_std" in r}


SEQ_MODELS = ("mstcn", "gru")
BLOCKS = {"jigsaws": "gesture", "grace": "right"}  # the block each table reports (GRACE: the hard arm)


def ingest_sets(jroot: Path | None, grace_csvs: Sequence[Path], work: Path) -> dict[str, Path]:
    """The JIGSAWS Suturing and GRACE files of the benchmark (those whose recordings exist)."""
    from surgkit.data.readers.grace import ingest_grace
    from surgkit.data.readers.jigsaws import ingest_jigsaws

    work.mkdir(parents=True, exist_ok=True)
    out = {}
    if jroot is not None:
        out["jigsaws"] = work / "jigsaws.h5"
        ingest_jigsaws(jroot, out["jigsaws"], force=True, labelled_only=True)
    if grace_csvs:
        out["grace"] = work / "grace.h5"
        ingest_grace(list(grace_csvs), out["grace"], force=True)
    return out


# wall seconds of each job in the last full reproduction (the first ~20 min beside the main
# process's LSTMs), so that a pool of two workers takes the costliest first and both end together
JOB_CPU_S = {("jigsaws", "gru", "offline"): 1165, ("jigsaws", "mstcn", "offline"): 1024,
             ("jigsaws", "mstcn", "online"): 742, ("jigsaws", "gru", "online"): 550,
             ("grace", "gru", "offline"): 342, ("grace", "gru", "online"): 218,
             ("grace", "mstcn", "offline"): 147, ("grace", "mstcn", "online"): 129}


def jobs(names: Sequence[str]) -> list[tuple[str, str, str]]:
    """(data set, model, mode) of every benchmark job, the costliest first (:data:`JOB_CPU_S`), the
    baselines last."""
    out = [(n, m, mode) for m in SEQ_MODELS for mode in ("offline", "online") for n in names]
    out.sort(key=lambda j: -JOB_CPU_S.get(j, 0))
    return out + [(n, "baselines", "online") for n in names]


def sequence_job(name: str, data: Path, model: str, work: Path, seed: int, epochs: int | None = None,
                 mode: str | None = None) -> dict:
    """One model's rows on one data set (``model`` ``baselines``: majority and logistic regression;
    ``mode`` ``online`` or ``offline``, default both), in a process of its own (one torch thread)
    beside the rest of the reproduction."""
    import torch

    torch.set_num_threads(1)
    t0 = time.time()
    key = BLOCKS[name]
    if model == "baselines":
        rows = frame_baselines(data, key)
    else:
        # a per-arm data set trains only the arm its table reports (GRACE: the right; the left arm's
        # >= 0.97 is the LSTMs'), at half the CPU of both arms
        sets = [f"model.arm={key}"] if key in ("left", "right") else []
        rows = seq_rows(data, work / name, model, seed=seed, key=key, data_set=name,
                        sets=sets + ([f"train.epochs={epochs}"] if epochs is not None else []),
                        modes=("online", "offline") if mode is None else (mode,))
    return {"rows": rows, "wall_s": round(time.time() - t0, 1)}
