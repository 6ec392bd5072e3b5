"""What the closed loop sees with: a detector takes one RGB-D view and returns class boxes.

* :class:`CheckpointDetector`: a trained ``detector`` checkpoint (torchvision's Faster R-CNN,
  :mod:`surgkit.systems.detection.models.detector`), loaded through
  :func:`surgkit.systems.detection.predict.load_detector`, fed the render exactly as training
  fed the stored images (RGB scaled to [0, 1], depth in metres as a 4th channel when the model
  takes one), its detections kept at score >= 0.9 (the paper's filter, §4, Fig. 9b);
* :class:`OracleDetector`: the ground-truth boxes of the visible part of every class object,
  from the segmentation render (what ``synth conveyor`` annotates), with score 1.  It is a
  reference for the rest of the loop and for tests, never what ``sim conveyor`` reports as the
  detector unless asked for by ``--checkpoint oracle``.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from surgkit.core.errors import SurgkitError
from surgkit.systems.detection import objects as obj

SCORE_MIN = 0.9  # seed 004 §4: detections under 90 % are dropped
ORACLE = "oracle"


@dataclass
class View:
    """One look of the arm camera: what the robot has (images, K, the joints it was taken at).

    :param rgb: (H, W, 3) uint8; :param depth_m: (H, W) float32 depth along the optical axis.
    :param geometry: the camera's K (and its pose in ``scara_base``).
    :param q: the arm's joints when the view was taken.
    :param camera: the :class:`surgkit.systems.detection.camera.SceneCamera`; only the oracle
        reads the truth (segmentation) through it.
    """

    rgb: np.ndarray
    depth_m: np.ndarray
    geometry: Any
    q: np.ndarray
    camera: Any = None


@dataclass
class Detection:
    """One box: ``box_xyxy`` pixel edges (COCO), ``label`` an index into ``objects.CLASSES``, ``score``."""

    box_xyxy: np.ndarray
    label: int
    score: float

    @property
    def class_name(self) -> str:
        return obj.CLASSES[self.label]


class Detector(Protocol):
    name: str

    def __call__(self, view: View) -> list[Detection]: ...


class OracleDetector:
    """Ground-truth boxes of the class objects seen (visible part), from the segmentation render.

    :param min_side_px: boxes smaller than this on either side are not reported (an object mostly
        out of the image or hidden).
    """

    name = ORACLE

    def __init__(self, min_side_px: float = 12.0):
        self.min_side_px = float(min_side_px)

    def __call__(self, view: View) -> list[Detection]:
        if view.camera is None:
            raise SurgkitError("the oracle detector needs the scene's camera", field="detector")
        out = []
        for b in view.camera.boxes(classes_only=True):
            if min(b.size_px) >= self.min_side_px:
                out.append(Detection(np.asarray(b.xyxy_px, float), int(b.class_id), 1.0))
        return out


class CheckpointDetector:
    """A trained ``detector`` checkpoint run on the live render.

    :param path: the run directory or its ``model.pt``.
    :param device: ``cpu`` or ``cuda``.
    :param score_min: detections below this score are dropped.
    :raises SurgkitError: not a checkpoint, a checkpoint of another model, or other classes.
    """

    def __init__(self, path: str | Path, device: str = "cpu", score_min: float = SCORE_MIN):
        import torch

        from surgkit.core.device import resolve_device
        from surgkit.models import checkpoint as ckpt
        from surgkit.systems.detection.predict import MODEL, load_detector

        payload = ckpt.load(path, expect_model=MODEL)
        self.device = resolve_device(str(device))
        if self.device.type == "cpu":
            torch.set_num_threads(1)  # one image at a time: more threads buy little and the machine is shared
        self.cfg, self.model, self.depth = load_detector(payload, self.device)
        if list(self.cfg.class_names) != list(obj.CLASSES):
            raise SurgkitError(f"the model detects {list(self.cfg.class_names)}, the conveyor's classes are "
                               f"{list(obj.CLASSES)}", path=payload.get("path"), field="class_names")
        self.model.eval()
        self.score_min = float(score_min)
        self.name = str(payload.get("path"))
        self._torch = torch

    def __call__(self, view: View) -> list[Detection]:
        torch = self._torch
        img = torch.from_numpy(np.ascontiguousarray(view.rgb)).permute(2, 0, 1).float() / 255.0
        if self.depth:
            img = torch.cat([img, torch.from_numpy(np.asarray(view.depth_m, np.float32))[None]], 0)
        with torch.no_grad():
            p = self.model([img.to(self.device)])[0]
        boxes = p["boxes"].cpu().numpy().astype(float)
        labels, scores = p["labels"].cpu().numpy(), p["scores"].cpu().numpy()
        # label 0 is torchvision's background; class k is label k + 1
        return [Detection(b, int(lab) - 1, float(s)) for b, lab, s in zip(boxes, labels, scores)
                if s >= self.score_min and 1 <= lab <= len(obj.CLASSES)]


def make_detector(checkpoint: str | Path, device: str = "cpu") -> Detector:
    """``oracle`` (ground truth, for reference) or a ``detector`` checkpoint."""
    if str(checkpoint) == ORACLE:
        return OracleDetector()
    return CheckpointDetector(checkpoint, device=device)
