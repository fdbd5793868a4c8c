"""The staged latent schedule's second stage: fit the flow prior to the encoder's posterior.

A latent DDK model is an autoencoder whose decoder is the reverse process.  Trained jointly, the
prior chases codes that are still moving; staged (``[train] latent_schedule = "staged"``), the
regressor and encoder are fitted first (with the closed-form KL to N(0, I) keeping the codes'
scale), then the RealNVP prior is fitted by maximum likelihood to draws from the aggregate
posterior q(z) = mean_x q(z | x) of the training shapes, so that prior samples land where the
decoder was trained.  :func:`latent_two_sample` then tests that they do.

Shape letters: S shapes, M points, D latent dimension.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
import torch
from torch import Tensor

from .latent import FlowPrior
from .network import DDMNetwork

__all__ = ["encode_shapes", "fit_flow_prior", "energy_distance", "latent_two_sample"]


@torch.no_grad()
def encode_shapes(net: DDMNetwork, clouds: Iterable[Tensor], batch: int = 32) -> tuple[Tensor, Tensor]:
    """(mu, logvar), each (S, D), of the posterior of every cloud (M, 3)."""
    mus, logvars, chunk = [], [], []
    device = next(net.parameters()).device

    def flush():
        mu, logvar = net.encoder(torch.stack(chunk).to(device))
        mus.append(mu.cpu())
        logvars.append(logvar.cpu())
        chunk.clear()

    for cloud in clouds:
        chunk.append(torch.as_tensor(cloud, dtype=torch.float32))
        if len(chunk) == batch:
            flush()
    if chunk:
        flush()
    if not mus:
        raise ValueError("encode_shapes: no shapes")
    return torch.cat(mus), torch.cat(logvars)


def fit_flow_prior(prior: FlowPrior, mu: Tensor, logvar: Tensor, steps: int, seed: int = 0, lr: float = 1e-3,
                   batch: int = 256, check_every: int = 250, check_draws: int = 512) -> list[float]:
    """Maximum likelihood of `prior` on draws z = mu + sigma * eps of the posteriors (S, D), after
    setting the prior's data-end affine map to the aggregate posterior's mean and spread.

    Every `check_every` steps (and before the first) the prior is scored by the energy distance
    of `check_draws` of its samples to as many posterior draws (the same draws and seeds each
    time), and the prior ends in the best-scoring of those states, so on those draws it never
    matches the posterior worse than the affine map it starts from (measured on pottery codes:
    2000 likelihood steps ended 4.5x farther from them).  The two-sample test the fit reports
    afterwards (:func:`latent_two_sample`) uses other draws.

    Returns the mean negative log-likelihood (nats) of every 100th step's batch and of the last;
    `prior.fit_selection` holds {"step": kept step, "energy_distance": its score, "checks": [[step,
    score], ...]}.
    """
    if not isinstance(prior, FlowPrior):
        raise ValueError("the staged schedule fits a flow prior ([train] prior = \"flow\")")
    if check_every < 1 or check_draws < 2:
        raise ValueError(f"check_every must be >= 1 and check_draws >= 2, got {check_every}, {check_draws}")
    if not (torch.isfinite(mu).all() and torch.isfinite(logvar).all()):
        raise ValueError("the posterior codes hold NaN or inf: the encoder is broken (retrain the model)")
    gen = torch.Generator().manual_seed(seed)
    device = next(prior.parameters()).device
    mu, std = mu.to(device), (0.5 * logvar).exp().to(device)
    # the aggregate posterior's mean and per-coordinate spread (law of total variance)
    spread = (mu.var(0, unbiased=False) + std.square().mean(0)).sqrt() if mu.shape[0] > 1 else std.mean(0)
    prior.standardize(mu.mean(0), spread.clamp(min=1e-6))
    check_gen = torch.Generator().manual_seed(seed + 1)
    rows = torch.randint(0, mu.shape[0], (check_draws,), generator=check_gen).to(device)
    posterior = mu[rows] + std[rows] * torch.randn(check_draws, mu.shape[1], generator=check_gen).to(device)
    check_noise = torch.randn(check_draws, mu.shape[1], generator=check_gen).to(device)

    checks: list[list[float]] = []
    best: tuple[float, int, dict] | None = None

    def check(step: int) -> None:
        nonlocal best
        prior.eval()
        with torch.no_grad():
            score = energy_distance(prior.inverse(check_noise), posterior)
        checks.append([step, score])
        if best is None or score < best[0]:  # a NaN score (a fit that ran away) is never kept
            best = (score, step, {k: v.detach().clone() for k, v in prior.state_dict().items()})
        prior.train()

    opt = torch.optim.Adam(prior.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(1, steps))
    history = []
    check(0)
    prior.train()
    for step in range(steps):
        rows = torch.randint(0, mu.shape[0], (batch,), generator=gen).to(device)
        z = mu[rows] + std[rows] * torch.randn(rows.shape[0], mu.shape[1], generator=gen).to(device)
        nll = -prior.log_prob(z).mean()
        opt.zero_grad(set_to_none=True)
        nll.backward()
        opt.step()
        sched.step()
        if step % 100 == 0 or step == steps - 1:
            history.append(float(nll.detach()))
        if (step + 1) % check_every == 0 or step == steps - 1:
            check(step + 1)
    score, kept, state = best
    prior.load_state_dict(state)
    prior.eval()
    prior.fit_selection = {"step": kept, "energy_distance": score, "checks": checks}
    return history


def energy_distance(a: Tensor, b: Tensor) -> float:
    """Energy distance 2 E|a - b| - E|a - a'| - E|b - b'| between samples a (n, D) and b (m, D)."""
    ab = torch.cdist(a, b).mean()
    aa = torch.cdist(a, a).sum() / max(1, a.shape[0] * (a.shape[0] - 1))
    bb = torch.cdist(b, b).sum() / max(1, b.shape[0] * (b.shape[0] - 1))
    return float(2 * ab - aa - bb)


@torch.no_grad()
def latent_two_sample(prior, mu: Tensor, logvar: Tensor, n: int = 256, permutations: int = 200,
                      seed: int = 0) -> dict[str, float]:
    """Do prior samples land where posterior samples do?  Energy-distance permutation test.

    Returns the statistic, its permutation p-value (small: the two differ) and, for scale, the
    statistic of N(0, I) draws against the same posterior draws.
    """
    gen = torch.Generator().manual_seed(seed)
    rows = torch.randint(0, mu.shape[0], (n,), generator=gen)
    post = mu[rows] + (0.5 * logvar[rows]).exp() * torch.randn(n, mu.shape[1], generator=gen)
    drawn = prior.sample(n, generator=gen).cpu()
    stat = energy_distance(drawn, post)
    pooled = torch.cat([drawn, post])
    rng = np.random.default_rng(seed)
    exceed = 0
    for _ in range(permutations):
        perm = torch.from_numpy(rng.permutation(2 * n))
        exceed += energy_distance(pooled[perm[:n]], pooled[perm[n:]]) >= stat
    normal = torch.randn(n, mu.shape[1], generator=gen)
    return {"energy_distance": stat, "p_value": (exceed + 1) / (permutations + 1),
            "energy_distance_standard_normal": energy_distance(normal, post)}
