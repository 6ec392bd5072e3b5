"""Synthetic two-arm suturing kinematics with GRACE's four gestures (stand-in for seed 001's data).

Each trial is a run of stitches along a straight line. One stitch is, per arm::

    right (psm1):  NP (position the needle) -> TB (bite the tissue) -> NH (let go, reach)
    left  (psm2):  NH                          NH                    -> ST (pull the suture)

which is the pattern the real GRACE labels show (left ST coincides with right NH,
right NP/TB with left NH), with a short both-NH reach at the start and a few
frames of overlap at the hand-overs. The file carries exactly the streams and
labels the GRACE reader writes (see :mod:`surgkit.data.streams`): per arm tip,
quaternion, linear/angular velocity and jaw position/velocity/effort at 30 Hz,
the tool distance, and ``gesture_left`` {NH, ST} / ``gesture_right`` {NH, NP, TB}.

What makes it a fair test:

* **per-user style** (speed, amplitude, tremor, jaw habits, wrist rotation rates,
  base orientation and workspace position) is drawn once per user, so
  leave-one-user-out has to generalise across styles;
* **NP and TB are deliberately alike**: both hold the needle (jaw closed, similar
  effort) with slow wrist rotation of similar speed; TB only rotates more
  consistently about the tool axis and moves a little more, so a short window
  confuses them, as the paper found on real data.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.ndimage import gaussian_filter1d
from scipy.spatial.transform import Rotation

from surgkit.data import streams as S
from surgkit.data.format import Episode, FileWriter

RATE_HZ = 30.0


@dataclass
class Style:
    """One synthetic user's habits."""

    speed: float  # >1 is faster (shorter gestures)
    amplitude: float  # scale of positioning moves
    tremor_m: float  # positional noise, m
    jaw_open: float  # rad when reaching
    jaw_closed: float  # rad when holding the needle
    effort_gain: float
    np_rot: float  # rad/s of wandering wrist rotation during NP
    tb_rot: float  # rad/s of steady roll during TB
    pull_m: float  # suture throw length, m
    base_rot: np.ndarray  # (4,) base tool orientations, xyzw, per arm stacked (2, 4)
    origin: np.ndarray  # (3,) workspace offset, m


def user_style(rng: np.random.Generator) -> Style:
    base = Rotation.from_euler("xyz", rng.normal(0, 0.25, (2, 3))) * Rotation.from_euler("x", [[np.pi * 0.6], [np.pi * 0.4]])
    return Style(
        speed=float(rng.uniform(0.75, 1.35)), amplitude=float(rng.uniform(0.7, 1.4)),
        tremor_m=float(rng.uniform(1e-4, 5e-4)), jaw_open=float(rng.uniform(0.7, 1.3)),
        jaw_closed=float(rng.uniform(0.02, 0.2)), effort_gain=float(rng.uniform(0.6, 1.5)),
        np_rot=float(rng.uniform(0.3, 0.8)), tb_rot=float(rng.uniform(0.4, 0.9)),
        pull_m=float(rng.uniform(0.03, 0.06)), base_rot=base.as_quat(),
        origin=np.array([rng.uniform(-0.05, 0.05), rng.uniform(1.1, 1.25), rng.uniform(0.65, 0.75)]),
    )


def _smooth_noise(rng: np.random.Generator, n: int, dim: int, sigma_frames: float) -> np.ndarray:
    x = gaussian_filter1d(rng.normal(0, 1, (n + 60, dim)), sigma_frames, axis=0)[30:30 + n]
    return x / (x.std(0, keepdims=True) + 1e-12)


def _min_jerk(p0: np.ndarray, p1: np.ndarray, n: int) -> np.ndarray:
    s = np.linspace(0, 1, n, endpoint=False)[:, None]
    return p0 + (p1 - p0) * (10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5)


