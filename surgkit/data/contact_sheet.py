"""A contact sheet of an image episode: thumbnails in a grid, boxes and keypoints drawn on them.

``surgkit data preview`` writes one for an episode of still images (a folder of photographs,
a synthetic render set): a user sees at a glance whether the boxes sit on the objects, whether
keypoints land where they should, and how the images vary, without opening an HDF5 viewer.
Each tile is an image scaled to fit ``thumb`` px, with its index; boxes in a colour per class
with the class name; keypoints as filled dots (visible) or rings (occluded).
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from surgkit.core.errors import SurgkitError
from surgkit.core.fileio import atomic_path, check_output
from surgkit.data.surgfile import SurgFile

# distinct BGR colours, one per class (index % len)
COLOURS = [(75, 25, 230), (75, 180, 60), (25, 225, 255), (200, 130, 0), (48, 130, 245), (180, 30, 145),
           (240, 240, 70), (230, 50, 240), (60, 245, 210), (128, 128, 0)]


def _tile(cv2, rgb: np.ndarray, thumb: int, index: int, boxes, classes, names, kps, vis) -> np.ndarray:
    h, w = rgb.shape[:2]
    s = thumb / max(h, w)
    img = cv2.resize(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), (max(1, round(w * s)), max(1, round(h * s))),
                     interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
    for b, c in zip(boxes, classes):
        col = COLOURS[int(c) % len(COLOURS)]
        x1, y1, x2, y2 = (int(round(v * s)) for v in b)
        cv2.rectangle(img, (x1, y1), (x2, y2), col, 1)
        label = names[int(c)] if 0 <= int(c) < len(names) else str(int(c))
        cv2.putText(img, label, (x1 + 1, max(9, y1 - 2)), cv2.FONT_HERSHEY_SIMPLEX, 0.3, col, 1, cv2.LINE_AA)
    for (x, y), v in zip(kps, vis):
        if v <= 0:
            continue
        cv2.circle(img, (int(round(x * s)), int(round(y * s))), 3, (0, 255, 255), -1 if v == 2 else 1, cv2.LINE_AA)
    tile = np.full((thumb, thumb, 3), 32, np.uint8)
    tile[:img.shape[0], :img.shape[1]] = img
    cv2.putText(tile, str(index), (3, thumb - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1, cv2.LINE_AA)
    return tile


def is_still_camera(path: str | Path, episode: str, camera: str | None = None) -> bool:
    """Whether the episode's camera (default: its first) holds still images (a folder, a render
    set) rather than video frames: format 2 says so (``kind``); a version-1 file's image folders
    are the episodes written by ``ingest images`` (``source_kind`` images) with no clock."""
    f = SurgFile(path)
    try:
        cams = f.cameras(episode)
        cam = camera or (cams[0] if cams else None)
        if cam not in cams:
            return False
        ig = f.group(episode)["images"][cam]
        kind = ig.attrs.get("kind")
        if kind is not None:
            return (kind.decode() if isinstance(kind, bytes) else str(kind)) == "stills"
        return f.attrs.get("source_kind") == "images"
    finally:
        f.close()


def contact_sheet(path: str | Path, episode: str, out: str | Path, *, camera: str | None = None,
                  first: int = 0, count: int = 48, cols: int = 8, thumb: int = 160,
                  force: bool = False) -> dict[str, Any]:
    """Write a PNG grid of ``count`` images of ``episode`` from image ``first`` on.

    :returns: a summary (``out``, ``camera``, ``images`` drawn, ``first``, ``boxes``, ``keypoints``).
    """
    import cv2

    out = Path(out)
    check_output(out, force)
    f = SurgFile(path)
    try:
        cams = f.cameras(episode)
        cam = camera or (cams[0] if cams else None)
        if cam not in cams:
            raise SurgkitError(f"episode {episode!r} has no camera {cam!r}; it has {cams}", path=path, field="--camera")
        n = f.n_images(episode, cam)
        if not 0 <= first < n:
            raise SurgkitError(f"first image {first} is out of range ({n} images)", path=path, field="--frame")
        idx = list(range(first, min(n, first + count)))
        a = f.annotations(episode)
        a = a if a is not None and a.camera == cam else None
        names = list(a.class_names) if a is not None else []
        bf = np.asarray(a.boxes_frame) if a is not None and a.boxes_xyxy_px is not None else np.zeros(0, int)
        tiles, n_boxes, n_kp = [], 0, 0
        for i in idx:
            sel = np.flatnonzero(bf == i)
            boxes = np.asarray(a.boxes_xyxy_px)[sel] if len(sel) else np.zeros((0, 4))
            classes = np.asarray(a.boxes_class)[sel] if len(sel) else np.zeros(0, int)
            has_kp = a is not None and a.keypoints_px is not None
            kps = np.asarray(a.keypoints_px[i]) if has_kp else np.zeros((0, 2))
            vis = np.asarray(a.keypoints_visible[i]) if has_kp else np.zeros(0, int)
            n_boxes += len(boxes)
            n_kp += int((vis > 0).sum())
            tiles.append(_tile(cv2, f.image(episode, cam, i), thumb, i, boxes, classes, names, kps, vis))
    finally:
        f.close()
    cols = max(1, min(cols, len(tiles)))
    rows = math.ceil(len(tiles) / cols)
    sheet = np.zeros((rows * thumb, cols * thumb, 3), np.uint8)
    for k, t in enumerate(tiles):
        r, c = divmod(k, cols)
        sheet[r * thumb:(r + 1) * thumb, c * thumb:(c + 1) * thumb] = t
    with atomic_path(out, force) as tmp:
        ok, buf = cv2.imencode(".png", sheet)
        if not ok:
            raise SurgkitError("could not encode the contact sheet as PNG", path=out)
        Path(tmp).write_bytes(buf.tobytes())
    return {"out": str(out), "camera": cam, "images": len(tiles), "first": first, "boxes": n_boxes,
            "keypoints": n_kp}
