"""Tests of trainer.emd_cpu, the compiled CPU auction of the EMD metric: hand values, the
certificate against the exact assignment, degenerate inputs, threads, and bad input."""
from __future__ import annotations

import math

import numpy as np
import pytest

from trainer import emd as E
from trainer import emd_cpu as EC


def test_hand_values():
    # a = {(0,0,0), (1,0,0)}, b = {(0,0,0), (0,2,0)}: identity costs 0 + sqrt(5), the swap 2 + 1,
    # so EMD = sqrt(5) / 2 with the identity assignment.
    a = np.array([[0.0, 0, 0], [1, 0, 0]])
    b = np.array([[0.0, 0, 0], [0, 2, 0]])
    res = EC.emd_auction_cpu(a, b)
    assert res.emd == pytest.approx(math.sqrt(5) / 2, rel=1e-12)
    assert list(res.assignment) == [0, 1]
    assert res.lower_bound <= res.emd and res.rel_error_bound <= 1e-2
    # On a line the sorted matching is optimal: {0, 1, 2} -> {1, 2, 3} costs 1 per point.
    a3 = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]])
    res3 = EC.emd_auction_cpu(a3, a3 + [1.0, 0, 0])
    assert res3.emd == pytest.approx(1.0, rel=1e-12)
    assert res3.lower_bound <= 1.0
    assert sorted(res3.assignment) == [0, 1, 2]


@pytest.mark.parametrize("kind,n", [("uniform", 256), ("gaussian", 300), ("shifted", 500)])
def test_certificate_brackets_the_exact_emd(kind, n):
    rng = np.random.default_rng({"uniform": 1, "gaussian": 2, "shifted": 3}[kind])
    for _ in range(3):
        if kind == "uniform":
            a, b = rng.random((n, 3)), rng.random((n, 3))
        elif kind == "gaussian":
            a, b = rng.normal(size=(n, 3)), rng.normal(size=(n, 3)) * [1.0, 0.5, 2.0]
        else:  # two clusters against one: the transport crosses the cloud
            a = np.concatenate([rng.normal(size=(n // 2, 3)) * 0.1 - 1, rng.normal(size=(n - n // 2, 3)) * 0.1 + 1])
            b = rng.normal(size=(n, 3)) * 0.3
        exact = E.emd_exact(a, b)
        res = EC.emd_auction_cpu(a, b)
        assert sorted(res.assignment) == list(range(n))  # a permutation
        # emd is the float64 cost of that permutation, so never below the optimum.
        assert res.emd == pytest.approx(np.linalg.norm(a - b[res.assignment], axis=1).mean(), rel=1e-12)
        assert res.emd >= exact * (1 - 1e-12)
        assert res.lower_bound <= exact
        assert res.rel_error_bound <= 1e-2
        assert (res.emd - exact) / exact <= res.rel_error_bound + 1e-12


def test_tighter_tolerance_is_met_and_costs_more_bids():
    rng = np.random.default_rng(5)
    a, b = rng.random((400, 3)), rng.normal(size=(400, 3))
    exact = E.emd_exact(a, b)
    loose, tight = EC.emd_auction_cpu(a, b, tol=1e-1), EC.emd_auction_cpu(a, b, tol=1e-3)
    assert loose.rel_error_bound <= 1e-1 and tight.rel_error_bound <= 1e-3
    assert tight.bids > loose.bids
    assert (tight.emd - exact) / exact <= 1e-3 and tight.lower_bound <= exact


def test_degenerate_inputs():
    x = np.random.default_rng(6).random((40, 3))
    same = EC.emd_auction_cpu(x, x)
    assert same.emd == 0.0 and same.rel_error_bound == 0.0
    # Every point has an exact twin, yet the EMD is not zero (1/3).
    a = np.array([[0.0, 0, 0], [0, 0, 0], [1, 0, 0]])
    b = np.array([[0.0, 0, 0], [1, 0, 0], [1, 0, 0]])
    res = EC.emd_auction_cpu(a, b)
    assert res.emd == pytest.approx(1 / 3, rel=1e-12) and res.lower_bound <= 1 / 3
    one = EC.emd_auction_cpu(np.zeros((1, 3)), np.ones((1, 3)))
    assert one.emd == pytest.approx(math.sqrt(3))
    far = EC.emd_auction_cpu(x + 1000.0, x[::-1] + 1000.0)  # far from the origin: float32 still certified
    assert far.lower_bound <= E.emd_exact(x, x[::-1]) <= far.emd


def test_bad_input_names_the_problem():
    with pytest.raises(ValueError, match="equal-size"):
        EC.emd_auction_cpu(np.zeros((5, 3)), np.zeros((6, 3)))
    bad = np.zeros((4, 3))
    bad[2, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        EC.emd_auction_cpu(bad, np.zeros((4, 3)))
    A = np.zeros((3, 4, 3))
    A[1, 0, 0] = np.inf
    with pytest.raises(ValueError, match="cloud 1 of A"):
        EC.pairwise_emd_cpu(A, np.zeros((2, 4, 3)), np.array([0]), np.array([0]))


def test_threads_give_the_same_numbers_and_tick_every_pair():
    rng = np.random.default_rng(7)
    A, B = rng.normal(size=(5, 128, 3)), rng.random((4, 128, 3))
    rows, cols = (x.ravel() for x in np.meshgrid(np.arange(5), np.arange(4), indexing="ij"))
    ticks = []
    one, lb1 = EC.pairwise_emd_cpu(A, B, rows, cols, threads=1)
    two, lb2 = EC.pairwise_emd_cpu(A, B, rows, cols, threads=2, tick=ticks.append)
    np.testing.assert_array_equal(one, two)
    np.testing.assert_array_equal(lb1, lb2)
    assert sum(ticks) == 20


def test_pairwise_emd_uses_the_compiled_auction_on_the_cpu():
    rng = np.random.default_rng(8)
    A, B = rng.normal(size=(4, 96, 3)), rng.normal(size=(3, 96, 3))
    D, bound = E.pairwise_emd(A, B, return_bound=True, threads=2)
    De = E.pairwise_emd(A, B, exact=True)
    direct = [EC.emd_auction_cpu(A[i], B[j]).emd for i in range(4) for j in range(3)]
    np.testing.assert_array_equal(D.ravel(), direct)
    assert np.all(D >= De * (1 - 1e-12)) and np.all(D <= De * (1 + 1e-2)) and bound <= 1e-2
    Ds = E.pairwise_emd(A, threads=2)
    assert np.allclose(Ds, Ds.T) and np.all(np.diag(Ds) == 0)
    assert Ds[0, 1] == EC.emd_auction_cpu(A[0], A[1]).emd
