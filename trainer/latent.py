"""Shape-latent conditioning for the "latent" mode (the paper follows DPM3D, Luo & Hu 2021).

A PointNet encoder gives a Gaussian posterior q(z | x) = N(mu, diag(exp(logvar))); training
samples z by reparameterisation and the regressor is conditioned on it. New shapes are
generated from z drawn from a prior, either N(0, I) or a RealNVP normalizing flow.

Shape letters: B batch, N points, D latent dimension.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from data_specs.spec import PRIORS

from .shape_basis import project_codes

__all__ = [
    "PRIORS",
    "PointNetEncoder",
    "DataEndProjection",
    "reparameterize",
    "kl_divergence",
    "gaussian_log_prob",
    "StandardNormalPrior",
    "AffineCoupling",
    "FlowPrior",
    "build_prior",
]

_LOG_2PI = math.log(2 * math.pi)


class PointNetEncoder(nn.Module):
    """PointNet posterior encoder: x (B, N, 3) -> (mu, logvar), each (B, D).

    Shared per-point MLP 3 -> 128 -> 128 -> 256 -> 512 (`widths`), max-pool over points, then two
    MLP heads 512 -> 256 -> 128 -> D. No batch norm, so one shape's code never depends on the
    other shapes in its batch (and train/eval behave the same).
    """

    def __init__(self, latent_dim: int, widths: tuple[int, ...] = (3, 128, 128, 256, 512)):
        super().__init__()
        self.latent_dim = latent_dim
        layers: list[nn.Module] = []
        for a, b in zip(widths[:-1], widths[1:]):
            layers += [nn.Linear(a, b), nn.ReLU()]
        self.point_mlp = nn.Sequential(*layers[:-1])  # no activation before the max-pool
        self.mu_head = _head(widths[-1], latent_dim)
        self.logvar_head = _head(widths[-1], latent_dim)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        g = self.point_mlp(x).amax(dim=1)  # (B, 512)
        return self.mu_head(g), self.logvar_head(g)


class DataEndProjection(nn.Module):
    """Posterior of the "projection" codes: a DDK data end (B, V, 3), in the template's vertex
    order, -> (mu, logvar), each (B, D).

    mu is the data end's standardised coefficients on fixed principal directions
    (:meth:`trainer.shape_basis.ShapeBasis.projection`, set with `set_projection`; zero until
    then); logvar is one learned width per coordinate, shared by every shape.  The map is exact
    and linear, so every training shape's code is what a linear shape model gives it, whatever a
    point-cloud encoder could learn to read off its points (`python -m bench.code_regression`
    measures how much of them a tiny PointNet regresses on held-out shapes).  It needs the data end, so it encodes only
    shapes the DDK has deformed the template to.
    """

    def __init__(self, n_vertices: int, latent_dim: int, initial_std: float = 0.1):
        super().__init__()
        self.latent_dim = latent_dim
        self.register_buffer("offset", torch.zeros(n_vertices, 3))
        self.register_buffer("axes", torch.zeros(latent_dim, n_vertices, 3))
        self.logvar = nn.Parameter(torch.full((latent_dim,), 2.0 * math.log(initial_std)))

    @torch.no_grad()
    def set_projection(self, offset: Tensor, axes: Tensor) -> None:
        """offset (V, 3), axes (D', V, 3) with D' <= D: the first D' coordinates of z; the rest stay 0."""
        d = axes.shape[0]
        if offset.shape != self.offset.shape or axes.shape[1:] != self.axes.shape[1:] or d > self.latent_dim:
            raise ValueError(f"projection must be offset {tuple(self.offset.shape)} and axes (<= {self.latent_dim}, "
                             f"{self.offset.shape[0]}, 3), got {tuple(offset.shape)} and {tuple(axes.shape)}")
        self.offset.copy_(offset)
        self.axes.zero_()
        self.axes[:d] = axes.to(self.axes)

    def forward(self, data_end: Tensor) -> tuple[Tensor, Tensor]:
        if data_end.dim() != 3 or data_end.shape[1:] != self.offset.shape:
            raise ValueError(f"projection codes encode data ends of the template's {self.offset.shape[0]} vertices "
                             f"(B, {self.offset.shape[0]}, 3), got {tuple(data_end.shape)}")
        mu = project_codes(data_end.to(self.axes), self.offset, self.axes)
        return mu, self.logvar.expand_as(mu)


def _head(in_dim: int, out_dim: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(in_dim, 256), nn.ReLU(), nn.Linear(256, 128), nn.ReLU(), nn.Linear(128, out_dim))


def reparameterize(mu: Tensor, logvar: Tensor, generator: torch.Generator | None = None) -> Tensor:
    """z = mu + exp(logvar / 2) * eps, eps ~ N(0, I). mu, logvar (B, D) -> z (B, D)."""
    eps = torch.randn(mu.shape, generator=generator, dtype=mu.dtype,
                      device=mu.device if generator is None else generator.device).to(mu.device)
    return mu + torch.exp(0.5 * logvar) * eps


def kl_divergence(mu: Tensor, logvar: Tensor) -> Tensor:
    """KL(N(mu, diag(exp(logvar))) || N(0, I)) per sample: (B, D) -> (B,)."""
    return 0.5 * (mu.square() + logvar.exp() - 1.0 - logvar).sum(-1)


def gaussian_log_prob(z: Tensor, mu: Tensor | None = None, logvar: Tensor | None = None) -> Tensor:
    """log N(z; mu, diag(exp(logvar))) summed over D: (B, D) -> (B,). Defaults: mu 0, logvar 0."""
    mu = torch.zeros_like(z) if mu is None else mu
    logvar = torch.zeros_like(z) if logvar is None else logvar
    return -0.5 * (_LOG_2PI + logvar + (z - mu).square() * torch.exp(-logvar)).sum(-1)


class StandardNormalPrior(nn.Module):
    """p(z) = N(0, I) on R^D. log_prob (B, D) -> (B,); sample(n) -> (n, D)."""

    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim

    def log_prob(self, z: Tensor) -> Tensor:
        return gaussian_log_prob(z)

    def sample(self, n: int, generator: torch.Generator | None = None,
               device: torch.device | str | None = None) -> Tensor:
        return _randn(n, self.dim, generator, device)


def _randn(n: int, dim: int, generator: torch.Generator | None, device) -> Tensor:
    """(n, dim) standard normal draws on `device`, drawn on the generator's own device."""
    source = generator.device if generator is not None else device
    return torch.randn(n, dim, generator=generator, device=source).to(device)


class AffineCoupling(nn.Module):
    """RealNVP affine coupling: the coordinates where mask = 1 pass through unchanged and
    condition an affine map of the others, y = x * exp(s) + t with s = scale * tanh(raw).

    forward x (B, D) -> (y (B, D), log|det dy/dx| (B,)); inverse y (B, D) -> x (B, D).
    """

    def __init__(self, dim: int, hidden: int, mask: Tensor):
        super().__init__()
        self.register_buffer("mask", mask.float())
        self.net = nn.Sequential(
            nn.Linear(dim, hidden), nn.SiLU(), nn.Linear(hidden, hidden), nn.SiLU(), nn.Linear(hidden, 2 * dim)
        )
        # Zero last layer: every coupling starts as the identity, so the flow starts as N(0, I).
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)
        self.scale = nn.Parameter(torch.ones(dim))

    def _shift_log_scale(self, x: Tensor) -> tuple[Tensor, Tensor]:
        raw_s, t = self.net(x * self.mask).chunk(2, dim=-1)
        free = 1.0 - self.mask
        # tanh bounds the log-scale so a single step can neither explode nor collapse a coordinate.
        return t * free, self.scale * torch.tanh(raw_s) * free

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        t, s = self._shift_log_scale(x)
        return x * torch.exp(s) + t, s.sum(-1)

    def inverse(self, y: Tensor) -> Tensor:
        t, s = self._shift_log_scale(y)  # the masked coordinates of y equal those of x
        return (y - t) * torch.exp(-s)


