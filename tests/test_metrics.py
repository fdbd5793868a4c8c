"""Tests of trainer.metrics, trainer.emd and trainer.tables (PointFlow-protocol generation metrics).

The reference implementations here are written from the definitions (brute-force numpy loops
and torch.cdist) and share no code with the module.
"""
import math

import numpy as np
import pytest
import torch
from scipy.optimize import linear_sum_assignment

from trainer import emd as E
from trainer import metrics as M
from trainer import tables as T

# ----------------------------------------------------------------------------- shape sets


def _rotations(rng, n):
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], 1)


def ellipsoids(n, points, seed, lo=0.75):
    """n ellipsoid surfaces with random semi-axes in [lo, 1] and random orientation."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, points, 3))
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    axes = rng.uniform(lo, 1.0, size=(n, 1, 3))
    return np.einsum("nij,npj->npi", _rotations(rng, n), d * axes)


def boxes(n, points, seed, lo=0.75):
    """n box surfaces (uniform on the faces) with random sides in [lo, 1], random orientation."""
    rng = np.random.default_rng(seed)
    out = np.empty((n, points, 3))
    for s in range(n):
        half = rng.uniform(lo, 1.0, size=3) / 2
        areas = np.array([half[1] * half[2], half[0] * half[2], half[0] * half[1]]).repeat(2)
        face = rng.choice(6, size=points, p=areas / areas.sum())
        p = rng.uniform(-1, 1, size=(points, 3)) * half
        axis, sign = face // 2, np.where(face % 2 == 0, 1.0, -1.0)
        p[np.arange(points), axis] = sign * half[axis]
        out[s] = p
    return np.einsum("nij,npj->npi", _rotations(rng, n), out)


# ----------------------------------------------------------------------------- references


def ref_chamfer(a, b):
    d = torch.cdist(torch.as_tensor(a), torch.as_tensor(b)).numpy() ** 2
    return d.min(1).mean() + d.min(0).mean()


def ref_matrix(A, B):
    return np.array([[ref_chamfer(a, b) for b in B] for a in A])


def ref_mmd(D):
    S, R = D.shape
    return sum(min(D[s, r] for s in range(S)) for r in range(R)) / R


def ref_cov(D):
    S, R = D.shape
    hit = set()
    for s in range(S):
        hit.add(min(range(R), key=lambda r: D[s, r]))
    return len(hit) / R


def ref_1nna(Dss, Drr, Dsr):
    S, R = Dsr.shape
    correct = 0
    for s in range(S):
        others = [(Dss[s, t], "s") for t in range(S) if t != s] + [(Dsr[s, r], "r") for r in range(R)]
        correct += min(others, key=lambda x: x[0])[1] == "s"
    for r in range(R):
        others = [(Drr[r, t], "r") for t in range(R) if t != r] + [(Dsr[s, r], "s") for s in range(S)]
        correct += min(others, key=lambda x: x[0])[1] == "r"
    return correct / (S + R)


def ref_jsd_pointflow(X, Y, res=28, bound=0.5, sphere=True, clouds=False, base=2.0):
    """PointFlow's JSD from its definition: a res^3 lattice over [-bound, bound]^3 (restricted
    to the ball of radius bound if sphere), each point to its nearest lattice point by brute
    force, histograms of point (or cloud) counts, JSD = H(M) - (H(P) + H(Q)) / 2."""
    g = np.linspace(-bound, bound, res)
    lattice = np.array([(x, y, z) for x in g for y in g for z in g])
    if sphere:
        lattice = lattice[np.sqrt((lattice**2).sum(1)) <= bound]

    def hist(Z):
        h = np.zeros(len(lattice))
        for cloud in Z:
            idx = np.argmin(((cloud[:, None, :] - lattice[None]) ** 2).sum(-1), axis=1)
            if clouds:
                idx = np.unique(idx)
            for i in idx:
                h[i] += 1
        return h / h.sum()

    def H(p):
        p = p[p > 0]
        return -(p * np.log(p)).sum() / math.log(base)

    p, q = hist(X), hist(Y)
    return H((p + q) / 2) - (H(p) + H(q)) / 2


# ----------------------------------------------------------------------------- CD / EMD values


def test_tiny_clouds_by_hand():
    # a = {(0,0,0), (1,0,0)}, b = {(0,0,0), (0,2,0)}
    # CD: a->b nearest squared distances 0 and 1 (mean 0.5); b->a 0 and 4 (mean 2); CD = 2.5.
    # EMD: identity matching costs 0 + sqrt(5), the swap 2 + 1; EMD = sqrt(5) / 2.
    a = np.array([[0.0, 0, 0], [1, 0, 0]])
    b = np.array([[0.0, 0, 0], [0, 2, 0]])
    assert M.chamfer_distance(a, b) == pytest.approx(2.5)
    assert E.emd_exact(a, b) == pytest.approx(math.sqrt(5) / 2)
    # a = {0, 1, 2} and b = {1, 2, 3} on the x axis (b is a shifted by 1).
    # CD: a->b squared distances 1, 0, 0 (mean 1/3); b->a 0, 0, 1 (mean 1/3); CD = 2/3.
    # EMD: on a line the sorted matching is optimal, every distance is 1: EMD = 1 (the matching
    # 0->3, 1->1, 2->2 ties with it -- a degenerate case for the auction).
    a3 = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]])
    b3 = a3 + [1.0, 0, 0]
    assert M.chamfer_distance(a3, b3) == pytest.approx(2 / 3)
    assert E.emd_exact(a3, b3) == pytest.approx(1.0)
    res = E.emd_approx(torch.tensor(np.stack([a, a]), dtype=torch.float32)[:1],
                       torch.tensor(np.stack([b, b]), dtype=torch.float32)[:1])
    assert res.emd.item() == pytest.approx(math.sqrt(5) / 2, rel=1e-6)
    res3 = E.emd_approx(torch.tensor(a3[None]), torch.tensor(b3[None]))
    assert res3.emd.item() == pytest.approx(1.0, rel=1e-6)
    assert res3.lower_bound.item() <= 1.0 + 1e-6


def test_chamfer_matrix_matches_bruteforce():
    rng = np.random.default_rng(0)
    A, B = rng.normal(size=(5, 50, 3)), rng.uniform(-1, 1, size=(4, 50, 3))
    calls = []
    D = M.pairwise_chamfer(A, B, progress=lambda n, total: calls.append((n, total)))
    np.testing.assert_allclose(D, ref_matrix(A, B), rtol=1e-9)
    assert sum(n for n, _ in calls) == calls[0][1] == 2 * 5 * 4
    from rich.progress import Progress

    with Progress(disable=True) as bar:
        M.pairwise_chamfer(A, B, progress=bar)
        assert bar.tasks[0].completed == bar.tasks[0].total == 2 * 5 * 4
    Dsym = M.pairwise_chamfer(A)
    np.testing.assert_allclose(Dsym, ref_matrix(A, A), rtol=1e-9, atol=1e-12)
    assert M.chamfer_distance(A[0], B[1]) == pytest.approx(ref_chamfer(A[0], B[1]))


@pytest.mark.parametrize("kind", ["uniform", "gaussian"])
def test_emd_approx_within_one_percent_of_exact(kind):
    g = torch.Generator().manual_seed(1 if kind == "uniform" else 2)
    draw = torch.rand if kind == "uniform" else torch.randn
    a, b = draw(6, 256, 3, generator=g), draw(6, 256, 3, generator=g)
    res = E.emd_approx(a, b)
    exact = np.array([E.emd_exact(a[p], b[p]) for p in range(len(a))])
    rel = (res.emd.numpy() - exact) / exact
    assert rel.max() < 1e-2
    assert rel.min() > -1e-6  # a permutation's cost is never below the optimum
    # The certificate brackets the exact value and is itself within the default tolerance.
    assert (res.lower_bound.numpy() <= exact * (1 + 1e-6)).all()
    assert res.rel_error_bound.max().item() <= E.EMD_APPROX_TOL * (1 + 1e-6)
    assert res.emd.dtype == torch.float64 and res.exact.dtype == torch.bool


def test_emd_approx_streams_pairs_through_a_small_pool():
    g = torch.Generator().manual_seed(4)
    a, b = torch.randn(7, 96, 3, generator=g), torch.rand(7, 96, 3, generator=g)
    threads = torch.get_num_threads()
    res, stats = E.emd_approx(a, b, memory_mb=0.16, return_stats=True)  # room for 2 pairs
    assert stats["pool"] == 2 and torch.get_num_threads() == threads
    exact = np.array([E.emd_exact(a[p], b[p]) for p in range(7)])
    np.testing.assert_array_less(res.lower_bound.numpy(), exact * (1 + 1e-6))
    np.testing.assert_array_less(exact * (1 - 1e-6), res.emd.numpy())
    assert ((res.emd.numpy() - exact) / exact).max() < 1e-2


def test_emd_approx_degenerate_inputs():
    x = torch.rand(3, 20, 3)
    same = E.emd_approx(x, x)
    assert torch.all(same.emd == 0) and bool(same.exact.all())
    # Duplicated points: every point has an exact twin, yet the EMD is not zero.
    a = torch.tensor([[[0.0, 0, 0], [0, 0, 0], [1, 0, 0]]])
    b = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [1, 0, 0]]])
    assert E.emd_approx(a, b).emd.item() == pytest.approx(1 / 3, rel=1e-5)
    one = E.emd_approx(torch.zeros(2, 1, 3), torch.ones(2, 1, 3))
    np.testing.assert_allclose(one.emd.numpy(), math.sqrt(3))
    with pytest.raises(ValueError):
        E.emd_approx(torch.rand(2, 5, 3), torch.rand(2, 6, 3))


def test_pairwise_emd_exact_and_approx_agree():
    rng = np.random.default_rng(3)
    A = rng.normal(size=(4, 64, 3))
    B = rng.normal(size=(3, 64, 3))
    De = E.pairwise_emd(A, B, exact=True)
    Da, bound = E.pairwise_emd(A, B, batch=5, return_bound=True)
    assert De.shape == Da.shape == (4, 3)
    assert np.all(Da >= De * (1 - 1e-6)) and np.all(Da <= De * (1 + 1e-2))
    assert 0 <= bound <= 1e-2
    Ds = E.pairwise_emd(A)
    assert np.allclose(Ds, Ds.T) and np.all(np.diag(Ds) == 0)
    np.testing.assert_allclose(Ds[0, 1], E.emd_exact(A[0], A[1]), rtol=1e-2)


# ----------------------------------------------------------------------------- set metrics


def test_identical_sets_score_as_memorisation():
    X = ellipsoids(12, 64, seed=5)
    out = M.compute_all_metrics(X, X.copy())
    for d in ("CD", "EMD"):
        assert out[f"COV-{d}"] == 1.0
        assert out[f"MMD-{d}"] == pytest.approx(0.0, abs=1e-12)
        assert out[f"1-NNA-{d}"] == 0.0
    assert out["JSD"] == pytest.approx(0.0, abs=1e-12)


def test_same_distribution_gives_chance_level_1nna():
    out = M.compute_all_metrics(ellipsoids(64, 256, seed=10), ellipsoids(64, 256, seed=11), emd="none")
    assert 0.35 <= out["1-NNA-CD"] <= 0.65
    assert math.isnan(out["MMD-EMD"])


def test_different_distributions_are_separated():
    out = M.compute_all_metrics(ellipsoids(64, 256, seed=12), boxes(64, 256, seed=13), emd="none")
    assert out["1-NNA-CD"] > 0.95
    # EMD on a small problem (noisier: 12 shapes of 128 points per set): the approximate and
    # the exact EMD give the same set metrics, clearly above chance.
    X, Y = ellipsoids(12, 128, seed=14), boxes(12, 128, seed=15)
    approx, exact = M.compute_all_metrics(X, Y), M.compute_all_metrics(X, Y, emd="exact")
    assert approx["1-NNA-EMD"] == exact["1-NNA-EMD"] >= 0.75
    assert approx["COV-EMD"] == exact["COV-EMD"]
    assert exact["MMD-EMD"] <= approx["MMD-EMD"] <= exact["MMD-EMD"] * (1 + E.EMD_APPROX_TOL)
    assert approx["protocol"]["emd_certified_rel_error_max"] <= E.EMD_APPROX_TOL
    assert exact["protocol"]["emd_certified_rel_error_max"] == 0.0


def test_set_metrics_match_independent_implementation():
    rng = np.random.default_rng(7)
    X, Y = rng.normal(size=(6, 40, 3)), rng.normal(size=(7, 40, 3)) * [1.0, 1.3, 0.8]
    out = M.compute_all_metrics(X, Y, normalization="none", emd="none")
    Dss, Drr, Dsr = ref_matrix(X, X), ref_matrix(Y, Y), ref_matrix(X, Y)
    assert out["MMD-CD"] == pytest.approx(ref_mmd(Dsr), rel=1e-9)
    assert out["COV-CD"] == pytest.approx(ref_cov(Dsr))
    assert out["1-NNA-CD"] == pytest.approx(ref_1nna(Dss, Drr, Dsr))
    # The matrix-level functions on random matrices (no geometry) as well.
    Dsr2 = rng.random((5, 9))
    Dss2, Drr2 = rng.random((5, 5)), rng.random((9, 9))
    Dss2, Drr2 = Dss2 + Dss2.T, Drr2 + Drr2.T
    assert M.mmd(Dsr2) == pytest.approx(ref_mmd(Dsr2))
    assert M.coverage(Dsr2) == pytest.approx(ref_cov(Dsr2))
    assert M.one_nn_accuracy(Dss2, Drr2, Dsr2) == pytest.approx(ref_1nna(Dss2, Drr2, Dsr2))


# ----------------------------------------------------------------------------- JSD


def test_jsd_zero_symmetric_positive():
    X = M.normalize_clouds(ellipsoids(8, 200, seed=20))
    Y = M.normalize_clouds(boxes(8, 200, seed=21))
    for mode in M.JSD_MODES:
        assert M.jsd_between_point_cloud_sets(X, X, mode=mode) == pytest.approx(0.0, abs=1e-12)
        xy = M.jsd_between_point_cloud_sets(X, Y, mode=mode)
        assert xy == pytest.approx(M.jsd_between_point_cloud_sets(Y, X, mode=mode), rel=1e-12)
        assert 0 < xy <= 1
        shifted = M.jsd_between_point_cloud_sets(X, X * 0.5 + 0.3, mode=mode)
        assert shifted > 0.05


@pytest.mark.parametrize("mode,clouds,base", [("dpm3d", False, 2.0), ("cube", False, 2.0),
                                              ("dpm3d", True, math.e)])
def test_jsd_matches_pointflow_definition(mode, clouds, base):
    rng = np.random.default_rng(22)
    X = rng.uniform(-1, 1, size=(3, 60, 3))
    Y = rng.normal(scale=0.4, size=(4, 60, 3))
    got = M.jsd_between_point_cloud_sets(X, Y, resolution=12, mode=mode,
                                         count="clouds" if clouds else "points", base=base)
    if mode == "dpm3d":
        want = ref_jsd_pointflow(X, Y, res=12, bound=0.5, sphere=True, clouds=clouds, base=base)
    else:
        want = ref_jsd_pointflow(X, Y, res=12, bound=1.0, sphere=False, clouds=clouds, base=base)
    assert got == pytest.approx(want, rel=1e-9, abs=1e-12)


# ----------------------------------------------------------------------------- normalisation


def test_normalize_clouds():
    rng = np.random.default_rng(30)
    X = rng.normal(size=(5, 100, 3)) * [3.0, 1.0, 0.5] + rng.normal(size=(5, 1, 3)) * 10
    Z = M.normalize_clouds(X)  # shape_bbox is the default
    lo, hi = Z.min(1), Z.max(1)
    np.testing.assert_allclose((lo + hi) / 2, 0, atol=1e-12)
    np.testing.assert_allclose(((hi - lo) / 2).max(1), 1.0)
    U = M.normalize_clouds(X, "shape_sphere")
    np.testing.assert_allclose(U.mean(1), 0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(U, axis=-1).max(1), 1.0)
    Y = rng.normal(size=(4, 100, 3))
    Gx = M.normalize_clouds(X, "global", reference=Y)
    Gy = M.normalize_clouds(Y, "global", reference=X)
    both = np.concatenate([Gx, Gy]).reshape(-1, 3)
    np.testing.assert_allclose(both.mean(0), 0, atol=1e-12)
    assert np.linalg.norm(both, axis=1).max() == pytest.approx(1.0)
    np.testing.assert_array_equal(M.normalize_clouds(X, "none"), X)
    with pytest.raises(ValueError, match="shape_bbox.*shape_unit.*shape_sphere.*global.*none"):
        M.normalize_clouds(X, "unit_cube")


def test_shape_unit_is_dpm3d_by_hand():
    """DPM3D's shape_unit: shift by the centroid, divide by the std (Bessel) of the 3N raw
    coordinates. Two points (0,0,0), (2,0,0): coordinates 0,0,0,2,0,0 have mean 1/3 and sample
    variance (5/9 + 25/9) / 5 = 2/3, so the points land at x = +-1 / sqrt(2/3) = +-sqrt(3/2)."""
    X = np.array([[[0.0, 0, 0], [2.0, 0, 0]]])
    U = M.normalize_clouds(X, "shape_unit")
    np.testing.assert_allclose(U[0], [[-math.sqrt(1.5), 0, 0], [math.sqrt(1.5), 0, 0]], rtol=1e-12)
    # the std is of the raw coordinates, before centring: moving the cloud changes the scale
    moved = M.normalize_clouds(X + [0.0, 0.0, 6.0], "shape_unit")
    assert abs(moved[0, 1, 0]) < 0.5 * math.sqrt(1.5)
    # a cloud whose 3N coordinates are all equal has zero spread: translated only
    np.testing.assert_array_equal(M.normalize_clouds(np.full((1, 4, 3), 2.0), "shape_unit"), 0.0)
    # and the sphere convention is a different number on the same cloud
    np.testing.assert_allclose(M.normalize_clouds(X, "shape_sphere")[0, :, 0], [-1.0, 1.0])


def test_chamfer_queries_use_the_given_threads(monkeypatch):
    """--threads reaches the KD-tree queries (cKDTree's workers), not every core regardless."""
    seen = []
    real = M.cKDTree

    class Recording:
        def __init__(self, data):
            self.tree = real(data)

        def query(self, x, k=1, workers=1):
            seen.append(workers)
            return self.tree.query(x, k=k, workers=workers)

    monkeypatch.setattr(M, "cKDTree", Recording)
    X, Y = ellipsoids(3, 32, seed=1), boxes(3, 32, seed=2)
    M.compute_all_metrics(X, Y, emd="none", workers=1)
    assert seen and set(seen) == {1}
    seen.clear()
    M.compute_all_metrics(X, Y, emd="none", workers=2)
    assert set(seen) == {2}


def test_format_table_and_protocol():
    out = M.compute_all_metrics(ellipsoids(6, 64, seed=40), boxes(6, 64, seed=41), emd="exact",
                                jsd_mode="dpm3d")
    proto = out["protocol"]
    assert proto["name"] == "PointFlow" and proto["normalization"] == "shape_bbox"
    assert (proto["n_samples"], proto["n_references"], proto["n_points"]) == (6, 6, 64)
    assert proto["emd_exact"] and proto["jsd_mode"] == "dpm3d" and proto["jsd_resolution"] == 28
    table = T.format_table(out)
    assert "MMD-CD (x10^3)" in table and "JSD dpm3d (x10^2)" in table and "the published one" in table
    assert "JSD cube (x10^2)" in T.format_table(M.compute_all_metrics(ellipsoids(6, 64, seed=40), boxes(6, 64, seed=41),
                                                                     emd="none", jsd_mode="cube"))
    assert f"{out['MMD-CD'] * 1e3:.2f}" in table and f"{out['1-NNA-EMD'] * 100:.2f}" in table
    with pytest.raises(ValueError):
        M.compute_all_metrics(ellipsoids(2, 8, 0), ellipsoids(2, 8, 1), emd="sinkhorn")
