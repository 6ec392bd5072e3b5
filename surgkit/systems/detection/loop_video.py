"""Pictures of the closed loop for people: an mp4 (arm camera | overview) and a still.

Rendering never feeds the loop's decisions or metrics.  Frames are taken every ``stride`` physics
steps (``fps`` frames per simulated second) through :class:`surgkit.systems.detection.pick.Arm`'s
``on_step`` hook and written with OpenCV's mp4v writer to a temporary file renamed at close.
"""
from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

import numpy as np

from surgkit.core.errors import SurgkitError
from surgkit.core.fileio import atomic_path, check_output
from surgkit.systems.detection import objects as obj

BOX_COLOURS = ((230, 120, 40), (60, 150, 240), (90, 210, 90))  # RGB per class


def draw_detections(rgb: np.ndarray, dets, scale: int) -> np.ndarray:
    """``rgb`` upscaled ``scale`` times (nearest) with each detection's box, class and score."""
    import cv2

    img = np.ascontiguousarray(np.repeat(np.repeat(rgb, scale, 0), scale, 1))
    for d in dets:
        x0, y0, x1, y1 = (int(round(v * scale)) for v in d.box_xyxy)
        c = BOX_COLOURS[d.label % len(BOX_COLOURS)]
        cv2.rectangle(img, (x0, y0), (x1 - 1, y1 - 1), c, 2)
        cv2.putText(img, f"{obj.CLASSES[d.label]} {d.score:.2f}", (x0 + 3, max(12, y0 - 4)),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.4, c, 1, cv2.LINE_AA)
    return img


def _label(img: np.ndarray, text: str) -> None:
    import cv2

    cv2.putText(img, text, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)


class LoopVideo:
    """mp4 of the loop: the arm camera (upscaled to ``height``) beside the overview camera.

    :param camera: the :class:`SceneCamera` of the scene.
    :param path: output ``.mp4``; :param fps: frames per simulated second.
    """

    def __init__(self, camera, path: str | Path, *, fps: float = 20.0, width: int = 320, height: int = 240,
                 title: str = "", force: bool = False):
        import cv2

        self.camera = camera
        self.path = check_output(path, force)
        if self.path.suffix.lower() != ".mp4":
            raise SurgkitError("video output must end in .mp4", path=self.path, field="--video")
        dt = camera.scene.model.opt.timestep
        self.stride = max(1, int(round(1.0 / (fps * dt))))
        self.size = (width, height)
        self.title = title
        self.caption = ""
        self.n_steps = 0
        self.frames = 0
        fd, tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=".mp4", dir=self.path.parent)
        os.close(fd)
        self._tmp = Path(tmp)
        self.writer = cv2.VideoWriter(str(self._tmp), cv2.VideoWriter_fourcc(*"mp4v"), 1.0 / (self.stride * dt),
                                      (height + width, height))
        if not self.writer.isOpened():
            self._cleanup()
            raise SurgkitError("OpenCV cannot open an mp4 writer (mp4v)", path=self.path, field="--video")

    def tick(self) -> None:
        """Called after every physics step; renders and writes every ``stride``-th."""
        import cv2

        self.n_steps += 1
        if self.n_steps % self.stride:
            return
        sc = self.camera.scene  # no mj_forward here: the video must not change the run (1 step of lag)
        w, h = self.size
        cam = cv2.resize(self.camera.rgb(), (h, h), interpolation=cv2.INTER_NEAREST)
        over = self.camera.overview(w, h)
        _label(cam, f"arm camera t={sc.time_s:6.2f}s")
        _label(over, f"{self.title} {self.caption}")
        self.writer.write(np.ascontiguousarray(np.concatenate([cam, over], 1)[:, :, ::-1]))
        self.frames += 1

    def _cleanup(self) -> None:
        with contextlib.suppress(FileNotFoundError):
            self._tmp.unlink()

    def close(self, ok: bool = True) -> None:
        self.writer.release()
        if ok and self.frames:
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(self._tmp, 0o666 & ~umask)  # mkstemp made it private
            os.replace(self._tmp, self.path)
        else:
            self._cleanup()


def write_still(camera, path: str | Path, view_rgb: np.ndarray, dets, title: str, force: bool = False) -> str:
    """PNG: the arm camera's view with its detections (x4) beside the overview (640 x 512)."""
    import cv2

    cam = draw_detections(view_rgb, dets, 4)
    over = camera.overview(640, cam.shape[0])
    _label(over, title)
    img = np.concatenate([cam, over], 1)
    ok, png = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    if not ok:
        raise SurgkitError("cannot encode the still as PNG", path=path, field="--still")
    with atomic_path(path, force=force) as tmp:
        Path(tmp).write_bytes(png.tobytes())
    return str(path)
