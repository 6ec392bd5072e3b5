"""``surgkit data validate``: the image, depth, camera-geometry, box and keypoint checks of one episode
(docs/FORMAT.md); version-2 stills and video, and version 1's padded arrays."""
from __future__ import annotations

import h5py
import numpy as np

from surgkit.core.errors import SurgkitError
from surgkit.data.camera_model import CALIBRATION, read_geometry
from surgkit.data.format import json_attr, read_attr
from surgkit.data.image_codec import ENCODINGS, decode_depth_units, decode_image, sniff_encoding
from surgkit.data.image_store import KINDS
from surgkit.data.validate_report import Recorder

# A box edge may sit exactly on the image border; allow float rounding only.
BOX_TOL_PX = 1e-3
DEPTH_BLOCK = 64  # frames read at a time when scanning depth maps


def check_images(rec: Recorder, eid: str, g: h5py.Group, n: int) -> dict[str, np.ndarray]:
    """Check every camera (v2 stills or video, or a v1 padded array); return camera -> (M, 2) image sizes
    for the box and keypoint checks."""
    sizes: dict[str, np.ndarray] = {}
    if "images" not in g:
        return sizes
    images = rec.group(g, "images", eid)
    for cam, ig in (images.items() if images is not None else ()):
        base = f"images/{cam}"
        if not isinstance(ig, h5py.Group):
            rec.fail(eid, base, "is not a group")
            continue
        kind = read_attr(ig.attrs.get("kind", ""))
        if kind == "stills":
            size = _stills(rec, eid, base, ig)
        elif kind == "video":
            size = _video(rec, eid, base, ig)
        elif kind:
            rec.fail(eid, f"{base}/kind", f"unknown kind {kind!r} (known: {list(KINDS)})")
            continue
        elif "rgb" in ig:
            size = _dense(rec, eid, base, ig)
        else:
            rec.fail(eid, f"{base}/rgb", "missing (and no 'kind' attribute of a version-2 camera)")
            continue
        if size is None:
            continue
        m = len(size)
        rec.report.images += m
        _index(rec, eid, base, ig, m, n)
        sizes[cam] = size
        if CALIBRATION in ig:
            _calibration(rec, eid, f"{base}/{CALIBRATION}", ig[CALIBRATION], size)
    return sizes


def _index(rec: Recorder, eid: str, base: str, ig: h5py.Group, m: int, n: int) -> None:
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
    if "files" in ig and ig["files"].shape != (m,):
        rec.fail(eid, f"{base}/files", f"has shape {ig['files'].shape}, expected ({m},)")


def _size_hw(rec: Recorder, eid: str, base: str, ig: h5py.Group, m: int | None) -> np.ndarray | None:
    if "size_hw" not in ig:
        rec.fail(eid, f"{base}/size_hw", "missing")
        return None
    s = rec.read(ig["size_hw"], eid, f"{base}/size_hw")
    if s.ndim != 2 or s.shape[1] != 2 or (m is not None and s.shape[0] != m) or s.dtype.kind not in "iu":
        rec.fail(eid, f"{base}/size_hw", f"must be ({m if m is not None else 'M'}, 2) integers, is {s.dtype} {s.shape}")
        return None
    bad = (s < 1).any(axis=1)
    if bad.any():
        rec.fail(eid, f"{base}/size_hw", f"{int(bad.sum())} sizes below 1 px, first {s[int(np.argmax(bad))].tolist()}")
        return None
    return s.astype(np.int64)


def _vlen_u8(rec: Recorder, eid: str, fld: str, d: object, m: int | None) -> bool:
    if not isinstance(d, h5py.Dataset) or h5py.check_vlen_dtype(d.dtype) != np.dtype(np.uint8) or d.ndim != 1:
        what = f"{d.dtype} {d.shape}" if isinstance(d, h5py.Dataset) else "not a dataset"
        rec.fail(eid, fld, f"must be (M,) variable-length uint8 (one encoded image per entry), is {what}")
        return False
    if m is not None and d.shape[0] != m:
        rec.fail(eid, fld, f"has {d.shape[0]} entries, size_hw has {m}")
        return False
    return True


def _stills(rec: Recorder, eid: str, base: str, ig: h5py.Group) -> np.ndarray | None:
    """Each entry decodes, to its size_hw, in the encoding it claims; depth likewise."""
    if "encoded" not in ig:
        rec.fail(eid, f"{base}/encoded", "missing")
        return None
    if not _vlen_u8(rec, eid, f"{base}/encoded", ig["encoded"], None):
        return None
    m = int(ig["encoded"].shape[0])
    size = _size_hw(rec, eid, base, ig, m)
    if size is None:
        return None
    if "encoding" not in ig or ig["encoding"].shape != (m,):
        rec.fail(eid, f"{base}/encoding", f"missing or not ({m},) strings")
        return None
    encs = [read_attr(e) for e in rec.read(ig["encoding"], eid, f"{base}/encoding")]
    unknown = [i for i, e in enumerate(encs) if e not in ENCODINGS]
    if unknown:
        rec.fail(eid, f"{base}/encoding", f"{len(unknown)} unknown encodings, first {encs[unknown[0]]!r} at image "
                                          f"{unknown[0]} (known: {list(ENCODINGS)})")
    bad: list[tuple[int, str]] = []
    enc_ds = ig["encoded"]
    for i in range(m):
        data = rec.read(enc_ds, eid, f"{base}/encoded", i)
        claimed = encs[i]
        if sniff_encoding(data) != claimed and claimed in ENCODINGS:
            bad.append((i, f"bytes are not {claimed} (they look like {sniff_encoding(data) or 'neither png nor jpeg'})"))
            continue
        try:
            img = decode_image(data)
        except SurgkitError:
            bad.append((i, "does not decode"))
            continue
        if tuple(img.shape[:2]) != tuple(size[i]):
            bad.append((i, f"decodes to {img.shape[1]}x{img.shape[0]} but size_hw says "
                           f"{int(size[i, 1])}x{int(size[i, 0])} (WxH)"))
    if bad:
        rec.fail(eid, f"{base}/encoded", f"{len(bad)} of {m} images are bad, first image {bad[0][0]}: {bad[0][1]}")
    if "depth" in ig:
        _depth_v2(rec, eid, f"{base}/depth", ig["depth"], size)
    return size