def trial(style: Style, rng: np.random.Generator, n_stitches: int) -> dict[str, np.ndarray]:
    """Streams and labels of one trial as plain arrays (30 Hz)."""
    dur = lambda lo, hi: max(8, int(round(rng.uniform(lo, hi) * RATE_HZ / style.speed)))  # noqa: E731
    line = np.array([1.0, 0.0, 0.0])
    spacing = 0.008
    # segment plan: list of (right_label, left_label, frames)
    plan = [("NH", "NH", dur(1.0, 2.0))]
    for _ in range(n_stitches):
        plan += [("NP", "NH", dur(1.6, 3.2)), ("TB", "NH", dur(1.2, 2.4)), ("NH", "ST", dur(1.6, 3.0))]
    plan.append(("NH", "NH", dur(0.6, 1.2)))
    n = sum(p[2] for p in plan)
    R = {"NH": 0, "NP": 1, "TB": 2}
    L = {"NH": 0, "ST": 1}
    lab_r = np.zeros(n, np.int16)
    lab_l = np.zeros(n, np.int16)
    pos = {a: np.zeros((n, 3)) for a in S.ARMS}
    w = {a: np.zeros((n, 3)) for a in S.ARMS}  # world angular velocity, rad/s
    jaw = {a: np.zeros(n) for a in S.ARMS}
    grip = {a: np.zeros(n) for a in S.ARMS}  # 1 while gripping the needle (effort)
    amp = style.amplitude
    right_p = style.origin + np.array([0.02, 0.0, 0.015])
    left_p = style.origin + np.array([-0.025, 0.005, 0.015])
    t0 = 0
    stitch = 0
    for rl, ll, m in plan:
        sl = slice(t0, t0 + m)
        lab_r[sl], lab_l[sl] = R[rl], L[ll]
        entry = style.origin + line * spacing * stitch
        # right arm
        if rl == "NP":
            goal = entry + np.array([0.0, 0.0, 0.004]) + rng.normal(0, 0.002 * amp, 3)
            path = _min_jerk(right_p, goal, m) + 0.0015 * amp * _smooth_noise(rng, m, 3, 6)
            w["psm1"][sl] = style.np_rot * _smooth_noise(rng, m, 3, 5)
            jaw["psm1"][sl] = style.jaw_closed
            grip["psm1"][sl] = 1.0
        elif rl == "TB":
            # push down and across through the tissue while rolling the wrist
            goal = entry + np.array([0.0, 0.006 * amp, -0.004 * amp])
            path = _min_jerk(right_p, goal, m) + 0.001 * amp * _smooth_noise(rng, m, 3, 6)
            axis = Rotation.from_quat(style.base_rot[0]).apply([0.0, 0.0, 1.0])
            w["psm1"][sl] = style.tb_rot * axis + 0.5 * style.np_rot * _smooth_noise(rng, m, 3, 5)
            jaw["psm1"][sl] = style.jaw_closed
            grip["psm1"][sl] = 1.2
        else:  # NH: release, back off, reach for the needle near the left tool
            goal = (left_p + np.array([0.012, 0.0, 0.0])) if ll == "ST" else right_p + rng.normal(0, 0.003, 3)
            path = _min_jerk(right_p, goal, m) + 0.002 * amp * _smooth_noise(rng, m, 3, 8)
            w["psm1"][sl] = 0.6 * style.np_rot * _smooth_noise(rng, m, 3, 8)
            k = np.linspace(0, np.pi, m)
            jaw["psm1"][sl] = style.jaw_closed + (style.jaw_open - style.jaw_closed) * np.sin(k) ** 0.5
        pos["psm1"][sl] = path
        right_p = path[-1]
        # left arm
        if ll == "ST":
            exitp = entry + np.array([0.0, 0.008, 0.0])
            up = exitp + np.array([-0.3, 0.2, 1.0]) / np.linalg.norm([-0.3, 0.2, 1.0]) * style.pull_m
            a = max(2, m // 4)
            path = np.concatenate([_min_jerk(left_p, exitp, a), _min_jerk(exitp, up, m - a)])
            path += 0.001 * amp * _smooth_noise(rng, m, 3, 6)
            w["psm2"][sl] = 0.8 * style.np_rot * _smooth_noise(rng, m, 3, 6)
            jaw["psm2"][sl] = np.concatenate([np.linspace(style.jaw_open, style.jaw_closed, a),
                                             np.full(m - a, style.jaw_closed)])
            grip["psm2"][sl] = np.concatenate([np.zeros(a), np.full(m - a, 1.5)])
            stitch += 1
        else:
            home = style.origin + line * spacing * stitch + np.array([-0.025, 0.005, 0.015])
            path = _min_jerk(left_p, home, m) + 0.0015 * amp * _smooth_noise(rng, m, 3, 10)
            w["psm2"][sl] = 0.3 * style.np_rot * _smooth_noise(rng, m, 3, 10)
            jaw["psm2"][sl] = 0.5 * (style.jaw_open + style.jaw_closed) + 0.1 * _smooth_noise(rng, m, 1, 10)[:, 0]
        pos["psm2"][sl] = path
        left_p = path[-1]
        t0 += m
    # hand-overs: a few frames where the next gesture of one arm starts before the other's ends
    for i in np.flatnonzero(np.diff(lab_l) == 1) + 1:  # ST begins: TB may still be labelled
        lab_r[max(0, i - rng.integers(0, 5)):i] = R["TB"]
    out: dict[str, np.ndarray] = {}
    for arm in S.ARMS:
        p = gaussian_filter1d(pos[arm], 1.5, axis=0)
        base = Rotation.from_quat(style.base_rot[0 if arm == "psm1" else 1])
        rot = [base]
        for t in range(1, n):
            # a spring back to the user's base pose keeps the wrist from drifting over a trial
            w[arm][t - 1] += 0.8 * (base * rot[-1].inv()).as_rotvec()
            rot.append(Rotation.from_rotvec(w[arm][t - 1] / RATE_HZ) * rot[-1])
        q = Rotation.concatenate(rot).as_quat()
        out[f"{arm}_tip_m"] = p + rng.normal(0, style.tremor_m, p.shape)
        out[f"{arm}_quat_xyzw"] = q
        out[f"{arm}_linvel_mps"] = np.gradient(p, 1 / RATE_HZ, axis=0) + rng.normal(0, 2e-3, p.shape)
        out[f"{arm}_angvel_radps"] = w[arm] + rng.normal(0, 0.02, (n, 3))
        j = np.clip(gaussian_filter1d(jaw[arm], 1.0), 0.0, 1.6) + rng.normal(0, 0.005, n)
        out[f"{arm}_jaw_rad"] = j
        out[f"{arm}_jaw_vel_radps"] = np.gradient(j, 1 / RATE_HZ)
        g = gaussian_filter1d(grip[arm], 2.0)
        out[f"{arm}_jaw_effort"] = style.effort_gain * (0.02 + 0.25 * g) + rng.normal(0, 0.01, n)
    out[S.TOOL_DISTANCE] = np.linalg.norm(out["psm1_tip_m"] - out["psm2_tip_m"], axis=1)
    out["label_right"] = lab_r
    out["label_left"] = lab_l
    return out


def episodes(users: int = 4, trials: int = 2, seed: int = 0, stitches: int = 5) -> list[Episode]:
    """``users`` x ``trials`` synthetic suturing episodes, ids ``user<U>_<T>`` as the GRACE reader names them."""
    root = np.random.default_rng(seed)
    user_seeds = root.integers(0, 2 ** 31, users)
    eps = []
    for u in range(users):
        rng = np.random.default_rng(int(user_seeds[u]))
        style = user_style(rng)
        for t in range(trials):
            d = trial(style, rng, stitches)
            lab_r, lab_l = d.pop("label_right"), d.pop("label_left")
            n = len(lab_r)
            eid = f"user{u + 1}_{t + 1}"
            eps.append(Episode(
                id=eid, time_s=np.arange(n) / RATE_HZ,
                streams={k: v.astype(np.float64) for k, v in d.items()},
                stream_attrs={k: S.stream_attrs(k) for k in d},
                labels={S.GESTURE_RIGHT: lab_r, S.GESTURE_LEFT: lab_l},
                label_names={S.GESTURE_RIGHT: list(S.GRACE_RIGHT_NAMES), S.GESTURE_LEFT: list(S.GRACE_LEFT_NAMES)},
                attrs={"user": str(u + 1), "trial": str(t + 1), "source_file": f"synth:suturing:{eid}",
                       "rate_hz": RATE_HZ, "frame": "cart", "task": "suturing", "operator": f"synth{u + 1}"},
            ))
    return eps


def louo_splits(eps: list[Episode]) -> dict[str, list[str]]:
    users = sorted({e.attrs["user"] for e in eps}, key=lambda u: (len(u), u))
    out: dict[str, list[str]] = {"all": [e.id for e in eps]}
    for u in users:
        out[f"louo/{u}/test"] = [e.id for e in eps if e.attrs["user"] == u]
        out[f"louo/{u}/train"] = [e.id for e in eps if e.attrs["user"] != u]
    return out


def write(path: str | Path, users: int = 4, trials: int = 2, seed: int = 0, stitches: int = 5,
          force: bool = False) -> dict:
    """Generate and write a synthetic suturing file atomically; return a short summary."""
    eps = episodes(users, trials, seed, stitches)
    with FileWriter(path, "synth-suturing", force=force,
                    attrs={"generator": "surgkit.systems.gestures.synth", "seed": seed, "rate_hz": RATE_HZ}) as w:
        for e in eps:
            w.add_episode(e)
        for name, ids in louo_splits(eps).items():
            w.set_split(name, ids)
    return {"path": str(path), "episodes": len(eps), "frames": int(sum(e.n for e in eps)),
            "users": users, "trials": trials, "seed": seed}
