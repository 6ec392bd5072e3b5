"""Images as stored in format version 2: the append-style writer and the per-image readers.

A camera group ``images/<camera>/`` holds one of three layouts (docs/FORMAT.md):

* ``stills`` (v2, attribute ``kind="stills"``): ``encoded`` (M,) vlen uint8, each image's PNG or
  JPEG bytes, ``encoding`` (M,) str, ``size_hw`` (M, 2), optional ``depth`` (M,) vlen uint8
  16-bit PNGs in ``depth_unit_m`` units;
* ``video`` (v2, ``kind="video"``): one encoded container, decoded by
  :mod:`surgkit.data.video_store`;
* ``dense`` (version 1, no ``kind``): ``rgb`` (M, H, W, 3) uint8 zero-padded frames whose valid
  region is ``size_hw``, optional ``depth_m`` (M, H, W) float32.

The layout is read from each camera group, not from the file's ``format_version``, so a merge
of version-1 and version-2 files reads correctly.  Decoding uses OpenCV (``cv2.imdecode``:
colour images to RGB, 16-bit depth PNGs unchanged).
"""
from __future__ import annotations

import json
from typing import Any, Iterator, Sequence

import h5py
import numpy as np

from surgkit.core.errors import SurgkitError
from surgkit.data.camera_model import CameraGeometry, read_geometry, write_geometry
from surgkit.data.h5io import STR_DTYPE, read_attr
from surgkit.data.image_codec import (DEFAULT_JPEG_QUALITY, DEPTH_UNIT_M, ENCODINGS, decode_depth, decode_image,
                                      encode_depth, encode_image, header_size_hw, sniff_encoding)

KINDS = ("stills", "video")
DENSE = "dense"  # version 1's padded (M, H, W, 3) array
_VLEN_U8 = h5py.vlen_dtype(np.uint8)


