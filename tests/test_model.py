"""Tests of the regressor (trainer/model.py) and the latent conditioning (trainer/latent.py)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from trainer.latent import (
    FlowPrior,
    PointNetEncoder,
    StandardNormalPrior,
    build_prior,
    gaussian_log_prob,
    kl_divergence,
    reparameterize,
)
from data_specs.spec import POINT_ENCODINGS
from trainer.model import (
    FOURIER_OCTAVES,
    ModelConfig,
    SinusoidalTimeEmbedding,
    build_model,
    count_parameters,
    fourier_features,
    fourier_width,
)
from trainer.pointnet import ball_query, farthest_point_sample, three_nn_interpolate


@pytest.fixture(autouse=True, scope="module")
def _single_thread():
    """These tensors are small: one thread is faster, and immune to OpenMP spin-waiting when
    the two cores are shared with other jobs (2 threads ran the overfit test 7x slower)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _cloud(b: int, n: int, seed: int = 0, dtype=torch.float32) -> torch.Tensor:
    """(b, n, 3) points in the unit box [-0.5, 0.5]^3."""
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(b, n, 3, generator=g) - 0.5).to(dtype)


def _model(size: str = "tiny", conditioning: str = "none", seed: int = 0, latent_dim: int = 64):
    torch.manual_seed(seed)
    return build_model(ModelConfig.from_size(size, conditioning=conditioning, latent_dim=latent_dim))


def _perturb_head(model, seed: int = 1) -> None:
    """Give the zero-initialised last layer random weights so the output depends on the input."""
    g = torch.Generator().manual_seed(seed)
    last = model.head[-1]
    with torch.no_grad():
        last.weight.copy_(0.1 * torch.randn(last.weight.shape, generator=g))
        last.bias.copy_(0.1 * torch.randn(last.bias.shape, generator=g))


# ------------------------------------------------------------------------------------------
# Point operations
# ------------------------------------------------------------------------------------------


def test_fps_known_example():
    # Points on a line; hand check from index 0 (x=0): farthest is x=10 (idx 1); then the point
    # farthest from {0, 10} is x=6 (idx 3, distance 4); then x=3.5 (idx 5, 2.5); then x=2 (idx 2, 1.5).
    xs = torch.tensor([0.0, 10.0, 2.0, 6.0, 9.0, 3.5])
    xyz = torch.stack([xs, torch.zeros(6), torch.zeros(6)], dim=-1)[None]
    assert farthest_point_sample(xyz, 5).tolist() == [[0, 1, 3, 5, 2]]


def test_fps_distinct_batched_and_consistent():
    xyz = _cloud(3, 200, seed=2)
    idx = farthest_point_sample(xyz, 200)
    assert idx.shape == (3, 200) and idx.dtype == torch.long
    for b in range(3):
        assert len(set(idx[b].tolist())) == 200
        assert torch.equal(farthest_point_sample(xyz[b:b + 1], 50)[0], idx[b, :50])
    assert (idx[:, 0] == 0).all()


def test_fps_generator_start_and_bad_m():
    xyz = _cloud(4, 64)
    a = farthest_point_sample(xyz, 8, generator=torch.Generator().manual_seed(3))
    b = farthest_point_sample(xyz, 8, generator=torch.Generator().manual_seed(3))
    assert torch.equal(a, b)
    with pytest.raises(ValueError):
        farthest_point_sample(xyz, 65)


def test_ball_query_matches_brute_force():
    xyz = _cloud(2, 150, seed=4)
    centers = torch.cat([xyz[:, :10], _cloud(2, 5, seed=5) + 3.0], dim=1)  # last 5: far outside
    radius, k = 0.25, 8
    idx = ball_query(radius, k, xyz, centers)
    assert idx.shape == (2, 15, k)
    n_full = n_partial = n_empty = 0
    for b in range(2):
        for m in range(15):
            d = [float(torch.linalg.vector_norm(xyz[b, i] - centers[b, m])) for i in range(150)]
            order = sorted(range(150), key=d.__getitem__)
            inside = [i for i in order if d[i] <= radius]
            got = idx[b, m].tolist()
            if not inside:
                n_empty += 1
                assert got == [order[0]] * k
                continue
            expected = inside[:k]
            n_full += len(inside) >= k
            n_partial += len(inside) < k
            assert got[: len(expected)] == expected
            assert got[len(expected):] == [expected[0]] * (k - len(expected))
    assert n_full and n_partial and n_empty  # every branch was exercised


