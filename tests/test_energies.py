"""Each DDK term: hand-computed values, closed-form gradient vs autograd/finite differences,
and the KD-tree fast path vs a plain torch.cdist reference."""

import numpy as np
import pytest
import torch

from pipeline.geometry import energies as E
from pipeline.geometry.neighbors import PointIndex, knn_self, nearest
from pipeline.geometry.template import sphere_mesh
from pipeline.geometry.topology import topology_from_faces

TETRA_V = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=torch.float64)
TETRA_F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
SQUARE = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], dtype=torch.float64)


@pytest.fixture
def tetra():
    return TETRA_V[None].clone(), topology_from_faces(TETRA_F, 4).to("cpu", torch.float64)


def test_topology_of_tetrahedron(tetra):
    _, topo = tetra
    assert topo.edges.shape == (6, 2) and topo.pairs.shape == (12, 2)
    assert torch.equal(topo.degree, torch.full((4,), 3.0, dtype=torch.float64))


def test_edge_length_hand_value(tetra):
    x, topo = tetra
    # three unit edges from the origin, three of length sqrt(2): 3*1 + 3*2
    assert E.edge_length(x, topo).item() == pytest.approx(9.0)


def test_laplacian_hand_value(tetra):
    x, topo = tetra
    delta = E.laplacian_coordinates(x, topo)[0]
    assert torch.allclose(delta[0], torch.tensor([-1 / 3, -1 / 3, -1 / 3], dtype=torch.float64))
    assert torch.allclose(delta[1], torch.tensor([1.0, -1 / 3, -1 / 3], dtype=torch.float64))
    # |d0|^2 = 1/3, |d1|^2 = |d2|^2 = |d3|^2 = 1 + 2/9; sum = 4. Against its own delta: 0.
    assert E.laplacian(x, topo, torch.zeros_like(x)).item() == pytest.approx(4.0)
    assert E.laplacian(x, topo, delta[None]).item() == pytest.approx(0.0)


def test_normal_consistency_hand_value(tetra):
    x, topo = tetra
    normals = torch.zeros_like(x)
    normals[..., 2] = 1.0
    # only pairs touching the apex (0,0,1) have a z offset: 3 pairs each way, <.,n>^2 = 1
    assert E.normal_consistency(x, topo, normals).item() == pytest.approx(6.0)


def test_potential_hand_value():
    x = SQUARE[None]
    # k=2: the two side neighbours at distance 1 -> 1/(1+1) each; 4 points * 2 * 0.5
    assert E.potential(x, knn_self(x, 2)).item() == pytest.approx(4.0)
    # k=3 adds the diagonal (d^2 = 2): 4 * (0.5 + 0.5 + 1/3)
    assert E.potential(x, knn_self(x, 3)).item() == pytest.approx(16 / 3)


def test_chamfer_hand_value():
    x = torch.tensor([[[0.0, 0, 0], [1, 0, 0]]], dtype=torch.float64)
    y = torch.tensor([[[0.0, 0, 1]]], dtype=torch.float64)
    _, i_xy = nearest(x, y)
    _, i_yx = nearest(y, x)
    # forward: |(0,0,-1)|^2 + |(1,0,-1)|^2 = 1 + 2; backward: min(1, 2) = 1
    assert E.chamfer(x, y, i_xy, i_yx).item() == pytest.approx(4.0)


def _random_mesh(n=40, seed=0):
    v, f = sphere_mesh(n)
    g = torch.Generator().manual_seed(seed)
    x = torch.tensor(v) + 0.05 * torch.randn(v.shape, generator=g, dtype=torch.float64)
    return x[None], topology_from_faces(f, n).to("cpu", torch.float64)


