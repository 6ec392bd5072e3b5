"""Bootstrap intervals over trials and the segmentation strip plot of ``eval --metric f1``."""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from surgkit.metrics import classification as C

BOOT_KEYS = ("accuracy", "macro_f1", "edit", "f1@10")


def _scores(trials: Sequence[tuple[np.ndarray, np.ndarray]]) -> dict[str, float]:
    yt = np.concatenate([t for t, _ in trials])
    yp = np.concatenate([p for _, p in trials])
    seg = C.segmental_scores(trials, overlaps=(0.1,))
    return {"accuracy": C.accuracy(yt, yp), "macro_f1": C.macro_f1(yt, yp), "edit": seg["edit"], "f1@10": seg["f1@10"]}


def bootstrap(trials: Sequence[tuple[np.ndarray, np.ndarray]], seed: int = 0, n_resamples: int = 1000,
              level: float = 0.95) -> dict:
    """95 % percentile intervals of the pooled scores, resampling whole trials with replacement.

    ``scipy.stats.bootstrap`` draws the trial indices (seeded, so the same run gives the same
    JSON); every resample is scored exactly as the pooled block is. With fewer than two trials
    there is nothing to resample and the intervals are null.
    """
    from scipy import stats

    trials = [(np.asarray(t), np.asarray(p)) for t, p in trials if len(t)]
    out: dict = {"level": level, "n_trials": len(trials), "n_resamples": n_resamples, "seed": seed,
                 "method": "percentile"}
    if len(trials) < 2:
        return {**out, **{k: None for k in BOOT_KEYS}}
    idx = np.arange(len(trials))

    def stat(i):  # every score of one resample at once (a vector-valued statistic)
        sc = _scores([trials[j] for j in np.asarray(i, dtype=int)])
        return np.array([sc[k] for k in BOOT_KEYS])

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
