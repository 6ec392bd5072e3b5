"""``sim drilling``: a controller in closed loop on seeded test shells, and its report.

Controllers are the drilling system's own table (:data:`CONTROLLERS`, name -> factory), not the
shared registry's: those drive the endoscope in ``sim camera``, and a drilling policy cannot.
A factory takes ``seed``, ``cfg`` and ``checkpoint`` keywords and returns a streaming policy
(``reset()``; ``step(obs) -> (u, v, w) | None``, obs from :func:`surgkit.systems.drilling.loop.observation`;
an optional ``needs_image = False`` skips rendering for it).

Smoothness: the burr centre at every removal substep (20 Hz), low-pass filtered (zero-phase
4th-order Butterworth, 2 Hz: above the helix and the tremor, below the vibration), then the
mean squared jerk (m^2/s^6) and the LDLJ of :mod:`surgkit.metrics.smoothness`.
"""
from __future__ import annotations

import importlib
import math
from pathlib import Path
from typing import Any

import numpy as np

from surgkit.core.errors import SurgkitError
from surgkit.metrics.smoothness import ldlj, lowpass, mean_squared_jerk, wilson_ci
from surgkit.systems.drilling.evaluate import jerk_score
from surgkit.systems.drilling.config import SHELL_KINDS, DrillConfig, sample_shell
from surgkit.systems.drilling.loop import FAILURES, RunRecord, run_episode

CONTROLLERS: dict[str, str] = {
    "expert": "surgkit.systems.drilling.expert:make",
    "clc": "surgkit.systems.drilling.clc:make",
    "heco": "surgkit.systems.drilling.policies:make_heco",
    "vae": "surgkit.systems.drilling.policies:make_vae",
}
JERK_CUTOFF_HZ = 2.0
PURPOSE = {"test": 1, "demo": 2, "finetune-demo": 3}  # separate seed streams: test shells are never demo shells


def shell_seeds(seed: int, n: int, purpose: str = "test") -> list[int]:
    """``n`` shell seeds drawn from (seed, purpose)."""
    return [int(s) for s in np.random.SeedSequence([int(seed), PURPOSE[purpose]]).generate_state(n)]


def make_policy(name: str, *, seed: int = 0, cfg: DrillConfig | None = None, checkpoint: str | Path | None = None):
    """Build the drilling controller ``name`` from :data:`CONTROLLERS`."""
    if name not in CONTROLLERS:
        raise SurgkitError(f"unknown drilling controller {name!r}; choose one of {sorted(CONTROLLERS)}",
                           field="--controller")
    mod, _, fn = CONTROLLERS[name].partition(":")
    return getattr(importlib.import_module(mod), fn)(seed=seed, cfg=cfg, checkpoint=checkpoint)


def smoothness(rec: RunRecord, cfg: DrillConfig) -> tuple[float, float]:
    """(mean squared jerk in m^2/s^6, LDLJ) of the run's low-passed substep burr path."""
    rate = cfg.control_hz * cfg.substeps
    x = lowpass(rec.burr_fine_m, rate, JERK_CUTOFF_HZ)
    return mean_squared_jerk(x, 1.0 / rate), ldlj(x, 1.0 / rate)


def run_summary(rec: RunRecord, cfg: DrillConfig) -> dict[str, Any]:
    """One run's line in the report."""
    msj, dlj = smoothness(rec, cfg)
    return {"shell_seed": rec.shell.seed, "outcome": rec.outcome, "cause": rec.cause, "time_s": rec.time_s,
            "ticks": rec.n, "thickness_m": rec.shell.thickness_m,
            "max_penetration_m": rec.info["max_penetration_m"], "max_crack_ratio": rec.info["max_crack_ratio"],
            "msj_m2_s6": msj, "ldlj": dlj, "jerk_score": jerk_score(msj), "wall_s": rec.wall_s}


def _mean(v: list[float]) -> float | None:
    v = [x for x in v if np.isfinite(x)]
    return float(np.mean(v)) if v else None


def report(runs: list[dict[str, Any]], **head: Any) -> dict[str, Any]:
    """Totals over runs: success with its Wilson 95 % interval, times, failures by cause, smoothness."""
    n = len(runs)
    ok = [r for r in runs if r["outcome"] == "success"]
    lo, hi = wilson_ci(len(ok), n)
    by = {c: sum(r["outcome"] == c for r in runs) for c in FAILURES}
    how = {c: sum(r["cause"] == c for r in runs) for c in ("crack", "membrane")}
    t_ok = [r["time_s"] for r in ok]
    return {
        **head, "n": n, "success": len(ok) / n if n else None, "success_ci95": [lo, hi],
        "time_s": _mean(t_ok), "time_s_sd": float(np.std(t_ok)) if t_ok else None,
        "failures": by, "breakthrough_by": how,
        "msj_m2_s6": _mean([r["msj_m2_s6"] for r in runs]), "ldlj": _mean([r["ldlj"] for r in runs]),
        "jerk_score": _mean([r["jerk_score"] for r in runs]),
        "jerk_score_def": "RMS jerk of the low-passed burr path, mm/s^3 (1000 sqrt(msj_m2_s6))",
        "jerk_filter": f"zero-phase Butterworth order 4, {JERK_CUTOFF_HZ:g} Hz, on the "
                       f"{DrillConfig().control_hz * DrillConfig().substeps:g} Hz burr path",
        "wall_s_per_run": _mean([r["wall_s"] for r in runs]),
        "runs": runs,
    }


