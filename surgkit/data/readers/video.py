"""Endoscope video as an image stream of an episode, in sync with its kinematics.

Frames are decoded with OpenCV one at a time and appended, a few at a time, to a
resizable HDF5 dataset chunked one frame per chunk (gzip), so memory stays bounded
whatever the length of the video.  See docs/VIDEO.md.

Alignment rule (explicit so that every consumer agrees on it)::

    t(i)           = time_s[0] + offset_s + i / fps       i = 0, 1, ... source frame number,
                                                           counted across all files in order
    frame_index(i) = argmin_k |time_s[k] - t(i)|          nearest kinematics row,
                     or -1 if that distance > half the kinematics period
                     (frames before the first or after the last kinematics row)

So with ``offset_s = 0`` and equal rates, video frame i is kinematics row i, and
extra frames at the end of the video (JIGSAWS D001: 2,816 left frames against
2,800 rows) get ``-1``.  The overhang is stored as ``mismatch_s`` /
``mismatch_frames``; a warning is emitted when ``|mismatch_s| > max_mismatch_s``.
"""
from __future__ import annotations

import json
import os
import sys
import zlib
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import h5py
import numpy as np

from surgkit.core.errors import SurgkitError
from surgkit.core.fileio import atomic_path

ALIGN_RULE = ("t(i) = time_s[0] + offset_s + i/fps; frame_index(i) = nearest kinematics row, "
              "-1 when farther than half a kinematics period")
# A header frame count may be an estimate for some containers; allow this much slack
# before calling a file truncated.
_TRUNCATION_SLACK = 0.01


def import_cv2():
    """Import OpenCV quietly: FFmpeg's own chatter would break the one-line error rule."""
    os.environ.setdefault("OPENCV_LOG_LEVEL", "ERROR")
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
    import cv2

    return cv2


@dataclass
class VideoInfo:
    """What the container says about a video (``frames_reported`` may be 0 or approximate)."""

    path: Path
    fps: float
    width: int
    height: int
    frames_reported: int


def _open(path: Path):
    cv2 = import_cv2()
    if not path.is_file():
        raise SurgkitError("no such video file", path=path)
    cap = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
    if not cap.isOpened():
        cap.release()
        raise SurgkitError("not a readable video (OpenCV/FFmpeg cannot open it; truncated or not a video?)",
                           path=path)
    info = VideoInfo(path=path, fps=float(cap.get(cv2.CAP_PROP_FPS) or 0.0),
                     width=int(cap.get(cv2.CAP_PROP_FRAME_WIDTH) or 0),
                     height=int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT) or 0),
                     frames_reported=max(0, int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)))
    if not (info.fps > 0 and np.isfinite(info.fps)):
        cap.release()
        raise SurgkitError(f"video reports no frame rate ({info.fps})", path=path, field="fps")
    return cap, info


def probe_video(path: str | Path) -> VideoInfo:
    """Open ``path`` and return its :class:`VideoInfo` (raises :class:`SurgkitError` if unreadable)."""
    cap, info = _open(Path(path))
    cap.release()
    return info


