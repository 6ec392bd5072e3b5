"""Frame-wise and segmental classification metrics (pure functions of label arrays).

Frame-wise: accuracy, macro F1 (seed 001 eqs. 2-3, macro-averaged over classes)
and the row-normalised confusion matrix. Segmental, as MS-TCN (Farha & Gall,
CVPR 2019) defines them for action segmentation:

* **edit score**: ``(1 - Levenshtein(pred_segments, true_segments) / max(len)) `` on
  the sequences of segment labels (consecutive runs), one value per trial;
* **F1@k**: a predicted segment is a true positive if its IoU with a not yet
  matched ground-truth segment of the same label is >= k/100 (the best-IoU
  ground-truth segment is taken); unmatched predictions are false positives,
  unmatched ground truth false negatives.

MS-TCN prints these x100; surgkit keeps every score in [0, 1]. Aggregation over
trials (:func:`segmental_scores`) follows MS-TCN's evaluation script: the edit
score is the mean over trials, F1@k is computed once from TP/FP/FN summed over
trials. Frames whose ground truth is unlabelled (code < 0) are dropped before
any metric, so they neither count nor split segments.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

OVERLAPS = (0.10, 0.25, 0.50)


def labelled(y_true: np.ndarray, y_pred: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The frames every metric scores: those whose ground truth is labelled (code >= 0)."""
    y_true = np.asarray(y_true).reshape(-1)
    y_pred = np.asarray(y_pred).reshape(-1)
    if y_true.shape != y_pred.shape:
        raise ValueError(f"y_true has {y_true.shape[0]} frames, y_pred {y_pred.shape[0]}")
    keep = y_true >= 0
    return y_true[keep], y_pred[keep]


def accuracy(y_true: Sequence[int], y_pred: Sequence[int]) -> float:
    t, p = labelled(np.asarray(y_true), np.asarray(y_pred))
    return float(np.mean(t == p)) if len(t) else float("nan")


def confusion(y_true: Sequence[int], y_pred: Sequence[int], n_classes: int) -> np.ndarray:
    """(C, C) counts, rows = true class, columns = predicted class."""
    t, p = labelled(np.asarray(y_true), np.asarray(y_pred))
    m = np.zeros((n_classes, n_classes), dtype=np.int64)
    ok = (p >= 0) & (p < n_classes)
    np.add.at(m, (t[ok], p[ok]), 1)
    return m


def normalised_confusion(y_true: Sequence[int], y_pred: Sequence[int], n_classes: int) -> np.ndarray:
    """Confusion with every row divided by its total (rows without frames stay 0)."""
    m = confusion(y_true, y_pred, n_classes).astype(np.float64)
    s = m.sum(1, keepdims=True)
    return np.divide(m, s, out=np.zeros_like(m), where=s > 0)


def per_class_f1(y_true: Sequence[int], y_pred: Sequence[int], labels: Sequence[int]) -> np.ndarray:
    """F1 = 2TP / (2TP + FP + FN) per class (seed 001 eq. 3); 0 when a class has no TP, FP or FN."""
    t, p = labelled(np.asarray(y_true), np.asarray(y_pred))
    out = []
    for c in labels:
        tp = np.sum((t == c) & (p == c))
        fp = np.sum((t != c) & (p == c))
        fn = np.sum((t == c) & (p != c))
        den = 2 * tp + fp + fn
        out.append(2 * tp / den if den else 0.0)
    return np.asarray(out, dtype=np.float64)


def macro_f1(y_true: Sequence[int], y_pred: Sequence[int], labels: Sequence[int] | None = None) -> float:
    """Unweighted mean of per-class F1.

    ``labels`` defaults to every class that occurs in the ground truth or the
    predictions (scikit-learn's default), so a class nobody predicted and nobody
    performed does not drag the mean down.
    """
    t, p = labelled(np.asarray(y_true), np.asarray(y_pred))
    if labels is None:
        labels = np.unique(np.concatenate([t, p]))
    if len(labels) == 0:
        return float("nan")
    return float(np.mean(per_class_f1(t, p, labels)))


# --------------------------------------------------------------------- segmental

