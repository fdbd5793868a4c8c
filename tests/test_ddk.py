"""The DDK (paper Algorithm 1): convergence, gradual frames, mesh validity, determinism."""

import numpy as np
import pytest
import torch
import trimesh

from pipeline.geometry.ddk import DDKConfig, DeformationKernel
from pipeline.geometry.neighbors import nearest
from pipeline.geometry.template import gaussian_points, sphere_mesh
from pipeline.geometry.topology import topology_from_faces

PCL = dict(steps=500, interval=50, eta=1.0, lambda_c=1.0, lambda_p=0.01)  # tau: steps / 2.5
MESH = dict(lambda_c=1.0, lambda_e=0.8, lambda_n=0.01, lambda_l=0.15, lambda_p=0.01, laplacian_reference="template")


def surface(name: str) -> trimesh.Trimesh:
    return {
        "sphere": lambda: trimesh.creation.icosphere(subdivisions=4, radius=0.5),
        "torus": lambda: trimesh.creation.torus(major_radius=0.35, minor_radius=0.12),
        "box": lambda: trimesh.creation.box(extents=(0.9, 0.6, 0.4)),
    }[name]()


def sample(mesh: trimesh.Trimesh, n: int, seed: int):
    pts, face = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return torch.tensor(pts, dtype=torch.float32), torch.tensor(mesh.face_normals[face], dtype=torch.float32)


def mean_chamfer(a: torch.Tensor, b: torch.Tensor) -> float:
    d_ab, _ = nearest(a[None], b[None])
    d_ba, _ = nearest(b[None], a[None])
    return float(d_ab.mean() + d_ba.mean())


def largest_interval_share(frames: torch.Tensor) -> float:
    """Largest share of the total path (mean per-vertex displacement) carried by one kept interval."""
    steps = (frames[:-1] - frames[1:]).norm(dim=-1).mean(-1)  # (K-1,)
    return float(steps.max() / steps.sum())


@pytest.fixture(scope="module")
def blob():
    return torch.tensor(gaussian_points(2048, 0.2, seed=0), dtype=torch.float32)


@pytest.mark.parametrize("name", ["sphere", pytest.param("torus", marks=pytest.mark.slow),
                                  pytest.param("box", marks=pytest.mark.slow)])
def test_pointcloud_ddk_converges_to_noise_floor_gradually(blob, name):
    mesh = surface(name)
    target, _ = sample(mesh, 2048, seed=1)
    floor = mean_chamfer(target, sample(mesh, 2048, seed=2)[0])
    result = DeformationKernel(DDKConfig(**PCL), blob).run(target[None], None, seeds=[0])
    assert result.frames.shape == (1, 11, 2048, 3)
    assert torch.equal(result.frames[0, -1], blob), "frame K-1 (t = T) must be the template"
    assert result.final_chamfer.item() == pytest.approx(mean_chamfer(result.frames[0, 0], target), rel=1e-4)
    assert result.final_chamfer.item() < 2.0 * floor
    assert largest_interval_share(result.frames[0]) <= 0.5


def test_unnormalised_step_would_diverge(blob):
    """The reason for tau: the paper's sum-reduced loss with eta = 1 and no normaliser blows up."""
    target, _ = sample(surface("sphere"), 2048, seed=1)
    cfg = DDKConfig(**{**PCL, "steps": 20, "interval": 10, "relaxation_steps": 1.0})
    result = DeformationKernel(cfg, blob).run(target[None], None, seeds=[0])
    assert not torch.isfinite(result.final_chamfer).all() or result.final_chamfer.item() > 1.0


def face_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)


