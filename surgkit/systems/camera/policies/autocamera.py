"""The rule-based autocamera: the teacher of seed 000's networks (its ref. [1], Eslamian et al.).

Written from the published description, not from its code:

* **Pan/tilt.** The camera axis passes through the fixed keyhole ``k`` (the ECM's
  remote centre of motion) and an *aim point* ``a``; the ECM tip lies on that line at
  insertion ``|tip - k|``.  The aim point follows the tools' midpoint ``m`` with a dead
  zone: it jumps to ``m`` only when ``|m - a| > dead_zone_m`` (1 mm).  Without it the
  camera would chase the tools' sensor noise on every frame.
* **Zoom.** The insertion changes by ``zoom_step_m`` (1 mm) per 10 ms tick, and only
  once *both* tools have been stationary for ``stationary_s`` (0.3 s).  A tool is
  stationary while its tip stays within ``stationary_m`` (1 mm) of the point where it
  last came to rest; moving farther restarts its timer there.  While both are
  stationary the camera zooms in if both tools project inside the inner zone
  (radial distance from the image centre < ``inner`` x image width) and zooms out if
  either projects beyond inner + dead zone (``outer``); in between it holds.
* **Clamps.** Insertion stays in the ECM's range [0, 0.255] m and the
  camera-to-aim-point distance in [0.05, 0.20] m (the distance clamp may change the
  insertion on any tick, e.g. when a re-aim moves the aim point closer to the keyhole).
  Within the ECM's range we keep at least :data:`MIN_VIEW_INSERTION_M` (2 cm): the
  scope has to clear its cannula to see anything, and near zero insertion the camera
  direction ``tip - keyhole``, which the evaluation and the closed loop read from the
  tip position, is undefined.

The stationarity timers make the command depend on history, not only on the current
tool positions: a frame-wise (dense) model cannot know whether the camera is zooming.

The policy is stepped once per tick at ``rate_hz``; it keeps its own command state
and reads the measured ECM tip only on the first step (to start from the current
insertion), so it behaves the same in offline replay and in the MuJoCo closed loop.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from surgkit.core.geometry import (CAMERA_DISTANCE_RANGE_M, DEFAULT_CAMERA, ECM_INSERTION_RANGE_M, KEYHOLE_M,
                                  CameraModel, radial_fraction_fast)

# Smallest insertion the camera controllers command (m), inside the ECM's [0, 0.255] m.
MIN_VIEW_INSERTION_M = 0.02
VIEW_INSERTION_RANGE_M = (max(ECM_INSERTION_RANGE_M[0], MIN_VIEW_INSERTION_M), ECM_INSERTION_RANGE_M[1])


@dataclass(frozen=True)
class ZoomRule:
    """The autocamera's zoom gate and insertion clamps: one definition for the per-tick teacher
    (:meth:`AutoCamera.tick`, plain floats) and its vectorised copy that labels training rows
    (:func:`surgkit.systems.camera.teacher.teacher_insertion`, numpy arrays).

    :param fx_over_width: the endoscope's focal length over its image width (both px).
    :param zoom_step_m: insertion change per tick while zooming.
    :param inner: zoom in while the farther tool's radial fraction is below this.
    :param outer: zoom out while it is above this; in between, hold.
    :param insertion_range_m: the commanded insertion's range.
    :param distance_range_m: the camera-to-aim-point distance's range.
    """

    fx_over_width: float = float(DEFAULT_CAMERA.fx / DEFAULT_CAMERA.width_px)
    zoom_step_m: float = 0.001
    inner: float = 0.10
    outer: float = 0.30
    insertion_range_m: tuple[float, float] = VIEW_INSERTION_RANGE_M
    distance_range_m: tuple[float, float] = CAMERA_DISTANCE_RANGE_M

    def zoom(self, r, still):
        """Insertion change of one tick: ``+zoom_step_m`` where both tools are ``still`` and the
        farther one's radial fraction ``r`` is inside ``inner``, minus it beyond ``outer``, else 0.
        Python scalars or numpy arrays (``still`` bool)."""
        return self.zoom_step_m * ((still & (r < self.inner)) * 1.0 - (still & (r > self.outer)) * 1.0)

    def clamp(self, ins, L):
        """``ins`` held in the insertion range and the distance range from an aim point ``L`` from the
        keyhole; where the two cannot both hold (aim point out of reach) the ECM's own range wins.
        Python floats (the per-tick path) or numpy arrays, with the same arithmetic."""
        ins_lo, ins_hi = self.insertion_range_m
        d_lo, d_hi = self.distance_range_m
        if isinstance(ins, np.ndarray) or isinstance(L, np.ndarray):
            lo, hi = np.maximum(ins_lo, L - d_hi), np.minimum(ins_hi, L - d_lo)
            bad = lo > hi
            return np.minimum(np.maximum(ins, np.where(bad, ins_lo, lo)), np.where(bad, ins_hi, hi))
        lo, hi = max(ins_lo, L - d_hi), min(ins_hi, L - d_lo)
        if lo > hi:
            lo, hi = ins_lo, ins_hi
        return min(max(ins, lo), hi)


class AutoCamera:
    """Autocamera teacher as a streaming :class:`surgkit.core.policy.Policy`.

    ``step(obs)`` takes ``psm1_tip_m``, ``psm2_tip_m`` (3,) and, on the first step,
    ``ecm_tip_m`` (3,); it returns the desired ECM tip position (3,) in metres.
    After each step :attr:`insertion_m`, :attr:`aim_m` and :attr:`zoom_dir`
    (-1 out, 0 hold, +1 in) describe what it did.
    """

    name = "autocamera"

    def __init__(self, camera: CameraModel = DEFAULT_CAMERA, keyhole_m: np.ndarray = KEYHOLE_M, *,
                 rate_hz: float = 100.0, dead_zone_m: float = 0.001, stationary_m: float = 0.001,
                 stationary_s: float = 0.3, zoom_step_m: float = 0.001, inner: float = 0.10,
                 outer: float = 0.30, insertion_range_m: tuple[float, float] = VIEW_INSERTION_RANGE_M,
                 distance_range_m: tuple[float, float] = CAMERA_DISTANCE_RANGE_M,
                 init_distance_m: float = 0.12, **_: Any):
        self.camera = camera
        self.k = tuple(float(v) for v in np.asarray(keyhole_m, float))
        self.rate_hz = float(rate_hz)
        self.dead_zone_m = float(dead_zone_m)
        self.stationary_m = float(stationary_m)
        # 0.3 s at 100 Hz = 30 ticks; counted in ticks so the rule is exact at any rate
        self.stationary_ticks = int(round(stationary_s * rate_hz))
        self.rule = ZoomRule(float(camera.fx / camera.width_px), float(zoom_step_m), float(inner), float(outer),
                             tuple(float(v) for v in insertion_range_m), tuple(float(v) for v in distance_range_m))
        self.init_distance_m = float(init_distance_m)
        self.reset()

    def reset(self) -> None:
        self._started = False
        self.aim_m = np.zeros(3)
        self.insertion_m = 0.0
        self.zoom_dir = 0
        self._a = (0.0, 0.0, 0.0)
        self._anchor1 = self._anchor2 = (0.0, 0.0, 0.0)
        self._still1 = self._still2 = 0
        self._ins = 0.0

    # -- the Policy interface
    def step(self, obs: dict[str, Any]) -> np.ndarray:
        p1 = obs["psm1_tip_m"]
        p2 = obs["psm2_tip_m"]
        if not self._started:
            ecm = obs.get("ecm_tip_m")
            self.start(p1, p2, None if ecm is None else ecm)
        ex, ey, ez = self.tick(float(p1[0]), float(p1[1]), float(p1[2]), float(p2[0]), float(p2[1]), float(p2[2]))
        self.aim_m = np.array(self._a)
        self.insertion_m = self._ins
        return np.array([ex, ey, ez])

    # -- the lean core used by the simulator (plain floats, no per-tick numpy)
    def start(self, p1: Any, p2: Any, ecm_tip_m: Any | None = None) -> None:
        """Initialise on the first tick: aim at the midpoint, keep the measured insertion."""
        a = tuple(0.5 * (float(p1[i]) + float(p2[i])) for i in range(3))
        L = math.dist(a, self.k)
        if ecm_tip_m is not None:
            ins = math.dist(tuple(float(v) for v in ecm_tip_m), self.k)
        else:
            ins = L - self.init_distance_m
        self._a = a
        self._ins = ins
        self._anchor1 = tuple(float(v) for v in p1)
        self._anchor2 = tuple(float(v) for v in p2)
        # -1: the first tick makes the count 0, as if each tool had just come to rest there,
        # so the earliest zoom is stationary_s after the start (tick 30 at 100 Hz)
        self._still1 = self._still2 = -1
        self._started = True

    def tick(self, x1: float, y1: float, z1: float, x2: float, y2: float, z2: float) -> tuple[float, float, float]:
        """One 10 ms tick on measured tool tips; returns the commanded ECM tip (x, y, z)."""
        kx, ky, kz = self.k
        # stationarity timers (the history the dense network cannot see)
        a1 = self._anchor1
        if (x1 - a1[0]) ** 2 + (y1 - a1[1]) ** 2 + (z1 - a1[2]) ** 2 > self.stationary_m ** 2:
            self._anchor1 = (x1, y1, z1)
            self._still1 = 0
        else:
            self._still1 += 1
        a2 = self._anchor2
        if (x2 - a2[0]) ** 2 + (y2 - a2[1]) ** 2 + (z2 - a2[2]) ** 2 > self.stationary_m ** 2:
            self._anchor2 = (x2, y2, z2)
            self._still2 = 0
        else:
            self._still2 += 1

        # pan/tilt with the dead zone around the last aim point
        mx, my, mz = 0.5 * (x1 + x2), 0.5 * (y1 + y2), 0.5 * (z1 + z2)
        ax, ay, az = self._a
        if (mx - ax) ** 2 + (my - ay) ** 2 + (mz - az) ** 2 > self.dead_zone_m ** 2:
            ax, ay, az = self._a = (mx, my, mz)
        gx, gy, gz = ax - kx, ay - ky, az - kz
        L = math.sqrt(gx * gx + gy * gy + gz * gz)
        ux, uy, uz = gx / L, gy / L, gz / L

        ins = self._ins
        self.zoom_dir = 0
        rule = self.rule
        if self._still1 >= self.stationary_ticks and self._still2 >= self.stationary_ticks:
            ex, ey, ez = kx + ins * ux, ky + ins * uy, kz + ins * uz
            fxw = rule.fx_over_width
            r = max(radial_fraction_fast(x1, y1, z1, ex, ey, ez, ux, uy, uz, fxw),
                    radial_fraction_fast(x2, y2, z2, ex, ey, ez, ux, uy, uz, fxw))
            dz = rule.zoom(r, True)
            if dz:
                self.zoom_dir = 1 if dz > 0 else -1
                ins += dz
        self._ins = ins = rule.clamp(ins, L)
        return kx + ins * ux, ky + ins * uy, kz + ins * uz


def teacher_trace(teacher: AutoCamera, p1: np.ndarray, p2: np.ndarray, ecm0: np.ndarray) -> dict[str, np.ndarray]:
    """Run ``teacher`` over measured tips (N, 3) and record its state after every tick.

    Returns ``cmd`` (N, 3) commanded tip, ``insertion`` (N,), ``zoom`` (N,) int8 zoom
    direction, ``aim`` (N, 3) aim point, ``reaim`` (N,) bool (the aim jumped to the midpoint
    this tick) and ``still`` (N,) bool (both tools stationary long enough to zoom). Aim, re-aim and stillness depend on the
    tools alone, never on the camera: that is what lets training ask "what would the
    teacher do from *this* camera pose?" (:func:`surgkit.systems.camera.teacher.expert_labels`).
    """
    n = len(p1)
    teacher.reset()
    teacher.start(p1[0], p2[0], ecm0)
    cmd, ins, zoom, aim = np.empty((n, 3)), np.empty(n), np.empty(n, np.int8), np.empty((n, 3))
    reaim, still = np.zeros(n, bool), np.zeros(n, bool)
    tick, need = teacher.tick, teacher.stationary_ticks
    rows = np.concatenate([p1, p2], axis=1).tolist()  # python floats: no per-tick numpy
    for i, (x1, y1, z1, x2, y2, z2) in enumerate(rows):
        a_before = teacher._a
        cmd[i] = tick(x1, y1, z1, x2, y2, z2)
        ins[i] = teacher._ins
        zoom[i] = teacher.zoom_dir
        aim[i] = teacher._a
        reaim[i] = teacher._a is not a_before  # tick() rebinds _a only when it re-aims
        still[i] = teacher._still1 >= need and teacher._still2 >= need
    return {"cmd": cmd, "insertion": ins, "zoom": zoom, "aim": aim, "reaim": reaim, "still": still}


def make(**kwargs: Any) -> AutoCamera:
    """Registry factory (``CONTROLLERS['autocamera']``)."""
    return AutoCamera(**kwargs)