def simulate(controller: str, shells: int, seed: int, *, shell_kind: str = "eggshell",
             checkpoint: str | Path | None = None, video: str | Path | None = None,
             video_size: tuple[int, int] = (320, 240), still: str | Path | None = None,
             force: bool = False, cfg: DrillConfig | None = None, progress: Any = None,
             record: str | Path | None = None) -> dict[str, Any]:
    """Run ``controller`` on ``shells`` seeded test shells; the report of :func:`report`.

    :param record: write every run (no images) to this surgkit file, one episode per shell
        (streams as a demonstration's, attributes ``outcome``, ``cause``, ``controller``), for
        ``surgkit eval --metric jerk``.
    :param video: mp4 of the first shell's run (side view | overview), via :mod:`surgkit.sim.video`;
        :param still: with it, a PNG of the side view at that run's last tick.
    """
    cfg = cfg or DrillConfig()
    if shells < 1:
        raise SurgkitError(f"--shells must be at least 1, got {shells}", field="--shells")
    if not (math.isfinite(cfg.arm_error_m) and 0.0 <= cfg.arm_error_m <= 200e-6):
        raise SurgkitError(f"must be in [0, 200] um, got {cfg.arm_error_m * 1e6:g}", field="--arm-error-um")
    if shell_kind not in SHELL_KINDS:
        raise SurgkitError(f"unknown shell {shell_kind!r}; choose one of {sorted(SHELL_KINDS)}", field="--shell")
    from surgkit.systems.drilling.scene import DrillSim

    if record is not None:
        from surgkit.core.fileio import check_output

        check_output(record, force)
    policy = make_policy(controller, seed=seed, cfg=cfg, checkpoint=checkpoint)
    runs, recs = [], []
    seeds = shell_seeds(seed, shells, "test")
    sim = DrillSim(cfg, sample_shell(seeds[0], shell_kind, cfg))
    try:
        for k, s in enumerate(seeds):
            rec = run_episode(cfg, sample_shell(s, shell_kind, cfg), policy, sim=sim)
            runs.append(run_summary(rec, cfg))
            if record is not None:
                recs.append(rec)
            if progress is not None:
                progress(k + 1, shells, runs[-1])
    finally:
        sim.close()
    out = report(runs, controller=controller, shell_kind=shell_kind, seed=seed,
                 checkpoint=None if checkpoint is None else str(checkpoint), arm_error_m=cfg.arm_error_m)
    if record is not None:
        out["record"] = write_record(record, recs, cfg, controller, force)
    if video is not None:
        out["video"] = record_video(policy, cfg, sample_shell(seeds[0], shell_kind, cfg), video, video_size,
                                    still, runs[0]["ticks"], force, title=controller)
    return out


def write_record(path: str | Path, recs: list, cfg: DrillConfig, controller: str, force: bool) -> str:
    """The runs as a surgkit file (no images): the streams of a demonstration, one episode per shell."""
    from surgkit.data.format import FileWriter
    from surgkit.systems.drilling.synth import episode_of

    with FileWriter(path, "sim drilling", force=force, attrs={"controller": controller}) as w:
        ids = []
        for k, rec in enumerate(recs):
            if rec.n == 0:
                continue
            ep = episode_of(rec, k, cfg, None)
            ep.id = f"run_{k:03d}"
            ep.attrs.update({"user": controller, "operator": controller, "source_file": "sim drilling",
                             "cause": rec.cause or "", "controller": controller})
            w.add_episode(ep)
            ids.append(ep.id)
        w.set_split("test", ids)
    return str(path)


def record_video(policy: Any, cfg: DrillConfig, shell, video: str | Path, size: tuple[int, int],
                 still: str | Path | None, ticks: int, force: bool, title: str = "") -> dict[str, Any]:
    """Run one shell again with a :class:`surgkit.sim.video.VideoRecorder` attached (2 fps, real time)."""
    from surgkit.sim.video import VideoRecorder

    holder: dict[str, Any] = {}

    def hook(sim) -> None:
        holder["rec"] = VideoRecorder(sim, video, width=size[0], height=size[1], fps=cfg.control_hz,
                                      title=title, still=still, still_tick=max(ticks - 1, 0), force=force)

    def on_tick(sim, i: int) -> None:
        sim.upload(holder["rec"].renderer)
        holder["rec"].tick(i)

    ok = False
    try:
        rec = run_episode(cfg, shell, policy, on_tick=on_tick, sim_hook=hook)
        ok = True
    finally:
        if "rec" in holder:
            holder["rec"].close(ok=ok)
    return {"path": str(video), "still": None if still is None else str(still), "frames": holder["rec"].frames,
            "outcome": rec.outcome, "shell_seed": shell.seed}
