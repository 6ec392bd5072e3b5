"""The label files of an image folder: COCO JSON, Pascal VOC XML and keypoint CSV (see
:mod:`surgkit.data.readers.images` for the conventions).

Every parser takes the folder's images in stored order and their (height, width), checks each
box or keypoint against its image and returns arrays indexed by image; errors name the
annotation file and the box, object or row.
"""
from __future__ import annotations

import json
import xml.etree.ElementTree as ET  # element types only; parsing goes through defusedxml
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from surgkit.core.errors import SurgkitError
from surgkit.core.paths import inside

EDGE_TOL_PX = 0.5


@dataclass
class Boxes:
    """Boxes of a folder, in annotation order, before they are stored."""

    xyxy: list[list[float]] = field(default_factory=list)
    frame: list[int] = field(default_factory=list)
    cls: list[int] = field(default_factory=list)
    where: list[str] = field(default_factory=list)  # "file: object i" for error messages


def check_box(b: list[float], hw: tuple[int, int], where: str, path: str) -> list[float]:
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


def class_index(name: str, classes: list[str], fixed: bool, where: str, path: str) -> int:
    if name in classes:
        return classes.index(name)
    if fixed:
        raise SurgkitError(f"unknown class {name!r}; expected one of {classes}", path=path, field=where)
    classes.append(name)
    return len(classes) - 1


def match_file(name: str, by_rel: dict[str, int], by_base: dict[str, int]) -> int | None:
    n = name.replace("\\", "/")
    if n in by_rel:
        return by_rel[n]
    return by_base.get(Path(n).name)


def read_coco(ann: Path, files: list[Path], folder: Path, sizes: list[tuple[int, int]], classes: list[str],
               fixed: bool) -> Boxes:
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
        if not isinstance(c, dict) or "id" not in c or "name" not in c:
            raise SurgkitError("category needs 'id' and 'name'", path=ann, field=f"categories[{j}]")
        cat_name[_coco_id(c["id"], ann, f"categories[{j}].id")] = str(c["name"])
    if not fixed:
        # COCO order (by id) defines the class indices unless --classes fixed them
        for cid in sorted(cat_name, key=lambda x: (str(type(x)), x)):
            class_index(cat_name[cid], classes, False, "", str(ann))
    img_frame: dict[Any, int] = {}
    for j, im in enumerate(doc["images"]):
        if not isinstance(im, dict) or "id" not in im or "file_name" not in im:
            raise SurgkitError("image entry needs 'id' and 'file_name'", path=ann, field=f"images[{j}]")
        k = match_file(str(im["file_name"]), by_rel, by_base)
        if k is None:
            raise SurgkitError(f"image {im['file_name']!r} is not in {folder}", path=ann, field=f"images[{j}]")
        img_frame[_coco_id(im["id"], ann, f"images[{j}].id")] = k
    out = Boxes()
    for j, a in enumerate(doc["annotations"]):
        where = f"annotations[{j}]"
        if not isinstance(a, dict):
            raise SurgkitError(f"an annotation is an object, got {type(a).__name__}", path=ann, field=where)
        if _coco_id(a.get("image_id"), ann, f"{where}.image_id") not in img_frame:
            raise SurgkitError(f"image_id {a.get('image_id')!r} is not in 'images'", path=ann, field=where)
        if _coco_id(a.get("category_id"), ann, f"{where}.category_id") not in cat_name:
            raise SurgkitError(f"unknown class id {a.get('category_id')!r}; categories are {sorted(cat_name, key=str)}",
                               path=ann, field=where)
        bb = a.get("bbox")
        if not (isinstance(bb, list) and len(bb) == 4 and all(_is_number(v) for v in bb)):
            raise SurgkitError(f"bbox must be [x, y, width, height] numbers, got {str(bb)[:60]}", path=ann, field=where)
        k = img_frame[a["image_id"]]
        try:
            x, y, w, h = (float(v) for v in bb)
        except OverflowError:  # a JSON integer beyond float64
            raise SurgkitError(f"bbox {str(bb)[:60]} is out of range", path=ann, field=where) from None
        where = f"{files[k].name}: box {len(out.xyxy)} ({where})"
        box = check_box([x, y, x + w, y + h], sizes[k], where, str(ann))
        out.xyxy.append(box)
        out.frame.append(k)
        out.cls.append(class_index(cat_name[a["category_id"]], classes, fixed, where, str(ann)))
        out.where.append(where)
    return out


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _coco_id(v: Any, ann: Path, where: str) -> Any:
    """A COCO id (a JSON number or string; anything else cannot be looked up)."""
    if v is not None and not isinstance(v, (int, float, str)):
        raise SurgkitError(f"an id is a number or a string, got {type(v).__name__}", path=ann, field=where)
    return v


