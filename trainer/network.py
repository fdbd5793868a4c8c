"""The trained object: the regressor phi, plus (latent mode) the shape encoder and its prior."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from .latent import DataEndProjection, PointNetEncoder, build_prior, gaussian_log_prob, kl_divergence, reparameterize
from .model import ModelConfig, build_model


class DDMNetwork(nn.Module):
    """forward(x (B, N, 3), t (B,), x_data (B, M, 3) | None) -> (phi (B, N, 3), kl (B,)).

    phi is the raw network output; what it means (a scaled offset, an epsilon) is the step
    rule's business (:mod:`trainer.schedules`).  With conditioning 'latent', x_data (the target
    shape) is encoded to q(z | x_data), z is drawn by reparameterisation and fed to phi; kl is
    KL(q || prior) (closed form for N(0, I), a one-sample estimate for the flow prior).  With
    'none', kl is zero and x_data unused.  With latent_codes 'projection' the encoder is
    :class:`~trainer.latent.DataEndProjection` and x_data is the shape's DDK data end (V, 3) in
    the template's vertex order instead of its target points: `code_input` names the batch key.
    """

    def __init__(self, config: ModelConfig, prior: str = "normal"):
        super().__init__()
        self.config = config
        self.prior_kind = prior
        self.regressor = build_model(config)
        self.latent = config.conditioning == "latent"
        self.standard_kl = False  # training only: KL to N(0, I) whatever the prior (staged schedule)
        self.code_input = "x_end" if config.latent_codes == "projection" else "x_data"
        if self.latent:
            if config.latent_codes == "projection":
                self.encoder = DataEndProjection(config.n_vertices, config.latent_dim)
            else:
                # The tiny size is for CPUs: a narrower encoder (the full one costs as much as phi).
                widths = (3, 64, 128, 256) if config.size == "tiny" else (3, 128, 128, 256, 512)
                self.encoder = PointNetEncoder(config.latent_dim, widths)
            self.prior = build_prior(prior, config.latent_dim, config.prior_layers, config.prior_hidden)

    def encode(self, x_data: Tensor, generator: torch.Generator | None = None, sample: bool = True) -> tuple[Tensor, Tensor]:
        mu, logvar = self.encoder(x_data)
        z = reparameterize(mu, logvar, generator) if sample else mu
        # the staged schedule regularises toward N(0, I) and fits the flow prior afterwards
        if self.prior_kind == "normal" or self.standard_kl:
            kl = kl_divergence(mu, logvar)
        else:
            kl = gaussian_log_prob(z, mu, logvar) - self.prior.log_prob(z)
        return z, kl

    def forward(self, x: Tensor, t: Tensor, x_data: Tensor | None = None,
                generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
        if not self.latent:
            return self.regressor(x, t), x.new_zeros(x.shape[0])
        if x_data is None:
            raise ValueError("latent conditioning needs x_data (the target shape) during training")
        z, kl = self.encode(x_data, generator)
        return self.regressor(x, t, z), kl

    def phi(self, z: Tensor | None = None):
        """The network as a function of (x_in, t) for a fixed z: what a step rule calls."""
        return lambda x, t: self.regressor(x, t, z)
