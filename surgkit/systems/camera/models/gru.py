"""The GRU camera network of seed 000 §3.4, Table 1 (269,315 parameters).

Input: a (T, 9) sequence, row k = ``[psm1_tip_m(k), psm2_tip_m(k), ecm_tip_m(k-1)]``
in metres (tools up to t, ECM up to t-1; the paper's window is T = 50). Output:
the ECM tip at t. The layers follow Table 1's parameter counts:

====================  ======================  ==========
layer                 shape                   parameters
====================  ======================  ==========
dense                 9 -> 128, ReLU          1,280
gru                   9 -> 128, sequence      53,376
add                   dense + gru             0
gru_1                 128 -> 128, last state  99,072
dense_1               128 -> 256, ReLU        33,024
dense_2               [dense_1, gru_1] 384 -> 128, ReLU   49,280
dense_3               [dense_2, gru_1] 256 -> 128, ReLU   32,896
dense_4               128 -> 3                387
====================  ======================  ==========

torch's GRU carries two bias vectors per gate, like Keras' ``reset_after=True``,
so the counts match exactly.

Output reading (``Config.residual``, default True): the head predicts the change
from the last ECM position in the input, in units of ``out_scale_m`` (1 mm), so
``ecm(t) = ecm(t-1) + out_scale_m * dense_4(...)``. A residual head makes
"stay where you are" the zero output, which a prototype found worth 0.999 vs
0.92 within 1 mm at equal CPU time.

The same weights run three ways: :meth:`forward` on a window (the paper's
usage, last state only), :meth:`forward_seq` on a whole sequence with the head
applied at every step (training and the streaming policy), and
:func:`numpy_weights` for a hand-rolled per-tick cell (latency).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from surgkit.core.geometry import DEFAULT_CAMERA, KEYHOLE_M, radial_fraction


def _scope_axes(kz: "torch.Tensor"):
    """The endoscope's own axes as world unit vectors ``(x, y, z)`` and the insertion |kz|.

    z runs from the keyhole through the tip (``kz`` = tip - keyhole), x is as close to world +x as
    possible (torch twin of ``camera.look_rotation``).
    """
    ins = torch.linalg.norm(kz, dim=-1, keepdim=True)
    z = kz / ins.clamp_min(1e-9)
    hint = torch.zeros_like(z)
    hint[..., 0] = 1.0
    xa = hint - (hint * z).sum(-1, keepdim=True) * z
    xa = xa / torch.linalg.norm(xa, dim=-1, keepdim=True).clamp_min(1e-9)
    return xa, torch.cross(z, xa, dim=-1), z, ins


def _endoscope_axes(kz: "torch.Tensor"):
    """Rotation into the endoscope's axes: ``(rot, insertion)``, ``rot(v)`` expresses world vectors in them."""
    xa, ya, z, ins = _scope_axes(kz)

    def rot(v: "torch.Tensor") -> "torch.Tensor":
        return torch.stack([(v * xa).sum(-1), (v * ya).sum(-1), (v * z).sum(-1)], -1)

    return rot, ins


def _from_endoscope_axes(kz: "torch.Tensor", v: "torch.Tensor") -> "torch.Tensor":
    """Inverse of ``rot`` of :func:`_endoscope_axes`: a vector in the endoscope's axes -> world axes."""
    xa, ya, z, _ = _scope_axes(kz)
    return v[..., 0:1] * xa + v[..., 1:2] * ya + v[..., 2:3] * z


# the input frames: ``absolute`` (the rows as recorded, the paper's and the default) and
# ``camera_zone`` (what the autocamera's rule reads, in the endoscope's own axes; the recipe's)
CAMERA_FRAMES = ("camera_zone",)
FRAMES = ("absolute",) + CAMERA_FRAMES


