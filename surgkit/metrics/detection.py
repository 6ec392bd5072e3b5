"""Box detection scores: COCO mAP through pycocotools, and seed 004's accuracy and confusion matrix.

Both take COCO-format dictionaries: ground truth as written by ``surgkit data export-coco``
(``images``, ``annotations`` with ``bbox`` [x, y, w, h] px, ``categories``) and detections as
COCO results (``image_id``, ``category_id``, ``bbox``, ``score``).

- :func:`coco_map` runs ``pycocotools.cocoeval.COCOeval`` unchanged (IoU 0.50:0.05:0.95, 101
  recall points, at most 100 detections per image, the COCO rule), and reads mAP@[.5:.95],
  mAP@0.5, per-class AP and the PR curves out of it. No AP is computed here.
- :func:`confusion` keeps the detections scoring at least a threshold (seed 004 filters at 0.9),
  matches them to ground truth at IoU >= 0.5, and counts a confusion matrix whose last row and
  column are background (seed 004 Fig. 4b): a detection that matches no box is in the
  background column, a box that no detection matches is in the background row.
"""
from __future__ import annotations

import contextlib
import copy
import io
from pathlib import Path
from typing import Any, Sequence

import numpy as np

IOU_MATCH = 0.5
BACKGROUND = "background"


def _quiet():
    """pycocotools prints progress on stdout, where ``eval`` may be writing its JSON."""
    return contextlib.redirect_stdout(io.StringIO())


def coco_map(gt: dict, dets: Sequence[dict]) -> dict[str, Any]:
    """COCO box mAP of ``dets`` against ``gt``, computed by pycocotools' ``COCOeval``.

    :param gt: COCO ground truth (``images``, ``annotations`` with ids from 1, ``categories``).
    :param dets: COCO results; every ``image_id`` and ``category_id`` must be in ``gt``.
    :returns: ``map`` (AP@[.5:.95]), ``map50``, ``per_class_ap`` and ``per_class_ap50`` (class name ->
        AP, None for a class without ground truth), ``n_images``, ``n_gt``, ``n_dets``, and
        ``pr`` (class name -> (recall (101,), precision (101,)) at IoU 0.5, for plotting).
        Fractions; ``map`` is None when there is no ground-truth box at all.
    """
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    cats = sorted(gt["categories"], key=lambda c: c["id"])
    n_gt = len(gt["annotations"])
    out: dict[str, Any] = {"n_images": len(gt["images"]), "n_gt": n_gt, "n_dets": len(dets)}
    has_gt = {c["id"]: any(a["category_id"] == c["id"] for a in gt["annotations"]) for c in cats}
    if not dets:
        # loadRes cannot take an empty list; with no detection every class with boxes has AP 0.
        zero = {c["name"]: (0.0 if has_gt[c["id"]] else None) for c in cats}
        out.update(map=0.0 if n_gt else None, map50=0.0 if n_gt else None, per_class_ap=zero,
                   per_class_ap50=dict(zero), pr={})
        return out
    with _quiet():
        cg = COCO()
        cg.dataset = copy.deepcopy(gt)
        cg.createIndex()
        cd = cg.loadRes(copy.deepcopy(list(dets)))  # loadRes writes ids and areas into its input
        ev = COCOeval(cg, cd, iouType="bbox")
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    stats = ev.stats
    # precision[T, R, K, A, M]: IoU thresholds x recall points x classes x area ranges x maxDets;
    # area "all" is index 0 and maxDets 100 the last; -1 marks "no ground truth".
    prec = ev.eval["precision"]
    i50 = int(np.argmin(np.abs(ev.params.iouThrs - 0.5)))
    per, per50, pr = {}, {}, {}
    for k, cid in enumerate(ev.params.catIds):
        name = next(c["name"] for c in cats if c["id"] == cid)
        p = prec[:, :, k, 0, -1]
        per[name] = float(p[p > -1].mean()) if (p > -1).any() else None
        p50 = prec[i50, :, k, 0, -1]
        per50[name] = float(p50[p50 > -1].mean()) if (p50 > -1).any() else None
        if per50[name] is not None:
            pr[name] = (np.asarray(ev.params.recThrs, dtype=float), np.clip(p50, 0, None).astype(float))
    out.update(map=float(stats[0]) if stats[0] > -1 else None, map50=float(stats[1]) if stats[1] > -1 else None,
               per_class_ap=per, per_class_ap50=per50, pr=pr)
    return out


