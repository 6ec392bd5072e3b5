"""The reaching policy as a plain torch module: the DDPG actor, rebuilt from weights alone.

seed 002 §2.2.1: the deterministic policy is an MLP with ReLU hidden layers whose output is
bounded (tanh) "in consideration of the actuator limits". stable-baselines3's DDPG actor for a
``Dict`` observation flattens and concatenates the keys in the space's order (``achieved_goal``,
``desired_goal``, ``observation``) and feeds ``mu``, a ``Sequential`` of Linear/ReLU ending in
Linear/Tanh. :class:`Model` has the same ``Sequential`` (same state-dict keys), so the trained
actor's weights load into it directly and the checkpoint never needs SB3's pickled zip. The
observation statistics of SB3's ``VecNormalize`` (HER's input normaliser, [21]) travel as two
buffers of the module and are applied inside ``forward``, so the module takes raw observations.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

MODEL_NAME = "reach_actor"
OBS_KEYS = ("achieved_goal", "desired_goal", "observation")


@dataclass
class Config:
    """The actor's shape.

    :param in_dims: sizes of the observation keys, in ``obs_keys`` order.
    :param obs_keys: the ``Dict`` keys, concatenated in this order.
    :param hidden: units of each hidden layer (Table 1: 2-4 layers of 128-512).
    :param act_dim: action size (a Cartesian delta, 3).
    :param clip_obs: observations are standardised with the running mean and variance of SB3's
        ``VecNormalize`` (buffers ``obs_mean``/``obs_var``) and clipped to +-clip_obs; 0: raw input.
    :param norm_eps: the epsilon of that standardisation.
    """

    in_dims: list[int] = field(default_factory=lambda: [3, 3, 18])
    obs_keys: list[str] = field(default_factory=lambda: list(OBS_KEYS))
    hidden: list[int] = field(default_factory=lambda: [256, 256])
    act_dim: int = 3
    clip_obs: float = 0.0
    norm_eps: float = 1e-8


class Model(nn.Module):
    """The actor MLP: flat observation -> action in [-1, 1]^act_dim."""

    def __init__(self, cfg: Config):
        super().__init__()
        self.cfg = cfg
        layers: list[nn.Module] = []
        width = sum(cfg.in_dims)
        for h in cfg.hidden:
            layers += [nn.Linear(width, h), nn.ReLU()]
            width = h
        layers += [nn.Linear(width, cfg.act_dim), nn.Tanh()]
        self.mu = nn.Sequential(*layers)
        self.register_buffer("obs_mean", torch.zeros(sum(cfg.in_dims)))
        self.register_buffer("obs_var", torch.ones(sum(cfg.in_dims)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Action for raw (unnormalised) flat observations."""
        if self.cfg.clip_obs > 0:  # as VecNormalize.normalize_obs
            x = torch.clamp((x - self.obs_mean) / torch.sqrt(self.obs_var + self.cfg.norm_eps),
                            -self.cfg.clip_obs, self.cfg.clip_obs)
        return self.mu(x)

    def flat(self, obs: dict) -> torch.Tensor:
        """The ``Dict`` observation (single or batched numpy arrays) as one float tensor."""
        parts = [np.asarray(obs[k], dtype=np.float32).reshape(-1, d) for k, d in zip(self.cfg.obs_keys, self.cfg.in_dims)]
        return torch.from_numpy(np.concatenate(parts, axis=1))

    @torch.no_grad()
    def act(self, obs: dict) -> np.ndarray:
        """Deterministic action for one observation (shape (act_dim,)) or a batch."""
        a = self(self.flat(obs)).numpy()
        return a[0] if np.asarray(obs[self.cfg.obs_keys[0]]).ndim == 1 else a


def from_sb3(sb3_model) -> tuple[Config, dict]:
    """``(Config, state_dict)`` of a trained SB3 DDPG's actor and its ``VecNormalize`` statistics.

    Tensors are copied; nothing is pickled.
    """
    space = sb3_model.observation_space
    keys = list(space.spaces)
    dims = [int(np.prod(space[k].shape)) for k in keys]
    hidden = [m.out_features for m in sb3_model.actor.mu if isinstance(m, nn.Linear)][:-1]
    norm = sb3_model.get_vec_normalize_env()
    cfg = Config(in_dims=dims, obs_keys=keys, hidden=hidden, act_dim=int(np.prod(sb3_model.action_space.shape)),
                 clip_obs=float(norm.clip_obs) if norm is not None and norm.norm_obs else 0.0,
                 norm_eps=float(norm.epsilon) if norm is not None else 1e-8)
    state = {f"mu.{k}": v.detach().cpu().clone() for k, v in sb3_model.actor.mu.state_dict().items()}
    mean, var = np.zeros(sum(dims)), np.ones(sum(dims))
    if cfg.clip_obs > 0:
        mean = np.concatenate([np.asarray(norm.obs_rms[k].mean).reshape(-1) for k in keys])
        var = np.concatenate([np.asarray(norm.obs_rms[k].var).reshape(-1) for k in keys])
    state["obs_mean"] = torch.as_tensor(mean, dtype=torch.float32)
    state["obs_var"] = torch.as_tensor(var, dtype=torch.float32)
    return cfg, state


def load(run: str | Path) -> tuple[Model, dict]:
    """The actor of a reach run (directory or ``model.pt``), and the checkpoint's ``extra``.

    :raises SurgkitError: one line for a missing, corrupt or pickled file, or one of another kind.
    """
    from surgkit.models import checkpoint

    payload = checkpoint.load(run, expect_model=MODEL_NAME)
    _, model = checkpoint.build_model(payload)
    return model, payload.get("extra") or {}
