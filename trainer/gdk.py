"""The Gaussian diffusion kernel (GDK) baseline: DDPM on point coordinates, as DPM3D does it.

Same network as the DDK model: its per-point output is read as the predicted noise epsilon.
Betas linear from beta_1 to beta_T (1e-4 .. 0.02 over 100 steps by default); ancestral sampling.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass(frozen=True)
class GaussianSchedule:
    steps: int = 100
    beta_start: float = 1e-4
    beta_end: float = 0.02

    def betas(self, device=None) -> Tensor:
        return torch.linspace(self.beta_start, self.beta_end, self.steps, dtype=torch.float64, device=device)

    def alpha_bars(self, device=None) -> Tensor:
        return torch.cumprod(1.0 - self.betas(device), 0)

    def noised(self, x0: Tensor, t_index: Tensor, eps: Tensor) -> Tensor:
        """q(x_t | x_0) for t_index (B,) in [0, steps): sqrt(abar) x0 + sqrt(1 - abar) eps."""
        abar = self.alpha_bars(x0.device)[t_index].to(x0.dtype).view(-1, 1, 1)
        return abar.sqrt() * x0 + (1 - abar).sqrt() * eps

    def reverse_step(self, x: Tensor, t_index: int, eps_pred: Tensor, noise: Tensor) -> Tensor:
        """Ancestral step x_t -> x_{t-1} with sigma_t^2 = beta_t (DDPM)."""
        betas = self.betas(x.device)
        abar = self.alpha_bars(x.device)
        beta, a = float(betas[t_index]), 1.0 - float(betas[t_index])
        mean = (x - beta / float((1 - abar[t_index]).sqrt()) * eps_pred) / a**0.5
        return mean + (beta**0.5) * noise if t_index > 0 else mean
