"""HNNet's inference pipeline (§2.1, validation: the two ensembles end to end) and the eval hook.

``run_region`` (I -> I_l -> ROI cell, F), ``crop_inputs`` (I_R up-sampled, F_R with the larger
span), ``run_keypoints`` (the multi-stage heatmaps) and ``locate`` (eq. 3 back to image pixels) are
what training and prediction share. :func:`predict_keypoints` is what ``surgkit eval --metric pd
--checkpoint RUN`` calls through the model module's hook; the shared evaluator scores its
keypoints exactly as it scores a predictions file, and the rest of what it returns (the region
stage's ``region_pd``, per-stage ``latency_ms``) joins the report.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from surgkit.core.errors import SurgkitError
from surgkit.systems.cricothyrotomy import heatmaps as hm

MODEL = "hnnet"


def to_tensor(images: np.ndarray, device: Any = "cpu"):
    """(B, H, W, 3) uint8 -> (B, 3, H, W) float in [0, 1]."""
    import torch

    return torch.from_numpy(np.ascontiguousarray(images)).to(device).permute(0, 3, 1, 2).float().div_(255.0)


def run_region(model, x):
    """Normalised full images -> (ROI logits (B, G, G), F)."""
    return model.region(model.compress(x))


def windows_for(cfg, cells: np.ndarray) -> tuple[list[hm.Window], list[hm.Window]]:
    """Image windows (I_R) and feature-map windows (F_R, larger span) around each ROI cell."""
    img = [hm.cell_window(tuple(c), tuple(cfg.image_hw), cfg.grid, cfg.crop_cells) for c in cells]
    feat = [hm.cell_window(tuple(c), tuple(cfg.region_hw), cfg.grid, cfg.feat_cells) for c in cells]
    return img, feat


def crop_inputs(model, x, feat, cells: np.ndarray):
    """(I_R up-sampled by ``upsample``, F_R) for each image and ROI cell, and the image windows."""
    import torch
    from torch.nn import functional as F

    cfg = model.cfg
    wi, wf = windows_for(cfg, cells)
    crops = torch.stack([x[b, :, w.y0:w.y0 + w.h, w.x0:w.x0 + w.w] for b, w in enumerate(wi)])
    if cfg.upsample != 1:
        crops = F.interpolate(crops, scale_factor=cfg.upsample, mode="bilinear", align_corners=False)
    fr = torch.stack([feat[b, :, w.y0:w.y0 + w.h, w.x0:w.x0 + w.w] for b, w in enumerate(wf)])
    return crops, fr, wi


def locate(heat: np.ndarray, windows: Sequence[hm.Window], k: float) -> np.ndarray:
    """(B, H_h, W_h) last-stage heatmaps -> (B, 2) image pixels (eq. 3)."""
    return np.stack([hm.heatmap_to_image(h, w, k) for h, w in zip(heat, windows)])


def predict_array(model, images: np.ndarray, device: Any = "cpu", batch_size: int = 32) -> dict[str, np.ndarray]:
    """Keypoint (B, 2) px and ROI cell (B, 2) (row, col; -1 for the baseline) of each image."""
    import torch

    cfg = model.cfg
    xy, cells = [], []
    model.eval()
    with torch.no_grad():
        for s in range(0, len(images), batch_size):
            x = model.normalise(to_tensor(images[s:s + batch_size], device))
            if cfg.arch == "hnnet":
                logits, feat = run_region(model, x)
                cell = np.stack(np.unravel_index(logits.flatten(1).argmax(1).cpu().numpy(), (cfg.grid, cfg.grid)), -1)
                crops, fr, wins = crop_inputs(model, x, feat, cell)
                heat = model.keypoint(crops, fr)[-1]
            else:
                cell = np.full((len(x), 2), -1)
                heat = model.keypoint(x)[-1]
                wins = [hm.Window(0, 0, *cfg.image_hw)] * len(x)
            xy.append(locate(heat.cpu().numpy(), wins, cfg.k))
            cells.append(cell)
    return {"xy": np.concatenate(xy), "cells": np.concatenate(cells)}


def latency_ms(model, images: np.ndarray, n: int = 50, threads: int = 1) -> dict[str, Any]:
    """Per-image time on the CPU, one image at a time on ``threads`` threads: ``region_ms`` (I_l and
    the region ensemble), ``keypoint_ms`` (the crops, the keypoint ensemble and eq. 3), ``total_ms``;
    medians of wall time, and the same as this thread's CPU time (``*_cpu_ms``: without the waits
    for a core that other jobs hold)."""
    import torch

    cfg = model.cfg
    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    model = model.cpu().eval()
    parts: dict[str, list[float]] = {k: [] for k in ("region", "keypoint", "total")}
    cpu: dict[str, list[float]] = {k: [] for k in parts}
    clocks = (time.perf_counter, time.thread_time)
    imgs = images[:n]
    try:
        with torch.no_grad():
            for j, im in enumerate(list(imgs[:3]) + list(imgs)):
                t0 = [c() for c in clocks]
                x = model.normalise(to_tensor(im[None]))
                if cfg.arch == "hnnet":
                    logits, feat = run_region(model, x)
                    cell = np.array([np.unravel_index(int(logits.flatten(1).argmax(1)), (cfg.grid, cfg.grid))])
                    t1 = [c() for c in clocks]
                    crops, fr, wins = crop_inputs(model, x, feat, cell)
                    heat = model.keypoint(crops, fr)[-1]
                else:
                    t1 = [c() for c in clocks]
                    heat, wins = model.keypoint(x)[-1], [hm.Window(0, 0, *cfg.image_hw)]
                locate(heat.numpy(), wins, cfg.k)
                t2 = [c() for c in clocks]
                if j < 3:
                    continue  # warm-up: first calls allocate
                for k, a, b in (("region", t0, t1), ("keypoint", t1, t2), ("total", t0, t2)):
                    parts[k].append(1000 * (b[0] - a[0]))
                    cpu[k].append(1000 * (b[1] - a[1]))
    finally:
        torch.set_num_threads(old)
    out = {f"{k}_ms": float(np.median(v)) for k, v in parts.items()}
    out |= {f"{k}_cpu_ms": float(np.median(v)) for k, v in cpu.items()}
    return {**out, "n": len(imgs), "threads": threads}


def load_hnnet(checkpoint_or_payload: Any, device: Any = "cpu"):
    """``(config, module on device)`` of an HNNet checkpoint (a path or a loaded payload)."""
    from surgkit.models import checkpoint as ckpt

    payload = checkpoint_or_payload if isinstance(checkpoint_or_payload, dict) else ckpt.load(checkpoint_or_payload)
    if payload.get("model") != MODEL:
        raise SurgkitError(f"checkpoint is a {payload.get('model')!r} model, expected {MODEL!r}",
                           path=payload.get("path"), field="model")
    cfg, model = ckpt.build_model(payload)
    return cfg, model.to(device).eval()


def predict_keypoints(payload: dict, *, data: str | Path, episode: str, images: Sequence[int] | None,
                      keypoint_names: Sequence[str], device: Any = "cpu", timing: bool = True, **_: Any) -> dict:
    """The checkpoint's CTM on ``images`` of ``episode`` (every image, labelled or not).

    :returns: ``keypoints`` (M, K, 2) px with NaN for images not predicted, ``region_pd`` ("0", "1":
        the ROI cell against the labelled keypoint's cell) and ``region_n`` (labelled images scored;
        both absent for the baseline), ``latency_ms`` (:func:`latency_ms`, or None), ``model``.
    :raises SurgkitError: a checkpoint of another kind, or images the model does not take.
    """
    from surgkit.core.device import resolve_device
    from surgkit.data.format import SurgFile
    from surgkit.systems.cricothyrotomy.hnnet_data import keypoint_labels

    dev = resolve_device(str(device))
    cfg, model = load_hnnet(payload, dev)
    if len(keypoint_names) != 1:
        raise SurgkitError(f"HNNet predicts one keypoint; the file names {len(keypoint_names)}", path=data,
                           field="keypoint_names")
    with SurgFile(data) as f:
        cam, gt_xy, vis = keypoint_labels(f, episode, data)
        m = len(vis)
        idx = np.arange(m) if images is None else np.asarray(images, np.int64)
        imgs = []
        for i in idx:
            im = f.image(episode, cam, int(i))
            if tuple(im.shape[:2]) != tuple(cfg.image_hw):
                raise SurgkitError(f"image {int(i)} is {im.shape[1]}x{im.shape[0]}; the model takes "
                                   f"{cfg.image_hw[1]}x{cfg.image_hw[0]}", path=data, field=f"episodes/{episode}/images/{cam}")
            imgs.append(im)
    arr = np.stack(imgs) if imgs else np.zeros((0, *cfg.image_hw, 3), np.uint8)
    pred = predict_array(model, arr, dev) if len(arr) else {"xy": np.zeros((0, 2)), "cells": np.zeros((0, 2), int)}
    kp = np.full((m, 1, 2), np.nan)
    kp[idx, 0] = pred["xy"]
    out: dict[str, Any] = {"keypoints": kp}
    if cfg.arch == "hnnet":
        lab = vis[idx] > 0
        gt_cells = hm.cell_of(gt_xy[idx][lab], tuple(cfg.image_hw), cfg.grid)
        reg = hm.region_pd(gt_cells, pred["cells"][lab])
        out["region_pd"], out["region_n"] = reg["region_pd"], reg["n"]
    out["latency_ms"] = latency_ms(model, arr) if timing and len(arr) else None
    out["model"] = {"checkpoint": payload.get("path"), "model": MODEL, "arch": cfg.arch, "stages": cfg.stages,
                    "parameters": int(sum(p.numel() for p in model.parameters())),
                    "px_per_cell_k": cfg.k, "steps": payload.get("extra", {}).get("steps")}
    return out
