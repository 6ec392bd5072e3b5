"""``surgkit data preview``: look at an episode (video or a synthetic view) with an overlay.

The overlay shows the time, the video frame and the kinematics row it maps to,
the current value of every label stream, a gesture timeline with a cursor, and a
small top-down plot of the tool tips (``psm1_tip_m`` red, ``psm2_tip_m`` blue) and
the endoscope (``ecm_tip_m`` green) with a trail of the last two seconds.  When the
episode has no video, the main view is a large top-down plot with a side view as
the inset.  Everything is drawn with OpenCV (fast enough to render every frame).
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from surgkit.core.errors import SurgkitError
from surgkit.core.fileio import atomic_path, check_output
from surgkit.data.format import SurgFile, json_attr

TIP_STREAMS = (("psm1_tip_m", "R", (60, 60, 230)), ("psm2_tip_m", "L", (230, 140, 40)),
               ("ecm_tip_m", "E", (80, 200, 80)))  # name, tag, BGR colour
TRAIL_S = 2.0
MIN_WIDTH = 640
# Distinct BGR colours for label codes (code % len); unlabelled is grey.
PALETTE = [(75, 25, 230), (75, 180, 60), (25, 225, 255), (200, 130, 0), (48, 130, 245), (180, 30, 145),
           (240, 240, 70), (230, 50, 240), (60, 245, 210), (212, 190, 250), (128, 128, 0), (255, 190, 220),
           (40, 110, 170), (200, 250, 255), (0, 0, 128), (195, 255, 170)]
GREY = (110, 110, 110)




from surgkit.data.readers.video import import_cv2  # noqa: E402  (quiet OpenCV import, shared)


@dataclass
class _Plot:
    """Maps two coordinates of the tip streams into a pixel box, with a pre-drawn background."""

    axes: tuple[int, int]
    box: tuple[int, int, int, int]  # x0, y0, w, h in the canvas
    lo: np.ndarray
    scale: float  # px per metre
    pad: tuple[float, float]
    background: np.ndarray  # (h, w, 3) BGR

    def px(self, p: np.ndarray) -> np.ndarray:
        q = (np.asarray(p)[..., list(self.axes)] - self.lo) * self.scale
        x = self.pad[0] + q[..., 0]
        y = self.box[3] - (self.pad[1] + q[..., 1])  # image y grows downwards
        return np.stack([x, y], -1)


def _nice_length(span_m: float) -> float:
    for v in (0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0):
        if v >= span_m:
            return v
    return 10.0


def _make_plot(cv2, tips: dict[str, np.ndarray], axes: tuple[int, int], box: tuple[int, int, int, int],
               title: str) -> _Plot | None:
    pts = [v[:, list(axes)] for v in tips.values()]
    if not pts:
        return None
    allp = np.concatenate(pts)
    allp = allp[np.isfinite(allp).all(1)]
    if len(allp) == 0:
        return None
    lo, hi = allp.min(0), allp.max(0)
    span = np.maximum(hi - lo, 1e-4)
    w, h = box[2], box[3]
    margin = 10.0
    scale = float(min((w - 2 * margin) / span[0], (h - 2 * margin - 14) / span[1]))
    pad = ((w - span[0] * scale) / 2, (h - 14 - span[1] * scale) / 2)
    bg = np.full((h, w, 3), 25, np.uint8)
    cv2.rectangle(bg, (0, 0), (w - 1, h - 1), (90, 90, 90), 1)
    plot = _Plot(axes, box, lo, scale, pad, bg)
    for name, arr in tips.items():
        colour = next(c for n, _, c in TIP_STREAMS if n == name)
        faint = tuple(int(0.35 * c) for c in colour)
        q = plot.px(arr)
        ok = np.isfinite(q).all(1)
        if ok.sum() > 1:
            cv2.polylines(bg, [np.round(q[ok]).astype(np.int32).reshape(-1, 1, 2)], False, faint, 1, cv2.LINE_AA)
    cv2.putText(bg, title, (4, h - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (200, 200, 200), 1, cv2.LINE_AA)
    bar_m = _nice_length(0.25 * float(span.max()))
    bar_px = int(round(bar_m * scale))
    if 4 < bar_px < w - 10:
        cv2.line(bg, (w - 6 - bar_px, h - 8), (w - 6, h - 8), (220, 220, 220), 1)
        label = f"{bar_m * 1000:g} mm" if bar_m < 0.01 else f"{bar_m * 100:g} cm"
        cv2.putText(bg, label, (w - 6 - bar_px, h - 11), cv2.FONT_HERSHEY_SIMPLEX, 0.3, (220, 220, 220), 1,
                    cv2.LINE_AA)
    return plot


def _draw_plot(cv2, canvas: np.ndarray, plot: _Plot, tips: dict[str, np.ndarray], row: int, trail: int) -> None:
    x0, y0, w, h = plot.box
    img = plot.background.copy()
    if row >= 0:
        for name, tag, colour in TIP_STREAMS:
            if name not in tips:
                continue
            q = plot.px(tips[name][max(0, row - trail):row + 1])
            q = q[np.isfinite(q).all(1)]
            if len(q) == 0:
                continue
            q = np.round(q).astype(np.int32)
            if len(q) > 1:
                cv2.polylines(img, [q.reshape(-1, 1, 2)], False, colour, 1, cv2.LINE_AA)
            c = (int(q[-1, 0]), int(q[-1, 1]))
            cv2.circle(img, c, 4, colour, -1, cv2.LINE_AA)
            cv2.putText(img, tag, (c[0] + 5, c[1] - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35, colour, 1, cv2.LINE_AA)
    # blend the panel so the video stays visible behind it
    roi = canvas[y0:y0 + h, x0:x0 + w]
    cv2.addWeighted(img, 0.8, roi, 0.2, 0, dst=roi)


def _timeline(cv2, codes: np.ndarray, width: int, height: int = 8) -> np.ndarray:
    """One pixel column per slice of the episode, coloured by the label code there."""
    n = len(codes)
    cols = np.clip((np.arange(width) * n / width).astype(int), 0, n - 1)
    strip = np.empty((height, width, 3), np.uint8)
    for x, k in enumerate(codes[cols]):
        strip[:, x] = GREY if k < 0 else PALETTE[int(k) % len(PALETTE)]
    return strip


class _Frames:
    """``frames[j]``: frame j of one camera as RGB, read through :meth:`SurgFile.image`."""

    def __init__(self, f: SurgFile, episode: str, camera: str):
        self.f, self.episode, self.camera = f, episode, camera

    def __getitem__(self, j: int) -> np.ndarray:
        return self.f.image(self.episode, self.camera, int(j))


class _Renderer:
    def __init__(self, f: SurgFile, episode: str, camera: str | None):
        self.cv2 = cv2 = import_cv2()
        g = f.group(episode)
        self.episode = episode
        self.t_kin = g["time_s"][()]
        self.n_kin = len(self.t_kin)
        self.tips = {n: np.asarray(f.stream(episode, n), dtype=np.float64)[:, :3]
                     for n, _, _ in TIP_STREAMS if n in f.stream_names(episode)}
        self.labels: dict[str, tuple[np.ndarray, list[str]]] = {}
        if "labels" in g:
            for name, d in g["labels"].items():
                self.labels[name] = (d[()].astype(np.int64), list(json_attr(d.attrs, "names", [])))
        cams = list(g["images"].keys()) if "images" in g else []
        if camera is not None and camera not in cams:
            raise SurgkitError(f"episode {episode!r} has no camera {camera!r}; it has {cams}",
                               path=f.path, field="--camera")
        if camera is None and cams:
            camera = "left" if "left" in cams else cams[0]
        self.camera = camera
        rate = float(g.attrs.get("rate_hz", 0) or 0)
        if not rate > 0 and self.n_kin > 1:
            rate = 1.0 / float(np.median(np.diff(self.t_kin)))
        self.kin_rate = rate if rate > 0 else 30.0
        if camera is not None:
            ig = g["images"][camera]
            # any camera layout (stills, video, version 1), decoded one frame at a time
            self.rgb = _Frames(f, episode, camera)
            self.n = f.n_images(episode, camera)
            self.frame_index = ig["frame_index"][()] if "frame_index" in ig else np.full(self.n, -1)
            if "time_s" in ig:
                self.t = ig["time_s"][()]
            else:
                self.t = np.where(self.frame_index >= 0, self.t_kin[np.clip(self.frame_index, 0, None)], np.nan)
            fps = float(json_attr(ig.attrs, "fps", 0) or 0) / float(json_attr(ig.attrs, "stride", 1) or 1)
            if not fps > 0 and self.n > 1 and np.isfinite(self.t).all():
                fps = 1.0 / float(np.median(np.diff(self.t)))
            self.fps = fps if fps > 0 else self.kin_rate
            h, w = (int(v) for v in f.image_sizes(episode, camera)[0]) if self.n else (480, 640)
        else:
            if not self.tips:
                raise SurgkitError(f"episode {episode!r} has neither video nor tip streams "
                                   f"({', '.join(n for n, _, _ in TIP_STREAMS)}) to show", path=f.path,
                                   field="episode")
            self.rgb = None
            self.n = self.n_kin
            self.frame_index = np.arange(self.n)
            self.t = self.t_kin
            self.fps = self.kin_rate
            h, w = 480, 640
        scale = max(1.0, MIN_WIDTH / w)
        self.size_wh = (int(round(w * scale)) // 2 * 2, int(round(h * scale)) // 2 * 2)  # even: codecs want it
        W, H = self.size_wh
        self.trail = int(round(TRAIL_S * self.kin_rate))
        self.timeline_y = H - 12
        if self.rgb is not None:
            s = int(0.3 * W)
            self.inset = _make_plot(cv2, self.tips, (0, 1), (W - s - 6, self.timeline_y - s - 4, s, s),
                                    "top view x-y")
            self.main = None
        else:
            s = int(0.28 * W)
            # below the text band and left of the side-view inset, so nothing hides a tip
            top = 50
            self.main = _make_plot(cv2, self.tips, (0, 1), (0, top, W - s - 12, H - 16 - top),
                                   "synthetic view: top x-y (no video)")
            self.inset = _make_plot(cv2, self.tips, (0, 2), (W - s - 6, self.timeline_y - s - 4, s, s),
                                    "side view x-z")
        self.primary = next((k for k in ("gesture", "gesture_right", "gesture_left") if k in self.labels),
                            next(iter(self.labels), None))
        self.strip = _timeline(cv2, self.labels[self.primary][0], W - 12) if self.primary else None

    def frame(self, j: int) -> np.ndarray:
        cv2 = self.cv2
        W, H = self.size_wh
        if self.rgb is not None:
            img = cv2.cvtColor(np.asarray(self.rgb[j]), cv2.COLOR_RGB2BGR)
            if (img.shape[1], img.shape[0]) != (W, H):
                img = cv2.resize(img, (W, H), interpolation=cv2.INTER_LINEAR)
        else:
            img = np.full((H, W, 3), 15, np.uint8)
        row = int(self.frame_index[j])
        if self.main is not None:
            _draw_plot(cv2, img, self.main, self.tips, row, self.trail)
        lines: list[tuple[str, tuple[int, int, int]]] = []
        t = float(self.t[j])
        where = f"frame {j}/{self.n}" if self.rgb is not None else f"row {j}/{self.n}"
        cam = f" [{self.camera}]" if self.camera else ""
        lines.append((f"{self.episode}{cam}  t={t:.3f} s  {where}  "
                      + (f"kin row {row}" if row >= 0 else "no kinematics at this frame"), (255, 255, 255)))
        for name, (codes, names) in self.labels.items():
            k = int(codes[row]) if 0 <= row < len(codes) else -1
            txt = "-" if k < 0 else (names[k] if k < len(names) else str(k))
            lines.append((f"{name}: {txt}", GREY if k < 0 else PALETTE[k % len(PALETTE)]))
        band_h = 8 + 18 * len(lines)
        roi = img[0:band_h, 0:W]
        cv2.addWeighted(roi, 0.45, np.zeros_like(roi), 0.55, 0, dst=roi)
        for i, (txt, colour) in enumerate(lines):
            cv2.putText(img, txt, (8, 20 + 18 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.5, colour, 1, cv2.LINE_AA)
        if self.inset is not None:
            _draw_plot(cv2, img, self.inset, self.tips, row, self.trail)
        if self.strip is not None:
            y = self.timeline_y
            img[y:y + self.strip.shape[0], 6:6 + self.strip.shape[1]] = self.strip
            if row >= 0:
                x = 6 + int(row * self.strip.shape[1] / max(1, self.n_kin))
                cv2.line(img, (x, y - 3), (x, y + self.strip.shape[0] + 2), (255, 255, 255), 2)
        return img


def render_preview(path: str | Path, episode: str, out: str | Path, *, frame: int | None = None,
                   seconds: float | None = None, camera: str | None = None, force: bool = False) -> dict[str, Any]:
    """Render a still (``.png``) or a clip (``.mp4``) of ``episode`` with the overlay.

    :param frame: for a still, the frame to show (default: the middle); for a clip, the
        first frame (default 0).  Frames index the video's stored frames, or the
        kinematics rows when the episode has no video.
    :param seconds: clip length (default: to the end of the episode).
    :returns: summary dict (out, kind, frames, first_frame, fps, size_wh, camera).
    """
    out = Path(out)
    kind = out.suffix.lower()
    if kind not in (".png", ".mp4"):
        raise SurgkitError("output must end in .png (a still) or .mp4 (a clip)", path=out, field="-o")
    check_output(out, force)
    if seconds is not None and not seconds > 0:
        raise SurgkitError(f"--seconds must be > 0, got {seconds}", field="--seconds")
    with SurgFile(path) as f:
        r = _Renderer(f, episode, camera)
        if frame is not None and not 0 <= frame < r.n:
            raise SurgkitError(f"frame {frame} is outside 0..{r.n - 1}", path=path, field="--frame")
        cv2 = r.cv2
        if kind == ".png":
            j = r.n // 2 if frame is None else frame
            ok, buf = cv2.imencode(".png", r.frame(j))
            if not ok:
                raise SurgkitError("OpenCV could not encode the PNG", path=out)
            with atomic_path(out, force=force) as tmp:
                Path(tmp).write_bytes(buf.tobytes())
            frames, first = 1, j
        else:
            first = frame or 0
            last = r.n if seconds is None else min(r.n, first + max(1, int(round(seconds * r.fps))))
            with atomic_path(out, force=force) as tmp:
                # VideoWriter picks the container from the extension, so write a .mp4 beside the temp file
                tmp_mp4 = Path(str(tmp) + ".mp4")
                wr = cv2.VideoWriter(str(tmp_mp4), cv2.VideoWriter_fourcc(*"mp4v"), float(r.fps), r.size_wh)
                try:
                    if not wr.isOpened():
                        raise SurgkitError("OpenCV cannot write mp4 (mp4v) here", path=out)
                    for j in range(first, last):
                        wr.write(r.frame(j))
                    wr.release()
                    if not tmp_mp4.exists() or tmp_mp4.stat().st_size == 0:
                        raise SurgkitError("OpenCV wrote an empty mp4", path=out)
                    os.replace(tmp_mp4, tmp)
                finally:
                    wr.release()
                    if tmp_mp4.exists():
                        tmp_mp4.unlink()
            frames = last - first
    return {"out": str(out), "kind": kind[1:], "episode": episode, "camera": r.camera or "synthetic",
            "frames": int(frames), "first_frame": int(first), "fps": float(r.fps), "size_wh": list(r.size_wh),
            "labels": sorted(r.labels), "tips": sorted(r.tips)}
