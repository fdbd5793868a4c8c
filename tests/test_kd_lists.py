"""The face kernel's step-to-step nearest neighbours (pipeline.geometry.kd_lists) against a
fresh exact search (cKDTree) at every step, through slow drifts, fast outliers and ties."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from pipeline.geometry.kd_lists import NearestInMoving, NearestOfMoving, _build_tree


def _moves(rng, shape, steps, fast_fraction=0.01):
    """Positions over steps: everything drifts slowly, a few points jump far every step."""
    x = rng.random(shape)
    for _ in range(steps):
        x = x + 1e-3 * rng.standard_normal(shape)
        fast = rng.random(shape[0]) < fast_fraction
        x[fast] += 0.2 * rng.standard_normal((int(fast.sum()), shape[1]))
        yield x.copy()


def _same_distances(found_d2, reference, queries, exact_d):
    # indices may differ only at exact ties: compare the distances, which are unique then
    assert np.allclose(found_d2, exact_d**2, rtol=0, atol=1e-13)


@pytest.mark.parametrize("dims", [3, 6])
def test_nearest_of_moving_queries_matches_a_fresh_search(dims):
    rng = np.random.default_rng(0)
    refs = rng.random((800, dims))
    tree = cKDTree(refs)
    index = NearestOfMoving(refs, list_length=8)
    for q in _moves(rng, (500, dims), 60):
        i, d2 = index.query(q)
        d, exact = tree.query(q)
        _same_distances(d2, refs, q, d)
        assert np.allclose(d2, ((q - refs[i]) ** 2).sum(1))
    # the lists did their job: far fewer fresh searches than rows times steps
    assert index.searches < 0.3 * 500 * 60


@pytest.mark.parametrize("dims", [3, 6])
def test_nearest_in_moving_cloud_matches_a_fresh_search(dims):
    rng = np.random.default_rng(1)
    queries = rng.random((900, dims))
    index = NearestInMoving(queries, leaf_size=8)
    for x in _moves(rng, (600, dims), 60):
        i, d2 = index.query(x)
        d, _ = cKDTree(x).query(queries)
        _same_distances(d2, x, queries, d)
        assert np.allclose(d2, ((queries - x[i]) ** 2).sum(1))
    assert index.rebuilds < 60  # snapshots are kept over several steps


def test_ties_go_to_the_lower_index_and_tiny_clouds_work():
    queries = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    cloud = np.array([[0.5, 0.0, 0.0], [-0.5, 0.0, 0.0], [0.5, 0.0, 0.0]])  # 0 and 2 coincide
    i, d2 = NearestInMoving(queries).query(cloud)
    assert i.tolist() == [0, 0] and np.allclose(d2, [0.25, 0.25])
    i, d2 = NearestOfMoving(cloud, list_length=8).query(queries)  # the list holds every reference
    assert np.allclose(d2, [0.25, 0.25])


def test_tree_nodes_cover_their_points():
    rng = np.random.default_rng(2)
    pts = rng.random((300, 6))
    order, first, stop, child, lo, hi = _build_tree(pts, 8)
    assert sorted(order.tolist()) == list(range(300))
    for node in range(len(first)):
        inside = pts[order[first[node]:stop[node]]]
        assert np.all(inside >= lo[node]) and np.all(inside <= hi[node])
        if child[node, 0] >= 0:
            assert child[node, 0] > node and child[node, 1] > node  # a reverse sweep is bottom-up
            assert (first[child[node, 0]], stop[child[node, 1]]) == (first[node], stop[node])
        else:
            assert stop[node] - first[node] <= 8
