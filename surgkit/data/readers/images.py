"""Read a folder of images with COCO, Pascal VOC or keypoint-CSV labels into one episode.

The folder becomes one episode (id ``images`` unless given) whose frames are the
image files in name order (``.jpg .jpeg .png .bmp .tif .tiff .webp``).  Images
are decoded with OpenCV from the file's bytes and **stored as RGB** (OpenCV
decodes to BGR; we convert).  Frames of different sizes are zero-padded at the
bottom/right to the largest height and width, with each frame's true size in
``images/main/size_hw``; with ``size=(W, H)`` every frame is resized instead and
boxes and keypoints are scaled with it.

Labels:

* ``coco``: one JSON file (``images``, ``annotations`` with ``bbox`` = x, y, w, h
  in px, ``categories``).  Images are matched by ``file_name`` (then by base name).
* ``voc``: one XML file per image (``<object><name>``, ``<bndbox>`` with 1-based
  inclusive pixel corners), matched by file stem.  Boxes are converted to 0-based
  corner coordinates: ``x0 = xmin - 1``, ``x1 = xmax`` (so a box may reach the
  image width).
* ``keypoints``: a CSV ``file,x,y,visible`` (optional ``name`` column), one row per
  point; the k-th row of a file is keypoint k.  ``visible`` 0/1 is stored as
  0 (absent) / 2 (visible); a file that uses 2 is read with COCO's meaning
  (0 absent, 1 occluded, 2 visible).
* ``none``: images only.

Depth (optional): files in ``depth_dir`` with the image's stem, either a 16-bit
PNG in millimetres (converted to metres) or a ``.npy`` array in metres.  A depth
of 0 means "no measurement".

Boxes that stick out of their image by up to half a pixel are clipped (rounding
in annotation tools); anything larger is an error naming the file and box.
"""
from __future__ import annotations

import json
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from surgkit.core.errors import SurgkitError
from surgkit.core.parsing import parse_size
from surgkit.data.format import Annotations, Episode, ImageStream

IMAGE_EXTS = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp"}
LABEL_KINDS = ("coco", "voc", "keypoints", "none")
EDGE_TOL_PX = 0.5


@dataclass
class _Boxes:
    """Boxes gathered per image before the images are stacked."""

    xyxy: list[list[float]] = field(default_factory=list)
    frame: list[int] = field(default_factory=list)
    cls: list[int] = field(default_factory=list)
    where: list[str] = field(default_factory=list)  # "file: object i" for error messages


def list_images(folder: Path) -> list[Path]:
    if not folder.exists():
        raise SurgkitError("no such folder", path=folder)
    if not folder.is_dir():
        raise SurgkitError("is not a folder of images", path=folder)
    files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTS)
    if not files:
        raise SurgkitError(f"no image files ({', '.join(sorted(IMAGE_EXTS))})", path=folder)
    return files


def decode_image(path: Path) -> np.ndarray:
    """Decode one image file to RGB uint8 (H, W, 3)."""
    import cv2

    data = np.fromfile(str(path), dtype=np.uint8)
    if data.size == 0:
        raise SurgkitError("image file is empty", path=path)
    img = cv2.imdecode(data, cv2.IMREAD_COLOR)
    if img is None or img.ndim != 3 or img.shape[2] != 3:
        raise SurgkitError("cannot decode image (corrupt or not an image)", path=path)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)  # OpenCV decodes BGR; surgkit stores RGB


