"""The target scale space of the coarse-to-fine DDK (pipeline.geometry.scale_space) and its schedule."""

import numpy as np
import pytest
import torch
import trimesh

from data_specs import SpecError
from data_specs.spec import DDKSection
from pipeline.geometry.ddk import DDKConfig, DeformationKernel
from pipeline.geometry.scale_space import conformal_flow, cotangent_stiffness, level_targets, lumped_mass
from pipeline.geometry.template import sphere_mesh
from pipeline.geometry.topology import topology_from_faces
from pipeline.quality import mesh_quality


def test_cotangent_stiffness_of_a_right_triangle_by_hand():
    # angles 90 deg at v0 and 45 at v1, v2: cot = 0, 1, 1; each edge gets -(cot of the opposite angle)/2
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    f = np.array([[0, 1, 2]])
    L = cotangent_stiffness(v, f).toarray()
    assert np.allclose(L, [[1, -0.5, -0.5], [-0.5, 0.5, 0], [-0.5, 0, 0.5]])
    # x^T L x is the Dirichlet energy of the linear interpolant: u = x has |grad u| = 1 on area 1/2
    assert np.isclose(v[:, 0] @ L @ v[:, 0], 0.5)
    assert np.allclose(lumped_mass(v, f), [1 / 6] * 3)


def test_cotangent_stiffness_is_symmetric_and_kills_constants():
    v, f = sphere_mesh(200)
    L = cotangent_stiffness(v, f)
    assert abs(L - L.T).max() < 1e-12
    assert np.abs(L @ np.ones(len(v))).max() < 1e-12
    assert np.isclose(lumped_mass(v, f).sum(), trimesh.Trimesh(v, f, process=False).area)


def _spiky(n: int = 1500) -> tuple[np.ndarray, np.ndarray]:
    """A sphere of radius 0.4 with six thin spikes along the axes (out to radius 0.9)."""
    v, f = sphere_mesh(n)
    d = v / np.linalg.norm(v, axis=1, keepdims=True)
    cos = np.abs(d).max(1)  # cosine to the nearest axis
    return d * (0.4 + 0.5 * np.exp(-((1 - cos) / 0.02))[:, None]), f


def test_conformal_flow_time_steps_grow_geometrically():
    v, f = _spiky(400)
    grown = conformal_flow(v, f, 3, 0.001, growth=2.0)
    # steps of 0.001, 0.002, 0.004 one by one reproduce it (each step depends on the last level only)
    x = v
    for k, dt in enumerate((0.001, 0.002, 0.004)):
        x = conformal_flow(x, f, 1, dt)[1] if k == 0 else _continue(v, f, x, dt)
        assert np.allclose(x, grown[k + 1], atol=1e-9)


