"""Seed 004's detector: torchvision's ``FasterRCNN`` over a small backbone sized for 128 px.

The RPN, the RoI heads, the box coder and the NMS are torchvision's own; only the backbone is
written here. The paper's network takes 128x128 RGB images (seed 004 §2), so the model keeps
them at that size (``min_size = max_size = 128``; torchvision's default would upscale them to
800 px) and sizes everything for it:

* backbone: a residual ConvNet with BatchNorm (stem at stride 2, stages at strides 4, 8, 16),
  followed by torchvision's ``FeaturePyramidNetwork`` over the stride 8 and 16 maps (16x16 and
  8x8 cells at 128 px). Deeper levels would be 4x4 cells, coarser than the smallest object
  (30 px, the paper's limit).
* anchors: sqrt-areas 32, 45 px on stride 8 and 64, 90 px on stride 16, aspect ratios 1:2, 1:1
  and 2:1, covering the 30-90 px boxes of ``synth conveyor``.
* RoI head: ``MultiScaleRoIAlign`` 7x7 and torchvision's ``TwoMLPHead``, narrower than stock.

Input: float images, RGB in [0, 1], plus depth in metres as an optional 4th channel
(``in_channels = 4``). ``image_mean`` / ``image_std`` normalise every channel inside the model
(torchvision's ``GeneralizedRCNNTransform``), so a checkpoint carries its normalisation.
"""
from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import nn

IMAGENET_MEAN = [0.485, 0.456, 0.406]
IMAGENET_STD = [0.229, 0.224, 0.225]


@dataclass
class Config:
    """Architecture of the detector.

    :param num_classes: object classes, without the background (torchvision adds label 0).
    :param class_names: the classes' names, in label order (label = index + 1).
    :param in_channels: 3 (RGB) or 4 (RGB and depth in metres).
    :param widths: channels of the stem and the stages at strides 4, 8 and 16.
    :param blocks: residual blocks of the stages at strides 4, 8 and 16.
    :param fpn_channels: channels of the feature pyramid (and of the RPN head).
    :param anchor_sizes: anchor sqrt-areas in px, one list per pyramid level (stride 8, 16).
    :param aspect_ratios: anchor height/width ratios, the same at every level.
    :param representation: width of the RoI head's two fully connected layers.
    :param roi_sampling: RoIAlign samples per bin side (torchvision's ``sampling_ratio``); its
        backward pass on the CPU costs in proportion to the square of this.
    :param min_size: torchvision's resize target for the shorter side (px).
    :param max_size: cap on the longer side (px); equal to ``min_size`` keeps 128 px images as they are.
    :param image_mean: per-channel mean subtracted inside the model (RGB in [0, 1], depth in m).
    :param image_std: per-channel std divided inside the model.
    :param rpn_pre_nms_train: proposals kept per level before the RPN's NMS, training.
    :param rpn_post_nms_train: proposals after the RPN's NMS, training.
    :param rpn_pre_nms_test: as above, inference.
    :param rpn_post_nms_test: as above, inference.
    :param rpn_batch: anchors sampled per image for the RPN loss.
    :param roi_batch: proposals sampled per image for the RoI head's loss.
    :param roi_positive_fraction: at most this share of them overlap an object (torchvision's
        ``box_positive_fraction``; its default 0.25 leaves a 2-6 object image with mostly background).
    :param score_thresh: detections scoring below this are dropped (mAP wants a low value).
    :param detections_per_img: most detections per image (COCO scores at most 100).
    """

    num_classes: int = 3
    class_names: list[str] = field(default_factory=lambda: ["transformer", "sensor", "wheel"])
    in_channels: int = 3
    widths: list[int] = field(default_factory=lambda: [16, 32, 64, 128])
    blocks: list[int] = field(default_factory=lambda: [1, 1, 1])
    fpn_channels: int = 64
    anchor_sizes: list[list[int]] = field(default_factory=lambda: [[32, 45], [64, 90]])
    aspect_ratios: list[float] = field(default_factory=lambda: [0.5, 1.0, 2.0])
    representation: int = 128
    roi_sampling: int = 2
    min_size: int = 128
    max_size: int = 128
    image_mean: list[float] = field(default_factory=lambda: list(IMAGENET_MEAN))
    image_std: list[float] = field(default_factory=lambda: list(IMAGENET_STD))
    rpn_pre_nms_train: int = 300
    rpn_post_nms_train: int = 100
    rpn_pre_nms_test: int = 300
    rpn_post_nms_test: int = 50
    rpn_batch: int = 64
    roi_batch: int = 32
    roi_positive_fraction: float = 0.25
    score_thresh: float = 0.01
    detections_per_img: int = 50

    def __post_init__(self) -> None:
        if self.in_channels not in (3, 4):
            raise ValueError(f"in_channels must be 3 or 4, got {self.in_channels}")
        if len(self.image_mean) != self.in_channels or len(self.image_std) != self.in_channels:
            raise ValueError(f"image_mean and image_std need {self.in_channels} values (one per channel)")
        if len(self.widths) != 4 or len(self.blocks) != 3:
            raise ValueError("widths needs 4 values (stem, strides 4, 8, 16) and blocks 3")
        if len(self.anchor_sizes) != 2:
            raise ValueError("anchor_sizes needs one list per pyramid level (strides 8 and 16)")
        if not 0.0 < self.roi_positive_fraction <= 1.0:
            raise ValueError(f"roi_positive_fraction must be in (0, 1], got {self.roi_positive_fraction}")
        if len(self.class_names) != self.num_classes:
            raise ValueError(f"class_names has {len(self.class_names)} names for {self.num_classes} classes")