def _iou_xywh(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU between every box of ``a`` (N, 4) and ``b`` (G, 4), both [x, y, w, h], by pycocotools."""
    from pycocotools import mask as mask_utils

    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)))
    return np.asarray(mask_utils.iou(a.astype(np.float64).tolist(), b.astype(np.float64).tolist(),
                                     [0] * len(b)), dtype=float).reshape(len(a), len(b))


def confusion(gt: dict, dets: Sequence[dict], score_threshold: float = 0.9,
              iou_threshold: float = IOU_MATCH) -> dict[str, Any]:
    """Accuracy and a confusion matrix with a background row and column (seed 004 Fig. 4b).

    Detections with ``score >= score_threshold`` are matched image by image, highest score first,
    each to the still-unmatched ground-truth box of any class with which its IoU is largest, if
    that IoU is at least ``iou_threshold``. Rows are the predicted class, columns the true class.

    :returns: ``accuracy`` (matched with the right class / every count in the matrix; None when the
        matrix is empty), ``confusion_matrix`` {``labels`` (class names then "background"),
        ``rows`` "predicted", ``cols`` "target", ``counts`` (C+1, C+1) list}, ``score_threshold``,
        ``iou_threshold``, ``n_dets_kept``.
    """
    cats = sorted(gt["categories"], key=lambda c: c["id"])
    col = {c["id"]: i for i, c in enumerate(cats)}
    bg = len(cats)
    cm = np.zeros((bg + 1, bg + 1), dtype=np.int64)
    gts: dict[Any, list[dict]] = {}
    for a in gt["annotations"]:
        gts.setdefault(a["image_id"], []).append(a)
    kept: dict[Any, list[dict]] = {}
    for d in dets:
        if float(d["score"]) >= score_threshold:
            kept.setdefault(d["image_id"], []).append(d)
    for img in gt["images"]:
        g = gts.get(img["id"], [])
        ds = sorted(kept.get(img["id"], []), key=lambda d: -float(d["score"]))
        iou = _iou_xywh(np.array([d["bbox"] for d in ds]).reshape(-1, 4), np.array([a["bbox"] for a in g]).reshape(-1, 4))
        taken = np.zeros(len(g), dtype=bool)
        for i, d in enumerate(ds):
            cand = np.where(~taken, iou[i], -1.0) if len(g) else np.array([])
            j = int(np.argmax(cand)) if len(g) else -1
            if j >= 0 and cand[j] >= iou_threshold:
                taken[j] = True
                cm[col[d["category_id"]], col[g[j]["category_id"]]] += 1
            else:
                cm[col[d["category_id"]], bg] += 1
        for j in np.flatnonzero(~taken):
            cm[bg, col[g[j]["category_id"]]] += 1
    total = int(cm.sum())
    return {"accuracy": float(np.trace(cm[:bg, :bg]) / total) if total else None,
            "confusion_matrix": {"labels": [c["name"] for c in cats] + [BACKGROUND], "rows": "predicted",
                                 "cols": "target", "counts": cm.tolist()},
            "score_threshold": float(score_threshold), "iou_threshold": float(iou_threshold),
            "n_dets_kept": int(sum(len(v) for v in kept.values()))}


def plot_detection(pr: dict[str, tuple[np.ndarray, np.ndarray]], cm: dict[str, Any], path: str | Path,
                   title: str = "") -> None:
    """PR curves at IoU 0.5 (one per class) beside the confusion matrix, as a PNG at ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a0, a1) = plt.subplots(1, 2, figsize=(10, 4.2))
    for name, (rec, prec) in pr.items():
        a0.plot(rec, prec, label=name)
    a0.set(xlabel="recall", ylabel="precision", xlim=(0, 1), ylim=(0, 1.02), title="PR at IoU 0.5")
    if pr:
        a0.legend(fontsize=8)
    counts = np.asarray(cm["counts"])
    a1.imshow(counts, cmap="Blues")
    labels = cm["labels"]
    a1.set_xticks(range(len(labels)), labels, rotation=45, ha="right", fontsize=8)
    a1.set_yticks(range(len(labels)), labels, fontsize=8)
    a1.set(xlabel="target", ylabel="predicted", title="confusion")
    for (i, j), v in np.ndenumerate(counts):
        a1.text(j, i, str(v), ha="center", va="center", fontsize=8,
                color="white" if v > counts.max() / 2 else "black")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, format="png", dpi=100)
    plt.close(fig)
