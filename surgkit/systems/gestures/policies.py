"""GRACE: gesture-aware autonomous camera motion (seed 001 §II-A.3) as a streaming Policy.

Each camera tick (100 Hz in the sim) the controller returns a desired ECM tip in the
scene frame. Which law it applies depends on the current fused gesture:

* **NH** (the paper's RN, reaching for the needle): hold the camera where it is;
* **NP** (needle positioning): track the scene centre ``SC = w P + (1 - w) PSM1``,
  where ``M`` is the tools' midpoint and ``P`` its projection on the user's
  preferential line (``P = M`` when no line is given); higher ``w`` keeps SC closer to P;
* **TB** (tissue bite): freeze SC and the zoom on entry -- a steady, zoomed-in view
  (the tools are close together during a bite, so eq. 1 gives a short distance);
* **ST** (suture throw): as NP, weighted toward PSM2;
* **zoom** (eq. 1): ``CT = SC - (0.09 + 0.35 d) R/|R|`` with ``d`` the tool-tip distance
  and ``R`` the viewing direction; with the ECM's remote centre of motion at the
  keyhole ``k`` the camera looks along ``SC - k``, so ``R/|R| = unit(SC - k)``.

**Rates.** The gesture models were trained on 30 Hz windows and the camera ticks at
100 Hz. The controller keeps its own 30 Hz clock on the observation time ``t_s``:
on the first tick at or after each 30 Hz instant it feeds that tick's streams (the
sim interpolates the recording onto the 100 Hz grid, so these are the recording's
30 Hz samples to within one 10 ms tick) to the online recogniser, and it holds the
recogniser's last gesture on the ticks in between. The camera laws themselves run
at the tick rate (tracking uses the current tool tips). The recogniser reads the
tool tips in their *source* frame (``psm1_tip_m_source``, as recorded) because the
models were trained on them; the camera laws use the scene-frame tips.

The commanded tip follows the law's goal through a critically damped second-order
filter (``follow_hz``, 1 Hz) with a speed limit (``max_speed_mps``, 5 cm/s), so a
gesture switch becomes a smooth glide (continuous velocity) rather than a jump
(:class:`Follower`; the paper's dVRK ``move_cp`` smooths every command in the same spirit).

**Hold.** The paper's text holds the camera in NH and freezes a zoomed view in TB
(``hold="pose"``, the default). The authors' released user-study script instead keeps the
last SC in NH and TB but re-applies eq. 1 on every update, so the camera still zooms with
the tool distance along a fixed ray (``hold="centre"``).

:class:`ScanEq1` is the paper's SCAN modality (§II-B.2, "continuous tools' tips midpoint
tracking" after its ref. [7]): SC is the tools' midpoint on every tick and the tip is
placed by eq. 1, as the authors' released SCAN script does (with a 6.5 cm base there).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np

from surgkit.core.geometry import ECM_INSERTION_RANGE_M, KEYHOLE_M, unit
from surgkit.core.errors import SurgkitError

GESTURE_RATE_HZ = 30.0
ZOOM_BASE_M = 0.09  # seed 001 eq. 1: camera starts 9 cm from the scene centre
ZOOM_GAIN = 0.35  # seed 001 eq. 1: z


def zoom_tip(sc: np.ndarray, d: float, keyhole: np.ndarray, base_m: float = ZOOM_BASE_M,
             gain: float = ZOOM_GAIN) -> np.ndarray:
    """Eq. 1: the camera tip ``base + gain d`` short of SC along the keyhole->SC ray."""
    r = unit(np.asarray(sc, float) - keyhole)
    return np.asarray(sc, float) - (base_m + gain * float(d)) * r


def project_on_line(m: np.ndarray, line: np.ndarray | None) -> np.ndarray:
    """Orthogonal projection of ``m`` on the line through ``line[0]`` and ``line[1]`` (``m`` if none)."""
    if line is None:
        return np.asarray(m, float)
    a, b = np.asarray(line[0], float), np.asarray(line[1], float)
    u = unit(b - a)
    return a + float(np.dot(np.asarray(m, float) - a, u)) * u


class Follower:
    """Critically damped second-order follower of a goal point, with a speed limit.

    ``a = omega^2 (goal - x) - 2 omega v`` (``omega = 2 pi follow_hz``), integrated with the
    tick's ``dt``; ``follow_hz = 0`` jumps to the goal each tick (``v = (goal - x)/dt``), and
    ``max_speed_mps = 0`` switches the speed limit off (both 0: the output is the goal).
    """

    def __init__(self, follow_hz: float = 1.0, max_speed_mps: float = 0.05):
        self.omega = 2.0 * np.pi * float(follow_hz)
        self.max_speed = float(max_speed_mps)
        self.reset()

    def reset(self, x: np.ndarray | None = None) -> None:
        self.x = None if x is None else np.asarray(x, float).copy()
        self.v = np.zeros(3)

    def step(self, goal: np.ndarray, dt: float) -> np.ndarray:
        goal = np.asarray(goal, float)
        if self.x is None:
            self.x = goal.copy()
        if self.omega > 0:
            # the commanded velocity stays continuous across goal switches
            acc = self.omega ** 2 * (goal - self.x) - 2.0 * self.omega * self.v
            self.v = self.v + acc * dt
        else:
            self.v = (goal - self.x) / dt if dt > 0 else np.zeros(3)
        sp = float(np.linalg.norm(self.v))
        if self.max_speed > 0 and sp > self.max_speed:
            self.v *= self.max_speed / sp
        self.x = self.x + self.v * dt
        return self.x.copy()


def clamp_insertion(goal: np.ndarray, keyhole: np.ndarray) -> np.ndarray:
    """``goal`` moved along its keyhole ray into the ECM's insertion range."""
    r = np.asarray(goal, float) - keyhole
    L = float(np.linalg.norm(r))
    if L <= 1e-9:
        return np.asarray(goal, float)
    return keyhole + unit(r) * float(np.clip(L, *ECM_INSERTION_RANGE_M))


