"""A torch dataset over the images of a surgkit file: random access, decoded lazily, fork-safe.

Each item is one image of one camera: the decoded image as a ``torchvision.tv_tensors.Image``
and a target dict in the form torchvision's detection models and ``transforms.v2`` take:

* ``boxes``: ``tv_tensors.BoundingBoxes`` (XYXY, in pixels of this image), ``labels``: int64
  class index + 1 (torchvision's detectors reserve 0 for the background);
* ``keypoints``: ``tv_tensors.KeyPoints`` (K, 2) and ``keypoints_visible`` (K,) int8
  (0 absent, 1 occluded, 2 visible), when the file has keypoints;
* ``depth``: (1, H, W) float32 metres as a ``tv_tensors.Image``, or, with ``depth="channel"``,
  a fourth channel of the image (then float32: RGB in [0, 1], depth in metres);
* ``episode``, ``image_id`` (the image's index in its episode, as ``data export-coco`` numbers it).

Because boxes and keypoints are tv_tensors, a ``transforms.v2`` pipeline (flip, crop, resize,
affine) moves them with the image. The file is opened on first access in each process
(:class:`~surgkit.data.surgfile.SurgFile`), so a dataset built in the parent works in forked
DataLoader workers; only the image being read is decoded.
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable, Literal, Sequence

import numpy as np

from surgkit.core.errors import SurgkitError
from surgkit.data.surgfile import SurgFile

DEPTH_MODES = ("none", "separate", "channel")


class ImageDataset:
    """(image, target) for every image of ``camera`` in the chosen episodes.

    :param path: surgkit HDF5 file (format version 1 or 2).
    :param items: ``(episode id, image index)`` pairs to serve, in this order; default every image
        of ``episodes`` (default: every episode with images of that camera).
    :param camera: the camera; default the annotations' camera, else each episode's first.
    :param depth: ``none``, ``separate`` (``target["depth"]``) or ``channel`` (a 4th image channel).
    :param transforms: a ``transforms.v2`` callable taking and returning ``(image, target)``.
    """

    def __init__(self, path: str | Path, *, items: Sequence[tuple[str, int]] | None = None,
                 episodes: Sequence[str] | None = None, camera: str | None = None,
                 depth: Literal["none", "separate", "channel"] = "none", transforms: Callable | None = None):
        if depth not in DEPTH_MODES:
            raise SurgkitError(f"must be one of {', '.join(DEPTH_MODES)}, got {depth!r}", field="depth")
        self.file = SurgFile(path)
        self.path, self.depth, self.transforms = Path(path), depth, transforms
        f = self.file
        eids = list(episodes) if episodes is not None else [e for e in f.episode_ids() if f.cameras(e)]
        self.camera_of: dict[str, str] = {}
        self.ann: dict[str, object] = {}
        for eid in eids:
            cams = f.cameras(eid)
            a = f.annotations(eid)
            cam = camera or (a.camera if a is not None and a.camera in cams else (cams[0] if cams else None))
            if cam is None or cam not in cams:
                raise SurgkitError(f"episode {eid!r} has no camera {cam!r}; it has {cams}", path=path, field="camera")
            self.camera_of[eid] = cam
            self.ann[eid] = a if a is not None and a.camera == cam else None
        if items is None:
            items = [(eid, i) for eid in eids for i in range(f.n_images(eid, self.camera_of[eid]))]
        for eid, i in items:
            if eid not in self.camera_of:
                raise SurgkitError(f"episode {eid!r} is not among the dataset's episodes", path=path, field="items")
            n = f.n_images(eid, self.camera_of[eid])
            if not 0 <= int(i) < n:
                raise SurgkitError(f"image {i} is out of range for episode {eid!r} ({n} images)", path=path,
                                   field="items")
        self.items = [(str(e), int(i)) for e, i in items]
        self._boxes = {eid: _box_index(a) for eid, a in self.ann.items()}
        if depth != "none":
            for eid in eids:
                cam = self.camera_of[eid]
                if f.n_images(eid, cam) and f.depth(eid, cam, 0) is None:
                    raise SurgkitError(f"episode {eid!r} has no depth for camera {cam!r}",
                                       path=path, field="depth")
        f.close()  # nothing open before a fork

    def __len__(self) -> int:
        return len(self.items)

    def __getstate__(self) -> dict:
        return dict(self.__dict__)  # SurgFile drops its handle when pickled

    def __getitem__(self, j: int):
        import torch
        from torchvision import tv_tensors

        eid, i = self.items[j]
        cam = self.camera_of[eid]
        rgb = self.file.image(eid, cam, i)
        h, w = rgb.shape[:2]
        img = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1)
        target: dict = {"episode": eid, "image_id": i}
        a = self.ann[eid]
        boxes, labels = _image_boxes(a, self._boxes[eid], i)
        target["boxes"] = tv_tensors.BoundingBoxes(torch.from_numpy(boxes), format="XYXY", canvas_size=(h, w))
        target["labels"] = torch.from_numpy(labels)
        if a is not None and a.keypoints_px is not None:
            target["keypoints"] = tv_tensors.KeyPoints(torch.from_numpy(np.asarray(a.keypoints_px[i], np.float32)),
                                                       canvas_size=(h, w))
            target["keypoints_visible"] = torch.from_numpy(np.asarray(a.keypoints_visible[i], np.int8))
        if self.depth != "none":
            d = torch.from_numpy(np.asarray(self.file.depth(eid, cam, i), np.float32))[None]
            if self.depth == "channel":
                img = torch.cat([img.float() / 255.0, d], 0)
            else:
                target["depth"] = tv_tensors.Image(d)
        img = tv_tensors.Image(img)
        if self.transforms is not None:
            img, target = self.transforms(img, target)
        return img, target


def _box_index(a) -> dict[int, np.ndarray]:
    """Image index -> row indices of its boxes (one pass, so an item costs no scan of every box)."""
    if a is None or a.boxes_xyxy_px is None:
        return {}
    order = np.argsort(np.asarray(a.boxes_frame), kind="stable")
    frames = np.asarray(a.boxes_frame)[order]
    cuts = np.flatnonzero(np.diff(frames)) + 1
    return {int(g[0]): order[s] for g, s in zip(np.split(frames, cuts), np.split(np.arange(len(order)), cuts))
            if len(g)}


def _image_boxes(a, index: dict[int, np.ndarray], i: int) -> tuple[np.ndarray, np.ndarray]:
    rows = index.get(i)
    if rows is None:
        return np.zeros((0, 4), np.float32), np.zeros(0, np.int64)
    return (np.asarray(a.boxes_xyxy_px, np.float32)[rows],
            np.asarray(a.boxes_class, np.int64)[rows] + 1)


def collate(batch):
    """Lists of images and targets (images differ in size; detection models take lists)."""
    return [b[0] for b in batch], [b[1] for b in batch]
