"""The chamfer's forward half on points drawn over the faces (`[ddk] lambda_s`)."""

import numpy as np
import pytest
import torch

from pipeline.geometry import energies as E
from pipeline.geometry.ddk import DDKConfig, DeformationKernel
from pipeline.geometry.surface_pull import (SURFACE_AREA_CLIP, centroid_pull, face_centroids, sample_faces, sample_points,
                                            surface_pull, vertex_areas)
from pipeline.geometry.topology import topology_from_faces
from conftest import sphere_and_box_samples


def _vertex_areas(x: torch.Tensor, f: np.ndarray) -> torch.Tensor:
    """(V,) a third of the area of each vertex's faces, as the kernel computes them; equal to
    energies.vertex_areas to float rounding."""
    area = vertex_areas(x, torch.tensor(f))
    reference = E.vertex_areas(x[None], topology_from_faces(f, len(x)).to("cpu", torch.float64))[0]
    assert torch.allclose(area, reference, rtol=1e-12, atol=1e-15)
    return area


def _two_triangles():
    """Triangle 0 of area 1/2 and triangle 1 of area 5/2 ((2, 3) x (-1, 1) = 5), sharing the edge 1-2."""
    x = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [3.0, 3.0, 0.0]])
    return x, np.array([[0, 1, 2], [1, 3, 2]])


def test_samples_lie_on_their_faces_in_proportion_to_area():
    x, f = _two_triangles()
    face, bary = sample_faces(x, f, 40000, np.random.default_rng(0))
    assert (bary >= 0).all() and np.allclose(bary.sum(1), 1.0)
    area = 0.5 * np.abs(np.cross(x[f[:, 1]] - x[f[:, 0]], x[f[:, 2]] - x[f[:, 0]])[:, 2])
    assert area == pytest.approx([0.5, 2.5])
    assert (face == 1).mean() == pytest.approx(2.5 / 3.0, abs=0.01)
    # uniform within a face: the mean of the barycentric coordinates is the centroid's (1/3 each)
    assert np.allclose(bary[face == 0].mean(0), 1.0 / 3.0, atol=0.01)
    p = sample_points(torch.tensor(x), torch.tensor(f), torch.tensor(face), torch.tensor(bary)).numpy()
    assert np.allclose(p[:, 2], 0.0) and (p[face == 0].sum(1) <= 1.0 + 1e-12).all()  # inside triangle 0


def test_pull_hand_values():
    """Every sample's nearest target point 0.1 below it: each vertex's mean pull is 2 (0, 0, 0.1),
    scaled by its vertex area over the median, clipped. Vertex areas (a third of each face's):
    1/6, 1, 1, 5/6; median 5/6 (torch's: the lower of the two middle values)."""
    x, f = _two_triangles()
    face, bary = sample_faces(x, f, 2000, np.random.default_rng(1))
    xt, ft, facet, baryt = torch.tensor(x), torch.tensor(f), torch.tensor(face), torch.tensor(bary)
    p = sample_points(xt, ft, facet, baryt)
    area = _vertex_areas(xt, f)
    pull = surface_pull(p, p - torch.tensor([0.0, 0.0, 0.1], dtype=torch.float64), ft[facet], baryt, area)
    scale = np.minimum(np.array([1 / 6, 1.0, 1.0, 5 / 6]) / (5 / 6), SURFACE_AREA_CLIP)
    assert np.allclose(pull.numpy(), scale[:, None] * np.array([0.0, 0.0, 0.2]), atol=1e-12)
    # clipped: with a clip of 1, no vertex is scaled up
    pull1 = surface_pull(p, p - torch.tensor([0.0, 0.0, 0.1], dtype=torch.float64), ft[facet], baryt, area, clip=1.0)
    assert np.allclose(pull1.numpy()[:, 2], 0.2 * np.minimum(scale, 1.0))