def test_ball_query_k_larger_than_n():
    xyz = _cloud(1, 5)
    idx = ball_query(10.0, 8, xyz, xyz[:, :2])
    assert idx.shape == (1, 2, 8)
    assert sorted(set(idx[0, 0].tolist())) == list(range(5))


def test_three_nn_interpolation_reproduces_coincident_and_linear():
    sparse = _cloud(1, 20, seed=6)
    feats = torch.randn(1, 20, 4)
    # At the sparse points themselves the interpolation returns their own features.
    assert torch.allclose(three_nn_interpolate(sparse, sparse, feats), feats, atol=1e-5)
    # Weights form a convex combination: a constant feature is reproduced everywhere.
    dense = _cloud(1, 100, seed=7)
    const = torch.full((1, 20, 2), 3.0)
    assert torch.allclose(three_nn_interpolate(dense, sparse, const), torch.full((1, 100, 2), 3.0))


# ------------------------------------------------------------------------------------------
# Config
# ------------------------------------------------------------------------------------------


def test_config_bad_values_raise():
    with pytest.raises(ValueError, match="tiny"):
        ModelConfig.from_size("huge")
    with pytest.raises(ValueError, match="latent"):
        ModelConfig.from_size("tiny", conditioning="text")
    with pytest.raises(ValueError):
        ModelConfig(sa_npoint=(128,), sa_radius=(0.2,), sa_nsample=(16,), sa_mlps=((32,),), fp_mlps=((32,),))
    with pytest.raises(ValueError):
        ModelConfig.from_dict({**ModelConfig().to_dict(), "bogus": 1})


@pytest.mark.parametrize("size", ["tiny", "small", "paper"])
def test_config_dict_round_trip(size):
    cfg = ModelConfig.from_size(size, conditioning="latent", latent_dim=16)
    assert ModelConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg


def test_paper_widths_and_parameter_ordering():
    cfg = ModelConfig.from_size("paper")
    assert cfg.sa_npoint == (1024, 256, 64, 16)
    assert cfg.sa_radius == (0.1, 0.2, 0.4, 0.8)
    assert cfg.sa_mlps[-1] == (256, 256, 512) and cfg.fp_mlps[-1] == (128, 128, 128)
    counts = [count_parameters(_model(s)) for s in ("tiny", "small", "paper")]
    assert counts[0] < counts[1] < counts[2]


# ------------------------------------------------------------------------------------------
# Regressor
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("size,b,n", [("tiny", 2, 256), ("small", 2, 256), ("paper", 1, 512), ("tiny", 2, 20)])
def test_output_shape_and_identity_at_init(size, b, n):
    model = _model(size)
    out = model(_cloud(b, n), torch.rand(b))
    assert out.shape == (b, n, 3) and out.dtype == torch.float32
    assert torch.equal(out, torch.zeros_like(out))  # untrained model is the identity step


def test_all_parameters_receive_gradients():
    model = _model("tiny", conditioning="latent", latent_dim=8)
    _perturb_head(model)
    out = model(_cloud(2, 128), torch.rand(2), torch.randn(2, 8))
    out.square().mean().backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert not missing


def test_time_changes_output():
    model = _model()
    _perturb_head(model)
    x = _cloud(2, 128).expand(2, -1, -1)
    out = model(x, torch.tensor([0.1, 0.9]))
    assert not torch.allclose(out[0], out[1], atol=1e-6)
    # Scalar t broadcasts over the batch.
    assert torch.allclose(model(x, torch.tensor(0.1))[0], out[0], atol=1e-6)


def test_time_embedding_distinguishes_nearby_steps():
    emb = SinusoidalTimeEmbedding(32)
    e = emb(torch.tensor([0.0, 1 / 1000, 0.5]))
    assert e.shape == (3, 32)
    assert (e[0] - e[1]).abs().max() > 1e-3
    with pytest.raises(ValueError):
        SinusoidalTimeEmbedding(31)


