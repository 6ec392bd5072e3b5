"""Synthetic camera-control data standing in for seed 000's wire-chaser study (see docs/CAMERA_SIM.md).

Each episode: two tool tips (PSM1 = right, PSM2 = left) doing a wire-chaser-like task
near the board, and an ECM driven either by the autocamera teacher
(:mod:`surgkit.systems.camera.policies.autocamera`) or by a human-like joystick operator
(:mod:`surgkit.systems.camera.policies.joystick`), sampled at 100 Hz in the ``scene`` frame
(:mod:`surgkit.core.geometry`).

Tool motion is built from *phases*: a joint pause (0.1-3 s), a move of one tool, or a
move of both.  Every move is a minimum-jerk profile (bell-shaped speed) along a
straight or gently curved path, timed so that its peak speed stays below the
subject's ``vmax_mps`` (< 0.1 m/s).  Targets keep the tools 1-10 cm apart with PSM1 on
the right, and the midpoint in a subject-sized box on the board.  A slow hand drift
(~0.15 mm) and white sensor noise (0.1 mm) are added to give the *measured* tips
the operators see.  Filling the arrays is vectorised per segment; only the operator
loop runs per tick.
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, replace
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

RATE_HZ = 100.0
N_SUBJECTS = 20
SUBJECT_STYLE_SEED = 20_000  # subjects keep their style across files made with different --seed
# Half the task board's extent in x, y (m), less a 1 cm margin: the closed-loop sim's board is
# 0.20 x 0.16 m centred on the scene origin (surgkit.sim.config), and the tools work over it.
BOARD_HALF_M = (0.09, 0.07)


@dataclass(frozen=True)
class ToolStyle:
    """How one subject moves the tools."""

    vmax_mps: float = 0.06  # cap on each move's peak tip speed
    workspace_m: float = 0.06  # side of the box the midpoint roams in (x, y)
    sep_m: tuple[float, float] = (0.015, 0.09)  # tool separation range of move targets
    p_pause: float = 0.3  # probability that the next phase is a joint pause
    p_single: float = 0.35  # probability that only one tool moves
    p_path: float = 0.5  # probability that a move follows a curved path (wire following)
    pause_scale: float = 1.0  # multiplies pause lengths


def subject_style(subject: int) -> ToolStyle:
    """The (fixed) style of subject ``subject`` (0-based): speed, workspace, pausing habits."""
    rng = np.random.default_rng([SUBJECT_STYLE_SEED, subject])
    lo = rng.uniform(0.010, 0.025)
    return ToolStyle(
        vmax_mps=float(rng.uniform(0.035, 0.085)),
        workspace_m=float(rng.uniform(0.01, 0.05)),
        sep_m=(float(lo), float(rng.uniform(max(lo + 0.025, 0.04), 0.10))),
        p_pause=float(rng.uniform(0.2, 0.4)),
        p_single=float(rng.uniform(0.2, 0.5)),
        p_path=float(rng.uniform(0.3, 0.7)),
        pause_scale=float(rng.uniform(0.6, 1.4)),
    )


def minjerk(tau: np.ndarray) -> np.ndarray:
    """Minimum-jerk position profile on [0, 1]; its derivative is the bell-shaped speed."""
    return tau ** 3 * (10.0 + tau * (-15.0 + 6.0 * tau))


def lowpass1(x: np.ndarray, a: float, y0: np.ndarray | None = None) -> np.ndarray:
    """First-order low-pass ``y[n] = a y[n-1] + (1 - a) x[n]`` along axis 0, with ``y[-1] = y0`` (default 0).

    Computed as a convolution with the truncated impulse response (truncated where
    a^k < 1e-12), which is vectorised and avoids importing scipy.signal (slow to load).
    """
    x = np.asarray(x, float)
    n = len(x)
    L = min(n, int(math.ceil(math.log(1e-12) / math.log(a))) if 0 < a < 1 else 1)
    h = (1.0 - a) * a ** np.arange(L)
    y = np.stack([np.convolve(x[:, j], h)[:n] for j in range(x.shape[1])], axis=1)
    if y0 is not None:
        y += a ** np.arange(1, n + 1)[:, None] * np.asarray(y0, float)[None, :]
    return y


def _loguniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))


@dataclass
class ToolMotion:
    """Clean and measured tool tips of one episode, plus the segment bookkeeping tests use."""

    clean1: np.ndarray  # (N, 3) noise-free PSM1 tip, m
    clean2: np.ndarray
    meas1: np.ndarray  # (N, 3) measured (drift + sensor noise)
    meas2: np.ndarray
    moves: list[tuple[int, int, int]]  # (tool 1|2, first tick, end tick) of each move
    pauses: list[tuple[int, int]]  # (first tick, end tick) of each joint pause


def simulate_tools(rng: np.random.Generator, n: int, style: ToolStyle = ToolStyle(), *,
                   rate_hz: float = RATE_HZ, noise_m: float = 1e-4, drift_m: float = 1.5e-4,
                   hold_tool: int | None = None) -> ToolMotion:
    """Generate ``n`` ticks of two-tool motion (see the module docstring).

    ``hold_tool`` (0: PSM1, 1: PSM2) is held where it starts for the whole episode while the
    other does every move (an assistant's retractor beside the working tool, as in a one-arm
    recording replayed with a still second tool)."""
    dt = 1.0 / rate_hz
    # the episode's work area on the board (scene frame: board top at z = 0)
    centre = np.array([rng.uniform(-0.025, 0.025), rng.uniform(-0.02, 0.03), rng.uniform(0.012, 0.03)])
    half = np.array([style.workspace_m / 2, style.workspace_m / 2, 0.01])
    lo_lim = np.array([-BOARD_HALF_M[0], -BOARD_HALF_M[1], 0.003])  # tool targets stay over the board
    hi_lim = np.array([BOARD_HALF_M[0], BOARD_HALF_M[1], 0.047])

    def sample_sep() -> np.ndarray:
        # PSM1 is the right tool: the separation points to +x within +-55 deg, nearly level
        d = rng.uniform(*style.sep_m)
        ang = rng.uniform(-0.96, 0.96)
        v = np.array([math.cos(ang), math.sin(ang), rng.uniform(-0.15, 0.15)])
        return d * v / np.linalg.norm(v)

    def clip_point(p: np.ndarray) -> np.ndarray:
        return np.clip(p, lo_lim, hi_lim)

    m = centre + rng.uniform(-1, 1, 3) * half * 0.5
    s = sample_sep()
    pos = [clip_point(m + s / 2), clip_point(m - s / 2)]
    segs: list[list[tuple[int, int, np.ndarray, np.ndarray, np.ndarray]]] = [[], []]
    moves: list[tuple[int, int, int]] = []
    pauses: list[tuple[int, int]] = []

    def plan_move(tool: int, target: np.ndarray, t0: int) -> int:
        p0 = pos[tool]
        delta = target - p0
        D = float(np.linalg.norm(delta))
        if D < 2e-3:
            return t0
        bump = np.zeros(3)
        if rng.random() < style.p_path:  # curved path: a sideways bow of up to 30% of the length
            perp = np.cross(delta, [0.0, 0.0, 1.0])
            if np.linalg.norm(perp) > 1e-9:
                bump = rng.uniform(-0.3, 0.3) * D * perp / np.linalg.norm(perp)
        # peak speed of p0 + delta s + 4 bump s(1-s) under min-jerk s: <= 1.875 sqrt(D^2 + 16 b^2) / T
        v_peak = rng.uniform(0.55, 1.0) * style.vmax_mps
        T = max(0.25, 1.875 * math.sqrt(D * D + 16 * float(bump @ bump)) / v_peak)
        k = max(2, int(math.ceil(T * rate_hz)))
        segs[tool].append((t0, t0 + k, p0.copy(), target.copy(), bump))
        moves.append((tool + 1, t0, t0 + k))
        pos[tool] = target.copy()
        return t0 + k

    t = 0
    while t < n:
        u = rng.random()
        if u < style.p_pause:
            k = int(round(min(max(_loguniform(rng, 0.1, 3.0) * style.pause_scale, 0.1), 3.0) * rate_hz))
            pauses.append((t, t + k))
            t += k
            continue
        m_now = 0.5 * (pos[0] + pos[1])
        step = rng.normal(0.0, 0.5, 3) * half
        m_new = np.clip(m_now + step, centre - half, centre + half)
        s_new = sample_sep()
        if hold_tool is not None:
            tool = 1 - int(hold_tool)
            target = clip_point(pos[hold_tool] + (s_new if tool == 0 else -s_new))
            t = plan_move(tool, target, t)
        elif u < style.p_pause + (1 - style.p_pause) * style.p_single:
            tool = int(rng.integers(2))
            other = pos[1 - tool]
            target = clip_point(other + (s_new if tool == 0 else -s_new))
            t = plan_move(tool, target, t)
        else:
            lag = int(round(rng.uniform(0.0, 0.15) * rate_hz))  # the hands rarely start together
            first = int(rng.integers(2))
            targets = [clip_point(m_new + s_new / 2), clip_point(m_new - s_new / 2)]
            e1 = plan_move(first, targets[first], t)
            e2 = plan_move(1 - first, targets[1 - first], t + lag)
            t = max(e1, e2, t + 1)

    clean = []
    for tool in range(2):
        arr = np.empty((t + 1, 3))
        last_end, last_pos = 0, None
        for (i0, i1, p0, p1, bump) in segs[tool]:
            arr[last_end:i0] = p0  # hold where the previous move ended
            tau = np.arange(1, i1 - i0 + 1) / (i1 - i0)
            sv = minjerk(tau)[:, None]
            arr[i0:i1] = p0 + (p1 - p0) * sv + 4.0 * bump * sv * (1.0 - sv)
            last_end, last_pos = i1, p1
        if last_pos is None:
            last_pos = pos[tool]
        arr[last_end:] = last_pos
        clean.append(arr[:n])

    def drift() -> np.ndarray:
        # slow hand drift: white noise through two ~1 Hz first-order low-passes, scaled to drift_m rms per axis
        a = math.exp(-2 * math.pi * 1.0 * dt)
        y = lowpass1(lowpass1(rng.normal(size=(n, 3)), a), a)
        sd = y[n // 10:].std() if n > 20 else 1.0
        return y * (drift_m / max(sd, 1e-12))

    meas1 = clean[0] + drift() + rng.normal(0.0, noise_m, (n, 3))
    meas2 = clean[1] + drift() + rng.normal(0.0, noise_m, (n, 3))
    moves = [mv for mv in moves if mv[1] < n]
    pauses = [p for p in pauses if p[0] < n]
    return ToolMotion(clean[0], clean[1], meas1, meas2, moves, pauses)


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
                 hold_tool: int | None = None) -> Episode:
    """Simulate one episode (tools + camera operator) and return it as an :class:`Episode`.

    ``speed_scale`` multiplies the subject's peak tool speed (``ToolStyle.vmax_mps``);
    ``hold_tool`` keeps one tool still (:func:`simulate_tools`)."""
    if operator not in ("autocamera", "joystick"):
        raise SurgkitError(f"unknown operator {operator!r}", field="operator")
    rng = np.random.default_rng(seed)
    n = max(2, int(round(seconds * rate_hz)))
    style = subject_style(subject)
    style = replace(style, vmax_mps=style.vmax_mps * float(speed_scale))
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
        "hold_tool": -1 if hold_tool is None else int(hold_tool),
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
             workers: int = 1, speed_scale: float = 1.0, one_arm_fraction: float = 0.0) -> dict[str, Any]:
    """Simulate the dataset and write it to ``out``; returns a summary dict (frames, mix, speed, zoom stats).

    ``speed_scale`` multiplies every subject's peak tool speed (1: the seed-000 set; the dVRK bag's
    tools move about 2.2x as fast as these). ``one_arm_fraction`` of the episodes (drawn from their
    own stream, so the rest of the plan is unchanged) hold one tool still throughout."""
    if not (0.0 <= one_arm_fraction <= 1.0):
        raise SurgkitError(f"must be in [0, 1], got {one_arm_fraction}", field="--one-arm-fraction")
    if not (math.isfinite(speed_scale) and 0.1 <= speed_scale <= 10.0):
        raise SurgkitError(f"must be in [0.1, 10], got {speed_scale}", field="--tool-speed-scale")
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
                  "rate_hz": RATE_HZ, "frame": "scene", "keyhole_m": [float(v) for v in KEYHOLE_M],
                  "camera": asdict(camera)}
    with FileWriter(out, "synth camera", force=force, attrs=file_attrs) as w:
        arm_rng = np.random.default_rng([seed, 8])
        for p in plan:
            p["speed_scale"] = float(speed_scale)
            if one_arm_fraction > 0 and arm_rng.random() < one_arm_fraction:
                p["hold_tool"] = int(arm_rng.integers(2))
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
                        speed_scale=p.get("speed_scale", 1.0), hold_tool=p.get("hold_tool"))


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
