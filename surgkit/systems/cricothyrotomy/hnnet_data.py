"""The keypoint images HNNet trains and predicts on, read from a surgkit file and checked.

One image episode (the file's only one, or ``episode``) with ``annotations/keypoints_px`` and
``keypoints_visible`` for one keypoint (``synth neck`` writes ``ctm``). A bad file is one line
naming the file and the field: keypoints for images that are not there, a visibility code
outside 0-2, a labelled keypoint outside its image, or images of another size than the model's.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from surgkit.core.errors import SurgkitError


@dataclass
class KeypointImages:
    """Decoded images and their labels.

    :param images: (N, H, W, 3) uint8 RGB.
    :param xy: (N, 2) labelled keypoint in pixels (undefined where ``visible`` is 0).
    :param visible: (N,) int8 0, 1, 2.
    :param index: (N,) the images' indices in their camera.
    """

    path: str
    episode: str
    camera: str
    images: np.ndarray
    xy: np.ndarray
    visible: np.ndarray
    index: np.ndarray

    @property
    def image_hw(self) -> tuple[int, int]:
        return int(self.images.shape[1]), int(self.images.shape[2])


def keypoint_labels(f, eid: str, path: str | Path) -> tuple[str, np.ndarray, np.ndarray]:
    """(camera, xy (M, 2), visible (M,)) of the episode's first keypoint, checked against its images."""
    from surgkit.data.coco import annotated_camera, episode_annotations, image_sizes

    ann = episode_annotations(f, eid)
    field = f"episodes/{eid}/annotations"
    if ann is None or ann.keypoints_px is None or ann.keypoints_visible is None:
        raise SurgkitError(f"episode {eid!r} has no keypoint annotations", path=path, field=f"{field}/keypoints_px")
    cam = annotated_camera(f, eid, ann)
    sizes = image_sizes(f, eid, cam)
    kp = np.asarray(ann.keypoints_px, float)
    vis = np.asarray(ann.keypoints_visible)
    if kp.ndim != 3 or kp.shape[1] < 1 or kp.shape[2] != 2:
        raise SurgkitError(f"has shape {kp.shape}, expected (M, K, 2)", path=path, field=f"{field}/keypoints_px")
    if kp.shape[0] != len(sizes):
        raise SurgkitError(f"keypoints name {kp.shape[0]} images but camera {cam!r} has {len(sizes)}",
                           path=path, field=f"{field}/keypoints_px")
    if vis.shape != kp.shape[:2]:
        raise SurgkitError(f"has shape {vis.shape}, expected {kp.shape[:2]}", path=path,
                           field=f"{field}/keypoints_visible")
    bad = np.flatnonzero(~np.isin(vis[:, 0], (0, 1, 2)))
    if bad.size:
        raise SurgkitError(f"image {int(bad[0])}: visibility {int(vis[bad[0], 0])} is not 0, 1 or 2", path=path,
                           field=f"{field}/keypoints_visible")
    xy, v = kp[:, 0], vis[:, 0].astype(np.int8)
    lab = v > 0
    h, w = sizes[:, 0], sizes[:, 1]
    out = lab & ~((xy[:, 0] >= -0.5) & (xy[:, 0] < w - 0.5) & (xy[:, 1] >= -0.5) & (xy[:, 1] < h - 0.5))
    if out.any():
        i = int(np.flatnonzero(out)[0])
        raise SurgkitError(f"image {i}: labelled keypoint ({xy[i, 0]:.1f}, {xy[i, 1]:.1f}) is outside the "
                           f"{w[i]}x{h[i]} image", path=path, field=f"{field}/keypoints_px")
    return cam, xy, v


def scope(f, split: str | None, episode: str | None = None) -> tuple[str, np.ndarray | None]:
    """(episode, image indices or None for all) of a split, as ``eval --metric pd`` scopes it."""
    from surgkit.metrics.image_eval import image_scope

    return image_scope(f, split, [episode] if episode else None)


def load_images(path: str | Path, split: str | None = "train", *, episode: str | None = None,
                labelled_only: bool = True, image_hw: tuple[int, int] | None = None) -> KeypointImages:
    """Decode the images of ``split`` (None: all) with their labels.

    :param labelled_only: keep only images whose keypoint is labelled (visibility 1 or 2).
    :param image_hw: the size the model takes; other sizes are refused.
    """
    from surgkit.data.format import SurgFile

    if not Path(path).exists():
        raise SurgkitError("no such file", path=path)
    with SurgFile(path) as f:
        eid, idx = scope(f, split, episode)
        cam, xy, vis = keypoint_labels(f, eid, path)
        idx = np.arange(len(vis)) if idx is None else np.asarray(idx, np.int64)
        if labelled_only:
            idx = idx[vis[idx] > 0]
        if idx.size == 0:
            raise SurgkitError(f"split {split!r} has no {'labelled ' if labelled_only else ''}images", path=path,
                               field="--split")
        imgs = []
        for i in idx:
            im = f.image(eid, cam, int(i))
            if image_hw is not None and tuple(im.shape[:2]) != tuple(image_hw):
                raise SurgkitError(f"image {int(i)} is {im.shape[1]}x{im.shape[0]}, the model takes "
                                   f"{image_hw[1]}x{image_hw[0]}", path=path, field=f"episodes/{eid}/images/{cam}")
            imgs.append(im)
    first = imgs[0].shape
    if any(im.shape != first for im in imgs):
        raise SurgkitError("images differ in size; HNNet takes one size", path=path, field=f"episodes/{eid}/images/{cam}")
    return KeypointImages(str(path), eid, cam, np.stack(imgs), xy[idx].astype(np.float64), vis[idx], idx)