def test_sphere_mesh_deforms_to_box_and_stays_valid():
    v, f = sphere_mesh(1200)
    template = torch.tensor(v, dtype=torch.float32)
    target, normals = sample(trimesh.creation.box(extents=(1.2, 1.0, 0.8)), 5000, seed=0)
    cfg = DDKConfig(steps=400, interval=10, **MESH)
    result = DeformationKernel(cfg, template, topology_from_faces(f, len(v))).run(target[None], normals[None], seeds=[0])
    out = result.frames[0, 0].double().numpy()
    mesh = trimesh.Trimesh(out, f, process=False)
    start = trimesh.Trimesh(v, f, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.euler_number == start.euler_number == 2
    flipped = (np.sum(face_normals(out, f) * face_normals(v, f), axis=1) < 0).mean()
    assert flipped < 0.01
    assert result.final_chamfer.item() < 2e-3
    assert largest_interval_share(result.frames[0]) <= 0.5


def test_tangential_relaxation_keeps_a_sphere_from_crumpling_into_a_rod():
    """Sphere (1200 vertices) to a capsule twice its width in length: the paper's kernel bunches the
    vertices at the rod's ends and folds 3.6% of the faces there (measured); with
    tangential_smoothing 0.2 none fold, none turn inside out against the target's normals, and
    the fit is no worse."""
    from pipeline.quality import mesh_quality

    v, f = sphere_mesh(1200)
    template = torch.tensor(v, dtype=torch.float32)
    target, normals = sample(trimesh.creation.capsule(height=1.2, radius=0.2), 5000, seed=0)
    quality = {}
    for mu in (0.0, 0.2):
        cfg = DDKConfig(steps=400, interval=10, tangential_smoothing=mu, tangential_smoothing_end=mu, **MESH)
        result = DeformationKernel(cfg, template, topology_from_faces(f, len(v))).run(target[None], normals[None], seeds=[0])
        quality[mu] = mesh_quality(result.frames[0, 0].double().numpy(), f, v, target.numpy(), normals.numpy())
    assert quality[0.0]["flipped_fraction"] > 0.01 and quality[0.0]["inverted_fraction"] > 0.01  # the failure it mends
    assert quality[0.2]["flipped_fraction"] == 0.0 and quality[0.2]["inverted_fraction"] == 0.0
    assert quality[0.2]["self_intersecting_faces"] == 0 and quality[0.2]["watertight"]
    assert quality[0.2]["chamfer"] <= quality[0.0]["chamfer"]
    assert quality[0.2]["min_angle_p5"] > 2 * quality[0.0]["min_angle_p5"]  # no slivers


def test_tangential_schedule_is_linear_from_start_to_end():
    cfg = DDKConfig(steps=101, interval=1, tangential_smoothing=0.2, tangential_smoothing_end=0.0, **MESH)
    assert [cfg.tangential(j) for j in (0, 50, 100)] == pytest.approx([0.2, 0.1, 0.0])
    assert DDKConfig(steps=10, tangential_smoothing_end=0.3, **MESH).tangential(9) == pytest.approx(0.3)
    assert not DDKConfig(steps=10, lambda_p=0.01).uses_mesh
    assert DDKConfig(steps=10, lambda_p=0.01, tangential_smoothing_end=0.1).uses_mesh  # needs faces


def test_same_seed_gives_bit_identical_trajectories(blob):
    target, _ = sample(surface("torus"), 2048, seed=1)
    cfg = DDKConfig(**{**PCL, "steps": 50, "interval": 10, "noise_std_start": 1e-2})
    kernel = DeformationKernel(cfg, blob)
    a = kernel.run(target[None], None, seeds=[7]).frames
    b = kernel.run(target[None], None, seeds=[7]).frames
    c = kernel.run(target[None], None, seeds=[8]).frames
    assert torch.equal(a, b)
    assert not torch.equal(a, c)


def test_trajectory_does_not_depend_on_batch_composition(blob):
    """A shape's frames are the same alone or in a batch (needed for --shard and --resume)."""
    t1, _ = sample(surface("torus"), 2048, seed=1)
    t2, _ = sample(surface("box"), 2048, seed=1)
    cfg = DDKConfig(**{**PCL, "steps": 30, "interval": 10, "noise_std_start": 1e-2})
    kernel = DeformationKernel(cfg, blob)
    alone = kernel.run(t2[None], None, seeds=[5]).frames[0]
    batched = kernel.run(torch.stack([t1, t2]), None, seeds=[4, 5]).frames[1]
    assert torch.equal(alone, batched)


def test_mesh_terms_require_faces(blob):
    with pytest.raises(ValueError, match="mesh template"):
        DeformationKernel(DDKConfig(lambda_e=0.8), blob)


def test_ddk_config_is_the_spec_section_plus_threads():
    """One declaration of the [ddk] fields: the kernel's config is the spec section (its tau
    property included) plus the run's threads, copied whole by from_section."""
    import dataclasses

    from data_specs import DDKSection

    names = [f.name for f in dataclasses.fields(DDKConfig)]
    assert names == [f.name for f in dataclasses.fields(DDKSection)] + ["workers"]
    section = DDKSection(steps=40, interval=10, relaxation_steps=7.0, lambda_p=0.02, solver="arap")
    cfg = DDKConfig.from_section(section, workers=2)
    assert (cfg.tau, cfg.lambda_p, cfg.solver, cfg.workers, cfg.steps) == (7.0, 0.02, "arap", 2, 40)
    assert DDKConfig(steps=50).tau == 50 / 2.5
