"""``surgkit eval --metric f1``: online gesture recognition scored as GRACE and MS-TCN do.

A windowed LSTM scores every causal window of a trial in one batch (:func:`run_windows`:
the windows :class:`~surgkit.systems.gestures.features.OnlineWindow` builds tick by tick, so a
prediction at frame t only ever saw frames <= t), then the causal post-processing runs frame by
frame. The first :data:`TICKS` frames of each fold's first trial also go through
:class:`GestureRecognizer.step` (the Policy object the camera controller runs): that times the
tick, and its outputs must equal the batch's. A LOUO run directory is scored fold by fold, each fold
on the episodes of its held-out user found in ``--data`` (by the ``user``
episode attribute); a run trained on the whole file (or a single fold or model
directory) is scored on every selected episode of ``--data``, which can be any
file with the same streams (e.g. a new user ingested later).

JSON (all scores in [0, 1]):

* top level ``right``, ``left``, ``fused`` (or ``gesture`` for a joint JIGSAWS model):
  pooled over all scored frames -- ``macro_f1``, ``accuracy``, ``n`` (frames),
  ``confusion_normalised`` (rows = truth), ``edit`` and ``f1@10/25/50`` -- and
  top-level ``macro_f1``/``accuracy``/``n`` copied from ``fused`` (or ``gesture``);
* ``folds.<user>``: the same blocks per fold;
* ``mean_std``: mean and std over folds of macro_f1, accuracy, edit, f1@k;
  ``worst_fold``: the fold with the lowest macro F1 per block;
* ``variants``: the same pooled/mean±std summary for other fusion rules and
  smoothing constants, computed by re-running the causal post-processing on the
  per-frame model outputs of the same pass (the models' outputs do not depend on
  post-processing);
* ``timing``: online step time per 30 Hz tick (both models), mean and p95, in ms.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np

from surgkit.data.format import open_file
from surgkit.core.errors import SurgkitError
from surgkit.metrics import classification as C
from surgkit.systems.gestures.online import (FUSED_NAMES, GestureRecognizer, PostProcessor, find_model_sets,
                                          fused_truth, load_model)

DEFAULT_VARIANTS: list[tuple[str, float]] = [("max_conf", 0.0), ("joint", 0.0)]
TICKS = 600  # live ticks per fold (20 s at 30 Hz): the step time, and the check against the batch


def block(trials: Sequence[tuple[np.ndarray, np.ndarray]], names: Sequence[str]) -> dict:
    """Frame-wise and segmental scores of a set of trials for one label set."""
    if not trials:
        return {"n": 0}
    yt = np.concatenate([t for t, _ in trials])
    yp = np.concatenate([p for _, p in trials])
    out = C.frame_scores(yt, yp, len(names))
    out["labels"] = list(names)
    out.update(C.segmental_scores(trials))
    return out


SUMMARY_KEYS = ("macro_f1", "accuracy", "edit", "f1@10", "f1@25", "f1@50")


def over_folds(per_fold: dict[str, dict]) -> tuple[dict, dict]:
    """mean±std over folds per block, and the worst fold by macro F1."""
    ms: dict[str, dict] = {}
    worst: dict[str, dict] = {}
    keys = sorted({k for v in per_fold.values() for k, b in v.items() if isinstance(b, dict) and "macro_f1" in b})
    for k in keys:
        vals = {fold: v[k] for fold, v in per_fold.items() if k in v and "macro_f1" in v[k]}
        ms[k] = {m: C.mean_std([b[m] for b in vals.values()]) for m in SUMMARY_KEYS}
        ms[k]["n"] = int(sum(b["n"] for b in vals.values()))
        w = min(vals, key=lambda fo: vals[fo]["macro_f1"])
        worst[k] = {"fold": w, "macro_f1": vals[w]["macro_f1"], "accuracy": vals[w]["accuracy"], "n": vals[w]["n"]}
    return ms, worst


def _plot_confusions(blocks: dict[str, dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [k for k, b in blocks.items() if b.get("n")]
    fig, axes = plt.subplots(1, len(keys), figsize=(3.6 * len(keys), 3.4), squeeze=False)
    for ax, k in zip(axes[0], keys):
        m = np.asarray(blocks[k]["confusion_normalised"])
        names = blocks[k]["labels"]
        ax.imshow(m, vmin=0, vmax=1, cmap="Blues")
        ax.set_xticks(range(len(names)), names, rotation=90 if len(names) > 6 else 0, fontsize=7)
        ax.set_yticks(range(len(names)), names, fontsize=7)
        if len(names) <= 6:
            for i in range(len(names)):
                for j in range(len(names)):
                    ax.text(j, i, f"{m[i, j]:.2f}", ha="center", va="center", fontsize=8,
                            color="white" if m[i, j] > 0.5 else "black")
        ax.set_title(f"{k}: F1 {blocks[k]['macro_f1']:.2f}, acc {blocks[k]['accuracy']:.2f}", fontsize=9)
        ax.set_xlabel("predicted")
        ax.set_ylabel("true")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run_online(rec: GestureRecognizer, f, eid: str, limit: int | None = None) -> dict[str, Any]:
    """Replay one episode (its first ``limit`` frames) through ``rec`` frame by frame; return
    per-frame raw outputs."""
    names = set(f.stream_names(eid))
    n = f.n_frames(eid) if limit is None else min(limit, f.n_frames(eid))
    arrays = {k: f.stream(eid, k)[:n] for k in names}
    rec.reset()
    raw = {k: np.zeros((n, len(m.names))) for k, m in rec.models.items()}
    fused = np.full(n, -1, dtype=np.int64)
    step_s = np.zeros(n)
    t_s = f.time(eid)
    for t in range(n):
        obs = {k: a[t] for k, a in arrays.items()}
        obs["time_s"] = float(t_s[t])
        out = rec.step(obs)
        for k, p in out["raw_probs"].items():
            raw[k][t] = p
        if out["fused_code"] is not None:
            fused[t] = out["fused_code"]
        step_s[t] = rec.last_step_s
    return {"raw": raw, "fused": fused, "step_s": step_s}


def window_probs(m, streams: dict[str, np.ndarray], where: str, chunk: int = 4096) -> np.ndarray:
    """(N, C) softmax outputs of one windowed LSTM over every causal window of a trial, batched."""
    import torch

    from surgkit.systems.gestures import features as G

    w = G.normalise(G.windows(G.raw_features(streams, m.spec, where=where), m.spec), m.spec)
    dev = next(m.module.parameters()).device
    out = []
    with torch.no_grad():
        for i in range(0, len(w), chunk):
            x = torch.from_numpy(np.ascontiguousarray(w[i:i + chunk])).to(dev)
            out.append(torch.softmax(m.module(x), -1).cpu().numpy().astype(np.float64))
    return np.concatenate(out) if out else np.zeros((0, len(m.names)))


def run_windows(rec: GestureRecognizer, f, eid: str, fusion: str, smooth_s: float, rate: float,
                ticks: int = 0) -> dict[str, Any]:
    """:func:`run_online`'s outputs from batched windows; the first ``ticks`` frames are also
    stepped live, timed, and must give the same raw outputs."""
    from surgkit.systems.gestures import features as G

    streams = G.episode_streams(f, eid, next(iter(rec.models.values())).spec)  # the same for every model
    raw = {k: window_probs(m, streams, eid) for k, m in rec.models.items()}
    _, fused = post_process(raw, fusion, smooth_s, rate)
    step_s = np.zeros(0)
    if ticks:
        live = run_online(rec, f, eid, limit=ticks)
        for k, p in live["raw"].items():
            if not np.allclose(p, raw[k][:len(p)], atol=1e-5):
                raise AssertionError(f"{eid}/{k}: the live recognizer and the batched windows disagree "
                                     f"(max {np.abs(p - raw[k][:len(p)]).max():.2e})")
        step_s = live["step_s"]
    n = f.n_frames(eid)
    return {"raw": raw, "fused": fused if fused is not None else np.full(n, -1, dtype=np.int64), "step_s": step_s}


def run_sequence(models: dict, f, eid: str, fusion: str, smooth_s: float, rate: float,
                 time_ticks: bool = True) -> dict[str, Any]:
    """One trial through whole-trial sequence models: the same outputs as :func:`run_online`.

    :param time_ticks: also time the causal models tick by tick (evaluate does so on one trial
        per fold: the timing is of the model, not of the trial, and stepping costs ms per tick).
    """
    from surgkit.systems.gestures import seqonline as SO

    raw = {k: SO.run_trial(m, f, eid) for k, m in models.items()}
    _, fused = post_process(raw, fusion, smooth_s, rate)
    ticks = [SO.tick_times(m, f, eid) if time_ticks else np.zeros(0) for m in models.values()]
    step_s = np.sum(ticks, axis=0) if all(len(t) for t in ticks) else np.zeros(0)
    return {"raw": raw, "fused": fused if fused is not None else np.full(f.n_frames(eid), -1), "step_s": step_s}


def post_process(raw: dict[str, np.ndarray], fusion: str, smooth_s: float, rate_hz: float
                 ) -> tuple[dict[str, np.ndarray], np.ndarray | None]:
    """Re-run the causal post-processing frame by frame over recorded raw probabilities."""
    pp = PostProcessor(fusion, smooth_s, rate_hz)
    n = len(next(iter(raw.values())))
    preds = {k: np.zeros(n, dtype=np.int64) for k in raw}
    fused = np.zeros(n, dtype=np.int64) if {"left", "right"} <= set(raw) else None
    for t in range(n):
        sm, fu = pp({k: v[t] for k, v in raw.items()})
        for k, p in sm.items():
            preds[k][t] = int(np.argmax(p))
        if fused is not None:
            fused[t] = fu
    return preds, fused


def evaluate(checkpoint: str | Path, data: str | Path, split: str | None = None,
             episodes: Sequence[str] | None = None, json_out: str | Path | None = None,
             plot: str | Path | None = None, seed: int = 0, fusion: str | None = None,
             smooth_s: float | None = None, variants: Sequence[tuple[str, float]] | None = None,
             device: str = "cpu", **kwargs) -> dict:
    """Score gesture checkpoints online on ``data``; see the module docstring for the JSON.

    :param device: where the LSTMs run (``cpu`` or ``cuda``).
    """
    import torch

    torch.set_num_threads(1)
    sets = find_model_sets(checkpoint)
    f = open_file(data)
    if split is not None:
        candidates = f.split(split)
    elif episodes:
        have = set(f.episode_ids())
        for e in episodes:
            if e not in have:
                raise SurgkitError(f"no episode {e!r}", path=data, field="--episode")
        candidates = list(episodes)
    else:
        candidates = f.episode_ids()
    first = next(iter(sets.values()))
    fusion = fusion or first.get("fusion") or "joint"
    smooth_s = float(smooth_s if smooth_s is not None else (first.get("smooth_s") or 0.0))
    variants = list(variants) if variants is not None else list(DEFAULT_VARIANTS)
    if (fusion, smooth_s) not in variants:
        variants.insert(0, (fusion, smooth_s))
    per_fold: dict[str, dict] = {}
    var_trials: dict[str, dict[str, dict[str, list]]] = {}  # variant -> fold -> key -> trials
    names_of: dict[str, list[str]] = {}
    skipped = []
    steps: list[np.ndarray] = []
    offline = False
    fold_of_user: dict[str, str] = {}
    for fold, s in sets.items():
        user = s.get("user")
        eids = [e for e in candidates if user is None or str(f.episode_attrs(e).get("user")) == str(user)]
        if not eids:
            skipped.append(fold)
            continue
        models = {k: load_model(p, k, device=device) for k, p in s["models"].items()}
        sequence = any(m.sequence for m in models.values())
        offline = offline or any(not m.causal for m in models.values())
        rec = None if sequence else GestureRecognizer(models, fusion=fusion, smooth_s=smooth_s)
        rate = next(iter(models.values())).spec.rate_hz
        for k, m in models.items():
            names_of[k] = m.names
        truths: list[dict[str, np.ndarray]] = []
        outs = []
        for eid in eids:
            tr = {}
            for k, m in models.items():
                tr[k] = f.labels(eid, m.label).astype(np.int64)  # raises a clear error if absent
            if {"left", "right"} <= set(models):
                tr["fused"] = fused_truth(tr["left"], tr["right"])
            truths.append(tr)
            first_trial = eid == eids[0]  # the fold's first trial is also run tick by tick, and timed
            outs.append(run_windows(rec, f, eid, fusion, smooth_s, rate, ticks=TICKS if first_trial else 0)
                        if rec is not None else
                        run_sequence(models, f, eid, fusion, smooth_s, rate, time_ticks=first_trial))
            steps.append(outs[-1]["step_s"])
        for fu, sm in variants:
            vname = f"{fu}+ema{sm:g}s"
            fold_trials: dict[str, list] = {}
            for tr, o in zip(truths, outs):
                preds, fused = post_process(o["raw"], fu, sm, rate)
                if fu == fusion and sm == smooth_s and fused is not None:
                    # the Policy's own fused output must equal the recomputation
                    assert np.array_equal(fused, o["fused"]), "post-processing is not deterministic"
                for k in models:
                    fold_trials.setdefault(k, []).append((tr[k], preds[k]))
                if fused is not None:
                    fold_trials.setdefault("fused", []).append((tr["fused"], fused))
            var_trials.setdefault(vname, {})[fold] = fold_trials
        main = var_trials[f"{fusion}+ema{smooth_s:g}s"][fold]
        per_fold[str(user if user is not None else fold)] = {
            k: block(v, FUSED_NAMES if k == "fused" else names_of[k]) for k, v in main.items()}
        per_fold[str(user if user is not None else fold)]["episodes"] = eids
        fold_of_user[str(user if user is not None else fold)] = fold
    if not per_fold:
        raise SurgkitError(f"no episodes to score for folds {skipped} (held-out users absent from the file?)",
                           path=data, field="user")
    names_of["fused"] = FUSED_NAMES

    def pooled(vname: str) -> dict[str, dict]:
        allk: dict[str, list] = {}
        for ft in var_trials[vname].values():
            for k, v in ft.items():
                allk.setdefault(k, []).extend(v)
        return {k: block(v, names_of[k]) for k, v in allk.items()}

    main_name = f"{fusion}+ema{smooth_s:g}s"
    result: dict[str, Any] = {"metric": "f1", "online": not offline, "checkpoint": str(checkpoint), "data": str(data),
                              "fusion": fusion, "smooth_s": smooth_s}
    top = pooled(main_name)
    result.update(top)
    head = top.get("fused") or top.get("gesture") or next(iter(top.values()))
    result["macro_f1"], result["accuracy"], result["n"] = head["macro_f1"], head["accuracy"], head["n"]
    result["folds"] = per_fold
    ms, worst = over_folds(per_fold)
    result["mean_std"], result["worst_fold"] = ms, worst
    result["skipped_folds"] = skipped
    result["variants"] = {}
    for vname in var_trials:
        pb = pooled(vname)
        vf = {}
        for fold, ft in var_trials[vname].items():
            vf[fold] = {k: block(v, names_of[k]) for k, v in ft.items()}
        vms, vworst = over_folds(vf)
        result["variants"][vname] = {
            k: {"macro_f1": b["macro_f1"], "accuracy": b["accuracy"], "edit": b["edit"], "n": b["n"],
                "mean_macro_f1": vms[k]["macro_f1"]["mean"], "std_macro_f1": vms[k]["macro_f1"]["std"],
                "mean_accuracy": vms[k]["accuracy"]["mean"], "worst_fold_macro_f1": vworst[k]["macro_f1"]}
            for k, b in pb.items()}
    st = np.concatenate(steps) * 1e3
    # an offline model has no tick: it needs the whole trial first
    result["timing"] = {"step_ms_mean": float(st.mean()) if len(st) else None,
                        "step_ms_p95": float(np.percentile(st, 95)) if len(st) else None,
                        "n_steps": int(len(st)), "models_per_step": len(first["models"])}
    from surgkit.systems.gestures import report as R

    main_trials = var_trials[main_name]
    result["bootstrap"] = {k: R.bootstrap([t for ft in main_trials.values() for t in ft.get(k, [])], seed=seed)
                           for k in top}
    head_key = "fused" if "fused" in top else ("gesture" if "gesture" in top else next(iter(top)))
    wuser = worst[head_key]["fold"]
    wtrials = main_trials[fold_of_user[wuser]][head_key]
    accs = [C.accuracy(t, p) if len(t) else 1.0 for t, p in wtrials]
    wi = int(np.argmin(accs))
    wtrial = per_fold[wuser]["episodes"][wi]
    result["worst_trial"] = {"block": head_key, "fold": wuser, "episode": wtrial, "accuracy": accs[wi],
                             "n": int(len(wtrials[wi][0]))}
    strip = (Path(json_out).with_name(Path(json_out).stem + "_strip.png") if json_out and str(json_out) != "-"
             else (Path(plot).with_name(Path(plot).stem + "_strip.png") if plot else None))
    if strip is not None:
        t, p = wtrials[wi]
        R.strip_plot(strip, t, p, names_of[head_key], f"{wtrial} (fold {wuser}, the worst fold's worst trial): "
                     f"accuracy {accs[wi]:.3f}", rate_hz=rate)
        result["worst_trial"]["strip_png"] = str(strip)
    png = Path(plot) if plot else (Path(json_out).with_name(Path(json_out).stem + "_confusion.png")
                                   if json_out and str(json_out) != "-" else None)
    if png is not None:
        from surgkit.core.fileio import atomic_path

        png.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(png, force=True) as tmp:
            _plot_confusions(top, Path(str(tmp) + ".png"))
            Path(str(tmp) + ".png").rename(tmp)
        result["confusion_png"] = str(png)
    return result


def demo_step(out: Path, ckpt: Path, seed: int) -> dict:
    """``make demo`` step: synth suturing -> train one LOUO fold briefly -> online F1 (about a minute)."""
    from surgkit.systems.gestures.synth import write
    from surgkit.systems.gestures.train import TrainConfig, train

    data = Path(out) / "synth_suturing.h5"
    write(data, users=3, trials=1, seed=seed, stitches=4, force=True)
    run = Path(ckpt) / "gesture"
    man = train(data, run, fold="louo:1", tc=TrainConfig(epochs=12, stride=2, batch_size=128), seed=seed, force=True)
    res = evaluate(run, data, json_out=Path(out) / "gesture_f1.json")
    from surgkit.core.jsonio import write_json

    write_json(res, Path(out) / "gesture_f1.json")
    s = man["folds"]["louo_1"]["summary"]
    return {"data": str(data), "run": str(run), "right_macro_f1": round(res["right"]["macro_f1"], 3),
            "left_macro_f1": round(res["left"]["macro_f1"], 3),
            "fused_macro_f1_max_conf": round(res["variants"]["max_conf+ema0s"]["fused"]["macro_f1"], 3),
            "fused_macro_f1_joint": round(res["variants"]["joint+ema0s"]["fused"]["macro_f1"], 3),
            "n": res["n"], "train_windows_per_s": s["right"]["train_windows_per_s"],
            "online_step_ms": round(res["timing"]["step_ms_mean"], 2)}
