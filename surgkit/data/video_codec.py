"""PyAV-level video work: open and index a container, frame-accurate decoding, remux and re-encode.

The HDF5 layout that uses these lives in :mod:`surgkit.data.video_store`.

"Frame i" everywhere means the i-th frame the decoder outputs when the stream is decoded
from its start (decode order, which for every stream here is display order).  Frames are
identified by their presentation time stamp (pts), which must be unique; the index pass
checks that.  Random access (:class:`FrameDecoder`) seeks to the keyframe at or before
frame i and decodes forward until frame i's pts, as LeRobot's PyAV path does, but
matches pts exactly instead of the nearest time within a tolerance.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import IO, Any, Callable, Iterator, Sequence

import numpy as np

from surgkit.core.errors import SurgkitError

# A declared frame larger than this is refused before anything is decoded (decompression bomb).
MAX_SIDE_PX = 16384
MAX_PIXELS = 1 << 27  # 134 Mpx, e.g. 16384 x 8192
# A header frame count may be an estimate for some containers; allow this much slack
# before calling a file truncated.
TRUNCATION_SLACK = 0.01
# codec name on the command line -> (PyAV encoder, default crf, pixel format)
ENCODERS: dict[str, tuple[str, int | None, str]] = {
    "h264": ("libx264", 18, "yuv420p"),
    "hevc": ("libx265", 20, "yuv420p"),
    "av1": ("libsvtav1", 30, "yuv420p"),
    "ffv1": ("ffv1", None, "yuv420p"),  # lossless: every decoded source pixel (in YUV 4:2:0) kept
}
DEFAULT_GOP = 30


def import_av():
    """PyAV, or a one-line error naming the missing dependency."""
    try:
        import av
    except ImportError:  # pragma: no cover - av is a declared dependency
        raise SurgkitError("PyAV (the 'av' package) is needed to store and decode video", field="av") from None
    return av


def open_input(src: str | Path | IO[bytes], *, name: str | Path | None = None):
    """Open ``src`` (a path or a binary file object) and return ``(container, video stream)``.

    :param name: what errors call the source (default: ``src`` itself).
    """
    av = import_av()
    where = name if name is not None else src
    if isinstance(src, (str, Path)) and not Path(src).is_file():
        raise SurgkitError("no such video file", path=src)
    # max_pixels makes FFmpeg's decoders refuse a larger frame before allocating it, also while
    # av.open probes the stream (a bitstream can declare a size its container header does not).
    limit = {"max_pixels": str(MAX_PIXELS)}
    try:
        c = av.open(str(src) if isinstance(src, Path) else src, "r", stream_options=[limit])
    except (av.FFmpegError, UnicodeDecodeError, ValueError):
        raise SurgkitError("not a readable video (PyAV/FFmpeg cannot open it; truncated or not a video?)",
                           path=where) from None
    if not c.streams.video:
        c.close()
        raise SurgkitError("file has no video stream", path=where)
    s = c.streams.video[0]
    if s.codec_context is None:  # a damaged header: the stream names no codec FFmpeg knows
        c.close()
        raise SurgkitError("the video stream has no decoder (unknown or damaged codec header)", path=where)
    s.codec_context.options = {**dict(s.codec_context.options or {}), **limit}
    w, h = int(s.codec_context.width or 0), int(s.codec_context.height or 0)
    try:
        check_size(w, h, where)
    except SurgkitError:
        c.close()
        raise
    return c, s


def check_size(w: int, h: int, where: Any) -> None:
    """Refuse an absurd declared frame size before any frame is decoded (a decompression bomb)."""
    if w > MAX_SIDE_PX or h > MAX_SIDE_PX or w * h > MAX_PIXELS:
        raise SurgkitError(f"declared frame size {w}x{h} is beyond the {MAX_SIDE_PX} px / {MAX_PIXELS} pixel limit "
                           "(refused as a possible decompression bomb)", path=where, field="size")


def stream_fps(s, where: Any) -> float:
    """The stream's frame rate (average, else guessed), or a one-line error when it has none."""
    rate = s.average_rate or s.guessed_rate or s.base_rate
    fps = float(rate) if rate else 0.0
    if not (fps > 0 and np.isfinite(fps)):
        raise SurgkitError(f"video reports no frame rate ({fps})", path=where, field="fps")
    return fps