class VideoFrames:
    """Iterate ``(frame_number, rgb)`` over frames ``i`` with ``i % stride == phase``, decoding one at a time.

    ``rgb`` is (H, W, 3) uint8 in RGB order, resized to ``size_wh`` when given.  After
    the last frame ``decoded`` holds the number of frames in the file, and the count is
    checked against the container's header: zero frames, or clearly fewer than
    announced, raise :class:`SurgkitError` (truncated file).
    """

    def __init__(self, path: str | Path, *, stride: int = 1, size_wh: tuple[int, int] | None = None,
                 phase: int = 0):
        if stride < 1:
            raise SurgkitError(f"stride must be >= 1, got {stride}", field="--stride")
        self.path = Path(path)
        self.stride, self.size_wh, self.phase = stride, size_wh, phase % stride
        self.decoded = 0

    def __iter__(self) -> Iterator[tuple[int, np.ndarray]]:
        cv2 = import_cv2()
        cap, info = _open(self.path)
        n = 0
        try:
            while True:
                # grab() without retrieve() skips the colour conversion of frames we drop
                if not cap.grab():
                    break
                if n % self.stride == self.phase:
                    ok, bgr = cap.retrieve()
                    if not ok or bgr is None:
                        break
                    if self.size_wh is not None and (bgr.shape[1], bgr.shape[0]) != self.size_wh:
                        shrink = self.size_wh[0] < bgr.shape[1]
                        bgr = cv2.resize(bgr, self.size_wh,
                                         interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
                    n += 1
                    self.decoded = n
                    yield n - 1, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
                else:
                    n += 1
                    self.decoded = n
        finally:
            cap.release()
        if n == 0:
            raise SurgkitError("video has zero decodable frames", path=self.path, field="frames")
        if info.frames_reported and n < info.frames_reported * (1 - _TRUNCATION_SLACK) - 1:
            raise SurgkitError(f"truncated or corrupt video: header announces {info.frames_reported} frames "
                               f"but only {n} decode", path=self.path, field="frames")


def frame_times(n_frames: int, fps: float, t0: float, offset_s: float = 0.0) -> np.ndarray:
    """Time of each source frame: ``t0 + offset_s + i / fps`` (the documented rule)."""
    return t0 + offset_s + np.arange(n_frames, dtype=np.float64) / fps


def kinematics_period(kin_time_s: np.ndarray) -> float:
    """Median step of the kinematics clock (robust to the odd dropped row)."""
    if len(kin_time_s) < 2:
        return float("inf")
    return float(np.median(np.diff(kin_time_s)))


def align_frames(frame_time_s: np.ndarray, kin_time_s: np.ndarray) -> np.ndarray:
    """Nearest kinematics row for each frame time, or -1 when farther than half a period.

    :param frame_time_s: (M,) frame times on the episode clock.
    :param kin_time_s: (N,) strictly increasing episode ``time_s``.
    :returns: (M,) int64 indices into ``kin_time_s``.
    """
    ft = np.asarray(frame_time_s, dtype=np.float64)
    kt = np.asarray(kin_time_s, dtype=np.float64)
    if len(kt) == 0:
        return np.full(len(ft), -1, dtype=np.int64)
    hi = np.clip(np.searchsorted(kt, ft), 1, max(len(kt) - 1, 1))
    lo = hi - 1
    if len(kt) == 1:
        idx = np.zeros(len(ft), dtype=np.int64)
    else:
        idx = np.where(np.abs(kt[hi] - ft) < np.abs(ft - kt[lo]), hi, lo).astype(np.int64)
    half = 0.5 * kinematics_period(kt)
    # A hair of slack so that float rounding of i/fps never drops an exact match.
    far = np.abs(kt[idx] - ft) > half * (1 + 1e-6) + 1e-9
    idx[far] = -1
    return idx


def alignment_summary(n_video: int, fps: float, kin_time_s: np.ndarray, offset_s: float) -> dict[str, Any]:
    """How far the video's end overhangs the kinematics' end, in seconds and video frames."""
    dt = kinematics_period(kin_time_s)
    n_kin = int(len(kin_time_s))
    kin_span = n_kin * dt if np.isfinite(dt) else 0.0
    mismatch_s = float(offset_s + n_video / fps - kin_span)
    return {"kinematics_rows": n_kin,
            "kinematics_rate_hz": round(float(1.0 / dt), 6) if np.isfinite(dt) and dt > 0 else 0.0,
            "mismatch_s": mismatch_s,
            "mismatch_frames": int(round(mismatch_s * fps))}


def _stderr_warn(msg: str) -> None:
    print(f"warning: {msg}", file=sys.stderr)


class _FrameWriter:
    """Append frames to ``rgb`` (one gzip chunk per frame), compressing on worker threads.

    zlib releases the GIL, so deflating frames on a few threads while the main thread
    decodes the next ones scales with cores; chunks are written in order with
    ``write_direct_chunk`` (the bytes HDF5's own gzip filter would produce).  At most
    ``batch`` frames wait in flight, which bounds memory whatever the video length.
    """

    def __init__(self, ig: h5py.Group, hw: tuple[int, int], *, level: int, batch: int, threads: int | None):
        h, w = hw
        self.level, self.batch = level, max(1, batch)
        kw: dict[str, Any] = {"compression": "gzip", "compression_opts": level} if level > 0 else {}
        self.ds = ig.create_dataset("rgb", shape=(0, h, w, 3), maxshape=(None, h, w, 3), dtype=np.uint8,
                                    chunks=(1, h, w, 3), **kw)
        self.n = 0
        self.pending: deque = deque()
        n_threads = threads if threads is not None else min(4, os.cpu_count() or 1)
        self.pool = ThreadPoolExecutor(n_threads) if level > 0 and n_threads > 1 else None

    def put(self, rgb: np.ndarray) -> None:
        if self.n >= self.ds.shape[0]:
            self.ds.resize(self.n + self.batch, axis=0)  # grow a batch at a time; trimmed in finish()
        if self.level == 0:
            self.ds[self.n] = rgb
        else:
            frame = np.ascontiguousarray(rgb)
            job = (self.pool.submit(zlib.compress, frame, self.level) if self.pool is not None
                   else zlib.compress(frame, self.level))
            self.pending.append((self.n, job))
            while len(self.pending) >= self.batch:
                self._write_one()
        self.n += 1

    def _write_one(self) -> None:
        i, job = self.pending.popleft()
        data = job.result() if self.pool is not None else job
        self.ds.id.write_direct_chunk((i, 0, 0, 0), data)

    def finish(self) -> None:
        while self.pending:
            self._write_one()
        self.ds.resize(self.n, axis=0)

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)
            self.pool = None


