"""``surgkit sim camera`` as a library function: controllers x episodes -> figures JSON."""
from __future__ import annotations

import importlib
import inspect
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from surgkit.data.format import open_file
from surgkit.core.errors import SurgkitError
from surgkit.core.policy import Policy
from surgkit.models.registry import controllers, make_controller
from surgkit.sim.config import SceneConfig
from surgkit.sim.ecm import SCOPES_DEG
from surgkit.sim.loop import CameraSim, figures, run_episode
from surgkit.sim.metrics import JERK_UNIT, combine
from surgkit.sim.replay import load_motion, select_episodes


def controller_factory(name: str):
    """The registered factory of controller ``name`` (imported from its registry import string).

    :raises SurgkitError: for an unknown name, or one whose module or function cannot be imported.
    """
    CONTROLLERS = controllers()
    if name not in CONTROLLERS:
        raise SurgkitError(f"unknown controller {name!r}; choose one of {sorted(CONTROLLERS)}", field="--controller")
    mod, fn = CONTROLLERS[name].split(":")
    try:
        return getattr(importlib.import_module(mod), fn)
    except (ImportError, AttributeError) as e:
        raise SurgkitError(f"controller {name!r} is registered but not available ({e})", field="--controller") from None


def list_controllers() -> list[tuple[str, str]]:
    """(name, one-line description) of every registered controller."""
    out = []
    for name in sorted(controllers()):
        try:
            f = controller_factory(name)
            mod = inspect.getmodule(f)
            doc = ((mod.__doc__ if mod else "") or f.__doc__ or "").strip().splitlines()
            desc = doc[0] if doc else ""
            takes = "checkpoint" in inspect.signature(f).parameters
            out.append((name, desc + ("  [--checkpoint RUN]" if takes else "")))
        except SurgkitError as e:
            out.append((name, f"(unavailable: {e})"))
    return out


def build_controller(name: str, checkpoint: str | Path | None = None, **options: Any) -> Policy:
    """Instantiate a registered controller, passing ``checkpoint`` to factories that take one and
    ``options`` (e.g. the GRU's ``history``) to factories that name them."""
    f = controller_factory(name)
    params = inspect.signature(f).parameters
    accepts = "checkpoint" in params
    for k in options:
        if k not in params:
            raise SurgkitError(f"controller {name!r} takes no option {k!r}", field=f"--{name}-{k}")
    kwargs: dict[str, Any] = dict(options)
    if checkpoint is not None:
        from surgkit.models.checkpoint import resolve

        cp = Path(checkpoint)
        # a gesture run directory (per-arm models in fold sub-folders) is checked by its controller
        if not (cp.is_dir() and (cp / "gesture_run.json").exists()):
            resolve(checkpoint)  # a missing checkpoint is the user's mistake: one line, exit 2
        if not accepts:
            raise SurgkitError(f"controller {name!r} takes no --checkpoint", field="--checkpoint")
        kwargs["checkpoint"] = checkpoint
    elif "checkpoint" in params and params["checkpoint"].default is inspect.Parameter.empty:
        raise SurgkitError(f"controller {name!r} needs --checkpoint RUN", field="--checkpoint")
    return make_controller(name, **kwargs)


