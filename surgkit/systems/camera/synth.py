"""Synthetic camera-control data standing in for seed 000's wire-chaser study (see docs/CAMERA_SIM.md).

Each episode: two tool tips (PSM1 = right, PSM2 = left) doing a wire-chaser-like task
near the board, and an ECM driven either by the autocamera teacher
(:mod:`surgkit.systems.camera.policies.autocamera`) or by a human-like joystick operator
(:mod:`surgkit.systems.camera.policies.joystick`), sampled at 100 Hz in the ``scene`` frame
(:mod:`surgkit.core.geometry`).

The tools' motion is :mod:`surgkit.systems.camera.tool_motion`; only the operator loop runs
per tick.
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np

from surgkit.core.geometry import DEFAULT_CAMERA, KEYHOLE_M, CameraModel
from surgkit.systems.camera.policies.autocamera import VIEW_INSERTION_RANGE_M, AutoCamera, teacher_trace
from surgkit.systems.camera.policies.joystick import JoystickOperator
from surgkit.systems.camera.teacher import active_frames
from surgkit.data.format import Episode, FileWriter
from surgkit.data.streams import stream_attrs
from surgkit.core.errors import SurgkitError

from surgkit.systems.camera.tool_motion import N_SUBJECTS, RATE_HZ, lowpass1, simulate_tools, subject_style


def initial_ecm(p1: np.ndarray, p2: np.ndarray, distance_m: float, keyhole_m: np.ndarray = KEYHOLE_M) -> np.ndarray:
    """ECM tip aimed at the tools' midpoint from ``distance_m`` away (the pose an episode starts in)."""
    m = 0.5 * (np.asarray(p1) + np.asarray(p2))
    g = m - keyhole_m
    L = float(np.linalg.norm(g))
    ins = min(max(L - distance_m, VIEW_INSERTION_RANGE_M[0]), VIEW_INSERTION_RANGE_M[1])
    return keyhole_m + ins * g / L


