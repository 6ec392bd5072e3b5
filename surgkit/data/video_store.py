"""Video in a surgkit file as encoded video (format v2, ``kind="video"``), and its frame-accurate reader.

Layout of ``/episodes/<id>/images/<camera>/`` (docs/FORMAT.md, docs/VIDEO.md)::

    video        (nbytes,) uint8  one container: the source file's bytes as they are, a Matroska
                                  remux of several segments, or a re-encode when asked
    video_pts    (M,) int64       pts of each frame in decode order (attr time_base "num/den")
    video_key    (M,) bool        keyframes (the seek targets)
    size_hw      (M, 2) int32     (height, width) of each frame
    time_s       (M,) float64     each frame's time on the episode clock
    frame_index  (M,) int64       kinematics row of each frame (-1 none)
    attrs: kind="video", layout="native", container, codec, pix_fmt, reencoded, source,
           fps, sha256 (of ``video``), encode_options (JSON, re-encodes only)

No decoded pixel is stored.  :class:`VideoReader` decodes from the stored bytes with PyAV.
"""
from __future__ import annotations

import hashlib
import io
import json
import os
import tempfile
from collections import OrderedDict
from fractions import Fraction
from pathlib import Path
from typing import Any, Iterator, Sequence

import h5py
import numpy as np

from surgkit.core.errors import SurgkitError
from surgkit.data import video_codec as vc

COPY_CHUNK = 1 << 20  # bytes per read/write while copying a container into the file
# Containers up to this size are decoded from a copy in memory; larger ones are read from
# the HDF5 dataset piece by piece through a file object, so memory stays bounded.
IN_MEMORY_MAX_BYTES = 256 << 20
CACHE_SIZE = 16  # open decoders kept per process (LRU), as LeRobot bounds its decoder cache


def _episode_and_images(parent: h5py.Group) -> tuple[h5py.Group | None, h5py.Group]:
    """Accept an episode group or its ``images`` group; return (episode or None, images group)."""
    if "time_s" in parent and isinstance(parent["time_s"], h5py.Dataset):
        # creation order kept, so "the first camera stored" is the first one listed
        imgs = parent["images"] if "images" in parent else parent.create_group("images", track_order=True)
        return parent, imgs
    ep = parent.parent if parent.name != "/" else None
    return (ep if ep is not None and "time_s" in ep else None), parent


def _write_bytes(ig: h5py.Group, src: Path) -> tuple[int, str]:
    """Copy ``src`` into ``ig["video"]`` a chunk at a time; return (bytes, sha256)."""
    n = src.stat().st_size
    # Contiguous, not chunked: the size is known up front, and a partly filled last chunk would
    # still take a whole chunk on disk (up to 1 MiB more per camera).
    ds = ig.create_dataset("video", shape=(n,), dtype=np.uint8)
    h = hashlib.sha256()
    with open(src, "rb") as f:
        off = 0
        while off < n:
            b = f.read(COPY_CHUNK)
            if not b:
                break
            ds[off:off + len(b)] = np.frombuffer(b, dtype=np.uint8)
            h.update(b)
            off += len(b)
    return n, h.hexdigest()


def _seekable(path: Path, index: vc.StreamIndex) -> bool:
    """Whether random access on ``path`` gives the sequential decode's pixels on probe frames."""
    probes = [i for i in vc.probe_frames(index.key) if i in index.digests]
    return not vc.check_random_access(lambda: str(path), index, probes, index.digests)