def _depth_v2(rec: Recorder, eid: str, fld: str, d: h5py.Dataset, size: np.ndarray) -> None:
    if not _vlen_u8(rec, eid, fld, d, len(size)):
        return
    unit = read_attr(d.attrs.get("depth_unit_m")) if "depth_unit_m" in d.attrs else None
    if not isinstance(unit, (int, float)) or not (np.isfinite(unit) and unit > 0):
        rec.fail(eid, f"{fld}.depth_unit_m", f"attribute missing or not a positive number of metres ({unit!r})")
        return
    dmax = read_attr(d.attrs.get("depth_max_m")) if "depth_max_m" in d.attrs else None
    if not isinstance(dmax, (int, float)) or not np.isclose(dmax, 65535 * unit):
        rec.fail(eid, f"{fld}.depth_max_m", f"attribute missing or not 65535 * depth_unit_m = {65535 * unit:g} "
                                            f"({dmax!r})")
    bad: list[tuple[int, str]] = []
    for i in range(len(size)):
        try:
            q = decode_depth_units(rec.read(d, eid, fld, i))
        except SurgkitError as e:
            bad.append((i, e.args[0] if e.args else "does not decode"))
            continue
        if q.shape != tuple(size[i]):
            bad.append((i, f"is {q.shape[1]}x{q.shape[0]} but the image is {int(size[i, 1])}x{int(size[i, 0])}"))
    if bad:
        rec.fail(eid, fld, f"{len(bad)} of {len(size)} depth maps are bad, first image {bad[0][0]}: {bad[0][1]}")


def _video(rec: Recorder, eid: str, base: str, ig: h5py.Group) -> np.ndarray | None:
    """The stored container and its per-frame tables; decoding is checked by the video module's tests."""
    size = _size_hw(rec, eid, base, ig, None)
    if size is None:
        return None
    m = len(size)
    v = ig.get("video")
    if not isinstance(v, h5py.Dataset) or v.dtype != np.uint8 or v.ndim != 1 or not v.shape[0]:
        rec.fail(eid, f"{base}/video", "missing or not a non-empty (nbytes,) uint8 container")
    for name, kinds in (("video_pts", "iu"), ("video_key", "bu")):
        d = ig.get(name)
        if not isinstance(d, h5py.Dataset) or d.shape != (m,) or d.dtype.kind not in kinds:
            rec.fail(eid, f"{base}/{name}", f"missing or not ({m},) like size_hw")
    if "time_base" not in ig.attrs and "video_pts" in ig and "time_base" not in ig["video_pts"].attrs:
        rec.fail(eid, f"{base}/video_pts.time_base", "attribute missing (\"num/den\" seconds per pts unit)")
    return size


def _dense(rec: Recorder, eid: str, base: str, ig: h5py.Group) -> np.ndarray | None:
    """Version 1: a padded (M, H, W, 3) array whose valid regions are size_hw."""
    rgb = ig["rgb"]
    if rgb.dtype != np.uint8 or rgb.ndim != 4 or rgb.shape[-1] != 3:
        rec.fail(eid, f"{base}/rgb", f"must be uint8 (M, H, W, 3), is {rgb.dtype} {rgb.shape}")
        return None
    m, h, w, _ = rgb.shape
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
    if "depth_m" in ig:
        _depth(rec, eid, f"{base}/depth_m", ig["depth_m"], (m, h, w))
    return size


def _calibration(rec: Recorder, eid: str, fld: str, c: object, size: np.ndarray) -> None:
    """K finite with fx, fy > 0 and the principal point inside the image; distortion (5,); T rigid."""
    if not isinstance(c, h5py.Group):
        rec.fail(eid, fld, "is not a group")
        return
    for name, shape in (("K", (3, 3)), ("distortion", (5,)), ("T_frame_camera", (4, 4))):
        if name not in c:
            if name != "T_frame_camera":
                rec.fail(eid, f"{fld}/{name}", "missing")
                return
            continue
        d = c[name]
        if not isinstance(d, h5py.Dataset) or d.shape != shape or d.dtype.kind != "f":
            rec.fail(eid, f"{fld}/{name}", f"must be {shape} float, is "
                                           f"{(d.dtype, d.shape) if isinstance(d, h5py.Dataset) else 'not a dataset'}")
            return
    for k in ("width_px", "height_px"):
        if k not in c.attrs:
            rec.fail(eid, f"{fld}.{k}", "attribute missing")
            return
    geom = read_geometry(c.parent)
    for name, msg in geom.problems():  # type: ignore[union-attr]
        rec.fail(eid, f"{fld}/{name}" if name in ("K", "distortion", "T_frame_camera") else f"{fld}.{name}", msg)
    wh = (geom.height_px, geom.width_px)  # type: ignore[union-attr]
    if len(size) and not (size == wh).all(axis=1).any():
        rec.fail(eid, f"{fld}.width_px", f"calibration is for {wh[1]}x{wh[0]} but no image has that size "
                                         f"(first image {int(size[0, 1])}x{int(size[0, 0])})")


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
    ag = rec.group(g, "annotations", eid)
    if ag is None:
        return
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
