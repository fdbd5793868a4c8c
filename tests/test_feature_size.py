"""The target's feature size and the relaxation weighted by it (`tangential_weights = "feature"`)."""

import numpy as np
import pytest
import torch

from pipeline.geometry import energies as E
from pipeline.geometry.feature_size import density_factors, faded_off_target, feature_size
from pipeline.geometry.fused_cpu import FusedTerms
from pipeline.geometry.template import sphere_mesh
from pipeline.geometry.topology import topology_from_faces


def _plane(z, normal_z, n=21, step=0.02):
    g = (np.arange(n) - n // 2) * step
    xy = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    points = np.column_stack([xy, np.full(len(xy), z)])
    return points, np.tile([0.0, 0.0, normal_z], (len(points), 1))


@pytest.mark.parametrize("lower, upper", [(1.0, -1.0), (-1.0, 1.0)])  # a gap (facing), a slab (back to back)
def test_two_sheets_0_1_apart_have_feature_size_0_1(lower, upper):
    a, na = _plane(0.0, lower)
    b, nb = _plane(0.1, upper)
    size = feature_size(np.vstack([a, b]), np.vstack([na, nb]), cap=0.5)
    assert np.allclose(size, 0.1)  # every sample has the far sheet's sample straight across


def test_one_sheet_and_a_right_angle_have_the_cap():
    a, na = _plane(0.0, 1.0)
    assert np.allclose(feature_size(a, na, cap=0.3), 0.3)
    # a right-angle edge: the two faces' normals are 90 degrees apart, not facing (dot 0 > FACING_DOT)
    wall = a[:, [2, 1, 0]] + [0.2, 0.0, 0.2]  # the plane x = 0.2, for z in [0, 0.4]
    wall = wall[wall[:, 2] >= 0.0]
    n_wall = np.tile([-1.0, 0.0, 0.0], (len(wall), 1))
    size = feature_size(np.vstack([a, wall]), np.vstack([na, n_wall]), cap=0.3)
    assert np.allclose(size, 0.3)


def test_a_facing_sample_beyond_the_cap_is_not_seen():
    a, na = _plane(0.0, 1.0)
    b, nb = _plane(0.25, -1.0)
    size = feature_size(np.vstack([a, b]), np.vstack([na, nb]), cap=0.2)
    assert np.allclose(size, 0.2)


def test_density_factors_hand_values():
    size = np.array([0.01, 0.05, 0.1, 0.15, 0.2, 0.5])
    # cap 0.2, ratio 4: sizes clipped to [0.1, 0.2], factors (0.2 / size)^2
    assert np.allclose(density_factors(size, 0.2, 4.0), [4.0, 4.0, 4.0, (0.2 / 0.15) ** 2, 1.0, 1.0])
    assert np.allclose(density_factors(size, 0.2, 1.0), 1.0)  # ratio 1: the plain area weights


def test_the_density_fades_out_off_the_target():
    # factors 9, 9, 9, 1 at distances 0, 0.05, 0.2 (beyond the reach 0.1) and 0: 9, 5, 1, 1
    got = faded_off_target(np.array([9.0, 9.0, 9.0, 1.0]), np.array([0.0, 0.05, 0.2, 0.0]), 0.1)
    assert np.allclose(got, [9.0, 5.0, 1.0, 1.0])


def _hexagon_fan(centre):
    ring = [[np.cos(a), np.sin(a), 0.0] for a in np.arange(6) * np.pi / 3]
    v = torch.tensor([centre] + ring, dtype=torch.float64)[None]
    f = np.array([[0, 1 + i, 1 + (i + 1) % 6] for i in range(6)])
    return v, topology_from_faces(f, 7).to("cpu", torch.float64)


def test_feature_weighted_relaxation_hand_values_on_both_paths():
    """A flat hexagon fan, centre at the origin (every ring vertex weighs the same area): with ring
    vertex 1 (at (1, 0, 0)) asked for 3x the density, the centre moves to the weighted mean,
    (3 (1, 0, 0) + sum of the other five) / 8 = (2/8, 0, 0), since the six sum to zero."""
    v, topo = _hexagon_fan([0.0, 0.0, 0.0])
    density = torch.ones((1, 7), dtype=torch.float64)
    density[0, 1] = 3.0
    move = E.tangential_relaxation(v, topo, "feature", density)[0, 0]
    assert torch.allclose(move, torch.tensor([0.25, 0.0, 0.0], dtype=torch.float64), atol=1e-12)
    ones = torch.ones((1, 7), dtype=torch.float64)
    assert torch.allclose(E.tangential_relaxation(v, topo, "feature", ones), E.tangential_relaxation(v, topo, "area"))
    fused = FusedTerms(topo, None)
    np.testing.assert_allclose(fused.tangential(v[0].numpy(), "feature", density[0].numpy()),
                               E.tangential_relaxation(v, topo, "feature", density)[0].numpy(), atol=1e-12)


def test_feature_weighted_relaxation_draws_vertices_where_the_density_is_asked():
    """A sphere's vertices relaxed 300 times with 4x the density asked for on its upper half (and
    put back on the sphere): the upper half ends with well over half the vertices (the equilibrium,
    area / density even, would give it 4/5), where the area weights keep about half."""
    v, f = sphere_mesh(800)
    topo = topology_from_faces(f, len(v)).to("cpu", torch.float64)
    upper = lambda x: x[0, :, 2] > 0  # noqa: E731
    share = {}
    for weights in ("area", "feature"):
        x = torch.tensor(v)[None]
        for _ in range(300):
            density = torch.where(upper(x), 4.0, 1.0).to(x)[None]
            x = x + 0.3 * E.tangential_relaxation(x, topo, weights, density)
            x = x / x.norm(dim=-1, keepdim=True)
        share[weights] = float(upper(x).double().mean())
    assert abs(share["area"] - 0.5) < 0.05 and share["feature"] > 0.65, share


def test_the_ratio_falls_linearly_to_one_at_the_fraction():
    from pipeline.geometry.ddk import DDKConfig

    cfg = DDKConfig(steps=101, feature_density_ratio=9.0, feature_density_fraction=0.5)
    assert [cfg.feature_ratio(j) for j in (0, 25, 50, 75, 100)] == pytest.approx([9.0, 5.0, 1.0, 1.0, 1.0])


def _box_with_a_fin(n=3000, seed=0):
    """Samples and normals of a box 1 x 0.7 x 0.5 with a fin 0.05 thick (x in [0.5, 0.9], y in
    [-0.025, 0.025], z in [-0.2, 0.2]) standing out of its +x side; the samples of each part
    inside the other are dropped (the union's surface)."""
    import trimesh

    box = trimesh.creation.box(extents=(1.0, 0.7, 0.5))
    fin = trimesh.creation.box(extents=(0.4, 0.05, 0.4))
    fin.apply_translation([0.7, 0.0, 0.0])
    pb, fb = trimesh.sample.sample_surface(box, n, seed=seed)
    pf, ff = trimesh.sample.sample_surface(fin, n // 3, seed=seed + 1)
    keep_b = ~((pb[:, 0] > 0.5 - 1e-9) & (np.abs(pb[:, 1]) < 0.025) & (np.abs(pb[:, 2]) < 0.2))
    keep_f = pf[:, 0] > 0.5 + 1e-9
    points = np.vstack([pb[keep_b], pf[keep_f]])
    normals = np.vstack([box.face_normals[fb][keep_b], fin.face_normals[ff][keep_f]])
    return torch.tensor(points, dtype=torch.float32)[None], torch.tensor(normals, dtype=torch.float32)[None]


def test_feature_weights_give_a_thin_fin_more_vertices_than_the_area_weights():
    """A sphere deformed toward a box with a thin fin: with the feature weights (the fin is 0.05
    thick, 9x the density asked for there) more vertices end on the fin (x > 0.55) than with the
    area weights, and the compiled path and the torch path end at the same fit."""
    from pipeline.geometry.ddk import DDKConfig, DeformationKernel

    v, f = sphere_mesh(600)
    template, topo = torch.tensor(v, dtype=torch.float32), topology_from_faces(f, len(v))
    y, normals = _box_with_a_fin()
    base = dict(steps=300, interval=100, lambda_c=1.0, lambda_e=0.6, lambda_n=0.01, lambda_l=0.15, lambda_p=0.01,
                laplacian_reference="template", tangential_smoothing=0.3, tangential_smoothing_end=0.3,
                feature_size_cap=0.15, feature_density_ratio=9.0, feature_density_fraction=1.0)
    on_fin = {}
    for weights in ("area", "feature"):
        run = DeformationKernel(DDKConfig(tangential_weights=weights, **base), template, topo).run(y, normals, [0])
        on_fin[weights] = int((run.frames[0, 0, :, 0] > 0.55).sum())
    assert on_fin["feature"] >= 1.3 * on_fin["area"] + 5, on_fin
    cfg = DDKConfig(tangential_weights="feature", **{**base, "steps": 60, "interval": 30})
    fast = DeformationKernel(cfg, template, topo).run(y, normals, [0])
    slow = DeformationKernel(cfg, template, topo, compiled=False).run(y, normals, [0])
    # the two paths agree per step to float rounding; over steps a nearest-neighbour tie can flip
    # (pipeline.geometry.ddk), so they are compared in their final fit, as the plain kernel's are
    assert abs(float(fast.final_chamfer[0] - slow.final_chamfer[0])) <= 0.05 * float(slow.final_chamfer[0])


def test_feature_weights_need_target_normals():
    from pipeline.geometry.ddk import DDKConfig, DeformationKernel

    v, f = sphere_mesh(200)
    kernel = DeformationKernel(DDKConfig(steps=4, interval=2, lambda_c=1.0, tangential_smoothing=0.2,
                                         tangential_weights="feature"),
                               torch.tensor(v, dtype=torch.float32), topology_from_faces(f, len(v)))
    with pytest.raises(ValueError, match="needs target normals"):
        kernel.run(torch.zeros((1, 50, 3)).uniform_(-1, 1), None, [0])


def test_a_ratio_of_one_is_the_area_weights_exactly():
    from pipeline.geometry.ddk import DDKConfig, DeformationKernel

    v, f = sphere_mesh(300)
    template, topo = torch.tensor(v, dtype=torch.float32), topology_from_faces(f, len(v))
    y, normals = _box_with_a_fin(1200)
    base = dict(steps=40, interval=20, lambda_c=1.0, lambda_e=0.6, lambda_l=0.15, laplacian_reference="template",
                tangential_smoothing=0.3, feature_density_ratio=1.0)
    area = DeformationKernel(DDKConfig(tangential_weights="area", **base), template, topo).run(y, normals, [0])
    feature = DeformationKernel(DDKConfig(tangential_weights="feature", **base), template, topo).run(y, normals, [0])
    assert torch.equal(area.frames, feature.frames)