def test_latent_changes_output_and_z_is_checked():
    model = _model(conditioning="latent", latent_dim=8)
    _perturb_head(model)
    x, t = _cloud(1, 128).expand(2, -1, -1), torch.full((2,), 0.5)
    z = torch.randn(2, 8, generator=torch.Generator().manual_seed(0))
    out = model(x, t, z)
    assert not torch.allclose(out[0], out[1], atol=1e-6)
    with pytest.raises(ValueError):
        model(x, t)  # latent mode needs z
    with pytest.raises(ValueError):
        model(x, t, torch.randn(2, 7))
    with pytest.raises(ValueError):
        _model()(x, t, z)  # unconditional mode refuses z


def test_float64_input_under_no_grad():
    model = _model()
    _perturb_head(model)
    x, t = _cloud(2, 128), torch.rand(2)
    with torch.no_grad():
        out64 = model(x.double(), t.double())
        out32 = model(x, t)
    assert out64.dtype == torch.float64 and torch.isfinite(out64).all()
    assert torch.allclose(out64.float(), out32, atol=1e-5)


def test_deterministic_given_seed():
    x, t = _cloud(2, 128), torch.rand(2)
    a, b = _model(seed=5), _model(seed=5)
    _perturb_head(a)
    _perturb_head(b)
    out = a(x, t)
    assert torch.equal(out, b(x, t))
    assert torch.equal(out, a(x, t))
    c = _model(seed=6)
    _perturb_head(c)
    assert not torch.equal(out, c(x, t))


def test_tiny_model_overfits_a_contraction():
    torch.manual_seed(0)
    model = _model()
    x, t = _cloud(4, 256, seed=8), torch.rand(4)
    target = -0.1 * x  # offset that contracts the cloud by 10%
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(60):
        loss = (model(x, t) - target).square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0] / 5, (losses[0], losses[-1])


def test_fourier_features_by_hand():
    x = torch.tensor([[0.25, 0.5, 0.0]], dtype=torch.float64)
    r = math.sqrt(0.5)
    expected = [0.25, 0.5, 0.0,
                r, 1.0, 0.0, 1.0, 0.0, 0.0,  # sin(pi x), then sin(2 pi x)
                r, 0.0, 1.0, 0.0, -1.0, 1.0]  # cos(pi x), then cos(2 pi x)
    got = fourier_features(x, octaves=2)
    assert got.shape == (1, 15)
    assert torch.allclose(got, torch.tensor([expected], dtype=torch.float64), atol=1e-12)
    assert fourier_features(torch.zeros(2, 5, 3)).shape == (2, 5, 3 + 6 * FOURIER_OCTAVES)
    assert fourier_width(2) == 15 and fourier_width() == 3 + 6 * FOURIER_OCTAVES


def test_fourier_stem_fits_a_sharp_offset_the_coordinate_stem_smooths():
    """A per-point offset that flips sign every 1/8 of the box: with the same budget the Fourier
    stem fits it several times better than raw coordinates (why pottery lips need it)."""
    x, t = _cloud(1, 256, seed=3), torch.ones(1)
    target = 0.1 * torch.sign(torch.sin(8 * math.pi * x[..., :1])).expand(-1, -1, 3)
    final = {}
    for encoding in POINT_ENCODINGS:
        torch.manual_seed(0)
        model = build_model(ModelConfig.from_size("tiny", point_encoding=encoding))
        opt = torch.optim.Adam(model.parameters(), lr=3e-3)
        for _ in range(60):  # measured: 2.5e-6 vs 6.6e-3, a 2600x margin
            loss = (model(x, t) - target).square().mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        final[encoding] = loss.item()
    assert final["fourier"] < 0.1 * final["xyz"], final


def test_configs_written_before_the_point_encoding_load_with_coordinates():
    d = ModelConfig.from_size("tiny").to_dict()
    del d["point_encoding"]
    assert ModelConfig.from_dict(d).point_encoding == "xyz"
    with pytest.raises(ValueError, match="point_encoding"):
        ModelConfig.from_size("tiny", point_encoding="polar")


# ------------------------------------------------------------------------------------------
# Latent conditioning
# ------------------------------------------------------------------------------------------