def segments(y: Sequence[int]) -> list[tuple[int, int, int]]:
    """Runs of equal labels as ``(label, start, end_exclusive)``."""
    y = np.asarray(y).reshape(-1)
    if len(y) == 0:
        return []
    cut = np.flatnonzero(np.diff(y) != 0) + 1
    starts = np.concatenate([[0], cut])
    ends = np.concatenate([cut, [len(y)]])
    return [(int(y[s]), int(s), int(e)) for s, e in zip(starts, ends)]


def _levenshtein(a: Sequence[int], b: Sequence[int]) -> int:
    prev = list(range(len(b) + 1))
    for i, x in enumerate(a, 1):
        cur = [i] + [0] * len(b)
        for j, yv in enumerate(b, 1):
            cur[j] = min(prev[j] + 1, cur[j - 1] + 1, prev[j - 1] + (x != yv))
        prev = cur
    return prev[-1]


def edit_score(y_true: Sequence[int], y_pred: Sequence[int]) -> float:
    """MS-TCN edit score of one trial, in [0, 1]."""
    t, p = labelled(np.asarray(y_true), np.asarray(y_pred))
    st = [s[0] for s in segments(t)]
    sp = [s[0] for s in segments(p)]
    m = max(len(st), len(sp))
    return 1.0 - _levenshtein(sp, st) / m if m else 1.0


def f1_counts(y_true: Sequence[int], y_pred: Sequence[int], overlap: float) -> tuple[int, int, int]:
    """(TP, FP, FN) of predicted segments at IoU threshold ``overlap`` for one trial."""
    t, p = labelled(np.asarray(y_true), np.asarray(y_pred))
    gt = segments(t)
    pr = segments(p)
    used = np.zeros(len(gt), dtype=bool)
    tp = fp = 0
    for lab, s, e in pr:
        best, best_j = 0.0, -1
        for j, (gl, gs, ge) in enumerate(gt):
            if gl != lab:
                continue
            inter = min(e, ge) - max(s, gs)
            if inter <= 0:
                continue
            iou = inter / (max(e, ge) - min(s, gs))
            if iou > best:
                best, best_j = iou, j
        if best_j >= 0 and best >= overlap and not used[best_j]:
            tp += 1
            used[best_j] = True
        else:
            fp += 1
    fn = int(len(gt) - used.sum())
    return tp, fp, fn


def f1_from_counts(tp: int, fp: int, fn: int) -> float:
    prec = tp / (tp + fp) if tp + fp else 0.0
    rec = tp / (tp + fn) if tp + fn else 0.0
    return 2 * prec * rec / (prec + rec) if prec + rec else 0.0


def segmental_scores(trials: Sequence[tuple[np.ndarray, np.ndarray]],
                     overlaps: Sequence[float] = OVERLAPS) -> dict:
    """Edit (mean over trials) and F1@k (from pooled counts) over ``[(y_true, y_pred), ...]``."""
    edits = [edit_score(t, p) for t, p in trials]
    out: dict = {"edit": float(np.mean(edits)) if edits else float("nan"), "n_trials": len(trials)}
    for o in overlaps:
        tp = fp = fn = 0
        for t, p in trials:
            a, b, c = f1_counts(t, p, o)
            tp, fp, fn = tp + a, fp + b, fn + c
        out[f"f1@{int(round(o * 100))}"] = f1_from_counts(tp, fp, fn)
    return out


def frame_scores(y_true: np.ndarray, y_pred: np.ndarray, n_classes: int) -> dict:
    """accuracy, macro F1, n and the normalised confusion of pooled frames."""
    t, p = labelled(y_true, y_pred)
    return {
        "macro_f1": macro_f1(t, p),
        "accuracy": accuracy(t, p),
        "n": int(len(t)),
        "confusion_normalised": normalised_confusion(t, p, n_classes).round(4).tolist(),
    }


def mean_std(values: Sequence[float]) -> dict:
    v = np.asarray([x for x in values if x == x], dtype=np.float64)
    return {"mean": float(v.mean()) if len(v) else float("nan"),
            "std": float(v.std()) if len(v) else float("nan"), "n_folds": int(len(v))}
