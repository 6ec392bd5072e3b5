"""The detector's images: which ones a split holds, how they are augmented, how they are batched.

Images come through :class:`surgkit.data.image_dataset.ImageDataset` (lazy, fork-safe, boxes as
``tv_tensors`` that move with ``transforms.v2``). Depth, when the model takes it, is read as a
separate ``tv_tensors.Image`` so that the geometric transforms move it with the colour image while
the photometric ones (which would rescale metres) leave it alone; it becomes the 4th channel last.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from surgkit.core.errors import SurgkitError


def split_items(path: str | Path, split: str | None) -> list[tuple[str, int]]:
    """``(episode, image index)`` pairs of an image split (``data split --by image``), or of every
    annotated image episode when ``split`` is None.

    :raises SurgkitError: when the file has no such split or no annotated images.
    """
    from surgkit.data.splits import image_split, image_split_names
    from surgkit.data.surgfile import SurgFile

    with SurgFile(path) as f:
        if split is not None:
            if split.strip("/") not in image_split_names(f):
                raise SurgkitError(f"no image split {split!r} (the file has {image_split_names(f) or 'none'}; "
                                   "make one with `surgkit data split --by image`)", path=path, field="--split")
            per = image_split(f, split)
            items = [(e, int(i)) for e in sorted(per) for i in per[e]]
        else:
            items = []
            for e in f.episode_ids():
                a = f.annotations(e)
                if a is not None and a.boxes_xyxy_px is not None and a.camera in f.cameras(e):
                    items += [(e, i) for i in range(f.n_images(e, a.camera))]
    if not items:
        raise SurgkitError(f"no annotated images{'' if split is None else f' in split {split!r}'}", path=path)
    return items


def class_names(path: str | Path, episode: str | None = None) -> list[str]:
    """The box classes (``annotations`` attribute ``class_names``) of the file's first annotated episode."""
    from surgkit.data.surgfile import SurgFile

    with SurgFile(path) as f:
        for e in ([episode] if episode else f.episode_ids()):
            a = f.annotations(e)
            if a is not None and a.boxes_xyxy_px is not None:
                return [str(c) for c in a.class_names]
    raise SurgkitError("no episode with box annotations", path=path, field="annotations")


@dataclass
class AugmentConfig:
    """``transforms.v2`` augmentation of training images.

    :param hflip: probability of a left-right flip.
    :param vflip: probability of an up-down flip (a camera looking straight down has no "up").
    :param color: strength of the colour jitter (brightness, contrast, saturation; 0: none).
    :param hue: hue jitter (0..0.5; the costliest jitter, about 3 ms per 128 px image).
    :param crop_p: probability of torchvision's SSD-style ``RandomIoUCrop`` (a random crop that
        keeps boxes overlapping it), for scale variety.
    :param zoom_out_p: probability of ``RandomZoomOut`` (the image on a larger canvas, up to 2x).
    :param resize_max: first resize each image so that its longer side is this many px (0: keep),
        so that large photos are not jittered at full size only to be shrunk to 128 px by the model.
    """

    hflip: float = 0.5
    vflip: float = 0.5
    color: float = 0.2
    hue: float = 0.0
    crop_p: float = 0.0
    zoom_out_p: float = 0.0
    resize_max: int = 0


class Augment:
    """Callable ``(image, target) -> (float image, target)`` for :class:`ImageDataset`.

    :param cfg: what to apply; None: nothing but the conversion to float.
    :param depth: the dataset serves ``target["depth"]``, to be appended as the 4th channel.
    """

    def __init__(self, cfg: AugmentConfig | None, depth: bool):
        from torchvision.transforms import v2

        self.depth = depth
        geo: list[Any] = []
        photo: list[Any] = []
        if cfg is not None:
            if cfg.resize_max > 0:
                geo.append(v2.Resize(size=None, max_size=cfg.resize_max, antialias=True))
            if cfg.zoom_out_p > 0:
                geo.append(v2.RandomApply([v2.RandomZoomOut(fill=0, side_range=(1.0, 2.0))], p=cfg.zoom_out_p))
            if cfg.crop_p > 0:
                geo.append(v2.RandomApply([v2.RandomIoUCrop()], p=cfg.crop_p))
            if cfg.hflip > 0:
                geo.append(v2.RandomHorizontalFlip(cfg.hflip))
            if cfg.vflip > 0:
                geo.append(v2.RandomVerticalFlip(cfg.vflip))
            if cfg.color > 0 or cfg.hue > 0:
                photo.append(v2.ColorJitter(brightness=cfg.color, contrast=cfg.color, saturation=cfg.color,
                                            hue=cfg.hue))
        geo.append(v2.SanitizeBoundingBoxes(min_size=2))
        self.geo = v2.Compose(geo)
        self.photo = v2.Compose(photo) if photo else None
        self.to_float = v2.ToDtype(__import__("torch").float32, scale=True)

    def __call__(self, image, target):
        import torch

        img, target = self.geo(image, target)
        if self.photo is not None:
            img = self.photo(img)
        img = self.to_float(img)
        if self.depth:
            img = torch.cat([img, target.pop("depth").as_subclass(torch.Tensor)], 0)
        return img.as_subclass(torch.Tensor), target


def make_dataset(path: str | Path, items: Sequence[tuple[str, int]], *, depth: bool,
                 augment: AugmentConfig | None):
    """An :class:`ImageDataset` over ``items`` serving float images (RGB [0, 1], depth m) and targets."""
    from surgkit.data.image_dataset import ImageDataset

    return ImageDataset(path, items=items, episodes=sorted({e for e, _ in items}),
                        depth="separate" if depth else "none", transforms=Augment(augment, depth))


def channel_stats(path: str | Path, items: Sequence[tuple[str, int]], depth: bool, n: int = 200,
                  seed: int = 0) -> tuple[list[float], list[float]]:
    """Per-channel mean and std over up to ``n`` training images (RGB in [0, 1], depth in m).

    Depth is measured only where there is some (stored 0 means none).
    """
    ds = make_dataset(path, items, depth=depth, augment=None)
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(items), size=min(n, len(items)), replace=False)
    sums = []
    for j in pick:
        img = ds[int(j)][0].numpy()
        sums.append([(c[c > 0] if k == 3 else c.ravel()) for k, c in enumerate(img)])
    chans = [np.concatenate([s[k] for s in sums]) for k in range(len(sums[0]))]
    return [float(c.mean()) for c in chans], [float(max(c.std(), 1e-3)) for c in chans]