def store_video(parent: h5py.Group, camera: str, path: str | Path | Sequence[str | Path], *,
                reencode: str | None = None, crf: int | None = None, gop: int | None = None, stride: int = 1,
                size_wh: tuple[int, int] | None = None, offset_s: float = 0.0, threads: int | None = None,
                force: bool = False, workdir: str | Path | None = None) -> h5py.Group:
    """Store a video (or consecutive segments of one) as ``<parent>/images/<camera>`` in the video layout.

    The source bytes are kept as they are when one file is given and seeking in it is
    frame-accurate (checked on a few frames); several segments are joined by a Matroska
    remux; ``reencode`` (or ``stride`` / ``size_wh``, which change the frames) encodes into
    Matroska instead.  Memory is bounded: frames are decoded one at a time and bytes are
    copied in 1 MiB pieces.  The caller owns atomicity (write into a temporary file).

    :param parent: an episode group, or its ``images`` group.  With an episode clock
        (``time_s``), ``frame_index`` aligns frames to its rows (docs/VIDEO.md), else it is -1.
    :param camera: camera name.
    :param path: video file, or a list of consecutive segments.
    :param reencode: codec to re-encode with: ``h264`` (libx264), ``hevc``, ``av1`` (SVT-AV1) or ``ffv1``
        (lossless); default keep the source's stream.
    :param crf: constant rate factor of the encoder (default per codec: h264 18, hevc 20, av1 30).
    :param gop: keyframe interval in frames when re-encoding (default 30): shorter is faster to seek, larger.
    :param stride: keep every ``stride``-th frame (re-encodes; ``time_s`` keeps the source clock).
    :param size_wh: resize to (width, height) (re-encodes).
    :param offset_s: seconds from the first kinematics row to the first video frame.
    :param threads: encoder threads (default: the codec's choice).
    :param force: replace an existing camera group.
    :param workdir: folder for the temporary remux / re-encode (default: the system's).
    :returns: the camera group.
    """
    from surgkit.data.readers.video import align_frames, frame_times

    paths = [Path(path)] if isinstance(path, (str, Path)) else [Path(p) for p in path]
    if not paths:
        raise SurgkitError("no video files given", field="VIDEO")
    if not camera or "/" in camera:
        raise SurgkitError(f"invalid camera name {camera!r}", field="--camera")
    if stride < 1:
        raise SurgkitError(f"stride must be >= 1, got {stride}", field="--stride")
    if (crf is not None or gop is not None) and reencode is None:
        raise SurgkitError("--crf and --gop apply to a re-encode; pass --reencode h264 (or hevc, av1, ffv1)",
                           field="--reencode")
    if reencode is None and (stride > 1 or size_wh is not None):
        reencode = "h264"  # --stride / --size change the frames, so they cannot keep the source's stream
    if reencode is not None and reencode not in vc.ENCODERS:
        raise SurgkitError(f"unknown codec {reencode!r}; expected one of {sorted(vc.ENCODERS)}", field="--reencode")
    if size_wh is not None:
        vc.check_size(*size_wh, "--size")
    ep, imgs = _episode_and_images(parent)
    if camera in imgs:
        if not force:
            raise SurgkitError(f"episode already has images/{camera}; pass --force to replace them",
                               path=parent.file.filename, field=f"images/{camera}")
        del imgs[camera]
    srcs = [vc.index_stream(p) for p in paths]  # every source decodes fully: truncation is found here
    fps = srcs[0].fps
    for p, s in zip(paths[1:], srcs[1:]):
        if abs(s.fps - fps) > 1e-3 * fps:
            raise SurgkitError(f"frame rate {s.fps:g} differs from the first file's {fps:g}", path=p, field="fps")
    source_frames = [s.n for s in srcs]
    with tempfile.TemporaryDirectory(prefix="surgkit-video-", dir=workdir) as tmpd:
        stored, how, options = paths[0], "source", None
        src_frame = np.arange(sum(source_frames), dtype=np.int64)
        if reencode is not None:
            stored, how = Path(tmpd) / "video.mkv", "reencode"
            r = vc.reencode(paths, stored, codec=reencode, crf=crf, gop=gop, stride=stride, size_wh=size_wh,
                            threads=threads)
            src_frame, options = np.asarray(r["source_frames"], dtype=np.int64), r["options"]
        elif len(paths) > 1:
            stored, how = Path(tmpd) / "video.mkv", "remux"
            vc.remux(paths, stored)
        index = vc.index_stream(stored, name=paths[0]) if stored != paths[0] else srcs[0]
        if how == "source" and not _seekable(stored, index):
            # Seeking in this container does not land where its index says: join the packets into Matroska.
            stored, how = Path(tmpd) / "video.mkv", "remux"
            vc.remux(paths, stored)
            index = vc.index_stream(stored, name=paths[0])
        if how != "source" and not _seekable(stored, index):
            raise SurgkitError("random access into the stored video does not reproduce the sequential decode",
                               path=paths[0], field="video")
        if index.n != len(src_frame):
            raise SurgkitError(f"stored video decodes to {index.n} frames, expected {len(src_frame)}",
                               path=paths[0], field="frames")
        ig = imgs.create_group(camera)
        nbytes, sha = _write_bytes(ig, stored)
    ig.create_dataset("video_pts", data=index.pts)
    ig.create_dataset("video_key", data=index.key)
    ig.create_dataset("size_hw", data=index.size_hw)
    kin_t = ep["time_s"][()] if ep is not None else np.zeros(0)
    t0 = float(kin_t[0]) if len(kin_t) else 0.0
    t = frame_times(int(sum(source_frames)), fps, t0, offset_s)[src_frame]
    ig.create_dataset("time_s", data=t)
    ig.create_dataset("frame_index", data=align_frames(t, kin_t) if len(kin_t) else np.full(len(t), -1, np.int64))
    ig.create_dataset("source_frame", data=src_frame)
    a = ig.attrs
    a.update({"kind": "video", "layout": "native", "container": index.container, "codec": index.codec,
              "pix_fmt": index.pix_fmt, "reencoded": how == "reencode", "stored_as": how,
              "source": json.dumps([str(p) for p in paths]), "source_codec": srcs[0].codec,
              "source_container": srcs[0].container, "source_file_frames": json.dumps(source_frames),
              "source_frames": int(sum(source_frames)),
              "source_size_hw": json.dumps([int(v) for v in srcs[0].size_hw[0]]), "source_bytes": int(sum(p.stat().st_size for p in paths)),
              "video_bytes": int(nbytes), "sha256": sha, "fps": fps, "stored_fps": fps / stride,
              "time_base": f"{index.time_base.numerator}/{index.time_base.denominator}",
              "keyframes": int(index.key.sum())})
    if options is not None:
        a["encode_options"] = json.dumps(options)
    return ig