def run_camera_check(controller: str, data: str | Path, *, checkpoint: str | Path | None = None,
                     episodes: Sequence[str] | None = None, split: str | None = None, seconds: float | None = None,
                     scope_deg: float = 0.0, cfg: SceneConfig | None = None, video: str | Path | None = None,
                     video_size: tuple[int, int] = (320, 240), still: str | Path | None = None,
                     force: bool = False, seed: int = 0, policy: Policy | None = None,
                     sim: CameraSim | None = None, workers: int = 1,
                     options: dict[str, Any] | None = None) -> dict[str, Any]:
    """Run one controller in closed loop over the selected episodes of ``data``.

    Every episode starts from the same seed, so an episode's figures depend on it alone, not on
    the episodes run before it: ``workers > 1`` runs them in a process pool and returns the same
    JSON as one worker, apart from the timings.

    :param policy: an already-built Policy (overrides ``controller``/``checkpoint``; used by tests and reproduce).
    :param sim: reuse a compiled scene (its config wins over ``cfg``/``scope_deg``).
    :param workers: processes that run episodes (each builds its own scene and controller); the
        video, when asked for, is recorded in this process.
    :param options: controller options (:func:`build_controller`).
    :returns: the JSON-ready dict: totals at the top level, per-episode figures under ``episodes``.
    """
    if float(scope_deg) not in SCOPES_DEG:
        raise SurgkitError(f"scope must be one of {[int(s) for s in SCOPES_DEG]}, got {scope_deg:g}", field="--scope")
    if seconds is not None and not seconds > 0:
        raise SurgkitError(f"--seconds must be > 0, got {seconds}", field="--seconds")
    if int(workers) < 1:
        raise SurgkitError(f"must be >= 1, got {workers}", field="--workers")
    if int(workers) > 1 and (policy is not None or sim is not None):
        raise SurgkitError("a pre-built policy or scene runs in this process only", field="--workers")
    sf = open_file(data)
    ids = select_episodes(sf, list(episodes) if episodes else None, split)
    sf.close()
    options = dict(options or {})
    if policy is None:
        policy = build_controller(controller, checkpoint, **options)
    if sim is None:
        sim = CameraSim((cfg or SceneConfig()).with_(scope_deg=float(scope_deg)))
    cfg = sim.cfg
    job = _EpisodeJob(controller, checkpoint, str(data), cfg, seconds, seed, options)

    per_ep: list[dict[str, Any]] = [None] * len(ids)  # type: ignore[list-item]
    video_info = None
    n_pool = min(int(workers), len(ids) - (1 if video is not None else 0))
    rest = list(range(1 if video is not None else 0, len(ids)))
    if video is not None and ids:
        per_ep[0], video_info = job.run(ids[0], sim, policy, video=video, video_size=video_size, still=still,
                                        force=force)
    if n_pool > 1:
        import multiprocessing as mp

        # spawn, not fork: MuJoCo's GL context and torch's threads do not survive a fork
        with mp.get_context("spawn").Pool(n_pool) as pool:
            for k, r in zip(rest, pool.map(job, [ids[k] for k in rest])):
                per_ep[k] = r
    else:
        for k in rest:
            per_ep[k], _ = job.run(ids[k], sim, policy)

    totals = combine(per_ep, width_px=sim.cfg.camera.width_px)
    wall = sum(e["wall_s"] for e in per_ep)
    sim_s = sum(e["sim_s"] for e in per_ep)
    out: dict[str, Any] = {
        "controller": controller,
        "checkpoint": str(checkpoint) if checkpoint is not None else None,
        "options": options,
        "data": str(data),
        "split": split,
        "n": totals["frames"],
        "n_episodes": len(per_ep),
        **totals,
        "ecm_jerk_unit": JERK_UNIT,
        "sim_s": sim_s,
        "wall_s": wall,
        "ticks_per_s": totals["frames"] / wall if wall > 0 else float("nan"),
        "realtime_factor": sim_s / wall if wall > 0 else float("nan"),
        "workers": int(workers),
        "scene": {"rate_hz": cfg.control_rate_hz, "scope_deg": cfg.scope_deg, "actuation": cfg.actuation,
                  "camera": {"width_px": cfg.camera.width_px, "height_px": cfg.camera.height_px,
                             "fovy_deg": cfg.camera.fovy_deg},
                  "keyhole_m": list(cfg.keyhole_m), "ecm_kinematics": sim.ecm.source, "one_arm": cfg.one_arm},
        "video": video_info,
        "episodes": per_ep,
    }
    return _json_safe(out)