def run_autocamera(teacher: AutoCamera, p1: np.ndarray, p2: np.ndarray, ecm0: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Run the teacher over measured tips (N, 3); returns (command (N,3), insertion (N,), zoom_dir (N,))."""
    tr = teacher_trace(teacher, p1, p2, ecm0)
    return tr["cmd"], tr["insertion"], tr["zoom"]


def run_policy(policy: Any, p1: np.ndarray, p2: np.ndarray, ecm0: np.ndarray) -> np.ndarray:
    """Step any Policy over the tips (the generic, slower path); returns its commands (N, 3)."""
    policy.reset()
    out = np.empty((len(p1), 3))
    for i in range(len(p1)):
        obs = {"psm1_tip_m": p1[i], "psm2_tip_m": p2[i], "t_s": i / RATE_HZ}
        if i == 0:
            obs["ecm_tip_m"] = ecm0
        out[i] = policy.step(obs)
    return out


def ecm_response(cmd: np.ndarray, rng: np.random.Generator, *, tau_s: float = 0.02, noise_m: float = 2e-5,
                 rate_hz: float = RATE_HZ) -> np.ndarray:
    """The recorded ECM tip: the command through a first-order servo lag plus encoder noise."""
    if tau_s <= 0:
        out = cmd.copy()
    else:
        out = lowpass1(cmd, math.exp(-1.0 / (tau_s * rate_hz)), y0=cmd[0])
    return out + rng.normal(0.0, noise_m, cmd.shape)


def make_episode(eid: str, operator: str, subject: int, trial: int, seed: int, seconds: float, *,
                 camera: CameraModel = DEFAULT_CAMERA, rate_hz: float = RATE_HZ,
                 ecm_tau_s: float = 0.02, ecm_noise_m: float = 2e-5, speed_scale: float = 1.0,
                 hold_tool: int | None = None, pause_free: bool = False, spread_scale: float = 1.0) -> Episode:
    """Simulate one episode (tools + camera operator) and return it as an :class:`Episode`.

    ``speed_scale`` multiplies the subject's peak tool speed (``ToolStyle.vmax_mps``);
    ``spread_scale`` multiplies the far end of the subject's tool separation range
    (``ToolStyle.sep_m``); ``hold_tool`` keeps one tool still (:func:`simulate_tools`); ``pause_free`` removes the joint
    pauses (``ToolStyle.p_pause`` = 0), so the tools are never both still long enough for the
    autocamera to zoom, as in a recording of one unbroken motion."""
    if operator not in ("autocamera", "joystick"):
        raise SurgkitError(f"unknown operator {operator!r}", field="operator")
    rng = np.random.default_rng(seed)
    n = max(2, int(round(seconds * rate_hz)))
    style = subject_style(subject)
    style = replace(style, vmax_mps=style.vmax_mps * float(speed_scale))
    if spread_scale != 1.0:
        style = replace(style, sep_m=(style.sep_m[0], max(style.sep_m[0], style.sep_m[1] * float(spread_scale))))
    if pause_free:
        style = replace(style, p_pause=0.0)
    tools = simulate_tools(rng, n, style, rate_hz=rate_hz, hold_tool=hold_tool)
    p1, p2 = tools.meas1, tools.meas2
    ecm0 = initial_ecm(p1[0], p2[0], float(rng.uniform(0.07, 0.16)))
    if operator == "autocamera":
        cmd, ins_cmd, _ = run_autocamera(AutoCamera(camera, rate_hz=rate_hz), p1, p2, ecm0)
    else:
        op = JoystickOperator(camera, seed=int(rng.integers(2**31)), rate_hz=rate_hz)
        cmd = run_policy(op, p1, p2, ecm0)
        ins_cmd = np.linalg.norm(cmd - KEYHOLE_M, axis=1)
    ecm = ecm_response(cmd, rng, tau_s=ecm_tau_s, noise_m=ecm_noise_m, rate_hz=rate_hz)
    t = np.arange(n) / rate_hz
    streams = {
        "psm1_tip_m": p1, "psm2_tip_m": p2, "ecm_tip_m": ecm, "ecm_cmd_m": cmd,
        "teacher_active": active_frames(cmd, ins_cmd).astype(np.float32),
        "ecm_insertion_m": np.linalg.norm(ecm - KEYHOLE_M, axis=1),
    }
    sa = {k: stream_attrs(k) for k in ("psm1_tip_m", "psm2_tip_m", "ecm_tip_m")}
    sa["ecm_cmd_m"] = {"unit": "m", "columns": ["x", "y", "z"],
                       "doc": "operator's noise-free ECM tip command for the tick"}
    sa["teacher_active"] = {"unit": "1", "columns": ["active"],
                            "doc": "1 where ecm_cmd_m moved > 0.3 mm in the tick or the insertion changed"}
    sa["ecm_insertion_m"] = {"unit": "m", "columns": ["insertion"],
                             "doc": "recorded ECM insertion |ecm_tip_m - keyhole_m|"}
    for v in sa.values():
        v["frame"] = "scene"
    attrs = {
        "operator": operator, "user": f"S{subject + 1:02d}", "subject": subject + 1, "trial": trial,
        "seed": int(seed), "rate_hz": rate_hz, "source_file": "synth camera", "frame": "scene",
        "task": "wire_chaser", "keyhole_m": [float(v) for v in KEYHOLE_M],
        "camera_fovy_deg": camera.fovy_deg, "camera_size_px": [camera.width_px, camera.height_px],
        "ecm_tau_s": ecm_tau_s, "ecm_noise_m": ecm_noise_m, "tool_speed_scale": float(speed_scale),
        "hold_tool": -1 if hold_tool is None else int(hold_tool), "pause_free": int(bool(pause_free)),
        "tool_spread_scale": float(spread_scale),
    }
    return Episode(id=eid, time_s=t, streams=streams, stream_attrs=sa, attrs=attrs)


def plan_episodes(minutes: float, seed: int, episode_seconds: float = 60.0,
                  autocamera_fraction: float = 0.7) -> list[dict[str, Any]]:
    """Episode ids, operators, subjects, trials and seeds for a dataset (no simulation)."""
    if not (isinstance(minutes, (int, float)) and math.isfinite(minutes) and minutes > 0):
        raise SurgkitError(f"must be > 0, got {minutes}", field="--minutes")
    if not (math.isfinite(episode_seconds) and episode_seconds >= 1.0):
        raise SurgkitError(f"must be >= 1 s, got {episode_seconds}", field="--episode-seconds")
    if not (0.0 <= autocamera_fraction <= 1.0):
        raise SurgkitError(f"must be in [0, 1], got {autocamera_fraction}", field="--autocamera-fraction")
    total_s = minutes * 60.0
    n_ep = max(1, int(math.ceil(total_s / episode_seconds - 1e-9)))
    secs = total_s / n_ep  # equal lengths, each <= episode_seconds, so the mix by count is the mix by duration
    rng = np.random.default_rng([seed, 6])
    n_auto = int(round(autocamera_fraction * n_ep))
    ops = np.array(["autocamera"] * n_auto + ["joystick"] * (n_ep - n_auto))
    rng.shuffle(ops)
    subj_order = rng.permutation(N_SUBJECTS)
    child = np.random.SeedSequence(seed).spawn(n_ep)
    trials: dict[tuple[int, str], int] = {}
    plan = []
    for i in range(n_ep):
        subj = int(subj_order[i % N_SUBJECTS])
        op = str(ops[i])
        trials[(subj, op)] = trials.get((subj, op), 0) + 1
        plan.append({"id": f"ep{i:04d}", "operator": op, "subject": subj, "trial": trials[(subj, op)],
                     "seed": int(child[i].generate_state(1)[0]), "seconds": secs})
    return plan


def make_splits(plan: list[dict[str, Any]], seed: int) -> dict[str, list[str]]:
    """Episode splits, stratified by operator.

    ``train/valid/test`` is 70:20:10 (the dense network's, seed 000 §3.3) and
    ``gru/train|valid|test`` 60:30:10 (the GRU's, §3.4).  The two share the same test
    episodes, and the GRU's validation set contains the dense one's plus 10% taken
    from its training set, so scores on ``test`` compare the two models on identical
    frames.
    """
    rng = np.random.default_rng([seed, 7])
    test, valid, extra, train = [], [], [], []
    for op in ("autocamera", "joystick"):
        ids = [p["id"] for p in plan if p["operator"] == op]
        ids = [ids[i] for i in rng.permutation(len(ids))]
        n = len(ids)
        n_test, n_val, n_extra = (int(round(f * n)) for f in (0.1, 0.2, 0.1))
        test += ids[:n_test]
        valid += ids[n_test:n_test + n_val]
        extra += ids[n_test + n_val:n_test + n_val + n_extra]
        train += ids[n_test + n_val + n_extra:]
    # tiny files: give every split an episode when there are enough to go round
    for need in (test, valid, extra):
        if not need and len(train) > 1:
            need.append(train.pop())
    key = {p["id"]: i for i, p in enumerate(plan)}
    srt = lambda xs: sorted(xs, key=key.__getitem__)  # noqa: E731
    return {"train": srt(train + extra), "valid": srt(valid), "test": srt(test),
            "gru/train": srt(train), "gru/valid": srt(valid + extra), "gru/test": srt(test)}


def generate(out: str | Path, minutes: float, seed: int, *, episode_seconds: float = 60.0,
             autocamera_fraction: float = 0.7, force: bool = False, camera: CameraModel = DEFAULT_CAMERA,
             workers: int = 1, speed_scale: float = 1.0, one_arm_fraction: float = 0.0,
             pause_free_fraction: float = 0.0, spread_scale: float = 1.0) -> dict[str, Any]:
    """Simulate the dataset and write it to ``out``; returns a summary dict (frames, mix, speed, zoom stats).

    ``speed_scale`` multiplies every subject's peak tool speed (1: the seed-000 set; the dVRK bag's
    tools move about 2.2x as fast as these) and ``spread_scale`` the far end of every subject's tool
    separation range (the bag's tools are up to ~15 cm apart, these up to 10). ``one_arm_fraction`` of the episodes (drawn from their
    own stream, so the rest of the plan is unchanged) hold one tool still throughout, and
    ``pause_free_fraction`` of them (their own stream too) have no joint pause."""
    for name, v in (("--one-arm-fraction", one_arm_fraction), ("--pause-free-fraction", pause_free_fraction)):
        if not (math.isfinite(v) and 0.0 <= v <= 1.0):
            raise SurgkitError(f"must be in [0, 1], got {v}", field=name)
    if not (math.isfinite(speed_scale) and 0.1 <= speed_scale <= 10.0):
        raise SurgkitError(f"must be in [0.1, 10], got {speed_scale}", field="--tool-speed-scale")
    if not (math.isfinite(spread_scale) and 0.1 <= spread_scale <= 3.0):
        raise SurgkitError(f"must be in [0.1, 3], got {spread_scale}", field="--tool-spread-scale")
    from surgkit.core.fileio import check_output
    from surgkit.core.progress import track

    plan = plan_episodes(minutes, seed, episode_seconds, autocamera_fraction)
    check_output(out, force)
    splits = make_splits(plan, seed)
    t0 = time.perf_counter()
    stats = _Stats()
    file_attrs = {"generator": "surgkit synth camera", "seed": seed, "minutes": minutes,
                  "episode_seconds": episode_seconds, "autocamera_fraction": autocamera_fraction,
                  "tool_speed_scale": float(speed_scale), "one_arm_fraction": float(one_arm_fraction),
                  "pause_free_fraction": float(pause_free_fraction), "tool_spread_scale": float(spread_scale),
                  "rate_hz": RATE_HZ, "frame": "scene", "keyhole_m": [float(v) for v in KEYHOLE_M],
                  "camera": asdict(camera)}
    with FileWriter(out, "synth camera", force=force, attrs=file_attrs) as w:
        arm_rng, pause_rng = np.random.default_rng([seed, 8]), np.random.default_rng([seed, 9])
        for p in plan:
            p["speed_scale"], p["spread_scale"] = float(speed_scale), float(spread_scale)
            if one_arm_fraction > 0 and arm_rng.random() < one_arm_fraction:
                p["hold_tool"] = int(arm_rng.integers(2))
            if pause_free_fraction > 0 and pause_rng.random() < pause_free_fraction:
                p["pause_free"] = True
        for ep in track(_episodes(plan, camera, workers), total=len(plan), description="synth camera"):
            stats.add(ep)
            w.add_episode(ep)
        for name, ids in splits.items():
            w.set_split(name, ids)
    wall = time.perf_counter() - t0
    summary = stats.summary()
    summary.update({"out": str(out), "seed": seed, "wall_s": round(wall, 2),
                    "frames_per_s": round(summary["frames"] / max(wall, 1e-9)),
                    "splits": {k: len(v) for k, v in splits.items()}})
    return summary


def _one(args: tuple[dict[str, Any], CameraModel]) -> Episode:
    p, camera = args
    return make_episode(p["id"], p["operator"], p["subject"], p["trial"], p["seed"], p["seconds"], camera=camera,
                        speed_scale=p.get("speed_scale", 1.0), hold_tool=p.get("hold_tool"),
                        pause_free=p.get("pause_free", False), spread_scale=p.get("spread_scale", 1.0))


def _episodes(plan: list[dict[str, Any]], camera: CameraModel, workers: int):
    if workers <= 1:
        for p in plan:
            yield _one((p, camera))
        return
    import multiprocessing as mp

    with mp.get_context("fork").Pool(workers) as pool:
        yield from pool.imap(_one, [(p, camera) for p in plan], chunksize=1)


class _Stats:
    """Running dataset statistics for the summary (operator mix, active and zoom fractions)."""

    def __init__(self) -> None:
        self.frames = {"autocamera": 0, "joystick": 0}
        self.active = {"autocamera": 0, "joystick": 0}
        self.zoom_frames = 0
        self.ins: list[np.ndarray] = []
        self.out_of_view = {"autocamera": 0, "joystick": 0}
        self.episodes = 0
        self.zoom_events = 0
        self.ins_std_within: list[float] = []
        self.dist_std_within: list[float] = []

    def add(self, ep: Episode) -> None:
        op = ep.attrs["operator"]
        n = ep.n
        self.episodes += 1
        self.frames[op] += n
        self.active[op] += int(ep.streams["teacher_active"].sum())
        if op == "autocamera":
            ins = np.linalg.norm(ep.streams["ecm_cmd_m"] - KEYHOLE_M, axis=1)
            z = np.abs(np.diff(ins)) > 1e-6
            self.zoom_frames += int(z.sum())
            self.zoom_events += int((z[1:] & ~z[:-1]).sum() + (z[0] if len(z) else 0))
            self.ins.append(ins)
            self.ins_std_within.append(float(ins.std()))
            m = 0.5 * (ep.streams["psm1_tip_m"] + ep.streams["psm2_tip_m"])
            self.dist_std_within.append(float(np.linalg.norm(m - ep.streams["ecm_cmd_m"], axis=1).std()))
        self.out_of_view[op] += int(tools_out_of_view(ep).sum())

    def summary(self) -> dict[str, Any]:
        total = sum(self.frames.values())
        auto = self.frames["autocamera"]
        ins = np.concatenate(self.ins) if self.ins else np.zeros(1)
        return {
            "frames": total, "episodes": self.episodes,
            "operator_frames": dict(self.frames),
            "autocamera_fraction": round(auto / max(total, 1), 4),
            "active_fraction": {k: round(self.active[k] / max(v, 1), 4) for k, v in self.frames.items()},
            "tool_out_of_view_fraction": {k: round(self.out_of_view[k] / max(v, 1), 4) for k, v in self.frames.items()},
            "autocamera_zoom": {"zooming_fraction": round(self.zoom_frames / max(auto, 1), 4),
                                "zoom_events_per_min": round(self.zoom_events / max(auto / RATE_HZ / 60.0, 1e-9), 2),
                                "insertion_std_mm": round(float(ins.std()) * 1e3, 2),
                                "insertion_std_within_episode_mm": round(float(np.mean(self.ins_std_within or [0.0])) * 1e3, 2),
                                "distance_std_within_episode_mm": round(float(np.mean(self.dist_std_within or [0.0])) * 1e3, 2),
                                "insertion_range_mm": [round(float(ins.min()) * 1e3, 1), round(float(ins.max()) * 1e3, 1)]},
        }


def look_rotations(axes_w: np.ndarray) -> np.ndarray:
    """Batched :func:`surgkit.core.geometry.look_rotation` with its default +x hint: (N, 3) axes -> (N, 3, 3)."""
    z = axes_w / np.linalg.norm(axes_w, axis=1, keepdims=True)
    hint = np.array([1.0, 0.0, 0.0])
    x = hint - z[:, :1] * z
    bad = np.linalg.norm(x, axis=1) < 1e-6
    if bad.any():
        x[bad] = np.cross(z[bad], [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=2)


def tools_out_of_view(ep: Episode, camera: CameraModel = DEFAULT_CAMERA) -> np.ndarray:
    """(N,) bool: at least one tool outside the image of the recorded ECM pose (axis through the keyhole)."""
    ecm = ep.streams["ecm_tip_m"]
    R = look_rotations(ecm - KEYHOLE_M)
    inside = np.ones(ep.n, dtype=bool)
    for name in ("psm1_tip_m", "psm2_tip_m"):
        pc = np.einsum("ni,nij->nj", ep.streams[name] - ecm, R)  # camera-frame coordinates
        inside &= camera.in_view(pc, np.zeros(3), np.eye(3))
    return ~inside