class ImageWriter:
    """Append still images to ``images/<camera>`` of an open episode group, one at a time.

    Every image is written to the file when added, so memory does not grow with the number of
    images (only its size, time and name are kept until :meth:`finish`).

    :param encoding: how pixel arrays are encoded (``png`` lossless, or ``jpeg``).
    :param quality: JPEG quality of encoded arrays (default 95).
    :param geometry: the camera's intrinsics (and extrinsics), stored in ``calibration/``.
    :param attrs: further camera-group attributes (``color``, ``label_format``, ``layout``...).
    :param chunk: entries per HDF5 chunk of the index datasets.
    """

    def __init__(self, ep_group: h5py.Group, camera: str, *, encoding: str = "png", quality: int | None = None,
                 geometry: CameraGeometry | None = None, attrs: dict[str, Any] | None = None,
                 depth_unit_m: float = DEPTH_UNIT_M, chunk: int = 64):
        if not camera or "/" in camera:
            raise SurgkitError(f"invalid camera name {camera!r}", field="camera")
        if encoding not in ENCODINGS:
            raise SurgkitError(f"unknown image encoding {encoding!r}; expected one of {list(ENCODINGS)}",
                               field="encoding")
        if quality is not None:
            encode_image(np.zeros((1, 1, 3), np.uint8), encoding, quality)  # checks the quality now
        imgs = ep_group.require_group("images")
        if camera in imgs:
            raise SurgkitError(f"episode already has images/{camera}", path=ep_group.file.filename,
                               field=f"images/{camera}")
        self.g = imgs.create_group(camera)
        self.encoding, self.quality, self.unit = encoding, quality, float(depth_unit_m)
        # "kind" is this writer's to set; a version-1 "padded" layout is native once cropped
        self.attrs = {k: v for k, v in (attrs or {}).items() if k != "kind"}
        if self.attrs.get("layout") == "padded":
            self.attrs["layout"] = "native"
        self.geometry, self.chunk = geometry, int(chunk)
        self.enc = self.g.create_dataset("encoded", shape=(0,), maxshape=(None,), dtype=_VLEN_U8, chunks=(chunk,))
        self.depth: h5py.Dataset | None = None
        self.n = 0
        self._encodings: list[str] = []
        self._sizes: list[tuple[int, int]] = []
        self._files: list[str] = []
        self._fi: list[int] = []
        self._t: list[float | None] = []
        self.encoded_arrays = 0

    def add(self, *, data: bytes | None = None, rgb: np.ndarray | None = None, size_hw: Sequence[int] | None = None,
            depth_m: np.ndarray | None = None, file: str | None = None, frame_index: int = -1,
            time_s: float | None = None, where: Any = None, depth_where: Any = None) -> int:
        """Add one image: its encoded PNG/JPEG ``data`` (stored as given), or ``rgb`` pixels (encoded).

        :param size_hw: the image's (height, width) when the caller already read it from the header.
        :param depth_m: (H, W) depth in metres for this image (given for all images or none).
        :param where: the source file, named in errors.
        :param depth_where: the depth map's source file, named in depth errors (default ``where``).
        :returns: the image's index.
        """
        where = where if where is not None else file
        if (data is None) == (rgb is None):
            raise SurgkitError("give an image's encoded bytes or its pixels, not both or neither", path=where)
        if data is not None:
            enc = sniff_encoding(data)
            if enc is None:
                raise SurgkitError("only PNG and JPEG bytes are stored as they are; decode others and pass pixels",
                                   path=where, field="encoding")
            hw = tuple(int(v) for v in size_hw) if size_hw is not None else header_size_hw(data, where)
            buf = np.frombuffer(data, dtype=np.uint8)
        else:
            a = np.asarray(rgb)
            buf = np.frombuffer(encode_image(a, self.encoding, self.quality), dtype=np.uint8)
            enc, hw = self.encoding, (int(a.shape[0]), int(a.shape[1]))
            self.encoded_arrays += 1
        if depth_m is not None:
            d = np.asarray(depth_m)
            if d.shape != hw:
                raise SurgkitError(f"depth has shape {d.shape}, the image is {hw}", path=where, field="shape")
            if self.depth is None:
                if self.n:
                    raise SurgkitError("depth given for this image but not for the earlier ones", path=where)
                self.depth = self.g.create_dataset("depth", shape=(0,), maxshape=(None,), dtype=_VLEN_U8,
                                                   chunks=(self.chunk,))
            dw = depth_where if depth_where is not None else where
            self._append(self.depth, np.frombuffer(encode_depth(d, self.unit, dw), dtype=np.uint8))
        elif self.depth is not None:
            raise SurgkitError("no depth given for this image but for the earlier ones", path=where)
        self._append(self.enc, buf)
        self._encodings.append(enc)
        self._sizes.append(hw)  # type: ignore[arg-type]
        self._files.append(file or "")
        self._fi.append(int(frame_index))
        self._t.append(None if time_s is None else float(time_s))
        self.n += 1
        return self.n - 1

    def _append(self, ds: h5py.Dataset, buf: np.ndarray) -> None:
        if self.n >= ds.shape[0]:
            ds.resize(self.n + self.chunk, axis=0)  # grown a chunk at a time, trimmed in finish()
        ds[self.n] = buf

    def finish(self) -> h5py.Group:
        """Write the per-image index datasets and attributes; returns the camera group."""
        g, m = self.g, self.n
        self.enc.resize(m, axis=0)
        if self.depth is not None:
            self.depth.resize(m, axis=0)
            self.depth.attrs["depth_unit_m"] = self.unit
            self.depth.attrs["depth_max_m"] = 65535 * self.unit
        g.create_dataset("encoding", data=np.array(self._encodings, dtype=object), dtype=STR_DTYPE)
        g.create_dataset("size_hw", data=np.asarray(self._sizes, dtype=np.int32).reshape(m, 2))
        g.create_dataset("frame_index", data=np.asarray(self._fi, dtype=np.int64))
        given = [t is not None for t in self._t]
        if any(given):
            if not all(given):
                raise SurgkitError(f"time_s given for {sum(given)} of {m} images; give it for all or none",
                                   field=f"images/{g.name.rsplit('/', 1)[-1]}/time_s")
            g.create_dataset("time_s", data=np.asarray(self._t, dtype=np.float64))
        if any(self._files):
            g.create_dataset("files", data=np.array(self._files, dtype=object), dtype=STR_DTYPE)
        attrs = {"kind": "stills", "layout": "native", **self.attrs}
        if self.encoded_arrays and self.encoding == "jpeg":
            attrs["jpeg_quality"] = DEFAULT_JPEG_QUALITY if self.quality is None else int(self.quality)
        for k, v in attrs.items():
            g.attrs[k] = v if not isinstance(v, (list, tuple, dict)) else json.dumps(v)
        if self.geometry is not None:
            write_geometry(g, self.geometry)
        return g