# --------------------------------------------------------------------------- reading

class _DatasetFile(io.RawIOBase):
    """A read-only binary file over a 1-D uint8 HDF5 dataset (for containers too large to copy)."""

    def __init__(self, ds: h5py.Dataset):
        self.ds, self.pos, self.size = ds, 0, int(ds.shape[0])

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def seek(self, off: int, whence: int = io.SEEK_SET) -> int:
        base = {io.SEEK_SET: 0, io.SEEK_CUR: self.pos, io.SEEK_END: self.size}[whence]
        self.pos = max(0, base + off)
        return self.pos

    def tell(self) -> int:
        return self.pos

    def readinto(self, b) -> int:
        n = max(0, min(len(b), self.size - self.pos))
        if n:
            b[:n] = self.ds[self.pos:self.pos + n].tobytes()
            self.pos += n
        return n


class _Entry:
    """One camera's decoder state in one process."""

    def __init__(self, group: h5py.Group, filename: str):
        if "video" not in group or "video_pts" not in group:
            raise SurgkitError("not a video camera group (no video / video_pts)", path=filename, field=group.name)
        ds = group["video"]
        self.pts = group["video_pts"][()]
        self.key = group["video_key"][()] if "video_key" in group else np.zeros(len(self.pts), bool)
        self.name = f"{filename}:{group.name}"
        if ds.shape[0] <= IN_MEMORY_MAX_BYTES:
            data = ds[()].tobytes()
            self.open_src = lambda: io.BytesIO(data)
        else:
            # Our own read-only handle: the caller's may be closed while the decoder lives on.
            h5 = h5py.File(filename, "r")
            big = h5[group.name]["video"]
            self.open_src = lambda: io.BufferedReader(_DatasetFile(big), buffer_size=COPY_CHUNK)
        self.decoder = vc.FrameDecoder(self.open_src, self.pts, self.key, name=self.name)


_CACHE: "OrderedDict[tuple, _Entry]" = OrderedDict()
_CACHE_PID = os.getpid()
# Decoders inherited through fork() are never closed in the child: their codec threads do not
# exist there, and freeing them could hang.  They are kept referenced here instead.
_INHERITED: list = []


