"""The autocamera teacher, vectorised: what it would do from any camera pose (DAgger labels).

:class:`~surgkit.systems.camera.policies.autocamera.AutoCamera` runs one tick at a time on
plain floats. Training asks the same question for thousands of rows at once, from camera
poses a model's own free run took it to, so this module re-states the teacher on numpy
arrays. Its zoom gate and clamps are the teacher's own :class:`ZoomRule`, and its radial
fraction is :func:`surgkit.core.geometry.radial_fraction` with the same guard, so on the
teacher's own history the labels reproduce the recording exactly (tested).

The teacher's state splits in two. The aim point, the re-aim ticks and the stationarity
timers depend on the tools alone (:func:`expert_context`, computed once per episode). The
insertion is the only state that depends on the camera; it is recovered from the ECM history
by inverting the servo lag (:func:`implied_command`).
"""
from __future__ import annotations

import functools
import math
from typing import TYPE_CHECKING

import numpy as np

from surgkit.core.errors import SurgkitError
from surgkit.core.geometry import KEYHOLE_M, radial_fraction

if TYPE_CHECKING:  # pragma: no cover
    from surgkit.systems.camera.data import CameraEpisode
    from surgkit.systems.camera.policies.autocamera import ZoomRule

# seed-000 issue: a frame is active when the noise-free command moved more than 0.3 mm in the tick
ACTIVE_STEP_M = 0.3e-3

# columns of the per-row teacher context: aim direction (3), aim distance from the keyhole,
# re-aim this tick, both tools still, servo pole a = exp(-dt / tau), autocamera episode
CTX_COLS = 8


def active_frames(cmd: np.ndarray, insertion: np.ndarray) -> np.ndarray:
    """(N,) int8: 1 where the noise-free command ``cmd`` (N, 3) moved more than
    :data:`ACTIVE_STEP_M` in the tick or the insertion (N,) changed (the teacher acts)."""
    step = np.zeros(len(cmd))
    step[1:] = np.linalg.norm(np.diff(cmd, axis=0), axis=1)
    dins = np.zeros(len(cmd))
    dins[1:] = np.abs(np.diff(insertion))
    return ((step > ACTIVE_STEP_M) | (dins > 1e-6)).astype(np.int8)


def episode_keyhole(ep: "CameraEpisode") -> np.ndarray:
    """The keyhole (ECM remote centre, m) an episode was recorded with: its ``keyhole_m``
    attribute, else the default scene's."""
    from surgkit.data.format import decode_json_value

    return np.asarray(decode_json_value(ep.attrs.get("keyhole_m", list(KEYHOLE_M))), float)


@functools.lru_cache(maxsize=1)
def teacher_rule() -> "ZoomRule":
    """The default autocamera's zoom rule (the teacher of every synth camera file)."""
    from surgkit.systems.camera.policies.autocamera import AutoCamera

    return AutoCamera().rule


def expert_context(ep: "CameraEpisode") -> np.ndarray:
    """(N, 8) per-frame autocamera state that does not depend on the camera (see CTX_COLS).

    Re-runs the autocamera teacher over the episode's measured tools: its aim point,
    re-aim ticks and stationarity timers depend on the tools alone, so they hold for
    any camera pose a model may be in. The run is checked against the recorded
    ``ecm_cmd_m``, so a file made with other teacher settings is refused, not mislabelled.
    """
    from surgkit.systems.camera.policies.autocamera import AutoCamera, teacher_trace

    tau = ep.attrs.get("ecm_tau_s")
    if tau is None or "ecm_cmd_m" not in ep.streams:
        raise SurgkitError(f"episode {ep.id!r}: expert labels need the synth camera's ecm_tau_s attribute "
                           "and ecm_cmd_m stream", field="ecm_cmd_m")
    keyhole = episode_keyhole(ep)
    cmd = np.asarray(ep.streams["ecm_cmd_m"], float)
    tr = teacher_trace(AutoCamera(rate_hz=ep.rate_hz, keyhole_m=keyhole), ep.psm1, ep.psm2, cmd[0])
    dev = float(np.max(np.abs(tr["cmd"] - cmd)))
    if dev > 1e-7:
        raise SurgkitError(f"episode {ep.id!r}: the autocamera does not reproduce the recorded command "
                           f"(max {dev * 1e3:.3g} mm apart); expert labels need the default teacher", field="ecm_cmd_m")
    g = tr["aim"] - keyhole
    L = np.linalg.norm(g, axis=1, keepdims=True)
    a = math.exp(-1.0 / (float(tau) * ep.rate_hz)) if float(tau) > 0 else 0.0
    n = ep.n
    return np.concatenate([g / L, L, tr["reaim"][:, None], tr["still"][:, None], np.full((n, 1), a),
                           np.ones((n, 1))], 1)