# -- reading one camera group ------------------------------------------------------------------------

def camera_kind(ig: h5py.Group) -> str:
    """``stills``, ``video`` or ``dense`` (version 1) for a camera group."""
    kind = read_attr(ig.attrs.get("kind", ""))
    if kind in KINDS:
        return str(kind)
    if "rgb" in ig:
        return DENSE
    raise SurgkitError(f"camera group has neither a known 'kind' attribute (got {kind!r}) nor a version-1 'rgb'",
                       path=ig.file.filename, field=ig.name)


def n_images(ig: h5py.Group) -> int:
    kind = camera_kind(ig)
    if kind == "stills":
        return int(ig["encoded"].shape[0])
    if kind == DENSE:
        return int(ig["rgb"].shape[0])
    return int(ig["size_hw"].shape[0]) if "size_hw" in ig else int(ig["video_pts"].shape[0])


def image_sizes(ig: h5py.Group) -> np.ndarray:
    """(M, 2) int (height, width) of every image as it decodes."""
    if "size_hw" in ig:
        return np.asarray(ig["size_hw"][()], dtype=np.int64).reshape(-1, 2)
    rgb = ig["rgb"]  # version 1 without size_hw: every frame fills the stored array
    return np.tile(np.array(rgb.shape[1:3], dtype=np.int64), (rgb.shape[0], 1))


def depth_unit_m(ig: h5py.Group) -> float | None:
    """Metres per stored depth unit (None without depth; 0 for version 1's float metres)."""
    if "depth" in ig:
        return float(read_attr(ig["depth"].attrs.get("depth_unit_m", DEPTH_UNIT_M)))
    return None


def camera_geometry(ig: h5py.Group) -> CameraGeometry | None:
    return read_geometry(ig, depth_unit_m(ig))


def check_index(ig: h5py.Group, i: int, m: int) -> int:
    if isinstance(i, (bool, np.bool_)) or not isinstance(i, (int, np.integer)) or not 0 <= int(i) < m:
        raise SurgkitError(f"image index {i!r} outside [0, {m})", path=ig.file.filename, field=ig.name)
    return int(i)


def read_image_bytes(ig: h5py.Group, i: int) -> tuple[bytes, str]:
    """The stored bytes of still ``i`` and their encoding."""
    if camera_kind(ig) != "stills":
        raise SurgkitError(f"camera holds {camera_kind(ig)} frames, not encoded stills", path=ig.file.filename,
                           field=ig.name)
    i = check_index(ig, i, int(ig["encoded"].shape[0]))
    enc = ig["encoding"][i]
    return ig["encoded"][i].tobytes(), enc.decode() if isinstance(enc, bytes) else str(enc)


def read_image(ig: h5py.Group, i: int, video: Any = None) -> np.ndarray:
    """Image ``i`` decoded to RGB uint8 (H, W, 3) at its own size.

    :param video: an open ``VideoReader`` for a video camera (the caller caches it).
    """
    kind = camera_kind(ig)
    if kind == "stills":
        data, _ = read_image_bytes(ig, i)
        return decode_image(data, where=f"{ig.file.filename}: {ig.name}[{i}]")
    if kind == DENSE:
        i = check_index(ig, i, int(ig["rgb"].shape[0]))
        h, w = image_sizes(ig)[i]
        return np.asarray(ig["rgb"][i, :h, :w])
    if video is None:
        from surgkit.data.video_store import VideoReader  # helper module for the video layout

        video = VideoReader(ig)
    return video.frame(check_index(ig, i, n_images(ig)))