def _continue(v0, f, x, dt):
    """One cMCF step from level x with the stiffness of the input v0 (what conformal_flow does)."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    area, center = lumped_mass(v0, f).sum(), (lumped_mass(v0, f)[:, None] * v0).sum(0) / lumped_mass(v0, f).sum()
    unit = (x - center) / np.sqrt(area)
    stiffness = cotangent_stiffness((v0 - center) / np.sqrt(area), f)
    mass = lumped_mass(unit, f)
    y = spla.spsolve((sp.diags(mass) + dt * stiffness).tocsc(), mass[:, None] * unit)
    m = lumped_mass(y, f)
    y = (y - (m[:, None] * y).sum(0) / m.sum()) / np.sqrt(m.sum())
    return center + y * np.sqrt(area)


def test_conformal_flow_rounds_a_spiky_shape_keeping_area_and_centroid():
    v, f = _spiky()
    levels = conformal_flow(v + 0.1, f, 12, 0.0025)
    assert levels.shape == (13,) + v.shape and np.array_equal(levels[0], v + 0.1)
    area = lumped_mass(v, f).sum()
    roundness = []
    for x in levels:
        m = lumped_mass(x, f)
        assert np.isclose(m.sum(), area, rtol=1e-9)
        assert np.allclose((m[:, None] * x).sum(0) / m.sum(), (lumped_mass(v, f)[:, None] * (v + 0.1)).sum(0) / area)
        r = np.linalg.norm(x - x.mean(0), axis=1)
        roundness.append(r.std() / r.mean())
    # the spikes are gone: radii within 0.4% of their mean (measured 0.19 -> 0.004); the first step
    # thins them before they shrink, so the roundness need not fall at every step
    assert roundness[-1] < 0.02 * roundness[0] and roundness[-1] < 0.01


def test_level_targets_sample_every_level():
    v, f = _spiky(600)
    points, normals = level_targets(v, f, 4, 0.0025, 500, seed=3)
    assert points.shape == normals.shape == (4, 500, 3) and points.dtype == np.float32
    assert np.allclose(np.linalg.norm(normals, axis=-1), 1, atol=1e-5)
    again, _ = level_targets(v, f, 4, 0.0025, 500, seed=3)
    assert np.array_equal(points, again)
    # with a vanishing flow step every level is the input: the samples lie on its surface, with its normals
    still, still_normals = level_targets(v, f, 2, 1e-12, 500, seed=3)
    assert not np.allclose(still[0], still[1])  # a fresh sample per level
    mesh = trimesh.Trimesh(v, f, process=False)
    assert _on_faces_with_their_normals(v, f, still[1], still_normals[1])
    sphere_radius = np.linalg.norm(still[0], axis=1)
    assert sphere_radius.min() > 0.35 and sphere_radius.max() < 0.91
    outward = np.sum(still_normals[0] * still[0], axis=1) > 0
    assert outward.mean() > 0.95 and mesh.is_winding_consistent
    # row 0 is the roundest: its samples sit nearer one radius than the last row's
    r0, r1 = (np.linalg.norm(p - p.mean(0), axis=1) for p in (points[0], points[-1]))
    assert r0.std() / r0.mean() < r1.std() / r1.mean()


def _on_faces_with_their_normals(v, f, points, normals, k=24) -> bool:
    """Every point lies in one of the faces near it (barycentric coordinates in [0, 1], in its
    plane to 1e-5) whose unit normal is the point's normal (to 1e-4)."""
    from scipy.spatial import cKDTree

    corners = v[f]
    _, near = cKDTree(corners.mean(1)).query(points, k)
    a, b, c = (corners[near, i] for i in range(3))  # (N, k, 3)
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    d = points[:, None] - a
    in_plane = np.abs(np.sum(d * n, -1)) < 1e-5
    e1, e2 = b - a, c - a
    g11, g12, g22 = np.sum(e1 * e1, -1), np.sum(e1 * e2, -1), np.sum(e2 * e2, -1)
    r1, r2 = np.sum(d * e1, -1), np.sum(d * e2, -1)
    det = g11 * g22 - g12**2
    u, w = (g22 * r1 - g12 * r2) / det, (g11 * r2 - g12 * r1) / det
    inside = (u >= -1e-5) & (w >= -1e-5) & (u + w <= 1 + 1e-5)
    same_normal = np.abs(np.sum(n * normals[:, None], -1) - 1) < 1e-4
    return bool((in_plane & inside & same_normal).any(1).all())


def test_schedule_splits_the_first_fraction_among_the_levels():
    cfg = DDKConfig(steps=100, interval=10, coarse_to_fine_levels=4, coarse_to_fine_fraction=0.6)
    rows = [cfg.level(j) for j in range(100)]
    assert rows[0] == 0 and rows[14] == 0 and rows[15] == 1 and rows[59] == 3 and rows[60] is None
    assert rows[99] is None and DDKConfig(steps=100, interval=10).level(0) is None


def test_spec_refuses_bad_coarse_to_fine_fields():
    for bad, field in ((dict(coarse_to_fine_levels=-1), "coarse_to_fine_levels"),
                       (dict(coarse_to_fine_dt=0.0), "coarse_to_fine_dt"),
                       (dict(coarse_to_fine_fraction=1.0), "coarse_to_fine_fraction"),
                       (dict(steps=20, interval=10, coarse_to_fine_levels=24), "coarse_to_fine_levels")):
        with pytest.raises(SpecError, match=field):
            DDKSection(**bad).check("[ddk]")


def test_run_needs_the_levels_it_is_configured_for():
    v, f = sphere_mesh(100)
    cfg = DDKConfig(steps=10, interval=5, coarse_to_fine_levels=2, lambda_e=0.1)
    kernel = DeformationKernel(cfg, torch.tensor(v, dtype=torch.float32), topology_from_faces(f, len(v)))
    with pytest.raises(ValueError, match="coarse_to_fine_levels = 2 needs levels"):
        kernel.run(torch.zeros(1, 50, 3), None, [0])


MESH = dict(eta=1.0, lambda_c=1.0, lambda_e=0.8, lambda_n=0.01, lambda_l=0.15, lambda_p=0.01,
            laplacian_reference="template", tangential_smoothing=0.2, noise_std_start=1e-4)