def implied_command(e1: np.ndarray, e2: np.ndarray, a: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Invert the servo lag ``e(k) = a e(k-1) + (1 - a) c(k)``: the command ``c(k-1)`` that the
    ECM history ``e1 = e(k-1)``, ``e2 = e(k-2)`` implies, as (insertion (..., 1), unit direction (..., 3)).

    :param e1: (..., 3) ECM tip one tick back (m).
    :param e2: (..., 3) ECM tip two ticks back (m).
    :param a: (..., 1) servo pole.
    :param K: (3,) keyhole (m).
    """
    g = (e1 - a * e2) / (1.0 - a) - K
    ins = np.linalg.norm(g, axis=-1, keepdims=True)
    return ins, g / np.maximum(ins, 1e-12)


def zone_fraction(cam: np.ndarray, d: np.ndarray, p1: np.ndarray, p2: np.ndarray,
                  rule: "ZoomRule | None" = None) -> np.ndarray:
    """(..., 1) the zone test's measure: the farther tool's radial fraction from a camera at
    ``cam`` looking along the unit ``d`` (inf for a tool at or behind the camera)."""
    fxw = (rule or teacher_rule()).fx_over_width
    return np.maximum(np.maximum(np.zeros(cam.shape[:-1] + (1,)), radial_fraction(p1, cam, d, fxw)),
                      radial_fraction(p2, cam, d, fxw))


def teacher_insertion(ins: np.ndarray, d: np.ndarray, K: np.ndarray, p1: np.ndarray, p2: np.ndarray,
                      still: np.ndarray, L: np.ndarray) -> np.ndarray:
    """One tick of the autocamera's zoom rule and clamps (:meth:`AutoCamera.tick`) on arrays.

    :param ins: (..., 1) insertion before the tick.
    :param d: (..., 3) unit camera direction after any re-aim.
    :param K: (3,) keyhole.
    :param p1: (..., 3) tool tip.
    :param p2: (..., 3) tool tip.
    :param still: (..., 1) bool, both tools stationary long enough to zoom.
    :param L: (..., 1) the aim point's distance from the keyhole.
    :returns: (..., 1) the insertion after the tick.
    """
    rule = teacher_rule()
    r = zone_fraction(K + ins * d, d, p1, p2, rule)
    return rule.clamp(ins + rule.zoom(r, still), L)


def expert_labels(x: np.ndarray, ctx: np.ndarray, keyhole_m: np.ndarray | None = None) -> np.ndarray:
    """What the autocamera would make the recorded ECM do next, from the ECM history in ``x``.

    ``x`` (B, S, 9) rows ``[psm1(k), psm2(k), ecm(k-1)]`` whose ECM column may be a
    model's own output; ``ctx`` (B, S, 8) from :func:`expert_context`. Returns the
    label for ``ecm(k)`` at every row (B, S, 3), in metres:

    1. the command the history implies, by inverting the servo lag (:func:`implied_command`);
    2. its direction is kept, unless the teacher re-aims at k (then: the tools' midpoint);
    3. the zoom rule on that camera and the clamps (:func:`teacher_insertion`);
    4. back through the servo: ``a e(k-1) + (1 - a) c(k)``.

    On the teacher's own noise-free history this reproduces the recording exactly (tested);
    from any other history it says how the teacher would carry on from there, which is a
    label the model can read from its inputs (unlike the gap to a run it cannot see).
    """
    K = np.asarray(KEYHOLE_M if keyhole_m is None else keyhole_m, float)
    e1 = x[..., 6:9]
    e2 = np.concatenate([e1[:, :1], e1[:, :-1]], 1)
    a = ctx[..., 6:7]
    cins, cdir = implied_command(e1, e2, a, K)
    d = np.where(ctx[..., 4:5] > 0.5, ctx[..., 0:3], cdir)
    ins = teacher_insertion(cins, d, K, x[..., 0:3], x[..., 3:6], ctx[..., 5:6] > 0.5, ctx[..., 3:4])
    return a * e1 + (1.0 - a) * (K + ins * d)


def expert_run(e1: np.ndarray, e2: np.ndarray, tools: np.ndarray, ctx: np.ndarray,
               keyhole_m: np.ndarray | None = None) -> np.ndarray:
    """The autocamera's own closed-loop run for ``H`` ticks from a given ECM history.

    ``e1``, ``e2`` (B, 3): the recorded (or a model's) ECM tip at the two ticks before the
    run; ``tools`` (B, H, 6) the tool tips and ``ctx`` (B, H, 8) the teacher context of the
    run's ticks. Returns the ECM tips the teacher would produce (B, H, 3): the command
    inferred from the history (as in :func:`expert_labels`), then each tick the re-aim,
    zoom rule, clamps and servo lag of :class:`AutoCamera`. Its first tick equals
    :func:`expert_labels`; from the teacher's own noise-free history the whole run
    reproduces the recording (tested).
    """
    K = np.asarray(KEYHOLE_M if keyhole_m is None else keyhole_m, float)
    a = ctx[:, 0, 6:7]
    ins, d = implied_command(e1, e2, a, K)
    e = e1
    out = np.empty(tools.shape[:2] + (3,))
    for h in range(tools.shape[1]):
        c = ctx[:, h]
        d = np.where(c[:, 4:5] > 0.5, c[:, 0:3], d)
        ins = teacher_insertion(ins, d, K, tools[:, h, 0:3], tools[:, h, 3:6], c[:, 5:6] > 0.5, c[:, 3:4])
        e = a * e + (1.0 - a) * (K + ins * d)
        out[:, h] = e
    return out
