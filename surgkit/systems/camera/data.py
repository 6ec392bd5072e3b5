"""Data access for the seed 000 camera networks: episodes, splits, GRU rows and segments.

Each episode holds ``psm1_tip_m``, ``psm2_tip_m`` and ``ecm_tip_m`` (N, 3) at 100 Hz in
one frame. The dense net maps the tools at t to the ECM at t. The GRU reads rows
``[psm1(k), psm2(k), ecm(k-1)]`` (tools up to t, ECM up to t-1) and predicts ``ecm(t)``
as a residual from ``ecm(t-1)`` (see :mod:`surgkit.systems.camera.models.gru`). Every
episode is padded at its start with copies of its first row, so there is a prediction
from the first tick on (the paper's GRU was blind for 72 frames while its buffer filled;
the streaming and windowed policies prime the same way).

Splits are by episode (``train``/``valid`` 70:20:10 for dense, ``gru/train``/``gru/valid``
60:30:10 for the GRU, read from the file; a file without splits is split by episode with
the run's seed), seed 000 §3.3-3.4.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from surgkit.core.errors import SurgkitError
from surgkit.systems.camera.teacher import CTX_COLS, expert_context

TOOLS = ("psm1_tip_m", "psm2_tip_m")
ECM = "ecm_tip_m"
SPLIT_FRACTIONS = {"dense": (0.7, 0.2, 0.1), "gru": (0.6, 0.3, 0.1)}  # seed 000 §3.3, §3.4
DEFAULT_SPLITS = {"dense": ("train", "valid", "test"), "gru": ("gru/train", "gru/valid", "gru/test")}


@dataclass
class CameraEpisode:
    """One episode's camera streams (m, one frame), its operator and extras.

    :param id: episode id in the file.
    :param psm1: (N, 3) tool tip.
    :param psm2: (N, 3) tool tip.
    :param ecm: (N, 3) measured ECM tip.
    :param operator: who drove the camera (``autocamera``, ``joystick``, ...).
    :param rate_hz: sample rate.
    :param streams: optional extra streams by name (``ecm_cmd_m``, ``teacher_active``).
    :param attrs: the episode's attributes.
    """

    id: str
    psm1: np.ndarray
    psm2: np.ndarray
    ecm: np.ndarray
    operator: str = ""
    rate_hz: float = 100.0
    streams: dict[str, np.ndarray] = field(default_factory=dict)
    attrs: dict[str, Any] = field(default_factory=dict)

    @property
    def n(self) -> int:
        return len(self.ecm)


def _xyz(f, eid: str, name: str) -> np.ndarray:
    a = np.asarray(f.stream(eid, name), dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise SurgkitError(f"episode {eid!r}: expected shape (N, 3), got {a.shape}", path=f.path, field=name)
    if not np.all(np.isfinite(a)):
        bad = int(np.argmax(~np.isfinite(a).all(1)))
        raise SurgkitError(f"episode {eid!r}: non-finite value at row {bad}", path=f.path, field=name)
    return a


def load_episodes(path: str | Path, ids: Sequence[str] | None = None, extras: Sequence[str] = ()) -> list[CameraEpisode]:
    """Read the camera streams of ``ids`` (all episodes if None), validated: (N, 3), finite, equal lengths.

    :param path: surgkit HDF5 file.
    :param ids: episode ids, in the order wanted.
    :param extras: further streams to read where an episode has them.
    """
    from surgkit.data.format import open_file

    f = open_file(path)
    try:
        eps = []
        for eid in (ids if ids is not None else f.episode_ids()):
            p1, p2, e = _xyz(f, eid, TOOLS[0]), _xyz(f, eid, TOOLS[1]), _xyz(f, eid, ECM)
            if not (len(p1) == len(p2) == len(e)) or len(e) < 2:
                raise SurgkitError(f"episode {eid!r}: streams have {len(p1)}, {len(p2)}, {len(e)} rows "
                                   "(need equal lengths >= 2)", path=f.path, field=ECM)
            attrs = f.episode_attrs(eid)
            names = f.stream_names(eid)
            ex = {s: np.asarray(f.stream(eid, s)) for s in extras if s in names}
            eps.append(CameraEpisode(eid, p1, p2, e, operator=str(attrs.get("operator", "")),
                                     rate_hz=float(attrs.get("rate_hz", 100.0) or 100.0), streams=ex,
                                     attrs=dict(attrs)))
        if not eps:
            raise SurgkitError("no episodes to read", path=path, field="episodes")
        return eps
    finally:
        f.close()


def resolve_splits(path: str | Path, model: str, split: str | None, seed: int) -> tuple[list[str], list[str], str]:
    """(train ids, validation ids, split name) for ``model`` (``dense`` or ``gru``); see the module doc.

    :param split: a training split stored in the file (its ``...valid`` partner validates); None: the default.
    :param seed: seeds the split of a file that stores none.
    """
    from surgkit.data.format import open_file

    f = open_file(path)
    try:
        have = set(f.splits())
        if split is not None:
            if split not in have:
                raise SurgkitError(f"no split {split!r}; the file has {sorted(have)}", path=path, field="--split")
            vname = split[: -len("train")] + "valid" if split.endswith("train") else None
            if vname is None or vname not in have:
                raise SurgkitError(f"split {split!r} has no validation partner ({vname or '<name>valid'})",
                                   path=path, field="--split")
            return f.split(split), f.split(vname), split
        tr, va, _ = DEFAULT_SPLITS[model]
        if tr in have and va in have:
            return f.split(tr), f.split(va), tr
        ids = sorted(f.episode_ids())
    finally:
        f.close()
    # no stored split: split by episode (never by frame) with the run's seed
    rng = np.random.default_rng(seed)
    order = [ids[i] for i in rng.permutation(len(ids))]
    a, b, _ = SPLIT_FRACTIONS[model]
    n_tr = max(1, int(round(a * len(ids))))
    n_va = max(1, int(round(b * len(ids)))) if len(ids) > 1 else 0
    train, valid = order[:n_tr], order[n_tr:n_tr + n_va]
    if not valid:
        raise SurgkitError("need at least 2 episodes to split into train and validation", path=path, field="episodes")
    return train, valid, f"seed{seed}:{a:g}/{b:g}"


def gru_rows(psm1: np.ndarray, psm2: np.ndarray, ecm: np.ndarray) -> np.ndarray:
    """(N, 9) rows ``[psm1(k), psm2(k), ecm(k-1)]`` with ``ecm(-1) = ecm(0)``."""
    prev = np.concatenate([ecm[:1], ecm[:-1]], 0)
    return np.concatenate([psm1, psm2, prev], 1)


class GRUData:
    """All rows of a split, each episode padded at its start by ``pad`` copies of its first row.

    ``rows`` (R, 9), ``target`` (R, 3) the ECM at each row, ``weight`` (R,) the loss weight
    (``active_weight`` where the teacher acts, ``teacher_active``), ``ends`` the padded index of
    every real frame, ``ep_start``/``ep_len`` each episode's padded rows. With ``expert`` the
    autocamera episodes also carry :func:`~surgkit.systems.camera.teacher.expert_context` per row
    (``ctx``) and ``ep_auto`` marks them.
    """

    def __init__(self, episodes: Sequence[CameraEpisode], pad: int, active_weight: float = 1.0,
                 expert: bool = False):
        rows, tgt, ends, starts, lens, wts, ctxs, auto = [], [], [], [], [], [], [], []
        off = 0
        for ep in episodes:
            if expert:
                is_auto = ep.operator == "autocamera"
                c = expert_context(ep) if is_auto else np.zeros((ep.n, CTX_COLS))
                ctxs.append(np.concatenate([np.repeat(c[:1], pad, 0), c], 0))
                auto.append(is_auto)
            r = gru_rows(ep.psm1, ep.psm2, ep.ecm)
            r = np.concatenate([np.repeat(r[:1], pad, 0), r], 0)
            y = np.concatenate([np.repeat(ep.ecm[:1], pad, 0), ep.ecm], 0)
            act = np.asarray(ep.streams.get("teacher_active", np.zeros(ep.n))).reshape(-1) > 0
            wts.append(np.concatenate([np.ones(pad), np.where(act, active_weight, 1.0)]))
            rows.append(r)
            tgt.append(y)
            ends.append(off + pad + np.arange(ep.n))
            starts.append(off)
            lens.append(len(r))
            off += len(r)
        self.rows = np.concatenate(rows).astype(np.float64)
        self.target = np.concatenate(tgt).astype(np.float64)
        self.weight = np.concatenate(wts).astype(np.float32)
        self.ends = np.concatenate(ends)
        self.ep_start, self.ep_len = np.array(starts), np.array(lens)
        self.ctx = np.concatenate(ctxs) if expert else None
        self.ep_auto = np.array(auto, bool) if expert else np.zeros(len(starts), bool)

    def sample_starts(self, rng: np.random.Generator, n: int, seg_len: int, only_auto: bool = False,
                      start_p: float = 0.0) -> np.ndarray:
        """``n`` segment start indices, uniform over every start whose segment fits in its episode
        (with ``only_auto``: in the autocamera episodes only). With ``start_p`` each start is, with
        that probability, moved to the first padded row of an episode drawn uniformly from the
        eligible ones (:attr:`TrainConfig.start_p`); ``start_p = 0`` draws nothing more."""
        room = np.maximum(self.ep_len - seg_len + 1, 0)
        if only_auto:
            room = np.where(self.ep_auto, room, 0)
        cum = np.cumsum(room)
        k = rng.integers(0, cum[-1], n)
        e = np.searchsorted(cum, k, side="right")
        out = self.ep_start[e] + k - (cum[e] - room[e])
        if start_p > 0:
            pick = rng.random(n) < start_p
            ok = np.flatnonzero(room > 0)
            out[pick] = self.ep_start[ok[rng.integers(0, len(ok), int(pick.sum()))]]
        return out

    def _index(self, starts: np.ndarray, seg_len: int) -> np.ndarray:
        return starts[:, None] + np.arange(seg_len)[None, :]

    def segments(self, starts: np.ndarray, seg_len: int) -> tuple[np.ndarray, np.ndarray]:
        """Rows (B, S, 9) and ECM targets (B, S, 3) of the segments from ``starts``."""
        idx = self._index(starts, seg_len)
        return self.rows[idx], self.target[idx]

    def seg_weight(self, starts: np.ndarray, seg_len: int) -> np.ndarray:
        """Loss weights (B, S) of the segments from ``starts``."""
        return self.weight[self._index(starts, seg_len)]

    def seg_ctx(self, starts: np.ndarray, seg_len: int) -> np.ndarray:
        """Teacher context (B, S, 8) of the segments from ``starts`` (``expert`` data only)."""
        return self.ctx[self._index(starts, seg_len)]