def test_encoder_shapes_and_batch_independence():
    torch.manual_seed(0)
    enc = PointNetEncoder(16)
    x = _cloud(3, 100)
    mu, logvar = enc(x)
    assert mu.shape == logvar.shape == (3, 16)
    mu0, _ = enc(x[:1])
    assert torch.allclose(mu0, mu[:1], atol=1e-6)


def test_reparameterize_kl_and_log_prob():
    mu, logvar = torch.randn(4, 6), torch.randn(4, 6)
    g = torch.Generator().manual_seed(0)
    assert torch.equal(reparameterize(mu, logvar, g), reparameterize(mu, logvar, torch.Generator().manual_seed(0)))
    assert torch.allclose(reparameterize(mu, torch.full_like(mu, -60.0)), mu)
    assert torch.equal(kl_divergence(torch.zeros(3, 5), torch.zeros(3, 5)), torch.zeros(3))
    assert (kl_divergence(mu, logvar) > 0).all()
    # KL equals E_q[log q - log p], estimated with many reparameterised samples.
    mu1, lv1 = torch.tensor([[0.5, -1.0]]), torch.tensor([[-0.5, 0.3]])
    z = reparameterize(mu1.expand(200_000, 2), lv1.expand(200_000, 2), torch.Generator().manual_seed(1))
    mc = (gaussian_log_prob(z, mu1, lv1) - gaussian_log_prob(z)).mean()
    assert abs(mc.item() - kl_divergence(mu1, lv1).item()) < 0.02
    expected = -0.5 * (2 * math.log(2 * math.pi) + 1.0 + 4.0)  # log N((1, -2); 0, I)
    assert math.isclose(gaussian_log_prob(torch.tensor([[1.0, -2.0]])).item(), expected, rel_tol=1e-6)


def _random_flow(dim: int, seed: int = 0) -> FlowPrior:
    torch.manual_seed(seed)
    flow = FlowPrior(dim, n_layers=4, hidden=32)
    with torch.no_grad():
        for layer in flow.layers:
            layer.net[-1].weight.normal_(0, 0.5)
            layer.net[-1].bias.normal_(0, 0.5)
    return flow


def test_flow_identity_init_is_standard_normal():
    z = torch.randn(10, 5)
    assert torch.allclose(FlowPrior(5).log_prob(z), StandardNormalPrior(5).log_prob(z), atol=1e-6)


def test_flow_log_prob_matches_jacobian_determinant():
    flow = _random_flow(2).double()
    for z in torch.randn(5, 2, dtype=torch.float64):
        u, _ = flow(z[None])
        jac = torch.autograd.functional.jacobian(lambda v: flow(v[None])[0][0], z)
        expected = gaussian_log_prob(u) + torch.slogdet(jac)[1]  # log|det df/dz|
        assert torch.allclose(flow.log_prob(z[None]), expected, atol=1e-8)


def test_flow_density_integrates_to_one():
    flow = _random_flow(2, seed=1)
    h = 0.04
    ax = torch.arange(-8, 8, h) + h / 2
    grid = torch.stack(torch.meshgrid(ax, ax, indexing="ij"), dim=-1).reshape(-1, 2)
    with torch.no_grad():
        mass = flow.log_prob(grid).exp().sum() * h * h
    assert abs(mass.item() - 1.0) < 1e-2


def test_flow_inverse_round_trip_and_sampling():
    flow = _random_flow(6, seed=2)
    z = flow.sample(64, generator=torch.Generator().manual_seed(0))
    assert z.shape == (64, 6)
    assert torch.equal(z, flow.sample(64, generator=torch.Generator().manual_seed(0)))
    with torch.no_grad():
        assert torch.allclose(flow(flow.inverse(z))[0], z, atol=1e-5)
        assert torch.allclose(flow.inverse(flow(z)[0]), z, atol=1e-5)
    assert flow.log_prob(z).shape == (64,)


def test_build_prior():
    assert isinstance(build_prior("normal", 4), StandardNormalPrior)
    assert isinstance(build_prior("flow", 4), FlowPrior)
    assert build_prior("normal", 4).sample(3).shape == (3, 4)
    with pytest.raises(ValueError, match="flow"):
        build_prior("vamp", 4)