class FlowPrior(nn.Module):
    """RealNVP prior on R^D: z = f^{-1}(u), u ~ N(0, I), f a stack of affine couplings with
    alternating masks. log p(z) = log N(f(z); 0, I) + log|det df/dz| exactly.

    log_prob (B, D) -> (B,); sample(n) -> (n, D); forward z (B, D) -> (u (B, D), logdet (B,));
    inverse u (B, D) -> z (B, D). f starts with the fixed affine map of `standardize`.
    """

    def __init__(self, dim: int, n_layers: int = 4, hidden: int = 128):
        super().__init__()
        if dim < 2:
            raise ValueError(f"FlowPrior needs dim >= 2 (couplings split the coordinates), got {dim}")
        if n_layers < 1 or hidden < 1:
            raise ValueError(f"FlowPrior needs n_layers >= 1 and hidden >= 1, got {n_layers}, {hidden}")
        self.dim = dim
        parity = torch.arange(dim) % 2
        self.layers = nn.ModuleList(
            AffineCoupling(dim, hidden, parity if i % 2 == 0 else 1 - parity) for i in range(n_layers)
        )
        # A fixed affine map at the data end, z = loc + exp(log_scale) * y (identity until
        # `standardize`): Glow's data-initialised ActNorm.  A posterior whose codes spread over a
        # few units per coordinate is then a unit-scale problem for the couplings, whose
        # tanh-bounded log-scales otherwise fit it too narrowly (measured: prior samples in the
        # middle of the codes, decoded to one average shape).
        self.register_buffer("loc", torch.zeros(dim))
        self.register_buffer("log_scale", torch.zeros(dim))

    @torch.no_grad()
    def standardize(self, loc: Tensor, scale: Tensor) -> None:
        """Set the data-end affine map: loc (D,) and scale (D,) > 0, the codes' mean and spread."""
        if loc.shape != (self.dim,) or scale.shape != (self.dim,) or not bool((scale > 0).all()):
            raise ValueError(f"standardize needs loc and scale of shape ({self.dim},), scale > 0")
        self.loc.copy_(loc)
        self.log_scale.copy_(scale.log())

    def forward(self, z: Tensor) -> tuple[Tensor, Tensor]:
        z = (z - self.loc) * torch.exp(-self.log_scale)
        logdet = (-self.log_scale.sum()).expand(z.shape[0]).to(z.dtype)
        for layer in self.layers:
            z, ld = layer(z)
            logdet = logdet + ld
        return z, logdet

    def inverse(self, u: Tensor) -> Tensor:
        for layer in reversed(self.layers):
            u = layer.inverse(u)
        return self.loc + u * torch.exp(self.log_scale)

    def log_prob(self, z: Tensor) -> Tensor:
        u, logdet = self(z)
        return gaussian_log_prob(u) + logdet

    def sample(self, n: int, generator: torch.Generator | None = None,
               device: torch.device | str | None = None) -> Tensor:
        device = self.layers[0].mask.device if device is None else device
        return self.inverse(_randn(n, self.dim, generator, device))


def build_prior(kind: str, dim: int, layers: int = 4, hidden: int = 128) -> StandardNormalPrior | FlowPrior:
    """Prior over the latent codes: kind in PRIORS ("normal" | "flow"); `layers` couplings of
    `hidden` units for the flow."""
    if kind == "normal":
        return StandardNormalPrior(dim)
    if kind == "flow":
        return FlowPrior(dim, layers, hidden)
    raise ValueError(f"prior kind must be one of {PRIORS}, got {kind!r}")
