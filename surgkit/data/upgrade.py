"""``surgkit data upgrade``: convert a format-version-1 file to version 2.

Everything but the images is copied as it is (streams, labels, annotations, splits and all
attributes).  Each version-1 camera (one zero-padded ``rgb`` (M, H, W, 3) array) becomes a
version-2 ``stills`` camera: the valid region ``size_hw[m]`` of every frame is PNG-encoded, so the
pixels are kept exactly, and ``depth_m`` float metres become 16-bit PNGs in 0.1 mm units (a depth
above 6.5535 m, or NaN, is refused: see :func:`surgkit.data.image_codec.encode_depth`).  Frames
are converted one at a time, so memory does not grow with the number of images.  The output is
written atomically and an existing one is replaced only with ``force``.
"""
from __future__ import annotations

import datetime as _dt
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from surgkit.core.errors import SurgkitError
from surgkit.core.fileio import atomic_path, check_output
from surgkit.data.h5io import FORMAT_VERSION, open_h5, parse_format_version, read_attr
from surgkit.data.image_store import DENSE, ImageWriter, camera_kind

_V1_IMAGE_DATASETS = ("rgb", "depth_m", "frame_index", "time_s", "size_hw", "files")


def _upgrade_camera(src: h5py.Group, ep_dst: h5py.Group, cam: str, where: str) -> int:
    """Write the version-1 camera ``src`` as stills under ``ep_dst/images/<cam>``; return its image count."""
    rgb = src["rgb"]
    m = int(rgb.shape[0])
    size = (src["size_hw"][()].reshape(-1, 2) if "size_hw" in src
            else np.tile(np.array(rgb.shape[1:3]), (m, 1))).astype(np.int64)
    fi = src["frame_index"][()] if "frame_index" in src else np.full(m, -1, np.int64)
    t = src["time_s"][()] if "time_s" in src else None
    files = [str(read_attr(f)) for f in src["files"][()]] if "files" in src else None
    depth = src["depth_m"] if "depth_m" in src else None
    attrs = {k: read_attr(v) for k, v in src.attrs.items()}
    w = ImageWriter(ep_dst, cam, encoding="png", attrs=attrs)
    for i in range(m):
        h, wd = (int(v) for v in size[i])
        d = np.asarray(depth[i, :h, :wd]) if depth is not None else None
        w.add(rgb=np.asarray(rgb[i, :h, :wd]), depth_m=d, frame_index=int(fi[i]),
              time_s=float(t[i]) if t is not None else None, file=files[i] if files else None,
              where=f"{where}/images/{cam}[{i}]")
    g = w.finish()
    for name, obj in src.items():  # anything a reader added beside the standard datasets
        if name not in _V1_IMAGE_DATASETS and name not in g:
            src.copy(obj, g, name=name)
    return m


def _has_dense(h5: h5py.File) -> bool:
    for g in h5["episodes"].values():
        if isinstance(g, h5py.Group) and isinstance(g.get("images"), h5py.Group):
            if any(isinstance(ig, h5py.Group) and camera_kind(ig) == DENSE for ig in g["images"].values()):
                return True
    return False


def upgrade_file(path: str | Path, out: str | Path, *, force: bool = False) -> dict[str, Any]:
    """Convert the version-1 file ``path`` to a version-2 file ``out``.

    :param force: replace an existing ``out``.
    :returns: counts (``episodes``, ``cameras``, ``images``) and both file sizes in bytes.
    A version-2 file that still holds version-1 cameras (a merge of both versions) is
    upgraded too; one without any is refused.

    :raises SurgkitError: when ``path`` has nothing to upgrade or is not a surgkit file, or ``out`` exists.
    """
    path, out = Path(path), Path(out)
    check_output(out, force)
    n_eps = n_cams = n_imgs = 0
    with open_h5(path) as src:
        v = parse_format_version(src.attrs.get("format_version")) if "format_version" in src.attrs else None
        if v is None or "episodes" not in src:
            raise SurgkitError("not a surgkit file (no format_version attribute or /episodes)", path=path,
                               field="format_version")
        # a merge of version-1 and version-2 files says version 2 but may hold version-1 cameras
        if v == FORMAT_VERSION and not _has_dense(src):
            raise SurgkitError(f"already format version {FORMAT_VERSION}; nothing to upgrade", path=path,
                               field="format_version")
        if v not in (1, FORMAT_VERSION):
            raise SurgkitError(f"format_version {v} cannot be upgraded (only version 1)", path=path,
                               field="format_version")
        with atomic_path(out, force=force) as tmp, h5py.File(tmp, "w") as dst:
            for k, val in src.attrs.items():
                dst.attrs[k] = val
            dst.attrs["format_version"] = FORMAT_VERSION
            dst.attrs["upgraded_from"] = f"format_version {v}: {path.name}"
            dst.attrs["upgraded_utc"] = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
            for name, obj in src.items():
                if name != "episodes":
                    src.copy(obj, dst, name=name)
            eps = dst.create_group("episodes")
            for eid, g in src["episodes"].items():
                e = eps.create_group(eid)
                for k, val in g.attrs.items():
                    e.attrs[k] = val
                for name, obj in g.items():
                    if name != "images":
                        g.copy(obj, e, name=name)
                if "images" not in g:
                    n_eps += 1
                    continue
                imgs = e.create_group("images")
                for cam, ig in g["images"].items():
                    if camera_kind(ig) == DENSE:
                        n_imgs += _upgrade_camera(ig, e, cam, f"episodes/{eid}")
                    else:  # already version 2 (e.g. a merge of v1 and v2 files)
                        g["images"].copy(ig, imgs, name=cam)
                        n_imgs += int(ig["size_hw"].shape[0]) if "size_hw" in ig else 0
                    n_cams += 1
                n_eps += 1
    return {"input": str(path), "output": str(out), "episodes": n_eps, "cameras": n_cams, "images": n_imgs,
            "input_bytes": path.stat().st_size, "output_bytes": out.stat().st_size}