def _standardized_flow(dim: int, seed: int = 0) -> FlowPrior:
    flow = _random_flow(dim, seed)
    gen = torch.Generator().manual_seed(seed + 10)
    flow.standardize(torch.randn(dim, generator=gen), torch.rand(dim, generator=gen) + 0.5)
    return flow


def test_standardized_identity_flow_is_the_affine_gaussian():
    # With identity couplings the flow is z = loc + scale * u: log N(z; loc, scale^2) by hand.
    flow = FlowPrior(2)
    flow.standardize(torch.tensor([1.0, -2.0]), torch.tensor([2.0, 0.5]))
    z = torch.tensor([[3.0, -2.5]])  # (z - loc) / scale = (1, -1)
    expected = -math.log(2 * math.pi) - 1.0 - math.log(2.0) - math.log(0.5)
    assert math.isclose(flow.log_prob(z).item(), expected, rel_tol=1e-6)
    draws = flow.sample(20_000, generator=torch.Generator().manual_seed(0))
    assert torch.allclose(draws.mean(0), torch.tensor([1.0, -2.0]), atol=0.05)
    assert torch.allclose(draws.std(0), torch.tensor([2.0, 0.5]), rtol=0.03)
    with pytest.raises(ValueError, match="scale > 0"):
        flow.standardize(torch.zeros(2), torch.tensor([1.0, 0.0]))


def test_standardized_flow_log_prob_matches_jacobian_and_integrates_to_one():
    flow = _standardized_flow(2, seed=3).double()
    for z in torch.randn(4, 2, dtype=torch.float64):
        u, _ = flow(z[None])
        jac = torch.autograd.functional.jacobian(lambda v: flow(v[None])[0][0], z)
        assert torch.allclose(flow.log_prob(z[None]), gaussian_log_prob(u) + torch.slogdet(jac)[1], atol=1e-8)
        assert torch.allclose(flow.inverse(u), z[None], atol=1e-8)
    h = 0.04
    ax = torch.arange(-10, 10, h, dtype=torch.float64) + h / 2
    grid = torch.stack(torch.meshgrid(ax, ax, indexing="ij"), dim=-1).reshape(-1, 2)
    with torch.no_grad():
        assert abs(float(flow.log_prob(grid).exp().sum() * h * h) - 1.0) < 1e-2


def test_prior_fit_reaches_the_spread_of_wide_codes():
    # Codes a few units apart with sharp posteriors (what a lightly regularised encoder gives):
    # the fitted prior's draws must spread as widely as the codes, not huddle in their middle.
    from trainer.prior_fit import fit_flow_prior

    gen = torch.Generator().manual_seed(0)
    spread = torch.linspace(0.3, 4.0, 8)
    mu = torch.randn(300, 8, generator=gen) * spread + 2.0
    logvar = torch.full_like(mu, 2 * math.log(0.05))
    flow = FlowPrior(8, n_layers=4, hidden=32)
    history = fit_flow_prior(flow, mu, logvar, steps=300, seed=0)
    assert history[-1] < history[0]
    with torch.no_grad():
        z = flow.sample(4000, generator=torch.Generator().manual_seed(1))
    ratio = z.std(0) / mu.std(0)
    # (without the data-end affine map: the narrowest coordinate 2.5x too wide, the mean 0.5 off)
    assert ((ratio > 0.85) & (ratio < 1.15)).all(), ratio
    assert torch.allclose(z.mean(0), mu.mean(0), atol=0.25)