def test_coarse_to_fine_grows_spikes_instead_of_wrapping_them():
    """Sphere (642 vertices) to a ball with six thin spikes: deformed straight toward it, the shrinking
    sphere wraps the spikes' hull and folds between them; through the flow's levels it grows them.
    Measured (same tau): plain 1.8% of the faces inverted, 27 self-intersecting, chamfer 1.61e-3;
    coarse to fine 0.08%, 0 and 1.50e-3."""
    v, f = sphere_mesh(642)
    target_v, target_f = _spiky(3000)
    target = trimesh.Trimesh(target_v, target_f, process=False)
    points, face_index = trimesh.sample.sample_surface(target, 4000, seed=0)
    normals = target.face_normals[face_index]
    template = torch.tensor(v, dtype=torch.float32)
    quality = {}
    for levels in (0, 12):
        cfg = DDKConfig(steps=600, interval=50, relaxation_steps=40, coarse_to_fine_levels=levels, **MESH)
        kernel = DeformationKernel(cfg, template, topology_from_faces(f, len(v)))
        level_arg = None
        if levels:
            lp, ln = level_targets(target_v, target_f, levels, 0.0025, 4000, seed=0)
            level_arg = (torch.from_numpy(lp)[None], torch.from_numpy(ln)[None])
        out = kernel.run(torch.tensor(points, dtype=torch.float32)[None], torch.tensor(normals, dtype=torch.float32)[None],
                         [0], levels=level_arg)
        quality[levels] = mesh_quality(out.frames[0, 0].double().numpy(), f, v, points, normals)
    plain, c2f = quality[0], quality[12]
    assert c2f["watertight"] and c2f["euler_unchanged"]
    assert plain["inverted_fraction"] > 0.01  # the failure it mends
    assert c2f["inverted_fraction"] < 0.2 * plain["inverted_fraction"]
    assert c2f["self_intersecting_faces"] < 0.2 * plain["self_intersecting_faces"]
    assert c2f["chamfer"] <= plain["chamfer"]


def demo_mesh_store(tmp_path, **ddk):
    """mesh_demo.toml cut small (2 shapes, 1500 target points, 120 steps, 6 coarse-to-fine levels,
    `ddk` overrides on top), through normalize, template and ddk into tmp_path/out: (the spec, the
    quiet console), the trajectory store validated complete."""
    from rich.console import Console

    from data_specs import SPECS_DIR, load_spec, validate_store
    from pipeline.stages.deform import run_ddk
    from pipeline.stages.normalize import run_normalize
    from pipeline.stages.template import run_template

    quiet = Console(quiet=True)
    spec = load_spec(SPECS_DIR / "mesh_demo.toml").replace("experiment", output=str(tmp_path / "out"))
    spec = spec.replace("source", count=2).replace("normalize", n_points=1500)
    spec = spec.replace("ddk", **{**dict(steps=120, interval=20, batch_size=2, coarse_to_fine_levels=6,
                                         relaxation_steps=20), **ddk})
    run_normalize(spec, console=quiet)
    run_template(spec, console=quiet, device="cpu")
    run_ddk(spec, device="cpu", console=quiet)
    validate_store(spec.trajectory_store, require_complete=True)
    return spec, quiet


def final_frame_quality(g) -> list[dict]:
    """`mesh_quality` of every shape's final frame in the trajectory store group g, against its targets."""
    faces, template = np.asarray(g["template_faces"][:]), np.asarray(g["template_vertices"][:])
    return [mesh_quality(np.asarray(g["frames"][s, 0]), faces, template, np.asarray(g["target_points"][s]),
                         np.asarray(g["target_normals"][s])) for s in range(g["frames"].shape[0])]


def test_ddk_stage_deforms_through_the_levels_and_says_what_it_needs(tmp_path):
    """mesh_demo.toml with coarse-to-fine levels: the stage reads the normalised target meshes,
    writes valid meshes, reproduces a shape bit for bit when asked to redo it, and names a
    missing normalized store and the command that makes it again."""
    import shutil

    import zarr

    from pipeline.stages.deform import run_ddk
    from pipeline.stages.interim import StageError
    from pipeline.stages.normalize import run_normalize

    spec, quiet = demo_mesh_store(tmp_path)
    g = zarr.open_group(str(spec.trajectory_store), mode="r")
    first = np.asarray(g["frames"][0])
    for s, q in enumerate(final_frame_quality(g)):
        assert q["watertight"] and q["euler_unchanged"] and q["inverted_fraction"] < 0.01, (s, q)
        assert q["chamfer"] < 0.01
    run_ddk(spec, device="cpu", console=quiet, redo=("0",))
    assert np.array_equal(np.asarray(zarr.open_group(str(spec.trajectory_store), mode="r")["frames"][0]), first)
    shutil.rmtree(spec.normalized_store)
    with pytest.raises(StageError, match="normalized.zarr is missing.*ddm-pipeline normalize"):
        run_ddk(spec, device="cpu", console=quiet, redo=("0",))
    run_normalize(spec, console=quiet)  # deterministic: the store is trusted again, and the shape recomputed alike
    run_ddk(spec, device="cpu", console=quiet, redo=("0",))
    assert np.array_equal(np.asarray(zarr.open_group(str(spec.trajectory_store), mode="r")["frames"][0]), first)