def _terms(x, topo, seed=1):
    """(value_fn, grad_fn) pairs with every neighbour assignment frozen at x."""
    g = torch.Generator().manual_seed(seed)
    y = torch.randn((1, 30, 3), generator=g, dtype=torch.float64)
    normals = torch.nn.functional.normalize(torch.randn((1, x.shape[1], 3), generator=g, dtype=torch.float64), dim=-1)
    delta_ref = torch.randn(x.shape, generator=g, dtype=torch.float64) * 0.1
    _, i_xy = nearest(x, y)
    _, i_yx = nearest(y, x)
    knn = knn_self(x, 4)
    return {
        "chamfer": (lambda z: E.chamfer(z, y, i_xy, i_yx), lambda z: E.chamfer_grad(z, y, i_xy, i_yx)),
        "normal": (lambda z: E.normal_consistency(z, topo, normals), lambda z: E.normal_consistency_grad(z, topo, normals)),
        "laplacian": (lambda z: E.laplacian(z, topo, delta_ref), lambda z: E.laplacian_grad(z, topo, delta_ref)),
        "edge": (lambda z: E.edge_length(z, topo), lambda z: E.edge_length_grad(z, topo)),
        "potential": (lambda z: E.potential(z, knn), lambda z: E.potential_grad(z, knn)),
    }


@pytest.mark.parametrize("name", ["chamfer", "normal", "laplacian", "edge", "potential"])
def test_gradient_matches_finite_differences(name):
    x, topo = _random_mesh()
    value, grad = _terms(x, topo)[name]
    assert torch.autograd.gradcheck(lambda z: value(z), (x.clone().requires_grad_(True),), eps=1e-6, atol=1e-5)
    z = x.clone().requires_grad_(True)
    (auto,) = torch.autograd.grad(value(z).sum(), z)
    assert torch.allclose(grad(x), auto, rtol=1e-10, atol=1e-10)
    # and one explicit central difference on a coordinate, independent of autograd
    h = 1e-6
    e = torch.zeros_like(x)
    e[0, 7, 1] = h
    fd = (value(x + e) - value(x - e)).item() / (2 * h)
    assert fd == pytest.approx(grad(x)[0, 7, 1].item(), rel=1e-5, abs=1e-7)


def _cdist_chamfer(x, y):
    d = torch.cdist(x, y) ** 2
    return d.min(-1).values.sum(-1) + d.min(-2).values.sum(-1)


def _cdist_potential(x, k):
    d = torch.cdist(x, x) ** 2
    d = d + torch.diag_embed(torch.full(d.shape[:2], float("inf"), dtype=d.dtype))
    nn_d = torch.topk(d, k, dim=-1, largest=False).values
    return (1.0 / (1.0 + nn_d)).sum((-1, -2))


@pytest.mark.parametrize("n, m", [(17, 33), (512, 700), (4096, 4096)])
def test_chamfer_fast_path_matches_cdist(n, m):
    g = torch.Generator().manual_seed(n)
    x = torch.rand((2, n, 3), generator=g, dtype=torch.float64)
    y = torch.rand((2, m, 3), generator=g, dtype=torch.float64)
    _, i_xy = PointIndex(y).query(x)
    _, i_yx = PointIndex(x).query(y)
    i_xy, i_yx = i_xy[..., 0], i_yx[..., 0]
    z = x.clone().requires_grad_(True)
    ref = _cdist_chamfer(z, y)
    (ref_grad,) = torch.autograd.grad(ref.sum(), z)
    assert torch.allclose(E.chamfer(x, y, i_xy, i_yx), ref, rtol=1e-9)
    assert torch.allclose(E.chamfer_grad(x, y, i_xy, i_yx), ref_grad, rtol=1e-7, atol=1e-9)


@pytest.mark.parametrize("n", [16, 600, 4096])
def test_potential_fast_path_matches_cdist(n):
    g = torch.Generator().manual_seed(n)
    x = torch.rand((2, n, 3), generator=g, dtype=torch.float64)
    knn = knn_self(x, 8)
    z = x.clone().requires_grad_(True)
    ref = _cdist_potential(z, 8)
    (ref_grad,) = torch.autograd.grad(ref.sum(), z)
    assert torch.allclose(E.potential(x, knn), ref, rtol=1e-9)
    assert torch.allclose(E.potential_grad(x, knn), ref_grad, rtol=1e-7, atol=1e-9)


