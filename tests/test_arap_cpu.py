"""The compiled ARAP pieces (pipeline.geometry.arap_cpu) against the torch reference (arap.py)
and the face kernel's CPU path against its torch path."""

import numpy as np
import pytest
import torch
import trimesh

from pipeline.geometry.arap import arap_rhs, one_ring_rotations, solve_screened_laplacian
from pipeline.geometry.arap_cpu import CompiledArap
from pipeline.geometry.ddk import DDKConfig, DeformationKernel
from pipeline.geometry.topology import topology_from_faces


@pytest.fixture
def sphere():
    m = trimesh.creation.icosphere(3)
    t = np.asarray(m.vertices, dtype=np.float64)
    return t, m.faces, topology_from_faces(m.faces, len(t)).to("cpu", torch.float64)


def _bent(t, amount):
    """The sphere twisted about z by `amount` radians per unit height, plus a little noise."""
    angle = amount * t[:, 2]
    c, s = np.cos(angle), np.sin(angle)
    x = np.stack([c * t[:, 0] - s * t[:, 1], s * t[:, 0] + c * t[:, 1], 1.1 * t[:, 2]], 1)
    return x + 0.003 * np.random.default_rng(0).standard_normal(t.shape)


def _reference(x, t, topo):
    return one_ring_rotations(torch.tensor(x)[None], torch.tensor(t), topo)[0].numpy()


@pytest.mark.parametrize("amount", [0.05, 0.6, 2.5])
def test_rotations_from_identity_and_warm_match_the_svd(sphere, amount):
    t, _, topo = sphere
    arap = CompiledArap(topo, t)
    x = _bent(t, amount)
    rotations = arap.identity_rotations()
    arap.refine_rotations(x, rotations)
    assert np.abs(rotations - _reference(x, t, topo)).max() < 1e-8
    # from the last step's rotations, a small move: Newton alone, no SVD fallback
    x2 = _bent(t, amount * 1.01)
    most, fallbacks = arap.refine_rotations(x2, rotations)
    assert np.abs(rotations - _reference(x2, t, topo)).max() < 1e-8
    assert fallbacks == 0 and most <= 4
    assert np.allclose(rotations @ rotations.transpose(0, 2, 1), np.eye(3), atol=1e-12)


def test_a_collapsed_one_ring_falls_back_to_the_svd(sphere):
    t, _, topo = sphere
    arap = CompiledArap(topo, t)
    x = t * np.array([1.0, 0.0, 0.0])  # every one-ring flattened onto a line: H is singular
    rotations = arap.identity_rotations()
    _, fallbacks = arap.refine_rotations(x, rotations)
    assert fallbacks > 0
    assert np.allclose(np.linalg.det(rotations), 1.0)
    # the maximum of tr(R^T A) over proper rotations, as the SVD with its reflection fixed gives
    a = np.zeros((len(t), 3, 3))
    p, k = topo.pairs[:, 0].numpy(), topo.pairs[:, 1].numpy()
    np.add.at(a, p, (x[p] - x[k])[:, :, None] * (t[p] - t[k])[:, None, :])
    ours = np.einsum("vij,vij->v", rotations, a)
    ref = np.einsum("vij,vij->v", _reference(x, t, topo), a)
    assert np.allclose(ours, ref, atol=1e-9)


def test_rhs_and_solve_match_the_torch_reference(sphere):
    t, _, topo = sphere
    arap = CompiledArap(topo, t)
    x = _bent(t, 0.6)
    rotations = arap.identity_rotations()
    arap.refine_rotations(x, rotations)
    rhs = arap.rhs(rotations)
    assert np.abs(rhs - arap_rhs(torch.tensor(t), topo, torch.tensor(rotations)[None])[0].numpy()).max() < 1e-13
    w = 1.0 + np.random.default_rng(3).random(len(t))
    b = w[:, None] * x + 10.0 * rhs
    ours = arap.solve(w, 10.0, b, t, rtol=1e-10)
    ref = solve_screened_laplacian(torch.tensor(w)[None], 10.0, torch.tensor(b)[None], topo, torch.tensor(t)[None],
                                   rtol=1e-10)[0].numpy()
    assert np.abs(ours - ref).max() < 1e-9
    # and it is the solution: (diag(w) + lam L) x = b
    lap = np.zeros_like(ours)
    p, k = topo.pairs[:, 0].numpy(), topo.pairs[:, 1].numpy()
    np.add.at(lap, p, ours[p] - ours[k])
    assert np.abs(w[:, None] * ours + 10.0 * lap - b).max() < 1e-7 * np.abs(b).max()


