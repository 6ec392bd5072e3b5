"""Reading a detector's predictions for ``surgkit eval --predictions``, checked field by field.

Every mistake is one :class:`SurgkitError` naming the predictions file and the entry or row and
field (``preds.json: [3].category_id: ...``, ``preds.csv: row 4: image_id: ...``).

- Boxes: COCO results JSON, a list of ``{"image_id", "category_id", "bbox": [x, y, w, h], "score"}``
  with ids as ``surgkit data export-coco`` writes them.
- Keypoints: CSV with columns ``image_id,keypoint,x,y`` (more columns are ignored), or a JSON list
  of objects with those keys; ``keypoint`` is the 0-based index or the name; ``x, y`` are pixels
  of the stored image. At most one row per (image, keypoint).
"""
from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from surgkit.core.errors import SurgkitError

KEYPOINT_COLUMNS = ("image_id", "keypoint", "x", "y")


def _load_json(path: Path) -> Any:
    if not path.is_file():
        raise SurgkitError("predictions file not found", path=path)
    text = path.read_text()
    if not text.strip():
        raise SurgkitError("predictions file is empty", path=path)
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise SurgkitError(f"not valid JSON ({e.msg} at line {e.lineno})", path=path) from None


def _int(v: Any, path: Path, where: str, name: str) -> int:
    if isinstance(v, bool):
        v = None
    if isinstance(v, float) and v.is_integer():
        v = int(v)
    if isinstance(v, str):
        try:
            v = int(v.strip())
        except ValueError:
            v = None
    if not isinstance(v, int):
        raise SurgkitError(f"expected an integer, got {v!r}", path=path, field=f"{where}{name}")
    return v


def _num(v: Any, path: Path, where: str, name: str) -> float:
    try:
        x = float(v) if not isinstance(v, bool) else math.nan
    except (TypeError, ValueError):
        x = math.nan
    if not math.isfinite(x):
        raise SurgkitError(f"expected a finite number, got {v!r}", path=path, field=f"{where}{name}")
    return x


def _id_range(n: int) -> str:
    return f"the episode has images 0..{n - 1}" if n else "the episode has no images"


def read_box_predictions(path: str | Path, n_images: int, category_ids: Sequence[int]) -> list[dict]:
    """COCO results at ``path``, checked against an episode of ``n_images`` images and these categories.

    :returns: the results as plain dicts (``image_id``, ``category_id``, ``bbox``, ``score``).
    """
    path = Path(path)
    doc = _load_json(path)
    if not isinstance(doc, list):
        raise SurgkitError("expected a JSON list of COCO results ({image_id, category_id, bbox, score})", path=path)
    cats = set(int(c) for c in category_ids)
    out = []
    for i, d in enumerate(doc):
        w = f"[{i}]."
        if not isinstance(d, dict):
            raise SurgkitError(f"expected an object, got {type(d).__name__}", path=path, field=f"[{i}]")
        for key in ("image_id", "category_id", "bbox", "score"):
            if key not in d:
                raise SurgkitError("missing field", path=path, field=w + key)
        img = _int(d["image_id"], path, w, "image_id")
        if not 0 <= img < n_images:
            raise SurgkitError(f"unknown image_id {img} ({_id_range(n_images)})", path=path, field=w + "image_id")
        cat = _int(d["category_id"], path, w, "category_id")
        if cat not in cats:
            raise SurgkitError(f"unknown category_id {cat} (known: {sorted(cats)})", path=path, field=w + "category_id")
        bb = d["bbox"]
        if not isinstance(bb, (list, tuple)) or len(bb) != 4:
            raise SurgkitError(f"expected [x, y, w, h], got {bb!r}", path=path, field=w + "bbox")
        box = [_num(v, path, w, f"bbox[{j}]") for j, v in enumerate(bb)]
        if box[2] < 0 or box[3] < 0:
            raise SurgkitError(f"width and height must be >= 0, got {box}", path=path, field=w + "bbox")
        out.append({"image_id": img, "category_id": cat, "bbox": box, "score": _num(d["score"], path, w, "score")})
    return out


def _keypoint_rows(path: Path) -> list[tuple[str, dict]]:
    """(where, row) pairs from a CSV or JSON keypoint file."""
    if path.suffix.lower() == ".json":
        doc = _load_json(path)
        if not isinstance(doc, list):
            raise SurgkitError("expected a JSON list of {image_id, keypoint, x, y}", path=path)
        rows = []
        for i, d in enumerate(doc):
            if not isinstance(d, dict):
                raise SurgkitError(f"expected an object, got {type(d).__name__}", path=path, field=f"[{i}]")
            for key in KEYPOINT_COLUMNS:
                if key not in d:
                    raise SurgkitError("missing field", path=path, field=f"[{i}].{key}")
            rows.append((f"[{i}].", d))
        return rows
    if not path.is_file():
        raise SurgkitError("predictions file not found", path=path)
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        header = [h.strip() for h in (reader.fieldnames or [])]
        if not header:
            raise SurgkitError("predictions file is empty (expected a header image_id,keypoint,x,y)", path=path)
        reader.fieldnames = header
        for key in KEYPOINT_COLUMNS:
            if key not in header:
                raise SurgkitError(f"missing column (the header has {header}; expected image_id,keypoint,x,y)",
                                   path=path, field=key)
        # row numbers count data rows from 1, as a spreadsheet shows them under the header
        return [(f"row {i}: ", r) for i, r in enumerate(reader, start=1)]


def read_keypoint_predictions(path: str | Path, n_images: int, names: Sequence[str]) -> np.ndarray:
    """Keypoint predictions at ``path`` as an (n_images, K, 2) array in px, NaN where none is given.

    :param names: the K keypoint names of the file (``keypoint`` may be a name or an index).
    """
    path = Path(path)
    k = len(names)
    index = {str(n): j for j, n in enumerate(names)}
    pred = np.full((n_images, k, 2), np.nan)
    for where, r in _keypoint_rows(path):
        img = _int(r.get("image_id"), path, where, "image_id")
        if not 0 <= img < n_images:
            raise SurgkitError(f"unknown image_id {img} ({_id_range(n_images)})", path=path, field=where + "image_id")
        kp = r.get("keypoint")
        kp_s = str(kp).strip() if kp is not None else ""
        if kp_s in index:
            j = index[kp_s]
        else:
            try:
                j = int(kp_s) if not isinstance(kp, bool) else -1
            except ValueError:
                j = -1
            if not 0 <= j < k:
                raise SurgkitError(f"unknown keypoint {kp!r} (known: indices 0..{k - 1} or names {list(names)})",
                                   path=path, field=where + "keypoint")
        x, y = _num(r.get("x"), path, where, "x"), _num(r.get("y"), path, where, "y")
        if not np.isnan(pred[img, j, 0]):
            raise SurgkitError(f"a second prediction for image {img} keypoint {names[j]!r}", path=path,
                               field=where + "keypoint")
        pred[img, j] = (x, y)
    return pred