@dataclass
class Config:
    """Architecture of the GRU camera network.

    :param window: time steps per input window (paper: 50 ticks = 0.5 s at 100 Hz).
    :param n_features: columns per step: xyz of PSM1, PSM2 and the previous ECM tip.
    :param hidden: units of dense/gru/gru_1 (Table 1: 128).
    :param residual: output is the change from the last ECM position (True) or absolute.
    :param out_scale_m: metres per unit of the head's output (residual: 1 mm).
    :param input_frame: ``absolute``: the rows as they are (the paper's); ``camera_zone``: each row
        re-coded as what the autocamera's rule reads (see :meth:`Model.features`).
    :param out_axes: ``world``: the head's 3 outputs are world-axis coordinates; ``camera`` (with
        ``camera_zone``): they are the step in the same endoscope axes the inputs are expressed in
        (at the last ECM position), rotated back to the world before use. That frame rotates the
        camera's world direction out of the inputs, so a world-axis output would have to guess it.
    """

    window: int = 50
    n_features: int = 9
    hidden: int = 128
    residual: bool = True
    out_scale_m: float = 1e-3
    input_frame: str = "absolute"
    out_axes: str = "world"


REL_SCALE_M = 0.05  # camera_zone frame: the tools' midpoint and the insertion in units of 5 cm
STEP_SCALE_M = 0.5e-3  # camera_zone frame: the ECM's displacement per tick in units of 0.5 mm
# camera_zone frame: the stillness cue, the larger of the two tools' distances from their running
# means (exponential, 10 ticks), in mm
STILL_ALPHA = 0.1
STILL_SCALE_M = 1e-3
# camera_zone frame: the autocamera's zone measure (the farther tool's radial fraction, px / image
# width) in units of its inner zone (0.1), capped so a tool behind the camera stays finite, and taken
# at the camera pose the ECM history implies was commanded: the recorded tip lags the command through
# the ECM servo e(k) = a e(k-1) + (1 - a) c(k), a = exp(-dt / tau) with the simulator's tau = 20 ms at
# 100 Hz (docs/CAMERA_SIM.md), and a zoom at 1 mm per tick leaves the tip 1.5 mm behind, a 1.5 % shift
# of the zone test at 10 cm
ZONE_SCALE = 0.1
ZONE_MAX = 1.0
ZONE_FX_OVER_W = float(DEFAULT_CAMERA.fx / DEFAULT_CAMERA.width_px)  # the default endoscope's (60 deg, 640 x 480)
SERVO_A = float(np.exp(-1.0 / (0.02 * 100.0)))
# camera_zone frame at a cold start: the policies prime the GRU with copies of the first row, which
# in the stillness slot would read as tools still for the whole window, while the autocamera counts
# its 0.3 s from the first tick ("as if each tool had just come to rest there"). The copies before
# the first real row therefore read this cue, above the 1 mm stationarity test: moving, then still.
COLD_CUE_M = 2e-3


