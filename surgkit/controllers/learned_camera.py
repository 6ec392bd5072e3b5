"""The seed 000 camera networks as streaming Policies (``dense`` and ``gru``).

Observation per 100 Hz tick: ``psm1_tip_m`` and ``psm2_tip_m`` (3,), and
``ecm_tip_m`` (3,), the ECM tip as measured *before* this tick's command (that is,
ecm(t-1)). Output: the desired ECM tip (3,) in metres, same frame. The GRU needs
``ecm_tip_m`` on its first tick (a camera is always somewhere); afterwards, when
an observation lacks it, the policy feeds back its own last output.

GRU modes:

* ``streaming`` (default): carry both GRU states and run one step per tick with
  a hand-rolled float32 numpy cell (no torch call overhead). This is how the
  network was trained (state carried over, see ``surgkit.train.camera``).
* ``windowed``: keep the last 50 rows and re-run the whole window through torch
  each tick, as the paper did.

Neither is ever blind: on the first tick the history is primed with copies of
the first row (the same padding training used), so there is an output from tick
0, where the paper's GRU lost 72 frames filling its buffer.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ..errors import SurgkitError
from ..camera import KEYHOLE_M
from ..models.gru import REL_SCALE_M, STEP_SCALE_M


def _obs_xyz(obs: dict, key: str) -> np.ndarray:
    try:
        v = np.asarray(obs[key], dtype=np.float64).reshape(3)
    except KeyError:
        raise SurgkitError(f"observation has no {key!r}; it has {sorted(obs)}", field=key) from None
    except ValueError:
        raise SurgkitError(f"observation {key!r} must be 3 numbers (m)", field=key) from None
    return v


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 0.5 * (np.tanh(0.5 * x) + 1.0)  # = 1 / (1 + exp(-x)), without overflow warnings


class DensePolicy:
    """seed 000 §3.3: the two tool tips at t -> the ECM tip at t, numpy float32 forward pass."""

    name = "dense"

    def __init__(self, model, payload: dict | None = None):
        self.payload = payload or {}
        sd = {k: v.detach().cpu().numpy().astype(np.float32) for k, v in model.state_dict().items()}
        self.in_mean, self.in_std = sd["in_mean"], sd["in_std"]
        self.out_mean, self.out_std = sd["out_mean"], sd["out_std"]
        self.layers = [(sd[f"net.{i}.weight"], sd[f"net.{i}.bias"]) for i in range(0, 2 * model.cfg.n_hidden_layers + 1, 2)]
        self._x = np.zeros(6, dtype=np.float32)

    def reset(self) -> None:
        pass

    def predict(self, x: np.ndarray) -> np.ndarray:
        """(..., 6) tool tips -> (..., 3) ECM tips (m)."""
        h = (np.asarray(x, np.float32) - self.in_mean) / self.in_std
        for i, (w, b) in enumerate(self.layers):
            h = h @ w.T + b
            if i < len(self.layers) - 1:
                np.maximum(h, 0.0, out=h)
        return h * self.out_std + self.out_mean

    def step(self, obs: dict[str, Any]) -> np.ndarray:
        self._x[:3] = _obs_xyz(obs, "psm1_tip_m")
        self._x[3:] = _obs_xyz(obs, "psm2_tip_m")
        return self.predict(self._x).astype(np.float64)


class GRUPolicy:
    """seed 000 §3.4 / Table 1 GRU as a per-tick policy, ``streaming`` or ``windowed``."""

    name = "gru"

    def __init__(self, model, payload: dict | None = None, mode: str = "streaming"):
        from ..models.gru import numpy_weights

        if mode not in ("streaming", "windowed"):
            raise SurgkitError(f"unknown GRU mode {mode!r}; choose streaming or windowed", field="mode")
        self.mode = mode
        self.payload = payload or {}
        self.model = model.eval()
        self.cfg = model.cfg
        w = numpy_weights(model)
        self.w = w
        H = self.cfg.hidden
        self.H = H
        self._row = np.zeros(9, dtype=np.float32)
        self._buf = np.zeros((self.cfg.window, 9), dtype=np.float32)
        self._h0 = np.zeros(H, dtype=np.float32)
        self._h1 = np.zeros(H, dtype=np.float32)
        self._zp = None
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
        self._zp = None
        self._started = False
        self.last = None

    # -- one step of the hand-rolled network (torch's gate order: reset, update, new)
    @staticmethod
    def _gru_cell(x, h, wih, whh, bih, bhh, H):
        gi = wih @ x + bih
        gh = whh @ h + bhh
        r = _sigmoid(gi[:H] + gh[:H])
        z = _sigmoid(gi[H:2 * H] + gh[H:2 * H])
        n = np.tanh(gi[2 * H:] + r * gh[2 * H:])
        return n + z * (h - n)  # (1 - z) * n + z * h

    def _advance(self, x: np.ndarray) -> None:
        w, H = self.w, self.H
        if self.cfg.input_frame != "absolute":
            prev = x if self._zp is None else self._zp
            self._zp = x.copy()
            e = x[6:9]
            r1, r2, de = x[:3] - e, x[3:6] - e, e - prev[6:9]
            if self.cfg.input_frame == "camera_axes":
                z = e - KEYHOLE_M
                z = z / max(np.linalg.norm(z), 1e-9)
                xa = np.array([1.0, 0.0, 0.0]) - z[0] * z
                xa = xa / max(np.linalg.norm(xa), 1e-9)
                R = np.stack([xa, np.cross(z, xa), z])  # rows: the camera axes in world coordinates
                r1, r2, de = R @ r1, R @ r2, R @ de
            f = np.concatenate([r1 / REL_SCALE_M, r2 / REL_SCALE_M, de / STEP_SCALE_M])
            x = ((f - w["in_mean"]) / w["in_std"]).astype(np.float32)
        self._h0 = self._gru_cell(x, self._h0, w["gru.weight_ih_l0"], w["gru.weight_hh_l0"],
                                  w["gru.bias_ih_l0"], w["gru.bias_hh_l0"], H)
        a = np.maximum(w["dense.weight"] @ x + w["dense.bias"], 0.0) + self._h0  # Table 1 "add"
        self._h1 = self._gru_cell(a, self._h1, w["gru_1.weight_ih_l0"], w["gru_1.weight_hh_l0"],
                                  w["gru_1.bias_ih_l0"], w["gru_1.bias_hh_l0"], H)

    def _head(self, s: np.ndarray) -> np.ndarray:
        w = self.w
        d1 = np.maximum(w["dense_1.weight"] @ s + w["dense_1.bias"], 0.0)
        d2 = np.maximum(w["dense_2.weight"] @ np.concatenate([d1, s]) + w["dense_2.bias"], 0.0)
        d3 = np.maximum(w["dense_3.weight"] @ np.concatenate([d2, s]) + w["dense_3.bias"], 0.0)
        return w["dense_4.weight"] @ d3 + w["dense_4.bias"]

    def step(self, obs: dict[str, Any]) -> np.ndarray:
        p1, p2 = _obs_xyz(obs, "psm1_tip_m"), _obs_xyz(obs, "psm2_tip_m")
        if "ecm_tip_m" in obs and obs["ecm_tip_m"] is not None:
            ecm_prev = _obs_xyz(obs, "ecm_tip_m")
        elif self.last is not None:
            ecm_prev = self.last
        else:
            raise SurgkitError("the GRU policy needs 'ecm_tip_m' on its first tick", field="ecm_tip_m")
        row = self._row
        row[:3], row[3:6], row[6:] = p1, p2, ecm_prev
        if self.mode == "streaming":
            for _ in range(self.cfg.window if not self._started else 1):  # prime with the first row
                self._advance(row)
            raw = self._head(self._h1)
        else:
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
        out = ecm_prev + d if self.cfg.residual else d
        self.last = out
        return out


def _load(checkpoint: str | Path | None, name: str):
    from ..train import checkpoint as ckpt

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


def gru_policy(checkpoint: str | Path | None = None, mode: str = "streaming", **kwargs: Any) -> GRUPolicy:
    """Factory for CONTROLLERS["gru"]; ``mode`` is ``streaming`` (default) or ``windowed``."""
    model, payload = _load(checkpoint, "gru")
    return GRUPolicy(model, payload, mode=mode)


def from_checkpoint(checkpoint: str | Path, **kwargs: Any):
    """The matching policy for a dense or GRU checkpoint."""
    from ..train import checkpoint as ckpt

    payload = ckpt.load(checkpoint, expect_model=("dense", "gru"))
    _, model = ckpt.build_model(payload)
    if payload["model"] == "dense":
        return DensePolicy(model, payload)
    return GRUPolicy(model, payload, mode=kwargs.get("mode", "streaming"))
