"""Training for the seed 000 camera networks (dense and GRU): one loop for both.

Data. Each episode holds ``psm1_tip_m``, ``psm2_tip_m`` and ``ecm_tip_m`` (N, 3) at
100 Hz in one frame. The dense net maps the tools at t to the ECM at t. The GRU
reads rows ``[psm1(k), psm2(k), ecm(k-1)]`` (tools up to t, ECM up to t-1) and
predicts ``ecm(t)`` as a residual from ``ecm(t-1)`` (see ``surgkit.systems.camera.models.gru``).
Every episode is padded at its start with copies of its first row, so there is a
prediction from the first tick on (the paper's GRU was blind for 72 frames while
its buffer filled; the streaming and windowed policies prime the same way).

GRU samples. The GRU trains by truncated back-propagation through time with its
state carried over: a *segment* of ``segment_len`` consecutive rows (6 s) starts
from a zero state at a random time of a random episode and is fed in chunks of
``tbptt`` (50) rows, the state detached between chunks. The first ``window - 1``
rows of a segment only warm the state up; every later row is a scored target
with at least ``window`` (50) rows of context. So the step right after the
warm-up is exactly the paper's 50-step window, later steps see up to 6 s, and
the streaming policy (state carried for a whole episode) runs the net the way
it was trained. Each row costs one GRU step instead of the 50 a windowed sample
costs. ``--windows-per-epoch`` counts scored targets, drawn as random segments.

Closed-loop stability. In a live loop the GRU's own outputs become its ECM
history, so small errors come back as inputs. From the second epoch on, a
fraction ``rollout_p`` of batches is DAgger-style: the current model runs free
over the segment (after the 50-row warm-up) and its own outputs become the ECM
history. The autocamera never reads the camera back, so what it does on the
same tool motion is exactly the recorded run; the label is the teacher's own
step plus ``rollout_gain`` (10%) of the gap back to that run, so the net learns
to steer back smoothly from wherever its own errors took it (a camera left off
the tools is a state teacher-forced data never shows). The free run is kept on
a 3 mm leash so that an early, poor model still visits states worth labelling.
Optionally (``ecm_noise_p``, off by default) a fraction of the other
segments carry an ECM history perturbed by a slowly varying
(Ornstein-Uhlenbeck, ~1 s) offset plus white jitter. The target keeps the slow
offset but not the jitter: the net learns that a drifted history is a valid
state to carry on from (the teacher's zoom has no memory but the insertion
itself, so it would do the same) and that jitter is to be smoothed, never
echoed, so its own errors neither amplify nor feed back as motion.

Splits are by episode (``train``/``valid`` 70:20:10 for dense, ``gru/train``/
``gru/valid`` 60:30:10 for the GRU, read from the file; a file without splits is
split by episode with the run's seed). Adam, MSE, early stopping on the
validation loss (seed 000 §3.3-3.4).
"""
from __future__ import annotations

import copy
import functools
import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from surgkit.core.errors import SurgkitError

TOOLS = ("psm1_tip_m", "psm2_tip_m")
ECM = "ecm_tip_m"
SPLIT_FRACTIONS = {"dense": (0.7, 0.2, 0.1), "gru": (0.6, 0.3, 0.1)}  # seed 000 §3.3, §3.4
DEFAULT_SPLITS = {"dense": ("train", "valid", "test"), "gru": ("gru/train", "gru/valid", "gru/test")}


@dataclass
class TrainConfig:
    """Training options (defaults: the paper's, except where the docs say otherwise).

    :param lr: Adam learning rate (paper: 1e-5).
    :param lr_final: with > 0, the rate decays geometrically from ``lr`` at epoch 1 to this at
        ``epochs`` (a function of the epoch alone, so ``--resume`` follows it exactly); 0: constant.
    :param epochs: most epochs to run (early stopping usually ends sooner).
    :param batch_size: samples per step: frames (dense) or 6 s segments (GRU) (paper: 50).
    :param patience: epochs without a better validation loss before stopping (paper: 10).
    :param normalize: standardise inputs (and dense targets) with training-split statistics.
    :param windows_per_epoch: training targets drawn per epoch (0: every training frame once).
    :param valid_windows: most validation targets scored per epoch (fixed subset; 0: all).
    :param segment_len: GRU segment length in rows (state carried through it).
    :param tbptt: GRU back-propagation chunk in rows (state detached between chunks).
    :param ecm_noise_p: fraction of GRU segments whose ECM history is perturbed.
    :param ecm_noise_mm: stationary std of the slow (OU, ~1 s) ECM-history offset (mm).
    :param ecm_noise_jitter_mm: std of the white jitter added on top (mm).
    :param rollout_p: fraction of GRU batches (after the first epoch) whose ECM history is the
        model's own free-running output, labelled with the teacher's recorded ECM (DAgger-style).
    :param rollout_gain: fraction of the gap to the teacher's run the label closes per tick.
    :param rollout_leash_mm: the free run is kept within this distance of the teacher's (mm).
    :param rollout_label: how free-running rows are labelled: ``gap`` (the teacher's recorded step
        plus ``rollout_gain`` of the gap back to its run) or ``expert`` (what the autocamera would
        command from the model's own camera pose, through the recorded servo lag; autocamera
        episodes only, see :func:`expert_labels`) or ``expert-run`` (closed-loop training: gradients
        through the model's own feedback, each ``tbptt`` chunk matched to the autocamera's run from
        the model's state, see :func:`free_run_chunks`).
    :param rollout_kicks: ``expert``: mean number of spurious zoom kicks injected into each
        free-running segment (:func:`zoom_kicks`), so the labels teach the net to stop a zoom
        its own history shows but the teacher's gates do not allow; 0: none.
    :param rollout_weight: ``expert-run``: loss weight of the closed-loop batches.
    :param rollout_noise_mm: ``expert-run``: std of the white noise on the fed-back ECM history
        (the synthetic recordings carry 0.02 mm), so closed-loop and recorded inputs look alike.
    :param restart_p: fraction of teacher-forced GRU autocamera segments replaced by the
        teacher's own run from a camera moved along the scope (:func:`teacher_restarts`).
    :param restart_mm: largest such move (mm, uniform in +/- this).
    :param start_p: fraction of GRU training segments (teacher-forced and closed-loop) that start
        at their episode's first frame, from the cold, padded state the policies start in. Uniform
        starts score an episode's first second about 1 % as often as its middle, yet a free run
        carries any error made there (a zoom before the teacher's 0.3 s stillness timer has run)
        to the episode's end.
    :param warp_p: fraction of teacher-forced GRU segments replaced by autocamera tool motion
        played twice as fast, with the teacher re-run on it (:func:`teacher_warps`).
    :param decision_weight: GRU loss weight of teacher-forced frames where the teacher's zoom
        starts, stops or reverses (:func:`decision_frames`, from ``ecm_cmd_m``): the frames
        where copying the ECM history is wrong, so the net has to read the zoom's gates from
        the tools and the camera (keyframe weighting against copycat imitation).
    :param active_weight: GRU loss weight of frames where the teacher acts (``teacher_active``:
        re-aim or zoom); 1 is plain MSE. These few frames are where copying the history fails.
    :param expert_weights: ``expert`` (DAgger) batches: where ``active_weight`` applies on the
        free-running rows. ``recording``: the recording's active frames (``teacher_active``), as
        in the teacher-forced batches; ``label``: the rows where the teacher would act from the
        model's own camera (:func:`expert_active`), which is what the labels there teach;
        ``zoom``: only the zoom decisions, the rows where the teacher zooms from the model's camera
        or the model's own history is zooming (:func:`expert_labels`), not the re-aims.
    :param loss: ``mse`` (the paper's) or ``euclid``: the mean Euclidean distance per frame,
        the quantity the scores report. Under uncertainty MSE predicts the mean (a 5 % chance of
        a 1 mm zoom step becomes a steady 0.05 mm creep), the distance loss a median-like value.
    :param ema: with > 0, validate and keep an exponential moving average of the weights,
        updated after every optimizer step with this decay (Polyak averaging); 0: the raw weights.
    :param select: GRU: which validation score picks the kept epoch (and drives ``patience``):
        ``loss`` (the validation loss) or ``rollout`` (the mean distance of a free run over whole
        autocamera validation episodes to their recorded ECM, :func:`free_rollout_mm`: the
        ``rollout`` score of ``surgkit eval``, on validation episodes). The loss mixes teacher-forced
        and leashed 6 s free runs; it does not see the drift a whole minute integrates.
    :param select_episodes: ``select='rollout'``: most autocamera validation episodes scored
        (the first in the split's order; 0: all).
    :param loss_frame: GRU: where the training loss judges an error: ``tip`` (at the ECM tip, as
        the scores do) or ``tools`` (its lateral part magnified by the lever arm to the tools,
        :func:`tools_frame_err`: how far the image centre moves, which is what the zone test reads).
        The reported and validation losses stay in tip units.
    :param max_minutes: stop after the epoch that would overrun this wall-clock budget (0: none).
    :param threads: torch CPU threads.
    """

    lr: float = 1e-5
    lr_final: float = 0.0
    epochs: int = 1000
    batch_size: int = 50
    patience: int = 10
    normalize: bool = False
    windows_per_epoch: int = 0
    valid_windows: int = 100_000
    segment_len: int = 600
    tbptt: int = 50
    ecm_noise_p: float = 0.0
    ecm_noise_mm: float = 0.5
    ecm_noise_jitter_mm: float = 0.02
    rollout_p: float = 0.5
    rollout_gain: float = 0.1
    rollout_leash_mm: float = 3.0
    rollout_label: str = "gap"
    rollout_weight: float = 1.0
    rollout_kicks: float = 0.0
    rollout_noise_mm: float = 0.0
    restart_p: float = 0.0
    restart_mm: float = 20.0
    warp_p: float = 0.0
    start_p: float = 0.0
    decision_weight: float = 1.0
    active_weight: float = 1.0
    expert_weights: str = "recording"
    loss: str = "mse"
    ema: float = 0.0
    select: str = "loss"
    select_episodes: int = 0
    loss_frame: str = "tip"
    max_minutes: float = 0.0
    threads: int = 1


# ---------------------------------------------------------------- data