def frame_digest(frame) -> bytes:
    """Digest of a decoded frame's pixels in its native format (bit-equality checks)."""
    try:
        px = frame.to_ndarray()
    except (AssertionError, ValueError) as e:  # e.g. a damaged stream's odd width for a 4:2:0 format
        raise SurgkitError(f"a decoded {frame.width}x{frame.height} {frame.format.name} frame cannot be read as "
                           f"pixels ({e})", field="video") from None
    return hashlib.blake2b(np.ascontiguousarray(px).tobytes(), digest_size=16).digest()


@dataclass
class StreamIndex:
    """What one sequential decode pass learned about a stream (frame i = i-th decoded frame)."""

    pts: np.ndarray            # (M,) int64
    key: np.ndarray            # (M,) bool
    size_hw: np.ndarray        # (M, 2) int32
    time_base: Fraction
    fps: float
    codec: str
    container: str
    pix_fmt: str
    frames_reported: int
    digests: dict[int, bytes] = field(default_factory=dict)

    @property
    def n(self) -> int:
        return len(self.pts)


def probe_frames(key: np.ndarray, k: int = 8) -> list[int]:
    """Frames worth checking after a seek: the last frame of up to ``k`` GOPs (the most decoding) and frame 1."""
    kidx = np.flatnonzero(key)
    ends = [int(e) - 1 for e in kidx[1:]] + [len(key) - 1]
    pick = [ends[int(j)] for j in np.linspace(0, len(ends) - 1, min(k, len(ends))).round().astype(int)]
    return sorted({p for p in pick + [min(1, len(key) - 1)] if p >= 0})


def index_stream(src: str | Path | IO[bytes], *, name: str | Path | None = None,
                 digest_all: bool = False) -> StreamIndex:
    """Decode ``src`` once, keeping each frame's pts, keyframe flag and size (never the pixels).

    Raises :class:`SurgkitError` for zero frames, fewer frames than the header announces
    (truncated), a decode error, missing or repeated pts, or an absurd frame size.

    The digests of frame 1 and of the last frame of every GOP (the frames whose random
    access decodes the most) are kept for :func:`check_random_access`.

    :param digest_all: keep a digest of every frame instead.
    """
    av = import_av()
    where = name if name is not None else src
    c, s = open_input(src, name=name)
    try:
        fps = stream_fps(s, where)
        pts, key, hw = [], [], []
        digests: dict[int, bytes] = {}
        prev = None  # the previous frame, digested only if it turns out to end a GOP
        try:
            for f in c.decode(s):
                check_size(f.width, f.height, where)
                i = len(pts)
                if prev is not None and (f.key_frame or digest_all or i == 2):
                    digests[i - 1] = frame_digest(prev)
                pts.append(f.pts)
                key.append(bool(f.key_frame))
                hw.append((f.height, f.width))
                prev = f
            if prev is not None:
                digests[len(pts) - 1] = frame_digest(prev)
        except av.FFmpegError as e:
            raise SurgkitError(f"truncated or corrupt video (or a frame beyond the {MAX_PIXELS} pixel limit): "
                               f"decoding failed after {len(pts)} frames ({e})", path=where, field="frames") from None
        reported = max(0, int(s.frames or 0))
        info = StreamIndex(pts=np.array([-1 if p is None else p for p in pts], dtype=np.int64),
                           key=np.array(key, dtype=bool), size_hw=np.array(hw, dtype=np.int32).reshape(-1, 2),
                           time_base=Fraction(s.time_base) if s.time_base else Fraction(1, 1), fps=fps,
                           codec=s.codec_context.name, container=c.format.name.split(",")[0],
                           pix_fmt=str(s.codec_context.pix_fmt), frames_reported=reported, digests=digests)
    finally:
        c.close()
    n = info.n
    if n == 0:
        raise SurgkitError("video has zero decodable frames", path=where, field="frames")
    if reported and n < reported * (1 - TRUNCATION_SLACK) - 1:
        raise SurgkitError(f"truncated or corrupt video: header announces {reported} frames but only {n} decode",
                           path=where, field="frames")
    if None in pts or len(np.unique(info.pts)) != n:
        raise SurgkitError("frames without unique time stamps cannot be addressed; pass --reencode h264",
                           path=where, field="pts")
    if not info.key[0]:
        # Decoders mark the first frame of a closed stream as a keyframe; without one there is no seek target.
        info.key[0] = True
    return info


def digests_of(src: str | Path | IO[bytes], frames: Sequence[int]) -> dict[int, bytes]:
    """Digests of ``frames`` from a sequential decode of ``src``."""
    want, out = set(frames), {}
    c, s = open_input(src)
    try:
        for i, f in enumerate(c.decode(s)):
            if i in want:
                out[i] = frame_digest(f)
                if len(out) == len(want):
                    break
    finally:
        c.close()
    return out


