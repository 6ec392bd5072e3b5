"""Recorded tool motion to replay in the closed-loop scene.

Any surgkit episode with ``psm1_tip_m`` and/or ``psm2_tip_m`` can be replayed.  Three
documented steps turn it into 100 Hz scene-frame tool tips:

1. **Frame.**  :func:`source_to_scene` maps the recording's frame (episode attr ``frame``)
   into the ``scene`` frame of :mod:`surgkit.core.geometry`:

   - ``scene``: identity, no shift (the synthetic camera episodes are generated there,
     so the sim sees exactly what the networks were trained on).
   - ``cart`` (dVRK cart/SUJ frame, GRACE CSVs and the dVRK bags): rotate 180 deg about
     +z, then shift so the recording's mean tool midpoint lands on
     ``SceneConfig.work_point_m``.  The rotation is chosen from the data: in the GRACE
     trials the right tool (PSM1) has the *smaller* cart x on average, while the scene's
     +x is the operator's right; the cart's +z is up (the tips' smallest spread, ~0.71 m
     table height), so only a half turn about z is needed.
   - any other frame: identity rotation, then the same shift (only the tools' motion
     relative to each other and over time matters to the check).  This includes the dVRK
     PSM2 bag, whose poses carry ``frame_id`` ``ECM``: the bag has no ECM pose, so the
     orientation of that frame relative to a board is unknown and its axes are kept.

2. **One-arm recordings** (e.g. the dVRK PSM2 bag) get the missing tool from the present
   one, with ``SceneConfig.one_arm``:

   - ``hold`` (default): the missing tool stays still.  The present tool's mean is put
     ``one_arm_half_gap_m`` to its own side of the work point (PSM1 right, PSM2 left) and
     the missing tool sits at the mirror image of that mean, so the mean midpoint is on the
     work point and the tools are ``2 * one_arm_half_gap_m`` apart on average.  A still
     second tool is what an assistant's retracting instrument looks like, and it keeps the
     camera's job honest: the controller must keep a moving and a still tool in view.
   - ``mirror``: the missing tool moves as the present tool mirrored left/right about the
     work point, so the midpoint stays on the plane x = work point x.

3. **Rate.**  Tips are linearly interpolated onto a uniform 100 Hz grid (the loop rate)
   starting at the recording's first sample; time is re-based to start at 0 s.  Other
   float streams are interpolated the same way and passed to controllers in their source
   frame; label streams are sampled with the last label at or before each tick.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from surgkit.data.format import SurgFile
from surgkit.core.errors import SurgkitError
from surgkit.sim.config import SceneConfig
from surgkit.sim.ecm import rot_z

TIP_STREAMS = ("psm1_tip_m", "psm2_tip_m")

# scene <- cart rotation (see module doc, step 1)
CART_TO_SCENE_R = rot_z(np.pi)


def frame_rotation(frame: str) -> np.ndarray:
    """Rotation scene <- ``frame`` (identity for ``scene`` and unknown frames)."""
    return CART_TO_SCENE_R.copy() if frame == "cart" else np.eye(3)


def source_to_scene(psm1: np.ndarray | None, psm2: np.ndarray | None, frame: str,
                    work_point_m: np.ndarray) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray, np.ndarray]:
    """Map tips from ``frame`` into the scene frame (module doc, step 1).

    :returns: (psm1, psm2, R, shift) with ``x_scene = R @ x_source + shift``.
    """
    R = frame_rotation(frame)
    rot = [None if p is None else np.asarray(p, float) @ R.T for p in (psm1, psm2)]
    if frame == "scene":
        shift = np.zeros(3)
    else:
        present = [p for p in rot if p is not None]
        # two arms: the midpoint's mean; one arm: that arm's mean (the gap is added in step 2)
        mean_mid = np.mean([p.mean(axis=0) for p in present], axis=0)
        shift = np.asarray(work_point_m, float) - mean_mid
    out = [None if p is None else p + shift for p in rot]
    return out[0], out[1], R, shift


def complete_one_arm(present: np.ndarray, arm: str, mode: str, half_gap_m: float, centred: bool) -> tuple[np.ndarray, np.ndarray]:
    """(present, missing) tips for a one-arm recording (module doc, step 2).

    :param arm: the present arm, ``psm1`` (right, +x) or ``psm2`` (left, -x).
    :param centred: the present tool's mean is on the work point (non-scene sources);
        it is then moved ``half_gap_m`` to its own side first.
    """
    side = 1.0 if arm == "psm1" else -1.0
    present = np.array(present, float)
    if centred:
        present[:, 0] += side * half_gap_m
    mean = present.mean(axis=0)
    if mode == "hold":
        missing = np.tile(mean - [side * 2.0 * half_gap_m, 0.0, 0.0], (len(present), 1))
    elif mode == "mirror":
        missing = present.copy()
        missing[:, 0] = 2.0 * mean[0] - present[:, 0] - side * 2.0 * half_gap_m
    else:
        raise SurgkitError(f"unknown one-arm mode {mode!r}; use hold or mirror", field="one_arm")
    return present, missing


def resample(t: np.ndarray, x: np.ndarray, t_new: np.ndarray) -> np.ndarray:
    """Linear interpolation of (N,) or (N, D) samples onto ``t_new``."""
    x = np.asarray(x, float)
    if x.ndim == 1:
        return np.interp(t_new, t, x)
    return np.stack([np.interp(t_new, t, x[:, j]) for j in range(x.shape[1])], axis=1)


def hold_last(t: np.ndarray, codes: np.ndarray, t_new: np.ndarray) -> np.ndarray:
    """The last label at or before each new time (labels are not interpolated)."""
    idx = np.clip(np.searchsorted(t, t_new, side="right") - 1, 0, len(t) - 1)
    return np.asarray(codes)[idx]


@dataclass
class ToolMotion:
    """Tool tips to replay, scene frame, on the loop's uniform time grid."""

    t_s: np.ndarray  # (N,) from 0
    psm1: np.ndarray  # (N, 3) m
    psm2: np.ndarray  # (N, 3) m
    extras: dict[str, np.ndarray] = field(default_factory=dict)  # other streams, source frame
    labels: dict[str, np.ndarray] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def n(self) -> int:
        return int(len(self.t_s))

    def midpoint(self) -> np.ndarray:
        return 0.5 * (self.psm1 + self.psm2)


