"""The mean-box baseline of a box data set: one box, at the training images' mean relative box.

Every image of the scored split gets one detection of the training images' most frequent class,
placed at the mean of the training boxes in coordinates relative to each image's size
(x / width, y / height), scaled to that image. A detector that has learned nothing about where
objects are but their average place scores this; on the raccoon images it overlaps the truth at
IoU >= 0.5 on about three images in four.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from surgkit.core.errors import SurgkitError


def mean_box_results(data: str | Path, train_split: str, split: str, episode: str | None = None,
                     score: float = 1.0) -> dict[str, Any]:
    """COCO results of the mean-box baseline on ``split``, its box measured on ``train_split``.

    :returns: ``results`` (COCO results, ``category_id`` = class + 1), ``mean_box_rel`` (x1, y1,
        x2, y2 as fractions of width and height), ``category_id``, ``n_train_boxes``, ``episode``.
    """
    from surgkit.data.coco import annotated_camera, episode_annotations, image_sizes
    from surgkit.data.splits import image_split
    from surgkit.data.surgfile import SurgFile

    with SurgFile(data) as f:
        tr, te = image_split(f, train_split), image_split(f, split)
        eids = [episode] if episode else sorted(set(tr) & set(te))
        if len(eids) != 1:
            raise SurgkitError(f"splits {train_split!r} and {split!r} share {len(eids)} episodes; name one",
                               path=data, field="--episode")
        eid = eids[0]
        ann = episode_annotations(f, eid)
        sizes = image_sizes(f, eid, annotated_camera(f, eid, ann)).astype(float)  # (M, 2) h, w
    frames = np.asarray(ann.boxes_frame)
    boxes = np.asarray(ann.boxes_xyxy_px, float)
    keep = np.isin(frames, tr[eid])
    if not keep.any():
        raise SurgkitError(f"split {train_split!r} has no boxes", path=data, field="--train-split")
    hw = sizes[frames[keep]]
    rel = boxes[keep] / np.stack([hw[:, 1], hw[:, 0], hw[:, 1], hw[:, 0]], 1)
    mean = rel.mean(0)
    cat = int(np.bincount(np.asarray(ann.boxes_class)[keep]).argmax()) + 1
    res = []
    for i in te[eid]:
        h, w = sizes[int(i)]
        x1, y1, x2, y2 = mean * [w, h, w, h]
        res.append({"image_id": int(i), "category_id": cat, "bbox": [x1, y1, x2 - x1, y2 - y1], "score": score})
    return {"results": res, "mean_box_rel": mean.tolist(), "category_id": cat, "n_train_boxes": int(keep.sum()),
            "episode": eid}