@dataclass
class CameraEpisode:
    id: str
    psm1: np.ndarray
    psm2: np.ndarray
    ecm: np.ndarray
    operator: str = ""
    rate_hz: float = 100.0
    streams: dict[str, np.ndarray] = field(default_factory=dict)  # optional extras (ecm_cmd_m, teacher_active)
    attrs: dict[str, Any] = field(default_factory=dict)

    @property
    def n(self) -> int:
        return len(self.ecm)


def _xyz(f, eid: str, name: str) -> np.ndarray:
    a = np.asarray(f.stream(eid, name), dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise SurgkitError(f"episode {eid!r}: expected shape (N, 3), got {a.shape}", path=f.path, field=name)
    if not np.all(np.isfinite(a)):
        bad = int(np.argmax(~np.isfinite(a).all(1)))
        raise SurgkitError(f"episode {eid!r}: non-finite value at row {bad}", path=f.path, field=name)
    return a


def load_episodes(path: str | Path, ids: Sequence[str] | None = None, extras: Sequence[str] = ()) -> list[CameraEpisode]:
    """Read the camera streams of ``ids`` (all episodes if None), validated: (N, 3), finite, equal lengths."""
    from surgkit.data.format import open_file

    f = open_file(path)
    try:
        eps = []
        for eid in (ids if ids is not None else f.episode_ids()):
            p1, p2, e = _xyz(f, eid, TOOLS[0]), _xyz(f, eid, TOOLS[1]), _xyz(f, eid, ECM)
            if not (len(p1) == len(p2) == len(e)) or len(e) < 2:
                raise SurgkitError(f"episode {eid!r}: streams have {len(p1)}, {len(p2)}, {len(e)} rows "
                                   "(need equal lengths >= 2)", path=f.path, field=ECM)
            attrs = f.episode_attrs(eid)
            ex = {}
            names = f.stream_names(eid)
            for s in extras:
                if s in names:
                    ex[s] = np.asarray(f.stream(eid, s))
            eps.append(CameraEpisode(eid, p1, p2, e, operator=str(attrs.get("operator", "")),
                                     rate_hz=float(attrs.get("rate_hz", 100.0) or 100.0), streams=ex,
                                     attrs=dict(attrs)))
        if not eps:
            raise SurgkitError("no episodes to read", path=path, field="episodes")
        return eps
    finally:
        f.close()


def resolve_splits(path: str | Path, model: str, split: str | None, seed: int) -> tuple[list[str], list[str], str]:
    """(train ids, validation ids, split name) for ``model``; see the module doc."""
    from surgkit.data.format import open_file

    f = open_file(path)
    try:
        have = set(f.splits())
        if split is not None:
            if split not in have:
                raise SurgkitError(f"no split {split!r}; the file has {sorted(have)}", path=path, field="--split")
            vname = split[: -len("train")] + "valid" if split.endswith("train") else None
            if vname is None or vname not in have:
                raise SurgkitError(f"split {split!r} has no validation partner ({vname or '<name>valid'})",
                                   path=path, field="--split")
            return f.split(split), f.split(vname), split
        tr, va, _ = DEFAULT_SPLITS[model]
        if tr in have and va in have:
            return f.split(tr), f.split(va), tr
        ids = sorted(f.episode_ids())
    finally:
        f.close()
    # no stored split: split by episode (never by frame) with the run's seed
    rng = np.random.default_rng(seed)
    order = [ids[i] for i in rng.permutation(len(ids))]
    a, b, _ = SPLIT_FRACTIONS[model]
    n_tr = max(1, int(round(a * len(ids))))
    n_va = max(1, int(round(b * len(ids)))) if len(ids) > 1 else 0
    train, valid = order[:n_tr], order[n_tr:n_tr + n_va]
    if not valid:
        raise SurgkitError("need at least 2 episodes to split into train and validation", path=path, field="episodes")
    return train, valid, f"seed{seed}:{a:g}/{b:g}"


def gru_rows(psm1: np.ndarray, psm2: np.ndarray, ecm: np.ndarray) -> np.ndarray:
    """(N, 9) rows ``[psm1(k), psm2(k), ecm(k-1)]`` with ``ecm(-1) = ecm(0)``."""
    prev = np.concatenate([ecm[:1], ecm[:-1]], 0)
    return np.concatenate([psm1, psm2, prev], 1)


# ---------------------------------------------------------------- expert (DAgger) labels

# columns of the per-row teacher context: aim direction (3), aim distance from the keyhole,
# re-aim this tick, both tools still, servo pole a = exp(-dt / tau), autocamera episode
CTX_COLS = 8


def _keyhole(ep: CameraEpisode) -> np.ndarray:
    from surgkit.core.geometry import KEYHOLE_M
    from surgkit.data.format import decode_json_value

    return np.asarray(decode_json_value(ep.attrs.get("keyhole_m", list(KEYHOLE_M))), float)


def expert_context(ep: CameraEpisode) -> np.ndarray:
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
    keyhole = _keyhole(ep)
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


@functools.lru_cache(maxsize=1)
def _teacher_rule() -> tuple[float, float, float, float, tuple[float, float], tuple[float, float]]:
    """The default autocamera's constants: fx / width, zoom step, inner and outer zones,
    insertion range and camera-to-aim distance range."""
    from surgkit.systems.camera.policies.autocamera import AutoCamera

    t = AutoCamera()
    return t._fxw, t.zoom_step_m, t.inner, t.outer, (t.ins_lo, t.ins_hi), (t.d_lo, t.d_hi)


def _implied_command(e1: np.ndarray, e2: np.ndarray, a: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Invert the servo lag ``e(k) = a e(k-1) + (1 - a) c(k)``: the command ``c(k-1)`` that the
    ECM history ``e1 = e(k-1)``, ``e2 = e(k-2)`` implies, as (insertion (..., 1), unit direction (..., 3))."""
    g = (e1 - a * e2) / (1.0 - a) - K
    ins = np.linalg.norm(g, axis=-1, keepdims=True)
    return ins, g / np.maximum(ins, 1e-12)


def _teacher_insertion(ins: np.ndarray, d: np.ndarray, K: np.ndarray, p1: np.ndarray, p2: np.ndarray,
                       still: np.ndarray, L: np.ndarray) -> np.ndarray:
    """The autocamera's zoom rule and clamps (:meth:`AutoCamera.tick`), vectorised.

    ``ins`` (..., 1) insertion before the tick, ``d`` (..., 3) unit camera direction after
    any re-aim, tools ``p1``, ``p2`` (..., 3), ``still`` (..., 1) bool, ``L`` (..., 1) the aim
    point's distance from the keyhole. Returns the insertion after the tick (..., 1).
    """
    fxw, step, inner, outer, (ins_lo, ins_hi), (d_lo, d_hi) = _teacher_rule()
    cam = K + ins * d
    r = np.zeros(ins.shape)
    for p in (p1, p2):  # radial fraction of the farther tool (radial_fraction_fast)
        v = p - cam
        z = np.sum(v * d, -1, keepdims=True)
        lat = np.linalg.norm(v - z * d, axis=-1, keepdims=True)
        r = np.maximum(r, np.where(z > 1e-6, fxw * lat / np.maximum(z, 1e-6), np.inf))
    ins = ins + step * ((still & (r < inner)).astype(float) - (still & (r > outer)).astype(float))
    lo = np.maximum(ins_lo, L - d_hi)
    hi = np.minimum(ins_hi, L - d_lo)
    bad = lo > hi  # aim point out of reach: the ECM's own range wins
    return np.minimum(np.maximum(ins, np.where(bad, ins_lo, lo)), np.where(bad, ins_hi, hi))


# --expert-weights zoom: an ECM history whose insertion moved more than this in a tick is zooming
# (the teacher's zoom is 1 mm per tick; a free run's hedged creep is ~0.1)
ZOOM_HISTORY_M = 0.05e-3


def expert_labels(x: np.ndarray, ctx: np.ndarray, keyhole_m: np.ndarray | None = None,
                  with_active: bool | str = False):
    """What the autocamera would make the recorded ECM do next, from the ECM history in ``x``.

    ``x`` (B, S, 9) rows ``[psm1(k), psm2(k), ecm(k-1)]`` whose ECM column may be a
    model's own output; ``ctx`` (B, S, 8) from :func:`expert_context`. Returns the
    label for ``ecm(k)`` at every row (B, S, 3), in metres:

    1. the command the history implies, by inverting the servo lag
       ``e(k) = a e(k-1) + (1 - a) c(k)``: ``c(k-1) = (e(k-1) - a e(k-2)) / (1 - a)``;
    2. its direction is kept, unless the teacher re-aims at k (then: the tools' midpoint);
    3. the zoom rule on that camera (both tools still; in below ``inner``, out beyond
       ``outer``, 1 mm per tick) and the clamps, as in :class:`AutoCamera.tick`;
    4. back through the servo: ``a e(k-1) + (1 - a) c(k)``.

    On the teacher's own noise-free history this reproduces the recording exactly (tested);
    from any other history it says how the teacher would carry on from there, which is a
    label the model can read from its inputs (unlike the gap to a run it cannot see).
    With ``with_active`` it returns ``(labels, active)``, ``active`` being :func:`expert_active`
    from the same teacher step (computed once). With ``with_active="zoom"`` the mask is the zoom
    decisions instead: the rows where the teacher zooms from this camera, and the rows whose ECM
    history itself zooms (insertion changing by more than ZOOM_HISTORY_M in the last tick), where
    the label says whether a zoom the model has started should go on.
    """
    from surgkit.core.geometry import KEYHOLE_M
    from surgkit.systems.camera.synth import ACTIVE_STEP_M

    K = np.asarray(KEYHOLE_M if keyhole_m is None else keyhole_m, float)
    e1 = x[..., 6:9]
    e2 = np.concatenate([e1[:, :1], e1[:, :-1]], 1)
    a = ctx[..., 6:7]
    cins, cdir = _implied_command(e1, e2, a, K)
    d = np.where(ctx[..., 4:5] > 0.5, ctx[..., 0:3], cdir)
    ins = _teacher_insertion(cins, d, K, x[..., 0:3], x[..., 3:6], ctx[..., 5:6] > 0.5, ctx[..., 3:4])
    lab = a * e1 + (1.0 - a) * (K + ins * d)
    if not with_active:
        return lab
    zooms = np.abs(ins - cins)[..., 0] > 1e-6
    if with_active == "zoom":
        hist = np.abs(np.linalg.norm(e1 - K, axis=-1) - np.linalg.norm(e2 - K, axis=-1)) > ZOOM_HISTORY_M
        return lab, zooms | hist
    # active: the command (keyhole + insertion * direction) moves > 0.3 mm in the tick, or it zooms
    move = np.linalg.norm(ins * d - cins * cdir, axis=-1)
    return lab, (move > ACTIVE_STEP_M) | zooms


def expert_active(x: np.ndarray, ctx: np.ndarray, keyhole_m: np.ndarray | None = None) -> np.ndarray:
    """(B, S) bool: rows where the autocamera, carrying on from the ECM history in ``x`` (as in
    :func:`expert_labels`), would be *active*: its command moves more than 0.3 mm in the tick,
    or it zooms. This is :func:`surgkit.systems.camera.synth.active_frames` judged at the model's own
    camera rather than at the recording's (``--expert-weights label``): a DAgger row where the
    teacher would zoom out from the model's pose is the one that matters, however idle the
    recording was at that tick. On the teacher's own noise-free history it equals the
    recording's active frames from the second tick on (tested).
    """
    return expert_labels(x, ctx, keyhole_m, with_active=True)[1]


def expert_run(e1: np.ndarray, e2: np.ndarray, tools: np.ndarray, ctx: np.ndarray,
               keyhole_m: np.ndarray | None = None, commands: bool = False):
    """The autocamera's own closed-loop run for ``H`` ticks from a given ECM history.

    ``e1``, ``e2`` (B, 3): the recorded (or a model's) ECM tip at the two ticks before the
    run; ``tools`` (B, H, 6) the tool tips and ``ctx`` (B, H, 8) the teacher context of the
    run's ticks. Returns the ECM tips the teacher would produce (B, H, 3): the command
    inferred from the history (as in :func:`expert_labels`), then each tick the re-aim,
    zoom rule, clamps and servo lag of :class:`AutoCamera` and :func:`ecm_response`. Its
    first tick equals :func:`expert_labels`; from the teacher's own noise-free history
    the whole run reproduces the recording (tested). With ``commands`` also returns the
    commanded tips (B, H, 3) and insertions (B, H).
    """
    from surgkit.core.geometry import KEYHOLE_M

    K = np.asarray(KEYHOLE_M if keyhole_m is None else keyhole_m, float)
    a = ctx[:, 0, 6:7]
    ins, d = _implied_command(e1, e2, a, K)
    e = e1
    out = np.empty(tools.shape[:2] + (3,))
    cmd, cins = np.empty_like(out), np.empty(tools.shape[:2])
    for h in range(tools.shape[1]):
        c = ctx[:, h]
        d = np.where(c[:, 4:5] > 0.5, c[:, 0:3], d)
        ins = _teacher_insertion(ins, d, K, tools[:, h, 0:3], tools[:, h, 3:6], c[:, 5:6] > 0.5, c[:, 3:4])
        cmd[:, h] = K + ins * d
        cins[:, h] = ins[:, 0]
        e = a * e + (1.0 - a) * cmd[:, h]
        out[:, h] = e
    return (out, cmd, cins) if commands else out


def decision_frames(insertion: np.ndarray) -> np.ndarray:
    """True at ticks where the commanded zoom changes: a zoom (a commanded insertion step of
    more than half the autocamera's 1 mm) starts, stops or reverses.

    These are the frames where a net that copies its own ECM history is wrong: the history
    does not show a zoom that starts now, and still shows one that has just stopped.
    """
    step = np.zeros(len(insertion))
    step[1:] = np.diff(insertion)
    zdir = np.where(np.abs(step) > 0.5e-3, np.sign(step), 0.0)
    out = np.zeros(len(insertion), bool)
    out[1:] = zdir[1:] != zdir[:-1]
    return out


def frame_weights(cmd: np.ndarray, insertion: np.ndarray, active_weight: float = 1.0,
                  decision_weight: float = 1.0) -> np.ndarray:
    """Loss weights (N,) of a teacher run: ``active_weight`` on active frames
    (:func:`surgkit.systems.camera.synth.active_frames`), else 1; with ``decision_weight`` other than 1,
    that weight on :func:`decision_frames` instead."""
    from surgkit.systems.camera.synth import active_frames

    w = np.where(active_frames(cmd, insertion) > 0, active_weight, 1.0)
    return w if decision_weight == 1.0 else np.where(decision_frames(insertion), decision_weight, w)


def teacher_restarts(x: np.ndarray, y: np.ndarray, w: np.ndarray, ctx: np.ndarray, keyhole_m: np.ndarray,
                     rng: np.random.Generator, p: float, max_mm: float, active_weight: float = 1.0,
                     noise_m: float = 2e-5, decision_weight: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Replace a fraction ``p`` of autocamera segments by the teacher's own run on the same tool
    motion from a camera moved along the scope by a uniform offset in ``[-max_mm, max_mm]``.

    The zoom rule has hysteresis (nothing moves between the inner and outer zones), so the
    recorded runs show each tool motion at one depth only, and a net that ends a zoom a few
    mm early never sees how the teacher behaves from there. A restarted run is real teacher
    data (:func:`expert_run` reproduces the recording from the recorded history) from a
    depth the recording never visited: its zooms start and stop elsewhere, and it shows the
    teacher converging back. ``x`` (B, S, 9) rows, ``y`` (B, S, 3) the ECM at each row,
    ``w`` (B, S) frame weights, ``ctx`` (B, S, 8). The restarted ECM carries white encoder
    noise of ``noise_m`` (the synth recording's 0.02 mm); its active frames
    (:func:`surgkit.systems.camera.synth.active_frames`) get ``active_weight``, its zoom changes
    ``decision_weight`` (:func:`frame_weights`).
    Returns new ``x``, ``y``, ``w`` and the indices of the restarted segments.
    """
    pick = np.flatnonzero((ctx[:, 0, 7] > 0.5) & (rng.random(len(x)) < p))
    if len(pick) == 0 or x.shape[1] < 3:
        return x, y, w, pick
    K = np.asarray(keyhole_m, float)
    delta = rng.uniform(-max_mm, max_mm, (len(pick), 1)) * 1e-3

    def along(e):  # move a tip along its own scope line (keyhole -> tip)
        u = e - K
        return e + delta * u / np.linalg.norm(u, axis=1, keepdims=True)

    e2, e1 = along(x[pick, 0, 6:9]), along(y[pick, 0])
    run, cmd, ins = expert_run(e1, e2, x[pick, 1:, 0:6], ctx[pick, 1:], K, commands=True)
    ecm = np.concatenate([e1[:, None], run], 1)
    ecm = ecm + rng.normal(0.0, noise_m, ecm.shape)
    x, y, w = x.copy(), y.copy(), w.copy()
    y[pick] = ecm
    x[pick, 0, 6:9] = e2
    x[pick, 1:, 6:9] = ecm[:, :-1]
    for j, i in enumerate(pick):
        w[i, 0] = 1.0
        w[i, 1:] = frame_weights(cmd[j], ins[j], active_weight, decision_weight)
    return x, y, w, pick


LOSSES = ("mse", "euclid")
EUCLID_SMOOTH = 1e-2  # output units (0.01 mm): rounds the distance's kink at zero so its gradient is defined


def frame_loss(err, kind: str = "mse", weight=None):
    """Training loss of errors ``err`` (..., 3) in output units, optionally frame-weighted (...,).

    ``mse``: the mean squared coordinate error (the paper's); ``euclid``: the mean distance
    per frame, smoothed within :data:`EUCLID_SMOOTH` of zero.
    """
    import torch

    if kind == "mse":
        per = torch.mean(err ** 2, -1)
    else:
        per = torch.sqrt(torch.sum(err ** 2, -1) + EUCLID_SMOOTH ** 2) - EUCLID_SMOOTH
    if weight is None:
        return torch.mean(per)
    return torch.sum(weight * per) / torch.sum(weight)


# --loss-frame tools: the most a lateral error is magnified (a camera 10 mm in, tools 150 mm out: 15x)
TOOLS_LEVER_MAX = 10.0


def tools_frame_err(err, ecm_m, tools_m, keyhole_m: np.ndarray, cap: float = TOOLS_LEVER_MAX):
    """``--loss-frame tools``: an ECM tip error (..., 3) re-expressed as the error the zone test
    sees, where the tools are. The part along the scope (zoom) is kept; the lateral part turns
    the camera axis by lateral / insertion, which moves the view at the tools' depth by
    lateral x L / insertion (L: keyhole to the tools' midpoint), so it is scaled by L / insertion,
    within [1, ``cap``]. At 20 mm insertion with the tools 150 mm from the keyhole, a 0.3 mm tip
    error is a 2 mm shift of the image centre: enough to move a tool across the inner zone's edge
    (the autocamera zooms on that edge), yet a loss in tip millimetres barely sees it.
    ``ecm_m`` (..., 3) the camera tip the error is judged at, ``tools_m`` (..., 6), torch tensors."""
    import torch

    K = torch.as_tensor(np.asarray(keyhole_m, np.float32), dtype=err.dtype)
    v = ecm_m - K
    ins = torch.linalg.norm(v, dim=-1, keepdim=True).clamp_min(1e-6)
    u = v / ins
    mid = 0.5 * (tools_m[..., 0:3] + tools_m[..., 3:6])
    lever = (torch.linalg.norm(mid - K, dim=-1, keepdim=True) / ins).clamp(1.0, cap)
    ax = (err * u).sum(-1, keepdim=True) * u
    return ax + lever * (err - ax)


def loss_sum(err_m, kind: str = "mse") -> tuple[float, int]:
    """(sum, count) of the reported loss of errors in metres (..., 3): squared coordinates
    (m^2, per coordinate) for ``mse``, distances (m, per frame) for ``euclid``."""
    e = np.asarray(err_m.detach().double() if hasattr(err_m, "detach") else err_m, float)
    if kind == "mse":
        return float(np.sum(e ** 2)), e.size
    return float(np.sum(np.linalg.norm(e, axis=-1))), e.size // 3


def free_run_chunks(model, opt, x: np.ndarray, ctx: np.ndarray, start: int, chunk: int,
                    keyhole: np.ndarray, target: np.ndarray | None = None, leash_m: float = 0.0,
                    weight: float = 1.0, train: bool = True, noise_m: float = 0.0,
                    rng: np.random.Generator | None = None, loss_kind: str = "mse",
                    state0: tuple | None = None, loss_frame: str = "tip") -> tuple[float, int]:
    """Closed-loop training on one batch of segments (``--rollout-label expert-run``).

    Rows before ``start`` warm the state up on the recorded history. From there the
    model runs free, its own output becoming its ECM history, with gradients flowing
    through that feedback within each ``chunk`` of rows. Each chunk's target is the
    autocamera's own run (:func:`expert_run`) from the state the model is in at the
    chunk's start, so the loss sees how a small per-tick bias integrates over the
    chunk (a one-step loss barely does: a 0.05 mm/tick creep is a 2 cm drift in 4 s)
    and never asks the net to close a gap to a run it cannot see. The state and the
    history are detached between chunks (optionally leashed to ``target``).
    With ``noise_m`` the history the model reads carries white noise of that std per axis
    (the recording's encoder noise), while its state and the targets stay clean: the
    closed-loop inputs then look like the recorded ones the teacher-forced batches use.
    Returns the loss's (sum, count) (:func:`loss_sum`); with ``train=False`` nothing is updated.
    """
    import torch

    if noise_m > 0 and rng is None:
        raise ValueError("free_run_chunks: noise_m needs an rng (runs must be seeded)")

    scale = model.cfg.out_scale_m
    xt = torch.from_numpy(x.astype(np.float32))
    with torch.no_grad():
        _, st = model.forward_seq_raw(xt[:, :start - 1], state0)
    # row k0 = start - 1 is fed the recorded ecm(k0 - 1); from its output on, the model's
    # outputs are its history. e_in, e_in2: the ECM fed to the chunk's first row and the one before.
    k0 = start - 1
    e_in, e_in2 = x[:, k0, 6:9].copy(), x[:, k0 - 1, 6:9].copy()
    tot, cnt = 0.0, 0
    S = x.shape[1]
    was = model.training
    model.train(train)
    for c0 in range(k0, S, chunk):
        c1 = min(S, c0 + chunk)
        tgt = expert_run(e_in, e_in2, x[:, c0:c1, 0:6], ctx[:, c0:c1], keyhole)
        tools = torch.from_numpy(x[:, c0:c1, 0:6].astype(np.float32))
        e = torch.from_numpy(e_in.astype(np.float32))
        st = tuple(h.detach() for h in st)
        nz = None if noise_m <= 0 else torch.from_numpy(
            rng.normal(0.0, noise_m, (len(x), c1 - c0, 3)).astype(np.float32))
        outs = []
        with torch.set_grad_enabled(train):
            for k in range(c1 - c0):
                fed = e if nz is None else e + nz[:, k]
                row = torch.cat([tools[:, k], fed], -1)[:, None]
                raw, st = model.forward_seq_raw(row, st)
                e = e + raw[:, 0] * scale
                outs.append(e)
            pred = torch.stack(outs, 1)
            tgt_t = torch.from_numpy(tgt.astype(np.float32))
            err = (pred - tgt_t) / scale
            loss = frame_loss(err if loss_frame == "tip" else tools_frame_err(err, tgt_t, tools, keyhole), loss_kind)
            if train:
                opt.zero_grad(set_to_none=True)
                (weight * loss).backward()
                opt.step()
        t_, c_ = loss_sum(err.detach() * scale, loss_kind)
        tot += t_
        cnt += c_
        p = pred.detach().double().numpy()
        e_in2 = p[:, -2] if c1 - c0 >= 2 else e_in
        e_in = p[:, -1]
        if target is not None and leash_m > 0:
            dev = e_in - target[:, c1 - 1]
            n = np.linalg.norm(dev, axis=1, keepdims=True)
            f = np.minimum(1.0, leash_m / np.maximum(n, 1e-12))
            if np.any(f < 1.0):
                e_in, e_in2 = target[:, c1 - 1] + dev * f, target[:, c1 - 2] + (e_in2 - target[:, c1 - 2]) * f
                zl = st[2].clone()  # the camera features' "previous row" must see the leashed history too
                zl[:, :, 6:9] = torch.from_numpy(e_in2.astype(np.float32))[:, None]
                st = (st[0], st[1], zl)
    model.train(was)
    return tot, cnt


def anchor_track(tools: np.ndarray) -> np.ndarray:
    """(N, 6) tool rows -> (N, 6) the ``camera_anchor`` frame's anchors *before* each row
    (:func:`surgkit.systems.camera.models.gru.anchor_cue`'s recurrence from the first row, on plain floats)."""
    from surgkit.systems.camera.models.gru import ANCHOR_M

    out = np.empty_like(tools, dtype=np.float64)
    a = [float(v) for v in tools[0]]
    lim = ANCHOR_M * ANCHOR_M
    for k, row in enumerate(tools.tolist()):
        out[k] = a
        if (row[0] - a[0]) ** 2 + (row[1] - a[1]) ** 2 + (row[2] - a[2]) ** 2 > lim:
            a[0:3] = row[0:3]
        if (row[3] - a[3]) ** 2 + (row[4] - a[4]) ** 2 + (row[5] - a[5]) ** 2 > lim:
            a[3:6] = row[3:6]
    return out


class GRUData:
    """All rows of a split, each episode padded at its start by ``pad`` copies of its first row.

    With ``expert`` the autocamera episodes also carry :func:`expert_context` per row
    (``self.ctx``) and :attr:`ep_auto` marks them.
    """

    def __init__(self, episodes: Sequence[CameraEpisode], pad: int, active_weight: float = 1.0,
                 expert: bool = False, decision_weight: float = 1.0):
        rows, tgt, ends, starts, lens, wts, ctxs, auto = [], [], [], [], [], [], [], []
        off = 0
        for ep in episodes:
            if expert:
                is_auto = ep.operator == "autocamera"
                c = expert_context(ep) if is_auto else np.zeros((ep.n, CTX_COLS))
                ctxs.append(np.concatenate([np.repeat(c[:1], pad, 0), c], 0))
                auto.append(is_auto)
            r = gru_rows(ep.psm1, ep.psm2, ep.ecm)
            r = np.concatenate([np.repeat(r[:1], pad, 0), r], 0)
            y = np.concatenate([np.repeat(ep.ecm[:1], pad, 0), ep.ecm], 0)
            act = np.asarray(ep.streams.get("teacher_active", np.zeros(ep.n))).reshape(-1) > 0
            w = np.where(act, active_weight, 1.0)
            if decision_weight != 1.0 and "ecm_cmd_m" in ep.streams:
                ins = np.linalg.norm(np.asarray(ep.streams["ecm_cmd_m"], float) - _keyhole(ep), axis=1)
                w = np.where(decision_frames(ins), decision_weight, w)
            wts.append(np.concatenate([np.ones(pad), w]))
            rows.append(r)
            tgt.append(y)
            ends.append(off + pad + np.arange(ep.n))  # padded index of every real frame
            starts.append(off)
            lens.append(len(r))
            off += len(r)
        self.rows = np.concatenate(rows).astype(np.float64)
        self.target = np.concatenate(tgt).astype(np.float64)
        self.weight = np.concatenate(wts).astype(np.float32)
        self.ends = np.concatenate(ends)
        self.ep_start, self.ep_len = np.array(starts), np.array(lens)
        self.ctx = np.concatenate(ctxs) if expert else None
        self.ep_auto = np.array(auto, bool) if expert else np.zeros(len(starts), bool)

    def sample_starts(self, rng: np.random.Generator, n: int, seg_len: int, only_auto: bool = False,
                      start_p: float = 0.0) -> np.ndarray:
        """``n`` segment start indices, uniform over every start whose segment fits in its episode
        (with ``only_auto``: in the autocamera episodes only). With ``start_p`` each start is, with
        that probability, moved to the first padded row of an episode drawn uniformly from the
        eligible ones (:attr:`TrainConfig.start_p`); ``start_p = 0`` draws exactly as before."""
        room = np.maximum(self.ep_len - seg_len + 1, 0)
        if only_auto:
            room = np.where(self.ep_auto, room, 0)
        cum = np.cumsum(room)
        k = rng.integers(0, cum[-1], n)
        e = np.searchsorted(cum, k, side="right")
        out = self.ep_start[e] + k - (cum[e] - room[e])
        if start_p > 0:
            pick = rng.random(n) < start_p
            ok = np.flatnonzero(room > 0)
            out[pick] = self.ep_start[ok[rng.integers(0, len(ok), int(pick.sum()))]]
        return out

    def segments(self, starts: np.ndarray, seg_len: int) -> tuple[np.ndarray, np.ndarray]:
        idx = starts[:, None] + np.arange(seg_len)[None, :]
        return self.rows[idx], self.target[idx]

    def start_state(self, model, starts: np.ndarray):
        """The state a segment from ``starts`` should begin in, for input frames whose features
        carry a long memory of the tools (``camera_anchor``: each tool's rest anchor, which can
        stay put for the whole of a pause); None (a cold start, as before) for the others.

        A segment fed from its own first row would put the anchors there, up to 1 mm from where
        the teacher's are, and its stillness resets would then fall at other ticks than the
        teacher's for as long as the tools rest; the streaming policy, started at the episode's
        first tick, sees the true ones. The anchors are those of the whole episode up to the row
        before the start (:func:`anchor_track`); the previous-row slot is the start row itself,
        so the ECM's first step still reads zero as in a cold start."""
        if getattr(model.cfg, "input_frame", None) != "camera_anchor":
            return None
        import torch

        if getattr(self, "_anchor", None) is None:
            self._anchor = np.concatenate([anchor_track(self.rows[s0:s0 + n, :6])
                                           for s0, n in zip(self.ep_start, self.ep_len)])
        zl = np.concatenate([self.rows[starts], self._anchor[starts]], -1)[:, None]
        return (None, None, torch.from_numpy(zl.astype(np.float32)))

    def seg_ctx(self, starts: np.ndarray, seg_len: int) -> np.ndarray:
        return self.ctx[starts[:, None] + np.arange(seg_len)[None, :]]


def teacher_warps(data: "GRUData", starts: np.ndarray, seg: int, keyhole_m: np.ndarray, rng: np.random.Generator,
                  factor: int = 2, active_weight: float = 1.0, noise_m: float = 2e-5,
                  rate_hz: float = 100.0, decision_weight: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Segments (``seg`` rows) of autocamera episodes whose tool motion plays ``factor`` times
    faster (every ``factor``-th row of ``factor * seg`` recorded rows from ``starts``), with
    the camera the autocamera itself drives on that faster motion.

    The synthetic tools move well under 0.1 m/s, real recordings faster (the dVRK bag's PSM2
    at a median 73 mm/s); a net that has only seen slow tools lags fast ones. The teacher is
    re-run (:func:`teacher_trace`) from the recorded camera at the segment's start, through
    the episode's servo lag, with white encoder noise of ``noise_m`` on the ECM; its active
    frames get ``active_weight``, its zoom changes ``decision_weight`` (:func:`frame_weights`).
    Returns rows (B, S, 9), ECM (B, S, 3) and weights (B, S).
    """
    from surgkit.systems.camera.policies.autocamera import AutoCamera, teacher_trace

    idx = starts[:, None] + factor * np.arange(seg)[None, :]
    tools = data.rows[idx, :6]
    a = data.ctx[starts, 6]
    b = len(starts)
    x = np.empty((b, seg, 9))
    y = np.empty((b, seg, 3))
    w = np.ones((b, seg))
    teacher = AutoCamera(rate_hz=rate_hz, keyhole_m=np.asarray(keyhole_m, float))
    for j in range(b):
        e0 = data.target[starts[j]]
        tr = teacher_trace(teacher, tools[j, :, 0:3], tools[j, :, 3:6], e0)
        e = e0
        y[j, 0] = e0
        for k in range(1, seg):
            e = a[j] * e + (1.0 - a[j]) * tr["cmd"][k]
            y[j, k] = e
        w[j, 1:] = frame_weights(tr["cmd"], tr["insertion"], active_weight, decision_weight)[1:]
        x[j, 0, 6:9] = data.rows[starts[j], 6:9]
    y = y + rng.normal(0.0, noise_m, y.shape)
    x[..., :6] = tools
    x[:, 1:, 6:9] = y[:, :-1]
    return x, y, w


# ---------------------------------------------------------------- training

def _rows_of(state: tuple | None, sl) -> tuple | None:
    """The rows ``sl`` of a start state (:meth:`GRUData.start_state`), or None for a cold start."""
    return None if state is None else (None, None, state[2][sl])


def _batches(n: int, bs: int):
    for i in range(0, n, bs):
        yield slice(i, min(n, i + bs))


def _perturb_ecm(x: np.ndarray, rng: np.random.Generator, cfg: TrainConfig,
                 rate_hz: float = 100.0) -> tuple[np.ndarray, np.ndarray]:
    """Perturb the ECM columns of a fraction of the segments: a slow OU offset plus white jitter (mm -> m).

    Returns the perturbed rows and the jitter alone. The training target keeps the
    slow offset (a camera that has drifted should carry on from where it is, as
    the teacher would: its zoom has no other memory) but not the jitter (which
    the net should smooth away rather than echo).
    """
    jitter = np.zeros(x.shape[:2] + (3,))
    if cfg.ecm_noise_p <= 0:
        return x, jitter
    b, s, _ = x.shape
    pick = np.flatnonzero(rng.random(b) < cfg.ecm_noise_p)
    rho = math.exp(-1.0 / rate_hz)  # ~1 s correlation time
    eps = rng.normal(0.0, 1.0, (len(pick), s, 3))
    w = np.empty_like(eps)
    w[:, 0] = eps[:, 0]
    q = math.sqrt(1.0 - rho * rho)
    for k in range(1, s):
        w[:, k] = rho * w[:, k - 1] + q * eps[:, k]
    jitter[pick] = 1e-3 * rng.normal(0.0, cfg.ecm_noise_jitter_mm, w.shape)
    x = x.copy()
    x[pick, :, 6:9] += 1e-3 * cfg.ecm_noise_mm * w + jitter[pick]
    return x, jitter


KICK_TICKS = (3, 15)  # length of one zoom kick (ticks)
KICK_SPEED_MM = (0.2, 1.0)  # its speed along the scope (mm per tick; the teacher zooms at 1)


def zoom_kicks(rng: np.random.Generator, b: int, s: int, start: int, mean_kicks: float) -> np.ndarray:
    """(B, S) axial speeds (m per tick) of spurious zooms to inject into free runs (DART-style).

    Each segment gets a Poisson(``mean_kicks``) number of kicks at uniform rows from ``start``,
    each :data:`KICK_TICKS` long at a signed speed from :data:`KICK_SPEED_MM`.
    """
    out = np.zeros((b, s))
    for i in range(b):
        for _ in range(rng.poisson(mean_kicks)):
            k0 = int(rng.integers(start, s))
            n = int(rng.integers(KICK_TICKS[0], KICK_TICKS[1] + 1))
            out[i, k0:k0 + n] = rng.choice((-1.0, 1.0)) * rng.uniform(*KICK_SPEED_MM) * 1e-3
    return out


def self_rollout(model, x: np.ndarray, start: int, target: np.ndarray | None = None,
                 leash_m: float = 0.005, kicks: np.ndarray | None = None,
                 keyhole_m: np.ndarray | None = None, state0: tuple | None = None) -> np.ndarray:
    """Rows (B, S, 9) whose ECM column from row ``start`` on is the model's own previous output.

    Rows before ``start`` keep the recorded history (they warm the state up); from
    there the model runs free, as in a live loop, and its outputs become its ECM history.
    With ``target`` (the recorded ECM, (B, S, 3)) the free run is kept within
    ``leash_m`` of it, so an early, poor model visits states near the teacher's
    rather than diverging into ones no label can repair.
    With ``kicks`` (B, S) (:func:`zoom_kicks`) the free run is pushed along the scope
    (keyhole -> tip) by that many metres per tick: a camera that has started a zoom it should
    not have, from which the expert's labels teach it to stop.
    """
    import torch

    x = x.copy()
    was = model.training
    model.eval()
    with torch.no_grad():
        xt = torch.from_numpy(x.astype(np.float32))
        raw, st = model.forward_seq_raw(xt[:, :start], state0)
        prev = x[:, start - 1, 6:9] + raw[:, -1].double().numpy() * model.cfg.out_scale_m
        if kicks is not None:
            from surgkit.core.geometry import KEYHOLE_M

            K = np.asarray(KEYHOLE_M if keyhole_m is None else keyhole_m, float)
        for k in range(start, x.shape[1]):
            if kicks is not None and np.any(kicks[:, k]):
                u = prev - K
                prev = prev + kicks[:, k, None] * u / np.linalg.norm(u, axis=1, keepdims=True)
            x[:, k, 6:9] = prev
            xt[:, k, 6:9] = torch.from_numpy(prev.astype(np.float32))
            raw, st = model.forward_seq_raw(xt[:, k:k + 1], st)
            prev = prev + raw[:, 0].double().numpy() * model.cfg.out_scale_m
            if target is not None:
                dev = prev - target[:, k]
                n = np.linalg.norm(dev, axis=1, keepdims=True)
                prev = target[:, k] + dev * np.minimum(1.0, leash_m / np.maximum(n, 1e-12))
    model.train(was)
    return x


def free_rollout_mm(model, episodes: Sequence[CameraEpisode]) -> tuple[float, int]:
    """The ``rollout`` score of :func:`surgkit.systems.camera.eval.evaluate`, batched: every episode run
    free from its first tick (the streaming policy's cold start, primed with ``window`` copies of
    the first row), its own output becoming its ECM history, the insertion clamped as the ECM's
    joint limit would; returns (mean distance to the recorded ECM in mm, frames scored).

    Episodes of equal length run as one batch, so a validation set of 36 one-minute episodes
    costs one 6,000-step loop rather than 36 (the per-tick policy is exact but serial)."""
    import torch

    from surgkit.core.geometry import ECM_INSERTION_RANGE_M, KEYHOLE_M

    if not episodes:
        return math.nan, 0
    K = torch.tensor(np.asarray(KEYHOLE_M, np.float32))
    ins_hi = float(ECM_INSERTION_RANGE_M[1])
    scale = model.cfg.out_scale_m
    w = model.cfg.window
    was = model.training
    model.eval()
    tot, cnt = 0.0, 0
    by_len: dict[int, list[CameraEpisode]] = {}
    for ep in episodes:
        by_len.setdefault(ep.n, []).append(ep)
    try:
        with torch.inference_mode():
            for n, eps in by_len.items():
                tools = torch.from_numpy(np.stack([np.concatenate([e.psm1, e.psm2], 1) for e in eps]).astype(np.float32))
                true = np.stack([e.ecm for e in eps])
                e = torch.from_numpy(true[:, 0].astype(np.float32))
                out = np.empty((len(eps), n, 3))
                st = None
                for t in range(n):
                    row = torch.cat([tools[:, t], e], -1)[:, None]
                    raw, st = model.forward_seq_raw(row.expand(-1, w, -1) if st is None else row, st)
                    e = e + raw[:, -1] * scale if model.cfg.residual else raw[:, -1] * scale
                    v = e - K
                    ins = torch.linalg.norm(v, dim=1, keepdim=True)
                    e = torch.where(ins > ins_hi, K + v * (ins_hi / ins), e)
                    out[:, t] = e.double().numpy()
                d = 1000.0 * np.linalg.norm(out - true, axis=-1)
                tot += float(d.sum())
                cnt += int(d.size)
    finally:
        model.train(was)
    return tot / cnt, cnt


def epoch_lr(cfg: TrainConfig, epoch: int) -> float:
    """Learning rate of ``epoch`` (1-based): constant, or geometric from lr to lr_final over cfg.epochs."""
    if cfg.lr_final <= 0 or cfg.epochs <= 1:
        return cfg.lr
    f = min(1.0, (epoch - 1) / (cfg.epochs - 1))
    return float(cfg.lr * (cfg.lr_final / cfg.lr) ** f)


def _expert_step(xr: np.ndarray, target: np.ndarray, ctx: np.ndarray, start: int, keyhole: np.ndarray,
                 with_active: bool | str = False):
    """Residual labels (m) for a rolled-out segment: the recorded ECM for the warm-up rows
    (before ``start``, still teacher-forced), :func:`expert_labels` from there on. With
    ``with_active`` also the (B, S) :func:`expert_active` mask of the same teacher step."""
    lab, act = (expert_labels(xr, ctx, keyhole, with_active=with_active) if with_active
                else (expert_labels(xr, ctx, keyhole), None))
    lab[:, :start] = target[:, :start]
    return (lab - xr[..., 6:9], act) if with_active else lab - xr[..., 6:9]


LOSS_UNITS = {"mse": "m2", "euclid": "m"}


def _loss_mm(value: float, kind: str) -> float:
    """A validation loss in mm: the rms distance for ``mse`` (3 coordinates), the mean for ``euclid``."""
    return 1000 * math.sqrt(value * 3) if kind == "mse" else 1000 * value


def best_scores(history: list[dict], best_epoch: int, best: float, select: str) -> dict:
    """The kept epoch's validation loss (and, with ``--select rollout``, its free-run score)."""
    if select == "loss":
        return {"best_valid_loss": best}
    h = next((h for h in history if h["epoch"] == best_epoch), {})
    return {"best_valid_loss": h.get("valid_loss"), "best_valid_rollout_mm": best}


def _curves(out: Path, history: list[dict], model_name: str, loss: str = "mse") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from surgkit.core.fileio import write_text_atomic, atomic_path

    keys = ["epoch", "lr", "train_loss", "valid_loss", "valid_mm", "windows_per_s", "seconds"]
    if any("valid_rollout_mm" in h for h in history):
        keys.insert(5, "valid_rollout_mm")
    lines = [",".join(keys)] + [",".join(f"{h[k]:.6g}" if isinstance(h.get(k), float) else str(h.get(k, "")) for k in keys)
                                for h in history]
    write_text_atomic(out / "loss.csv", "\n".join(lines) + "\n")
    fig, ax = plt.subplots(figsize=(6, 4))
    ep = [h["epoch"] for h in history]
    ax.plot(ep, [h.get("train_loss", h.get("train_mse_m2")) for h in history], color="tab:red", label="train")  # seed 000 Figs. 4/8
    ax.plot(ep, [h.get("valid_loss", h.get("valid_mse_m2")) for h in history], color="tab:blue", label="validation")
    ax.set_yscale("log")
    ax.set_xlabel("epoch")
    ax.set_ylabel("MSE (m$^2$)" if loss == "mse" else "mean distance (m)")
    ax.set_title(f"{model_name}: train and validation loss")
    ax.legend()
    fig.tight_layout()
    with atomic_path(out / "loss.png", force=True) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)


def train(model_name: str, data: str | Path, out: str | Path, *, seed: int = 0, split: str | None = None,
          cfg: TrainConfig | None = None, resume: bool = False, force: bool = False,
          model_config: dict | None = None, log=None, init_from: str | Path | None = None) -> dict:
    """Train ``dense`` or ``gru`` on ``data``; write ``<out>/model.pt`` and loss curves; return a summary."""
    import torch

    from surgkit.core.geometry import KEYHOLE_M
    from surgkit.models import registry
    from surgkit.models import checkpoint as ckpt

    if model_name not in ("dense", "gru"):
        raise SurgkitError(f"unknown camera model {model_name!r}; choose dense or gru", field="model")
    cfg = cfg or TrainConfig()
    out = Path(out)
    model_path = out / "model.pt"
    state = None
    if resume:
        payload = ckpt.load(model_path, expect_model=model_name)
        state = payload.get("train_state")
        if not state:
            raise SurgkitError("checkpoint has no training state to resume", path=model_path, field="train_state")
        cfg = TrainConfig(**{**asdict(TrainConfig(**state["train_config"])),  # only the budgets may change
                             "epochs": cfg.epochs, "max_minutes": cfg.max_minutes})
        seed, split = payload["seed"], payload["split"]
        model_config = payload["config"]
    elif model_path.exists() and not force:
        raise SurgkitError("run directory already has a model.pt; pass --force to overwrite or --resume", path=out)
    torch.set_num_threads(max(1, cfg.threads))
    log = log or (lambda msg: None)
    init = None
    if init_from is not None and not resume:  # fine-tune: start from another run's best weights
        init = ckpt.load(init_from, expect_model=model_name)
        model_config = init["config"]

    torch.manual_seed(seed)
    try:
        mcfg, model = registry.build(model_name, model_config or {})
    except (TypeError, ValueError) as e:
        raise SurgkitError(f"bad model option ({e})", field="model") from None
    train_ids, valid_ids, split_name = resolve_splits(data, model_name, split, seed)
    if resume:
        train_ids, valid_ids = payload["extra"]["train_episodes"], payload["extra"]["valid_episodes"]
    if cfg.loss not in LOSSES:
        raise SurgkitError(f"must be one of {', '.join(LOSSES)}, got {cfg.loss!r}", field="--loss")
    if not 0.0 <= cfg.ema < 1.0:
        raise SurgkitError(f"must be in [0, 1), got {cfg.ema!r}", field="--ema")
    if cfg.rollout_label not in ("gap", "expert", "expert-run"):
        raise SurgkitError(f"must be 'gap', 'expert' or 'expert-run', got {cfg.rollout_label!r}",
                           field="--rollout-label")
    if not (0.0 <= cfg.restart_p <= 1.0 and cfg.restart_mm >= 0.0):
        raise SurgkitError(f"need 0 <= --restart-p <= 1 and --restart-mm >= 0, got {cfg.restart_p!r}, "
                           f"{cfg.restart_mm!r}", field="--restart-p")
    if not 0.0 <= cfg.start_p <= 1.0:
        raise SurgkitError(f"must be in [0, 1], got {cfg.start_p!r}", field="--start-p")
    if not 0.0 <= cfg.warp_p <= 1.0:
        raise SurgkitError(f"must be in [0, 1], got {cfg.warp_p!r}", field="--warp-p")
    if cfg.loss_frame not in ("tip", "tools"):
        raise SurgkitError(f"must be 'tip' or 'tools', got {cfg.loss_frame!r}", field="--loss-frame")
    if cfg.select not in ("loss", "rollout"):
        raise SurgkitError(f"must be 'loss' or 'rollout', got {cfg.select!r}", field="--select")
    if cfg.select == "rollout" and model_name != "gru":
        raise SurgkitError("--select rollout scores a GRU's free run; the dense network has no ECM history",
                           field="--select")
    if cfg.expert_weights not in ("recording", "label", "zoom"):
        raise SurgkitError(f"must be 'recording', 'label' or 'zoom', got {cfg.expert_weights!r}",
                           field="--expert-weights")
    expert = model_name == "gru" and cfg.rollout_label in ("expert", "expert-run") and cfg.rollout_p > 0
    restarts = model_name == "gru" and cfg.restart_p > 0
    warps = model_name == "gru" and cfg.warp_p > 0
    run_mode = expert and cfg.rollout_label == "expert-run"
    need_ctx = expert or restarts or warps  # the teacher's tool-only state, per row
    if cfg.decision_weight <= 0:
        raise SurgkitError(f"must be > 0, got {cfg.decision_weight!r}", field="--decision-weight")
    extras = ((("teacher_active",) if cfg.active_weight != 1.0 or cfg.decision_weight != 1.0 else ())
              + (("ecm_cmd_m",) if need_ctx or cfg.decision_weight != 1.0 else ()))
    tr_eps = load_episodes(data, train_ids, extras=extras)
    va_eps = load_episodes(data, valid_ids, extras=("ecm_cmd_m",) if expert else ())
    if expert and not all(any(e.operator == "autocamera" for e in eps) for eps in (tr_eps, va_eps)):
        raise SurgkitError("--rollout-label expert needs autocamera episodes in both training and validation "
                           "splits", path=data, field="operator")
    if (restarts or warps) and not any(e.operator == "autocamera" for e in tr_eps):
        raise SurgkitError(f"{'--restart-p' if restarts else '--warp-p'} needs autocamera episodes in the training "
                           "split", path=data, field="operator")
    keyhole = _keyhole(tr_eps[0]) if need_ctx else None
    sel_eps = [e for e in va_eps if e.operator == "autocamera"]
    if cfg.select == "rollout":
        if not sel_eps:
            raise SurgkitError("--select rollout needs autocamera episodes in the validation split", path=data,
                               field="operator")
        if cfg.select_episodes > 0:
            sel_eps = sel_eps[:cfg.select_episodes]

    keyhole_loss = keyhole if keyhole is not None else np.asarray(KEYHOLE_M, float)  # --loss-frame tools

    rng = np.random.default_rng(seed)
    norm: dict[str, list[float]] = {}

    if model_name == "dense":
        def frames(eps):
            x = np.concatenate([np.concatenate([e.psm1, e.psm2], 1) for e in eps]).astype(np.float32)
            y = np.concatenate([e.ecm for e in eps]).astype(np.float32)
            return x, y
        xtr, ytr = frames(tr_eps)
        xva, yva = frames(va_eps)
        if cfg.normalize:
            norm = {"in_mean": xtr.mean(0).tolist(), "in_std": (xtr.std(0) + 1e-6).tolist(),
                    "out_mean": ytr.mean(0).tolist(), "out_std": (ytr.std(0) + 1e-6).tolist()}
        n_train_total = len(xtr)
    else:
        pad = mcfg.window - 1
        gtr = GRUData(tr_eps, pad, cfg.active_weight, expert=need_ctx, decision_weight=cfg.decision_weight)
        gva = GRUData(va_eps, pad, expert=expert)
        seg = min(cfg.segment_len, int(gtr.ep_len.min()), int(gva.ep_len.min()))
        if seg < mcfg.window:
            raise SurgkitError(f"episodes are too short for a {mcfg.window}-step window", path=data, field="episodes")
        scored = np.arange(seg) >= mcfg.window - 1  # warm-up rows are not scored
        k_scored = int(scored.sum())
        if cfg.normalize:  # statistics of the features the layers see (after the input frame)
            with torch.no_grad():
                fts = np.concatenate([model.features(torch.from_numpy(gtr.rows[s0:s0 + n][None])).numpy()[0]
                                      for s0, n in zip(gtr.ep_start, gtr.ep_len)])
            norm = {"in_mean": fts.mean(0).tolist(), "in_std": (fts.std(0) + 1e-6).tolist()}
        n_train_total = len(gtr.ends)
    with torch.no_grad():
        for k, v in norm.items():
            getattr(model, k).copy_(torch.tensor(v))
    if init is not None:
        try:
            model.load_state_dict(init["state_dict"])
        except Exception as e:
            raise SurgkitError(f"weights do not fit the model ({e.__class__.__name__})", path=init.get("path"),
                               field="--init-from") from None
        norm = init.get("norm") or {}  # the weights were trained with these statistics: keep them

    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    ema = None
    if cfg.ema > 0:  # Polyak averaging: the average is what is validated and kept
        ema = {k: v.detach().clone() for k, v in model.state_dict().items()}
        live = dict(model.state_dict(keep_vars=True))

        def _ema_update(*_):
            with torch.no_grad():
                for k, v in live.items():
                    if v.dtype.is_floating_point:
                        ema[k].mul_(cfg.ema).add_(v.detach(), alpha=1.0 - cfg.ema)
        opt.register_step_post_hook(_ema_update)
    history: list[dict] = []
    best, best_epoch, bad, epoch0 = math.inf, 0, 0, 0
    best_state = copy.deepcopy(model.state_dict())
    if state is not None:
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        if ema is not None:
            for k, v in state["ema"].items():
                ema[k].copy_(v)
        rng.bit_generator.state = state["np_rng"]
        torch.set_rng_state(state["torch_rng"])
        history, best, best_epoch, bad, epoch0 = (state["history"], state["best"], state["best_epoch"],
                                                  state["bad_epochs"], state["epoch"])
        best_state = state["best_state"]

    # a fixed validation subset, drawn from its own seed so resume and epoch count do not change it
    vrng = np.random.default_rng(seed + 7919)
    if model_name == "dense":
        vsel = np.arange(len(xva))
        if cfg.valid_windows and len(vsel) > cfg.valid_windows:
            vsel = np.sort(vrng.choice(len(vsel), cfg.valid_windows, replace=False))
        xv, yv = torch.from_numpy(xva[vsel]), torch.from_numpy(yva[vsel])
    else:
        n_vseg = max(1, math.ceil((cfg.valid_windows or len(gva.ends)) / k_scored))
        n_vseg = min(n_vseg, max(1, math.ceil(len(gva.ends) / k_scored)))
        v_starts = np.sort(gva.sample_starts(vrng, n_vseg, seg))
        xv_np, yv_np = gva.segments(v_starts, seg)
        sv0 = gva.start_state(model, v_starts)  # camera_anchor: the episode's anchors at each start
        xv = torch.from_numpy(xv_np.astype(np.float32))
        yv = torch.from_numpy(((yv_np - xv_np[..., 6:9]) / mcfg.out_scale_m).astype(np.float32))
        if expert:  # free-running validation: autocamera segments only (the expert is the autocamera)
            n_auto = max(1, min(n_vseg, int(np.ceil(n_vseg * gva.ep_auto.mean()))))
            vst = np.sort(gva.sample_starts(vrng, n_auto, seg, only_auto=True))
            xva_r, yva_r = gva.segments(vst, seg)
            cva_r = gva.seg_ctx(vst, seg)
            sva0 = gva.start_state(model, vst)

    # the loss of "no change" (persistence) on the same validation targets, for scale
    valid_zero = None
    if model_name == "gru":
        t_, c_ = loss_sum(yv[:, torch.from_numpy(scored)].double() * mcfg.out_scale_m, cfg.loss)
        valid_zero = t_ / c_

    def judged(score):
        """``score()`` of the weights that would be kept: the average with ``--ema`` (swapped in,
        then the live weights put back), else the live weights."""
        if ema is None:
            return score()
        live_state = copy.deepcopy(model.state_dict())
        model.load_state_dict(ema)
        try:
            return score()
        finally:
            model.load_state_dict(live_state)

    def valid_loss() -> float:
        """Validation loss (MSE in m^2, or mean distance in m with ``--loss euclid``) of the averaged
        weights with ``--ema``; for a GRU trained with rollouts, the same mix of teacher-forced and
        free-running (DAgger-labelled) segments that training optimises, so selection agrees with it."""
        return judged(_valid_loss)

    def _valid_loss() -> float:
        model.eval()
        tot, cnt = 0.0, 0
        with torch.inference_mode():
            for sl in _batches(len(xv), 2048 if model_name == "dense" else 256):
                if model_name == "dense":
                    err = model(xv[sl]) - yv[sl]  # metres
                else:
                    raw, _ = model.forward_seq_raw(xv[sl], _rows_of(sv0, sl))
                    err = (raw - yv[sl])[:, scored] * mcfg.out_scale_m
                t_, c_ = loss_sum(err, cfg.loss)
                tot += t_
                cnt += c_
        loss = tot / cnt
        if model_name == "gru" and cfg.rollout_p > 0:
            if run_mode:
                t_, c_ = free_run_chunks(model, None, xva_r, cva_r, mcfg.window, cfg.tbptt, keyhole, yva_r,
                                         cfg.rollout_leash_mm * 1e-3, train=False,
                                         noise_m=cfg.rollout_noise_mm * 1e-3, rng=np.random.default_rng(seed + 11),
                                         loss_kind=cfg.loss, state0=sva0)
                model.train()
                return (1 - cfg.rollout_p) * loss + cfg.rollout_p * t_ / max(c_, 1)
            if expert:
                xr = self_rollout(model, xva_r, mcfg.window, yva_r, cfg.rollout_leash_mm * 1e-3, state0=sva0)
                step = _expert_step(xr, yva_r, cva_r, mcfg.window, keyhole)
                s_r = sva0
            else:
                xr = self_rollout(model, xv_np, mcfg.window, yv_np, cfg.rollout_leash_mm * 1e-3, state0=sv0)
                s_r = sv0
                clean = xv_np[..., 6:9]
                step = yv_np - clean + cfg.rollout_gain * (clean - xr[..., 6:9])
            with torch.inference_mode():
                raw, _ = model.forward_seq_raw(torch.from_numpy(xr.astype(np.float32)), s_r)
            err = (raw.double().numpy() - step / mcfg.out_scale_m)[:, scored] * mcfg.out_scale_m
            t_, c_ = loss_sum(err, cfg.loss)
            loss = (1 - cfg.rollout_p) * loss + cfg.rollout_p * t_ / c_
        model.train()
        return loss

    def valid_rollout() -> float:
        """``--select rollout``: the free-run score (mm) of the weights that would be kept."""
        return judged(lambda: free_rollout_mm(model, sel_eps)[0])

    n_target = cfg.windows_per_epoch or n_train_total
    summary_extra = {"train_episodes": list(train_ids), "valid_episodes": list(valid_ids),
                     "train_config": asdict(cfg), "n_train_frames": int(n_train_total),
                     "init_from": None if init is None else init.get("path")}
    if resume:
        summary_extra["init_from"] = payload["extra"].get("init_from")

    def save(epoch: int, t_train: float) -> None:
        ts = {"model": copy.deepcopy(model.state_dict()), "optimizer": copy.deepcopy(opt.state_dict()),
              "np_rng": rng.bit_generator.state, "torch_rng": torch.get_rng_state(), "epoch": epoch,
              "history": history, "best": best, "best_epoch": best_epoch, "bad_epochs": bad,
              "best_state": best_state, "train_config": asdict(cfg),
              "ema": None if ema is None else copy.deepcopy(ema)}
        extra = dict(summary_extra, best_epoch=best_epoch, loss=cfg.loss, select=cfg.select,
                     **best_scores(history, best_epoch, best, cfg.select),
                     valid_persistence_loss=valid_zero,
                     windows_per_s=history[-1]["windows_per_s"] if history else None)
        ckpt.save(model_path, model_name=model_name, config=mcfg, state_dict=best_state, data_file=data,
                  split=split_name, seed=seed, norm=norm or None,
                  features=list(TOOLS) if model_name == "dense" else [*TOOLS, ECM + "(t-1)"],
                  extra=extra, train_state=ts, force=True)
        _curves(out, history, model_name, cfg.loss)

    out.mkdir(parents=True, exist_ok=True)
    model.train()
    stopped = bad >= cfg.patience
    t_start = time.perf_counter()
    out_of_time = False
    for epoch in range(epoch0 + 1, cfg.epochs + 1):
        if stopped:
            break
        spent = time.perf_counter() - t_start
        per_epoch = spent / max(1, epoch - epoch0 - 1)
        if cfg.max_minutes and epoch > epoch0 + 1 and spent + per_epoch > 60 * cfg.max_minutes:
            out_of_time = True
            log(f"stopping before epoch {epoch}: it would overrun --max-minutes {cfg.max_minutes:g}")
            break
        t0 = time.perf_counter()
        lr_now = epoch_lr(cfg, epoch)
        for grp in opt.param_groups:
            grp["lr"] = lr_now
        tot, cnt = 0.0, 0
        if model_name == "dense":
            sel = rng.permutation(len(xtr))
            if n_target != len(sel):
                sel = np.resize(sel, n_target)
            for sl in _batches(len(sel), cfg.batch_size):
                i = sel[sl]
                xb, yb = torch.from_numpy(xtr[i]), torch.from_numpy(ytr[i])
                loss = frame_loss(model.raw(xb) - model.target_units(yb), cfg.loss)  # paper: MSE
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                with torch.no_grad():
                    t_, c_ = loss_sum(model(xb) - yb, cfg.loss)
                tot += t_
                cnt += c_
            n_windows = len(sel)
        else:
            n_seg = max(1, math.ceil(n_target / k_scored))
            starts = gtr.sample_starts(rng, n_seg, seg, start_p=cfg.start_p)
            scored_t = torch.from_numpy(scored)
            for sl in _batches(n_seg, cfg.batch_size):
                st_b = starts[sl]
                rollout_batch = (epoch > 1 or init is not None) and cfg.rollout_p > 0 and rng.random() < cfg.rollout_p
                if rollout_batch and expert:  # the expert is the autocamera: its episodes only
                    st_b = gtr.sample_starts(rng, len(st_b), seg, only_auto=True, start_p=cfg.start_p)
                xb_np, yb_np = gtr.segments(st_b, seg)
                s0 = gtr.start_state(model, st_b)  # camera_anchor: the episode's anchors at each start
                wb = torch.from_numpy(gtr.weight[st_b[:, None] + np.arange(seg)[None, :]])
                if rollout_batch and run_mode:
                    t_, c_ = free_run_chunks(model, opt, xb_np, gtr.seg_ctx(st_b, seg), mcfg.window, cfg.tbptt,
                                             keyhole, yb_np, cfg.rollout_leash_mm * 1e-3, weight=cfg.rollout_weight,
                                             noise_m=cfg.rollout_noise_mm * 1e-3, rng=rng, loss_kind=cfg.loss,
                                             state0=s0, loss_frame=cfg.loss_frame)
                    tot += t_
                    cnt += c_
                    continue
                if rollout_batch and expert:
                    kb = None if cfg.rollout_kicks <= 0 else zoom_kicks(rng, len(st_b), seg, mcfg.window,
                                                                          cfg.rollout_kicks)
                    xb_np = self_rollout(model, xb_np, mcfg.window, yb_np, cfg.rollout_leash_mm * 1e-3,
                                         kicks=kb, keyhole_m=keyhole, state0=s0)
                    mask = {"recording": False, "label": True, "zoom": "zoom"}[cfg.expert_weights]
                    step = _expert_step(xb_np, yb_np, gtr.seg_ctx(st_b, seg), mcfg.window, keyhole, with_active=mask)
                    if mask:  # weight the free rows where the teacher acts (or zooms) from the model's pose
                        step, act = step
                        wb[:, mcfg.window:] = torch.from_numpy(
                            np.where(act[:, mcfg.window:], cfg.active_weight, 1.0).astype(np.float32))
                    yb = torch.from_numpy((step / mcfg.out_scale_m).astype(np.float32))
                elif rollout_batch:
                    # DAgger-style: the model's own history, the teacher's recorded ECM as the label
                    clean = xb_np[..., 6:9]
                    xb_np = self_rollout(model, xb_np, mcfg.window, yb_np, cfg.rollout_leash_mm * 1e-3, state0=s0)
                    # label: the teacher's own step plus closing a fraction of the gap to its run
                    step = yb_np - clean + cfg.rollout_gain * (clean - xb_np[..., 6:9])
                    yb = torch.from_numpy((step / mcfg.out_scale_m).astype(np.float32))
                else:
                    if restarts:  # some autocamera segments re-run by the teacher from another depth
                        xb_np, yb_np, wn, _ = teacher_restarts(
                            xb_np, yb_np, wb.numpy(), gtr.seg_ctx(st_b, seg), keyhole, rng, cfg.restart_p,
                            cfg.restart_mm, cfg.active_weight, decision_weight=cfg.decision_weight)
                        wb = torch.from_numpy(wn.astype(np.float32))
                    if warps:  # some segments: autocamera tool motion played twice as fast
                        wp = np.flatnonzero(rng.random(len(st_b)) < cfg.warp_p)
                        if len(wp) and np.any(gtr.ep_auto & (gtr.ep_len >= 2 * seg)):
                            xw, yw, ww = teacher_warps(gtr, gtr.sample_starts(rng, len(wp), 2 * seg, only_auto=True),
                                                       seg, keyhole, rng, 2, cfg.active_weight,
                                                       decision_weight=cfg.decision_weight)
                            xb_np, yb_np, wn = xb_np.copy(), yb_np.copy(), wb.numpy().copy()
                            xb_np[wp], yb_np[wp], wn[wp] = xw, yw, ww
                            wb = torch.from_numpy(wn.astype(np.float32))
                            if s0 is not None:  # warped tools: anchors from their own first row
                                zl = s0[2].clone()
                                zl[wp, 0] = torch.from_numpy(np.concatenate([xw[:, 0], xw[:, 0, :6]], -1).astype(np.float32))
                                s0 = (None, None, zl)
                    # residual target from the clean history (minus the jitter): see _perturb_ecm
                    yb = torch.from_numpy(((yb_np - xb_np[..., 6:9]) / mcfg.out_scale_m).astype(np.float32))
                    xb_np, jitter = _perturb_ecm(xb_np, rng, cfg)
                    if cfg.ecm_noise_p > 0:
                        yb -= torch.from_numpy((jitter / mcfg.out_scale_m).astype(np.float32))
                xb = torch.from_numpy(xb_np.astype(np.float32))
                st = s0
                for c0 in range(0, seg, cfg.tbptt):  # truncated BPTT, state carried over
                    c1 = min(seg, c0 + cfg.tbptt)
                    raw, st = model.forward_seq_raw(xb[:, c0:c1], st)
                    st = tuple(h.detach() for h in st)
                    m = scored_t[c0:c1]
                    if not bool(m.any()):
                        continue
                    err = (raw - yb[:, c0:c1])[:, m]
                    w = wb[:, c0:c1][:, m] if cfg.active_weight != 1.0 or cfg.decision_weight != 1.0 else None
                    if cfg.loss_frame == "tools":  # judged at the camera the row reads (its ECM column)
                        xm = xb[:, c0:c1][:, m]
                        loss = frame_loss(tools_frame_err(err, xm[..., 6:9], xm[..., 0:6], keyhole_loss), cfg.loss, w)
                    else:
                        loss = frame_loss(err, cfg.loss, w)  # on the scored steps, frame-weighted
                    opt.zero_grad(set_to_none=True)
                    loss.backward()
                    opt.step()
                    t_, c_ = loss_sum(err.detach() * mcfg.out_scale_m, cfg.loss)
                    tot += t_
                    cnt += c_
            n_windows = n_seg * k_scored
        t_train = time.perf_counter() - t0
        vl = valid_loss()
        vr = valid_rollout() if cfg.select == "rollout" else None
        score = vl if vr is None else vr
        if score < best:
            best, best_epoch, bad = score, epoch, 0
            best_state = copy.deepcopy(ema if ema is not None else model.state_dict())
        else:
            bad += 1
        history.append({"epoch": epoch, "lr": lr_now, "train_loss": tot / max(cnt, 1), "valid_loss": vl,
                        "valid_mm": _loss_mm(vl, cfg.loss), "windows_per_s": n_windows / t_train,
                        "seconds": time.perf_counter() - t0, **({} if vr is None else {"valid_rollout_mm": vr})})
        unit = LOSS_UNITS[cfg.loss]
        log(f"epoch {epoch} (lr {lr_now:.2g}): train {tot / max(cnt, 1):.3g} {unit}, valid {vl:.3g} {unit} "
            f"({_loss_mm(vl, cfg.loss):.3f} mm {'rms' if cfg.loss == 'mse' else 'mean'}), "
            + ("" if vr is None else f"free run {vr:.2f} mm, ")
            + f"{n_windows / t_train:,.0f} windows/s"
            + (f" (persistence {valid_zero:.3g})" if valid_zero is not None else "") + ("  *" if bad == 0 else ""))
        stopped = bad >= cfg.patience
        save(epoch, t_train)
    if not history:
        raise SurgkitError("no epochs ran (the run had already finished; raise --epochs to continue)", path=out,
                           field="--epochs")
    return {"run": str(out), "model": model_name, "epochs": history[-1]["epoch"], "best_epoch": best_epoch,
            "loss": cfg.loss, **best_scores(history, best_epoch, best, cfg.select), "select": cfg.select,
            "early_stopped": bool(stopped), "out_of_time": out_of_time,
            "windows_per_s": float(np.median([h["windows_per_s"] for h in history])),
            "train_seconds": float(sum(h["seconds"] for h in history)), "split": split_name}


def pick_by_free_run(runs: Sequence[str | Path], data: str | Path, out: str | Path, *,
                     force: bool = False) -> dict[str, Any]:
    """Keep the GRU run whose free run over its validation episodes stays closest to the recording.

    Every run is scored by :func:`free_rollout_mm` on the autocamera episodes of the validation split
    stored in its checkpoint (``extra.valid_episodes``), read from ``data``. The runs must share those
    episodes, so the scores compare like with like, and only validation data is looked at: this is
    model selection, as early stopping is. The winner's run directory is copied to ``out`` (a
    temporary folder renamed into place; an existing ``out`` only with ``force``), with ``pick.json``
    beside its checkpoint recording every score. Returns that record.
    """
    import os
    import shutil
    import tempfile

    import torch

    from surgkit.core.fileio import check_output
    from surgkit.models import checkpoint as ckpt

    if not runs:
        raise SurgkitError("no runs to pick from", field="RUNS")
    out = Path(out)
    check_output(out, force)
    srcs = [Path(r) for r in runs]
    if any(s.resolve() == out.resolve() for s in srcs):
        raise SurgkitError("the output folder is one of the runs", path=out, field="--out")
    payloads = [ckpt.load(s, expect_model="gru") for s in srcs]
    valid = None
    for s, p in zip(srcs, payloads):
        ids = (p.get("extra") or {}).get("valid_episodes")
        if not ids:
            raise SurgkitError("checkpoint records no validation episodes", path=ckpt.resolve(s), field="extra.valid_episodes")
        if valid is None:
            valid = list(ids)
        elif list(ids) != valid:
            raise SurgkitError(f"validation episodes differ from {srcs[0]}'s, so the scores would not compare",
                               path=ckpt.resolve(s), field="extra.valid_episodes")
    # the episode ids alone would not catch a file regenerated with other content under the same ids
    # (another --seed, another simulator version): the runs' validation data must be this very file
    try:
        digest = ckpt.file_digest(data)
    except OSError:
        raise SurgkitError("cannot read the data file", path=data, field="--data") from None
    for s, p in zip(srcs, payloads):
        want = (p.get("data") or {}).get("digest")
        if want and want != digest:
            raise SurgkitError(f"this file's digest {digest} is not the {want} that {s} trained on, so its "
                               "validation episodes are not the ones the run was held out on",
                               path=data, field="data.digest")
    eps = [e for e in load_episodes(data, valid) if e.operator == "autocamera"]
    if not eps:
        raise SurgkitError("the validation split has no autocamera episodes to run free", path=data, field="operator")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        scores: dict[str, float] = {}
        n = 0
        for s, p in zip(srcs, payloads):
            _, model = ckpt.build_model(p)
            scores[str(s)], n = free_rollout_mm(model, eps)
    finally:
        torch.set_num_threads(threads)
    best = min(scores, key=lambda k: scores[k])
    record = {"picked": best, "valid_rollout_mm": scores, "episodes": len(eps), "n": n, "data": str(data),
              "rule": "lowest mean free-run distance to the recording (mm) over the validation autocamera episodes"}
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
    try:
        shutil.copytree(best, tmp, dirs_exist_ok=True)
        (tmp / "pick.json").write_text(json.dumps(record, indent=2) + "\n")
        if out.exists():
            old = out.with_name(f".{out.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            os.replace(out, old)
            os.replace(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return record