def _entry(group: h5py.Group) -> _Entry:
    global _CACHE_PID
    pid = os.getpid()
    if pid != _CACHE_PID:
        _INHERITED.extend(_CACHE.values())
        _CACHE.clear()
        _CACHE_PID = pid
    filename = os.path.abspath(group.file.filename)
    ident = group.attrs.get("sha256")
    if ident is None:
        st = os.stat(filename) if os.path.exists(filename) else None
        ident = (st.st_ino, st.st_mtime_ns) if st else id(group.file)
    key = (filename, group.name, ident)
    e = _CACHE.get(key)
    if e is None:
        e = _Entry(group, filename)
        _CACHE[key] = e
        while len(_CACHE) > CACHE_SIZE:
            _CACHE.popitem(last=False)[1].decoder.close()
    else:
        _CACHE.move_to_end(key)
    return e


_REFORMATTER: list = [None, None]  # [pid, VideoReformatter]


def to_array(frame, format: str | None = "rgb24") -> np.ndarray:
    """``frame`` as a numpy array in ``format`` (``None``: the native planes).

    swscale's worker threads do not survive fork(): a DataLoader worker that converted a
    frame after its parent had converted some with PyAV's default (threaded) reformatting
    hung.  Each process therefore converts with its own reformatter on one thread (a
    640x480 frame takes about a millisecond; the result is the same on any thread count).
    """
    if format is None:
        return frame.to_ndarray()
    if _REFORMATTER[0] != os.getpid():
        from av.video.reformatter import VideoReformatter

        _REFORMATTER[:] = [os.getpid(), VideoReformatter()]
    return _REFORMATTER[1].reformat(frame, format=format, threads=1).to_ndarray()


def clear_cache() -> None:
    """Close every decoder this process has open."""
    while _CACHE:
        _CACHE.popitem()[1].decoder.close()


class VideoReader:
    """Frames of one ``kind="video"`` camera group, decoded from the stored bytes with PyAV.

    Cheap to make: the open container is cached per process (and per file content), so
    ``VideoReader(group).frame(i)`` in a loop does not reopen it; in a forked process
    (a DataLoader worker) it is opened anew.

    :param group: ``/episodes/<id>/images/<camera>`` of an open file.
    """

    def __init__(self, group: h5py.Group):
        self.group = group
        self._entry, self._pid = _entry(group), os.getpid()

    @property
    def _e(self) -> _Entry:
        # A reader kept across fork() (a SurgFile opened before DataLoader workers start) must
        # not drive the parent's decoder: look the camera up again in this process's cache.
        if self._pid != os.getpid():
            self._entry, self._pid = _entry(self.group), os.getpid()
        return self._entry

    @property
    def n(self) -> int:
        """Number of frames."""
        return len(self._e.pts)

    def __len__(self) -> int:
        return self.n

    @property
    def size_hw(self) -> np.ndarray:
        """(M, 2) int32 (height, width) of each frame."""
        return self.group["size_hw"][()]

    @property
    def time_base(self) -> Fraction:
        """Unit of ``video_pts`` in seconds."""
        return Fraction(str(self.group.attrs.get("time_base", "1/1")))

    def frame(self, i: int, format: str = "rgb24") -> np.ndarray:
        """Frame ``i`` (decode order) as (H, W, 3) uint8 RGB; equal to frame i of :meth:`__iter__`.

        :param format: any PyAV pixel format (``"bgr24"`` for OpenCV, ``None`` for the native planes).
        """
        i = int(i)
        if not -self.n <= i < self.n:
            raise SurgkitError(f"frame {i} out of range: the camera has {self.n} frames",
                               path=self.group.file.filename, field=self.group.name)
        return to_array(self._e.decoder.frame(i % self.n), format)

    def __iter__(self) -> Iterator[np.ndarray]:
        """Every frame in decode order, decoded sequentially (an own container, not the cached one)."""
        for f in vc.iter_frames(self._e.open_src(), name=self._e.name):
            yield to_array(f)