def test_a_web_the_vertex_chamfer_does_not_see():
    """Target samples on the rim of a square only, and the square meshed by its four corners: every
    vertex sits on a target point (the vertex chamfer's pull is zero), but the two faces' points lie
    up to 0.5 from the rim, and the surface pull moves every corner."""
    rim = np.concatenate([np.stack([t, np.zeros_like(t)], 1) for t in [np.linspace(0, 1, 101)]] +
                         [np.stack([np.ones(101), np.linspace(0, 1, 101)], 1),
                          np.stack([np.linspace(0, 1, 101), np.ones(101)], 1),
                          np.stack([np.zeros(101), np.linspace(0, 1, 101)], 1)])
    rim = np.column_stack([rim, np.zeros(len(rim))])
    x = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.0, 0.0]])
    f = np.array([[0, 1, 2], [0, 2, 3]])
    from scipy.spatial import cKDTree

    tree = cKDTree(rim)
    assert np.allclose(tree.query(x)[0], 0.0)
    face, bary = sample_faces(x, f, 4000, np.random.default_rng(2))
    xt, ft = torch.tensor(x), torch.tensor(f)
    p = sample_points(xt, ft, torch.tensor(face), torch.tensor(bary))
    nearest = torch.tensor(rim[tree.query(p.numpy())[1]])
    pull = surface_pull(p, nearest, ft[torch.tensor(face)], torch.tensor(bary), _vertex_areas(xt, f))
    assert pull.norm(dim=1).min() > 0.05
    # a sample's nearest rim point lies outward of it, so p - q points inward: the gradient at each
    # corner points to the square's middle, and the step (against it) spreads the corners outward
    centre = torch.tensor([0.5, 0.5, 0.0], dtype=torch.float64)
    assert ((pull * (centre - xt)).sum(1) > 0).all()


def _kernel_case(lambda_s, compiled=None, steps=60, start=0.0, quadrature="random"):
    template, topo, y, normals = sphere_and_box_samples()
    cfg = DDKConfig(steps=steps, interval=steps // 2, lambda_c=1.0, lambda_e=0.6, lambda_n=0.01, lambda_l=0.15,
                    lambda_p=0.01, laplacian_reference="template", tangential_smoothing=0.2, lambda_s=lambda_s,
                    lambda_s_start_fraction=start, surface_quadrature=quadrature)
    return DeformationKernel(cfg, template, topo, compiled=compiled).run(y, normals, [0])


def test_the_kernel_with_surface_samples_is_deterministic_and_agrees_on_both_paths():
    a, b = _kernel_case(0.3), _kernel_case(0.3)
    assert torch.equal(a.frames, b.frames)
    plain = _kernel_case(0.0)
    assert not torch.equal(a.frames, plain.frames)  # the term acts
    slow = _kernel_case(0.3, compiled=False)
    assert abs(float(a.final_chamfer[0] - slow.final_chamfer[0])) <= 0.05 * float(slow.final_chamfer[0])


def test_lambda_s_needs_a_mesh_template():
    with pytest.raises(ValueError, match="lambda_s"):
        DeformationKernel(DDKConfig(steps=4, interval=2, lambda_c=1.0, lambda_s=0.3), torch.zeros((10, 3)))


def test_surface_weight_schedule_by_hand():
    cfg = DDKConfig(steps=100, lambda_s=0.3, lambda_s_start_fraction=0.2)
    assert [cfg.surface_weight(j) for j in (0, 19, 20, 99)] == [0.0, 0.0, 0.3, 0.3]
    assert DDKConfig(steps=100, lambda_s=0.3).surface_weight(0) == 0.3


def test_a_held_off_pull_leaves_the_first_steps_alone():
    """With the pull held off over the first half, the first stored frames are the plain run's, bit
    for bit, and the last is not."""
    held, plain = _kernel_case(0.3, start=0.5), _kernel_case(0.0)
    assert torch.equal(held.frames[:, 1:], plain.frames[:, 1:])  # the template and step 30 (t = 2, 1)
    assert not torch.equal(held.frames[:, 0], plain.frames[:, 0])  # step 60, the data end


