"""Why a camera network imitates its teacher offline but not in the MuJoCo loop: each candidate measured.

The GRU is trained on recordings whose ECM column is the *recorded* tip, which trails the
autocamera's command by the synthetic ECM's first-order lag (``ecm_tau_s``, 20 ms). It predicts
the next tip as a step from the last one. In the loop, that step is added to whatever tip the
policy reads as its history and sent to position servos that lag again. The candidates, and
what is run for each (all on the same replayed motion, in the same scene):

* ``servo_lag``: the MuJoCo ECM's lag behind its setpoint on a 20 mm/s ramp, against the
  synthetic ECM's ``tau`` (what the network learned the ECM to do).
* ``feedback``: the GRU reading the *measured* tip as its history against the *setpoint*
  (the tip of its last command), with position servos; and a network-free probe of the same
  channel: the teacher's recorded steps added to the measured tip, or its recorded tips sent
  as they are.
* ``actuation``: both again with the joints set directly (``qpos``): no servo lag at all.
* ``ik_clamps``: the share of ticks whose command hit a joint limit.
* ``priming``: the tool offset over the first second (the primed history, the start pose)
  against the rest of the run.
* ``tool_speed``: the tools' speed percentiles on each source (the episodes run) against the
  training file's (its first 20 episodes).
"""
from __future__ import annotations

from typing import Any

import numpy as np

from surgkit.sim.config import SceneConfig
from surgkit.sim.loop import CameraSim, figures, run_episode
from surgkit.sim.replay import ToolMotion, load_motion

RAMP_SPEED_MPS = 0.02
PRIMING_TICKS = 100


class _Ramp:
    """Sends the tip along a straight line at constant speed (the servo-lag probe)."""

    name = "ramp"

    def __init__(self, start: np.ndarray, direction: np.ndarray, speed: float, dt: float):
        self.start, self.v = np.asarray(start, float), np.asarray(direction, float) * speed * dt

    def reset(self) -> None:
        pass

    def step(self, obs: dict[str, Any]) -> np.ndarray:
        return self.start + self.v * (obs["tick"] + 1)


class _TeacherReplay:
    """The teacher's recorded ECM sent as it is (``absolute``), or its recorded steps added to the
    measured tip (``step_on_measured``): the network-free twin of a residual policy."""

    def __init__(self, kind: str, ecm: np.ndarray):
        self.kind, self.ecm = kind, np.asarray(ecm, float)
        self.name = f"teacher_{kind}"

    def reset(self) -> None:
        pass

    def step(self, obs: dict[str, Any]) -> np.ndarray:
        k = min(int(obs["tick"]), len(self.ecm) - 1)
        if self.kind == "absolute":
            return self.ecm[k]
        step = self.ecm[k] - self.ecm[k - 1] if k else np.zeros(3)
        return np.asarray(obs["ecm_tip_m"], float) + step


