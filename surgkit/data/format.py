"""The surgkit HDF5 format, version 1 (see docs/FORMAT.md).

Layout::

    /                          attrs: format_version=1, source_kind, surgkit_version, created_utc
    /episodes/<id>/            attrs: user, trial, source_file, rate_hz, frame, operator?, task?, ...
        time_s                 (N,) float64, strictly increasing, seconds
        streams/<name>         (N,) or (N, D) float; attrs: unit, columns (JSON list), frame?
        labels/<name>          (N,) int16 codes; attrs: names (JSON list); -1 = unlabelled
        images/<camera>/rgb    (M, H, W, 3) uint8, chunked one frame per chunk, gzip
        images/<camera>/depth_m    (M, H, W) float32, optional
        images/<camera>/frame_index (M,) int64 index into time_s (or -1)
        images/<camera>/time_s     (M,) float64
        images/<camera>/size_hw    (M, 2) int32 valid image size when frames are padded
        annotations/boxes_xyxy_px  (B, 4) float32, boxes_frame (B,) int64, boxes_class (B,) int16,
                                   attrs: class_names (JSON list), camera
        annotations/keypoints_px   (M, K, 2) float32, keypoints_visible (M, K) int8,
                                   attrs: keypoint_names (JSON list), camera
    /mask/<split>              (E,) variable-length str: episode ids (like robomimic's mask/)
    /mask/louo/<user>/train, /mask/louo/<user>/test   leave-one-user-out folds

Units are SI. Pixel coordinates in annotations carry ``_px`` in their name.

Files are opened lazily: :class:`SurgFile` holds a path and opens h5py only on
first access *in the current process*, so an instance created before a
DataLoader forks is safe to use inside the workers.
"""
from __future__ import annotations

import datetime as _dt
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator, Sequence

import h5py
import numpy as np

from surgkit import __version__
from surgkit.core.errors import SurgkitError
from surgkit.core.fileio import atomic_path

FORMAT_VERSION = 1
UNLABELLED = -1
STR_DTYPE = h5py.string_dtype("utf-8")


@dataclass
class ImageStream:
    """Frames from one camera, in memory. ``rgb`` is (M, H, W, 3) uint8."""

    rgb: np.ndarray
    depth_m: np.ndarray | None = None
    frame_index: np.ndarray | None = None  # index into the episode's time_s, -1 if none
    time_s: np.ndarray | None = None
    size_hw: np.ndarray | None = None  # (M, 2) valid size when frames are zero-padded
    attrs: dict[str, Any] = field(default_factory=dict)
    files: list[str] | None = None  # source file names, one per frame


@dataclass
class Annotations:
    """Boxes and keypoints on the frames of one camera."""

    camera: str = "main"
    boxes_xyxy_px: np.ndarray | None = None  # (B, 4) float32
    boxes_frame: np.ndarray | None = None  # (B,) int64 image index
    boxes_class: np.ndarray | None = None  # (B,) int16 index into class_names
    class_names: list[str] = field(default_factory=list)
    keypoints_px: np.ndarray | None = None  # (M, K, 2)
    keypoints_visible: np.ndarray | None = None  # (M, K) int8 (0 absent, 1 occluded, 2 visible)
    keypoint_names: list[str] = field(default_factory=list)


@dataclass
class Episode:
    """One recording: named streams on a time axis, plus optional labels, images, annotations.

    :param id: episode id, unique in its file (an HDF5-safe name, no ``/``).
    :param time_s: (N,) strictly increasing time in seconds.
    :param streams: name -> (N,) or (N, D) float array, SI units.
    :param stream_attrs: name -> {"unit": ..., "columns": [...]}.
    :param labels: name -> (N,) integer codes, -1 for unlabelled.
    :param label_names: name -> list of label names (code i is names[i]).
    :param attrs: user, trial, source_file, rate_hz, frame, operator, task, ...
    """

    id: str
    time_s: np.ndarray
    streams: dict[str, np.ndarray] = field(default_factory=dict)
    stream_attrs: dict[str, dict[str, Any]] = field(default_factory=dict)
    labels: dict[str, np.ndarray] = field(default_factory=dict)
    label_names: dict[str, list[str]] = field(default_factory=dict)
    attrs: dict[str, Any] = field(default_factory=dict)
    images: dict[str, ImageStream] = field(default_factory=dict)
    annotations: Annotations | None = None

    @property
    def n(self) -> int:
        return int(len(self.time_s))

    def stream(self, name: str) -> np.ndarray:
        try:
            return self.streams[name]
        except KeyError:
            raise SurgkitError(
                f"episode has no stream {name!r}; it has {sorted(self.streams)}",
                path=self.attrs.get("source_file", self.id), field=name,
            ) from None