def read_depth(ig: h5py.Group, i: int) -> np.ndarray | None:
    """Depth of image ``i`` in float32 metres (0 = no depth), or None when the camera has none."""
    if "depth" in ig:
        i = check_index(ig, i, int(ig["depth"].shape[0]))
        return decode_depth(ig["depth"][i], depth_unit_m(ig) or DEPTH_UNIT_M, where=f"{ig.file.filename}: "
                                                                                    f"{ig.name}/depth[{i}]")
    if "depth_m" in ig:  # version 1: float metres, padded like rgb
        i = check_index(ig, i, int(ig["depth_m"].shape[0]))
        h, w = image_sizes(ig)[i]
        return np.asarray(ig["depth_m"][i, :h, :w], dtype=np.float32)
    return None


class StoredImages(Sequence):
    """The images of one camera of a file, decoded one at a time on indexing (``len``, ``[i]``, iteration).

    :param what: ``rgb`` (decoded RGB), ``encoded`` (stored bytes) or ``depth`` (metres).
    """

    def __init__(self, f: Any, eid: str, camera: str, what: str = "rgb"):
        self.f, self.eid, self.camera, self.what = f, eid, camera, what
        self._n = f.n_images(eid, camera)

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, i: Any) -> Any:
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(self._n))]
        if isinstance(i, (int, np.integer)) and -self._n <= i < 0:
            i = self._n + int(i)
        if self.what == "rgb":
            return self.f.image(self.eid, self.camera, i)
        if self.what == "encoded":
            return self.f.image_bytes(self.eid, self.camera, i)[0]
        return self.f.depth(self.eid, self.camera, i)

    def __iter__(self) -> Iterator[Any]:
        for i in range(self._n):
            yield self[i]

    def __repr__(self) -> str:
        return f"StoredImages({self.f.path.name}, {self.eid}/{self.camera}, {self.what}, n={self._n})"


class CameraReader:
    """One camera group opened once for many reads: what :func:`read_image`, :func:`read_image_bytes`
    and :func:`read_depth` look up on every call (the kind, the datasets, the encodings, the depth
    unit) is looked up here once. h5py's attribute and dataset lookups cost more than decoding a
    128 px PNG, so a dataset that reads thousands of images keeps one of these per camera."""

    def __init__(self, ig: h5py.Group):
        self.ig, self.kind, self.where = ig, camera_kind(ig), f"{ig.file.filename}: {ig.name}"
        self.n = n_images(ig)
        self._video: Any = None
        if self.kind == "stills":
            self._encoded = ig["encoded"]
            self._encoding = [read_attr(e) for e in ig["encoding"][()]]
        self._depth = ig["depth"] if "depth" in ig else None
        self._unit = depth_unit_m(ig) if self._depth is not None else None

    def image_bytes(self, i: int) -> tuple[bytes, str]:
        if self.kind != "stills":
            return read_image_bytes(self.ig, i)  # raises the one-line error
        i = check_index(self.ig, i, self.n)
        return self._encoded[i].tobytes(), str(self._encoding[i])

    def image(self, i: int) -> np.ndarray:
        if self.kind == "stills":
            return decode_image(self.image_bytes(i)[0], where=f"{self.where}[{i}]")
        if self.kind == "video" and self._video is None:
            from surgkit.data.video_store import VideoReader  # only video files need PyAV

            self._video = VideoReader(self.ig)
        return read_image(self.ig, i, video=self._video)

    def depth(self, i: int) -> np.ndarray | None:
        if self._depth is None:
            return read_depth(self.ig, i)  # version 1's float metres, or None
        i = check_index(self.ig, i, int(self._depth.shape[0]))
        return decode_depth(self._depth[i], self._unit or DEPTH_UNIT_M, where=f"{self.where}/depth[{i}]")