def servo_lag_ms(cfg: SceneConfig, seconds: float = 2.0) -> dict[str, float]:
    """Steady lag of the measured tip behind the setpoint on a ramp, in ms (``position`` and ``qpos``)."""
    n = int(seconds * cfg.control_rate_hz)
    t = np.arange(n) / cfg.control_rate_hz
    tools = ToolMotion(t_s=t, psm1=np.tile([0.03, 0.0, 0.02], (n, 1)), psm2=np.tile([-0.03, 0.0, 0.02], (n, 1)))
    out = {}
    for act in ("position", "qpos"):
        sim = CameraSim(cfg.with_(actuation=act))
        sim.set_tools(tools.psm1[0], tools.psm2[0])
        sim.reset(sim.q_looking_at(tools.midpoint()[0], cfg.init_distance_m))
        start = sim.tip_pose()[0]
        rec = run_episode(sim, _Ramp(start, np.array([1.0, 0.0, 0.0]), RAMP_SPEED_MPS, cfg.dt_s), tools)
        steady = slice(n // 2, n)
        gap = np.linalg.norm(rec.desired[steady] - rec.ecm_tip[steady], axis=1)
        out[act] = float(1000.0 * gap.mean() / RAMP_SPEED_MPS)
    return out


def tool_speed_mps(motions: "ToolMotion | list[ToolMotion]") -> dict[str, float]:
    """Percentiles (p50, p95, p99, max) of the faster tool's speed per tick, m/s, pooled over
    every tick of ``motions``; ``n`` ticks."""
    motions = [motions] if isinstance(motions, ToolMotion) else list(motions)
    parts = []
    for m in motions:
        dt = float(m.t_s[1] - m.t_s[0]) if m.n > 1 else 0.01
        parts.append(np.maximum(np.linalg.norm(np.diff(m.psm1, axis=0), axis=1),
                                np.linalg.norm(np.diff(m.psm2, axis=0), axis=1)) / dt)
    v = np.concatenate(parts) if parts else np.zeros(0)
    if not len(v):
        return {"p50": float("nan"), "p95": float("nan"), "p99": float("nan"), "max": float("nan"), "n": 0}
    return {"p50": float(np.percentile(v, 50)), "p95": float(np.percentile(v, 95)),
            "p99": float(np.percentile(v, 99)), "max": float(v.max()), "n": int(len(v))}


def _split_offsets(rec, cfg: SceneConfig) -> tuple[float, float]:
    """Mean tool offset (px) over the first :data:`PRIMING_TICKS` ticks and over the rest."""
    from surgkit.sim.metrics import tool_offset_px

    off = tool_offset_px(0.5 * (rec.psm1 + rec.psm2), rec.cam_pos, rec.cam_R, cfg.camera)
    a, b = off[:PRIMING_TICKS], off[PRIMING_TICKS:]
    return float(np.nanmean(a)) if np.isfinite(a).any() else float("nan"), \
        float(np.nanmean(b)) if np.isfinite(b).any() else float("nan")


def measure(gru_checkpoint, sources: dict[str, dict[str, Any]], train_data, *, cfg: SceneConfig | None = None,
            seconds: float | None = None) -> dict[str, Any]:
    """Every candidate on every source (``{name: {"data": path, "episodes": [ids]}}``).

    Returns ``{"servo_lag_ms", "synthetic_ecm_tau_ms", "tool_speed_mps", "runs"}``; ``runs[source]``
    holds, per variant, the mean tool offset (px), its first-second / rest split, the ECM path
    (m), both-tools-in-view, IK-clamped ticks, and the path and offset ratios to the autocamera
    run with the same actuation.
    """
    from surgkit.data.format import open_file
    from surgkit.sim.metrics import combine
    from surgkit.systems.camera.closed_loop import build_controller
    from surgkit.systems.camera.policies.learned import gru_policy

    cfg = cfg or SceneConfig()
    report: dict[str, Any] = {"servo_lag_ms": servo_lag_ms(cfg), "tool_speed_mps": {}, "runs": {}}
    sf = open_file(train_data)
    first = sf.episode_ids()[0]
    report["synthetic_ecm_tau_ms"] = 1000.0 * float(sf.episode_attrs(first).get("ecm_tau_s", float("nan")))
    report["tool_speed_mps"]["training_file"] = tool_speed_mps([load_motion(sf, e, cfg) for e in sf.episode_ids()[:20]])
    sf.close()
    sims = {act: CameraSim(cfg.with_(actuation=act)) for act in ("position", "qpos")}
    for src, spec in sources.items():
        motions = []
        sf = open_file(spec["data"])
        for eid in spec["episodes"]:
            m = load_motion(sf, eid, cfg, seconds=seconds)
            rec_ecm = np.asarray(sf.stream(eid, "ecm_tip_m"), float) if "ecm_tip_m" in sf.stream_names(eid) else None
            motions.append((m, rec_ecm if rec_ecm is not None and m.info.get("frame") == "scene" else None))
        sf.close()
        report["tool_speed_mps"][src] = tool_speed_mps([m for m, _ in motions])
        variants: list[tuple[str, str, Any]] = [
            ("autocamera", "position", lambda _e: build_controller("autocamera")),
            ("autocamera", "qpos", lambda _e: build_controller("autocamera")),
            ("gru_history_measured", "position", lambda _e: gru_policy(gru_checkpoint, history="measured")),
            ("gru_history_setpoint", "position", lambda _e: gru_policy(gru_checkpoint, history="setpoint")),
            ("gru_history_measured", "qpos", lambda _e: gru_policy(gru_checkpoint, history="measured")),
        ]
        if all(e is not None for _, e in motions):  # the recorded teacher exists in the scene frame
            variants += [(f"teacher_{k}", act, (lambda e, k=k: _TeacherReplay(k, e)))
                         for k in ("absolute", "step_on_measured") for act in ("position", "qpos")]
        rows: dict[str, dict[str, Any]] = {}
        for name, act, make in variants:
            sim = sims[act]
            figs, first_s, rest = [], [], []
            for m, e in motions:
                rec = run_episode(sim, make(e), m)
                figs.append(figures(rec, sim.cfg))
                a, b = _split_offsets(rec, sim.cfg)
                first_s.append(a)
                rest.append(b)
            tot = combine(figs, width_px=sim.cfg.camera.width_px)
            rows[f"{name}/{act}"] = {
                "mean_tool_offset_px": tot["mean_tool_offset_px"], "p95_tool_offset_px": tot["p95_tool_offset_px"],
                "offset_first_second_px": float(np.nanmean(first_s)), "offset_after_px": float(np.nanmean(rest)),
                "ecm_path_m": tot["ecm_path_m"], "frac_both_tools_in_view": tot["frac_both_tools_in_view"],
                "ik_clamped_frac": tot["ik_clamped_frames"] / tot["frames"], "frames": tot["frames"]}
        for key, r in rows.items():
            ref = rows[f"autocamera/{key.split('/')[1]}"]
            r["offset_ratio"] = r["mean_tool_offset_px"] / ref["mean_tool_offset_px"]
            r["path_ratio"] = r["ecm_path_m"] / ref["ecm_path_m"] if ref["ecm_path_m"] > 0 else float("nan")
        report["runs"][src] = rows
    return report


def table(report: dict[str, Any]) -> list[str]:
    """Printable lines of :func:`measure`'s report."""
    lag = report["servo_lag_ms"]
    lines = [f"servo lag on a {RAMP_SPEED_MPS * 1000:.0f} mm/s ramp: position {lag['position']:.1f} ms, "
             f"qpos {lag['qpos']:.1f} ms; the synthetic ECM the network learned: tau {report['synthetic_ecm_tau_ms']:.0f} ms"]
    for src, s in report["tool_speed_mps"].items():
        lines.append(f"tool speed {src:14s} p50 {1000 * s['p50']:6.1f}  p95 {1000 * s['p95']:6.1f}  "
                     f"p99 {1000 * s['p99']:6.1f}  max {1000 * s['max']:7.1f} mm/s")
    lines.append(f"{'source':10s} {'variant':34s} {'off_px':>7s} {'ratio':>6s} {'1st s':>6s} {'after':>6s} "
                 f"{'path':>6s} {'both%':>6s} {'clamp%':>6s}")
    for src, rows in report["runs"].items():
        for key, r in rows.items():
            lines.append(f"{src:10s} {key:34s} {r['mean_tool_offset_px']:7.1f} {r['offset_ratio']:6.2f} "
                         f"{r['offset_first_second_px']:6.1f} {r['offset_after_px']:6.1f} {r['path_ratio']:6.2f} "
                         f"{100 * r['frac_both_tools_in_view']:6.1f} {100 * r['ik_clamped_frac']:6.2f}")
    return lines