def _attr_value(v: Any) -> Any:
    """Convert a python value to something h5py stores as an attribute."""
    if v is None:
        return ""
    if isinstance(v, (list, tuple, dict)):
        return json.dumps(v)
    if isinstance(v, Path):
        return str(v)
    if isinstance(v, (np.generic,)):
        return v.item()
    return v


_SCALAR_SPACE = None
_ATTR_TYPES: dict[type, tuple[Any, Any, Any]] = {}


def _set_attr(obj: h5py.HLObject, name: str, value: Any) -> None:
    """``obj.attrs[name] = value`` for the common scalar cases (str, int, float), 2-3x faster.

    h5py's ``AttributeManager.__setitem__`` spends ~0.3 ms in Python per attribute; a
    JIGSAWS ingest writes ~1,500 of them (unit and columns of every stream), which cost
    as much as writing the data.  This does the same low-level calls with cached types,
    so the stored attribute is identical (vlen UTF-8 str, int64, float64 scalars).
    """
    global _SCALAR_SPACE
    kind = type(value)
    if kind not in (str, int, float):  # bool, arrays, bytes...: the general path
        obj.attrs[name] = value
        return
    if not _ATTR_TYPES:
        for t, dt in ((str, STR_DTYPE), (int, np.dtype("i8")), (float, np.dtype("f8"))):
            _ATTR_TYPES[t] = (dt, h5py.h5t.py_create(dt, logical=True), h5py.h5t.py_create(dt))
        _SCALAR_SPACE = h5py.h5s.create(h5py.h5s.SCALAR)
    if kind is int and not (-(2 ** 63) <= value < 2 ** 63):
        obj.attrs[name] = value
        return
    dt, htype, mtype = _ATTR_TYPES[kind]
    key = name.encode("utf-8")
    with h5py._objects.phil:
        if h5py.h5a.exists(obj.id, key):
            h5py.h5a.delete(obj.id, key)
        attr = h5py.h5a.create(obj.id, key, htype, _SCALAR_SPACE)
        try:
            attr.write(np.array(value, dtype=dt), mtype=mtype)
        finally:
            attr.close()


def read_attr(v: Any) -> Any:
    """An HDF5 attribute value as Python: bytes decoded, numpy scalars as Python numbers."""
    if isinstance(v, bytes):
        v = v.decode()
    if isinstance(v, np.generic):
        v = v.item()
    return v


def json_attr(attrs: h5py.AttributeManager, key: str, default: Any = None) -> Any:
    """``attrs[key]`` read and JSON-decoded where it holds a stored list or dict; ``default`` when absent."""
    if key not in attrs:
        return default
    return decode_json_value(read_attr(attrs[key]))


def decode_json_value(v: Any) -> Any:
    """An attribute value as read (:meth:`SurgFile.episode_attrs`), with stored lists and dicts decoded."""
    # Only lists and dicts are stored as JSON (see _attr_value); decoding any other string
    # would turn a user "1" or a unit "1" into an int.
    if isinstance(v, str) and v.lstrip()[:1] in ("[", "{"):
        try:
            return json.loads(v)
        except json.JSONDecodeError:
            return v
    return v


KNOWN_FORMAT_VERSIONS = (1,)


def parse_format_version(v: Any) -> int | None:
    """The integer value of a ``format_version`` attribute, or None when it is not an integer."""
    v = read_attr(v)
    if isinstance(v, bool):
        return None
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, float) and v.is_integer():
        return int(v)
    if isinstance(v, str) and v.strip().isdigit():
        return int(v.strip())
    return None


def _h5_reason(path: Path, e: OSError) -> str:
    msg = str(e)
    if path.stat().st_size == 0:
        return "empty file"
    if "truncated" in msg:
        return "truncated file"
    if "signature" in msg:
        return "no HDF5 signature"
    if "lock" in msg.lower():
        return "file is locked by another process"
    return e.__class__.__name__


