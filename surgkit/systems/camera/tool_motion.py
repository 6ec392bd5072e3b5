"""Synthetic tool motion for the camera data (see docs/CAMERA_SIM.md, "Tool motion").

Tool motion is built from *phases*: a joint pause (0.1-3 s), a move of one tool, or a
move of both.  Every move is a minimum-jerk profile (bell-shaped speed) along a
straight or gently curved path, timed so that its peak speed stays below the
subject's ``vmax_mps``.  Targets keep the tools 1-10 cm apart with PSM1 on the right,
and the midpoint in a subject-sized box on the board.  A slow hand drift (~0.15 mm) and
white sensor noise (0.1 mm) are added to give the *measured* tips the operators see.
Filling the arrays is vectorised per segment.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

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