def test_brute_force_path_matches_kdtree(monkeypatch):
    """The accelerator path (chunked matmul) gives the same neighbours as the KD-tree."""
    import pipeline.geometry.neighbors as nb

    g = torch.Generator().manual_seed(3)
    x = torch.rand((2, 300, 3), generator=g, dtype=torch.float64)
    y = torch.rand((2, 500, 3), generator=g, dtype=torch.float64)
    d_tree, i_tree = nb.PointIndex(y).query(x, 3)
    monkeypatch.setattr(nb, "_use_kdtree", lambda t: False)
    monkeypatch.setattr(nb, "_CHUNK_ELEMENTS", 10_000)  # force several chunks
    d_brute, i_brute = nb.PointIndex(y).query(x, 3)
    assert torch.equal(i_tree, i_brute) and torch.allclose(d_tree, d_brute)


def test_knn_self_excludes_self_even_with_duplicates():
    x = torch.tensor([[[0.0, 0, 0], [0, 0, 0], [1, 0, 0], [3, 0, 0]]])
    idx = knn_self(x, 2)
    own = torch.arange(4).view(1, 4, 1)
    assert not (idx == own).any()
    assert idx[0, 0, 0] == 1 and idx[0, 1, 0] == 0


def test_smooth_over_graph_hand_value_and_constants():
    """One pass on a 3-vertex path graph (neighbours 0:[1], 1:[0, 2] as [0, 2], 2:[1]), by hand."""
    from pipeline.geometry.energies import smooth_over_graph

    nb = torch.tensor([[1, 1], [0, 2], [1, 1]])
    f = torch.tensor([[[1.0], [0.0], [4.0]]])  # (B=1, V=3, C=1)
    out = smooth_over_graph(f, nb, 1)
    assert torch.allclose(out, torch.tensor([[[0.5], [1.25], [2.0]]]))
    const = torch.full((2, 3, 3), 0.7)
    assert torch.allclose(smooth_over_graph(const, nb, 5), const)
    assert torch.equal(smooth_over_graph(f, nb, 0), f)


def test_gradient_smoothing_makes_the_ddk_motion_coherent():
    """The smoothed kernel's first interval has much less high-frequency motion than the paper's,
    and its schedule of passes falls linearly to the end value."""
    import sys

    from pipeline.geometry.ddk import DDKConfig, DeformationKernel

    sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[1]))
    from bench.roughness import rough_share

    g = torch.Generator().manual_seed(0)
    template = torch.randn(256, 3, generator=g) * 0.3
    targets = torch.randn(2, 256, 3, generator=g) * torch.tensor([0.5, 0.1, 0.1])
    shares = {}
    for passes in (0, 10):
        cfg = DDKConfig(steps=40, interval=10, relaxation_steps=16.0, lambda_p=0.01, noise_std_start=0.0,
                        smoothing_passes=passes, smoothing_passes_end=0)
        frames = DeformationKernel(cfg, template).run(targets, None, [0, 1]).frames.numpy()
        shares[passes] = float(np.mean([rough_share(f)[0][0] for f in frames]))
    assert shares[10] < 0.3 * shares[0], shares
    cfg = DDKConfig(steps=11, smoothing_passes=10, smoothing_passes_end=0)
    assert [cfg.smoothing(j) for j in (0, 5, 10)] == [10, 5, 0]


def test_add_rows_is_index_add_along_the_vertices():
    """add_rows (one flat index_add_ along dim 0, the fast path on a CPU) sums exactly what
    index_add_ along the vertex dimension does, bit for bit, for one shape and a batch."""
    from pipeline.geometry.energies import add_rows

    torch.manual_seed(0)
    for B in (1, 3):
        idx = torch.randint(0, 50, (400,))
        values = torch.randn(B, 400, 3)
        want = torch.zeros(B, 50, 3).index_add_(1, idx, values)
        assert torch.equal(add_rows(values, idx, 50), want)
    # by hand: rows 0 and 2 get 1 + 2 and 3, row 1 nothing
    got = add_rows(torch.tensor([[[1.0], [3.0], [2.0]]]), torch.tensor([0, 2, 0]), 3)
    assert got.flatten().tolist() == [3.0, 0.0, 3.0]


