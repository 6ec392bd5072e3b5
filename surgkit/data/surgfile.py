"""Reading a surgkit HDF5 file: :class:`SurgFile` and :func:`open_file`.

Files are opened lazily: :class:`SurgFile` holds a path and opens h5py only on
first access *in the current process*, so an instance created before a
DataLoader forks is safe to use inside the workers.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Iterator, Sequence

import h5py
import numpy as np

from surgkit.core.errors import SurgkitError
from surgkit.data import image_store
from surgkit.data.camera_model import CameraGeometry
from surgkit.data.episode import Annotations, Episode, ImageStream
from surgkit.data.h5io import FORMAT_VERSION, KNOWN_FORMAT_VERSIONS, json_attr, open_h5, parse_format_version, read_attr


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
            eps = h5["episodes"] if "episodes" in h5 else None
            if not isinstance(eps, h5py.Group) or eid not in eps:
                raise SurgkitError(f"no episode {eid!r}", path=self.path, field="episode")
            g = eps[eid]
            if not isinstance(g, h5py.Group):
                raise SurgkitError(f"is a {type(g).__name__}, expected an episode group", path=self.path,
                                   field=f"episodes/{eid}")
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

    # -- images (per image; see surgkit.data.image_store for the layouts)
    def cameras(self, eid: str) -> list[str]:
        """Camera names of episode ``eid`` (``images/<camera>``), in stored order."""
        g = self.group(eid)
        return list(g["images"].keys()) if "images" in g else []

    def camera_group(self, eid: str, camera: str) -> h5py.Group:
        key = (eid, "images", camera)
        ig = self._nodes.get(key)
        if ig is None:
            g = self.group(eid)
            if "images" not in g or camera not in g["images"]:
                raise SurgkitError(f"episode {eid!r} has no camera {camera!r}; it has {self.cameras(eid)}",
                                   path=self.path, field="camera")
            ig = self._nodes[key] = g["images"][camera]
        return ig

    def camera_kind(self, eid: str, camera: str) -> str:
        """``stills``, ``video`` or ``dense`` (a version-1 padded array)."""
        return image_store.camera_kind(self.camera_group(eid, camera))

    def n_images(self, eid: str, camera: str) -> int:
        return image_store.n_images(self.camera_group(eid, camera))

    def image_sizes(self, eid: str, camera: str) -> np.ndarray:
        """(M, 2) (height, width) of every image of ``camera``, as decoded."""
        return image_store.image_sizes(self.camera_group(eid, camera))

    def camera_reader(self, eid: str, camera: str) -> image_store.CameraReader:
        """The camera's :class:`~surgkit.data.image_store.CameraReader`, opened once per file handle."""
        key = (eid, "reader", camera)
        r = self._nodes.get(key)
        if r is None:
            r = self._nodes[key] = image_store.CameraReader(self.camera_group(eid, camera))
        return r

    def image(self, eid: str, camera: str, i: int) -> np.ndarray:
        """Image ``i`` of ``camera`` as RGB uint8 (H, W, 3) at its own size (a still decoded, a video
        frame decoded, or a version-1 frame cropped to its ``size_hw``)."""
        return self.camera_reader(eid, camera).image(i)

    def image_bytes(self, eid: str, camera: str, i: int) -> tuple[bytes, str]:
        """The stored bytes of still ``i`` (the source file's, for an ingested folder) and ``png``/``jpeg``."""
        return self.camera_reader(eid, camera).image_bytes(i)

    def depth(self, eid: str, camera: str, i: int) -> np.ndarray | None:
        """Depth of image ``i`` as float32 metres (H, W), 0 where there is none; None without depth."""
        return self.camera_reader(eid, camera).depth(i)

    def camera_geometry(self, eid: str, camera: str) -> CameraGeometry | None:
        """The camera's intrinsics, distortion, extrinsics and depth unit, or None when not stored."""
        return image_store.camera_geometry(self.camera_group(eid, camera))

    def image_stream(self, eid: str, camera: str) -> ImageStream:
        """An :class:`ImageStream` whose ``rgb`` (and ``encoded``, ``depth_m``) decode one image per index."""
        ig = self.camera_group(eid, camera)
        kind = image_store.camera_kind(ig)

        def small(name: str) -> np.ndarray | None:
            return ig[name][()] if name in ig else None

        has_depth = "depth" in ig or "depth_m" in ig
        return ImageStream(
            rgb=image_store.StoredImages(self, eid, camera, "rgb"),
            depth_m=image_store.StoredImages(self, eid, camera, "depth") if has_depth else None,
            encoded=image_store.StoredImages(self, eid, camera, "encoded") if kind == "stills" else None,
            encoding=[read_attr(e) for e in ig["encoding"][()]] if kind == "stills" else None,
            frame_index=small("frame_index"), time_s=small("time_s"), size_hw=self.image_sizes(eid, camera),
            attrs={k: read_attr(v) for k, v in ig.attrs.items()},
            files=[read_attr(f) for f in ig["files"][()]] if "files" in ig else None,
            geometry=self.camera_geometry(eid, camera), kind=kind)

    def annotations(self, eid: str) -> Annotations | None:
        """Boxes and keypoints of episode ``eid``, or None when it has none."""
        g = self.group(eid)
        if "annotations" not in g:
            return None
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
        return a

    # -- whole episodes
    def load_episode(self, eid: str, *, images: bool = True, streams: Sequence[str] | None = None) -> Episode:
        """Episode ``eid`` in memory: time, streams, labels and annotations are read now.

        Images are not: each camera's :class:`ImageStream` holds lazy sequences that decode one
        image per index (``ep.images[cam].rgb[i]``), so a large image episode loads in constant
        memory.  For many images prefer :meth:`image` directly.

        :param images: include the cameras (lazily); False leaves ``images`` empty.
        :param streams: only these streams (default all).
        """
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
        if images:
            for cam in self.cameras(eid):
                ep.images[cam] = self.image_stream(eid, cam)
        ep.annotations = self.annotations(eid)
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