def read_depth(path: Path, hw: tuple[int, int], allow_nan: bool) -> np.ndarray:
    """Depth in metres (H, W) float32 from a 16-bit PNG in mm or a .npy in m."""
    import cv2

    if path.suffix.lower() == ".npy":
        try:
            d = np.load(path, allow_pickle=False)
        except Exception as e:
            raise SurgkitError(f"cannot read depth array ({e.__class__.__name__})", path=path) from None
        d = np.asarray(d, dtype=np.float32)
        if d.ndim == 3 and d.shape[2] == 1:
            d = d[:, :, 0]
    else:
        data = np.fromfile(str(path), dtype=np.uint8)
        d = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
        if d is None:
            raise SurgkitError("cannot decode depth image", path=path)
        if d.dtype != np.uint16 or d.ndim != 2:
            raise SurgkitError(f"depth PNG must be 16-bit single-channel (mm), got {d.dtype} {d.shape}", path=path)
        d = d.astype(np.float32) / 1000.0  # mm -> m
    if d.ndim != 2 or d.shape != hw:
        raise SurgkitError(f"depth has shape {d.shape}, the image is {hw}", path=path, field="shape")
    bad = ~np.isfinite(d)
    if bad.any():
        if not allow_nan:
            r, c = np.argwhere(bad)[0]
            raise SurgkitError(f"{int(bad.sum())} non-finite depth values; pass --allow-nan to store them as 0",
                               path=path, field=f"pixel ({int(r)}, {int(c)})")
        d = np.where(bad, 0.0, d).astype(np.float32)
    if (d < 0).any():
        r, c = np.argwhere(d < 0)[0]
        raise SurgkitError(f"negative depth {float(d[r, c]):g} m", path=path, field=f"pixel ({int(r)}, {int(c)})")
    return d


def _find_depth(depth_dir: Path, stem: str) -> Path | None:
    for ext in (".png", ".npy", ".PNG", ".NPY"):
        p = depth_dir / f"{stem}{ext}"
        if p.exists():
            return p
    return None


def _check_box(b: list[float], hw: tuple[int, int], where: str, path: str) -> list[float]:
    h, w = hw
    x0, y0, x1, y1 = b
    if not all(np.isfinite(b)):
        raise SurgkitError(f"box {b} is not finite", path=path, field=where)
    if x1 <= x0 or y1 <= y0:
        raise SurgkitError(f"box {b} has no area (need x0 < x1 and y0 < y1)", path=path, field=where)
    if x0 < -EDGE_TOL_PX or y0 < -EDGE_TOL_PX or x1 > w + EDGE_TOL_PX or y1 > h + EDGE_TOL_PX:
        raise SurgkitError(f"box xyxy {[round(v, 2) for v in b]} lies outside the {w}x{h} image",
                           path=path, field=where)
    return [min(max(x0, 0.0), w), min(max(y0, 0.0), h), min(max(x1, 0.0), w), min(max(y1, 0.0), h)]


def _class_index(name: str, classes: list[str], fixed: bool, where: str, path: str) -> int:
    if name in classes:
        return classes.index(name)
    if fixed:
        raise SurgkitError(f"unknown class {name!r}; expected one of {classes}", path=path, field=where)
    classes.append(name)
    return len(classes) - 1


def _match(name: str, by_rel: dict[str, int], by_base: dict[str, int]) -> int | None:
    n = name.replace("\\", "/")
    if n in by_rel:
        return by_rel[n]
    return by_base.get(Path(n).name)


