"""Endoscope video as an image stream of an episode, in sync with its kinematics.

The video is stored encoded, as the source's bytes (or a remux / re-encode when
asked), with a frame -> time map and a frame -> kinematics-row map beside it
(:mod:`surgkit.data.video_store`); frames are decoded on read.  See docs/VIDEO.md.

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
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import h5py
import numpy as np

from surgkit.core.errors import SurgkitError
from surgkit.core.fileio import atomic_path

MAX_STRIDE = 100_000  # one frame in 55 minutes of 30 fps video
MAX_OFFSET_S = 1e6  # 11.6 days between kinematics and video is a wrong number, not an offset
ALIGN_RULE = ("t(i) = time_s[0] + offset_s + i/fps; frame_index(i) = nearest kinematics row, "
              "-1 when farther than half a kinematics period")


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


def probe_video(path: str | Path) -> VideoInfo:
    """Open ``path`` with PyAV and return its :class:`VideoInfo` (raises :class:`SurgkitError` if unreadable)."""
    from surgkit.data import video_codec as vc

    path = Path(path)
    c, s = vc.open_input(path)
    try:
        return VideoInfo(path=path, fps=vc.stream_fps(s, path), width=int(s.codec_context.width),
                         height=int(s.codec_context.height), frames_reported=max(0, int(s.frames or 0)))
    finally:
        c.close()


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


def write_video_stream(ep_group: h5py.Group, camera: str, videos: Sequence[str | Path], *,
                       stride: int = 1, size_wh: tuple[int, int] | None = None, offset_s: float = 0.0,
                       max_mismatch_s: float = 1.0, level: int = 1, batch: int = 8, force: bool = False,
                       threads: int | None = None, reencode: str | None = None, crf: int | None = None,
                       gop: int | None = None,
                       warn: Callable[[str], None] | None = _stderr_warn) -> dict[str, Any]:
    """Store ``videos`` (consecutive segments of one recording) as ``images/<camera>`` of an open episode.

    The encoded stream is stored, not frames (:func:`surgkit.data.video_store.store_video`);
    this adds the alignment summary.  ``level`` and ``batch`` are accepted for compatibility
    and unused (nothing is gzipped).  The caller owns atomicity (see :func:`add_video`).
    Returns the attributes written.
    """
    from surgkit.data.video_store import store_video

    videos = [Path(v) for v in videos]
    if not videos:
        raise SurgkitError("no video files given", field="VIDEO")
    kin_t = ep_group["time_s"][()]
    ig = store_video(ep_group, camera, videos, reencode=reencode, crf=crf, gop=gop, stride=stride,
                     size_wh=size_wh, offset_s=offset_s, threads=threads, force=force)
    fps = float(ig.attrs["fps"])
    n_video = int(ig.attrs["source_frames"])
    fi = ig["frame_index"][()]
    hw = ig["size_hw"][()]
    h, w = (int(hw[0, 0]), int(hw[0, 1])) if len(hw) else (0, 0)
    src_hw = [int(v) for v in json.loads(ig.attrs["source_size_hw"])]
    summ = alignment_summary(n_video, fps, kin_t, offset_s)
    # every source frame, not only the stored ones, tells whether the video covers the kinematics
    t_all = frame_times(n_video, fps, float(kin_t[0]) if len(kin_t) else 0.0, offset_s)
    unmatched = int((align_frames(t_all, kin_t) < 0).sum())
    attrs: dict[str, Any] = {
        "source_kind": "video", "camera": camera, "color": "rgb",
        "source_files": [str(v) for v in videos], "video_file_frames": json.loads(ig.attrs["source_file_frames"]),
        "fps": fps, "stride": int(stride), "video_frames": int(n_video), "stored_frames": int(len(fi)),
        "video_size_hw": list(src_hw), "stored_size_hw": [h, w],
        "align_rule": ALIGN_RULE, "align_offset_s": float(offset_s),
        **summ,
        "video_frames_without_kinematics": unmatched,
        "stored_frames_without_kinematics": int((fi < 0).sum()),
        "max_mismatch_s": float(max_mismatch_s),
        "mismatch_warning": bool(abs(summ["mismatch_s"]) > max_mismatch_s),
        "compression": f"{ig.attrs['codec']} in {ig.attrs['container']} ({ig.attrs['stored_as']})",
    }
    for key, v in attrs.items():
        ig.attrs[key] = json.dumps(v) if isinstance(v, (list, dict)) else v
    for key in ("codec", "container", "stored_as", "reencoded", "video_bytes", "source_bytes", "keyframes"):
        v = ig.attrs[key]
        attrs[key] = v.item() if isinstance(v, np.generic) else v
    if attrs["mismatch_warning"] and warn is not None:
        warn(f"{videos[0]}: video and kinematics lengths differ by {summ['mismatch_s']:+.3f} s "
             f"({summ['mismatch_frames']:+d} frames: {n_video} frames at {fps:g} fps vs "
             f"{summ['kinematics_rows']} rows at {summ['kinematics_rate_hz']:g} Hz), above --max-mismatch "
             f"{max_mismatch_s:g} s")
    return attrs


def add_video(path: str | Path, episode: str, videos: Sequence[str | Path], *, camera: str = "left",
              stride: int = 1, size_wh: tuple[int, int] | None = None, offset_s: float = 0.0,
              max_mismatch_s: float = 1.0, level: int = 1, force: bool = False, threads: int | None = None,
              reencode: str | None = None, crf: int | None = None, gop: int | None = None,
              warn: Callable[[str], None] | None = _stderr_warn) -> dict[str, Any]:
    """Add video to episode ``episode`` of an existing surgkit file, atomically.

    The file is copied, the copy modified, then renamed over the original; on any
    error the original is untouched.  Cheap checks (episode exists, camera free,
    videos open) run before the copy.  ``reencode``, ``crf``, ``gop``, ``stride`` and
    ``size_wh`` are those of :func:`surgkit.data.video_store.store_video`; ``level`` is unused.
    """
    from surgkit.data.format import SurgFile

    path = Path(path)
    for name, v in (("--offset", offset_s), ("--max-mismatch", max_mismatch_s)):
        if not abs(v) <= MAX_OFFSET_S:  # also NaN: frame times and the mismatch in frames must stay numbers
            raise SurgkitError(f"must be a number of seconds within +-{MAX_OFFSET_S:g}, got {v}", field=name)
    if not 1 <= stride <= MAX_STRIDE:  # the encoder's frame rate fps/stride must stay a 32-bit fraction
        raise SurgkitError(f"must be in 1..{MAX_STRIDE}, got {stride}", field="--stride")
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
                                       force=force, threads=threads, reencode=reencode, crf=crf, gop=gop,
                                       warn=warn)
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
                         level: int = 1, max_mismatch_s: float = 1.0, reencode: str | None = None,
                         crf: int | None = None, gop: int | None = None) -> dict[str, dict[str, Any]]:
    """Stream a JIGSAWS trial's left/right captures into an episode being written.

    Used by the JIGSAWS reader inside its own atomic :class:`FileWriter`, so the whole
    file (kinematics and video) appears at once or not at all.  Mismatch warnings are
    appended to ``warnings`` for the caller to print with its own.  Returns
    camera -> alignment and storage summary ({} when the trial has no video).  ``level`` is unused.
    """
    out: dict[str, dict[str, Any]] = {}
    for cam, p in jigsaws_video_files(video_dir, trial).items():
        a = write_video_stream(ep_group, cam, [p], max_mismatch_s=max_mismatch_s, reencode=reencode, crf=crf,
                               gop=gop, warn=warnings.append)
        out[cam] = {k: a[k] for k in ("video_frames", "stored_frames", "fps", "align_offset_s", "kinematics_rows",
                                      "mismatch_s", "mismatch_frames", "video_frames_without_kinematics",
                                      "codec", "container", "stored_as", "video_bytes", "source_bytes")}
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
