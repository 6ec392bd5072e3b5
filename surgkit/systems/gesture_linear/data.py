"""Episodes, per-arm features and labels for the linear gesture baseline.

The features are GRACE's per-arm columns (tip, quaternion, linear and angular velocity, jaw
position, rate and effort, and the distance between the tool tips), computed by
:mod:`surgkit.systems.gestures.features`, so the baseline and the LSTMs read identical inputs.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from surgkit.core.errors import SurgkitError
from surgkit.data import streams as S
from surgkit.data.format import SurgFile
from surgkit.systems.gestures import features as G


def episodes(f: SurgFile, split: str | None = None, episode_ids: Sequence[str] | None = None) -> list[str]:
    """Episode ids of ``f``: a named split, the listed ids, or every episode.

    :param f: an open surgkit file.
    :param split: a split name such as ``louo:3`` (its training episodes) or ``louo:3/test``.
    :param episode_ids: explicit ids (checked against the file).
    """
    if split is not None:
        ids = f.split(split)
    elif episode_ids:
        have = set(f.episode_ids())
        for e in episode_ids:
            if e not in have:
                raise SurgkitError(f"no episode {e!r}", path=f.path, field="--episode")
        ids = list(episode_ids)
    else:
        ids = f.episode_ids()
    if not ids:
        raise SurgkitError(f"no episodes selected (split {split!r})", path=f.path, field="--split")
    return ids


def arm_models(f: SurgFile, eid: str) -> dict[str, tuple[tuple[str, ...], str]]:
    """Which models the file's labels call for: key -> (arms, label stream).

    GRACE files label each arm (``right``: psm1, ``left``: psm2); JIGSAWS files carry one label
    over both arms (``gesture``).
    """
    g = f.group(eid)
    labels = set(g["labels"].keys()) if "labels" in g else set()
    sides = [s for s in ("right", "left") if G.DEFAULT_LABEL[s] in labels]
    if sides:
        return {s: ((G.ARM_OF_SIDE[s],), G.DEFAULT_LABEL[s]) for s in sides}
    if S.GESTURE in labels:
        return {"gesture": (S.ARMS, S.GESTURE)}
    raise SurgkitError(f"episode {eid!r} has no gesture labels ({S.GESTURE_RIGHT}, {S.GESTURE_LEFT} or "
                       f"{S.GESTURE})", path=f.path, field="labels")


def feature_spec(f: SurgFile, eid: str, arms: tuple[str, ...], window: int, relative: bool) -> G.FeatureSpec:
    """The feature spec for ``arms`` on this file (GRACE or JIGSAWS columns, the file's rate)."""
    rate = float(f.episode_attrs(eid).get("rate_hz", 30.0) or 30.0)
    return G.FeatureSpec(arms=arms, groups=G.detect_groups(f.stream_names(eid), arms), window=window,
                         relative=relative, standardise=True, rate_hz=rate)


def windows_and_labels(f: SurgFile, eid: str, spec: G.FeatureSpec, label: str) -> tuple[np.ndarray, np.ndarray]:
    """Raw (not yet standardised) windows ending at every frame, (N, k, D), and label codes (N,).

    Frames before the first full window repeat the first row, as the online system does, so every
    frame has a prediction; label code -1 (unlabelled) is kept and dropped by the metrics.
    """
    where = f"{f.path}:{eid}"
    x = G.raw_features(G.episode_streams(f, eid, spec), spec, where=where)
    y = f.labels(eid, label).astype(np.int64)
    if len(y) != len(x):
        raise SurgkitError(f"label has {len(y)} frames, streams {len(x)}", path=where, field=label)
    return G.windows(x, spec), y