class ScanEq1:
    """The paper's SCAN: SC = the tools' midpoint on every tick, the tip placed by eq. 1.

    No gestures and no hold. ``follow_hz``/``max_speed_mps`` (default off: the raw law each
    tick, like surgkit's fixed-distance ``scan``) put the same :class:`Follower` as GRACE's
    between the law and the ECM, so the two can be compared with equal smoothing.
    """

    name = "scan_eq1"

    def __init__(self, keyhole_m: Sequence[float] = KEYHOLE_M, *, zoom_base_m: float = ZOOM_BASE_M,
                 zoom_gain: float = ZOOM_GAIN, follow_hz: float = 0.0, max_speed_mps: float = 0.0, **_: Any):
        self.k = np.asarray(keyhole_m, float)
        self.zoom_base_m, self.zoom_gain = float(zoom_base_m), float(zoom_gain)
        self.follower = Follower(follow_hz, max_speed_mps)
        self.reset()

    def reset(self) -> None:
        self.follower.reset()
        self._last_t: float | None = None
        self._started = False

    def step(self, obs: dict[str, Any]) -> np.ndarray:
        t = float(obs.get("t_s", obs.get("time_s", 0.0)))
        p1, p2 = np.asarray(obs["psm1_tip_m"], float), np.asarray(obs["psm2_tip_m"], float)
        if not self._started:
            ecm = obs.get("ecm_tip_m")
            self.follower.reset(None if ecm is None else np.asarray(ecm, float))
            self._started = True
        dt = float(obs.get("dt_s", 0.01)) if self._last_t is None else max(t - self._last_t, 0.0)
        self._last_t = t
        goal = zoom_tip(0.5 * (p1 + p2), float(np.linalg.norm(p1 - p2)), self.k, self.zoom_base_m, self.zoom_gain)
        return self.follower.step(clamp_insertion(goal, self.k), dt)