def write_video_stream(ep_group: h5py.Group, camera: str, videos: Sequence[str | Path], *,
                       stride: int = 1, size_wh: tuple[int, int] | None = None, offset_s: float = 0.0,
                       max_mismatch_s: float = 1.0, level: int = 1, batch: int = 8, force: bool = False,
                       threads: int | None = None,
                       warn: Callable[[str], None] | None = _stderr_warn) -> dict[str, Any]:
    """Decode ``videos`` (consecutive segments of one recording) into ``images/<camera>`` of an open episode.

    Memory is bounded by about ``batch`` frames in flight.  The caller owns atomicity
    (write into a temporary copy; see :func:`add_video`).  Returns the attributes written.
    """
    videos = [Path(v) for v in videos]
    if not videos:
        raise SurgkitError("no video files given", field="VIDEO")
    if not camera or "/" in camera:
        raise SurgkitError(f"invalid camera name {camera!r}", field="--camera")
    if stride < 1:
        raise SurgkitError(f"stride must be >= 1, got {stride}", field="--stride")
    if batch < 1:
        raise SurgkitError(f"batch must be >= 1, got {batch}", field="batch")
    kin_t = ep_group["time_s"][()]
    imgs = ep_group.require_group("images")
    if camera in imgs:
        if not force:
            raise SurgkitError(f"episode already has images/{camera}; pass --force to replace them",
                               path=ep_group.file.filename, field=f"images/{camera}")
        del imgs[camera]
    infos = [probe_video(v) for v in videos]
    fps = infos[0].fps
    for inf in infos[1:]:
        if abs(inf.fps - fps) > 1e-3 * fps:
            raise SurgkitError(f"frame rate {inf.fps:g} differs from the first file's {fps:g}",
                               path=inf.path, field="fps")
    ig = imgs.create_group(camera)
    writer: _FrameWriter | None = None
    src: list[int] = []
    offset_frames = 0  # source frame number of the current file's first frame
    per_file: list[int] = []
    src_hw: tuple[int, int] | None = None
    try:
        for inf in infos:
            # stride runs across file boundaries: keep every stride-th frame of the whole recording
            frames = VideoFrames(inf.path, stride=stride, size_wh=size_wh, phase=-offset_frames)
            for i, rgb in frames:
                if writer is None:
                    writer = _FrameWriter(ig, rgb.shape[:2], level=level, batch=batch, threads=threads)
                elif rgb.shape != writer.ds.shape[1:]:
                    raise SurgkitError(f"frame size {rgb.shape[1]}x{rgb.shape[0]} differs from the first file's "
                                       f"{writer.ds.shape[2]}x{writer.ds.shape[1]}; pass --size WxH",
                                       path=inf.path, field="size")
                writer.put(rgb)
                src.append(offset_frames + i)
            if src_hw is None:
                src_hw = (inf.height, inf.width)
            per_file.append(frames.decoded)
            offset_frames += frames.decoded
        assert writer is not None  # VideoFrames raises on zero frames
        writer.finish()
    finally:
        if writer is not None:
            writer.close()
    ds = writer.ds

    n_video = offset_frames
    src_idx = np.asarray(src, dtype=np.int64)
    t_all = frame_times(n_video, fps, float(kin_t[0]) if len(kin_t) else 0.0, offset_s)
    t = t_all[src_idx]
    fi = align_frames(t, kin_t)
    h, w = ds.shape[1:3]
    ig.create_dataset("frame_index", data=fi)
    ig.create_dataset("time_s", data=t)
    ig.create_dataset("size_hw", data=np.tile(np.array([h, w], dtype=np.int32), (len(fi), 1)))
    summ = alignment_summary(n_video, fps, kin_t, offset_s)
    # every source frame, not only the stored ones, tells whether the video covers the kinematics
    unmatched = int((align_frames(t_all, kin_t) < 0).sum())
    attrs: dict[str, Any] = {
        "source_kind": "video", "camera": camera, "color": "rgb",
        "layout": "native" if (h, w) == tuple(src_hw or (h, w)) else "resized",
        "source_files": [str(v) for v in videos], "video_file_frames": per_file,
        "fps": fps, "stride": int(stride), "video_frames": int(n_video), "stored_frames": int(len(fi)),
        "video_size_hw": list(src_hw or (h, w)), "stored_size_hw": [int(h), int(w)],
        "align_rule": ALIGN_RULE, "align_offset_s": float(offset_s),
        **summ,
        "video_frames_without_kinematics": unmatched,
        "stored_frames_without_kinematics": int((fi < 0).sum()),
        "max_mismatch_s": float(max_mismatch_s),
        "mismatch_warning": bool(abs(summ["mismatch_s"]) > max_mismatch_s),
        "compression": f"gzip{level}",
    }
    for key, v in attrs.items():
        ig.attrs[key] = json.dumps(v) if isinstance(v, (list, dict)) else v
    if attrs["mismatch_warning"] and warn is not None:
        warn(f"{videos[0]}: video and kinematics lengths differ by {summ['mismatch_s']:+.3f} s "
             f"({summ['mismatch_frames']:+d} frames: {n_video} frames at {fps:g} fps vs "
             f"{summ['kinematics_rows']} rows at {summ['kinematics_rate_hz']:g} Hz), above --max-mismatch "
             f"{max_mismatch_s:g} s")
    return attrs


