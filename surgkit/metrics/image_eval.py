"""``surgkit eval --metric map | pd``: score a predictions file against a surgkit image episode.

These are the shared image evaluators (registered in :data:`surgkit.models.registry.SHARED_METRICS`).
They read the ground truth from the file and the predictions from ``--predictions``, so any
detector's output can be scored with no surgkit model involved.

Scope: image ids are per episode (see :mod:`surgkit.data.coco`), so one image episode is scored at a
time: the file's only one, or the one named by ``--episode``. ``--split NAME`` takes an image split
(``data split --by image``) or, failing that, an episode split; the images outside it are not scored
and predictions for them are ignored.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np

from surgkit.core.errors import SurgkitError
from surgkit.data.coco import (annotated_camera, coco_ground_truth, episode_annotations, image_sizes,
                               pick_episode)
from surgkit.data.format import SurgFile
from surgkit.metrics import detection, keypoints
from surgkit.metrics.predictions import read_box_predictions, read_keypoint_predictions


def image_scope(f: SurgFile, split: str | None, episodes: Sequence[str] | None) -> tuple[str, np.ndarray | None]:
    """(episode id, image indices or None for all) from ``--split`` and ``--episode``."""
    from surgkit.data.splits import image_split, image_split_names

    eps = list(episodes or [])
    if len(eps) > 1:
        raise SurgkitError(f"image ids are per episode, so give one --episode, not {len(eps)}", field="--episode")
    episode = eps[0] if eps else None
    if split is None:
        return pick_episode(f, episode), None
    if split.strip("/") in image_split_names(f):
        per = image_split(f, split)
        if episode is None:
            if len(per) != 1:
                raise SurgkitError(f"image split {split!r} covers {len(per)} episodes ({', '.join(sorted(per)[:5])}); "
                                   "name one with --episode", path=f.path, field="--episode")
            episode = next(iter(per))
        if episode not in per:
            raise SurgkitError(f"image split {split!r} has no images of episode {episode!r}", path=f.path,
                               field="--split")
        return pick_episode(f, episode), per[episode]
    ids = [e for e in f.split(split) if e in set(f.episode_ids())]
    if episode is None:
        from surgkit.data.coco import image_episodes

        img = [e for e in ids if e in set(image_episodes(f))]
        if len(img) != 1:
            raise SurgkitError(f"split {split!r} holds {len(img)} image episodes; name one with --episode",
                               path=f.path, field="--episode")
        episode = img[0]
    elif episode not in ids:
        raise SurgkitError(f"episode {episode!r} is not in split {split!r}", path=f.path, field="--episode")
    return pick_episode(f, episode), None


def _png_path(plot: Any, json_out: Any, suffix: str, force: bool) -> Path | None:
    from surgkit.core.fileio import check_output

    if plot:
        return Path(plot)
    if json_out and str(json_out) != "-":
        png = Path(json_out).with_name(Path(json_out).stem + suffix)
        check_output(png, force)  # the CLI checks --plot itself; the derived name is checked here
        return png
    return None


def _save_png(png: Path, draw) -> None:
    from surgkit.core.fileio import atomic_path

    png.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(png, force=True) as tmp:
        draw(tmp)


def _no_model(metric: str, checkpoint: Any, predictions: Any) -> None:
    if predictions is None:
        what = "a COCO results JSON" if metric == "map" else "a CSV or JSON of image_id,keypoint,x,y"
        raise SurgkitError(f"--metric {metric} scores a --predictions file ({what}); no registered model writes "
                           f"{'boxes' if metric == 'map' else 'keypoints'} from a --checkpoint yet",
                           field="--checkpoint" if checkpoint is not None else "--predictions")


def evaluate_map(checkpoint: Any = None, data: str | Path | None = None, split: str | None = None,
                 episodes: Sequence[str] | None = None, json_out: str | Path | None = None,
                 plot: str | Path | None = None, seed: int = 0, *, predictions: str | Path | None = None,
                 score_threshold: float = 0.9, force: bool = False, device: str = "cpu",
                 **_: Any) -> dict[str, Any]:
    """COCO mAP, per-class AP, accuracy and the confusion matrix of box predictions.

    :param checkpoint: a run whose model module has a ``predict_boxes`` hook (:func:`checkpoint_boxes`);
        its detections are scored exactly as a predictions file would be.
    :param predictions: COCO results JSON (``image_id``, ``category_id`` as in export-coco, ``bbox``
        [x, y, w, h] px, ``score``).
    :param device: where a checkpoint's model runs.
    :param score_threshold: accuracy and the confusion matrix keep detections scoring at least this
        (seed 004's 0.9); mAP uses every detection.
    :param plot: PR curves and confusion matrix PNG (default ``<json_out stem>_pr.png``).
    :returns: ``map``, ``map50``, ``per_class_ap``, ``per_class_ap50``, ``accuracy``,
        ``confusion_matrix``, ``n_images``, ``n`` (= ``n_images``), ``n_gt``, ``n_dets``, ...
    """
    if checkpoint is None:
        _no_model("map", checkpoint, predictions)
    if not (0.0 <= float(score_threshold) <= 1.0):
        raise SurgkitError(f"must be in [0, 1], got {score_threshold}", field="--score-threshold")
    png = _png_path(plot, json_out, "_pr.png", force)
    with SurgFile(data) as f:
        eid, subset = image_scope(f, split, episodes)
        gt = coco_ground_truth(f, eid, images=subset)
        n_all = len(image_sizes(f, eid, annotated_camera(f, eid, episode_annotations(f, eid))))
    run_info: dict[str, Any] = {}
    if checkpoint is not None:
        run_info = checkpoint_boxes(checkpoint, data, eid, subset, gt, device)
        dets = run_info.pop("detections")
    else:
        dets = read_box_predictions(predictions, n_all, [c["id"] for c in gt["categories"]])
    inside = {im["id"] for im in gt["images"]}
    kept = [d for d in dets if d["image_id"] in inside]
    scores = detection.coco_map(gt, kept)
    conf = detection.confusion(gt, kept, score_threshold=float(score_threshold))
    pr = scores.pop("pr")
    result: dict[str, Any] = {
        "metric": "map", "data": str(data), "episode": eid, "split": split,
        **({"predictions": str(predictions)} if checkpoint is None else {"checkpoint": str(checkpoint), **run_info}),
        **scores, "accuracy": conf.pop("accuracy"), **conf, "n": scores["n_images"],
        "n_dets_outside_split": len(dets) - len(kept),
        "reference": "pycocotools COCOeval (bbox, IoU .50:.05:.95, maxDets 100); confusion at IoU >= 0.5",
    }
    if png is not None:
        _save_png(png, lambda tmp: detection.plot_detection(pr, result["confusion_matrix"], tmp,
                                                            title=f"{Path(str(data)).name} {eid}: mAP {_fmt(result['map'])}"))
        result["pr_png"] = str(png)
    return result


def checkpoint_boxes(checkpoint: str | Path, data: Any, eid: str, subset: np.ndarray | None, gt: dict,
                     device: str = "cpu") -> dict[str, Any]:
    """A checkpoint's detections on the scored images, through its model module's ``predict_boxes``.

    The registry names each model's module by import string; a module that writes boxes defines
    ``predict_boxes(payload, *, data, episode, images, category_names, device) -> {"detections":
    COCO results, ...}`` (anything else it returns, such as ``latency_ms``, joins the report). The
    detections are checked as a predictions file's are (ids and categories).

    :raises SurgkitError: a checkpoint whose model writes no boxes, or detections outside the episode.
    """
    from surgkit.models import checkpoint as ckpt
    from surgkit.models import registry

    payload = ckpt.load(checkpoint)
    hook = getattr(registry.get(payload["model"]), "predict_boxes", None)
    if hook is None:
        raise SurgkitError(f"checkpoint is a {payload['model']!r} model, which writes no boxes; --metric map "
                           "scores a box detector or a --predictions file", path=payload.get("path"), field="model")
    cats = sorted(gt["categories"], key=lambda c: c["id"])
    out = dict(hook(payload, data=data, episode=eid, images=None if subset is None else [int(i) for i in subset],
                    category_names=[c["name"] for c in cats], device=device))
    ids, known = {im["id"] for im in gt["images"]}, {c["id"] for c in cats}
    for j, d in enumerate(out["detections"]):
        if d["image_id"] not in ids or d["category_id"] not in known:
            raise SurgkitError(f"detection {j} names image {d['image_id']} / category {d['category_id']}, "
                               "outside the scored episode", path=payload.get("path"), field="predict_boxes")
    return out


def checkpoint_keypoints(checkpoint: str | Path, data: Any, eid: str, subset: np.ndarray | None,
                         keypoint_names: Sequence[str], shape: tuple[int, int], device: str = "cpu") -> dict[str, Any]:
    """A checkpoint's keypoints on the scored images, through its model module's ``predict_keypoints``.

    A module that writes keypoints defines ``predict_keypoints(payload, *, data, episode, images,
    keypoint_names, device) -> {"keypoints": (M, K, 2) px, NaN where none, ...}`` (anything else it
    returns, such as ``latency_ms``, joins the report).

    :raises SurgkitError: a checkpoint whose model writes no keypoints, or keypoints of the wrong shape.
    """
    from surgkit.models import checkpoint as ckpt
    from surgkit.models import registry

    payload = ckpt.load(checkpoint)
    hook = getattr(registry.get(payload["model"]), "predict_keypoints", None)
    if hook is None:
        raise SurgkitError(f"checkpoint is a {payload['model']!r} model, which writes no keypoints; --metric pd "
                           "scores a keypoint model or a --predictions file", path=payload.get("path"), field="model")
    out = dict(hook(payload, data=data, episode=eid, images=None if subset is None else [int(i) for i in subset],
                    keypoint_names=list(keypoint_names), device=device))
    kp = np.asarray(out.get("keypoints"), float)
    if kp.shape != (*shape, 2):
        raise SurgkitError(f"keypoints of shape {kp.shape}, expected {(*shape, 2)}", path=payload.get("path"),
                           field="predict_keypoints")
    out["keypoints"] = kp
    return out


def _fmt(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.3f}"


def _depth_at(depth: np.ndarray, u: float, v: float) -> float:
    """Depth of the pixel holding continuous point (u, v) (pixel i spans [i, i+1)); NaN if none."""
    if not (np.isfinite(u) and np.isfinite(v)):
        return np.nan
    c, r = int(np.floor(u)), int(np.floor(v))
    if not (0 <= r < depth.shape[0] and 0 <= c < depth.shape[1]):
        return np.nan
    z = float(depth[r, c])
    return z if z > 0 and np.isfinite(z) else np.nan  # stored 0 means "no depth"


def lift_keypoints(f: SurgFile, eid: str, cam: str, gt_xy: np.ndarray, lab: np.ndarray, pred_xy: np.ndarray,
                   images: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Labelled keypoints and their predictions lifted to 3D (camera frame, metres) through depth and K.

    A keypoint is scored in mm when its labelled pixel has depth on an image of the size K refers
    to; a prediction with no depth under it (or none at all) is a miss.

    :returns: ``(gt_xyz (N, 3), pred_xyz (N, 3) with NaN rows)``, or None without depth or K.
    """
    geom = f.camera_geometry(eid, cam)
    if geom is None:
        return None
    sizes = image_sizes(f, eid, cam)
    gts, preds = [], []
    for i in images:
        if not lab[i].any() or tuple(sizes[i]) != (geom.height_px, geom.width_px):
            continue
        depth = f.depth(eid, cam, int(i))
        if depth is None:
            return None  # the camera has no depth maps
        for j in np.flatnonzero(lab[i]):
            zg = _depth_at(depth, *gt_xy[i, j])
            if np.isnan(zg):
                continue
            zp = _depth_at(depth, *pred_xy[i, j])
            gts.append(geom.backproject(gt_xy[i, j, 0], gt_xy[i, j, 1], zg))
            preds.append(geom.backproject(pred_xy[i, j, 0], pred_xy[i, j, 1], zp) if np.isfinite(zp)
                         else np.full(3, np.nan))
    if not gts:
        return None
    return np.asarray(gts, float).reshape(-1, 3), np.asarray(preds, float).reshape(-1, 3)


def evaluate_pd(checkpoint: Any = None, data: str | Path | None = None, split: str | None = None,
                episodes: Sequence[str] | None = None, json_out: str | Path | None = None,
                plot: str | Path | None = None, seed: int = 0, *, predictions: str | Path | None = None,
                pd_px: Sequence[float] | str | None = None, force: bool = False, device: str = "cpu",
                **_: Any) -> dict[str, Any]:
    """P^PD=n (seed 002 eq. 3) of keypoint predictions, in px and, with depth and K, in mm.

    :param checkpoint: a run whose model module has a ``predict_keypoints`` hook
        (:func:`checkpoint_keypoints`); its keypoints are scored exactly as a predictions file would be.
    :param predictions: CSV ``image_id,keypoint,x,y`` or a JSON list of such objects.
    :param pd_px: pixel thresholds (default 5, 10, 20, 30); a list or ``"5,10"``.
    :param plot: histogram PNG of the pixel errors (default ``<json_out stem>_hist.png``).
    :returns: ``pd_px`` (threshold -> fraction), ``pd_mm`` (keys "1", "2", "5", only when the file has
        depth and K), ``n`` (labelled keypoints scored), ``n_missing``, ``per_keypoint`` rows, ...
    """
    if checkpoint is None:
        _no_model("pd", checkpoint, predictions)
    thresholds = keypoints.parse_thresholds(pd_px)
    png = _png_path(plot, json_out, "_hist.png", force)
    with SurgFile(data) as f:
        eid, subset = image_scope(f, split, episodes)
        ann = episode_annotations(f, eid)
        if ann is None or ann.keypoints_px is None:
            raise SurgkitError(f"episode {eid!r} has no keypoint annotations", path=data,
                               field=f"episodes/{eid}/annotations/keypoints_px")
        cam = annotated_camera(f, eid, ann)
        m = len(image_sizes(f, eid, cam))
        gt_xy = np.asarray(ann.keypoints_px, float)
        vis = np.asarray(ann.keypoints_visible)
        if gt_xy.shape[0] != m:
            raise SurgkitError(f"keypoints cover {gt_xy.shape[0]} images but the camera has {m}", path=data,
                               field=f"episodes/{eid}/annotations/keypoints_px")
        k = gt_xy.shape[1]
        names = list(ann.keypoint_names) if len(ann.keypoint_names) == k else [str(j) for j in range(k)]
        run_info: dict[str, Any] = {}
        if checkpoint is not None:
            run_info = checkpoint_keypoints(checkpoint, data, eid, subset, names, (m, k), device)
            pred = run_info.pop("keypoints")
        else:
            pred = read_keypoint_predictions(predictions, m, names)
        images = np.arange(m) if subset is None else np.asarray(subset, dtype=np.int64)
        lab = np.isin(vis, (1, 2))
        lifted = lift_keypoints(f, eid, cam, gt_xy, lab, pred, images)
    scores = keypoints.pd_scores(gt_xy[images], vis[images], pred[images], thresholds, names)
    errors = scores.pop("errors_px")
    result: dict[str, Any] = {"metric": "pd", "data": str(data), "episode": eid, "split": split,
                              **({"predictions": str(predictions)} if checkpoint is None else
                                 {"checkpoint": str(checkpoint), **run_info}),
                              "pd_px": scores.pop("pd_px"), "n": scores.pop("n"),
                              **scores, "n_images": int(len(images)),
                              "reference": "seed 002 eq. 3: fraction of labelled keypoints with error < n px"}
    if lifted is not None:
        mm = keypoints.pd_mm_scores(*lifted)
        result["pd_mm"] = mm.pop("pd_mm")
        result["mm"] = mm  # n (keypoints with depth under their label), n_missing, mean_mm, median_mm
    if png is not None:
        _save_png(png, lambda tmp: keypoints.plot_errors(errors, thresholds, tmp, n_missing=result["n_missing"]))
        result["histogram_png"] = str(png)
    return result