class FrameDecoder:
    """Frame-accurate random access to one stream, given its :class:`StreamIndex` pts and keyframes.

    ``open_src()`` returns a fresh binary file object (or path) on the stored bytes.  The
    decoder stays open between calls; a request at or after the last decoded frame, in
    the same GOP, continues decoding instead of seeking, so ascending access is cheap.
    """

    def __init__(self, open_src: Callable[[], Any], pts: np.ndarray, key: np.ndarray, *, name: Any = None):
        self.open_src, self.name = open_src, name
        self.pts = np.asarray(pts, dtype=np.int64)
        self.kidx = np.flatnonzero(np.asarray(key, dtype=bool))
        if len(self.kidx) == 0 or self.kidx[0] != 0:
            self.kidx = np.r_[0, self.kidx]
        self.where = {int(p): i for i, p in enumerate(self.pts)}
        self.container = self.stream = self.frames = None
        self.next = 0  # index of the frame self.frames yields next (when it is not None)

    @property
    def n(self) -> int:
        return len(self.pts)

    def _open(self) -> None:
        self.close()
        self.container, self.stream = open_input(self.open_src(), name=self.name)

    def close(self) -> None:
        if self.container is not None:
            self.container.close()
        self.container = self.stream = self.frames = None

    def _seek(self, k: int) -> None:
        """Position before keyframe ``k`` (frame index); frame 0 reopens instead, which always works."""
        if self.container is None or k == 0:
            self._open()
        if k > 0:
            self.container.seek(int(self.pts[k]), stream=self.stream, backward=True, any_frame=False)
        self.frames = self.container.decode(self.stream)
        self.next = -1 if k > 0 else 0  # after a seek the first frame's index is read from its pts

    def frame(self, i: int):
        """Frame ``i`` as an ``av.VideoFrame`` (equal to frame i of a sequential decode)."""
        if not 0 <= i < self.n:
            raise IndexError(f"frame {i} out of range 0..{self.n - 1}")
        j = int(np.searchsorted(self.kidx, i, side="right")) - 1
        if not (self.frames is not None and self.next >= 0 and self.kidx[j] <= self.next <= i):
            self._seek(int(self.kidx[j]))
        while True:
            got = self._step(i)
            if got is not None:
                return got
            # Overshot or lost: the seek landed after frame i; try the keyframe before, down to frame 0.
            j -= 1
            if j < 0:
                raise SurgkitError(f"frame {i} cannot be decoded from its keyframe", path=self.name, field="video")
            self._seek(int(self.kidx[j]))

    def _step(self, i: int):
        for f in self.frames:
            idx = self.where.get(f.pts) if self.next < 0 else self.next
            if idx is None or (self.next >= 0 and f.pts != self.pts[idx]):
                self.frames = None
                return None
            self.next = idx + 1
            if idx == i:
                return f
            if idx > i:
                self.frames = None
                return None
        self.frames = None  # end of stream before frame i
        return None


def iter_frames(src: Any, *, name: Any = None) -> Iterator:
    """Every frame of ``src`` in decode order, as ``av.VideoFrame``."""
    c, s = open_input(src, name=name)
    try:
        yield from c.decode(s)
    finally:
        c.close()


def check_random_access(open_src: Callable[[], Any], index: StreamIndex, frames: Sequence[int],
                        reference: dict[int, bytes]) -> list[int]:
    """Frames among ``frames`` whose random-access decode differs from ``reference`` (empty when all agree)."""
    dec = FrameDecoder(open_src, index.pts, index.key)
    bad = []
    try:
        for i in sorted(frames, reverse=True):  # descending: every read seeks
            try:
                ok = frame_digest(dec.frame(i)) == reference[i]
            except SurgkitError:
                ok = False
            if not ok:
                bad.append(i)
    finally:
        dec.close()
    return bad


def _same_stream(a, b) -> bool:
    ca, cb = a.codec_context, b.codec_context
    return (ca.name, ca.width, ca.height, str(ca.pix_fmt), bytes(ca.extradata or b"")) == \
           (cb.name, cb.width, cb.height, str(cb.pix_fmt), bytes(cb.extradata or b""))


