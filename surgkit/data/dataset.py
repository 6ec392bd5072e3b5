"""Torch datasets over surgkit files: windows of k steps or single frames.

The file is opened lazily, once per process (see :class:`SurgFile`), so a dataset
built in the parent can be used by forked DataLoader workers.  Streams are read
per episode on first use and cached in that process: the camera and gesture
sets are small enough (1M frames x 9 floats = 72 MB) that this beats chunked
HDF5 reads by a wide margin.
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from surgkit.data.format import SurgFile


def concat_streams(f: SurgFile, eid: str, streams: Sequence[str]) -> np.ndarray:
    """(N, sum D) float32 of the named streams side by side."""
    cols = []
    for s in streams:
        a = f.stream(eid, s)
        cols.append(a.reshape(len(a), -1).astype(np.float32))
    return np.concatenate(cols, axis=1)


class WindowDataset:
    """Windows ``x[t-k+1 .. t]`` of the named streams, for every valid end index t.

    :param path: surgkit HDF5 file.
    :param episodes: episode ids to draw from.
    :param streams: stream names, concatenated along features.
    :param window: window length k (1 gives single frames).
    :param label: optional label stream; the target is its code at t.
    :param stride: step between window ends.
    :param transform: optional ``fn(window, episode_id, t) -> sample``.
    """

    def __init__(self, path: str | Path, episodes: Sequence[str], streams: Sequence[str], window: int = 1, *,
                 label: str | None = None, stride: int = 1, transform: Callable | None = None):
        self.file = SurgFile(path)
        self.episodes = list(episodes)
        self.streams = list(streams)
        self.window = int(window)
        self.label = label
        self.transform = transform
        index = []
        for i, eid in enumerate(self.episodes):
            n = self.file.n_frames(eid)
            ends = np.arange(self.window - 1, n, stride)
            index.append(np.stack([np.full(len(ends), i), ends], 1))
        self.index = np.concatenate(index) if index else np.zeros((0, 2), dtype=np.int64)
        self.file.close()  # nothing open before a fork
        self._cache: dict[int, tuple[np.ndarray, np.ndarray | None]] = {}

    def __getstate__(self) -> dict:
        d = dict(self.__dict__)
        d["_cache"] = {}
        return d

    def __len__(self) -> int:
        return int(len(self.index))

    def _episode(self, i: int) -> tuple[np.ndarray, np.ndarray | None]:
        if i not in self._cache:
            eid = self.episodes[i]
            x = concat_streams(self.file, eid, self.streams)
            y = self.file.labels(eid, self.label).astype(np.int64) if self.label else None
            self._cache[i] = (x, y)
        return self._cache[i]

    def __getitem__(self, j: int):
        i, t = (int(v) for v in self.index[j])
        x, y = self._episode(i)
        w = x[t - self.window + 1: t + 1]
        if self.transform is not None:
            return self.transform(w, self.episodes[i], t)
        return (w, y[t]) if y is not None else w
