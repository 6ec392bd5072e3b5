"""Pictures for people: the endoscope view and the overview side by side, as mp4 (OpenCV).

Rendering is optional and never feeds the metrics (those come from geometry).  MuJoCo's
offscreen :class:`mujoco.Renderer` runs headless (EGL, or OSMesa, see
:func:`surgkit.sim.mjcf.setup_gl`); the model has ``shadowsize="0"``.
"""
from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

import numpy as np

from surgkit.core.errors import SurgkitError
from surgkit.core.fileio import atomic_path, check_output
from surgkit.sim.loop import CameraSim


def render_views(sim: CameraSim, renderer, segmentation: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(endoscope, overview) images of the current state (RGB uint8, or (H, W, 2) int32 ids)."""
    out = []
    for cam in (sim.scene.camera_id, sim.scene.overview_id):
        renderer.update_scene(sim.data, camera=cam)
        out.append(renderer.render().copy())
    return out[0], out[1]


def make_renderer(sim, width: int, height: int, field: str = "--video"):
    """An offscreen renderer for ``sim.model`` (or a bare ``MjModel``), with a one-line error
    naming ``field`` when this machine has no headless GL."""
    import mujoco

    try:
        # triton (which torch.optim and torchvision load lazily) segfaults when its LLVM is first
        # loaded after Mesa's, so it is loaded before the first GL context of the process
        import torch._dynamo  # noqa: F401
    except ImportError:
        pass
    try:
        return mujoco.Renderer(getattr(sim, "model", sim), height=height, width=width)
    except Exception as e:  # no GL context on this machine
        raise SurgkitError(f"cannot render headless with MUJOCO_GL={os.environ.get('MUJOCO_GL')} "
                           f"({e.__class__.__name__}: {e}); try MUJOCO_GL=osmesa", field=field) from None


def _label(img: np.ndarray, text: str) -> None:
    import cv2

    cv2.putText(img, text, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)


class VideoRecorder:
    """Call :meth:`tick` after every loop tick; writes every ``stride``-th tick.

    :param path: output ``.mp4`` (written to a temporary ``.mp4`` next to it, renamed at close).
    :param width, height: size of each of the two views (the video is ``2*width`` wide).
    :param fps: video frame rate; ticks are decimated to it from the loop rate.
    :param still: optional PNG of the endoscope view at ``still_tick`` (default: the middle tick).
    """

    def __init__(self, sim: CameraSim, path: str | Path, *, width: int = 320, height: int = 240, fps: float = 25.0,
                 n_ticks: int | None = None, title: str = "", still: str | Path | None = None,
                 still_tick: int | None = None, force: bool = False):
        import cv2

        self.sim = sim
        self.path = check_output(path, force)
        if self.path.suffix.lower() != ".mp4":
            raise SurgkitError("video output must end in .mp4", path=self.path, field="--video")
        self.still = check_output(still, force) if still is not None else None
        self.stride = max(1, int(round(sim.cfg.control_rate_hz / fps)))
        self.fps = sim.cfg.control_rate_hz / self.stride
        self.title = title
        self.still_tick = still_tick if still_tick is not None else (n_ticks // 2 if n_ticks else 0)
        self.renderer = make_renderer(sim, width, height)
        fd, tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=".mp4", dir=self.path.parent)
        os.close(fd)
        self._tmp = Path(tmp)
        self.writer = cv2.VideoWriter(str(self._tmp), cv2.VideoWriter_fourcc(*"mp4v"), self.fps, (2 * width, height))
        if not self.writer.isOpened():
            self._cleanup()
            raise SurgkitError("OpenCV cannot open an mp4 writer (mp4v)", path=self.path, field="--video")
        self.frames = 0
        self.render_s = 0.0

    def tick(self, i: int) -> None:
        import time

        import cv2

        want_still = self.still is not None and i == self.still_tick
        if i % self.stride and not want_still:
            return
        t0 = time.perf_counter()
        cam, over = render_views(self.sim, self.renderer)
        if want_still:
            _, png = cv2.imencode(".png", cv2.cvtColor(cam, cv2.COLOR_RGB2BGR))
            with atomic_path(self.still, force=True) as tmp:
                Path(tmp).write_bytes(png.tobytes())
        if i % self.stride == 0:
            _label(cam, f"endoscope {self.title} t={i / self.sim.cfg.control_rate_hz:5.2f}s")
            _label(over, "overview")
            frame = np.ascontiguousarray(np.concatenate([cam, over], axis=1)[:, :, ::-1])
            self.writer.write(frame)
            self.frames += 1
        self.render_s += time.perf_counter() - t0

    def _cleanup(self) -> None:
        with contextlib.suppress(FileNotFoundError):
            self._tmp.unlink()

    def close(self, ok: bool = True) -> None:
        self.writer.release()
        self.renderer.close()
        if ok and self.frames:
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(self._tmp, 0o666 & ~umask)  # mkstemp made it private; give it the usual mode
            os.replace(self._tmp, self.path)
        else:
            self._cleanup()

    def __enter__(self) -> "VideoRecorder":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(ok=exc_type is None)