def test_prior_fit_keeps_the_checked_state_closest_to_the_posterior():
    """The fit scores the prior against posterior draws before its first step and every
    check_every steps, and ends in the best of those states: on two clusters of codes the
    likelihood steps help (a later state is kept), and a fit that runs away (lr 1) ends in the
    affine map it started from, not in what it ran to."""
    from trainer.prior_fit import fit_flow_prior

    torch.manual_seed(0)  # the couplings' initial weights
    gen = torch.Generator().manual_seed(0)
    mu = torch.randn(300, 4, generator=gen)
    mu[:, 0] += torch.where(torch.rand(300, generator=gen) < 0.5, -3.0, 3.0)
    logvar = torch.full_like(mu, 2 * math.log(0.05))
    flow = FlowPrior(4, n_layers=4, hidden=32)
    fit_flow_prior(flow, mu, logvar, steps=500, seed=0, lr=3e-3, check_every=100)
    sel = flow.fit_selection
    assert [c[0] for c in sel["checks"]] == [0, 100, 200, 300, 400, 500]
    assert sel["energy_distance"] == min(c[1] for c in sel["checks"]) < sel["checks"][0][1]
    assert sel["step"] > 0 and [sel["step"], sel["energy_distance"]] in sel["checks"]

    runaway = FlowPrior(4, n_layers=4, hidden=32)
    fit_flow_prior(runaway, mu, logvar, steps=200, seed=0, lr=1.0, check_every=100)
    assert runaway.fit_selection["step"] == 0
    kept = runaway.fit_selection["energy_distance"]
    assert all(not c[1] <= 10 * kept for c in runaway.fit_selection["checks"][1:])  # far off, or NaN
    u = torch.randn(64, 4, generator=gen)
    with torch.no_grad():  # the couplings are the identity again: samples are the affine map of u
        assert torch.allclose(runaway.inverse(u), runaway.loc + u * runaway.log_scale.exp(), atol=1e-6)


def test_checkpoints_without_the_flow_affine_map_load_as_before():
    # Checkpoints written before FlowPrior.standardize hold no prior.loc/log_scale and no
    # prior_layers/prior_hidden in their model config: they load, with the identity map.
    from trainer.checkpoint import model_config_dict, network_state
    from trainer.network import DDMNetwork

    config = ModelConfig.from_size("tiny", "latent", latent_dim=4)
    net = DDMNetwork(config, "flow")
    state = {k: v for k, v in net.state_dict().items() if k not in ("prior.loc", "prior.log_scale")}
    old_config = {k: v for k, v in config.to_dict().items() if k not in ("prior_layers", "prior_hidden")}
    ckpt = {"model": state, "model_config": old_config}
    again = DDMNetwork(ModelConfig.from_dict(model_config_dict(ckpt)), "flow")
    again.load_state_dict(network_state(ckpt))
    z = torch.randn(3, 4)
    assert torch.equal(again.prior.log_prob(z), net.prior.log_prob(z))
    assert model_config_dict(ckpt) == config.to_dict()


def test_vertex_basis_is_the_identity_until_initialised_then_a_linear_map_of_z():
    """Zero weights and unit gain at the start; after `initialize`, z = e_d gives direction d
    exactly (gain 1), and the map is linear in z."""
    from trainer.model import VertexBasis

    basis = VertexBasis(n_vertices=5, latent_dim=3, time_dim=8)
    temb = torch.randn(2, 8)
    assert torch.equal(basis(torch.randn(2, 3), temb), torch.zeros(2, 5, 3))
    directions = torch.randn(2, 5, 3)
    basis.initialize(directions)  # 2 of the 3 columns; the third stays zero
    e = torch.eye(3)
    got = basis(e, temb.new_zeros(3, 8))
    assert torch.allclose(got[0], directions[0]) and torch.allclose(got[1], directions[1])
    assert torch.equal(got[2], torch.zeros(5, 3))
    z = torch.tensor([[0.5, -2.0, 7.0]])
    assert torch.allclose(basis(z, temb[:1]), 0.5 * directions[0] - 2.0 * directions[1])
    with pytest.raises(ValueError, match="basis directions"):
        basis.initialize(torch.randn(4, 5, 3))


def test_basis_pathway_needs_latent_conditioning_and_the_template_size():
    cfg = ModelConfig.from_size("tiny", "latent", 4, "basis", n_vertices=64)
    model = build_model(cfg)
    x, z = _cloud(2, 64), torch.randn(2, 4)
    assert model(x, torch.ones(2), z).shape == (2, 64, 3)
    with pytest.raises(ValueError, match="64 vertices; x has 32 points"):
        model(_cloud(2, 32), torch.ones(2), z)
    with pytest.raises(ValueError, match="basis"):
        ModelConfig.from_size("tiny", "none", 4, "basis", n_vertices=64)
    with pytest.raises(ValueError, match="n_vertices"):
        ModelConfig.from_size("tiny", "latent", 4, "basis")
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg


