"""Boxes of an image episode as COCO ground truth (``surgkit data export-coco``).

Ids, so that any detector's COCO results can be scored against the file:

- ``image_id`` is the image's 0-based index in its episode, in stored order. Ids are unique only
  within one episode, so a file with several image episodes is exported (and scored) one episode
  at a time: ``--episode`` is required there.
- ``category_id`` is the class index + 1 (``annotations`` attribute ``class_names``; 0 is left
  free, as in COCO).
- annotation ``id`` counts the stored boxes from 1, in stored order (pycocotools treats id 0 as
  "unmatched", so ids start at 1).
- ``file_name`` is the image's source name (``images/<camera>/files``), or ``<index:06d>.png`` (the
  name ``data frames`` gives a frame) where the file keeps none.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np

from surgkit.core.errors import SurgkitError
from surgkit.data.format import SurgFile
from surgkit.data.h5io import read_attr


def image_episodes(f: SurgFile) -> list[str]:
    """Episode ids that hold images or image annotations."""
    return [e for e in f.episode_ids() if "images" in f.group(e) or "annotations" in f.group(e)]


def pick_episode(f: SurgFile, episode: str | None, what: str = "image") -> str:
    """``episode`` checked to exist, or the file's only image episode.

    :raises SurgkitError: when ``episode`` is absent, or None and the file has zero or several.
    """
    eps = image_episodes(f)
    if episode is not None:
        if episode not in f.episode_ids():
            raise SurgkitError(f"no episode {episode!r}; the file has {f.episode_ids()[:10]}", path=f.path,
                               field="--episode")
        return episode
    if len(eps) == 1:
        return eps[0]
    if not eps:
        raise SurgkitError(f"the file has no {what} episode (no images/ or annotations/ group)", path=f.path,
                           field="episodes")
    raise SurgkitError(f"the file has {len(eps)} image episodes ({', '.join(eps[:5])}{' ...' if len(eps) > 5 else ''}); "
                       "image ids are per episode, so name one with --episode", path=f.path, field="--episode")


def episode_annotations(f: SurgFile, eid: str):
    """The episode's :class:`~surgkit.data.episode.Annotations`, or None."""
    return f.annotations(eid)


def annotated_camera(f: SurgFile, eid: str, ann=None) -> str:
    """The camera the episode's annotations refer to (else its first camera)."""
    cams = f.cameras(eid)
    cam = ann.camera if ann is not None else (cams[0] if cams else None)
    if cam is None or cam not in cams:
        raise SurgkitError(f"episode {eid!r} has no images of camera {cam!r} (cameras: {cams})", path=f.path,
                           field=f"episodes/{eid}/images")
    return cam


def image_sizes(f: SurgFile, eid: str, cam: str) -> np.ndarray:
    """(M, 2) native (height, width) of every image of ``cam``."""
    return np.asarray(f.image_sizes(eid, cam)).reshape(-1, 2)


def image_files(f: SurgFile, eid: str, cam: str, m: int) -> list[str]:
    """Source file name of each of the ``m`` images (``<index:06d>.png`` where none is stored)."""
    ig = f.camera_group(eid, cam)
    if "files" in ig and len(ig["files"]) == m:
        return [str(read_attr(s)) for s in ig["files"][()]]
    return [f"{i:06d}.png" for i in range(m)]


def coco_ground_truth(f: SurgFile, eid: str, images: Sequence[int] | None = None) -> dict[str, Any]:
    """COCO ground truth (``images``, ``annotations``, ``categories``) of one episode's boxes.

    :param images: only these image indices (a split), default every image; ids stay the indices.
    """
    ann = episode_annotations(f, eid)
    cam = annotated_camera(f, eid, ann)
    sizes = image_sizes(f, eid, cam)
    m = len(sizes)
    names = image_files(f, eid, cam, m)
    keep = np.arange(m) if images is None else np.unique(np.asarray(images, dtype=np.int64))
    if keep.size and (keep.min() < 0 or keep.max() >= m):
        raise SurgkitError(f"image index {int(keep.max() if keep.max() >= m else keep.min())} is outside the "
                           f"episode's {m} images", path=f.path, field=f"episodes/{eid}")
    class_names = list(ann.class_names) if ann is not None else []
    doc: dict[str, Any] = {
        "info": {"description": f"surgkit {f.path.name} episode {eid}", "episode": eid, "camera": cam},
        "images": [{"id": int(i), "file_name": names[i], "width": int(sizes[i, 1]), "height": int(sizes[i, 0])}
                   for i in keep],
        "annotations": [],
        "categories": [{"id": c + 1, "name": n} for c, n in enumerate(class_names)],
    }
    if ann is None or ann.boxes_xyxy_px is None:
        return doc
    b = np.asarray(ann.boxes_xyxy_px, dtype=np.float64).reshape(-1, 4)
    frame = np.asarray(ann.boxes_frame, dtype=np.int64).reshape(-1)
    cls = np.asarray(ann.boxes_class, dtype=np.int64).reshape(-1)
    where = f"episodes/{eid}/annotations"
    if len(frame) and (frame.min() < 0 or frame.max() >= m):
        raise SurgkitError(f"a box is on image {int(frame.max())}, but the episode has {m} images", path=f.path,
                           field=f"{where}/boxes_frame")
    if len(cls) and (cls.min() < 0 or cls.max() >= len(class_names)):
        raise SurgkitError(f"a box has class {int(cls.max())}, but there are {len(class_names)} class names",
                           path=f.path, field=f"{where}/boxes_class")
    wanted = set(keep.tolist())
    for k in range(len(b)):
        if int(frame[k]) not in wanted:
            continue
        x0, y0, x1, y1 = (float(v) for v in b[k])
        w, h = x1 - x0, y1 - y0
        doc["annotations"].append({"id": k + 1, "image_id": int(frame[k]), "category_id": int(cls[k]) + 1,
                                   "bbox": [x0, y0, w, h], "area": w * h, "iscrowd": 0})
    return doc


def export_coco(path: str | Path, out: str | Path, episode: str | None = None, force: bool = False) -> dict[str, Any]:
    """Write the boxes of ``path``'s image episode as COCO ground truth JSON at ``out`` (atomically).

    :returns: ``{"episode", "images", "annotations", "categories", "output"}`` counts.
    """
    from surgkit.core.fileio import check_output
    from surgkit.core.jsonio import write_json

    check_output(out, force)
    with SurgFile(path) as f:
        eid = pick_episode(f, episode)
        doc = coco_ground_truth(f, eid)
    write_json(doc, Path(out), force=force)
    return {"episode": eid, "images": len(doc["images"]), "annotations": len(doc["annotations"]),
            "categories": len(doc["categories"]), "output": str(out)}