def test_queries_without_distances_give_the_same_assignments():
    """A DDK step asks for indices only; they are the ones the full query returns, and the kNN
    minus self keeps the order (the fast path when self comes first, the general one with duplicates)."""
    from pipeline.geometry.neighbors import PointIndex, drop_self

    torch.manual_seed(1)
    x, y = torch.randn(2, 300, 3), torch.randn(2, 200, 3)
    d2, idx = PointIndex(y).query(x, 3)
    none, idx2 = PointIndex(y).query(x, 3, distances=False)
    assert none is None and torch.equal(idx, idx2) and d2.shape == (2, 300, 3)
    _, knn = PointIndex(x).query(x, 5, distances=False)
    assert torch.equal(drop_self(knn), knn[..., 1:])
    dup = torch.cat([x[:, :1], x], 1)  # point 0 duplicated: self may come second
    _, knn = PointIndex(dup).query(dup, 5, distances=False)
    out = drop_self(knn)
    own = torch.arange(dup.shape[1]).view(1, -1, 1)
    assert out.shape == (2, 301, 4) and not (out == own).any()


def _hexagon_fan(centre):
    """A flat fan of six unit-circle neighbours around vertex 0 (z = 0 plane, counter-clockwise)."""
    ring = [[np.cos(a), np.sin(a), 0.0] for a in np.arange(6) * np.pi / 3]
    v = torch.tensor([centre] + ring, dtype=torch.float64)[None]
    f = np.array([[0, 1 + i, 1 + (i + 1) % 6] for i in range(6)])
    return v, topology_from_faces(f, 7).to("cpu", torch.float64)


def test_vertex_normals_hand_values(tetra):
    v, topo = _hexagon_fan([0.0, 0.0, 0.0])
    n = E.vertex_normals(v, topo)
    assert torch.allclose(n[0, 0], torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))
    # tetrahedron corner 0: its three faces have normals -x, -y, -z of area 1/2 each
    x, t = tetra
    assert torch.allclose(E.vertex_normals(x, t)[0, 0], -torch.ones(3, dtype=torch.float64) / np.sqrt(3))
    sphere_v, sphere_f = sphere_mesh(400)
    s = torch.tensor(sphere_v)[None]
    cos = (E.vertex_normals(s, topology_from_faces(sphere_f, len(sphere_v)).to("cpu", torch.float64)) * s).sum(-1)
    assert cos.min() > 0.99  # outward and radial


def test_tangential_relaxation_hand_values():
    # centre moved in the plane by (0.3, 0, 0): the umbrella vector (-0.3, 0, 0) is all tangential
    v, topo = _hexagon_fan([0.3, 0.0, 0.0])
    move = E.tangential_relaxation(v, topo)
    assert torch.allclose(move[0, 0], torch.tensor([-0.3, 0.0, 0.0], dtype=torch.float64), atol=1e-12)
    # centre lifted out of the plane: the umbrella vector is along the (symmetric) normal, removed
    v, topo = _hexagon_fan([0.0, 0.0, 0.4])
    assert torch.allclose(E.tangential_relaxation(v, topo)[0, 0], torch.zeros(3, dtype=torch.float64), atol=1e-12)
    # on a sphere the move is orthogonal to every vertex normal
    sphere_v, sphere_f = sphere_mesh(400)
    s = torch.tensor(sphere_v)[None] * torch.tensor([1.0, 1.0, 0.5], dtype=torch.float64)
    topo = topology_from_faces(sphere_f, len(sphere_v)).to("cpu", torch.float64)
    move = E.tangential_relaxation(s, topo)
    assert (move * E.vertex_normals(s, topo)).sum(-1).abs().max() < 1e-12
    assert move.norm(dim=-1).max() > 1e-3  # and not zero: an ellipsoid's spacing is uneven


def test_area_weighted_relaxation_hand_values():
    """The centre of a flat hexagon fan moved by (0.3, 0, 0): each ring vertex k (at angle k pi / 3)
    weighs a third of its two triangles' areas, 0.5 (sin 60 deg - 0.3 (sin a_k+1 - sin a_k))."""
    v, topo = _hexagon_fan([0.3, 0.0, 0.0])
    angles = np.arange(6) * np.pi / 3
    triangle = 0.5 * (np.sin(np.pi / 3) - 0.3 * (np.sin(np.roll(angles, -1)) - np.sin(angles)))  # (k, k + 1)
    weight = (triangle + np.roll(triangle, 1)) / 3.0
    ring = np.stack([np.cos(angles), np.sin(angles), np.zeros(6)], 1)
    expected = (weight[:, None] * ring).sum(0) / weight.sum() - np.array([0.3, 0.0, 0.0])
    assert np.allclose(E.vertex_areas(v, topo)[0, 1:].numpy(), weight, atol=1e-12)
    move = E.tangential_relaxation(v, topo, "area")[0, 0].numpy()
    assert np.allclose(move, expected, atol=1e-12)
    assert abs(move[0] + 0.3) > 0.01  # not the uniform move (-0.3, 0, 0)


