"""Bootstrap intervals over trials and the segmentation strip plot of ``eval --metric f1``."""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from surgkit.metrics import classification as C

BOOT_KEYS = ("accuracy", "macro_f1", "edit", "f1@10")


def pooled_scores(trials: Sequence[tuple[np.ndarray, np.ndarray]]) -> dict[str, float]:
    """:data:`BOOT_KEYS` of the trials pooled, each metric as `eval` scores a block (the reference)."""
    yt = np.concatenate([t for t, _ in trials])
    yp = np.concatenate([p for _, p in trials])
    seg = C.segmental_scores(trials, overlaps=(0.1,))
    return {"accuracy": C.accuracy(yt, yp), "macro_f1": C.macro_f1(yt, yp), "edit": seg["edit"], "f1@10": seg["f1@10"]}


def trial_counts(trials: Sequence[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """Per-trial sufficient statistics of :data:`BOOT_KEYS`: ``(counts, edits)``.

    ``counts`` (n_trials, 2 + 3 L + 3): correct and labelled frames; TP, FP and FN frames of each of
    the L labels seen anywhere; TP, FP and FN segments at IoU 0.1. ``edits`` (n_trials,): each trial's
    edit score. Every pooled score of a set of trials is a function of the sums of their rows (and
    the mean of their edits), so a resample costs a sum instead of a re-scoring.
    """
    pairs = [C.labelled(t, p) for t, p in trials]
    labels = np.unique(np.concatenate([np.concatenate([t, p]) for t, p in pairs]))
    rows, edits = [], []
    for (t, p), (rt, rp) in zip(pairs, trials):
        hit_t, hit_p = t[:, None] == labels[None], p[:, None] == labels[None]
        tp = np.sum(hit_t & hit_p, 0)
        rows.append(np.concatenate([[np.sum(t == p), len(t)], tp, hit_p.sum(0) - tp, hit_t.sum(0) - tp,
                                    C.f1_counts(rt, rp, 0.1)]))
        edits.append(C.edit_score(rt, rp))
    return np.asarray(rows, dtype=np.int64), np.asarray(edits, dtype=np.float64)


def scores_from_counts(counts: np.ndarray, edits: np.ndarray) -> np.ndarray:
    """:data:`BOOT_KEYS` of the trials whose rows are given, as :func:`pooled_scores` computes them."""
    s = counts.sum(0)
    n_lab = (len(s) - 5) // 3
    tp, fp, fn = s[2:2 + n_lab], s[2 + n_lab:2 + 2 * n_lab], s[2 + 2 * n_lab:2 + 3 * n_lab]
    seen = (tp + fp + fn) > 0  # scikit-learn's default labels: those in the truth or the prediction
    f1 = 2 * tp[seen] / (2 * tp[seen] + fp[seen] + fn[seen])
    acc = s[0] / s[1] if s[1] else float("nan")
    macro = float(np.mean(f1)) if seen.any() else float("nan")
    return np.array([acc, macro, float(np.mean(edits)), C.f1_from_counts(*(int(v) for v in s[-3:]))])


def bootstrap(trials: Sequence[tuple[np.ndarray, np.ndarray]], seed: int = 0, n_resamples: int = 1000,
              level: float = 0.95) -> dict:
    """95 % percentile intervals of the pooled scores, resampling whole trials with replacement.

    ``scipy.stats.bootstrap`` draws the trial indices (seeded, so the same run gives the same
    JSON); every resample is scored exactly as the pooled block is, from the trials' sufficient
    statistics (:func:`trial_counts`). With fewer than two trials there is nothing to resample and
    the intervals are null.
    """
    from scipy import stats

    trials = [(np.asarray(t), np.asarray(p)) for t, p in trials if len(t)]
    out: dict = {"level": level, "n_trials": len(trials), "n_resamples": n_resamples, "seed": seed,
                 "method": "percentile"}
    if len(trials) < 2:
        return {**out, **{k: None for k in BOOT_KEYS}}
    idx = np.arange(len(trials))
    counts, edits = trial_counts(trials)

    def stat(i):  # every score of one resample at once (a vector-valued statistic)
        i = np.asarray(i, dtype=int)
        return scores_from_counts(counts[i], edits[i])

    r = stats.bootstrap((idx,), stat, vectorized=False, n_resamples=n_resamples, confidence_level=level,
                        method="percentile", random_state=np.random.default_rng(seed))
    lo, hi = np.atleast_1d(r.confidence_interval.low), np.atleast_1d(r.confidence_interval.high)
    boots = {k: [float(lo[i]), float(hi[i])] for i, k in enumerate(BOOT_KEYS)}
    return {**out, **boots}


def strip_plot(path: str | Path, truth: np.ndarray, pred: np.ndarray, names: Sequence[str], title: str,
               rate_hz: float = 30.0) -> Path:
    """Ground truth above prediction as coloured strips over time; unlabelled frames blank."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap

    from surgkit.core.fileio import atomic_path

    k = len(names)
    cmap = ListedColormap(plt.get_cmap("tab20")(np.arange(k) % 20))
    fig, ax = plt.subplots(figsize=(10, 2.4))
    for row, (y, label) in enumerate(((truth, "truth"), (pred, "prediction"))):
        y = np.ma.masked_less(np.asarray(y, dtype=float), 0)
        ax.imshow(y[None], aspect="auto", cmap=cmap, vmin=-0.5, vmax=k - 0.5, interpolation="nearest",
                  extent=(0, len(y) / rate_hz, 1.9 - row, 1.1 - row))
    ax.set_yticks([1.5, 0.5], ["truth", "prediction"])
    ax.set_ylim(0, 2)
    ax.set_xlabel("time (s)")
    ax.set_title(title, fontsize=9)
    used = sorted({int(v) for v in np.concatenate([truth, pred]) if v >= 0})
    handles = [plt.Rectangle((0, 0), 1, 1, color=cmap(i)) for i in used]
    ax.legend(handles, [names[i] for i in used], ncol=min(8, len(used)), fontsize=7, loc="upper center",
              bbox_to_anchor=(0.5, -0.6), frameon=False)
    fig.subplots_adjust(left=0.09, right=0.98, top=0.88, bottom=0.42)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path, force=True) as tmp:
        fig.savefig(str(tmp) + ".png", dpi=110)
        Path(str(tmp) + ".png").rename(tmp)
    plt.close(fig)
    return path
