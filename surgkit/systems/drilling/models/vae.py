"""The VAE baseline of seed 003 (its ref. [4]): encoder to z, an FC action head and a decoder.

No periodic model and no memory: the action of tick t comes from the image of tick t alone,
a_t = a_mean + a_std * head(mu_q(x_t)), in metres (the training actions' mean and sd per axis).
The encoder, decoder and head are HECO's (:mod:`.blocks`, §III-C), so the two differ only in
what eq. 8 adds: the LSTM over z_{t-1}, the same phase of earlier periods and a_{t-1}.

Loss per frame, scaled as HECO's: L_z = KL[q(z | x) || N(0, I)] and L_x the Gaussian (sd 0.1)
negative log-likelihood of the image decoded from a sample of z, both per pixel; L_a the squared
error of the standardised action per axis.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from surgkit.systems.drilling.models.blocks import ActionHead, Decoder, Encoder, gauss_kl, image_terms, reparam, to_input


@dataclass
class Config:
    """The VAE's architecture.

    :param z_dim: latent size; :param filters: encoder and decoder filters (32);
    :param head_hidden: units of the FC action head.
    """

    z_dim: int = 16
    filters: int = 32
    head_hidden: int = 64


class Model(nn.Module):
    """The VAE controller; normalisation buffers set by the trainer."""

    def __init__(self, cfg: Config):
        super().__init__()
        self.cfg = cfg
        self.encoder = Encoder(cfg.z_dim, cfg.filters)
        self.decoder = Decoder(cfg.z_dim, cfg.filters)
        self.head = ActionHead(cfg.z_dim, cfg.head_hidden)
        self.register_buffer("a_mean", torch.zeros(3))
        self.register_buffer("a_std", torch.ones(3))

    def set_norm(self, a_mean, a_std, d_std=None, a_start=None) -> None:
        self.a_mean.copy_(torch.as_tensor(a_mean, dtype=torch.float32))
        self.a_std.copy_(torch.as_tensor(a_std, dtype=torch.float32))

    def encode(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.encoder(to_input(images))

    def act(self, mu_q: torch.Tensor) -> torch.Tensor:
        """The action in metres from the latent mean."""
        return self.a_mean + self.a_std * self.head(mu_q)

    def forward(self, images: torch.Tensor) -> dict[str, torch.Tensor]:
        """:param images: (M, 64, 64, 3) uint8 -> ``mu_q``, ``logvar_q``, ``a`` (M, 3) m, ``x_hat``."""
        mu, logvar = self.encode(images)
        return {"mu_q": mu, "logvar_q": logvar, "a": self.act(mu), "x_hat": self.decoder(reparam(mu, logvar))}

    def losses(self, out: dict, images: torch.Tensor, actions_m: torch.Tensor) -> dict[str, torch.Tensor]:
        zero = torch.zeros_like(out["mu_q"])
        l_z, l_x = image_terms(gauss_kl(out["mu_q"], out["logvar_q"], zero, zero), out["x_hat"], to_input(images))
        l_a = (((out["a"] - actions_m) / self.a_std) ** 2).mean()
        return {"loss": l_z + l_a + l_x, "l_z": l_z, "l_a": l_a, "l_x": l_x}