def _conv_bn(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class _Residual(nn.Module):
    """Two 3x3 convolutions with an identity shortcut (ResNet's basic block)."""

    def __init__(self, c: int):
        super().__init__()
        self.a = _conv_bn(c, c)
        self.b = nn.Sequential(nn.Conv2d(c, c, 3, 1, 1, bias=False), nn.BatchNorm2d(c))
        self.act = nn.ReLU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(x + self.b(self.a(x)))


class Backbone(nn.Module):
    """Residual ConvNet + FPN: ``{"0": stride 8, "1": stride 16}`` maps of ``out_channels`` each."""

    def __init__(self, cfg: Config):
        super().__init__()
        from torchvision.ops import FeaturePyramidNetwork

        w, nb = cfg.widths, cfg.blocks
        self.stem = nn.Sequential(_conv_bn(cfg.in_channels, w[0], 2), _conv_bn(w[0], w[0]))
        self.stages = nn.ModuleList()
        for i in range(3):
            self.stages.append(nn.Sequential(_conv_bn(w[i], w[i + 1], 2), *[_Residual(w[i + 1]) for _ in range(nb[i])]))
        self.fpn = FeaturePyramidNetwork([w[2], w[3]], cfg.fpn_channels)
        self.out_channels = cfg.fpn_channels

    def forward(self, x: torch.Tensor) -> "OrderedDict[str, torch.Tensor]":
        x = self.stages[0](self.stem(x))
        c8 = self.stages[1](x)
        c16 = self.stages[2](c8)
        return self.fpn(OrderedDict([("0", c8), ("1", c16)]))


def Model(cfg: Config) -> nn.Module:
    """torchvision's ``FasterRCNN`` with :class:`Backbone`, anchors and heads sized for ``cfg``."""
    from torchvision.models.detection import FasterRCNN
    from torchvision.models.detection.anchor_utils import AnchorGenerator
    from torchvision.models.detection.faster_rcnn import FastRCNNPredictor, TwoMLPHead
    from torchvision.ops import MultiScaleRoIAlign

    backbone = Backbone(cfg)
    anchors = AnchorGenerator(sizes=tuple(tuple(s) for s in cfg.anchor_sizes),
                              aspect_ratios=(tuple(cfg.aspect_ratios),) * len(cfg.anchor_sizes))
    pool = MultiScaleRoIAlign(featmap_names=["0", "1"], output_size=7, sampling_ratio=cfg.roi_sampling)
    head = TwoMLPHead(cfg.fpn_channels * 7 * 7, cfg.representation)
    model = FasterRCNN(
        backbone, num_classes=None, min_size=cfg.min_size, max_size=cfg.max_size,
        image_mean=list(cfg.image_mean), image_std=list(cfg.image_std), rpn_anchor_generator=anchors,
        box_roi_pool=pool, box_head=head, box_predictor=FastRCNNPredictor(cfg.representation, cfg.num_classes + 1),
        rpn_pre_nms_top_n_train=cfg.rpn_pre_nms_train, rpn_post_nms_top_n_train=cfg.rpn_post_nms_train,
        rpn_pre_nms_top_n_test=cfg.rpn_pre_nms_test, rpn_post_nms_top_n_test=cfg.rpn_post_nms_test,
        rpn_batch_size_per_image=cfg.rpn_batch, box_batch_size_per_image=cfg.roi_batch,
        box_positive_fraction=cfg.roi_positive_fraction,
        box_score_thresh=cfg.score_thresh, box_detections_per_img=cfg.detections_per_img)
    return model


def predict_boxes(payload: dict, **kwargs: Any) -> dict:
    """COCO results of a detector checkpoint on a file's images (the hook ``eval --metric map`` calls).

    :param payload: the loaded checkpoint.
    :param kwargs: see :func:`surgkit.systems.detection.predict.predict_boxes`.
    """
    from surgkit.systems.detection.predict import predict_boxes as run

    return run(payload, **kwargs)