def test_centroid_pull_hand_values():
    """Faces of area 1/2 and 5/2 whose centroids lie 0.1 and 0.3 above their nearest target points:
    vertex 0 (face 0 only) gets 2 (0, 0, 0.1), vertex 3 (face 1 only) 2 (0, 0, 0.3), vertices 1 and
    2 (both faces) the area-weighted mean 2 (0, 0, (0.5 * 0.1 + 2.5 * 0.3) / 3); each times its
    vertex area over the median (5/6), as in test_pull_hand_values."""
    x, f = _two_triangles()
    xt, ft = torch.tensor(x), torch.tensor(f)
    centroids = face_centroids(xt, ft)
    assert np.allclose(centroids.numpy(), [[1 / 3, 1 / 3, 0.0], [4 / 3, 4 / 3, 0.0]])
    nearest = centroids - torch.tensor([[0.0, 0.0, 0.1], [0.0, 0.0, 0.3]], dtype=torch.float64)
    pull = centroid_pull(xt, ft, centroids, nearest, _vertex_areas(xt, f)).numpy()
    # one call on a batch of two copies gives the same centroids, shape by shape
    assert torch.equal(face_centroids(torch.stack([xt, xt]), ft), torch.stack([centroids, centroids]))
    mixed = (0.5 * 0.1 + 2.5 * 0.3) / 3.0
    scale = np.array([1 / 6, 1.0, 1.0, 5 / 6]) / (5 / 6)
    assert np.allclose(pull[:, 2], 2.0 * scale * np.array([0.1, mixed, mixed, 0.3]), atol=1e-12)
    assert np.allclose(pull[:, :2], 0.0)


def test_the_kernel_with_centroids_is_deterministic_and_agrees_on_both_paths():
    """The compiled path finds the centroids' nearest target points with Verlet lists, the torch
    path with the KD-tree index: the runs end within 5% of each other's chamfer."""
    a, b = _kernel_case(0.3, quadrature="centroids"), _kernel_case(0.3, quadrature="centroids")
    assert torch.equal(a.frames, b.frames)
    assert not torch.equal(a.frames, _kernel_case(0.0).frames)
    assert not torch.equal(a.frames, _kernel_case(0.3).frames)  # not the random samples
    slow = _kernel_case(0.3, compiled=False, quadrature="centroids")
    assert abs(float(a.final_chamfer[0] - slow.final_chamfer[0])) <= 0.05 * float(slow.final_chamfer[0])


def _face_pull_kernel(x: np.ndarray, f: np.ndarray) -> DeformationKernel:
    cfg = DDKConfig(steps=4, interval=2, lambda_c=1.0, lambda_p=0.0, lambda_s_reverse=1.0)
    return DeformationKernel(cfg, torch.tensor(x), topology_from_faces(f, len(x)), compiled=False)


def test_reverse_face_pull_hand_values():
    """lambda_s_reverse: the target point q = (2, 2, 1) is nearest to triangle 1's centroid
    (4/3, 4/3, 0), so its three corners get 2 (c - q) / 3 = (-4/9, -4/9, -2/3) each and triangle
    0's only corner of its own (vertex 0) nothing; q' = (0.1, 0.1, 0) is nearest to triangle 0's
    centroid (1/3, 1/3, 0) and adds 2 ((1/3, 1/3, 0) - q') / 3 to vertices 0, 1 and 2."""
    from pipeline.geometry.ddk import Targets
    from pipeline.geometry.neighbors import PointIndex

    x, f = _two_triangles()
    kernel = _face_pull_kernel(x, f)
    q = torch.tensor([[[2.0, 2.0, 1.0], [0.1, 0.1, 0.0]]], dtype=torch.float64)
    g = kernel._reverse_face_pull(torch.tensor(x)[None], Targets(q, None, PointIndex(q)))[0].numpy()
    far = 2.0 * (np.array([4 / 3, 4 / 3, 0.0]) - [2.0, 2.0, 1.0]) / 3.0
    near = 2.0 * (np.array([1 / 3, 1 / 3, 0.0]) - [0.1, 0.1, 0.0]) / 3.0
    assert np.allclose(far, [-4 / 9, -4 / 9, -2 / 3])
    assert np.allclose(g, [near, far + near, far + near, far], atol=1e-12)