def add_video(path: str | Path, episode: str, videos: Sequence[str | Path], *, camera: str = "left",
              stride: int = 1, size_wh: tuple[int, int] | None = None, offset_s: float = 0.0,
              max_mismatch_s: float = 1.0, level: int = 1, force: bool = False, threads: int | None = None,
              warn: Callable[[str], None] | None = _stderr_warn) -> dict[str, Any]:
    """Add video to episode ``episode`` of an existing surgkit file, atomically.

    The file is copied, the copy modified, then renamed over the original; on any
    error the original is untouched.  Cheap checks (episode exists, camera free,
    videos open) run before the copy.
    """
    from surgkit.data.format import SurgFile

    path = Path(path)
    with SurgFile(path) as f:
        g = f.group(episode)
        if not force and "images" in g and camera in g["images"]:
            raise SurgkitError(f"episode {episode!r} already has images/{camera}; pass --force to replace them",
                               path=path, field=f"images/{camera}")
    for v in videos:
        probe_video(v)
    with atomic_path(path, copy_existing=True) as tmp:
        with h5py.File(tmp, "r+") as h5:
            attrs = write_video_stream(h5["episodes"][episode], camera, videos, stride=stride, size_wh=size_wh,
                                       offset_s=offset_s, max_mismatch_s=max_mismatch_s, level=level,
                                       force=force, threads=threads, warn=warn)
    return {"file": str(path), "episode": episode, **attrs}