def _resolve_models(checkpoint: str | Path, fold: str | None) -> dict[str, str]:
    """Model paths (right, left) from a run dir, a fold dir, or any model.pt inside a fold dir."""
    from surgkit.systems.gestures.online import find_model_sets

    p = Path(checkpoint)
    if p.is_file() or (p.is_dir() and (p / "model.pt").exists() and not (p / "right").exists()):
        # a single per-arm model: use its fold directory (the parent of right/ and left/)
        p = (p if p.is_dir() else p.parent).parent
    sets = find_model_sets(p)
    if fold is not None:
        key = fold if fold in sets else f"louo_{fold}"
        if key not in sets:
            raise SurgkitError(f"no fold {fold!r} in the gesture run; it has {sorted(sets)}", path=checkpoint,
                               field="fold")
        chosen = sets[key]
    elif "all" in sets:
        chosen = sets["all"]
    elif len(sets) == 1:
        chosen = next(iter(sets.values()))
    else:
        raise SurgkitError(f"the gesture run has several folds {sorted(sets)}; pass fold=USER or a fold directory",
                           path=checkpoint, field="fold")
    models = chosen["models"]
    if not {"right", "left"} <= set(models):
        raise SurgkitError(f"GRACE needs a right and a left gesture model, found {sorted(models)}",
                           path=checkpoint, field="models")
    return {"right": models["right"], "left": models["left"]}