def _read_coco(ann: Path, files: list[Path], folder: Path, sizes: list[tuple[int, int]], classes: list[str],
               fixed: bool) -> _Boxes:
    if not ann.exists():
        raise SurgkitError("annotation file not found", path=ann)
    if ann.stat().st_size == 0:
        raise SurgkitError("annotation file is empty", path=ann)
    try:
        doc = json.loads(ann.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise SurgkitError(f"not valid JSON ({e})", path=ann) from None
    if not isinstance(doc, dict):
        raise SurgkitError("expected a COCO object with 'images', 'annotations' and 'categories'", path=ann)
    for key in ("images", "annotations", "categories"):
        if not isinstance(doc.get(key), list):
            raise SurgkitError(f"missing or not a list: {key!r}", path=ann, field=key)
    by_rel = {str(f.relative_to(folder)).replace("\\", "/"): i for i, f in enumerate(files)}
    by_base = {f.name: i for i, f in enumerate(files)}
    cat_name: dict[Any, str] = {}
    for j, c in enumerate(doc["categories"]):
        if "id" not in c or "name" not in c:
            raise SurgkitError("category needs 'id' and 'name'", path=ann, field=f"categories[{j}]")
        cat_name[c["id"]] = str(c["name"])
    if not fixed:
        # COCO order (by id) defines the class indices unless --classes fixed them
        for cid in sorted(cat_name, key=lambda x: (str(type(x)), x)):
            _class_index(cat_name[cid], classes, False, "", str(ann))
    img_frame: dict[Any, int] = {}
    for j, im in enumerate(doc["images"]):
        if "id" not in im or "file_name" not in im:
            raise SurgkitError("image entry needs 'id' and 'file_name'", path=ann, field=f"images[{j}]")
        k = _match(str(im["file_name"]), by_rel, by_base)
        if k is None:
            raise SurgkitError(f"image {im['file_name']!r} is not in {folder}", path=ann, field=f"images[{j}]")
        img_frame[im["id"]] = k
    out = _Boxes()
    for j, a in enumerate(doc["annotations"]):
        where = f"annotations[{j}]"
        if a.get("image_id") not in img_frame:
            raise SurgkitError(f"image_id {a.get('image_id')!r} is not in 'images'", path=ann, field=where)
        if a.get("category_id") not in cat_name:
            raise SurgkitError(f"unknown class id {a.get('category_id')!r}; categories are {sorted(cat_name, key=str)}",
                               path=ann, field=where)
        bb = a.get("bbox")
        if not (isinstance(bb, list) and len(bb) == 4):
            raise SurgkitError("bbox must be [x, y, width, height]", path=ann, field=where)
        k = img_frame[a["image_id"]]
        x, y, w, h = (float(v) for v in bb)
        where = f"{files[k].name}: box {len(out.xyxy)} ({where})"
        box = _check_box([x, y, x + w, y + h], sizes[k], where, str(ann))
        out.xyxy.append(box)
        out.frame.append(k)
        out.cls.append(_class_index(cat_name[a["category_id"]], classes, fixed, where, str(ann)))
        out.where.append(where)
    return out


def _xml_float(obj: ET.Element, tag: str, path: Path, where: str) -> float:
    node = obj.find(tag)
    if node is None or node.text is None:
        raise SurgkitError(f"missing <{tag}>", path=path, field=where)
    try:
        return float(node.text)
    except ValueError:
        raise SurgkitError(f"<{tag}> is not a number: {node.text!r}", path=path, field=where) from None


def _voc_dir(images: Path, ann: Path | None) -> Path:
    if ann is not None:
        if not ann.exists():
            raise SurgkitError("annotation folder not found", path=ann)
        return ann
    for cand in (images, images.parent / "Annotations", images.parent / "annotations"):
        if cand.is_dir() and any(cand.glob("*.xml")):
            return cand
    raise SurgkitError("no VOC annotation files (*.xml) next to the images or in ../Annotations; "
                       "pass --ann", path=images, field="--ann")


def _read_voc(ann_dir: Path, files: list[Path], sizes: list[tuple[int, int]], classes: list[str],
              fixed: bool) -> _Boxes:
    xmls = [ann_dir] if ann_dir.is_file() else sorted(ann_dir.glob("*.xml"))
    if not xmls:
        raise SurgkitError("no *.xml annotation files", path=ann_dir)
    by_stem = {f.stem: i for i, f in enumerate(files)}
    by_base = {f.name: i for i, f in enumerate(files)}
    out = _Boxes()
    for x in xmls:
        if x.stat().st_size == 0:
            raise SurgkitError("annotation file is empty", path=x)
        try:
            root = ET.parse(x).getroot()
        except ET.ParseError as e:
            raise SurgkitError(f"not valid XML ({e})", path=x) from None
        k = by_stem.get(x.stem)
        if k is None:
            fn = root.findtext("filename")
            k = by_base.get(Path(fn).name) if fn else None
        if k is None:
            raise SurgkitError(f"no image for this annotation (stem {x.stem!r}, filename "
                               f"{root.findtext('filename')!r})", path=x, field="filename")
        h, w = sizes[k]
        for j, obj in enumerate(root.findall("object")):
            where = f"object {j}"
            name = (obj.findtext("name") or "").strip()
            if not name:
                raise SurgkitError("object has no <name>", path=x, field=where)
            bb = obj.find("bndbox")
            if bb is None:
                raise SurgkitError("object has no <bndbox>", path=x, field=where)
            xmin, ymin, xmax, ymax = (_xml_float(bb, t, x, where) for t in ("xmin", "ymin", "xmax", "ymax"))
            # VOC corners are 1-based inclusive pixels -> 0-based continuous corners
            box = _check_box([xmin - 1.0, ymin - 1.0, xmax, ymax], (h, w), f"{where} (box {j})", str(x))
            out.xyxy.append(box)
            out.frame.append(k)
            out.cls.append(_class_index(name, classes, fixed, where, str(x)))
            out.where.append(f"{x.name}: {where}")
    return out


def _read_keypoints(ann: Path, files: list[Path], sizes: list[tuple[int, int]], allow_nan: bool):
    from surgkit.data.readers._tables import numeric_block, read_table, require_columns

    if not ann.exists():
        raise SurgkitError("keypoint file not found", path=ann)
    df = read_table(ann, sep=",", header=True, dtype={"file": str, "name": str})
    require_columns(df, ["file", "x", "y", "visible"], ann)
    xyv = numeric_block(df, ["x", "y", "visible"], ann, allow_nan=allow_nan)
    by_base = {f.name: i for i, f in enumerate(files)}
    by_stem = {f.stem: i for i, f in enumerate(files)}
    rows: dict[int, list[tuple[float, float, int, str]]] = {}
    vis_raw = xyv[:, 2]
    if not np.all(np.isin(vis_raw[np.isfinite(vis_raw)], [0, 1, 2])):
        r = int(np.argmax(~np.isin(vis_raw, [0, 1, 2])))
        raise SurgkitError(f"visible must be 0, 1 or 2, got {vis_raw[r]!r}", path=ann,
                           field=f"row {r + 1}, column 'visible'")
    coco_vis = bool(np.any(vis_raw == 2))
    names_col = df["name"].astype("string").fillna("").tolist() if "name" in df.columns else None
    for r, fname in enumerate(df["file"].astype("string").fillna("").tolist()):
        k = by_base.get(Path(fname).name, by_stem.get(Path(fname).stem))
        if k is None:
            raise SurgkitError(f"image {fname!r} is not in the folder", path=ann, field=f"row {r + 1}, column 'file'")
        x, y, v = xyv[r]
        if not (np.isfinite(x) and np.isfinite(y) and np.isfinite(v)):
            x, y, v = 0.0, 0.0, 0.0  # allowed NaN: keypoint not labelled
        vis = int(v) if coco_vis else (2 if v > 0 else 0)
        h, w = sizes[k]
        if vis > 0 and not (0 <= x <= w and 0 <= y <= h):
            raise SurgkitError(f"keypoint ({x:g}, {y:g}) lies outside the {w}x{h} image {files[k].name}",
                               path=ann, field=f"row {r + 1}")
        rows.setdefault(k, []).append((float(x), float(y), vis, names_col[r] if names_col else ""))
    kmax = max(len(v) for v in rows.values()) if rows else 0
    kp = np.zeros((len(files), kmax, 2), dtype=np.float32)
    vis = np.zeros((len(files), kmax), dtype=np.int8)  # 0 = absent where an image has fewer points
    names = [""] * kmax
    for k, pts in rows.items():
        for j, (x, y, v, nm) in enumerate(pts):
            kp[k, j] = (x, y)
            vis[k, j] = v
            if nm and not names[j]:
                names[j] = nm
    names = [n or f"kp{j}" for j, n in enumerate(names)]
    return kp, vis, names


def read_images(folder: str | Path, labels: str = "none", *, ann: str | Path | None = None,
                depth_dir: str | Path | None = None, size: str | tuple[int, int] | None = None,
                classes: Sequence[str] | None = None, episode_id: str = "images",
                allow_nan: bool = False) -> Episode:
    """Read a labelled image folder as one :class:`Episode` (camera ``main``).

    :param labels: ``coco``, ``voc``, ``keypoints`` or ``none``.
    :param ann: the COCO JSON / VOC folder (or file) / keypoint CSV.  Defaults:
        ``<folder>/annotations.json``, XMLs next to the images or in
        ``../Annotations``, ``<folder>/keypoints.csv``.
    :param size: ``"WxH"`` to resize every image (boxes and keypoints are scaled);
        otherwise images are zero-padded to the largest size.
    :param classes: fixed class list; any other class name is an error.
    """
    import cv2

    folder = Path(folder)
    if labels not in LABEL_KINDS:
        raise SurgkitError(f"unknown label format {labels!r}; expected one of {list(LABEL_KINDS)}", field="--labels")
    files = list_images(folder)
    ann_p = Path(ann) if ann is not None else None
    if labels == "coco" and ann_p is None:
        ann_p = folder / "annotations.json"
    if labels == "keypoints" and ann_p is None:
        ann_p = folder / "keypoints.csv"
    if labels in ("coco", "keypoints") and not ann_p.exists():  # type: ignore[union-attr]
        raise SurgkitError("annotation file not found (pass --ann)", path=ann_p, field="--ann")
    wh = parse_size(size)
    dd = Path(depth_dir) if depth_dir is not None else None
    if dd is not None and not dd.is_dir():
        raise SurgkitError("depth folder not found", path=dd, field="--depth-dir")

    from surgkit.core.progress import track

    frames = [decode_image(f) for f in track(files, description="decoding images")]
    sizes = [(int(im.shape[0]), int(im.shape[1])) for im in frames]
    depths: list[np.ndarray] | None = None
    if dd is not None:
        depths = []
        for f, hw in zip(files, sizes):
            dp = _find_depth(dd, f.stem)
            if dp is None:
                raise SurgkitError(f"no depth file {f.stem}.png or {f.stem}.npy for image {f.name}", path=dd)
            depths.append(read_depth(dp, hw, allow_nan))

    fixed = bool(classes)
    cls_list = list(classes or [])
    boxes = _Boxes()
    kp = vis = None
    kp_names: list[str] = []
    if labels == "coco":
        boxes = _read_coco(ann_p, files, folder, sizes, cls_list, fixed)  # type: ignore[arg-type]
    elif labels == "voc":
        boxes = _read_voc(_voc_dir(folder, ann_p), files, sizes, cls_list, fixed)
    elif labels == "keypoints":
        kp, vis, kp_names = _read_keypoints(ann_p, files, sizes, allow_nan)  # type: ignore[arg-type]

    m = len(files)
    xyxy = np.asarray(boxes.xyxy, dtype=np.float64).reshape(-1, 4)
    bframe = np.asarray(boxes.frame, dtype=np.int64)
    if wh is not None:
        tw, th = wh
        rgb = np.zeros((m, th, tw, 3), dtype=np.uint8)
        depth = np.zeros((m, th, tw), dtype=np.float32) if depths is not None else None
        for i, im in enumerate(frames):
            h, w = sizes[i]
            interp = cv2.INTER_AREA if (tw < w or th < h) else cv2.INTER_LINEAR
            rgb[i] = cv2.resize(im, (tw, th), interpolation=interp)
            if depth is not None:
                # nearest: averaging depth across an object edge invents surfaces
                depth[i] = cv2.resize(depths[i], (tw, th), interpolation=cv2.INTER_NEAREST)  # type: ignore[index]
        sx = np.array([tw / s[1] for s in sizes])
        sy = np.array([th / s[0] for s in sizes])
        if len(xyxy):
            xyxy = xyxy * np.stack([sx[bframe], sy[bframe], sx[bframe], sy[bframe]], 1)
        if kp is not None:
            kp = (kp * np.stack([sx, sy], 1)[:, None, :]).astype(np.float32)
        size_hw = np.tile([th, tw], (m, 1))
        attrs = {"layout": "resized", "resized_to_wh": [tw, th], "original_size_hw": [list(s) for s in sizes]}
    else:
        hmax = max(s[0] for s in sizes)
        wmax = max(s[1] for s in sizes)
        rgb = np.zeros((m, hmax, wmax, 3), dtype=np.uint8)
        depth = np.zeros((m, hmax, wmax), dtype=np.float32) if depths is not None else None
        for i, im in enumerate(frames):
            h, w = sizes[i]
            rgb[i, :h, :w] = im
            if depth is not None:
                depth[i, :h, :w] = depths[i]  # type: ignore[index]
        size_hw = np.asarray(sizes, dtype=np.int32).reshape(m, 2)
        attrs = {"layout": "padded" if len(set(sizes)) > 1 else "native"}
    attrs.update({"color": "RGB", "label_format": labels})
    del frames
    ims = ImageStream(rgb=rgb, depth_m=depth, frame_index=np.arange(m, dtype=np.int64),
                      time_s=np.arange(m, dtype=np.float64), size_hw=size_hw, attrs=attrs,
                      files=[str(f.relative_to(folder)) for f in files])
    a = Annotations(camera="main")
    if labels in ("coco", "voc"):
        a.boxes_xyxy_px = xyxy.astype(np.float32)
        a.boxes_frame = bframe
        a.boxes_class = np.asarray(boxes.cls, dtype=np.int16)
        a.class_names = cls_list
    if kp is not None:
        a.keypoints_px = kp
        a.keypoints_visible = vis
        a.keypoint_names = kp_names
    # an image folder has no clock: time_s is the image index and rate_hz 0 says "no regular clock"
    ep_attrs = {"user": "", "trial": "", "source_file": str(folder), "rate_hz": 0.0, "frame": "image",
                "source_kind": "images", "label_format": labels, "time_is_index": True,
                "n_images": m, "n_boxes": int(len(xyxy))}
    if ann_p is not None and labels != "none":
        ep_attrs["annotation_source"] = str(ann_p) if labels != "voc" else str(_voc_dir(folder, ann_p))
    return Episode(id=episode_id, time_s=np.arange(m, dtype=np.float64), attrs=ep_attrs,
                   images={"main": ims}, annotations=a if labels != "none" else None)


def ingest_images(folder: str | Path, out: str | Path, labels: str = "none", *, force: bool = False,
                  **kw: Any) -> dict:
    """Read an image folder (see :func:`read_images`) and write it to ``out`` atomically."""
    from surgkit.core.fileio import check_output
    from surgkit.data.format import FileWriter

    check_output(out, force)
    ep = read_images(folder, labels, **kw)
    # gzip level 1: decoded photos barely compress (level 4 saved 0.3% on the VOC set at twice the time)
    with FileWriter(out, "images", force=force, compression_level=1) as w:
        w.add_episode(ep)
    im = ep.images["main"]
    n_kp = int((ep.annotations.keypoints_visible > 0).sum()) if ep.annotations is not None and \
        ep.annotations.keypoints_visible is not None else 0
    return {"id": ep.id, "images": int(im.rgb.shape[0]), "stored_hw": list(im.rgb.shape[1:3]),
            "boxes": ep.attrs["n_boxes"], "classes": ep.annotations.class_names if ep.annotations else [],
            "keypoints_labelled": n_kp, "depth": im.depth_m is not None}