# One scene and controller per worker process, built on its first episode.
_WORKER_STATE: dict[tuple, tuple[CameraSim, Policy]] = {}


class _EpisodeJob:
    """One episode of a check, picklable so that a pool worker can run it (``job(eid)``)."""

    def __init__(self, controller: str, checkpoint: Any, data: str, cfg: SceneConfig, seconds: float | None,
                 seed: int, options: dict[str, Any] | None = None):
        self.controller, self.checkpoint, self.data = controller, checkpoint, data
        self.cfg, self.seconds, self.seed, self.options = cfg, seconds, seed, dict(options or {})

    def __call__(self, eid: str) -> dict[str, Any]:
        key = (self.controller, str(self.checkpoint), repr(self.cfg), repr(sorted(self.options.items())))
        if key not in _WORKER_STATE:
            _WORKER_STATE[key] = (CameraSim(self.cfg), build_controller(self.controller, self.checkpoint,
                                                                        **self.options))
        sim, policy = _WORKER_STATE[key]
        return self.run(eid, sim, policy)[0]

    def run(self, eid: str, sim: CameraSim, policy: Policy, *, video: Any = None, video_size: tuple[int, int] = (320, 240),
            still: Any = None, force: bool = False) -> tuple[dict[str, Any], dict[str, Any] | None]:
        cfg = sim.cfg
        sf = open_file(self.data)
        try:
            motion = load_motion(sf, eid, cfg, seconds=self.seconds)
        finally:
            sf.close()
        if motion.n < 1:
            raise SurgkitError("episode is empty", path=self.data, field=eid)
        _seed_everything(self.seed)
        rec_video = video_info = None
        if video is not None:
            from surgkit.sim.video import VideoRecorder

            rec_video = VideoRecorder(sim, video, width=video_size[0], height=video_size[1], n_ticks=motion.n,
                                      title=self.controller, still=still, force=force)
        try:
            t0 = time.perf_counter()
            rec = run_episode(sim, policy, motion, on_tick=rec_video.tick if rec_video else None)
            wall = time.perf_counter() - t0
        except BaseException:
            if rec_video:
                rec_video.close(ok=False)
            raise
        fig = figures(rec, cfg)
        if rec_video:
            rec_video.close(ok=True)
            video_info = {"path": str(video), "still": str(still) if still else None, "episode": eid,
                          "frames": rec_video.frames, "fps": rec_video.fps, "size_px": list(video_size),
                          "wall_s_with_video": wall, "render_s": rec_video.render_s,
                          "realtime_factor_with_video": fig["sim_s"] / wall if wall > 0 else float("nan")}
            # the loop's own timing excludes nothing; report the no-render rate separately
            fig["wall_s"] = wall - rec_video.render_s
            fig["ticks_per_s"] = rec.n / fig["wall_s"] if fig["wall_s"] > 0 else float("nan")
            fig["realtime_factor"] = fig["sim_s"] / fig["wall_s"] if fig["wall_s"] > 0 else float("nan")
        return {"episode": eid, "source": _source_summary(motion.info), **fig}, video_info


def _json_safe(o: Any) -> Any:
    """NaN/inf (e.g. the jerk of a 3-frame episode) become None so the JSON is strict."""
    if isinstance(o, dict):
        return {k: _json_safe(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_json_safe(v) for v in o]
    if isinstance(o, (float, np.floating)) and not np.isfinite(o):
        return None
    return o


def _source_summary(info: dict[str, Any]) -> dict[str, Any]:
    keep = ("source_file", "frame", "rate_in_hz", "source_frames", "shift_m", "one_arm", "user", "trial")
    return {k: info.get(k) for k in keep}


def _seed_everything(seed: int) -> None:
    import random

    random.seed(seed)
    np.random.seed(seed)
    import sys

    if "torch" in sys.modules:  # only when a controller already brought torch in
        sys.modules["torch"].manual_seed(seed)
