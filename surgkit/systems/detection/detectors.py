"""What the closed loop sees with: a detector takes one RGB-D view and returns class boxes.

* :class:`CheckpointDetector`: a trained ``detector`` checkpoint (torchvision's Faster R-CNN,
  :mod:`surgkit.systems.detection.models.detector`) run by
  :class:`surgkit.systems.detection.predict.Detector` on the render as training fed the stored
  images (RGB scaled to [0, 1], depth in metres as a 4th channel when the model takes one), its
  detections kept at score >= 0.9 (the paper's filter, §4, Fig. 9b);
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
    """A trained ``detector`` checkpoint run on the live render, through
    :class:`surgkit.systems.detection.predict.Detector` (one torch thread on the CPU).

    :param path: the run directory or its ``model.pt``.
    :param device: ``cpu`` or ``cuda``.
    :param score_min: detections below this score are dropped.
    :raises SurgkitError: not a checkpoint, a checkpoint of another model, or other classes.
    """

    def __init__(self, path: str | Path, device: str = "cpu", score_min: float = SCORE_MIN):
        from surgkit.systems.detection.predict import Detector as Predictor

        self.predictor = Predictor(path, device=device, threads=1)
        if self.predictor.class_names != list(obj.CLASSES):
            raise SurgkitError(f"the model detects {self.predictor.class_names}, the conveyor's classes are "
                               f"{list(obj.CLASSES)}", path=self.predictor.path, field="class_names")
        self.depth = bool(self.predictor.depth)
        self.score_min = float(score_min)
        self.name = str(self.predictor.path)

    def __call__(self, view: View) -> list[Detection]:
        p = self.predictor(view.rgb, view.depth_m if self.depth else None)
        return [Detection(np.asarray(b, float), int(lab), float(sc))
                for b, lab, sc in zip(p["boxes"], p["labels"], p["scores"])
                if sc >= self.score_min and 0 <= lab < len(obj.CLASSES)]


def make_detector(checkpoint: str | Path, device: str = "cpu", score_min: float = SCORE_MIN) -> Detector:
    """``oracle`` (ground truth, for reference) or a ``detector`` checkpoint."""
    if str(checkpoint) == ORACLE:
        return OracleDetector()
    return CheckpointDetector(checkpoint, device=device, score_min=score_min)
