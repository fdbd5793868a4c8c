"""The face kernel's step-to-step nearest neighbours (pipeline.geometry.kd_lists) against a
fresh exact search (cKDTree) at every step, through slow drifts, fast outliers and ties."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from pipeline.geometry import kd_lists
from pipeline.geometry.kd_lists import NearestInMoving, NearestOfMoving, _build_tree, _moving_nearest, _node_max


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
@pytest.mark.parametrize("never_retake", [False, True])
def test_nearest_in_moving_cloud_matches_a_fresh_search(dims, never_retake, monkeypatch):
    if never_retake:  # every unproven query goes to the snapshot's widened tree
        monkeypatch.setattr(kd_lists, "MAX_SEARCHED_FRACTION", 1.0)
    rng = np.random.default_rng(1)
    queries = rng.random((900, dims))
    index = NearestInMoving(queries, leaf_size=8)
    for x in _moves(rng, (600, dims), 60):
        i, d2 = index.query(x)
        d, _ = cKDTree(x).query(queries)
        _same_distances(d2, x, queries, d)
        assert np.allclose(d2, ((queries - x[i]) ** 2).sum(1))
    if never_retake:
        assert index.rebuilds == 1 and index.searched > 0
    else:
        assert 1 < index.rebuilds < 30  # snapshots are retaken, but kept over several steps


@pytest.mark.parametrize("dims", [3, 6])
def test_snapshot_tree_widened_by_the_motion_finds_the_nearest(dims):
    rng = np.random.default_rng(5)
    snapshot = rng.random((700, dims))
    queries = rng.random((400, dims))
    tree = _build_tree(snapshot, 8)
    order, first, stop, child, lo, hi = tree
    x = snapshot + 0.02 * rng.standard_normal(snapshot.shape)
    x[:10] += 0.5 * rng.standard_normal((10, dims))  # a few moved far
    motion = np.linalg.norm(x - snapshot, axis=1)
    index, d2 = rng.integers(0, 700, 400), np.empty(400)  # any start will do
    rows = np.arange(0, 400, 2)
    _moving_nearest(queries, rows, x, order, first, stop, child, lo, hi, _node_max(motion, order, first, stop, child),
                    index, d2)
    d, _ = cKDTree(x).query(queries[rows])
    assert np.allclose(d2[rows], d**2, rtol=0, atol=1e-13)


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