def _tip(sf: SurgFile, eid: str, name: str, path: str) -> np.ndarray | None:
    if name not in sf.stream_names(eid):
        return None
    x = np.asarray(sf.stream(eid, name), float)
    if x.ndim != 2 or x.shape[1] != 3:
        raise SurgkitError(f"expected shape (N, 3), got {x.shape}", path=path, field=f"{eid}/{name}")
    bad = ~np.isfinite(x).all(axis=1)
    if bad.any():
        raise SurgkitError(f"{int(bad.sum())} rows are not finite (first at row {int(np.argmax(bad))})",
                           path=path, field=f"{eid}/{name}")
    return x


def load_motion(sf: SurgFile, eid: str, cfg: SceneConfig, seconds: float | None = None) -> ToolMotion:
    """Read episode ``eid`` of ``sf`` and turn it into scene-frame 100 Hz tool motion."""
    path = str(sf.path)
    if eid not in sf.episode_ids():
        raise SurgkitError(f"no episode {eid!r} (the file has {len(sf.episode_ids())})", path=path, field="--episode")
    t = np.asarray(sf.time(eid), float)
    attrs = sf.episode_attrs(eid)
    frame = str(attrs.get("frame") or "scene")
    tips = {name: _tip(sf, eid, name, path) for name in TIP_STREAMS}
    if all(v is None for v in tips.values()):
        raise SurgkitError("episode has neither psm1_tip_m nor psm2_tip_m to replay", path=path, field=eid)
    if len(t) < 2 or not np.all(np.diff(t) > 0):
        raise SurgkitError("time_s must have >= 2 strictly increasing samples", path=path, field=f"{eid}/time_s")
    dt = 1.0 / cfg.control_rate_hz
    t_end = t[-1] if seconds is None else min(t[-1], t[0] + float(seconds))
    n = int(np.floor((t_end - t[0]) / dt + 1e-9)) + 1
    t_new = t[0] + dt * np.arange(n)

    res = {k: (None if v is None else resample(t, v, t_new)) for k, v in tips.items()}
    p1, p2, R, shift = source_to_scene(res["psm1_tip_m"], res["psm2_tip_m"], frame, np.asarray(cfg.work_point_m))
    one_arm = None
    if p1 is None or p2 is None:
        arm = "psm1" if p1 is not None else "psm2"
        present, missing = complete_one_arm(p1 if p1 is not None else p2, arm, cfg.one_arm,
                                            cfg.one_arm_half_gap_m, centred=frame != "scene")
        p1, p2 = (present, missing) if arm == "psm1" else (missing, present)
        one_arm = {"present": arm, "mode": cfg.one_arm, "half_gap_m": cfg.one_arm_half_gap_m}

    extras: dict[str, np.ndarray] = {}
    for name in sf.stream_names(eid):
        if name in TIP_STREAMS:
            extras[f"{name}_source"] = res[name] if res[name] is not None else None
            continue
        x = np.asarray(sf.stream(eid, name))
        if x.dtype.kind == "f" and x.shape[0] == len(t) and np.isfinite(x).all():
            extras[name] = resample(t, x, t_new)
    extras = {k: v for k, v in extras.items() if v is not None}
    labels = {}
    g = sf.group(eid)
    for name in (g["labels"].keys() if "labels" in g else []):
        labels[name] = hold_last(t, sf.labels(eid, name), t_new)

    info = {
        "episode": eid, "source_file": path, "frame": frame, "rate_in_hz": float(1.0 / np.median(np.diff(t))),
        "rate_hz": cfg.control_rate_hz, "source_frames": int(len(t)), "rotation_scene_from_source": R.round(12).tolist(),
        "shift_m": shift.tolist(), "one_arm": one_arm, "user": attrs.get("user"), "trial": attrs.get("trial"),
    }
    return ToolMotion(t_s=t_new - t[0], psm1=p1, psm2=p2, extras=extras, labels=labels, info=info)


def select_episodes(sf: SurgFile, episodes: list[str] | None, split: str | None) -> list[str]:
    """Episode ids from ``--episode`` or ``--split``; every episode when neither is given."""
    path = str(sf.path)
    ids = sf.episode_ids()
    if episodes and split:
        raise SurgkitError("give --episode or --split, not both", field="--split")
    if episodes:
        missing = [e for e in episodes if e not in ids]
        if missing:
            raise SurgkitError(f"no episode {missing[0]!r} in the file (it has {len(ids)}: {ids[:5]}...)",
                               path=path, field="--episode")
        return list(episodes)
    if split:
        sel = sf.split(split)
        if not sel:
            raise SurgkitError("split is empty", path=path, field=f"mask/{split}")
        return list(sel)
    if not ids:
        raise SurgkitError("file has no episodes", path=path, field="episodes")
    return ids