class GraceCamera:
    """Gesture-aware camera Policy: ``step(obs) -> desired ECM tip (3,)``, scene frame.

    :param checkpoint: gesture run (``surgkit train gesture``), fold dir or a model.pt inside one;
        not needed with ``gestures="labels"``.
    :param gestures: ``"model"`` (online recognition) or ``"labels"`` (the recording's own
        ``label/gesture_left|right``; an oracle to test the camera laws alone).
    :param line: preferential line as two scene-frame points, or None (P = M).
    :param weight: w in ``SC = w P + (1 - w) tip``.
    :param fusion: ``joint`` (default) or the paper's ``max_conf``, which measurably fails on the
        4-class fused gesture (docs/GESTURES.md); None takes the rule stored in the gesture run.
    :param hold: ``"pose"`` (the paper's text: NH holds the tip, TB freezes SC and zoom on entry) or
        ``"centre"`` (the authors' released script: NH and TB keep the last NP/ST scene centre and
        re-zoom it by eq. 1 every tick).
    :param follow_hz, max_speed_mps: the :class:`Follower` between the law and the ECM (0, 0: none).
    """

    name = "grace"

    def __init__(self, checkpoint: str | Path | None = None, *, gestures: str = "model", fold: str | None = None,
                 keyhole_m: Sequence[float] = KEYHOLE_M, line: Sequence[Sequence[float]] | None = None,
                 weight: float = 0.5, zoom_base_m: float = ZOOM_BASE_M, zoom_gain: float = ZOOM_GAIN,
                 max_speed_mps: float = 0.05, follow_hz: float = 1.0, fusion: str | None = "joint",
                 smooth_s: float | None = None, hold: str = "pose",
                 gesture_rate_hz: float = GESTURE_RATE_HZ, **_: Any):
        if gestures not in ("model", "labels"):
            raise SurgkitError(f"gestures must be 'model' or 'labels', got {gestures!r}", field="gestures")
        if hold not in ("pose", "centre"):
            raise SurgkitError(f"hold must be 'pose' or 'centre', got {hold!r}", field="hold")
        self.gestures, self.hold = gestures, hold
        self.k = np.asarray(keyhole_m, float)
        self.line = None if line is None else np.asarray(line, float).reshape(2, 3)
        self.w = float(weight)
        self.zoom_base_m, self.zoom_gain = float(zoom_base_m), float(zoom_gain)
        self.follower = Follower(follow_hz, max_speed_mps)
        self.period = 1.0 / float(gesture_rate_hz)
        self.recognizer = None
        if gestures == "model":
            if checkpoint is None:
                raise SurgkitError("the grace controller needs --checkpoint RUN (a gesture run)", field="--checkpoint")
            import torch

            from surgkit.systems.gestures.online import GestureRecognizer, find_model_sets

            # batch-1 inference at 30 Hz: one thread is fastest and leaves the cores to the physics
            torch.set_num_threads(1)

            paths = _resolve_models(checkpoint, fold)
            meta = next(iter(find_model_sets(checkpoint).values())) if Path(checkpoint).is_dir() else {}
            self.recognizer = GestureRecognizer.from_paths(
                paths, fusion=fusion or meta.get("fusion") or "max_conf",
                smooth_s=float(smooth_s if smooth_s is not None else (meta.get("smooth_s") or 0.0)))
            self._needed = sorted({c.split(".")[0] for m in self.recognizer.models.values() for c in m.spec.columns})
        self.reset()

    def reset(self) -> None:
        if self.recognizer is not None:
            self.recognizer.reset()
        self.gesture = "NH"
        self._next_t: float | None = None
        self._cmd: np.ndarray | None = None
        self.follower.reset()
        self._sc: np.ndarray | None = None  # last NP/ST scene centre (hold="centre")
        self._frozen: np.ndarray | None = None
        self._last_t: float | None = None
        self.log: list[tuple[float, str]] = []  # (t_s, gesture) at each 30 Hz update
        self.infer_s: list[float] = []

    # -- gestures at 30 Hz
    def _gesture_obs(self, obs: dict[str, Any]) -> dict[str, Any]:
        g: dict[str, Any] = {}
        for name in self._needed:
            if f"{name}_source" in obs:
                g[name] = obs[f"{name}_source"]
            elif name in obs:
                g[name] = obs[name]
        return g

    def _update_gesture(self, obs: dict[str, Any], t: float) -> None:
        from surgkit.systems.gestures.online import FUSED_NAMES, fused_truth

        if self.gestures == "labels":
            left, right = obs.get("label/gesture_left"), obs.get("label/gesture_right")
            if left is None or right is None:
                raise SurgkitError("gestures='labels' needs label/gesture_left and label/gesture_right in obs",
                                   field="obs")
            code = int(fused_truth(np.array([left]), np.array([right]))[0])
            self.gesture = FUSED_NAMES[code] if code >= 0 else self.gesture
        else:
            out = self.recognizer.step(self._gesture_obs(obs))
            self.infer_s.append(self.recognizer.last_step_s)
            self.gesture = out["fused"] or self.gesture
        self.log.append((t, self.gesture))

    # -- camera laws at the tick rate
    def _target(self, p1: np.ndarray, p2: np.ndarray, current: np.ndarray) -> np.ndarray:
        g = self.gesture
        d = float(np.linalg.norm(p1 - p2))
        if g != "TB":
            self._frozen = None
        if g in ("NH", "TB") and self.hold == "centre":
            # the released script: SC stays, eq. 1 still follows the tool distance
            return current if self._sc is None else zoom_tip(self._sc, d, self.k, self.zoom_base_m, self.zoom_gain)
        if g == "NH":
            return current
        m = 0.5 * (p1 + p2)
        p = project_on_line(m, self.line)
        if g == "TB":
            if self._frozen is None:  # entering TB: fix the view on the bite, zoomed by eq. 1
                sc = self.w * p + (1 - self.w) * p1
                self._frozen = zoom_tip(sc, d, self.k, self.zoom_base_m, self.zoom_gain)
            return self._frozen
        tip = p1 if g == "NP" else p2  # ST follows PSM2
        self._sc = self.w * p + (1 - self.w) * tip
        return zoom_tip(self._sc, d, self.k, self.zoom_base_m, self.zoom_gain)

    def step(self, obs: dict[str, Any]) -> np.ndarray:
        t = float(obs.get("t_s", obs.get("time_s", 0.0)))
        p1 = np.asarray(obs["psm1_tip_m"], float)
        p2 = np.asarray(obs["psm2_tip_m"], float)
        if self._cmd is None:
            ecm = obs.get("ecm_tip_m")
            self._cmd = np.asarray(ecm, float).copy() if ecm is not None else zoom_tip(0.5 * (p1 + p2), 0.0, self.k)
        if self._next_t is None:
            self._next_t = t
        if t >= self._next_t - 1e-9:
            self._update_gesture(obs, t)
            # stay on the 30 Hz grid even if a tick is late
            self._next_t += self.period * max(1, int(np.floor((t - self._next_t) / self.period)) + 1)
        dt = float(obs.get("dt_s", 0.01)) if self._last_t is None else max(t - self._last_t, 0.0)
        self._last_t = t
        goal = clamp_insertion(self._target(p1, p2, self._cmd), self.k)
        if self.follower.x is None:
            self.follower.reset(self._cmd)
        self._cmd = self.follower.step(goal, dt)
        return self._cmd.copy()


def make(checkpoint: str | Path | None = None, **kwargs: Any) -> GraceCamera:
    """Registry factory (``CONTROLLERS['grace']``); ``checkpoint`` is a gesture run."""
    return GraceCamera(checkpoint, **kwargs)
