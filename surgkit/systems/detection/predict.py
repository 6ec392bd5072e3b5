"""Detections of a trained detector: COCO results, validation scores and per-image latency.

:func:`predict_boxes` is what ``surgkit eval --metric map --checkpoint RUN`` calls (through the
``predict_boxes`` hook of the model module): it writes the checkpoint's detections as COCO
results, which the shared evaluator (:mod:`surgkit.metrics.image_eval`) scores with the same code
that scores a ``--predictions`` file.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from surgkit.core.errors import SurgkitError

MODEL = "detector"


def detect(model, data: str | Path, items: Sequence[tuple[str, int]], *, depth: bool, device: Any = "cpu",
           batch_size: int = 16) -> list[dict]:
    """Run ``model`` (eval mode) over ``items``: one COCO result per detection.

    :returns: ``{"episode", "image_id", "category_id", "bbox" [x, y, w, h] px, "score"}`` dicts;
        ``category_id`` is the model's label (class index + 1, as ``data export-coco`` numbers it).
    """
    import torch

    from surgkit.systems.detection.data import make_dataset

    ds = make_dataset(data, items, depth=depth, augment=None)
    want = 4 if depth else 3
    out: list[dict] = []
    was = model.training
    model.eval()
    with torch.no_grad():
        for s in range(0, len(ds), batch_size):
            batch = [ds[j] for j in range(s, min(s + batch_size, len(ds)))]
            for img, _ in batch:
                if img.shape[0] != want:
                    raise SurgkitError(f"the model takes {want}-channel images, got {img.shape[0]} channels",
                                       path=data, field="images")
            preds = model([img.to(device) for img, _ in batch])
            for (_, tgt), p in zip(batch, preds):
                b = p["boxes"].cpu().numpy().astype(float)
                for box, lab, sc in zip(b, p["labels"].cpu().tolist(), p["scores"].cpu().tolist()):
                    out.append({"episode": tgt["episode"], "image_id": int(tgt["image_id"]), "category_id": int(lab),
                                "bbox": [box[0], box[1], box[2] - box[0], box[3] - box[1]], "score": float(sc)})
    model.train(was)
    return out


def score_items(model, data: str | Path, items: Sequence[tuple[str, int]], *, depth: bool,
                device: Any = "cpu") -> dict[str, Any]:
    """COCO mAP and mAP@0.5 (pycocotools, :func:`surgkit.metrics.detection.coco_map`) of ``model`` on
    ``items``, episode by episode (image ids are per episode), averaged over images."""
    from surgkit.data.coco import coco_ground_truth
    from surgkit.data.surgfile import SurgFile
    from surgkit.metrics.detection import coco_map

    dets = detect(model, data, items, depth=depth, device=device)
    per: dict[str, list[int]] = {}
    for e, i in items:
        per.setdefault(e, []).append(int(i))
    tot = {"map": 0.0, "map50": 0.0}
    n = 0
    with SurgFile(data) as f:
        for e, imgs in per.items():
            gt = coco_ground_truth(f, e, images=imgs)
            sc = coco_map(gt, [d for d in dets if d["episode"] == e])
            for k in tot:
                tot[k] += (sc[k] or 0.0) * len(imgs)
            n += len(imgs)
    return {k: v / max(n, 1) for k, v in tot.items()} | {"n_images": n}


def latency_ms(model, data: str | Path, items: Sequence[tuple[str, int]], *, depth: bool, n: int = 50,
               threads: int = 1) -> dict[str, Any]:
    """Per-image inference time on the CPU with ``threads`` torch threads, one image at a time.

    The parts are the steps of torchvision's ``GeneralizedRCNN.forward`` run one by one:
    ``transform`` (normalise, resize), ``backbone`` (ConvNet + FPN), ``rpn`` (region proposals and
    their NMS), ``heads`` (RoI align, box head, per-class NMS, rescaling). Image decoding is not timed.

    Each part is timed twice: wall time (``<part>_ms``) and the thread's CPU time
    (``<part>_cpu_ms``); on a machine that other jobs share, the wall time also counts the waits
    for the core, and the CPU time is what the image costs when the core is free.

    :returns: ``total_ms`` (median of the whole forward), each part's median, the same as CPU
        time, ``mean_ms``, ``n``, ``threads``.
    """
    import torch

    from surgkit.systems.detection.data import make_dataset

    ds = make_dataset(data, list(items)[:n], depth=depth, augment=None)
    imgs = [ds[j][0] for j in range(len(ds))]
    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    model = model.cpu().eval()
    names = ("transform", "backbone", "rpn", "heads", "total")
    parts: dict[str, list[float]] = {k: [] for k in names}
    cpu: dict[str, list[float]] = {k: [] for k in names}
    clock = (time.perf_counter, time.thread_time)  # wall, and this thread's CPU time (waits on a busy core excluded)
    try:
        with torch.no_grad():
            for img in imgs[:3]:  # warm-up: first calls allocate
                model([img])
            for img in imgs:
                t0 = [c() for c in clock]
                il, _ = model.transform([img])
                t1 = [c() for c in clock]
                feats = model.backbone(il.tensors)
                t2 = [c() for c in clock]
                props, _ = model.rpn(il, feats)
                t3 = [c() for c in clock]
                dets, _ = model.roi_heads(feats, props, il.image_sizes)
                model.transform.postprocess(dets, il.image_sizes, [tuple(img.shape[-2:])])
                t4 = [c() for c in clock]
                for k, a, b in zip(names, (t0, t1, t2, t3, t0), (t1, t2, t3, t4, t4)):
                    parts[k].append(1000 * (b[0] - a[0]))
                    cpu[k].append(1000 * (b[1] - a[1]))
    finally:
        torch.set_num_threads(old)
    res = {f"{k}_ms": float(np.median(v)) for k, v in parts.items()}
    res |= {f"{k}_cpu_ms": float(np.median(v)) for k, v in cpu.items()}
    return {**res, "mean_ms": float(np.mean(parts["total"])), "n": len(imgs), "threads": threads}


def load_detector(payload: dict, device: Any = "cpu"):
    """``(config, module on device, depth?)`` of a loaded detector checkpoint."""
    from surgkit.models import checkpoint as ckpt

    if payload.get("model") != MODEL:
        raise SurgkitError(f"checkpoint is a {payload.get('model')!r} model, expected {MODEL!r}",
                           path=payload.get("path"), field="model")
    cfg, model = ckpt.build_model(payload)
    return cfg, model.to(device), cfg.in_channels == 4


def predict_boxes(payload: dict, *, data: str | Path, episode: str, images: Sequence[int] | None,
                  category_names: Sequence[str], device: Any = "cpu", timing: bool = True, **_: Any) -> dict:
    """The checkpoint's detections on ``images`` of ``episode``, as COCO results.

    :param payload: a loaded checkpoint (:func:`surgkit.models.checkpoint.load`).
    :param category_names: the file's class names in ``category_id`` order; they must be the model's.
    :param timing: also measure :func:`latency_ms` on up to 50 of the images, on one thread.
    :returns: ``detections`` (COCO results), ``latency_ms`` (or None), ``model`` (what was run).
    :raises SurgkitError: a checkpoint of another kind, other classes, or images of the wrong channel count.
    """
    from surgkit.core.device import resolve_device
    from surgkit.data.surgfile import SurgFile

    dev = resolve_device(str(device))
    cfg, model, depth = load_detector(payload, dev)
    if list(cfg.class_names) != list(category_names):
        raise SurgkitError(f"the model detects {list(cfg.class_names)} but the file's classes are "
                           f"{list(category_names)}", path=payload.get("path"), field="class_names")
    with SurgFile(data) as f:
        cam = f.annotations(episode).camera
        n = f.n_images(episode, cam)
        if depth and n and f.depth(episode, cam, 0) is None:
            raise SurgkitError("the model takes depth as a 4th channel but the file has no depth maps", path=data,
                               field=f"episodes/{episode}/images/{cam}/depth")
    idx = list(range(n)) if images is None else [int(i) for i in images]
    items = [(episode, i) for i in idx]
    dets = detect(model, data, items, depth=depth, device=dev)
    for d in dets:
        d.pop("episode")
    lat = latency_ms(model, data, items, depth=depth) if timing and items else None
    n_par = int(sum(p.numel() for p in model.parameters()))
    return {"detections": dets, "latency_ms": lat,
            "model": {"checkpoint": payload.get("path"), "model": MODEL, "parameters": n_par,
                      "in_channels": cfg.in_channels, "steps": payload.get("extra", {}).get("steps")}}


class Detector:
    """A trained detector on images held in memory (what ``sim conveyor`` calls on each render).

    :param checkpoint: a ``train detector`` run directory or its ``model.pt``.
    :param device: ``cpu`` or ``cuda``.
    :param threads: torch CPU threads while detecting (None: leave as set).
    :raises SurgkitError: a checkpoint of another model kind.
    """

    def __init__(self, checkpoint: str | Path, device: Any = "cpu", threads: int | None = 1):
        from surgkit.core.device import resolve_device
        from surgkit.models import checkpoint as ckpt

        payload = ckpt.load(checkpoint)
        self.path = payload.get("path", checkpoint)
        self.device = resolve_device(str(device))
        self.config, self.model, self.depth = load_detector(payload, self.device)
        self.model.eval()
        self.class_names = list(self.config.class_names)
        self.threads = threads

    def __call__(self, rgb: np.ndarray, depth_m: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Detections on one image.

        :param rgb: (H, W, 3) uint8 RGB.
        :param depth_m: (H, W) float depth in metres (0 = none); needed when the model takes depth.
        :returns: ``boxes`` (N, 4) x1, y1, x2, y2 px (COCO pixel edges), ``labels`` (N,) class
            index (0-based, into :attr:`class_names`), ``scores`` (N,), best first.
        :raises SurgkitError: an image of the wrong shape or channel count, or missing depth.
        """
        import torch

        img = np.asarray(rgb)
        if img.ndim != 3 or img.shape[2] != 3:
            raise SurgkitError(f"the detector takes (H, W, 3) RGB images, got shape {tuple(img.shape)}",
                               path=self.path, field="rgb")
        x = torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1).float() / 255.0
        if self.depth:
            if depth_m is None:
                raise SurgkitError("the model takes depth as a 4th channel; pass depth_m", path=self.path,
                                   field="depth_m")
            d = np.asarray(depth_m, np.float32)
            if d.shape != img.shape[:2]:
                raise SurgkitError(f"depth of shape {d.shape} for an image of {img.shape[:2]}", path=self.path,
                                   field="depth_m")
            x = torch.cat([x, torch.from_numpy(d)[None]], 0)
        old = torch.get_num_threads()
        if self.threads:
            torch.set_num_threads(self.threads)
        try:
            with torch.no_grad():
                p = self.model([x.to(self.device)])[0]
        finally:
            torch.set_num_threads(old)
        return {"boxes": p["boxes"].cpu().numpy().astype(float), "labels": p["labels"].cpu().numpy() - 1,
                "scores": p["scores"].cpu().numpy().astype(float)}