def test_principal_directions_by_hand():
    """Three shapes = template + c u, c = -2, 0, 2 along one unit direction u: one principal
    direction, u times the coefficients' std (2, Bessel) over the scale, sign-normalised."""
    from trainer.shape_basis import fit_shape_basis

    template = torch.zeros(4, 3).numpy()
    u = torch.zeros(4, 3)
    u[1, 2], u[3, 0] = -0.8, 0.6  # unit norm; its largest entry is negative, so the sign flips
    ends = [template + c * u.numpy() for c in (-2.0, 0.0, 2.0)]
    got = fit_shape_basis(ends, template, n=5).directions(scale=0.5)
    assert got.shape == (2, 4, 3)  # min(n, S - 1) directions
    assert torch.allclose(got[0], -u * 2.0 / 0.5, atol=1e-6)
    assert torch.allclose(got[1], torch.zeros(4, 3), atol=1e-6)  # no second direction of variance
    with pytest.raises(ValueError, match="at least 2"):
        fit_shape_basis(ends[:1], template, 3)


def test_shape_basis_coefficients_by_hand():
    """Three shapes = template + m + c u, c = -2, 0, 2, u of unit norm: the mean displacement is
    m, the axis -u (sign-normalised), std 2, so the c = 2 shape has coefficient <2u, -u> / 2 = -1,
    and coefficient times direction gives back its displacement from the mean, in phi's units."""
    from trainer.shape_basis import fit_shape_basis

    template = np.arange(12, dtype=np.float64).reshape(4, 3) / 10
    m = np.full((4, 3), 0.25)
    u = np.zeros((4, 3))
    u[1, 2], u[3, 0] = -0.8, 0.6
    ends = [template + m + c * u for c in (-2.0, 0.0, 2.0)]
    basis = fit_shape_basis(ends, template, n=2)
    assert np.allclose(basis.mean, m) and np.allclose(basis.axes[0], -u) and np.allclose(basis.std[0], 2.0)
    codes = basis.coefficients(torch.tensor(np.stack(ends)))
    assert codes.dtype == torch.float64
    assert torch.allclose(codes[:, 0], torch.tensor([1.0, 0.0, -1.0], dtype=torch.float64))
    assert torch.allclose(codes[:, 1], torch.zeros(3, dtype=torch.float64))  # no variance: coefficient 0
    field = torch.einsum("bd,dvc->bvc", codes.float(), basis.directions(0.5))
    assert torch.allclose(field[2], torch.from_numpy(2.0 * u / 0.5).float(), atol=1e-6)
    with pytest.raises(ValueError, match="data ends must be"):
        basis.coefficients(torch.zeros(2, 5, 3))


def test_data_end_projection_gives_the_basis_coefficients():
    """DataEndProjection codes nothing until set, then exactly ShapeBasis.coefficients (the
    coordinates past the basis's directions stay 0), with one learned width per coordinate."""
    from trainer.latent import DataEndProjection
    from trainer.shape_basis import fit_shape_basis

    rng = np.random.default_rng(0)
    template = rng.normal(size=(10, 3))
    ends = template + rng.normal(size=(6, 10, 3))
    basis = fit_shape_basis(ends, template, n=3)
    enc = DataEndProjection(10, 4)
    x = torch.from_numpy(ends).float()
    assert torch.equal(enc(x)[0], torch.zeros(6, 4))
    enc.set_projection(*basis.projection())
    mu, logvar = enc(x)
    assert torch.allclose(mu[:, :3].double(), basis.coefficients(torch.from_numpy(ends)), atol=1e-5)
    assert torch.equal(mu[:, 3], torch.zeros(6)) and logvar.shape == (6, 4)
    assert torch.allclose(logvar, torch.full((6, 4), 2 * math.log(0.1)))
    assert enc.logvar.requires_grad and not any(b.requires_grad for b in enc.buffers())
    with pytest.raises(ValueError, match="data ends"):
        enc(torch.zeros(2, 9, 3))
    with pytest.raises(ValueError, match="projection must be"):
        enc.set_projection(torch.zeros(10, 3), torch.zeros(5, 10, 3))
