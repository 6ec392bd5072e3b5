"""A human camera operator with a joystick: the other 30% of seed 000's training data.

The paper's joystick episodes came from one well-trained operator, the same for all
20 subjects (seed 000 §3.2), so the operator's style here is fixed and only the
per-event randomness (reaction times, aim errors, lapses) comes from the seed.
Behaviour, modelled on how people drive a camera rather than on any published law:

* **Comfort zone.** The operator leaves the camera alone while the tools' midpoint
  projects within ``comfort`` x image width of the image centre and both tools are
  inside ``edge`` x width.  Leaving either zone (or a tool falling behind the camera)
  triggers a correction, and so do tools that have looked small (both within
  ``zoom_in_below``) for ``small_dwell_s``: people zoom in to see the work.
* **Reaction delay.** The correction starts ``reaction_s`` = U(0.2, 0.4) s after the
  trigger.
* **Smooth bursts.** A correction is one minimum-jerk move of the ECM tip to a new
  pose aimed at the midpoint (seen at burst start, plus a few mm of aim error),
  lasting 0.4-1.5 s depending on its length; the operator zooms out if a tool was
  near the edge and zooms in when the tools look small, framing the tools at about
  ``frame_target`` x width from the centre.  A short settling
  pause (``refractory_s``) follows each burst.
* **Lapses.** With probability ``lapse_prob`` a trigger is ignored for 0.5-3 s (the
  operator is watching the task), which is how a tool sometimes leaves the view, as
  the paper reports for its joystick data.

The output is the commanded ECM tip; like the autocamera it keeps its own command
state and reads the measured ECM tip only on the first step.
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np

from surgkit.core.geometry import CAMERA_DISTANCE_RANGE_M, DEFAULT_CAMERA, KEYHOLE_M, CameraModel, radial_fraction_fast
from surgkit.systems.camera.policies.autocamera import VIEW_INSERTION_RANGE_M

_IDLE, _WAIT, _BURST, _SETTLE, _LAPSE = range(5)


def _minjerk(tau: float) -> float:
    """Minimum-jerk position profile s(tau) on [0, 1]: bell-shaped velocity."""
    return tau * tau * tau * (10.0 + tau * (-15.0 + 6.0 * tau))


class JoystickOperator:
    """Human-like joystick camera operator as a streaming Policy (seeded)."""

    name = "joystick"

    def __init__(self, camera: CameraModel = DEFAULT_CAMERA, keyhole_m: np.ndarray = KEYHOLE_M, *,
                 seed: int = 0, rate_hz: float = 100.0, comfort: float = 0.12, edge: float = 0.36,
                 reaction_s: tuple[float, float] = (0.2, 0.4), lapse_prob: float = 0.12,
                 lapse_s: tuple[float, float] = (0.5, 3.0), refractory_s: tuple[float, float] = (0.3, 0.8),
                 burst_speed_mps: float = 0.05, burst_s: tuple[float, float] = (0.4, 1.5),
                 aim_error_m: float = 0.002, frame_target: float = 0.22, zoom_in_below: float = 0.10,
                 small_dwell_s: float = 1.0, init_distance_m: float = 0.12,
                 insertion_range_m: tuple[float, float] = VIEW_INSERTION_RANGE_M,
                 distance_range_m: tuple[float, float] = CAMERA_DISTANCE_RANGE_M, **_: Any):
        self.camera = camera
        self.k = np.asarray(keyhole_m, float)
        self.seed = seed
        self.rate_hz = float(rate_hz)
        self.comfort, self.edge = float(comfort), float(edge)
        self.reaction_s, self.lapse_s, self.refractory_s = reaction_s, lapse_s, refractory_s
        self.lapse_prob = float(lapse_prob)
        self.burst_speed_mps, self.burst_s = float(burst_speed_mps), burst_s
        self.aim_error_m = float(aim_error_m)
        self.frame_target, self.zoom_in_below = float(frame_target), float(zoom_in_below)
        self.small_dwell_ticks = max(1, int(round(small_dwell_s * rate_hz)))
        self.init_distance_m = float(init_distance_m)
        self.ins_range, self.d_range = insertion_range_m, distance_range_m
        self._fxw = camera.fx / camera.width_px
        self.reset()

    def reset(self) -> None:
        self.rng = np.random.default_rng(self.seed)
        self._e: np.ndarray | None = None
        self._state = _IDLE
        self._until = 0  # tick at which the current wait/settle/lapse ends
        self._tick = 0
        self._may_lapse = True
        self._small = 0  # ticks the tools have looked small in the image
        self.triggers: list[int] = []  # ticks at which a correction was triggered (for tests/analysis)
        self.burst_starts: list[int] = []

    # -- helpers
    def _ticks(self, lo_hi: tuple[float, float]) -> int:
        return max(1, int(round(self.rng.uniform(*lo_hi) * self.rate_hz)))

    def _place(self, aim: np.ndarray, distance: float) -> np.ndarray:
        g = aim - self.k
        L = float(np.linalg.norm(g))
        ins = L - float(np.clip(distance, *self.d_range))
        ins = float(np.clip(ins, *self.ins_range))
        return self.k + ins * g / max(L, 1e-12)

    def _view(self, p1: np.ndarray, p2: np.ndarray) -> tuple[float, float]:
        """(midpoint radial fraction, worst tool radial fraction) for the current command."""
        e = self._e
        u = e - self.k
        u = u / max(float(np.linalg.norm(u)), 1e-12)
        ex, ey, ez, ux, uy, uz = float(e[0]), float(e[1]), float(e[2]), float(u[0]), float(u[1]), float(u[2])
        m = 0.5 * (p1 + p2)
        rm = radial_fraction_fast(float(m[0]), float(m[1]), float(m[2]), ex, ey, ez, ux, uy, uz, self._fxw)
        r1 = radial_fraction_fast(float(p1[0]), float(p1[1]), float(p1[2]), ex, ey, ez, ux, uy, uz, self._fxw)
        r2 = radial_fraction_fast(float(p2[0]), float(p2[1]), float(p2[2]), ex, ey, ez, ux, uy, uz, self._fxw)
        return rm, max(r1, r2)

    def _plan_burst(self, p1: np.ndarray, p2: np.ndarray) -> None:
        m = 0.5 * (p1 + p2)
        aim = m + self.rng.normal(0.0, self.aim_error_m, 3)
        d = float(np.linalg.norm(m - self._e))
        _, r_tool = self._view(p1, p2)
        half_sep = 0.5 * float(np.linalg.norm(p1 - p2))
        if r_tool > self.edge or not math.isfinite(r_tool):
            d = max(d, self._fxw * half_sep / self.frame_target)  # zoom out until the tools fit
        elif r_tool < self.zoom_in_below:
            d = self._fxw * half_sep / self.frame_target  # tools look small: come closer
        self._e0 = self._e.copy()
        self._e1 = self._place(aim, d)
        length = float(np.linalg.norm(self._e1 - self._e0))
        lo, hi = self.burst_s
        dur = min(max(1.875 * length / self.burst_speed_mps, lo), hi)  # peak speed of min-jerk = 1.875 D/T
        self._n = max(1, int(round(dur * self.rate_hz)))
        self._j = 0
        self.burst_starts.append(self._tick)

    # -- Policy interface
    def step(self, obs: dict[str, Any]) -> np.ndarray:
        p1 = np.asarray(obs["psm1_tip_m"], float)
        p2 = np.asarray(obs["psm2_tip_m"], float)
        if self._e is None:
            ecm = obs.get("ecm_tip_m")
            self._e = (np.asarray(ecm, float).copy() if ecm is not None
                       else self._place(0.5 * (p1 + p2), self.init_distance_m))
        t = self._tick
        st = self._state
        if st in (_SETTLE, _LAPSE) and t >= self._until:
            st = self._state = _IDLE
        if st == _IDLE:
            rm, rt = self._view(p1, p2)
            self._small = self._small + 1 if rt < self.zoom_in_below else 0
            if rm > self.comfort or rt > self.edge or self._small >= self.small_dwell_ticks:
                self._small = 0
                self.triggers.append(t)
                if self._may_lapse and self.rng.random() < self.lapse_prob:
                    self._state, self._until, self._may_lapse = _LAPSE, t + self._ticks(self.lapse_s), False
                else:
                    self._state, self._until, self._may_lapse = _WAIT, t + self._ticks(self.reaction_s), True
        elif st == _WAIT and t >= self._until:
            self._plan_burst(p1, p2)
            self._state = st = _BURST
        if self._state == _BURST:
            self._j += 1
            s = _minjerk(self._j / self._n)
            self._e = self._e0 + (self._e1 - self._e0) * s
            if self._j >= self._n:
                self._state, self._until = _SETTLE, t + self._ticks(self.refractory_s)
        self._tick += 1
        return self._e.copy()


def make(**kwargs: Any) -> JoystickOperator:
    """Registry factory (``CONTROLLERS['joystick']``)."""
    return JoystickOperator(**kwargs)