def still_cue(tools: torch.Tensor, mean: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Stillness cue of the ``camera_zone`` frame for tool rows (B, T, 6), and the last running mean.

    ``c(t) = max_i |p_i(t) - m_i(t-1)|`` with ``m(t) = (1 - a) m(t-1) + a p(t)`` (a = STILL_ALPHA),
    starting from ``mean`` (B, 1, 6) or the first row. The autocamera zooms only when each tip has
    stayed within 1 mm of where it came to rest for 0.3 s; a sub-millimetre test that positions
    relative to the camera (a spread of centimetres) hide, and this cue shows at 0.1 mm resolution.
    Returns (B, T, 1) in units of STILL_SCALE_M and the mean after the last row (B, 1, 6).
    """
    m = tools[:, :1] if mean is None else mean
    out = []
    for t in range(tools.shape[1]):
        p = tools[:, t:t + 1]
        d = p - m
        out.append(torch.maximum(torch.linalg.norm(d[..., 0:3], dim=-1), torch.linalg.norm(d[..., 3:6], dim=-1)))
        m = m + STILL_ALPHA * d
    return torch.stack(out, 1) / STILL_SCALE_M, m  # (B, T, 1)


def padding_rows(x: torch.Tensor) -> torch.Tensor:
    """(B, T, 1) bool: the rows of a sequence's start that are copies of its first row *and* are
    followed by another copy, i.e. the priming a policy puts before the first real row (49 copies
    at a cold start). Recorded rows never repeat exactly (the sensors' noise), so a sequence cut
    from a recording has none."""
    same = (x == x[:, :1]).all(-1, keepdim=True)
    lead = torch.cumprod(same.to(torch.int8), 1).bool()  # the leading run of copies
    return torch.cat([lead[:, 1:], torch.zeros_like(lead[:, :1])], 1)


def zone_measure(p1: torch.Tensor, p2: torch.Tensor, cam: torch.Tensor, keyhole: torch.Tensor) -> torch.Tensor:
    """The autocamera's zone measure for a camera at ``cam`` looking from ``keyhole`` through it:
    the larger of the two tools' radial fractions (:func:`surgkit.core.geometry.radial_fraction`,
    the teacher's own, guard included), in units of ZONE_SCALE and capped at ZONE_MAX / ZONE_SCALE
    (a tool at or behind the camera reads the cap). Shapes (..., 3) -> (..., 1)."""
    u = cam - keyhole
    u = u / torch.linalg.norm(u, dim=-1, keepdim=True).clamp_min(1e-9)
    r = torch.maximum(radial_fraction(p1, cam, u, ZONE_FX_OVER_W).clamp_max(ZONE_MAX),
                      radial_fraction(p2, cam, u, ZONE_FX_OVER_W).clamp_max(ZONE_MAX))
    return r / ZONE_SCALE


class Model(nn.Module):
    def __init__(self, cfg: Config):
        super().__init__()
        if cfg.input_frame not in FRAMES:
            raise ValueError(f"input_frame must be one of {', '.join(FRAMES)}, got {cfg.input_frame!r}")
        if cfg.out_axes not in ("world", "camera") or (cfg.out_axes == "camera" and cfg.input_frame not in CAMERA_FRAMES):
            raise ValueError(f"out_axes must be 'world', or 'camera' with one of {', '.join(CAMERA_FRAMES)}; "
                             f"got {cfg.out_axes!r} with {cfg.input_frame!r}")
        self.cfg = cfg
        h = cfg.hidden
        self.dense = nn.Linear(cfg.n_features, h)
        self.gru = nn.GRU(cfg.n_features, h, batch_first=True)
        self.gru_1 = nn.GRU(h, h, batch_first=True)
        self.dense_1 = nn.Linear(h, 2 * h)
        self.dense_2 = nn.Linear(3 * h, h)
        self.dense_3 = nn.Linear(2 * h, h)
        self.dense_4 = nn.Linear(h, 3)
        if cfg.residual:
            # start as the persistence baseline (zero change): the net then only has to
            # learn what moves, instead of first unlearning a random 0.1 mm output bias
            nn.init.zeros_(self.dense_4.weight)
            nn.init.zeros_(self.dense_4.bias)
        # identity unless trained with --normalize (buffers: not counted as parameters)
        self.register_buffer("in_mean", torch.zeros(cfg.n_features))
        self.register_buffer("in_std", torch.ones(cfg.n_features))
        # fixed scene geometry, not a weight: a buffer so that it follows the model to its device
        self.register_buffer("_keyhole", torch.tensor(KEYHOLE_M, dtype=torch.float32), persistent=False)

    def head(self, s: torch.Tensor) -> torch.Tensor:
        """gru_1 output (..., 128) -> raw head output (..., 3) (Table 1 dense_1..dense_4)."""
        d1 = torch.relu(self.dense_1(s))
        d2 = torch.relu(self.dense_2(torch.cat([d1, s], -1)))
        d3 = torch.relu(self.dense_3(torch.cat([d2, s], -1)))
        return self.dense_4(d3)

    def features(self, x: torch.Tensor, x_prev: torch.Tensor | None = None) -> torch.Tensor:
        """Rows (B, T, 9) in m -> the 9 features the layers see (before normalisation)."""
        return self._features(x, x_prev)[0]

    def _features(self, x: torch.Tensor, x_prev: torch.Tensor | None = None):
        """(features, carried) where ``carried`` (B, 1, 9 or 15) is what the next chunk's first row
        needs: the last raw row, and for ``camera_zone`` the tools' running means after it.
        ``x_prev`` is the previous chunk's ``carried`` (None: the chunk starts a sequence).

        ``camera_zone`` is exactly what the autocamera's rule reads, nine numbers: the tools'
        midpoint (its aim) and the insertion (the lever arm of a re-aim and the insertion clamp)
        in the endoscope's axes, the zone measure (its zoom gate, per tool depth), the ECM's step
        (the servo's state) and the stillness cue (its timers)."""
        if self.cfg.input_frame == "absolute":
            return x, x[:, -1:]
        prev = torch.cat([x[:, :1] if x_prev is None else x_prev[..., :9], x[:, :-1]], 1)
        e = x[..., 6:9]
        r1, r2, de = x[..., 0:3] - e, x[..., 3:6] - e, e - prev[..., 6:9]
        # the stillness cue's carried state (running means) after the previous chunk
        m0 = None if x_prev is None or x_prev.shape[-1] < 15 else x_prev[..., 9:15]
        rot, ins = _endoscope_axes(e - self._keyhole)
        cue, m = still_cue(x[..., 0:6], m0)
        if x_prev is None:
            cue = torch.where(padding_rows(x), torch.full_like(cue, COLD_CUE_M / STILL_SCALE_M), cue)
        zone = zone_measure(x[..., 0:3], x[..., 3:6], (e - SERVO_A * prev[..., 6:9]) / (1.0 - SERVO_A),
                            self._keyhole)
        f = torch.cat([rot(0.5 * (r1 + r2)) / REL_SCALE_M, ins / REL_SCALE_M, zone, rot(de) / STEP_SCALE_M, cue], -1)
        return f, torch.cat([x[:, -1:], m], -1)

    def inputs(self, x: torch.Tensor, x_prev: torch.Tensor | None = None):
        """Normalised features, and what the next chunk needs (the last raw row; the ``camera_zone``
        frame's state, see :meth:`_features`)."""
        f, carried = self._features(x, x_prev)
        return (f - self.in_mean) / self.in_std, carried

    def forward_seq_raw(self, x: torch.Tensor, state: tuple | None = None):
        """(B, T, 9) -> raw head output at every step (B, T, 3) and the final state (h0, h1, z_last)."""
        h0, h1, zp = state if state is not None else (None, None, None)
        u, zl = self.inputs(x, zp)
        g, h0n = self.gru(u, h0)
        a = torch.relu(self.dense(u)) + g  # Table 1 "add"
        s, h1n = self.gru_1(a, h1)
        return self.world_raw(self.head(s), x), (h0n, h1n, zl)

    def world_raw(self, raw: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """Head output -> world axes (``out_axes='camera'``: rotate from the endoscope axes at each
        row's ECM column, ``x[..., 6:9]``); identity for ``world``."""
        if self.cfg.out_axes == "world":
            return raw
        return _from_endoscope_axes(x[..., 6:9] - self._keyhole, raw)

    def to_position(self, raw: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """Raw head output -> ECM tip in m, using the ECM column (last 3) of the same rows."""
        y = raw * self.cfg.out_scale_m
        return x[..., 6:9] + y if self.cfg.residual else y

    def forward_seq(self, x: torch.Tensor, state: tuple | None = None):
        raw, st = self.forward_seq_raw(x, state)
        return self.to_position(raw, x), st

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, T, 9) windows -> (B, 3) ECM tip at the last step (the paper's usage)."""
        z, _ = self.inputs(x)
        g, _ = self.gru(z)
        a = torch.relu(self.dense(z)) + g
        _, h1 = self.gru_1(a)
        raw = self.world_raw(self.head(h1[0]), x[:, -1])
        return self.to_position(raw, x[:, -1])


def numpy_weights(model: Model, fold: bool | None = None) -> dict[str, np.ndarray]:
    """float32 numpy copies of every weight.

    With ``fold`` (default for the ``absolute`` frame) the input normalisation is folded into
    ``dense``/``gru`` (they then take the un-normalised features of :meth:`Model.features`).
    """
    sd = {k: v.detach().cpu().numpy().astype(np.float64) for k, v in model.state_dict().items()}
    if fold is None:
        fold = model.cfg.input_frame == "absolute"
    if fold:
        mean, std = sd.pop("in_mean"), sd.pop("in_std")
        # W @ ((x - m) / s) + b == (W / s) @ x + (b - (W / s) @ m)
        for w, b in (("dense.weight", "dense.bias"), ("gru.weight_ih_l0", "gru.bias_ih_l0")):
            ws = sd[w] / std[None, :]
            sd[b] = sd[b] - ws @ mean
            sd[w] = ws
    return {k: v.astype(np.float32) for k, v in sd.items()}