def open_h5(path: str | Path, mode: str = "r") -> h5py.File:
    """Open ``path`` with h5py; a missing, empty, truncated or non-HDF5 file raises one clear SurgkitError."""
    path = Path(path)
    if not path.exists():
        raise SurgkitError("no such file", path=path)
    if path.is_dir():
        raise SurgkitError("is a directory, expected an HDF5 file", path=path)
    try:
        return h5py.File(path, mode)
    except OSError as e:
        raise SurgkitError(f"not a readable HDF5 file ({_h5_reason(path, e)})", path=path) from None


def check_episode_id(eid: str) -> str:
    if not eid or "/" in eid or eid in (".", ".."):
        raise SurgkitError(f"invalid episode id {eid!r} (must be non-empty, without '/')")
    return eid


def duplicate_ids(pairs: Iterable[tuple[str, Any]]) -> dict[str, list[Any]]:
    """Episode ids given more than once, each with every source that gives it (in input order).

    :param pairs: ``(episode id, source)`` for every episode, the source being e.g. its input file.
    """
    sources: dict[str, list[Any]] = {}
    for eid, src in pairs:
        sources.setdefault(eid, []).append(src)
    return {eid: src for eid, src in sources.items() if len(src) > 1}


def check_unique_ids(episodes: Iterable[Episode], sources: Sequence[Any] | None = None,
                     hint: str = "rename one file") -> list[Episode]:
    """``episodes`` as a list, after checking that no two share an id (before any file is written).

    :param sources: where each episode came from (default its ``source_file`` attribute).
    :param hint: what the user can do about a clash, appended to the message.
    :raises SurgkitError: naming the id, both sources and the hint.
    """
    eps = list(episodes)
    srcs = list(sources) if sources is not None else [ep.attrs.get("source_file") for ep in eps]
    dup = duplicate_ids((ep.id, src) for ep, src in zip(eps, srcs))
    if dup:
        eid, (first, second, *_) = next(iter(dup.items()))
        raise SurgkitError(f"episode id {eid!r} also comes from {first}; {hint}", path=second)
    return eps


class FileWriter:
    """Write a surgkit HDF5 file episode by episode.

    Use as a context manager; the file appears at ``path`` only when the block exits
    without error (atomic rename).  For long videos use
    :func:`surgkit.data.readers.video.write_video_stream` to stream frames without holding them in memory.

    :param compression_level: gzip level (1-9) of streams, labels and images; ``0`` stores
        streams and labels uncompressed and contiguous (fastest to write and to slice).
    """

    def __init__(self, path: str | Path, source_kind: str, *, force: bool = False,
                 attrs: dict[str, Any] | None = None, compression_level: int = 4):
        self.path = Path(path)
        self.source_kind = source_kind
        self.force = force
        self.attrs = attrs or {}
        self.level = compression_level
        self._ctx = None
        self.h5: h5py.File | None = None

    def __enter__(self) -> "FileWriter":
        self._ctx = atomic_path(self.path, force=self.force)
        tmp = self._ctx.__enter__()
        self.h5 = h5py.File(tmp, "w")
        self.h5.attrs["format_version"] = FORMAT_VERSION
        self.h5.attrs["source_kind"] = self.source_kind
        self.h5.attrs["surgkit_version"] = __version__
        self.h5.attrs["created_utc"] = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
        for k, v in self.attrs.items():
            self.h5.attrs[k] = _attr_value(v)
        self.h5.create_group("episodes")
        self.h5.create_group("mask")
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        assert self.h5 is not None and self._ctx is not None
        self.h5.close()
        return bool(self._ctx.__exit__(exc_type, exc, tb))

    def add_episode(self, ep: Episode) -> None:
        assert self.h5 is not None, "use FileWriter as a context manager"
        write_episode(self.h5, ep, level=self.level)

    def set_split(self, name: str, episode_ids: Sequence[str]) -> None:
        assert self.h5 is not None
        write_split(self.h5, name, episode_ids)


def _create(g: h5py.Group, name: str, data: np.ndarray, level: int, chunks: Any = True) -> h5py.Dataset:
    data = np.asarray(data)
    if data.size == 0 or data.ndim == 0:
        return g.create_dataset(name, data=data)
    if level <= 0:
        # Uncompressed and contiguous: kinematics (noisy float64) shrink only ~20 % under gzip
        # but write 4-5x slower, and contiguous slices read fastest.
        return g.create_dataset(name, data=data)
    return g.create_dataset(name, data=data, chunks=chunks, compression="gzip",
                            compression_opts=level, shuffle=data.dtype.kind in "fiu")


