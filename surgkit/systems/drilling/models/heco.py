"""HECO, helical control in latent space (seed 003 §III, Fig. 3, eq. 8, Algorithm 1).

Four networks (§III-C):

- the **encoder** (:class:`~.blocks.Encoder`): image x_t -> q(z_t | x_t) = N(mu_q, sigma_q);
- the **LSTM**, the state dynamics p(z_t | z_{t-1}, z_{t-T}, z_{t-2T}, ..., a_{t-1}) of eq. 3 and
  eq. 8 (with t counted over the whole episode, t + iT in the paper's notation): its input at
  tick t is :func:`eq8_inputs`' ``[z_{t-1}, mean_k z_{t-kT}, 1{t >= T}, a_{t-1}]``, the encoder's
  means of the previous tick and of the same phase in *every* earlier period, and the previous
  action; its output is the mean and log-variance of z^p_t;
- the **decoder** (:class:`~.blocks.Decoder`): z^p_t -> x_hat_t (Algorithm 1, line 9);
- two **FC controller heads**: a^q_t from z^q_t and a^p_t from z^p_t (line 8); a^p drives the
  robot, as the paper reports.

The heads predict the step from the previous action, a_t = a_{t-1} + d_std * head(z), in units
of the training steps' standard deviation per axis: a_{t-1} is what eq. 8 conditions on, and
a step makes holding a position the zero output.  The LSTM sees a_{t-1} as an absolute
position, standardised by the training actions' mean and sd, so the learned step can pull a
drifting burr back onto the helix.

Loss, eq. 8 per tick, J = L_z + L_a + L_x:

- L_z = KL[q(z_t | x_t) || p(z_t | z_{t-1}, z_{t-kT}, a_{t-1})], summed over z;
- L_x = -E_q[log p(x_t | z_t)] for a Gaussian of sd 0.1 per pixel, of the image decoded from a
  sample of z^p_t; L_z and L_x are divided by the pixels of a frame, so that they make the
  negative ELBO per pixel (:func:`~.blocks.image_terms`);
- L_a = KL[q(a_t | z_t) || p(a_t | z_t)] with both of fixed variance: the squared error of each
  head against the demonstrated step (normalised), per axis, for a^q and a^p.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from surgkit.systems.drilling.models.blocks import (ActionHead, Decoder, Encoder, gauss_kl, image_terms, reparam,
                                                   to_input)


@dataclass
class Config:
    """HECO's architecture.

    :param z_dim: latent size.
    :param hidden: LSTM units.
    :param period: T, ticks per revolution of the helix; 0 (the default) has the trainer take it
        from the demonstrations (:func:`surgkit.systems.drilling.data.estimate_period`).
    :param filters: encoder and decoder filters (§III-C: 32).
    :param head_hidden: units of each FC controller head.
    """

    z_dim: int = 16
    hidden: int = 128
    period: int = 0
    filters: int = 32
    head_hidden: int = 64


def eq8_inputs(z: torch.Tensor, T: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """What eq. 8 conditions z_t on, for every t of a sequence at once.

    :param z: (B, N, D) latent means z_0 .. z_{N-1}.
    :param T: the period.
    :returns: ``prev`` (B, N, D): z_{t-1} (zeros at t = 0); ``same_phase`` (B, N, D): the mean of
        z_{t-T}, z_{t-2T}, ... over every earlier period (zeros for t < T); ``count`` (N,): how
        many earlier periods that mean is over, floor(t / T).
    """
    B, N, D = z.shape
    prev = torch.cat([z.new_zeros(B, 1, D), z[:, :-1]], dim=1)
    P = -(-N // T)  # periods, the last one padded
    zp = torch.cat([z, z.new_zeros(B, P * T - N, D)], dim=1).view(B, P, T, D)
    csum = zp.cumsum(dim=1)  # csum[:, p, phase] = sum of z at this phase over periods 0..p
    earlier = torch.cat([z.new_zeros(B, 1, T, D), csum[:, :-1]], dim=1).reshape(B, P * T, D)[:, :N]
    count = torch.div(torch.arange(N, device=z.device), T, rounding_mode="floor")
    same = earlier / count.clamp_min(1).to(z.dtype)[None, :, None]
    return prev, same, count


class Model(nn.Module):
    """HECO; see the module docstring.  Normalisation buffers are set by the trainer."""

    def __init__(self, cfg: Config):
        super().__init__()
        self.cfg = cfg
        D = cfg.z_dim
        self.encoder = Encoder(D, cfg.filters)
        self.decoder = Decoder(D, cfg.filters)
        self.lstm = nn.LSTM(2 * D + 1 + 3, cfg.hidden, batch_first=True)
        self.prior = nn.Linear(cfg.hidden, 2 * D)
        self.head_q = ActionHead(D, cfg.head_hidden)
        self.head_p = ActionHead(D, cfg.head_hidden)
        self.register_buffer("a_mean", torch.zeros(3))
        self.register_buffer("a_std", torch.ones(3))
        self.register_buffer("d_std", torch.ones(3))
        self.register_buffer("a_start", torch.zeros(3))  # a_{-1}: the stage's home, where every run starts

    def set_norm(self, a_mean, a_std, d_std, a_start) -> None:
        for name, v in (("a_mean", a_mean), ("a_std", a_std), ("d_std", d_std), ("a_start", a_start)):
            getattr(self, name).copy_(torch.as_tensor(v, dtype=torch.float32))

    # -- pieces the policy runs tick by tick
    def encode(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """uint8 images (..., 64, 64, 3) -> (mu_q, logvar_q), (M, z_dim)."""
        return self.encoder(to_input(images))

    def lstm_input(self, prev: torch.Tensor, same: torch.Tensor, count: torch.Tensor, a_prev_m: torch.Tensor):
        """(B, N, 2 D + 4): eq. 8's conditioning, the action standardised."""
        flag = (count > 0).to(prev.dtype)
        flag = flag.expand(prev.shape[0], -1)[..., None] if flag.dim() == 1 else flag[..., None]
        a = (a_prev_m - self.a_mean) / self.a_std
        return torch.cat([prev, same, flag, a], dim=-1)

    def dynamics(self, inp: torch.Tensor, state=None):
        """LSTM over the conditioning -> (mu_p, logvar_p, state)."""
        h, state = self.lstm(inp, state)
        mu, logvar = self.prior(h).chunk(2, dim=-1)
        return mu, logvar.clamp(-12.0, 6.0), state

    def act(self, head: nn.Module, z: torch.Tensor, a_prev_m: torch.Tensor) -> torch.Tensor:
        """a_t = a_{t-1} + d_std * head(z), metres."""
        return a_prev_m + self.d_std * head(z)

    # -- training
    def sequence_losses(self, z_in: torch.Tensor, a_prev_m: torch.Tensor, actions_m: torch.Tensor,
                        mask: torch.Tensor, fresh: dict | None, huber: float = 0.0) -> dict[str, torch.Tensor]:
        """Eq. 8's three terms over sequences, and their sum ``loss``.

        :param z_in: (B, N, D) encoder means z^q of every tick (the trainer's cache of them, with the
            frames encoded in this step spliced in, so their gradient reaches the encoder).
        :param a_prev_m: (B, N, 3) a_{t-1} (a_{-1} the start); ``actions_m`` (B, N, 3) a_t, metres.
        :param mask: (B, N) true on real ticks (sequences are padded to one length).
        :param fresh: the frames encoded with gradients: ``b``, ``t`` (M,) positions, ``mu``,
            ``logvar`` (M, D) and ``x`` (M, 3, 64, 64) their images in [0, 1]; None: only the
            dynamics and a^p are trained (L_a's a^p part).
        :param huber: > 0: L_a is the Huber loss of that width (in step sds) instead of the squared
            error, so that a few very large steps (the approach) cannot swamp the helix's small ones.
        """
        m = mask.to(z_in.dtype)
        n = m.sum().clamp_min(1.0)
        prev, same, count = eq8_inputs(z_in, self.cfg.period)
        mu_p, logvar_p, _ = self.dynamics(self.lstm_input(prev, same, count, a_prev_m))
        d_true = (actions_m - a_prev_m) / self.d_std

        def err(pred, target):  # per tick, mean over the axes
            if huber > 0:
                return nn.functional.huber_loss(pred, target, reduction="none", delta=huber).mean(-1) * 2.0  # r^2 below the width
            return ((pred - target) ** 2).mean(-1)

        l_ap = (err(self.head_p(mu_p), d_true) * m).sum() / n
        zero = l_ap.new_zeros(())
        out = {"l_z": zero, "l_a": l_ap, "l_x": zero}
        if fresh is not None:
            b, t = fresh["b"], fresh["t"]
            mp, lp = mu_p[b, t], logvar_p[b, t]
            out["l_z"], out["l_x"] = image_terms(gauss_kl(fresh["mu"], fresh["logvar"], mp, lp),
                                                 self.decoder(reparam(mp, lp)), fresh["x"])
            out["l_a"] = l_ap + err(self.head_q(fresh["mu"]), d_true[b, t]).mean()
        out["loss"] = out["l_z"] + out["l_a"] + out["l_x"]
        out["mu_p"] = mu_p
        return out

    def forward(self, images: torch.Tensor, a_prev_m: torch.Tensor, actions_m: torch.Tensor,
                mask: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Eq. 8 over whole sequences, every frame encoded: (B, N, 64, 64, 3) uint8 images,
        (B, N, 3) a_{t-1} and a_t in metres -> the losses of :meth:`sequence_losses` and ``mu_p``."""
        B, N = images.shape[:2]
        mask = torch.ones(B, N, dtype=torch.bool, device=images.device) if mask is None else mask
        mu, logvar = self.encode(images)
        b, t = torch.nonzero(mask, as_tuple=True)
        mu, logvar = mu.view(B, N, -1), logvar.view(B, N, -1)
        x = to_input(images).view(B, N, 3, *images.shape[-3:-1])
        fresh = {"b": b, "t": t, "mu": mu[b, t], "logvar": logvar[b, t], "x": x[b, t]}
        return self.sequence_losses(mu, a_prev_m, actions_m, mask, fresh)
