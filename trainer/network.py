"""The trained object: the regressor phi, plus (latent mode) the shape encoder and its prior."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from .latent import PointNetEncoder, build_prior, gaussian_log_prob, kl_divergence, reparameterize
from .model import ModelConfig, build_model


class DDMNetwork(nn.Module):
    """forward(x (B, N, 3), t (B,), x_data (B, M, 3) | None) -> (offset (B, N, 3), kl (B,)).

    With conditioning 'latent', x_data (the target shape) is encoded to q(z | x_data), z is drawn
    by reparameterisation and fed to phi; kl is KL(q || prior) (closed form for N(0, I), a
    one-sample estimate for the flow prior).  With 'none', kl is zero and x_data unused.
    """

    def __init__(self, config: ModelConfig, prior: str = "normal"):
        super().__init__()
        self.config = config
        self.prior_kind = prior
        self.regressor = build_model(config)
        # phi predicts the offset in units of the data's typical step (set by `fit` from the
        # store), so its output and the loss are O(1) whatever the shape scale and interval.
        self.register_buffer("offset_scale", torch.tensor(1.0))
        self.latent = config.conditioning == "latent"
        if self.latent:
            # The tiny size is for CPUs: a narrower encoder (the full one costs as much as phi).
            widths = (3, 64, 128, 256) if config.size == "tiny" else (3, 128, 128, 256, 512)
            self.encoder = PointNetEncoder(config.latent_dim, widths)
            self.prior = build_prior(prior, config.latent_dim)

    def encode(self, x_data: Tensor, generator: torch.Generator | None = None, sample: bool = True) -> tuple[Tensor, Tensor]:
        mu, logvar = self.encoder(x_data)
        z = reparameterize(mu, logvar, generator) if sample else mu
        if self.prior_kind == "normal":
            kl = kl_divergence(mu, logvar)
        else:
            kl = gaussian_log_prob(z, mu, logvar) - self.prior.log_prob(z)
        return z, kl

    def forward(self, x: Tensor, t: Tensor, x_data: Tensor | None = None,
                generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
        if not self.latent:
            return self.offset_scale * self.regressor(x, t), x.new_zeros(x.shape[0])
        if x_data is None:
            raise ValueError("latent conditioning needs x_data (the target shape) during training")
        z, kl = self.encode(x_data, generator)
        return self.offset_scale * self.regressor(x, t, z), kl

    def step(self, x: Tensor, t: Tensor, z: Tensor | None = None) -> Tensor:
        """One reverse step at inference: x + phi(x, t[, z])."""
        return x + self.offset_scale * self.regressor(x, t, z)
