"""The learned drilling controllers as streaming policies: HECO and the VAE, from a checkpoint.

Both see only the side image (``obs["image"]``) and their own past commands; neither reads the
burr's measured position, the sensors or the privileged shell parameters.

- :class:`HecoPolicy`, tick t: the LSTM's input is eq. 8's conditioning, the encoder mean of the
  previous image z^q_{t-1}, the mean of z^q at the same phase of every earlier period and the
  previous command a_{t-1} (a_{-1} the stage's home); its output z^p_t gives the command
  a^p_t = a_{t-1} + d_std * head_p(mu_p) (the paper controls with a^p).  Then x_t is encoded
  for the next tick.  The LSTM's state is carried from tick to tick, as in training over
  whole sequences.
- :class:`VaePolicy`: a_t = head(mu_q(x_t)), no memory.

``max_ticks`` is not a policy limit: the closed loop's time limit ends a run.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from surgkit.core.errors import SurgkitError


def _load(checkpoint: str | Path | None, model: str):
    from surgkit.models import checkpoint as ck

    if checkpoint is None:
        raise SurgkitError(f"--controller {model} needs --checkpoint RUN (from 'surgkit train {model}')",
                           field="--checkpoint")
    payload = ck.load(checkpoint, expect_model=model)
    cfg, net = ck.build_model(payload)
    return cfg, net, payload


class HecoPolicy:
    """HECO in closed loop (see the module docstring)."""

    name = "heco"

    def __init__(self, checkpoint: str | Path | None, device: str = "cpu"):
        import torch

        self.torch = torch
        self.cfg, self.net, self.payload = _load(checkpoint, "heco")
        self.net.to(device)
        self.device = device
        self.T = int(self.cfg.period)
        self.reset()

    def reset(self) -> None:
        torch = self.torch
        D = self.cfg.z_dim
        self.t = 0
        self.state = None
        self.z_prev = torch.zeros(1, 1, D)
        self.phase_sum = torch.zeros(self.T, D)  # sum of z^q over earlier periods, per phase
        self.a_prev = self.net.a_start.detach().clone().view(1, 1, 3)
        self.latents: list[np.ndarray] = []

    def step(self, obs: dict[str, Any]) -> np.ndarray:
        torch = self.torch
        net, T, t = self.net, self.T, self.t
        with torch.no_grad():
            k = t // T  # earlier periods at this phase
            same = (self.phase_sum[t % T] / max(k, 1)).view(1, 1, -1)
            count = torch.tensor([k])
            inp = net.lstm_input(self.z_prev, same, count, self.a_prev)
            mu_p, _, self.state = net.dynamics(inp, self.state)
            a = net.act(net.head_p, mu_p, self.a_prev)
            img = torch.as_tensor(np.ascontiguousarray(obs["image"]))[None]
            mu_q, _ = net.encode(img)
        self.latents.append(mu_p.view(-1).numpy().copy())
        self.phase_sum[t % T] += mu_q.view(-1)
        self.z_prev = mu_q.view(1, 1, -1)
        self.a_prev = a
        self.t += 1
        return a.view(3).double().numpy()


class VaePolicy:
    """The VAE baseline in closed loop: the command from the current image alone."""

    name = "vae"

    def __init__(self, checkpoint: str | Path | None, device: str = "cpu"):
        import torch

        self.torch = torch
        self.cfg, self.net, self.payload = _load(checkpoint, "vae")
        self.latents: list[np.ndarray] = []

    def reset(self) -> None:
        self.latents = []

    def step(self, obs: dict[str, Any]) -> np.ndarray:
        torch = self.torch
        with torch.no_grad():
            mu, _ = self.net.encode(torch.as_tensor(np.ascontiguousarray(obs["image"]))[None])
            a = self.net.act(mu)
        self.latents.append(mu.view(-1).numpy().copy())
        return a.view(3).double().numpy()


def make_heco(*, seed: int = 0, cfg: Any = None, checkpoint: Any = None, **_: Any) -> HecoPolicy:
    """HECO from ``checkpoint`` (a ``surgkit train heco`` run)."""
    import torch

    torch.set_num_threads(1)
    return HecoPolicy(checkpoint)


def make_vae(*, seed: int = 0, cfg: Any = None, checkpoint: Any = None, **_: Any) -> VaePolicy:
    """The VAE baseline from ``checkpoint`` (a ``surgkit train vae`` run)."""
    import torch

    torch.set_num_threads(1)
    return VaePolicy(checkpoint)
