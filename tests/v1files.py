"""Test helper: turn a version-2 file into the version-1 layout, as surgkit wrote it before version 2.

Version 1 stored each camera as one zero-padded ``rgb`` (M, H, W, 3) uint8 array (gzip, one chunk
per frame) with each image's valid region in ``size_hw``, and depth as ``depth_m`` (M, H, W)
float32 metres.  This decodes with OpenCV directly, not with surgkit's reader, so a test of the
reader or of ``data upgrade`` does not check surgkit against itself.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import h5py
import numpy as np


def to_v1(path: Path) -> dict[tuple[str, str], list[np.ndarray]]:
    """Rewrite ``path`` in place as format version 1; return {(episode, camera): [RGB image, ...]}."""
    images: dict[tuple[str, str], list[np.ndarray]] = {}
    with h5py.File(path, "r+") as h:
        h.attrs["format_version"] = 1
        for eid, g in h["episodes"].items():
            if "images" not in g:
                continue
            for cam, ig in g["images"].items():
                enc = [np.asarray(e) for e in ig["encoded"][()]]
                rgbs = [cv2.cvtColor(cv2.imdecode(e, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB) for e in enc]
                hmax = max(r.shape[0] for r in rgbs)
                wmax = max(r.shape[1] for r in rgbs)
                dense = np.zeros((len(rgbs), hmax, wmax, 3), np.uint8)
                for i, r in enumerate(rgbs):
                    dense[i, :r.shape[0], :r.shape[1]] = r
                ig.create_dataset("rgb", data=dense, chunks=(1, hmax, wmax, 3), compression="gzip")
                if "depth" in ig:
                    unit = float(ig["depth"].attrs["depth_unit_m"])
                    dm = np.zeros((len(rgbs), hmax, wmax), np.float32)
                    for i, e in enumerate(ig["depth"][()]):
                        q = cv2.imdecode(np.asarray(e), cv2.IMREAD_UNCHANGED)
                        dm[i, :q.shape[0], :q.shape[1]] = q * unit
                    del ig["depth"]
                    ig.create_dataset("depth_m", data=dm, chunks=(1, hmax, wmax), compression="gzip")
                for name in ("encoded", "encoding", "calibration"):
                    if name in ig:
                        del ig[name]
                for a in ("kind", "jpeg_quality"):
                    if a in ig.attrs:
                        del ig.attrs[a]
                ig.attrs["layout"] = "padded" if len({r.shape for r in rgbs}) > 1 else "native"
                images[(eid, cam)] = rgbs
    return images
