"""The scripted expert: helical circles going gradually deeper, with human-like noise.

This is seed 003's "manual" demonstrator (§IV-B: experts cut a circular window without
piercing the membrane).  Per tick (``dt`` = 1 / control_hz):

1. *approach*: from the stage's home above the circle's start, down to touch the shell;
2. *helix*: the angle on the window's circle advances by ``omega * dt * s`` (``s`` a speed
   factor, an Ornstein-Uhlenbeck process around 1) while the depth below the intact surface
   grows by ``depth_per_rev`` per revolution, halved over the last ``slow_last_m`` before the
   membrane, down to the thickness plus ``overshoot_m``;
3. *clean-up*: ``cleanup_revs`` more revolutions at that depth, then it is done (``None``).

Human-like noise: tremor (AR(1) per tick, lateral and vertical sd, correlation time),
the speed factor, and pauses (each tick starts one with probability ``pause_p``, lasting
``pause_ticks`` ticks, the hand holding still).  The expert reads the shell's true
thickness and cut rate from the observation's ``privileged`` entry (a human sees the groove
and feels the burr); learned policies must not read it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from surgkit.systems.drilling.config import DrillConfig


@dataclass(frozen=True)
class ExpertConfig:
    """The expert's plan and noise.

    :param rev_s: nominal time of one revolution (the period T is ``rev_s * control_hz`` ticks).
    :param depth_fraction: depth per revolution as a share of what the burr can cut in one pass
        (cut rate x the time a cell spends under the burr, 2 r_b / feed).
    :param slow_last_m: the last part of the thickness is cut at half that depth per revolution.
    :param overshoot_m: final depth below the inner surface (must be < the membrane limit).
    :param cleanup_revs: revolutions at the final depth.
    :param tremor_lat_m, tremor_z_m: tremor sd; ``tremor_tau_s`` its correlation time.
    :param speed_sd, speed_tau_s: sd and correlation time of the speed factor.
    :param pause_p: chance per tick of starting a pause; ``pause_ticks`` its (min, max) length.
    :param approach_ticks: ticks from the home to touching the shell.
    """

    rev_s: float = 10.0
    depth_fraction: float = 0.35
    slow_last_m: float = 0.08e-3
    overshoot_m: float = 0.03e-3
    cleanup_revs: float = 1.25
    tremor_lat_m: float = 15e-6
    tremor_z_m: float = 3e-6
    tremor_tau_s: float = 0.4
    speed_sd: float = 0.12
    speed_tau_s: float = 5.0
    pause_p: float = 0.012
    pause_ticks: tuple[int, int] = (1, 4)
    approach_ticks: int = 3


def home_position(cfg: DrillConfig) -> np.ndarray:
    """The stage's home, where every run starts: 1 mm above the circle's start point (+x)."""
    R = cfg.window_radius_m
    return np.array([R, 0.0, float(cfg.outer_z(R, 0.0)) + cfg.burr_radius_m + 1e-3])


class ExpertPolicy:
    """Streaming policy: ``reset()``, then ``step(obs) -> (u, v, w)`` in metres, or ``None`` when done.

    :param seed: base seed of the noise; each episode's noise is seeded by (seed, obs["seed"]).
    :param noise: False gives the noiseless plan (for tests).
    """

    name = "expert"
    needs_image = False  # it reads the privileged shell parameters; demonstrations render anyway

    def __init__(self, cfg: DrillConfig | None = None, ecfg: ExpertConfig | None = None, *, seed: int = 0,
                 noise: bool = True):
        self.cfg = cfg or DrillConfig()
        self.ecfg = ecfg or ExpertConfig()
        self.seed, self.noise = int(seed), bool(noise)
        self.reset()

    def reset(self) -> None:
        self.tick = 0
        self.theta = 0.0
        self.depth = 0.0
        self.cleanup = 0.0
        self.speed = 1.0
        self.pause_left = 0
        self.tremor = np.zeros(3)
        self.rng: np.random.Generator | None = None
        self.done = False

    def period_ticks(self) -> float:
        """Nominal ticks per revolution (without speed variation and pauses)."""
        return self.ecfg.rev_s * self.cfg.control_hz

    def step(self, obs: dict[str, Any]) -> np.ndarray | None:
        cfg, e = self.cfg, self.ecfg
        if self.rng is None:
            self.rng = np.random.default_rng([self.seed, int(obs.get("seed", 0)), 31])
        if self.done:
            return None
        shell = obs["privileged"]
        dt = cfg.dt_s
        R, rb = cfg.window_radius_m, cfg.burr_radius_m
        z_surf = float(cfg.outer_z(R, 0.0))
        home = home_position(cfg)
        self.tick += 1
        self._noise(dt)
        if self.tick <= e.approach_ticks:  # straight down onto the start point
            f = self.tick / e.approach_ticks
            return home + np.array([0.0, 0.0, -f * (home[2] - z_surf - rb)]) + self.tremor
        omega = 2 * math.pi / e.rev_s
        feed = omega * R
        d_rev = e.depth_fraction * shell["cut_rate_mps"] * (2 * rb / feed)
        t_final = shell["thickness_m"] + e.overshoot_m
        if self.pause_left > 0:
            self.pause_left -= 1
        else:
            dtheta = omega * dt * self.speed
            slow = self.depth >= shell["thickness_m"] - e.slow_last_m
            self.depth = min(t_final, self.depth + dtheta / (2 * math.pi) * d_rev * (0.5 if slow else 1.0))
            self.theta += dtheta
            if self.depth >= t_final:
                self.cleanup += dtheta / (2 * math.pi)
                if self.cleanup >= e.cleanup_revs:
                    self.done = True
        target = np.array([R * math.cos(self.theta), R * math.sin(self.theta), z_surf - self.depth + rb])
        return target + self.tremor

    def _noise(self, dt: float) -> None:
        e, rng = self.ecfg, self.rng
        assert rng is not None
        if not self.noise:
            return
        a = math.exp(-dt / e.tremor_tau_s)
        sd = np.array([e.tremor_lat_m, e.tremor_lat_m, e.tremor_z_m])
        self.tremor = a * self.tremor + math.sqrt(1 - a * a) * sd * rng.normal(size=3)
        b = math.exp(-dt / e.speed_tau_s)
        self.speed = 1.0 + b * (self.speed - 1.0) + math.sqrt(1 - b * b) * e.speed_sd * rng.normal()
        self.speed = min(max(self.speed, 0.5), 1.5)
        if self.pause_left == 0 and self.tick > e.approach_ticks and rng.random() < e.pause_p:
            self.pause_left = int(rng.integers(e.pause_ticks[0], e.pause_ticks[1] + 1))


def make(*, seed: int = 0, cfg: DrillConfig | None = None, checkpoint: Any = None, **_: Any) -> ExpertPolicy:
    """The scripted expert with its human-like noise (no checkpoint)."""
    return ExpertPolicy(cfg, seed=seed)
