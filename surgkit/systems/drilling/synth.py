"""``synth drilling``: the scripted expert's demonstrations, written in format version 2.

Each episode is one successful cut of a freshly drawn shell (a run that fails is dropped and
another shell drawn; the count is reported as ``rejected``):

* ``images/side``: the 64 x 64 x 3 side view of every tick as PNG stills, ``frame_index`` =
  the row, ``time_s`` = the episode's ``time_s``; ``calibration/``: K (exact, MuJoCo fovy) and
  ``T_frame_camera`` (the side camera in the ``scene`` frame, with this shell's shift);
* streams (scene frame, SI): ``action_m`` (N, 3) a = (u, v, w), the burr centre commanded at
  tick i; ``burr_m`` (N, 3) the measured burr centre when image i was taken; ``burr_substeps_m``
  (N, 3 S) the burr centre after each of the S removal substeps of tick i (x0, y0, z0, x1, ...);
  ``force_n`` (N,) the tick's peak cutting force; ``through_fraction`` (N,) the share of the
  window's sectors cut through after the tick;
* attributes: ``user`` "expert", ``trial`` the demo index, ``rate_hz``, ``frame`` "scene",
  ``task`` "drilling", ``period_ticks`` (the expert's nominal ticks per revolution), the
  outcome and completion time, and every drawn shell parameter as ``shell_*``.

``mask/train`` lists every episode.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from surgkit.core.errors import SurgkitError
from surgkit.core.fileio import check_output
from surgkit.data.episode import Episode
from surgkit.systems.drilling.closed_loop import shell_seeds
from surgkit.systems.drilling.config import DrillConfig, sample_shell
from surgkit.systems.drilling.expert import ExpertPolicy
from surgkit.systems.drilling.loop import RunRecord, run_episode
from surgkit.systems.drilling.scene import camera_geometry

STREAMS = {
    "action_m": {"unit": "m", "columns": ["u", "v", "w"], "frame": "scene"},
    "burr_m": {"unit": "m", "columns": ["x", "y", "z"], "frame": "scene"},
    "force_n": {"unit": "N"},
    "through_fraction": {"unit": "1"},
}


def _substeps(rec: RunRecord, S: int) -> np.ndarray:
    """(N, 3 S): the substep path of each tick (padded with its last point if a tick stopped early)."""
    f = rec.burr_fine_m[1:]
    need = rec.n * S
    if len(f) < need:
        f = np.concatenate([f, np.repeat(f[-1:], need - len(f), axis=0)])
    return f[:need].reshape(rec.n, 3 * S)


def episode_of(rec: RunRecord, k: int, cfg: DrillConfig, policy: ExpertPolicy | None) -> Episode:
    """The demonstration as an :class:`Episode` (without its images)."""
    S = cfg.substeps
    streams = {"action_m": rec.actions_m, "burr_m": rec.burr_m, "burr_substeps_m": _substeps(rec, S),
               "force_n": rec.force_n, "through_fraction": rec.through_fraction}
    attrs_sub = {"unit": "m", "frame": "scene", "substep_hz": cfg.control_hz * S,
                 "columns": [f"{c}{j}" for j in range(S) for c in "xyz"]}
    return Episode(
        id=f"demo_{k:03d}", time_s=rec.t_s, streams=streams,
        stream_attrs={**STREAMS, "burr_substeps_m": attrs_sub},
        attrs={"user": "expert", "trial": str(k), "source_file": "synth drilling", "rate_hz": cfg.control_hz,
               "frame": "scene", "task": "drilling", "operator": "scripted expert", "outcome": rec.outcome,
               "completion_time_s": rec.time_s,
               "period_ticks": policy.period_ticks() if policy is not None else 0,
               "max_penetration_m": rec.info["max_penetration_m"], **rec.shell.attrs()},
    )


def generate(out: str | Path, demos: int, seed: int, *, finetune: bool = False, force: bool = False,
             cfg: DrillConfig | None = None, progress: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """Write ``demos`` successful expert demonstrations to ``out``; returns a summary.

    :param finetune: draw the fine-tuning shell (another colour, material and thickness).
    """
    from surgkit.data.format import FileWriter
    from surgkit.data.image_store import ImageWriter

    cfg = cfg or DrillConfig()
    if demos < 1:
        raise SurgkitError(f"--demos must be at least 1, got {demos}", field="--demos")
    check_output(out, force)
    kind = "finetune" if finetune else "eggshell"
    policy = ExpertPolicy(cfg, seed=seed)
    budget = 3 * demos + 10
    seeds = shell_seeds(seed, budget, "finetune-demo" if finetune else "demo")
    t0 = time.perf_counter()
    ids, rejected, ticks, times = [], 0, [], []
    attrs = {"generator": "surgkit synth drilling", "seed": seed, "shell_kind": kind, "control_hz": cfg.control_hz,
             "image_px": cfg.image_px, "window_diameter_m": cfg.window_diameter_m,
             "burr_radius_m": cfg.burr_radius_m}
    from surgkit.systems.drilling.scene import DrillSim

    sim = DrillSim(cfg, sample_shell(seeds[0], kind, cfg))
    try:
        with FileWriter(out, "synth drilling", force=force, attrs=attrs, compression_level=0) as w:
            for s in seeds:
                if len(ids) == demos:
                    break
                rec = run_episode(cfg, sample_shell(s, kind, cfg), policy, keep_images=True, sim=sim)
                if rec.outcome != "success":
                    rejected += 1
                    continue
                ep = episode_of(rec, len(ids), cfg, policy)
                g = w.add_episode(ep)
                iw = ImageWriter(g, "side", geometry=camera_geometry(cfg, rec.shell), attrs={"color": "rgb"})
                for i, img in enumerate(rec.images or []):
                    iw.add(rgb=img, frame_index=i, time_s=float(rec.t_s[i]))
                iw.finish()
                ids.append(ep.id)
                ticks.append(rec.n)
                times.append(rec.time_s)
                if progress is not None:
                    progress(len(ids), demos)
            if len(ids) < demos:
                raise SurgkitError(f"only {len(ids)} of {demos} expert runs succeeded in {budget} shells", path=out)
            w.set_split("train", ids)
    finally:
        sim.close()
    wall = time.perf_counter() - t0
    return {"out": str(out), "episodes": len(ids), "rejected": rejected, "shell_kind": kind, "seed": seed,
            "ticks": {"mean": float(np.mean(ticks)), "min": int(min(ticks)), "max": int(max(ticks))},
            "completion_time_s": {"mean": float(np.mean(times)), "min": float(min(times)), "max": float(max(times))},
            "wall_s": wall, "bytes": Path(out).stat().st_size}