def jigsaws_video_files(video_dir: str | Path, trial: str) -> dict[str, Path]:
    """JIGSAWS naming: ``<trial>_capture1.avi`` is the left camera, ``_capture2`` the right."""
    d = Path(video_dir)
    if not d.is_dir():
        raise SurgkitError("video folder does not exist", path=d, field="--video")
    out = {}
    for cam, k in (("left", 1), ("right", 2)):
        p = d / f"{trial}_capture{k}.avi"
        if p.is_file():
            out[cam] = p
    return out


def attach_jigsaws_video(ep_group: h5py.Group, video_dir: str | Path, trial: str, warnings: list[str], *,
                         level: int = 1, max_mismatch_s: float = 1.0) -> dict[str, dict[str, Any]]:
    """Stream a JIGSAWS trial's left/right captures into an episode being written.

    Used by the JIGSAWS reader inside its own atomic :class:`FileWriter`, so the whole
    file (kinematics and video) appears at once or not at all.  Mismatch warnings are
    appended to ``warnings`` for the caller to print with its own.  Returns
    camera -> alignment summary ({} when the trial has no video).
    """
    out: dict[str, dict[str, Any]] = {}
    for cam, p in jigsaws_video_files(video_dir, trial).items():
        a = write_video_stream(ep_group, cam, [p], level=level, max_mismatch_s=max_mismatch_s,
                               warn=warnings.append)
        out[cam] = {k: a[k] for k in ("video_frames", "stored_frames", "fps", "align_offset_s", "kinematics_rows",
                                      "mismatch_s", "mismatch_frames", "video_frames_without_kinematics")}
    return out


def video_coverage_warnings(summaries: Sequence[dict[str, Any]], video_dir: str | Path) -> list[str]:
    """One line naming the trials that found no video (JIGSAWS ships video for few trials)."""
    missing = [s["id"] for s in summaries if not s.get("video")]
    if not missing:
        return []
    shown = ", ".join(missing[:5]) + (f" and {len(missing) - 5} more" if len(missing) > 5 else "")
    return [f"{video_dir}: no <trial>_capture1/2.avi for {len(missing)} of {len(summaries)} trials ({shown})"]


ALIGNMENT_KEYS = ("fps", "stride", "video_frames", "stored_frames", "kinematics_rows", "kinematics_rate_hz",
                  "align_offset_s", "mismatch_s", "mismatch_frames", "video_frames_without_kinematics",
                  "mismatch_warning", "align_rule", "source_files")


def image_alignment(ig: h5py.Group) -> dict[str, Any]:
    """The alignment attributes of an ``images/<camera>`` group written by video ingest ({} otherwise).

    For ``surgkit data info``: cheap (attributes only, no pixels).
    """
    out: dict[str, Any] = {}
    for k in ALIGNMENT_KEYS:
        if k in ig.attrs:
            v = ig.attrs[k]
            v = v.decode() if isinstance(v, bytes) else (v.item() if isinstance(v, np.generic) else v)
            if k == "source_files" and isinstance(v, str):
                v = json.loads(v)
            out[k] = v
    return out
