"""The seed 000 camera networks as streaming Policies (``dense`` and ``gru``).

Observation per 100 Hz tick: ``psm1_tip_m`` and ``psm2_tip_m`` (3,), and
``ecm_tip_m`` (3,), the ECM tip as measured *before* this tick's command (that is,
ecm(t-1)). Output: the desired ECM tip (3,) in metres, same frame. The GRU needs
``ecm_tip_m`` on its first tick (a camera is always somewhere); afterwards, when
an observation lacks it, the policy feeds back its own last output.

GRU modes:

* ``streaming`` (default): carry both GRU states and run one step per tick with
  a hand-rolled float32 numpy cell (no torch call overhead). This is how the
  network was trained (state carried over, see ``surgkit.systems.camera.batches``).
* ``windowed``: keep the last 50 rows and re-run the whole window through torch
  each tick, as the paper did.

History (what the GRU reads as ``ecm(t-1)``):

* ``setpoint`` (default): the ECM's setpoint, ``ecm_setpoint_m`` (the tip of the joints last
  commanded, the dVRK's ``setpoint_cp``), falling back to ``ecm_tip_m`` where an observation
  has no setpoint (offline replays feed the recorded or the model's own ECM there). The
  network predicts the next ECM tip as a step from the last one; in the training data the
  step is between two recorded tips, so in a loop with a lagging servo it has to be taken
  from where the ECM was *sent*. Read from the measured tip instead, each step falls short
  by the servo's lag and the shortfall comes back as a slower ECM history: replaying the
  teacher's own recorded steps on the measured tip leaves the camera at half the teacher's
  path and 15x its tool offset (docs/SIM.md).
* ``measured``: ``ecm_tip_m``, the measured tip.

The output is held inside the insertion range the autocamera teacher keeps
(``VIEW_INSERTION_RANGE_M``: 2 cm, where the scope clears its cannula, to the ECM's 0.255 m
joint limit). Without the lower bound, the GRU on the dVRK bag's fast one-tool motion backed
the scope to 4 mm from the keyhole, where the tip barely moves whatever the camera does. Neither is ever blind: on the first tick the history is primed with copies of
the first row (the same padding training used), so there is an output from tick
0, where the paper's GRU lost 72 frames filling its buffer.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from surgkit.core.errors import SurgkitError
from surgkit.systems.camera.policies.autocamera import VIEW_INSERTION_RANGE_M
from surgkit.core.geometry import KEYHOLE_M, radial_fraction_fast
from surgkit.systems.camera.models.gru import (COLD_CUE_M, REL_SCALE_M, SERVO_A, STEP_SCALE_M, STILL_ALPHA,
                                               STILL_SCALE_M, ZONE_FX_OVER_W, ZONE_MAX, ZONE_SCALE)


# GRUPolicy's history options -> the observation key it reads as ecm(t-1)
HISTORIES = {"setpoint": "ecm_setpoint_m", "measured": "ecm_tip_m"}


def _obs_xyz(obs: dict, key: str) -> np.ndarray:
    try:
        v = np.asarray(obs[key], dtype=np.float64).reshape(3)
    except KeyError:
        raise SurgkitError(f"observation has no {key!r}; it has {sorted(obs)}", field=key) from None
    except ValueError:
        raise SurgkitError(f"observation {key!r} must be 3 numbers (m)", field=key) from None
    return v


def _sigmoid_(x: np.ndarray) -> np.ndarray:
    """In-place logistic, 1 / (1 + exp(-x)) = (tanh(x / 2) + 1) / 2, without overflow warnings."""
    x *= 0.5
    np.tanh(x, out=x)
    x += 1.0
    x *= 0.5
    return x


class DensePolicy:
    """seed 000 §3.3: the two tool tips at t -> the ECM tip at t, numpy float32 forward pass.

    The normalisation is folded into the first and last layers and every buffer is
    preallocated, so a tick is four matrix-vector products.
    """

    name = "dense"

    def __init__(self, model, payload: dict | None = None):
        self.payload = payload or {}
        sd = {k: v.detach().cpu().numpy().astype(np.float64) for k, v in model.state_dict().items()}
        n = 2 * model.cfg.n_hidden_layers + 1
        layers = [[sd[f"net.{i}.weight"], sd[f"net.{i}.bias"]] for i in range(0, n, 2)]
        w0 = layers[0][0] / sd["in_std"][None, :]  # W((x - m) / s) + b = (W / s) x + (b - (W / s) m)
        layers[0] = [w0, layers[0][1] - w0 @ sd["in_mean"]]
        layers[-1] = [layers[-1][0] * sd["out_std"][:, None], layers[-1][1] * sd["out_std"] + sd["out_mean"]]
        self.layers = [(w.astype(np.float32), b.astype(np.float32)) for w, b in layers]
        self._x = np.zeros(6, dtype=np.float32)
        self._h = [np.zeros(len(b), dtype=np.float32) for _, b in self.layers]

    def reset(self) -> None:
        pass

    def predict(self, x: np.ndarray) -> np.ndarray:
        """(..., 6) tool tips -> (..., 3) ECM tips (m)."""
        h = np.asarray(x, np.float32)
        for i, (w, b) in enumerate(self.layers):
            h = h @ w.T + b
            if i < len(self.layers) - 1:
                np.maximum(h, 0.0, out=h)
        return h

    def step(self, obs: dict[str, Any]) -> np.ndarray:
        x = self._x
        try:
            x[:3] = obs["psm1_tip_m"]
            x[3:] = obs["psm2_tip_m"]
        except (KeyError, ValueError, TypeError):
            _obs_xyz(obs, "psm1_tip_m"), _obs_xyz(obs, "psm2_tip_m")  # raises the clear error
            raise
        h = x
        last = len(self.layers) - 1
        for i, (w, b) in enumerate(self.layers):
            out = self._h[i]
            np.dot(w, h, out=out)
            out += b
            if i < last:
                np.maximum(out, 0.0, out=out)
            h = out
        return h.astype(np.float64)


class GRUPolicy:
    """seed 000 §3.4 / Table 1 GRU as a per-tick policy, ``streaming`` or ``windowed``.

    Streaming runs a hand-rolled float32 GRU on preallocated buffers, with the input
    normalisation folded into the first layers and the input-frame features computed
    on plain floats (numpy's per-call overhead dominates on 3-vectors).
    """

    name = "gru"

    def __init__(self, model, payload: dict | None = None, mode: str = "streaming", history: str = "setpoint"):
        from surgkit.systems.camera.models.gru import numpy_weights

        if mode not in ("streaming", "windowed"):
            raise SurgkitError(f"unknown GRU mode {mode!r}; choose streaming or windowed", field="mode")
        if history not in HISTORIES:
            raise SurgkitError(f"unknown GRU history {history!r}; choose one of {list(HISTORIES)}", field="--gru-history")
        self.mode = mode
        self.history_key = HISTORIES[history]
        self.payload = payload or {}
        self.model = model.eval()
        self.cfg = model.cfg
        self.frame = self.cfg.input_frame
        self.w = w = numpy_weights(model, fold=True)
        H = self.H = self.cfg.hidden
        self._wih0, self._whh0 = w["gru.weight_ih_l0"], w["gru.weight_hh_l0"]
        self._bih0, self._bhh0 = w["gru.bias_ih_l0"], w["gru.bias_hh_l0"]
        self._wih1, self._whh1 = w["gru_1.weight_ih_l0"], w["gru_1.weight_hh_l0"]
        self._bih1, self._bhh1 = w["gru_1.bias_ih_l0"], w["gru_1.bias_hh_l0"]
        f32 = np.float32
        self._row = np.zeros(9, dtype=f32)
        self._feat = np.zeros(9, dtype=f32)
        self._buf = np.zeros((self.cfg.window, 9), dtype=f32)
        self._h0, self._h1 = np.zeros(H, f32), np.zeros(H, f32)
        self._gi, self._gh = np.zeros(3 * H, f32), np.zeros(3 * H, f32)
        self._a = np.zeros(H, f32)
        self._tmp = np.zeros(H, f32)
        self._s2 = np.zeros(3 * H, f32)  # [dense_1 (2H), gru_1] then [dense_2 (H), gru_1]
        self._d1 = np.zeros(2 * H, f32)
        self._d2 = np.zeros(H, f32)
        self._d3 = np.zeros(H, f32)
        self._y = np.zeros(3, f32)
        self._kx, self._ky, self._kz = (float(v) for v in KEYHOLE_M)
        self._keyhole = np.asarray(KEYHOLE_M, dtype=np.float64)
        self._ins_lo, self._ins_hi = (float(v) for v in VIEW_INSERTION_RANGE_M)
        self._prev_e: tuple[float, float, float] | None = None
        self._mean_t: list[float] | None = None  # camera_zone: the tools' running means
        self._axes_last: tuple | None = None
        self._started = False
        self.last: np.ndarray | None = None
        if mode == "windowed":
            import torch

            self._torch = torch
            self._buf_t = torch.from_numpy(self._buf)  # shares memory with _buf: no copy per tick
            self._in = self._buf_t.unsqueeze(0)

    def reset(self) -> None:
        self._h0[:] = 0.0
        self._h1[:] = 0.0
        self._prev_e = None
        self._mean_t = None
        self._started = False
        self.last = None

    def _features(self, x1, y1, z1, x2, y2, z2, ex, ey, ez) -> np.ndarray:
        """The 9 inputs of one row in the model's input frame (:meth:`surgkit.systems.camera.models.gru.Model.features`
        on plain floats)."""
        f = self._feat
        if self.frame == "absolute":
            f[:] = (x1, y1, z1, x2, y2, z2, ex, ey, ez)
            return f
        # camera_zone
        px, py, pz = self._prev_e if self._prev_e is not None else (ex, ey, ez)
        self._prev_e = (ex, ey, ez)
        a = (x1 - ex, y1 - ey, z1 - ez)
        b = (x2 - ex, y2 - ey, z2 - ez)
        d = (ex - px, ey - py, ez - pz)
        nz, (ax, ay, az), (bx, by, bz), (zx, zy, zz) = self._axes(ex, ey, ez)
        rot = lambda v: (v[0] * ax + v[1] * ay + v[2] * az, v[0] * bx + v[1] * by + v[2] * bz,  # noqa: E731
                         v[0] * zx + v[1] * zy + v[2] * zz)
        # models.gru.still_cue on plain floats (_mean_t: the tools' running means)
        m = self._mean_t if self._mean_t is not None else [x1, y1, z1, x2, y2, z2]
        t = (x1, y1, z1, x2, y2, z2)
        dv = [t[i] - m[i] for i in range(6)]
        cue = max(math.sqrt(dv[0] ** 2 + dv[1] ** 2 + dv[2] ** 2), math.sqrt(dv[3] ** 2 + dv[4] ** 2 + dv[5] ** 2))
        self._mean_t = [m[i] + STILL_ALPHA * dv[i] for i in range(6)]
        m3 = rot((0.5 * (a[0] + b[0]), 0.5 * (a[1] + b[1]), 0.5 * (a[2] + b[2])))
        d, r, s = rot(d), 1.0 / REL_SCALE_M, 1.0 / STEP_SCALE_M
        zone = self._zone(x1, y1, z1, x2, y2, z2, (ex - SERVO_A * px) / (1.0 - SERVO_A),
                          (ey - SERVO_A * py) / (1.0 - SERVO_A), (ez - SERVO_A * pz) / (1.0 - SERVO_A))
        f[:] = (m3[0] * r, m3[1] * r, m3[2] * r, nz * r, zone, d[0] * s, d[1] * s, d[2] * s, cue / STILL_SCALE_M)
        return f

    def _zone(self, x1, y1, z1, x2, y2, z2, cx, cy, cz) -> float:
        """``surgkit.systems.camera.models.gru.zone_measure`` on plain floats: the farther tool's radial
        fraction (:func:`surgkit.core.geometry.radial_fraction_fast`) from a camera at c looking from
        the keyhole, in units of ZONE_SCALE, capped at ZONE_MAX."""
        ux, uy, uz = cx - self._kx, cy - self._ky, cz - self._kz
        n = math.sqrt(ux * ux + uy * uy + uz * uz) or 1e-9
        ux, uy, uz = ux / n, uy / n, uz / n
        r1 = min(radial_fraction_fast(x1, y1, z1, cx, cy, cz, ux, uy, uz, ZONE_FX_OVER_W), ZONE_MAX)
        r2 = min(radial_fraction_fast(x2, y2, z2, cx, cy, cz, ux, uy, uz, ZONE_FX_OVER_W), ZONE_MAX)
        return max(0.0, r1, r2) / ZONE_SCALE

    def _axes(self, ex: float, ey: float, ez: float):
        """Insertion and the endoscope's axes (x, y, z world unit vectors) at ECM tip ``e``
        (plain-float twin of ``surgkit.systems.camera.models.gru._scope_axes``). The last answer is kept: a
        streaming tick asks twice for the same tip (input features, then the output step)."""
        if self._axes_last is not None and self._axes_last[0] == (ex, ey, ez):
            return self._axes_last[1]
        zx, zy, zz = ex - self._kx, ey - self._ky, ez - self._kz
        nz = math.sqrt(zx * zx + zy * zy + zz * zz) or 1e-9
        zx, zy, zz = zx / nz, zy / nz, zz / nz
        ax, ay, az = 1.0 - zx * zx, -zx * zy, -zx * zz  # world +x minus its part along z
        na = math.sqrt(ax * ax + ay * ay + az * az) or 1e-9
        ax, ay, az = ax / na, ay / na, az / na
        bx, by, bz = zy * az - zz * ay, zz * ax - zx * az, zx * ay - zy * ax  # z x x
        out = nz, (ax, ay, az), (bx, by, bz), (zx, zy, zz)
        self._axes_last = ((ex, ey, ez), out)
        return out

    def _cell(self, x, h, wih, whh, bih, bhh) -> None:
        """One GRU step in place on ``h`` (torch's gate order: reset, update, new)."""
        H, gi, gh, tmp = self.H, self._gi, self._gh, self._tmp
        np.dot(wih, x, out=gi)
        gi += bih
        np.dot(whh, h, out=gh)
        gh += bhh
        gi[:2 * H] += gh[:2 * H]
        _sigmoid_(gi[:2 * H])  # r, z
        n = gi[2 * H:]
        np.multiply(gi[:H], gh[2 * H:], out=tmp)
        n += tmp
        np.tanh(n, out=n)
        # h = (1 - z) * n + z * h = n + z * (h - n)
        np.subtract(h, n, out=tmp)
        tmp *= gi[H:2 * H]
        np.add(n, tmp, out=h)

    def _advance(self, f: np.ndarray) -> None:
        w = self.w
        self._cell(f, self._h0, self._wih0, self._whh0, self._bih0, self._bhh0)
        a = self._a
        np.dot(w["dense.weight"], f, out=a)
        a += w["dense.bias"]
        np.maximum(a, 0.0, out=a)
        a += self._h0  # Table 1 "add"
        self._cell(a, self._h1, self._wih1, self._whh1, self._bih1, self._bhh1)

    def _head(self, s: np.ndarray) -> np.ndarray:
        w, H, s2 = self.w, self.H, self._s2
        np.dot(w["dense_1.weight"], s, out=self._d1)
        self._d1 += w["dense_1.bias"]
        np.maximum(self._d1, 0.0, out=s2[:2 * H])
        s2[2 * H:] = s
        np.dot(w["dense_2.weight"], s2, out=self._d2)
        self._d2 += w["dense_2.bias"]
        np.maximum(self._d2, 0.0, out=s2[H:2 * H])  # [dense_2, gru_1] = s2[H:]
        np.dot(w["dense_3.weight"], s2[H:], out=self._d3)
        self._d3 += w["dense_3.bias"]
        np.maximum(self._d3, 0.0, out=self._d3)
        np.dot(w["dense_4.weight"], self._d3, out=self._y)
        self._y += w["dense_4.bias"]
        return self._y

    def step(self, obs: dict[str, Any]) -> np.ndarray:
        try:
            p1, p2 = obs["psm1_tip_m"], obs["psm2_tip_m"]
            x1, y1, z1 = float(p1[0]), float(p1[1]), float(p1[2])
            x2, y2, z2 = float(p2[0]), float(p2[1]), float(p2[2])
        except (KeyError, IndexError, TypeError, ValueError):
            _obs_xyz(obs, "psm1_tip_m"), _obs_xyz(obs, "psm2_tip_m")  # raises the clear error
            raise
        key = self.history_key if obs.get(self.history_key) is not None else "ecm_tip_m"
        e = obs.get(key)
        if e is not None:
            ecm_prev = _obs_xyz(obs, key)
        elif self.last is not None:
            ecm_prev = self.last
        else:
            raise SurgkitError("the GRU policy needs 'ecm_tip_m' on its first tick", field="ecm_tip_m")
        ex, ey, ez = float(ecm_prev[0]), float(ecm_prev[1]), float(ecm_prev[2])
        if self.mode == "streaming":
            f = self._features(x1, y1, z1, x2, y2, z2, ex, ey, ez)
            if not self._started:  # prime with the first row
                if self.frame == "camera_zone":  # its priming copies read as moving (models.gru.padding_rows)
                    cue = f[8]
                    f[8] = COLD_CUE_M / STILL_SCALE_M
                    for _ in range(self.cfg.window - 1):
                        self._advance(f)
                    f[8] = cue
                    self._advance(f)
                else:
                    for _ in range(self.cfg.window):
                        self._advance(f)
            else:
                self._advance(f)
            raw = self._head(self._h1)
        else:
            row = self._row
            row[:] = (x1, y1, z1, x2, y2, z2, ex, ey, ez)
            if not self._started:
                self._buf[:] = row
            else:
                self._buf[:-1] = self._buf[1:]
                self._buf[-1] = row
            with self._torch.inference_mode():
                z, _ = self.model.inputs(self._in)
                g, _ = self.model.gru(z)
                a = self._torch.relu(self.model.dense(z)) + g
                _, h1 = self.model.gru_1(a)
                raw = self.model.head(h1[0])[0].numpy()
        self._started = True
        d = raw.astype(np.float64) * self.cfg.out_scale_m
        if self.cfg.out_axes == "camera":  # the head's step is in the endoscope axes at ecm_prev
            _, xa, ya, za = self._axes(ex, ey, ez)
            u, v, w = float(d[0]), float(d[1]), float(d[2])
            d = np.array([u * xa[0] + v * ya[0] + w * za[0], u * xa[1] + v * ya[1] + w * za[1],
                          u * xa[2] + v * ya[2] + w * za[2]])
        out = ecm_prev + d if self.cfg.residual else d
        # held in the insertion range the teacher keeps (VIEW_INSERTION_RANGE_M): the ECM's joint
        # limit above, and below the 2 cm the scope needs to clear its cannula and see
        k = self._keyhole
        v = out - k
        ins = float(np.sqrt(v @ v))
        if ins > self._ins_hi:
            out = k + v * (self._ins_hi / ins)
        elif self._ins_lo > ins > 0.0:
            out = k + v * (self._ins_lo / ins)
        self.last = out
        return out


def _load(checkpoint: str | Path | None, name: str):
    from surgkit.models import checkpoint as ckpt

    if checkpoint is None:
        raise SurgkitError(f"the {name} controller needs a checkpoint (a run directory from 'surgkit train {name}')",
                           field="--checkpoint")
    payload = ckpt.load(checkpoint, expect_model=name)
    _, model = ckpt.build_model(payload)
    return model, payload


def dense_policy(checkpoint: str | Path | None = None, **kwargs: Any) -> DensePolicy:
    """Factory for CONTROLLERS["dense"]; extra keyword arguments (camera, keyhole, ...) are ignored."""
    model, payload = _load(checkpoint, "dense")
    return DensePolicy(model, payload)


def gru_policy(checkpoint: str | Path | None = None, mode: str = "streaming", history: str = "setpoint",
               **kwargs: Any) -> GRUPolicy:
    """Factory for CONTROLLERS["gru"]; ``mode`` is ``streaming`` (default) or ``windowed``, ``history``
    ``setpoint`` (default) or ``measured``."""
    model, payload = _load(checkpoint, "gru")
    return GRUPolicy(model, payload, mode=mode, history=history)


def from_checkpoint(checkpoint: str | Path, **kwargs: Any):
    """The matching policy for a dense or GRU checkpoint."""
    from surgkit.models import checkpoint as ckpt

    payload = ckpt.load(checkpoint, expect_model=("dense", "gru"))
    _, model = ckpt.build_model(payload)
    if payload["model"] == "dense":
        return DensePolicy(model, payload)
    return GRUPolicy(model, payload, mode=kwargs.get("mode", "streaming"), history=kwargs.get("history", "setpoint"))
