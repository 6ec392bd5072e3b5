"""The parts HECO and the VAE share (seed 003 §III-C): image encoder, decoder, action head, losses.

- :class:`Encoder`: a CNN of two layers, 32 filters of 3 x 3, stride 1, each with a ReLU, on the
  64 x 64 x 3 image, then one linear layer to the mean and log-variance of ``z^q`` (§III-C).
- :class:`Decoder`: a fully connected layer, then two transposed convolutions of 3 x 3,
  stride 1 (32 filters, then the 3 colour channels) with a ReLU between, back to 64 x 64 x 3
  (§III-C); a sigmoid keeps the image in [0, 1].
- :class:`ActionHead`: the FC controller network, z -> 3 numbers.
- :func:`gauss_kl`: KL divergence of two diagonal Gaussians, the form both KL terms of eq. 8 take.
"""
from __future__ import annotations

import torch
from torch import nn

IMAGE_PX = 64


class Encoder(nn.Module):
    """x (B, 3, 64, 64) in [0, 1] -> (mu, logvar) of z^q, each (B, z_dim)."""

    def __init__(self, z_dim: int, filters: int = 32, px: int = IMAGE_PX):
        super().__init__()
        self.conv = nn.Sequential(nn.Conv2d(3, filters, 3, 1), nn.ReLU(), nn.Conv2d(filters, filters, 3, 1), nn.ReLU())
        self.side = px - 4  # two valid 3 x 3 convolutions at stride 1
        self.fc = nn.Linear(filters * self.side * self.side, 2 * z_dim)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.fc(self.conv(x).flatten(1))
        mu, logvar = h.chunk(2, dim=-1)
        return mu, logvar.clamp(-12.0, 6.0)


class Decoder(nn.Module):
    """z (B, z_dim) -> x_hat (B, 3, 64, 64) in [0, 1]."""

    def __init__(self, z_dim: int, filters: int = 32, px: int = IMAGE_PX):
        super().__init__()
        self.filters, self.side = filters, px - 4
        self.fc = nn.Linear(z_dim, filters * self.side * self.side)
        self.deconv = nn.Sequential(nn.ConvTranspose2d(filters, filters, 3, 1), nn.ReLU(),
                                    nn.ConvTranspose2d(filters, 3, 3, 1))

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        h = torch.relu(self.fc(z)).view(-1, self.filters, self.side, self.side)
        return torch.sigmoid(self.deconv(h))


class ActionHead(nn.Module):
    """The FC controller: z -> 3 action numbers (normalised; the model says in which units)."""

    def __init__(self, z_dim: int, hidden: int = 64):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(z_dim, hidden), nn.ReLU(), nn.Linear(hidden, 3))

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.net(z)


def gauss_kl(mu_q: torch.Tensor, logvar_q: torch.Tensor, mu_p: torch.Tensor, logvar_p: torch.Tensor) -> torch.Tensor:
    """KL[N(mu_q, e^logvar_q) || N(mu_p, e^logvar_p)] summed over the last axis."""
    return 0.5 * (logvar_p - logvar_q + (logvar_q.exp() + (mu_q - mu_p) ** 2) / logvar_p.exp() - 1.0).sum(-1)


SIGMA_X = 0.1  # sd of the Gaussian p(x | z) of a pixel (images in [0, 1])


def image_terms(kl_sum: torch.Tensor, x_hat: torch.Tensor, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(L_z, L_x) per pixel: the frame's KL (summed over z) and -log p(x | z) (Gaussian, sd SIGMA_X,
    up to a constant), both divided by the pixels of a frame, so that L_z + L_x is the negative
    ELBO per pixel; means over the frames."""
    n_pix = x[0].numel()
    l_z = kl_sum.mean() / n_pix
    l_x = ((x_hat - x) ** 2).mean() / (2 * SIGMA_X ** 2)
    return l_z, l_x


def to_input(images: torch.Tensor) -> torch.Tensor:
    """uint8 (..., H, W, 3) -> float (N, 3, H, W) in [0, 1]."""
    x = images.reshape(-1, *images.shape[-3:]).permute(0, 3, 1, 2)
    return x.float() / 255.0


def reparam(mu: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
    """A sample of N(mu, e^logvar) through the reparameterisation trick."""
    return mu + torch.randn_like(mu) * (0.5 * logvar).exp()
