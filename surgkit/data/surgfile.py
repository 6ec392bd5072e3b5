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