def remux(paths: Sequence[Path], dst: Path) -> None:
    """Copy the video packets of ``paths`` (consecutive segments) into one Matroska file, no re-encoding.

    Matroska takes any codec and carries a seek index (cues).  Segments must carry the
    same stream (codec, size, pixel format, codec headers); each one's time stamps are
    shifted to follow the previous segment's last frame.
    """
    av = import_av()
    ins = [open_input(p) for p in paths]
    try:
        first = ins[0][1]
        for (c, s), p in zip(ins[1:], paths[1:]):
            if not _same_stream(first, s):
                raise SurgkitError("segment's stream (codec, size or codec headers) differs from the first file's; "
                                   "pass --reencode h264 to join them", path=p, field="codec")
        with av.open(str(dst), "w", format="matroska") as out:
            ost = out.add_stream_from_template(first)
            shift = 0  # in each input's own time base, carried across segments as seconds
            t_end = Fraction(0)
            for c, s in ins:
                tb = Fraction(s.time_base)
                shift = round(t_end / tb)
                end = None  # one past the latest time stamp of this segment, in tb
                for pkt in c.demux(s):
                    if pkt.dts is None and pkt.pts is None:
                        continue  # the flush packet
                    if pkt.pts is not None:
                        pkt.pts += shift
                    if pkt.dts is not None:
                        pkt.dts += shift
                    t = pkt.pts if pkt.pts is not None else pkt.dts
                    end = max(end if end is not None else t, t + max(int(pkt.duration or 0), 1))
                    pkt.stream = ost
                    out.mux(pkt)
                if end is not None:
                    t_end = end * tb
    finally:
        for c, _ in ins:
            c.close()


def reencode(paths: Sequence[Path], dst: Path, *, codec: str, crf: int | None, gop: int | None,
             stride: int = 1, size_wh: tuple[int, int] | None = None, threads: int | None = None) -> dict[str, Any]:
    """Decode ``paths`` (consecutive segments) and encode every ``stride``-th frame into one Matroska file.

    Frame numbers, and so ``stride``, run on across segments.  Memory holds one frame and
    the encoder's look-ahead.  Returns ``{"source_frames": [...], "options": {...}}`` where
    ``source_frames`` lists the source frame number of every encoded frame.
    """
    av = import_av()
    if codec not in ENCODERS:
        raise SurgkitError(f"unknown codec {codec!r}; expected one of {sorted(ENCODERS)}", field="--reencode")
    enc, crf_default, pix_fmt = ENCODERS[codec]
    if crf is not None and crf_default is None:
        raise SurgkitError(f"{codec} is lossless and takes no --crf", field="--crf")
    crf = crf if crf is not None else crf_default
    gop = int(gop or DEFAULT_GOP)
    if gop < 1:
        raise SurgkitError(f"--gop must be >= 1, got {gop}", field="--gop")
    _, s0 = first = open_input(paths[0])
    fps = stream_fps(s0, paths[0])
    first[0].close()
    rate = Fraction(fps).limit_denominator(100000) / stride
    opts: dict[str, str] = {}
    if crf is not None:
        opts["crf"] = str(crf)
    if enc == "libx264":
        opts["preset"] = "medium"
    src_frames: list[int] = []
    n_src = 0
    with av.open(str(dst), "w", format="matroska") as out:
        ost = None
        for p in paths:
            c, s = open_input(p)
            try:
                for f in c.decode(s):
                    keep = n_src % stride == 0
                    n_src += 1
                    if not keep:
                        continue
                    w, h = size_wh if size_wh is not None else (f.width, f.height)
                    if ost is None:
                        ost = out.add_stream(enc, rate=rate, options=opts)
                        ost.width, ost.height, ost.pix_fmt = w, h, pix_fmt
                        ost.codec_context.gop_size = gop
                        if threads:
                            ost.codec_context.thread_count = threads
                    shrink = w * h < f.width * f.height
                    g = f.reformat(width=w, height=h, format=pix_fmt,
                                   interpolation="AREA" if shrink else "BILINEAR")
                    g.pts, g.time_base = len(src_frames), 1 / rate
                    src_frames.append(n_src - 1)
                    out.mux(ost.encode(g))
            except av.FFmpegError as e:
                raise SurgkitError(f"truncated or corrupt video: decoding failed ({e})", path=p,
                                   field="frames") from None
            finally:
                c.close()
        if ost is None:
            raise SurgkitError("video has zero decodable frames", path=paths[0], field="frames")
        out.mux(ost.encode(None))
    return {"source_frames": src_frames, "source_frame_count": n_src,
            "options": {**opts, "encoder": enc, "crf": crf, "gop": gop, "pix_fmt": pix_fmt}}
