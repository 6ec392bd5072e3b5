"""``surgkit data validate``: the image, depth, box and keypoint checks of one episode (docs/FORMAT.md)."""
from __future__ import annotations

import h5py
import numpy as np

from surgkit.data.format import json_attr, read_attr
from surgkit.data.validate_report import Recorder

# A box edge may sit exactly on the image border; allow float rounding only.
BOX_TOL_PX = 1e-3
DEPTH_BLOCK = 64  # frames read at a time when scanning depth maps


def check_images(rec: Recorder, eid: str, g: h5py.Group, n: int) -> dict[str, np.ndarray]:
    """Check image streams; return camera -> (M, 2) valid sizes for the box checks."""
    sizes: dict[str, np.ndarray] = {}
    if "images" not in g:
        return sizes
    for cam, ig in g["images"].items():
        base = f"images/{cam}"
        if not isinstance(ig, h5py.Group) or "rgb" not in ig:
            rec.fail(eid, f"{base}/rgb", "missing")
            continue
        rgb = ig["rgb"]
        if rgb.dtype != np.uint8 or rgb.ndim != 4 or rgb.shape[-1] != 3:
            rec.fail(eid, f"{base}/rgb", f"must be uint8 (M, H, W, 3), is {rgb.dtype} {rgb.shape}")
            continue
        m, h, w, _ = rgb.shape
        rec.report.images += m
        if "frame_index" in ig:
            fi = rec.read(ig["frame_index"], eid, f"{base}/frame_index")
            if fi.shape != (m,) or fi.dtype.kind not in "iu":
                rec.fail(eid, f"{base}/frame_index", f"must be ({m},) integers, is {fi.dtype} {fi.shape}")
            else:
                bad = (fi < -1) | (fi >= n)
                if bad.any():
                    i = int(np.argmax(bad))
                    rec.fail(eid, f"{base}/frame_index", f"{int(bad.sum())} indices outside [-1, {n}), "
                                                         f"first {int(fi[i])} at image {i}")
        if "time_s" in ig:
            ti = rec.read(ig["time_s"], eid, f"{base}/time_s")
            if ti.shape != (m,):
                rec.fail(eid, f"{base}/time_s", f"has shape {ti.shape}, expected ({m},)")
            else:
                rec.finite(eid, f"{base}/time_s", ti)
        size = np.tile([h, w], (m, 1))
        if "size_hw" in ig:
            s = rec.read(ig["size_hw"], eid, f"{base}/size_hw")
            if s.shape != (m, 2):
                rec.fail(eid, f"{base}/size_hw", f"has shape {s.shape}, expected ({m}, 2)")
            else:
                bad = (s[:, 0] < 1) | (s[:, 0] > h) | (s[:, 1] < 1) | (s[:, 1] > w)
                if bad.any():
                    i = int(np.argmax(bad))
                    rec.fail(eid, f"{base}/size_hw", f"{int(bad.sum())} sizes outside the stored {h}x{w} "
                                                     f"frame, first {s[i].tolist()} at image {i}")
                else:
                    size = s
        sizes[cam] = size
        if "depth_m" in ig:
            _depth(rec, eid, f"{base}/depth_m", ig["depth_m"], (m, h, w))
    return sizes


def _depth(rec: Recorder, eid: str, fld: str, d: h5py.Dataset, shape: tuple[int, int, int]) -> None:
    if d.shape != shape:
        rec.fail(eid, fld, f"has shape {d.shape}, expected {shape} like rgb without channels")
        return
    if d.dtype.kind != "f":
        rec.fail(eid, fld, f"must be float metres, has dtype {d.dtype}")
        return
    n_bad = n_neg = 0
    first = None
    for s in range(0, shape[0], DEPTH_BLOCK):
        block = rec.read(d, eid, fld, np.s_[s:s + DEPTH_BLOCK])
        bad = ~np.isfinite(block)
        if bad.any() and first is None:
            first = s + int(np.argwhere(bad)[0][0])
        n_bad += int(bad.sum())
        n_neg += int((block[~bad] < 0).sum())
    if n_bad:
        rec.fail(eid, fld, f"{n_bad} NaN/inf depth values, first in image {first}")
    if n_neg:
        rec.fail(eid, fld, f"{n_neg} negative depth values (metres must be >= 0)")


def check_annotations(rec: Recorder, eid: str, g: h5py.Group, sizes: dict[str, np.ndarray]) -> None:
    if "annotations" not in g:
        return
    ag = g["annotations"]
    cam = str(read_attr(ag.attrs.get("camera", "main")))
    if "boxes_xyxy_px" in ag:
        _boxes(rec, eid, ag, cam, sizes)
    if "keypoints_px" in ag:
        _keypoints(rec, eid, ag, cam, sizes)