def xml_float(obj: ET.Element, tag: str, path: Path, where: str) -> float:
    node = obj.find(tag)
    if node is None or node.text is None:
        raise SurgkitError(f"missing <{tag}>", path=path, field=where)
    try:
        return float(node.text)
    except ValueError:
        raise SurgkitError(f"<{tag}> is not a number: {node.text!r}", path=path, field=where) from None


def voc_dir(images: Path, ann: Path | None) -> Path:
    if ann is not None:
        if not ann.exists():
            raise SurgkitError("annotation folder not found", path=ann)
        return ann
    for cand in (images, images.parent / "Annotations", images.parent / "annotations"):
        if cand.is_dir() and any(cand.glob("*.xml")):
            return cand
    raise SurgkitError("no VOC annotation files (*.xml) next to the images or in ../Annotations; "
                       "pass --ann", path=images, field="--ann")


def read_voc(ann_dir: Path, files: list[Path], sizes: list[tuple[int, int]], classes: list[str],
              fixed: bool) -> Boxes:
    xmls = [ann_dir] if ann_dir.is_file() else sorted(ann_dir.glob("*.xml"))
    if not xmls:
        raise SurgkitError("no *.xml annotation files", path=ann_dir)
    by_stem = {f.stem: i for i, f in enumerate(files)}
    by_base = {f.name: i for i, f in enumerate(files)}
    out = Boxes()
    import defusedxml.ElementTree as DET
    from defusedxml import DefusedXmlException

    for x in xmls:
        if not ann_dir.is_file():
            inside(ann_dir, x)
        if x.stat().st_size == 0:
            raise SurgkitError("annotation file is empty", path=x)
        try:
            # untrusted XML: no entity expansion (billion laughs), no external entities or DTDs
            root = DET.parse(x, forbid_dtd=True).getroot()
        except DefusedXmlException as e:
            raise SurgkitError(f"refused: the XML declares a DTD or entities ({e.__class__.__name__}); VOC files "
                               "need neither", path=x) from None
        except ET.ParseError as e:
            raise SurgkitError(f"not valid XML ({e})", path=x) from None
        except LookupError as e:  # <?xml encoding="..."?> naming an encoding Python does not have
            raise SurgkitError(f"not valid XML ({e})", path=x, field="encoding") from None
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
            xmin, ymin, xmax, ymax = (xml_float(bb, t, x, where) for t in ("xmin", "ymin", "xmax", "ymax"))
            # VOC corners are 1-based inclusive pixels -> 0-based continuous corners
            box = check_box([xmin - 1.0, ymin - 1.0, xmax, ymax], (h, w), f"{where} (box {j})", str(x))
            out.xyxy.append(box)
            out.frame.append(k)
            out.cls.append(class_index(name, classes, fixed, where, str(x)))
            out.where.append(f"{x.name}: {where}")
    return out


def read_keypoints(ann: Path, files: list[Path], sizes: list[tuple[int, int]], allow_nan: bool):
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
        if max(abs(x), abs(y)) > np.finfo(np.float32).max:  # stored as float32 px, even when not visible
            raise SurgkitError(f"keypoint ({x:g}, {y:g}) is out of range", path=ann, field=f"row {r + 1}")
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