def test_face_kernel_cpu_path_follows_the_torch_path(sphere):
    t, faces, _ = sphere
    t32 = torch.tensor(t, dtype=torch.float32)
    target = (t * np.array([1.3, 0.8, 1.0])).astype(np.float32)
    m = trimesh.Trimesh(target, faces)
    pts, idx = trimesh.sample.sample_surface(m, 4000, seed=0)
    points = torch.tensor(pts, dtype=torch.float32)[None]
    normals = torch.tensor(m.face_normals[idx], dtype=torch.float32)[None]
    cfg = DDKConfig(steps=40, interval=40, eta=0.2, lambda_p=0.0, solver="arap", noise_std_start=0.0,
                    arap_weight_start=10.0, arap_weight_end=0.1, normal_weight=0.1, normal_weight_end=0.1)
    topo = topology_from_faces(faces, len(t))
    runs = [DeformationKernel(cfg, t32, topo, compiled=c).run(points, normals, seeds=[0]) for c in (True, False)]
    compiled, plain = (r.frames[0, 0].numpy() for r in runs)
    motion = np.linalg.norm(plain - t, axis=1).mean()
    # float32 rounding in the torch path and exact ties may flip a match: close, not bit-identical
    assert np.linalg.norm(compiled - plain, axis=1).mean() < 1e-3 * motion
    assert abs(float(runs[0].final_chamfer[0]) - float(runs[1].final_chamfer[0])) < 0.02 * float(runs[1].final_chamfer[0])


def test_normals_and_anchors_match_the_torch_reference(sphere):
    from pipeline.geometry.arap import chamfer_anchors
    from pipeline.geometry.energies import vertex_normals

    t, _, topo = sphere
    arap = CompiledArap(topo, t)
    x = _bent(t, 0.6)
    assert np.abs(arap.vertex_normals(x) - vertex_normals(torch.tensor(x)[None], topo)[0].numpy()).max() < 1e-12
    rng = np.random.default_rng(4)
    y, n = rng.standard_normal((300, 3)), rng.standard_normal((300, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    idx_xy, idx_yx = rng.integers(0, 300, len(t)), rng.integers(0, len(t), 300)
    for normals in (n, None):
        q, w = arap.chamfer_anchors(x, y, normals, idx_xy, idx_yx, 0.8, 0.1)
        qt, wt = chamfer_anchors(torch.tensor(x)[None], torch.tensor(y)[None],
                                 None if normals is None else torch.tensor(normals)[None],
                                 torch.tensor(idx_xy)[None], torch.tensor(idx_yx)[None], 0.8, 0.1)
        assert np.abs(q - qt[0].numpy()).max() < 1e-12 and np.abs(w - wt[0].numpy()).max() < 1e-12


def test_a_state_reused_for_new_targets_rebuilds_its_lists(sphere):
    t, faces, _ = sphere
    t32 = torch.tensor(t, dtype=torch.float32)
    cfg = DDKConfig(steps=10, interval=10, eta=0.2, lambda_p=0.0, solver="arap", noise_std_start=0.0,
                    normal_weight=0.1, normal_weight_end=0.1)
    kernel = DeformationKernel(cfg, t32, topology_from_faces(faces, len(t)))

    def targets(scale):
        m = trimesh.Trimesh(t * np.array(scale), faces)
        pts, idx = trimesh.sample.sample_surface(m, 2000, seed=1)
        return kernel.prepare(torch.tensor(pts, dtype=torch.float32)[None],
                              torch.tensor(m.face_normals[idx], dtype=torch.float32)[None])

    first, second = targets([1.3, 0.8, 1.0]), targets([0.7, 1.2, 1.1])
    state = {}
    kernel.arap_target(t32[None], first, 0, state=state)
    reused = kernel.arap_target(t32[None], second, 0, state=state)
    fresh = kernel.arap_target(t32[None], second, 0, state={})
    assert torch.equal(reused, fresh)


def test_the_compiled_path_is_refused_off_the_cpu(sphere):
    t, faces, _ = sphere
    off_cpu = torch.empty((len(t), 3), device="meta")  # stands in for a GPU template
    with pytest.raises(ValueError, match="compiled path runs on the CPU"):
        DeformationKernel(DDKConfig(solver="arap", lambda_p=0.0), off_cpu, topology_from_faces(faces, len(t)),
                          compiled=True)