def _boxes(rec: Recorder, eid: str, ag: h5py.Group, cam: str, sizes: dict[str, np.ndarray]) -> None:
    base = "annotations"
    b = rec.read(ag["boxes_xyxy_px"], eid, f"{base}/boxes_xyxy_px")
    if b.ndim != 2 or b.shape[1] != 4:
        rec.fail(eid, f"{base}/boxes_xyxy_px", f"must be (B, 4), is {b.shape}")
        return
    nb = len(b)
    rec.report.boxes += nb
    arrs = {}
    for k in ("boxes_frame", "boxes_class"):
        if k not in ag:
            rec.fail(eid, f"{base}/{k}", "missing (required with boxes_xyxy_px)")
            return
        a = rec.read(ag[k], eid, f"{base}/{k}")
        if a.shape != (nb,) or a.dtype.kind not in "iu":
            rec.fail(eid, f"{base}/{k}", f"must be ({nb},) integers, is {a.dtype} {a.shape}")
            return
        arrs[k] = a.astype(np.int64)
    names = json_attr(ag.attrs, "class_names", [])
    if not isinstance(names, list):
        rec.fail(eid, f"{base}/class_names", "attribute is not a JSON list")
        names = []
    cls = arrs["boxes_class"]
    bad = (cls < 0) | (cls >= len(names))
    if bad.any():
        i = int(np.argmax(bad))
        rec.fail(eid, f"{base}/boxes_class", f"{int(bad.sum())} classes outside [0, {len(names)}), first "
                                             f"{int(cls[i])} at box {i}")
    if not np.isfinite(b).all():
        rec.finite(eid, f"{base}/boxes_xyxy_px", b)
        return
    inv = (b[:, 2] < b[:, 0]) | (b[:, 3] < b[:, 1])
    if inv.any():
        i = int(np.argmax(inv))
        rec.fail(eid, f"{base}/boxes_xyxy_px", f"{int(inv.sum())} boxes with x2 < x1 or y2 < y1, first box "
                                               f"{i} {b[i].tolist()}")
    if cam not in sizes:
        if nb:
            rec.fail(eid, f"{base}/camera", f"boxes refer to camera {cam!r} but the episode has no such "
                                            f"images (has {sorted(sizes)})")
        return
    size = sizes[cam]
    fr = arrs["boxes_frame"]
    badf = (fr < 0) | (fr >= len(size))
    if badf.any():
        i = int(np.argmax(badf))
        rec.fail(eid, f"{base}/boxes_frame", f"{int(badf.sum())} image indices outside [0, {len(size)}), "
                                             f"first {int(fr[i])} at box {i}")
    ok = ~badf
    if not ok.any():
        return
    hw = size[np.where(ok, fr, 0)]
    out = ok & ((b[:, 0] < -BOX_TOL_PX) | (b[:, 1] < -BOX_TOL_PX)
                | (b[:, 2] > hw[:, 1] + BOX_TOL_PX) | (b[:, 3] > hw[:, 0] + BOX_TOL_PX))
    if out.any():
        i = int(np.argmax(out))
        rec.fail(eid, f"{base}/boxes_xyxy_px", f"{int(out.sum())} boxes outside their image, first box {i} "
                                               f"{np.round(b[i], 2).tolist()} on image {int(fr[i])} of "
                                                f"size {int(hw[i, 1])}x{int(hw[i, 0])} (WxH)")


def _keypoints(rec: Recorder, eid: str, ag: h5py.Group, cam: str, sizes: dict[str, np.ndarray]) -> None:
    base = "annotations"
    kp = rec.read(ag["keypoints_px"], eid, f"{base}/keypoints_px")
    if kp.ndim != 3 or kp.shape[2] != 2:
        rec.fail(eid, f"{base}/keypoints_px", f"must be (M, K, 2), is {kp.shape}")
        return
    if "keypoints_visible" not in ag:
        rec.fail(eid, f"{base}/keypoints_visible", "missing (required with keypoints_px)")
        return
    vis = rec.read(ag["keypoints_visible"], eid, f"{base}/keypoints_visible")
    if vis.shape != kp.shape[:2]:
        rec.fail(eid, f"{base}/keypoints_visible", f"has shape {vis.shape}, expected {kp.shape[:2]}")
        return
    badv = ~np.isin(vis, (0, 1, 2))
    if badv.any():
        rec.fail(eid, f"{base}/keypoints_visible", f"{int(badv.sum())} values not in {{0, 1, 2}}")
        return
    if cam not in sizes or len(sizes[cam]) != kp.shape[0]:
        have = len(sizes[cam]) if cam in sizes else 0
        rec.fail(eid, f"{base}/keypoints_px", f"{kp.shape[0]} keypoint rows but camera {cam!r} has {have} images")
        return
    hw = sizes[cam][:, None, :]
    shown = vis > 0
    with np.errstate(invalid="ignore"):
        out = shown & ~((kp[..., 0] >= -BOX_TOL_PX) & (kp[..., 1] >= -BOX_TOL_PX)
                        & (kp[..., 0] <= hw[..., 1] + BOX_TOL_PX) & (kp[..., 1] <= hw[..., 0] + BOX_TOL_PX))
    if out.any():
        i, k = (int(v) for v in np.argwhere(out)[0])
        rec.fail(eid, f"{base}/keypoints_px", f"{int(out.sum())} visible keypoints outside their image (or "
                                              f"non-finite), first image {i} keypoint {k} {kp[i, k].tolist()}")