def write_episode(h5: h5py.File, ep: Episode, level: int = 4) -> h5py.Group:
    """Write one :class:`Episode` under ``/episodes/<id>`` of an open file."""
    check_episode_id(ep.id)
    eps = h5.require_group("episodes")
    if ep.id in eps:
        raise SurgkitError(f"duplicate episode id {ep.id!r}", path=h5.filename)
    t = np.asarray(ep.time_s, dtype=np.float64)
    g = eps.create_group(ep.id)
    g.create_dataset("time_s", data=t)
    for k, v in ep.attrs.items():
        _set_attr(g, k, _attr_value(v))
    sg = g.create_group("streams")
    for name, arr in ep.streams.items():
        arr = np.asarray(arr)
        if arr.shape[0] != len(t):
            raise SurgkitError(f"stream has {arr.shape[0]} rows but time has {len(t)}",
                               path=ep.attrs.get("source_file", ep.id), field=name)
        d = _create(sg, name, arr, level)
        for k, v in ep.stream_attrs.get(name, {}).items():
            _set_attr(d, k, _attr_value(v))
    lg = g.create_group("labels")
    for name, codes in ep.labels.items():
        codes = np.asarray(codes, dtype=np.int16)
        if codes.shape != (len(t),):
            raise SurgkitError(f"labels have shape {codes.shape}, expected ({len(t)},)",
                               path=ep.attrs.get("source_file", ep.id), field=name)
        d = _create(lg, name, codes, level)
        _set_attr(d, "names", json.dumps(list(ep.label_names.get(name, []))))
        _set_attr(d, "unlabelled_code", UNLABELLED)
    for cam, im in ep.images.items():
        write_images(g, cam, im, level=level)
    if ep.annotations is not None:
        write_annotations(g, ep.annotations, level=level)
    return g


