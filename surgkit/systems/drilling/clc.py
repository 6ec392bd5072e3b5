"""CLC, the closed-loop craniotomy controller of seed 003's ref. [15]: pre-drill, then follow a curve.

Seed 003 (§IV-C) describes it as "pre-drilling, then an interpolation curve": the robot drills
down at a few points of the window's outline until a sensor signals that the bone is pierced
(conductance, in [15]), reads the thickness at each point, interpolates it along the outline,
and mills the outline along that curve.  It uses no image.  Here, per tick:

1. **pre-drill** at ``points`` angles evenly round the circle, starting at the home's +x point:
   move above it (``hover_m`` over the intact surface), plunge at ``plunge_mps`` until the
   ``membrane_contact`` sensor fires, read the depth of the burr's lower surface below the
   intact outer surface (the thickness there), retract, move on;
2. **interpolate** the thickness along the circle (periodic, linear in the angle);
3. **mill** a helix of ``mill_revs`` revolutions from the surface down to the interpolated
   thickness plus ``overshoot_m`` at the expert's angular speed, then hold that depth for
   ``finish_revs`` revolutions, then stop (``None``).

The plan has no human noise; its only errors are the sensing (vibration during the plunge)
and the geometry of a one-pass-per-revolution cut.  The constants are the controller's own
design (a plunge well under the slowest cut rate; a descent per revolution well above the
expert's, the "one-time completion" that makes CLC fast in Table II), not fitted to the test
shells.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from surgkit.systems.drilling.config import DrillConfig


@dataclass(frozen=True)
class ClcConfig:
    """CLC's plan.

    :param points: pre-drill points round the circle.
    :param plunge_mps: plunge speed (below the slowest shell's cut rate, 0.075 mm/s).
    :param hover_m: height over the intact surface for moves between points.
    :param move_ticks: ticks for each move between points (and up and down).
    :param rev_s: time of one milling revolution (the expert's nominal 10 s).
    :param mill_revs: revolutions from the surface to the final depth.
    :param overshoot_m: final depth below the interpolated inner surface.
    :param finish_revs: revolutions at the final depth.
    """

    points: int = 4
    plunge_mps: float = 0.05e-3
    hover_m: float = 0.05e-3
    move_ticks: int = 2
    rev_s: float = 10.0
    mill_revs: float = 8.0
    overshoot_m: float = 0.03e-3
    finish_revs: float = 1.5


class ClcPolicy:
    """Streaming CLC (see the module docstring); ``needs_image = False``."""

    name = "clc"
    needs_image = False

    def __init__(self, cfg: DrillConfig | None = None, ccfg: ClcConfig | None = None):
        self.cfg = cfg or DrillConfig()
        self.c = ccfg or ClcConfig()
        self.reset()

    def reset(self) -> None:
        self.plan: list[np.ndarray] = []  # queued targets
        self.point = 0
        self.depths: list[float] = []
        self.phase = "move"
        self.theta = 0.0
        self.mill_t = 0.0
        self.z = None

    def _surface(self, theta: float) -> tuple[float, float, float]:
        R = self.cfg.window_radius_m
        x, y = R * math.cos(theta), R * math.sin(theta)
        return x, y, float(self.cfg.outer_z(x, y))

    def _queue_move(self, start: np.ndarray, end: np.ndarray) -> None:
        n = self.c.move_ticks
        self.plan += [start + (end - start) * (k + 1) / n for k in range(n)]

    def step(self, obs: dict[str, Any]) -> np.ndarray | None:
        cfg, c = self.cfg, self.c
        rb, dt = cfg.burr_radius_m, cfg.dt_s
        if self.plan:
            return self.plan.pop(0)
        b = np.asarray(obs["burr_m"], float)
        if self.phase == "move":  # to above the next pre-drill point
            th = 2 * math.pi * self.point / c.points
            x, y, zs = self._surface(th)
            here = b if self.z is None else np.array([b[0], b[1], self.z])
            up = np.array([here[0], here[1], max(here[2], zs + rb + c.hover_m)])
            above = np.array([x, y, zs + rb + c.hover_m])
            if self.point > 0:
                self.plan.append(up)
            self._queue_move(up, above)
            self.phase, self.z = "plunge", above[2]
            return self.plan.pop(0)
        if self.phase == "plunge":
            th = 2 * math.pi * self.point / c.points
            x, y, zs = self._surface(th)
            if obs["sensors"]["membrane_contact"]:
                self.depths.append(zs - (b[2] - rb))  # the ball's lower surface below the intact surface
                self.point += 1
                self.z = b[2]
                if self.point < c.points:
                    self.phase = "move"
                    return self.step(obs)
                self.phase = "mill"
                x0, y0, z0 = self._surface(0.0)
                up = np.array([b[0], b[1], zs + rb + c.hover_m])
                self.plan.append(up)
                self._queue_move(up, np.array([x0, y0, z0 + rb]))
                return self.plan.pop(0)
            self.z -= c.plunge_mps * dt
            return np.array([x, y, self.z])
        # mill: the helix down to the interpolated thickness
        omega = 2 * math.pi / c.rev_s
        self.mill_t += dt
        self.theta = omega * self.mill_t
        revs = self.theta / (2 * math.pi)
        if revs > c.mill_revs + c.finish_revs:
            return None
        x, y, zs = self._surface(self.theta)
        target = self.thickness(self.theta) + c.overshoot_m
        depth = target * min(1.0, revs / c.mill_revs)
        return np.array([x, y, zs - depth + rb])

    def thickness(self, theta: float) -> float:
        """The pre-drilled thicknesses interpolated along the circle (periodic, linear in the angle)."""
        k = len(self.depths)
        ang = 2 * math.pi * np.arange(k) / k
        return float(np.interp(theta % (2 * math.pi), np.append(ang, 2 * math.pi), np.append(self.depths, self.depths[0])))


def make(*, seed: int = 0, cfg: DrillConfig | None = None, checkpoint: Any = None, **_: Any) -> ClcPolicy:
    """CLC (no checkpoint, no image)."""
    return ClcPolicy(cfg)