def test_reverse_face_pull_is_the_gradient_of_its_energy():
    """Central differences of E(x) = sum_q |c(q) - q|^2, the nearest faces held (the steps are far
    too small to change them), on a sphere with 300 scattered target points."""
    from pipeline.geometry.ddk import Targets
    from pipeline.geometry.neighbors import PointIndex
    from pipeline.geometry.template import sphere_mesh

    v, f = sphere_mesh(200)
    rng = np.random.default_rng(4)
    q = torch.tensor(rng.normal(size=(1, 300, 3)) * 0.6)
    kernel = _face_pull_kernel(v.astype(np.float64), f)
    x = torch.tensor(v, dtype=torch.float64)[None]
    g = kernel._reverse_face_pull(x, Targets(q, None, PointIndex(q)))[0].numpy()
    faces = torch.tensor(f)
    _, nearest = PointIndex(face_centroids(x, faces)).query(q, 1, distances=False)
    nearest = nearest[0, :, 0]

    def energy(y: np.ndarray) -> float:
        c = face_centroids(torch.tensor(y)[None], faces)[0][nearest]
        return float(((c - q[0]) ** 2).sum())

    eps = 1e-6
    for vertex in rng.choice(len(v), 12, replace=False):
        for axis in range(3):
            plus, minus = v.astype(np.float64).copy(), v.astype(np.float64).copy()
            plus[vertex, axis] += eps
            minus[vertex, axis] -= eps
            assert (energy(plus) - energy(minus)) / (2 * eps) == pytest.approx(g[vertex, axis], abs=1e-6)


def test_reverse_face_pull_acts_toward_the_final_target_only_and_is_validated():
    """Over two coarse-to-fine levels (the first half of the steps) the run is the plain one, bit
    for bit; toward the final target it differs, the same on both paths (within 5% of the
    chamfer). A negative weight or another solver is refused, naming the field."""
    from data_specs import SpecError
    from data_specs.spec import DDKSection

    template, topo, y, normals = sphere_and_box_samples()
    levels = (torch.stack([0.8 * y, 0.9 * y], 1), torch.stack([normals, normals], 1))

    def run(weight, compiled=None):
        cfg = DDKConfig(steps=60, interval=30, lambda_c=1.0, lambda_e=0.6, lambda_n=0.01, lambda_l=0.15,
                        lambda_p=0.01, laplacian_reference="template", tangential_smoothing=0.2,
                        coarse_to_fine_levels=2, coarse_to_fine_fraction=0.5, lambda_s_reverse=weight)
        return DeformationKernel(cfg, template, topo, compiled=compiled).run(y, normals, [0], levels=levels)

    pulled, plain = run(0.5), run(0.0)
    assert torch.equal(pulled.frames[:, 1:], plain.frames[:, 1:])  # the template and step 30, the levels' end
    assert not torch.equal(pulled.frames[:, 0], plain.frames[:, 0])
    slow = run(0.5, compiled=False)
    assert abs(float(pulled.final_chamfer[0] - slow.final_chamfer[0])) <= 0.05 * float(slow.final_chamfer[0])
    with pytest.raises(SpecError, match=r"lambda_s_reverse"):
        DDKSection(lambda_s_reverse=-1.0).check("[ddk]")
    with pytest.raises(SpecError, match=r"lambda_s_reverse"):
        DDKSection(lambda_s_reverse=0.5, solver="arap", lambda_p=0.0, eta=0.05).check("[ddk]")
