"""The shell's material: a depth map eroded by a ball burr (docs/DRILLING.md, "Material removal").

The shell around the apex is a grid of cells ``(iy, ix)`` of side ``cell_m`` holding the
height of its current outer surface ``top`` over its fixed inner surface ``bottom`` (the
membrane lies directly beneath ``bottom``).  Each removal step with the burr's centre at
``c`` (a ball of radius ``r_b``):

* the ball's lower surface over a cell at horizontal distance ``rho < r_b`` is
  ``z_b = c_z - sqrt(r_b^2 - rho^2)``; the cell's *interference* is the shell material above
  it, ``delta = top - max(z_b, bottom)`` (>= 0);
* the burr cuts at most ``cut_rate * dt`` of it: ``cut = min(delta, cut_rate * dt)``,
  ``top -= cut``, so the removed volume per step grows with the depth of cut (``delta``) and
  with the feed (how much fresh, uncut material enters the footprint per step) until the rate
  limit is reached;
* what is left, the *residual* ``delta - cut``, presses on the shell: the force is
  ``F = k_f * sum(residual) * cell_area``;
* the shell cracks (a breakthrough) when ``F > C * t_eff^2``, with ``t_eff`` the remaining
  thickness under the residual (residual-weighted mean), a plate's punch-through scaling;
* where a cell is cut through, the ball may sink into the membrane; the membrane is
  penetrated (a breakthrough) when ``bottom - z_b > membrane_limit_m`` over a cut-through cell.

So a burr pressed too deep, or fed too fast, leaves residual faster than it cuts, and the
force cracks the thinning shell.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from surgkit.systems.drilling.config import DrillConfig, Shell

BREAKTHROUGH_CAUSES = ("crack", "membrane")


@dataclass
class StepResult:
    """What one removal step did."""

    removed_m3: float
    force_n: float
    crack_ratio: float  # F / F_crit (1 = cracks)
    penetration_m: float  # deepest reach below the inner surface over cut-through cells


class ShellModel:
    """The depth map of one shell and its erosion by the burr.

    :param cfg: geometry and constants.
    :param shell: the drawn shell (thickness, cut rate, strength).
    """

    def __init__(self, cfg: DrillConfig, shell: Shell):
        self.cfg, self.shell = cfg, shell
        n = int(round(2 * cfg.grid_half_m / cfg.cell_m))
        self.n = n
        # cell centres; row iy <-> y, column ix <-> x
        self.xs = -cfg.grid_half_m + (np.arange(n) + 0.5) * cfg.cell_m
        X, Y = np.meshgrid(self.xs, self.xs)
        self.r = np.hypot(X, Y)
        self.top0 = cfg.outer_z(X, Y)
        self.top = self.top0.copy()
        self.bottom = self.top0 - shell.thickness_m
        self.area = cfg.cell_m ** 2
        self.removed_m3 = 0.0
        self.broken: str | None = None
        self.max_penetration_m = 0.0
        self.max_crack_ratio = 0.0
        self._R = cfg.window_radius_m
        rb = cfg.burr_radius_m
        self._outside = self.r >= self._R + rb  # the surrounding shell the window must be cut free of
        self._inside = self.r <= self._R - rb  # the window itself, which the cut must leave whole
        self._ring = (self.r >= self._R - rb) & (self.r <= self._R + rb)
        ang = np.arctan2(Y, X)
        self._sector = np.floor((ang + np.pi) / (2 * np.pi) * cfg.sectors).astype(int) % cfg.sectors
        self._centre = (n // 2, n // 2)
        self._n_through = 0
        self._severed = False

    # -- removal
    def _footprint(self, c: np.ndarray):
        """The cells under a burr centred at ``c`` (m): ``((iy0, iy1, ix0, ix1), rho^2, z of the
        sphere's lower surface)`` over that window, or None when the burr is off the map."""
        cfg = self.cfg
        rb = cfg.burr_radius_m
        cx, cy, cz = (float(v) for v in c)
        x0 = self.xs[0] - cfg.cell_m / 2
        ix0, ix1 = max(0, int((cx - rb - x0) / cfg.cell_m)), min(self.n, int((cx + rb - x0) / cfg.cell_m) + 1)
        iy0, iy1 = max(0, int((cy - rb - x0) / cfg.cell_m)), min(self.n, int((cy + rb - x0) / cfg.cell_m) + 1)
        if ix0 >= ix1 or iy0 >= iy1:
            return None
        rho2 = (self.xs[iy0:iy1, None] - cy) ** 2 + (self.xs[None, ix0:ix1] - cx) ** 2
        return (iy0, iy1, ix0, ix1), rho2, cz - np.sqrt(np.maximum(rb * rb - rho2, 0.0))

    def step(self, c: np.ndarray, dt: float) -> StepResult:
        """Erode the shell under a burr centred at ``c`` (m) for ``dt`` seconds."""
        cfg = self.cfg
        rb = cfg.burr_radius_m
        fp = None if float(c[2]) - rb > float(self.top0.max()) else self._footprint(c)
        if fp is None:
            return StepResult(0.0, 0.0, 0.0, 0.0)
        (iy0, iy1, ix0, ix1), rho2, zb = fp
        inside = rho2 < rb * rb
        top = self.top[iy0:iy1, ix0:ix1]
        bot = self.bottom[iy0:iy1, ix0:ix1]
        delta = np.where(inside, np.maximum(top - np.maximum(zb, bot), 0.0), 0.0)
        cut = np.minimum(delta, self.shell.cut_rate_mps * dt)
        top -= cut  # a view: writes the depth map
        residual = delta - cut
        removed = float(cut.sum()) * self.area
        self.removed_m3 += removed
        res_sum = float(residual.sum())
        force = cfg.force_n_m3 * res_sum * self.area
        ratio = 0.0
        remaining = top - bot
        if res_sum > 0.0:
            t_eff = float((residual * remaining).sum()) / res_sum
            f_crit = self.shell.strength_n_m2 * t_eff * t_eff
            ratio = force / f_crit if f_crit > 0 else float("inf")
        through = inside & (remaining <= cfg.through_eps_m)
        pen = float((bot - zb)[through].max()) if through.any() else 0.0
        pen = max(pen, 0.0)
        self.max_penetration_m = max(self.max_penetration_m, pen)
        self.max_crack_ratio = max(self.max_crack_ratio, ratio)
        if self.broken is None:
            if ratio > 1.0:
                self.broken = "crack"
            elif pen > cfg.membrane_limit_m:
                self.broken = "membrane"
        return StepResult(removed, force, ratio, pen)

    # -- the window
    def through(self) -> np.ndarray:
        """(n, n) bool: cells cut through to the membrane."""
        return (self.top - self.bottom) <= self.cfg.through_eps_m

    def touches_membrane(self, c: np.ndarray) -> bool:
        """Whether a burr centred at ``c`` reaches the membrane through a cut-through cell
        (its lower surface at or below the inner surface there)."""
        cfg = self.cfg
        rb = cfg.burr_radius_m
        fp = self._footprint(c)
        if fp is None:
            return False
        (iy0, iy1, ix0, ix1), rho2, zb = fp
        top, bot = self.top[iy0:iy1, ix0:ix1], self.bottom[iy0:iy1, ix0:ix1]
        return bool(((rho2 < rb * rb) & (top - bot <= cfg.through_eps_m) & (zb <= bot)).any())

    def through_fraction(self) -> float:
        """Share of the ``sectors`` angular sectors whose ring (R_w ± r_b) has a cut-through cell."""
        hit = np.unique(self._sector[self._ring & self.through()])
        return float(len(hit)) / self.cfg.sectors

    def window_free(self) -> bool:
        """True when the window is cut free: the success criterion of docs/DRILLING.md.

        The uncut shell connected (8-connectivity, so a corner touch still holds) to the
        centre cell reaches no cell at ``r >= R_w + r_b`` (severed all the way round), and
        contains every cell at ``r <= R_w - r_b`` (the cut did not enter the window).
        """
        through = self.through()
        n_through = int(through.sum())
        if n_through == self._n_through:
            return self._severed
        self._n_through = n_through
        from scipy import ndimage

        uncut = ~through
        if not uncut[self._centre]:
            self._severed = False
            return False
        lab, _ = ndimage.label(uncut, structure=np.ones((3, 3), int))
        piece = lab == lab[self._centre]
        self._severed = bool(not (piece & self._outside).any() and piece[self._inside].all())
        return self._severed

    def depth_fraction(self) -> np.ndarray:
        """(n, n) removed depth over the thickness, 0 (intact) .. 1 (through)."""
        return np.clip((self.top0 - self.top) / self.shell.thickness_m, 0.0, 1.0)
