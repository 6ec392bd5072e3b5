"""The surgkit HDF5 format, version 2 (see docs/FORMAT.md).

Layout::

    /                          attrs: format_version=2, source_kind, surgkit_version, created_utc
    /episodes/<id>/            attrs: user, trial, source_file, rate_hz, frame, operator?, task?, ...
        time_s                 (N,) float64, strictly increasing, seconds
        streams/<name>         (N,) or (N, D) float; attrs: unit, columns (JSON list), frame?
        labels/<name>          (N,) int16 codes; attrs: names (JSON list); -1 = unlabelled
        images/<camera>/       attrs: kind ("stills" | "video"), layout ("native" | "resized"), ...
            encoded            (M,) vlen uint8: each still's PNG or JPEG bytes (a source file's, unchanged)
            encoding           (M,) str "png" | "jpeg"
            size_hw            (M, 2) int32 (height, width) of each image
            frame_index        (M,) int64 index into time_s (or -1); time_s (M,) float64; files (M,) str
            depth              (M,) vlen uint8 16-bit PNGs; attrs depth_unit_m, depth_max_m   [optional]
            calibration/       K (3, 3), distortion (5,), T_frame_camera (4, 4)?; attrs width_px,
                               height_px, model, source                                    [optional]
            video, video_pts, video_key   one encoded container (kind "video", video_store.py)
        annotations/boxes_xyxy_px  (B, 4) float32, boxes_frame (B,) int64, boxes_class (B,) int16,
                                   attrs: class_names (JSON list), camera
        annotations/keypoints_px   (M, K, 2) float32, keypoints_visible (M, K) int8,
                                   attrs: keypoint_names (JSON list), camera
    /mask/<split>              (E,) variable-length str: episode ids (like robomimic's mask/)
    /mask/louo/<user>/train, /mask/louo/<user>/test   leave-one-user-out folds

Version-1 files (a padded ``rgb`` (M, H, W, 3) array per camera) still read; ``surgkit data
upgrade`` converts them (:mod:`surgkit.data.upgrade`).  Units are SI.  Pixel coordinates in
annotations carry ``_px`` in their name.

This module writes that layout (:class:`FileWriter`, :func:`write_file`; images one at a time
with :class:`~surgkit.data.image_store.ImageWriter`) and is the one import for the whole
format: it re-exports the episode dataclasses (:mod:`surgkit.data.episode`), the camera
geometry (:mod:`surgkit.data.camera_model`), the lazy, fork-safe reader :class:`SurgFile`
(:mod:`surgkit.data.surgfile`) and the attribute helpers (:mod:`surgkit.data.h5io`).
"""
from __future__ import annotations

import datetime as _dt
import json
from pathlib import Path
from typing import Any, Iterable, Sequence

import h5py
import numpy as np

from surgkit import __version__
from surgkit.core.errors import SurgkitError
from surgkit.core.fileio import atomic_path
from surgkit.data.episode import (UNLABELLED, Annotations, Episode, ImageStream, check_episode_id,
                                  check_unique_ids, duplicate_ids)
from surgkit.data.h5io import (FORMAT_VERSION, KNOWN_FORMAT_VERSIONS, STR_DTYPE, decode_json_value, json_attr,
                               open_h5, parse_format_version, read_attr)
from surgkit.data.camera_model import CameraGeometry
from surgkit.data.image_codec import decode_image, encode_depth, encode_image
from surgkit.data.image_store import ImageWriter
from surgkit.data.surgfile import SurgFile, open_file

__all__ = [
    "FORMAT_VERSION", "KNOWN_FORMAT_VERSIONS", "STR_DTYPE", "UNLABELLED",
    "Annotations", "Episode", "ImageStream", "check_episode_id", "check_unique_ids", "duplicate_ids",
    "decode_json_value", "json_attr", "open_h5", "parse_format_version", "read_attr",
    "FileWriter", "write_annotations", "write_episode", "write_file", "write_images", "write_split",
    "SurgFile", "open_file", "CameraGeometry", "ImageWriter", "decode_image", "encode_depth", "encode_image",
]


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


class FileWriter:
    """Write a surgkit HDF5 file episode by episode.

    Use as a context manager; the file appears at ``path`` only when the block exits
    without error (atomic rename).  To stream many images without holding them in memory,
    add the episode without them and fill ``images/<camera>`` with an
    :class:`~surgkit.data.image_store.ImageWriter` on the group :meth:`add_episode` returns.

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

    def add_episode(self, ep: Episode) -> h5py.Group:
        """Write ``ep`` and return its group (``/episodes/<id>``)."""
        assert self.h5 is not None, "use FileWriter as a context manager"
        return write_episode(self.h5, ep, level=self.level)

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
    """Write ``im`` as the still-image camera ``images/<camera>`` of episode group ``g``.

    Encoded bytes are stored as they are; pixel arrays are cropped to ``size_hw`` (when given)
    and encoded as ``im.image_encoding``.  ``level`` is unused: encoded images do not shrink
    under gzip.
    """
    n = im.n
    w = ImageWriter(g, camera, encoding=im.image_encoding, quality=im.jpeg_quality, geometry=im.geometry,
                    attrs=im.attrs)
    for name, arr in (("frame_index", im.frame_index), ("time_s", im.time_s), ("size_hw", im.size_hw),
                      ("files", im.files), ("encoding", im.encoding), ("depth_m", im.depth_m)):
        if arr is not None and len(arr) != n:
            raise SurgkitError(f"{name} has {len(arr)} entries for {n} images", field=f"images/{camera}/{name}")
    for i in range(n):
        size = tuple(int(v) for v in im.size_hw[i]) if im.size_hw is not None else None
        depth = np.asarray(im.depth_m[i]) if im.depth_m is not None else None
        kw = dict(frame_index=int(im.frame_index[i]) if im.frame_index is not None else -1,
                  time_s=float(im.time_s[i]) if im.time_s is not None else None,
                  file=im.files[i] if im.files is not None else None, where=f"images/{camera}[{i}]")
        if im.encoded is not None:
            w.add(data=bytes(im.encoded[i]), size_hw=size, depth_m=depth, **kw)
            continue
        rgb = np.asarray(im.rgb[i])
        if size is not None:
            if rgb.ndim < 2 or size[0] > rgb.shape[0] or size[1] > rgb.shape[1]:
                raise SurgkitError(f"size_hw {list(size)} is larger than the {rgb.shape} image",
                                   field=f"images/{camera}/size_hw[{i}]")
            rgb = rgb[:size[0], :size[1]]
            depth = depth[:size[0], :size[1]] if depth is not None else None
        w.add(rgb=rgb, depth_m=depth, **kw)
    return w.finish()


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
