"""Seed 002's HNNet (§2.1, Fig. 3-4), sized for the CPU, and the whole-image multi-stage baseline.

``arch = "hnnet"``: two ensembles.

* **Region proposal** (:class:`RegionNet`, §2.1.1): the image compressed to 48 x 72 goes through a
  single hourglass (three stride-2 levels down to 6 x 9, back up with skip additions) whose top is
  the feature map F (48 x 72 x ``feat_channels``; the paper's has 128 channels). F is pooled onto
  the 12 x 12 grid and passed through a sequence of shift blocks (Fig. 4: channel groups rolled one
  cell left, right, up or down, then a 1 x 1 convolution; the shift of Wu et al. gives a spatial
  receptive field at no multiply cost), then a 1 x 1 convolution to one logit per cell: the
  one-hot ROI H_ROI is its argmax.
* **Keypoint detection** (:class:`KeypointNet`, §2.1.2): the full-resolution crop around the ROI
  (``crop_cells`` x ``crop_cells`` cells) is up-sampled by ``upsample`` (the paper's 2x) and goes
  through a small VGG-style backbone (five 3 x 3 convolutions with BatchNorm, two of stride 2:
  in place of VGG19, too slow for one CPU core); F, cropped around the ROI with the larger span
  ``feat_cells``, is resized to the backbone's output and concatenated there (the paper feeds the
  two "at different layers"). ``stages`` multi-stage blocks follow (3, 4 or 6: HNNet^MS3/4/6),
  each taking the features and the previous stage's heatmap; every stage's heatmap is
  supervised (eq. 1 targets, eq. 2 loss).

``arch = "whole"``: the baseline of Table 4 ("multi-stage net"): the same backbone and stages on
the whole image at its stored size, with no region stage and no F.

Heatmap strides in stored-image pixels (eq. 3's k): ``4 / upsample`` for the crop, 4 for the whole
image. Inputs are RGB in [0, 1], normalised inside the model by ``image_mean`` / ``image_std``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import torch
from torch import nn
from torch.nn import functional as F


@dataclass
class Config:
    """Architecture of HNNet or of the whole-image baseline.

    :param arch: ``hnnet`` (region proposal + keypoints on the crop) or ``whole`` (the baseline).
    :param image_hw: stored image size (H, W); both must be multiples of ``grid``.
    :param region_hw: the region stage's compressed input (the paper: 48 x 72).
    :param grid: ROI grid cells per side (the paper: 12).
    :param region_width: channels of the hourglass's first level (x1, x2, x3 deeper down).
    :param feat_channels: channels of the feature map F.
    :param shift_blocks: shift blocks on the 12 x 12 grid.
    :param crop_cells: the image crop I_R spans this many cells per side around the ROI.
    :param feat_cells: F_R spans this many cells per side (a larger span than I_R).
    :param upsample: I_R is up-sampled by this before the backbone (the paper: 2).
    :param backbone: channels of the backbone's five convolutions.
    :param width: channels of the multi-stage blocks.
    :param stages: multi-stage blocks (3, 4 or 6 in the paper).
    :param sigma_px: eq. 1's sigma in stored-image pixels.
    :param image_mean, image_std: RGB normalisation inside the model.
    """

    arch: Literal["hnnet", "whole"] = "hnnet"
    image_hw: list[int] = field(default_factory=lambda: [144, 216])
    region_hw: list[int] = field(default_factory=lambda: [48, 72])
    grid: int = 12
    region_width: int = 16
    feat_channels: int = 16
    shift_blocks: int = 3
    crop_cells: int = 3
    feat_cells: int = 5
    upsample: int = 2
    backbone: list[int] = field(default_factory=lambda: [16, 24, 32, 48, 48])
    width: int = 32
    stages: int = 4
    sigma_px: float = 2.0
    image_mean: list[float] = field(default_factory=lambda: [0.5, 0.5, 0.5])
    image_std: list[float] = field(default_factory=lambda: [0.25, 0.25, 0.25])

    def __post_init__(self) -> None:
        if self.arch not in ("hnnet", "whole"):
            raise ValueError(f"arch must be 'hnnet' or 'whole', got {self.arch!r}")
        h, w = self.image_hw
        if h % self.grid or w % self.grid:
            raise ValueError(f"image_hw {self.image_hw} is not a multiple of the {self.grid}-cell grid")
        if self.stages < 1:
            raise ValueError("stages must be >= 1")

    @property
    def k(self) -> float:
        """Heatmap stride in stored-image pixels (eq. 3's k)."""
        return 4.0 / self.upsample if self.arch == "hnnet" else 4.0

    def crop_hw(self) -> tuple[int, int]:
        h, w = self.image_hw
        return self.crop_cells * h // self.grid, self.crop_cells * w // self.grid

    def heat_hw(self) -> tuple[int, int]:
        """Heatmap size: the crop's (hnnet) or the image's (whole) divided by k."""
        h, w = self.crop_hw() if self.arch == "hnnet" else tuple(self.image_hw)
        return int(round(h / self.k)), int(round(w / self.k))


def _cbr(cin: int, cout: int, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, padding=dilation, dilation=dilation, bias=False),
                         nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class Shift(nn.Module):
    """Fig. 4's shift: five channel groups rolled by one cell (none, left, right, up, down), then a
    1 x 1 convolution (+ BN, ReLU) mixing them."""

    def __init__(self, c: int):
        super().__init__()
        self.mix = nn.Sequential(nn.Conv2d(c, c, 1, bias=False), nn.BatchNorm2d(c), nn.ReLU(inplace=True))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        g = torch.tensor_split(x, 5, dim=1)  # five groups whatever the channel count
        moved = [g[0], torch.roll(g[1], -1, 3), torch.roll(g[2], 1, 3), torch.roll(g[3], -1, 2), torch.roll(g[4], 1, 2)]
        return x + self.mix(torch.cat(moved, 1))


class RegionNet(nn.Module):
    """Hourglass on the compressed image -> (ROI logits (B, grid, grid), F (B, feat_channels, 48, 72))."""

    def __init__(self, cfg: Config):
        super().__init__()
        c, fc = cfg.region_width, cfg.feat_channels
        self.grid = cfg.grid
        self.d0 = nn.Sequential(_cbr(3, c), _cbr(c, c))
        self.d1 = nn.Sequential(_cbr(c, 2 * c, 2), _cbr(2 * c, 2 * c))
        self.d2 = nn.Sequential(_cbr(2 * c, 3 * c, 2), _cbr(3 * c, 3 * c))
        self.d3 = nn.Sequential(_cbr(3 * c, 4 * c, 2), _cbr(4 * c, 4 * c))
        self.lat = nn.ModuleList([nn.Conv2d(ci, fc, 1) for ci in (c, 2 * c, 3 * c, 4 * c)])
        self.smooth = nn.ModuleList([_cbr(fc, fc) for _ in range(3)])
        self.shift = nn.Sequential(*[Shift(fc) for _ in range(cfg.shift_blocks)])
        self.head = nn.Conv2d(fc, 1, 1)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x0 = self.d0(x)
        x1 = self.d1(x0)
        x2 = self.d2(x1)
        x3 = self.d3(x2)
        u = self.lat[3](x3)
        for lvl, skip in ((2, x2), (1, x1), (0, x0)):
            u = F.interpolate(u, size=skip.shape[-2:], mode="nearest") + self.lat[lvl](skip)
            u = self.smooth[lvl](u)
        g = F.adaptive_avg_pool2d(u, (self.grid, self.grid))
        return self.head(self.shift(g))[:, 0], u


class KeypointNet(nn.Module):
    """Backbone, optional F_R concatenated at its output, then ``stages`` heatmap stages."""

    def __init__(self, cfg: Config, feat_in: int):
        super().__init__()
        b = list(cfg.backbone)
        self.backbone = nn.Sequential(_cbr(3, b[0]), _cbr(b[0], b[1], 2), _cbr(b[1], b[2]), _cbr(b[2], b[3], 2),
                                      _cbr(b[3], b[4]))
        w = cfg.width
        self.fuse = _cbr(b[4] + feat_in, w)
        self.first = nn.Sequential(_cbr(w, w), _cbr(w, w, dilation=2), nn.Conv2d(w, 1, 1))
        self.later = nn.ModuleList([nn.Sequential(_cbr(w + 1, w), _cbr(w, w, dilation=2), _cbr(w, w, dilation=4),
                                                  nn.Conv2d(w, 1, 1)) for _ in range(cfg.stages - 1)])

    def forward(self, x: torch.Tensor, feat: torch.Tensor | None = None) -> torch.Tensor:
        """-> (stages, B, H_h, W_h) heatmaps, every stage's (each is supervised)."""
        f = self.backbone(x)
        if feat is not None:
            f = torch.cat([f, F.interpolate(feat, size=f.shape[-2:], mode="bilinear", align_corners=False)], 1)
        f = self.fuse(f)
        h = self.first(f)
        out = [h]
        for stage in self.later:
            h = stage(torch.cat([f, h], 1))
            out.append(h)
        return torch.stack([o[:, 0] for o in out], 0)


class HNNet(nn.Module):
    """The two ensembles (``region`` is None for the whole-image baseline)."""

    def __init__(self, cfg: Config):
        super().__init__()
        self.cfg = cfg
        self.register_buffer("mean", torch.tensor(cfg.image_mean, dtype=torch.float32).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor(cfg.image_std, dtype=torch.float32).view(1, 3, 1, 1))
        self.region = RegionNet(cfg) if cfg.arch == "hnnet" else None
        self.keypoint = KeypointNet(cfg, cfg.feat_channels if cfg.arch == "hnnet" else 0)

    def normalise(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std

    def compress(self, x: torch.Tensor) -> torch.Tensor:
        """I_l: the image averaged down to ``region_hw`` (area interpolation)."""
        return F.interpolate(x, size=tuple(self.cfg.region_hw), mode="area")

    def forward(self, x: torch.Tensor) -> Any:  # the stages are called one by one (predict, train)
        raise NotImplementedError("call .region / .keypoint (see surgkit.systems.cricothyrotomy.predict)")


def Model(cfg: Config) -> nn.Module:
    return HNNet(cfg)


def predict_keypoints(payload: dict, **kwargs: Any) -> dict:
    """``eval --metric pd --checkpoint`` hook: see :func:`surgkit.systems.cricothyrotomy.predict.predict_keypoints`."""
    from surgkit.systems.cricothyrotomy.predict import predict_keypoints as run

    return run(payload, **kwargs)