def test_area_weighted_relaxation_evens_out_the_area_per_vertex():
    """A sphere's vertices bunched toward one pole, on an ellipsoid with a long thin axis: relaxed
    300 times and put back on the ellipsoid, the area-weighted umbrella evens out the area per vertex
    (its spread falls below half the start's), where the uniform one makes it uneven."""
    v, f = sphere_mesh(800)
    topo = topology_from_faces(f, len(v)).to("cpu", torch.float64)
    bunched = torch.tensor(v)[None] + torch.tensor([0.0, 0.0, 0.6], dtype=torch.float64)
    bunched = bunched / bunched.norm(dim=-1, keepdim=True)
    axes = torch.tensor([0.3, 0.3, 1.5], dtype=torch.float64)

    def spread(x):
        a = E.vertex_areas(x * axes, topo)[0]
        return float(a.std() / a.mean())

    relaxed = {}
    for weights in ("uniform", "area"):
        x = bunched.clone()
        for _ in range(300):
            y = x * axes
            y = y + 0.3 * E.tangential_relaxation(y, topo, weights)
            x = y / axes
            x = x / x.norm(dim=-1, keepdim=True)  # back on the ellipsoid
        relaxed[weights] = spread(x)
    assert relaxed["area"] < 0.5 * spread(bunched) and relaxed["area"] < 0.5 * relaxed["uniform"], relaxed


def test_weighted_edge_length_hand_value_and_gradient(tetra):
    x, topo = tetra
    # edges in topo.edges order; weight 2 on the first, 0 on the last, 1 elsewhere
    w = torch.ones((1, 6), dtype=torch.float64)
    w[0, 0], w[0, 5] = 2.0, 0.0
    lengths = ((x[0, topo.edges[:, 0]] - x[0, topo.edges[:, 1]]) ** 2).sum(-1)
    assert lengths.sum().item() == pytest.approx(9.0)
    expected = 9.0 + lengths[0].item() - lengths[5].item()
    assert E.edge_length(x, topo, w).item() == pytest.approx(expected)
    # weights of one are the plain edge term
    ones = torch.ones((1, 6), dtype=torch.float64)
    assert torch.allclose(E.edge_length_grad(x, topo, ones), E.edge_length_grad(x, topo))
    xr, topo_r = _random_mesh()
    wr = torch.rand((1, topo_r.edges.shape[0]), generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda z: E.edge_length(z, topo_r, wr), (xr.clone().requires_grad_(True),),
                                    eps=1e-6, atol=1e-5)
    h, e = 1e-6, torch.zeros_like(xr)
    e[0, 11, 2] = h
    fd = (E.edge_length(xr + e, topo_r, wr) - E.edge_length(xr - e, topo_r, wr)).item() / (2 * h)
    assert fd == pytest.approx(E.edge_length_grad(xr, topo_r, wr)[0, 11, 2].item(), rel=1e-6)


def test_off_target_ramp_and_slack_factors_hand_values(tetra):
    _, topo = tetra
    d = torch.tensor([[0.0, 0.2, 0.3, 0.5]], dtype=torch.float64)  # spacing 0.1: 0, 2, 3 and 5 spacings
    off = E.off_target_ramp(d, 0.1)
    assert torch.allclose(off, torch.tensor([[0.0, 0.0, 0.5, 1.0]], dtype=torch.float64))
    factors = E.slack_edge_factors(off, topo, 0.25)
    for (i, j), f in zip(topo.edges.tolist(), factors[0].tolist()):
        worst = round(max(off[0, i].item(), off[0, j].item()), 6)
        assert f == pytest.approx({0.0: 1.0, 0.5: 0.625, 1.0: 0.25}[worst])
