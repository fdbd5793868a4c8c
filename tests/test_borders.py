"""Borders of open surfaces: mesh borders, borders found in samples, border anchors, the kernel's use."""

from dataclasses import replace

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from data_specs import SpecError
from data_specs.spec import DDKSection
from pipeline.geometry.borders import (border_anchors, border_edges, mesh_border_outward, mesh_border_vertices,
                                       sample_borders, smooth_along_border)
from pipeline.geometry.ddk import DDKConfig, DeformationKernel
from pipeline.geometry.topology import topology_from_faces


def _grid(n: int, size: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """An n x n vertex grid on [0, size]^2 at z = 0, two triangles per cell, normals +z."""
    u = np.linspace(0.0, size, n)
    xx, yy = np.meshgrid(u, u, indexing="ij")
    v = np.stack([xx.ravel(), yy.ravel(), np.zeros(n * n)], 1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    return v, np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])


def _square_samples(m: int, seed: int, size: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    y = np.concatenate([rng.uniform(0.0, size, (m, 2)), np.zeros((m, 1))], 1)
    return y, np.tile([0.0, 0.0, 1.0], (m, 1))


def test_mesh_borders_of_a_grid():
    v, f = _grid(5)
    border = mesh_border_vertices(f, len(v))
    assert border.sum() == 16  # 4 * (5 - 1) around the outline, none of the 9 inner vertices
    inner = (v[:, 0] > 0) & (v[:, 0] < 1) & (v[:, 1] > 0) & (v[:, 1] < 1)
    assert not border[inner].any() and border[~inner].all()
    edges, opposite = border_edges(f)
    assert len(edges) == 16 and len(opposite) == 16
    outward = mesh_border_outward(v, f, (edges, opposite))
    left_middle = np.flatnonzero((v[:, 0] == 0) & (v[:, 1] == 0.5))[0]
    top_middle = np.flatnonzero((v[:, 0] == 0.5) & (v[:, 1] == 1))[0]
    assert np.allclose(outward[left_middle], [-1, 0, 0])
    assert np.allclose(outward[top_middle], [0, 1, 0])
    corner = np.flatnonzero((v[:, 0] == 1) & (v[:, 1] == 1))[0]
    assert np.allclose(outward[corner], [np.sqrt(0.5), np.sqrt(0.5), 0])
    assert np.all(outward[inner] == 0)


def test_sample_borders_find_the_outline_of_a_sampled_square():
    y, n = _square_samples(8000, seed=0)
    on_border, outward, edge = sample_borders(y, n)
    to_outline = np.minimum(np.minimum(y[:, 0], 1 - y[:, 0]), np.minimum(y[:, 1], 1 - y[:, 1]))
    radius = np.median(cKDTree(y).query(y, 26)[0][:, -1])
    # the detections lie in the band a 150-degree gap allows (0.26 radius, with slack for the
    # random neighbourhoods) but for a few interior samples whose random neighbours leave a gap
    # (0.1-0.2% measured), and the band itself is mostly found
    assert on_border.sum() > 100
    inner = to_outline > 0.4 * radius
    assert (on_border & inner).sum() < 0.003 * inner.sum()
    band = to_outline < 0.1 * radius
    assert on_border[band].mean() > 0.8
    # outward points out of the square: at the left side -x, and so on
    left = on_border & (y[:, 0] < 0.3 * radius) & (y[:, 1] > 0.1) & (y[:, 1] < 0.9)
    assert left.sum() > 10 and np.all(outward[left, 0] < -0.8)
    # moved onto the border they see: the samples' median depth is BORDER_DEPTH radii (0.10-0.12
    # measured at 3,000-20,000 samples), the moved points' is near 0
    side = on_border & (np.abs(outward[:, :2]).max(1) > 0.95)  # away from the corners
    edge_to_outline = np.minimum(np.minimum(edge[:, 0], 1 - edge[:, 0]), np.minimum(edge[:, 1], 1 - edge[:, 1]))
    assert 0.08 < np.median(to_outline[side]) / radius < 0.14
    assert abs(np.median(edge_to_outline[side])) < 0.03 * radius
    assert np.allclose(np.linalg.norm(outward, axis=1), 1.0)


def test_an_isolated_sample_is_not_taken_for_a_border():
    y, n = _square_samples(2000, seed=0)
    y = np.concatenate([y, [[3.0, 3.0, 0.0]]])  # no neighbour within the radius: no direction to face
    n = np.concatenate([n, [[0.0, 0.0, 1.0]]])
    on_border, _, _ = sample_borders(y, n)
    assert not on_border[-1] and on_border[:-1].sum() > 50


def test_sample_borders_refuse_too_few_samples():
    y, n = _square_samples(20, seed=0)
    with pytest.raises(ValueError, match="20 samples"):
        sample_borders(y, n)


def test_border_anchors_by_hand():
    """Two border vertices, outward -x and +x; three target border points."""
    x = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    x_out = np.array([[-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    edge = np.array([[-0.1, 0.0, 0.0], [-0.1, 0.2, 0.0],  # near vertex 0, facing its way
                     [0.9, 0.0, 0.0]])                   # near vertex 1 but facing -x: refused
    edge_out = np.array([[-1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    q, w = border_anchors(x, x_out, edge, edge_out, cKDTree(edge), reverse_weight=3.0, across_only=False)
    # vertex 0: its own nearest point (-0.1, 0, 0) with weight 1, plus both accepted points with 3 each
    assert w[0] == pytest.approx(7.0)
    assert q[0] == pytest.approx((np.array([-0.1, 0, 0]) + 3 * edge[0] + 3 * edge[1]) / 7)
    # vertex 1: the only point near it faces the other way: no anchor
    assert w[1] == 0.0 and np.all(q[1] == x[1])
    # a vertex whose own nearest point faces the other way takes the nearest that faces its way
    edge2 = np.array([[0.05, 0.0, 0.0], [-0.1, 0.3, 0.0]])  # nearest faces +x, the other -x
    edge2_out = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    q2, w2 = border_anchors(x[:1], x_out[:1], edge2, edge2_out, cKDTree(edge2), reverse_weight=3.0, across_only=False)
    assert w2[0] == pytest.approx(4.0) and q2[0] == pytest.approx(edge2[1])  # own pull and the reverse: both (-0.1, 0.3, 0)
    # across the border only: the same weights, each pull only along the points' outward -x
    q, w = border_anchors(x, x_out, edge, edge_out, cKDTree(edge), reverse_weight=3.0)
    assert w[0] == pytest.approx(7.0) and q[0] == pytest.approx([-0.1, 0.0, 0.0])


def test_smoothing_along_the_border_averages_the_pulls_by_weight():
    """A chain of three border vertices 0 - 1 - 2: one pass averages each pull with its
    neighbours', weighted by the anchors' weights; a vertex without a pull gets its neighbours'."""
    x = np.zeros((3, 3))
    q = np.array([[1.0, 0, 0], [0.0, 0, 0], [0.0, 3.0, 0]])
    w = np.array([2.0, 0.0, 1.0])
    pairs = np.array([[0, 1], [1, 2], [1, 0], [2, 1]])
    out = smooth_along_border(q, w, x, pairs, passes=1)
    # vertex 0: (2 * (1, 0, 0) + 0) / (2 + 0); vertex 1: (2 * (1, 0, 0) + 1 * (0, 3, 0)) / 3
    assert out[0] == pytest.approx([1.0, 0.0, 0.0])
    assert out[1] == pytest.approx([2 / 3, 1.0, 0.0])
    assert out[2] == pytest.approx([0.0, 3.0, 0.0])
    # zig-zag pulls along a long chain even out; a uniform pull is kept
    n = 50
    chain = np.array([[i, i + 1] for i in range(n - 1)])
    pairs = np.concatenate([chain, chain[:, ::-1]])
    zigzag = np.zeros((n, 3))
    zigzag[:, 1] = 0.01 + 0.004 * (-1.0) ** np.arange(n)
    smoothed = smooth_along_border(zigzag, np.ones(n), np.zeros((n, 3)), pairs, passes=4)
    assert np.abs(smoothed[5:-5, 1] - 0.01).max() < 0.1 * 0.004
    uniform = np.tile([0.0, 0.01, 0.0], (n, 1))
    assert np.allclose(smooth_along_border(uniform, np.ones(n), np.zeros((n, 3)), pairs, passes=4), uniform)


def test_spec_refuses_border_weight_without_the_arap_solver():
    with pytest.raises(SpecError, match=r"\[ddk\]\.border_weight"):
        DDKSection(border_weight=1.0).check("[ddk]")
    with pytest.raises(SpecError, match=r"\[ddk\]\.border_reverse_weight"):
        DDKSection(solver="arap", lambda_p=0.0, border_reverse_weight=-1.0).check("[ddk]")
    DDKSection(solver="arap", lambda_p=0.0, border_weight=20.0).check("[ddk]")


def _sheet_config(border_weight: float) -> DDKConfig:
    return DDKConfig(steps=150, interval=150, solver="arap", eta=0.1, lambda_e=0, lambda_n=0, lambda_l=0, lambda_p=0,
                     arap_weight_start=10.0, arap_weight_end=10.0, point_to_plane=0.8, reverse_weight=0.1,
                     noise_std_start=0.0, border_weight=border_weight, border_reverse_weight=3.0)


def test_border_matches_see_a_sheet_slide_along_itself():
    """A flat sheet moved 0.1 along itself: nearest-point matches see the motion only through the
    few samples beyond the sheet's outline, so the plain kernel keeps 27% of it; with the border
    matches the outline is pulled across and drags the sheet: 60% (measured mean errors 0.0732
    and 0.0402 after 150 steps; asserted: under 0.7x)."""
    v, f = _grid(21)
    shift = np.array([0.1, 0.0, 0.0])
    points, normals = _square_samples(6000, seed=1)
    points = points + shift
    template = torch.tensor(v, dtype=torch.float32)
    topology = topology_from_faces(f, len(v))
    errors = {}
    for weight in (0.0, 20.0):
        kernel = DeformationKernel(_sheet_config(weight), template, topology)
        out = kernel.run(torch.tensor(points, dtype=torch.float32)[None], torch.tensor(normals, dtype=torch.float32)[None],
                         [0]).frames[0, 0].numpy()
        errors[weight] = np.linalg.norm(out - (v + shift), axis=1).mean()
    assert errors[20.0] < 0.7 * errors[0.0], errors


def test_border_matches_of_a_batch_are_those_of_each_shape_alone():
    v, f = _grid(11)
    kernel = DeformationKernel(replace(_sheet_config(20.0), steps=20, interval=20), torch.tensor(v, dtype=torch.float32),
                               topology_from_faces(f, len(v)))
    targets = [_square_samples(1500, seed=s) for s in (2, 3)]
    points = torch.tensor(np.stack([p + [0.05 * s, 0, 0] for s, (p, _) in enumerate(targets)]), dtype=torch.float32)
    normals = torch.tensor(np.stack([n for _, n in targets]), dtype=torch.float32)
    both = kernel.run(points, normals, [0, 1]).frames[:, 0]
    for b in range(2):
        alone = kernel.run(points[b:b + 1], normals[b:b + 1], [b]).frames[0, 0]
        assert torch.allclose(both[b], alone, atol=1e-4)  # the batched CG solve stops on the slowest shape


def test_border_matches_need_an_open_template_and_target_normals():
    import trimesh

    sphere = trimesh.creation.icosphere(1)
    closed = torch.tensor(sphere.vertices, dtype=torch.float32)
    with pytest.raises(ValueError, match="no border"):
        DeformationKernel(_sheet_config(20.0), closed, topology_from_faces(sphere.faces, len(closed)))
    v, f = _grid(6)
    kernel = DeformationKernel(_sheet_config(20.0), torch.tensor(v, dtype=torch.float32), topology_from_faces(f, len(v)))
    points, _ = _square_samples(500, seed=0)
    with pytest.raises(ValueError, match="border_weight > 0 needs target normals"):
        kernel.prepare(torch.tensor(points, dtype=torch.float32)[None], None)
    with pytest.raises(ValueError, match="solver 'arap'"):
        DeformationKernel(replace(_sheet_config(20.0), solver="gradient"), torch.tensor(v, dtype=torch.float32),
                          topology_from_faces(f, len(v)))
    # a target without borders (a closed surface's samples): no border pulls, nothing breaks
    sphere_points = torch.tensor(sphere.sample(800, seed=0) * 0.1 + 0.5, dtype=torch.float32)[None]
    sphere_normals = torch.nn.functional.normalize(sphere_points - 0.5, dim=-1)
    targets = kernel.prepare(sphere_points, sphere_normals)
    assert len(targets.borders[0][0]) < 5
    assert torch.isfinite(kernel.run(sphere_points, sphere_normals, [0]).frames).all()
