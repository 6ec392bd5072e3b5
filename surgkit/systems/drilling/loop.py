"""The drilling closed loop: image -> policy -> (u, v, w) -> stage -> removal, tick by tick.

Each tick ``i`` (``dt`` = 1 / control_hz, time ``t_i = i dt``):

1. the side camera renders the 64 x 64 x 3 image ``x_i`` of the current state (skipped for a
   policy whose ``needs_image`` is False), and the burr's measured centre ``b_i`` is read;
2. the policy gets the observation (:func:`observation`) and returns ``a_i = (u, v, w)``, the
   burr centre it wants at the end of the tick, in metres in the scene frame, or ``None``
   (finished);
3. the stage ramps to ``a_i`` while the burr cuts (:meth:`DrillSim.tick`);
4. the run ends with the outcome (docs/DRILLING.md, "Success"): ``success`` as soon as the
   window is free; ``breakthrough`` as soon as the shell cracks or the membrane is
   penetrated beyond its limit; ``incomplete_window`` when the policy finishes (``None``)
   before the window is free, as soon as the burr has removed nothing for ``stall_s`` (it
   stopped cutting), or at the time limit when it removed nothing in the last ``idle_s``;
   ``time_out`` at the time limit otherwise.

A demonstration's row ``i`` holds ``x_i``, ``b_i`` and ``a_i``: the image seen, where the
burr was, and the action taken.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from surgkit.systems.drilling.config import DrillConfig, Shell
from surgkit.systems.drilling.expert import home_position
from surgkit.systems.drilling.scene import DrillSim

OUTCOMES = ("success", "breakthrough", "incomplete_window", "time_out")
FAILURES = OUTCOMES[1:]


@dataclass
class RunRecord:
    """What one run recorded, one row per tick that had an action (arrays, SI units).

    ``burr_fine_m`` is the burr centre at every removal substep (``substeps * control_hz`` Hz),
    for smoothness figures; ``time_s`` the sim time at the end (completion time on success).
    """

    shell: Shell
    t_s: np.ndarray
    actions_m: np.ndarray
    burr_m: np.ndarray
    force_n: np.ndarray
    removed_m3: np.ndarray
    through_fraction: np.ndarray
    burr_fine_m: np.ndarray
    images: list[np.ndarray] | None
    outcome: str
    cause: str | None
    time_s: float
    wall_s: float
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def n(self) -> int:
        return int(len(self.t_s))


def observation(sim: DrillSim, i: int, image: np.ndarray | None, force_n: float = 0.0) -> dict[str, Any]:
    """The policy's view of tick ``i``.

    Keys: ``image`` (64, 64, 3) uint8 RGB or None, ``burr_m`` (measured burr centre, the
    stage's encoders), ``t_s``, ``dt_s``, ``tick``, ``seed`` (the shell's, to seed a policy's
    own noise), ``sensors``: the previous tick's peak cutting ``force_n`` and ``membrane_contact``
    (the burr touches the membrane through a cut-through cell: the conductance signal of seed
    003's ref. [15], read by CLC), and ``privileged``: the shell's true ``thickness_m`` and
    ``cut_rate_mps``, which only the scripted expert may read.
    """
    cfg = sim.cfg
    b = sim.encoder_burr()
    return {"image": image, "burr_m": b, "t_s": i * cfg.dt_s, "dt_s": cfg.dt_s, "tick": i,
            "seed": sim.shell.seed,
            "sensors": {"force_n": float(force_n), "membrane_contact": sim.shell_model.touches_membrane(sim.burr())},
            "privileged": {"thickness_m": sim.shell.thickness_m, "cut_rate_mps": sim.shell.cut_rate_mps}}


def run_episode(cfg: DrillConfig, shell: Shell, policy: Any, *, keep_images: bool = False,
                on_tick: Callable[[DrillSim, int], None] | None = None,
                sim_hook: Callable[[DrillSim], None] | None = None, sim: DrillSim | None = None) -> RunRecord:
    """Run ``policy`` on ``shell`` in closed loop until an outcome.

    :param keep_images: keep every tick's image in the record (demonstrations).
    :param on_tick: called as ``on_tick(sim, i)`` after each tick (video).
    :param sim_hook: called with the sim before the first tick (video recorder set-up).
    :param sim: a :class:`DrillSim` of the same ``cfg`` to reuse (the shell is loaded into it);
        without one, a sim is built and closed here.
    """
    if sim is not None:
        sim.load(shell)
        return _run(sim, policy, keep_images, on_tick, sim_hook)
    own = DrillSim(cfg, shell)
    try:
        return _run(own, policy, keep_images, on_tick, sim_hook)
    finally:
        own.close()


def _run(sim: DrillSim, policy: Any, keep_images: bool, on_tick, sim_hook) -> RunRecord:
    cfg, sm = sim.cfg, sim.shell_model
    needs_image = bool(getattr(policy, "needs_image", True)) or keep_images
    sim.reset(home_position(cfg))
    policy.reset()
    if sim_hook is not None:
        sim_hook(sim)
    n_max = int(round(cfg.time_limit_s * cfg.control_hz))
    idle_ticks = int(round(cfg.idle_s * cfg.control_hz))
    rows: dict[str, list] = {k: [] for k in ("t", "a", "b", "f", "v", "w")}
    fine = [sim.burr()]
    images: list[np.ndarray] | None = [] if keep_images else None
    outcome, cause, t_end = "time_out", None, cfg.time_limit_s
    t0 = time.perf_counter()
    force = 0.0
    stall_ticks = int(round(cfg.stall_s * cfg.control_hz))
    last_cut = -1  # tick of the last removal
    for i in range(n_max):
        img = sim.image() if needs_image else None
        obs = observation(sim, i, img, force)
        out = policy.step(obs)
        a = None if out is None else np.asarray(out, float).reshape(-1)
        if a is None or a.shape != (3,) or not np.all(np.isfinite(a)):
            outcome, t_end = "incomplete_window", i * cfg.dt_s
            break
        removed, force = sim.tick(a, fine)
        for k, v in zip("tabfv", (i * cfg.dt_s, a, obs["burr_m"], force, removed)):
            rows[k].append(v)
        rows["w"].append(sm.through_fraction())
        if images is not None:
            images.append(img)
        if on_tick is not None:
            on_tick(sim, i)
        if sm.broken is not None:
            outcome, cause, t_end = "breakthrough", sm.broken, (i + 1) * cfg.dt_s
            break
        if sm.window_free():
            outcome, t_end = "success", (i + 1) * cfg.dt_s
            break
        last_cut = i if removed > 0 else last_cut
        if stall_ticks and i - last_cut >= stall_ticks:
            outcome, t_end = "incomplete_window", (i + 1) * cfg.dt_s
            break
    else:
        recent = np.asarray(rows["v"][-idle_ticks:])
        if recent.size and float(recent.sum()) == 0.0:
            outcome = "incomplete_window"
    wall = time.perf_counter() - t0
    arr = lambda k, shape: np.asarray(rows[k], float).reshape(shape)  # noqa: E731
    return RunRecord(
        shell=sim.shell, t_s=arr("t", (-1,)), actions_m=arr("a", (-1, 3)), burr_m=arr("b", (-1, 3)),
        force_n=arr("f", (-1,)), removed_m3=arr("v", (-1,)), through_fraction=arr("w", (-1,)),
        burr_fine_m=np.asarray(fine, float).reshape(-1, 3), images=images, outcome=outcome, cause=cause,
        time_s=float(t_end), wall_s=wall,
        info={"max_penetration_m": sm.max_penetration_m, "max_crack_ratio": sm.max_crack_ratio,
              "removed_m3": sm.removed_m3},
    )
