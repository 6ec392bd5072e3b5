"""Reading demonstrations for the drilling models, and the period T of the helix.

A demonstration (``synth drilling``, docs/DRILLING.md) holds per tick ``i`` the side image
``x_i`` (``images/side``), the commanded burr centre ``a_i`` (``streams/action_m``) and the
measured one ``b_i`` (``streams/burr_m``).  :func:`load_demos` reads them whole into memory
(110 demonstrations of ~290 ticks: 380 MB of uint8 images), checking that the images and the
actions have the same length.

The period T of seed 003's helix (Fig. 2: ``z_{t+iT}``, one revolution of the burr) is taken
from the demonstrations, not from the expert's settings: :func:`estimate_period` is the first
peak of the autocorrelation of the burr's angle about the window's centre, ``cos(phi)`` and
``sin(phi)`` together, pooled over every demonstration and rounded to whole ticks.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from surgkit.core.errors import SurgkitError

CAMERA = "side"


@dataclass
class Demos:
    """Demonstrations in memory: one entry per episode.

    :param ids: episode ids.
    :param images: (N_e, H, W, 3) uint8 per episode.
    :param actions: (N_e, 3) commanded burr centre a_i, m (scene frame).
    :param burr: (N_e, 3) measured burr centre b_i, m.
    :param path: the file they came from.
    """

    ids: list[str]
    images: list[np.ndarray]
    actions: list[np.ndarray]
    burr: list[np.ndarray]
    path: str

    @property
    def n_frames(self) -> int:
        return int(sum(len(a) for a in self.actions))


def load_demos(path: str | Path, episodes: Sequence[str] | None = None, *, images: bool = True) -> Demos:
    """Read ``episodes`` (default: all) of a drilling demonstration file.

    :raises SurgkitError: no such file, an episode without ``action_m`` or ``images/side``, or
        images and actions of different lengths (one line naming the file and the episode).
    """
    from surgkit.data.surgfile import open_file

    p = Path(path)
    if not p.exists():
        raise SurgkitError("no such file", path=p)
    out = Demos([], [], [], [], str(p))
    with open_file(p) as f:
        ids = list(episodes) if episodes else f.episode_ids()
        known = set(f.episode_ids())
        for eid in ids:
            if eid not in known:
                raise SurgkitError(f"no episode {eid!r}", path=p, field="--episode")
            if "action_m" not in f.stream_names(eid):
                raise SurgkitError("no streams/action_m (not a drilling demonstration)", path=p, field=eid)
            a = np.asarray(f.stream(eid, "action_m"), np.float64)
            if a.ndim != 2 or a.shape[1] != 3:
                raise SurgkitError(f"action_m must be (N, 3), got {a.shape}", path=p, field=f"{eid}/action_m")
            b = np.asarray(f.stream(eid, "burr_m"), np.float64) if "burr_m" in f.stream_names(eid) else a.copy()
            if images:
                if CAMERA not in f.cameras(eid):
                    raise SurgkitError(f"no images/{CAMERA}", path=p, field=eid)
                m = f.n_images(eid, CAMERA)
                if m != len(a):
                    raise SurgkitError(f"{m} images but {len(a)} actions: images and actions must have the same "
                                       "length", path=p, field=f"{eid}/images/{CAMERA}")
                x = np.stack([f.image(eid, CAMERA, i) for i in range(m)]) if m else np.zeros((0, 64, 64, 3), np.uint8)
                out.images.append(x)
            out.ids.append(eid)
            out.actions.append(a)
            out.burr.append(b)
    if not out.ids:
        raise SurgkitError("no episodes", path=p)
    return out


def burr_angle(xy: np.ndarray) -> np.ndarray:
    """Angle of the burr about the window's centre (the scene's z axis), rad."""
    xy = np.asarray(xy, float)
    return np.arctan2(xy[:, 1], xy[:, 0])


def estimate_period(paths: Sequence[np.ndarray], max_lag: int | None = None) -> int:
    """The helix's period T in ticks: first peak of the pooled autocorrelation of (cos, sin) of the angle.

    Each path is (N, >= 2) positions (x, y first).  The autocorrelation at lag k is the mean of
    ``cos(phi_i) cos(phi_{i+k}) + sin(phi_i) sin(phi_{i+k}) = cos(phi_{i+k} - phi_i)`` over every
    pair of every path, so it is 1 at a whole revolution whatever the speed variation and pauses.

    :param max_lag: largest lag looked at (default: the shortest path's length - 1).
    :raises SurgkitError: when no peak exists within the paths (a period longer than the episode).
    """
    paths = [np.asarray(p, float) for p in paths if len(p) > 2]
    if not paths:
        raise SurgkitError("no demonstration long enough to estimate the period T", field="period")
    n_min = min(len(p) for p in paths)
    max_lag = n_min - 1 if max_lag is None else min(max_lag, n_min - 1)
    ac = np.zeros(max_lag + 1)
    for k in range(max_lag + 1):
        vals = [np.cos(burr_angle(p[k:]) - burr_angle(p[: len(p) - k])) for p in paths]
        ac[k] = float(np.mean(np.concatenate(vals)))
    # the first local maximum after the autocorrelation first turns negative (past the half turn)
    neg = np.nonzero(ac < 0)[0]
    start = int(neg[0]) if len(neg) else max_lag
    for k in range(max(start, 1), max_lag):
        if ac[k] >= ac[k - 1] and ac[k] >= ac[k + 1] and ac[k] > 0.5:
            return int(k)
    raise SurgkitError(f"no period found within {max_lag} ticks (the autocorrelation of the burr's angle never "
                       "returns): the period T is longer than the episode", field="period")


def check_period(T: int, lengths: Sequence[int], path: str | Path | None = None) -> int:
    """``T`` itself, after checking that every episode is longer than one period."""
    if T < 2:
        raise SurgkitError(f"the period T must be at least 2 ticks, got {T}", path=path, field="period")
    short = min(lengths) if lengths else 0
    if T >= short:
        raise SurgkitError(f"the period T = {T} ticks is longer than the episode ({short} ticks)", path=path,
                           field="period")
    return int(T)