def write_images(g: h5py.Group, camera: str, im: ImageStream, level: int = 4) -> h5py.Group:
    rgb = np.asarray(im.rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 4 or rgb.shape[-1] != 3:
        raise SurgkitError(f"images must be uint8 (N,H,W,3), got {rgb.dtype} {rgb.shape}", field=camera)
    ig = g.require_group("images").create_group(camera)
    m, h, w, _ = rgb.shape
    ig.create_dataset("rgb", data=rgb, chunks=(1, h, w, 3) if m else None,
                      compression="gzip" if m else None, compression_opts=level if m else None)
    if im.depth_m is not None:
        depth = np.asarray(im.depth_m, dtype=np.float32)
        ig.create_dataset("depth_m", data=depth, chunks=(1, h, w) if m else None,
                          compression="gzip" if m else None, shuffle=bool(m))
    fi = im.frame_index if im.frame_index is not None else np.full(m, -1, dtype=np.int64)
    ig.create_dataset("frame_index", data=np.asarray(fi, dtype=np.int64))
    if im.time_s is not None:
        ig.create_dataset("time_s", data=np.asarray(im.time_s, dtype=np.float64))
    size = im.size_hw if im.size_hw is not None else np.tile([h, w], (m, 1))
    ig.create_dataset("size_hw", data=np.asarray(size, dtype=np.int32).reshape(m, 2))
    if im.files is not None:
        ig.create_dataset("files", data=np.array(im.files, dtype=object), dtype=STR_DTYPE)
    for k, v in im.attrs.items():
        ig.attrs[k] = _attr_value(v)
    return ig


def write_annotations(g: h5py.Group, a: Annotations, level: int = 4) -> h5py.Group:
    ag = g.create_group("annotations")
    ag.attrs["camera"] = a.camera
    ag.attrs["class_names"] = json.dumps(list(a.class_names))
    ag.attrs["keypoint_names"] = json.dumps(list(a.keypoint_names))
    if a.boxes_xyxy_px is not None:
        b = np.asarray(a.boxes_xyxy_px, dtype=np.float32).reshape(-1, 4)
        ag.create_dataset("boxes_xyxy_px", data=b)
        ag.create_dataset("boxes_frame", data=np.asarray(a.boxes_frame, dtype=np.int64).reshape(-1))
        ag.create_dataset("boxes_class", data=np.asarray(a.boxes_class, dtype=np.int16).reshape(-1))
    if a.keypoints_px is not None:
        ag.create_dataset("keypoints_px", data=np.asarray(a.keypoints_px, dtype=np.float32))
        ag.create_dataset("keypoints_visible", data=np.asarray(a.keypoints_visible, dtype=np.int8))
    return ag


def write_split(h5: h5py.File, name: str, episode_ids: Sequence[str]) -> None:
    """Store a named split (``mask/<name>``; name may contain ``/`` for folds)."""
    m = h5.require_group("mask")
    if name in m:
        del m[name]
    m.create_dataset(name, data=np.array(list(episode_ids), dtype=object), dtype=STR_DTYPE)


def write_file(path: str | Path, episodes: Iterable[Episode], source_kind: str, *,
               force: bool = False, splits: dict[str, Sequence[str]] | None = None,
               attrs: dict[str, Any] | None = None) -> Path:
    """Write ``episodes`` to a new surgkit file atomically and return its path."""
    with FileWriter(path, source_kind, force=force, attrs=attrs) as w:
        for ep in episodes:
            w.add_episode(ep)
        for name, ids in (splits or {}).items():
            w.set_split(name, ids)
    return Path(path)


class SurgFile:
    """Lazy, fork-safe reader of a surgkit HDF5 file.

    The h5py handle is opened on first use in each process (checked by pid), so the
    object can be built in the parent and pickled into DataLoader workers.
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.exists():
            raise SurgkitError("no such file", path=self.path)
        self._h5: h5py.File | None = None
        self._pid: int | None = None
        # Per-process caches of opened groups/datasets: opening one costs ~0.1-0.4 ms in h5py,
        # 30x more than slicing 50 rows, so window reads would be dominated by lookups.
        self._nodes: dict[tuple[str, ...], Any] = {}

    # -- pickling: never carry an open handle across processes
    def __getstate__(self) -> dict:
        return {"path": self.path}

    def __setstate__(self, state: dict) -> None:
        self.path = state["path"]
        self._h5 = None
        self._pid = None
        self._nodes = {}

    @property
    def h5(self) -> h5py.File:
        if self._h5 is None or self._pid != os.getpid():
            h5 = open_h5(self.path, "r")
            v = h5.attrs.get("format_version")
            if v is None or "episodes" not in h5:
                h5.close()
                raise SurgkitError("not a surgkit file (no format_version attribute or /episodes)",
                                   path=self.path, field="format_version")
            version = parse_format_version(v)
            if version is None or version not in KNOWN_FORMAT_VERSIONS:
                h5.close()
                shown = version if version is not None else repr(read_attr(v))
                newer = version is not None and version > FORMAT_VERSION
                raise SurgkitError(
                    f"format_version {shown} is " + (f"newer than this surgkit ({FORMAT_VERSION})" if newer
                                                     else f"unknown (known: {list(KNOWN_FORMAT_VERSIONS)})"),
                    path=self.path, field="format_version")
            self._h5 = h5
            self._pid = os.getpid()
            self._nodes = {}
        return self._h5

    def close(self) -> None:
        if self._h5 is not None and self._pid == os.getpid():
            self._h5.close()
        self._h5 = None
        self._nodes = {}

    def __enter__(self) -> "SurgFile":
        _ = self.h5
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- metadata
    @property
    def attrs(self) -> dict[str, Any]:
        return {k: read_attr(v) for k, v in self.h5.attrs.items()}

    @property
    def format_version(self) -> int:
        return int(parse_format_version(self.h5.attrs["format_version"]))

    def episode_ids(self) -> list[str]:
        return list(self.h5["episodes"].keys())

    def group(self, eid: str) -> h5py.Group:
        h5 = self.h5  # (re)opens in this process and resets the caches when needed
        g = self._nodes.get((eid,))
        if g is None:
            try:
                g = h5["episodes"][eid]
            except KeyError:
                raise SurgkitError(f"no episode {eid!r}", path=self.path, field="episode") from None
            self._nodes[(eid,)] = g
        return g

    def _dataset(self, eid: str, kind: str, name: str) -> h5py.Dataset | None:
        """``episodes/<eid>/<kind>/<name>`` opened once per process, or None when absent."""
        g = self.group(eid)
        key = (eid, kind, name)
        d = self._nodes.get(key)
        if d is None:
            if kind not in g or name not in g[kind]:
                return None
            d = self._nodes[key] = g[kind][name]
        return d

    def episode_attrs(self, eid: str) -> dict[str, Any]:
        return {k: read_attr(v) for k, v in self.group(eid).attrs.items()}

    def n_frames(self, eid: str) -> int:
        return int(self.group(eid)["time_s"].shape[0])

    def stream_names(self, eid: str) -> list[str]:
        g = self.group(eid)
        return list(g["streams"].keys()) if "streams" in g else []

    def label_names(self, eid: str, name: str) -> list[str]:
        return list(json_attr(self.group(eid)["labels"][name].attrs, "names", []))

    def time(self, eid: str) -> np.ndarray:
        return self.group(eid)["time_s"][()]

    def stream(self, eid: str, name: str, sl: slice | None = None) -> np.ndarray:
        d = self._dataset(eid, "streams", name)
        if d is None:
            raise SurgkitError(f"episode {eid!r} has no stream {name!r}", path=self.path, field=name)
        return d[sl] if sl is not None else d[()]

    def labels(self, eid: str, name: str, sl: slice | None = None) -> np.ndarray:
        d = self._dataset(eid, "labels", name)
        if d is None:
            raise SurgkitError(f"episode {eid!r} has no label stream {name!r}", path=self.path, field=name)
        return d[sl] if sl is not None else d[()]

    # -- splits
    def splits(self) -> list[str]:
        out: list[str] = []
        if "mask" not in self.h5:
            return out
        self.h5["mask"].visititems(lambda n, o: out.append(n) if isinstance(o, h5py.Dataset) else None)
        return sorted(out)

    def split(self, name: str) -> list[str]:
        """Episode ids of split ``name``. ``louo:U`` means ``louo/U/train``; ``louo:U/test`` its test set."""
        key = name
        if name.startswith("louo:"):
            rest = name[len("louo:"):]
            key = f"louo/{rest}" if "/" in rest else f"louo/{rest}/train"
        if "mask" not in self.h5 or key not in self.h5["mask"]:
            raise SurgkitError(f"no split {name!r}; the file has {self.splits()}", path=self.path, field="mask")
        return [s.decode() if isinstance(s, bytes) else str(s) for s in self.h5["mask"][key][()]]

    # -- whole episodes
    def load_episode(self, eid: str, *, images: bool = True, streams: Sequence[str] | None = None) -> Episode:
        g = self.group(eid)
        ep = Episode(id=eid, time_s=g["time_s"][()], attrs=self.episode_attrs(eid))
        if "streams" in g:
            for name, d in g["streams"].items():
                if streams is not None and name not in streams:
                    continue
                ep.streams[name] = d[()]
                ep.stream_attrs[name] = {k: json_attr(d.attrs, k) for k in d.attrs}
        if "labels" in g:
            for name, d in g["labels"].items():
                ep.labels[name] = d[()]
                ep.label_names[name] = list(json_attr(d.attrs, "names", []))
        if images and "images" in g:
            for cam, ig in g["images"].items():
                ep.images[cam] = ImageStream(
                    rgb=ig["rgb"][()],
                    depth_m=ig["depth_m"][()] if "depth_m" in ig else None,
                    frame_index=ig["frame_index"][()] if "frame_index" in ig else None,
                    time_s=ig["time_s"][()] if "time_s" in ig else None,
                    size_hw=ig["size_hw"][()] if "size_hw" in ig else None,
                    attrs={k: read_attr(v) for k, v in ig.attrs.items()},
                    files=[f.decode() if isinstance(f, bytes) else f for f in ig["files"][()]] if "files" in ig else None,
                )
        if "annotations" in g:
            ag = g["annotations"]
            a = Annotations(camera=str(read_attr(ag.attrs.get("camera", "main"))),
                            class_names=list(json_attr(ag.attrs, "class_names", [])),
                            keypoint_names=list(json_attr(ag.attrs, "keypoint_names", [])))
            if "boxes_xyxy_px" in ag:
                a.boxes_xyxy_px = ag["boxes_xyxy_px"][()]
                a.boxes_frame = ag["boxes_frame"][()]
                a.boxes_class = ag["boxes_class"][()]
            if "keypoints_px" in ag:
                a.keypoints_px = ag["keypoints_px"][()]
                a.keypoints_visible = ag["keypoints_visible"][()]
            ep.annotations = a
        return ep

    def episodes(self, ids: Sequence[str] | None = None, **kw: Any) -> Iterator[Episode]:
        for eid in (ids if ids is not None else self.episode_ids()):
            yield self.load_episode(eid, **kw)


def open_file(path: str | Path) -> SurgFile:
    """Open a surgkit file lazily (validated on first access)."""
    f = SurgFile(path)
    _ = f.h5  # fail early with a clear message in the calling process
    f.close()
    return f
