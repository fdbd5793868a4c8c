"""The ARAP face-kernel pieces against direct formulas, autograd, finite differences and dense solves."""

import numpy as np
import pytest
import torch
import trimesh

from data_specs import SpecError, load_spec
from pipeline.geometry.arap import (adjacency_matrix, arap_energy, arap_rhs, chamfer_anchors, laplacian_apply,
                                    one_ring_rotations, solve_screened_laplacian)
from pipeline.geometry.ddk import DDKConfig, DeformationKernel
from pipeline.geometry.topology import topology_from_faces


@pytest.fixture
def sphere():
    m = trimesh.creation.icosphere(2)
    t = torch.tensor(m.vertices, dtype=torch.float64)
    return t, m.faces, topology_from_faces(m.faces, len(t)).to("cpu", torch.float64)


def _direct_rotations(x, t, topo):
    p, k = topo.pairs[:, 0], topo.pairs[:, 1]
    et, ex = t[p] - t[k], x[:, p] - x[:, k]
    cov = torch.zeros(x.shape[0], len(t), 3, 3, dtype=x.dtype).index_add_(1, p, et[None, :, :, None] * ex[..., None, :])
    u, _, vh = torch.linalg.svd(cov)
    return vh.transpose(-1, -2) @ u.transpose(-1, -2)


def test_rotations_are_proper_and_match_the_direct_svd(sphere):
    t, _, topo = sphere
    x = (t + 0.02 * torch.randn(t.shape, generator=torch.Generator().manual_seed(0), dtype=t.dtype))[None]
    r = one_ring_rotations(x, t, topo)
    assert torch.allclose(r @ r.transpose(-1, -2), torch.eye(3, dtype=t.dtype).expand_as(r), atol=1e-12)
    assert torch.all(torch.linalg.det(r) > 0.999)
    direct = _direct_rotations(x, t, topo)
    proper = torch.linalg.det(direct) > 0
    assert proper.sum() > 0.9 * proper.numel()
    assert torch.allclose(r[proper], direct[proper], atol=1e-9)


def test_rigid_motion_has_zero_energy_and_recovers_the_rotation(sphere):
    t, _, topo = sphere
    rot = torch.tensor(trimesh.transformations.rotation_matrix(0.7, [1, 2, 3])[:3, :3])
    x = (t @ rot.T + torch.tensor([0.3, -0.1, 0.2], dtype=t.dtype))[None]
    r = one_ring_rotations(x, t, topo)
    assert torch.allclose(r, rot.expand_as(r), atol=1e-10)
    assert arap_energy(x, t, topo, r).item() < 1e-20


def test_gradient_is_4_times_laplacian_minus_rhs(sphere):
    t, _, topo = sphere
    g = torch.Generator().manual_seed(1)
    x = (t + 0.05 * torch.randn(t.shape, generator=g, dtype=t.dtype))[None]
    r = one_ring_rotations(x, t, topo)
    closed = 4 * (laplacian_apply(x, topo) - arap_rhs(t, topo, r))
    xg = x.clone().requires_grad_()
    arap_energy(xg, t, topo, r).sum().backward()
    assert torch.allclose(xg.grad, closed, atol=1e-10)
    # central finite differences on a few coordinates
    for v, c in [(0, 0), (17, 1), (101, 2)]:
        h = 1e-6
        xp, xm = x.clone(), x.clone()
        xp[0, v, c] += h
        xm[0, v, c] -= h
        fd = (arap_energy(xp, t, topo, r) - arap_energy(xm, t, topo, r)).item() / (2 * h)
        assert abs(fd - closed[0, v, c].item()) < 1e-5 * max(1.0, abs(fd))


def test_cg_solve_matches_a_dense_solve(sphere):
    t, _, topo = sphere
    V = len(t)
    g = torch.Generator().manual_seed(2)
    w = 1 + torch.rand((2, V), generator=g, dtype=t.dtype)
    rhs = torch.randn((2, V, 3), generator=g, dtype=t.dtype)
    lam = 30.0
    x = solve_screened_laplacian(w, lam, rhs, topo, x0=torch.zeros_like(rhs), rtol=1e-10, iters=2000)
    A = adjacency_matrix(topo, t.dtype).to_dense()
    L = torch.diag(A.sum(1)) - A
    for b in range(2):
        dense = torch.linalg.solve(torch.diag(w[b]) + lam * L, rhs[b])
        assert torch.allclose(x[b], dense, atol=1e-7)
    assert torch.allclose(laplacian_apply(rhs, topo), torch.einsum("ij,bjc->bic", L, rhs), atol=1e-12)


def test_chamfer_anchors_by_hand():
    x = torch.tensor([[[0.0, 0.0, 1.0], [5.0, 0.0, 0.0]]])
    y = torch.tensor([[[1.0, 0.0, 0.0], [5.0, 0.0, 2.0], [6.0, 0.0, 0.0]]])
    n = torch.tensor([[[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]])
    idx_xy = torch.tensor([[0, 2]])  # x0 -> y0, x1 -> y2 (the query is an input; any assignment)
    idx_yx = torch.tensor([[0, 1, 1]])
    q, w = chamfer_anchors(x, y, n, idx_xy, idx_yx, point_to_plane=1.0, reverse_weight=0.5)
    # x0: pulled along n(y0) = z by its offset 1 -> (0, 0, 0); reverse: y0 with weight 0.5
    assert torch.allclose(w, torch.tensor([[1.5, 2.0]]))
    assert torch.allclose(q[0, 0], (torch.tensor([0.0, 0.0, 0.0]) + 0.5 * y[0, 0]) / 1.5)
    # x1: nearest y2 with normal x: offset (-1, 0, 0) along x -> (6, 0, 0); reverse y1 and y2
    assert torch.allclose(q[0, 1], (torch.tensor([6.0, 0.0, 0.0]) + 0.5 * (y[0, 1] + y[0, 2])) / 2.0)
    q0, _ = chamfer_anchors(x, y, None, idx_xy, idx_yx, point_to_plane=1.0, reverse_weight=0.0)
    assert torch.allclose(q0, y[:, [0, 2]])  # point-to-point without normals


def test_arap_kernel_moves_the_template_onto_a_deformed_copy(sphere):
    t, faces, topo = sphere
    t32 = t.float()
    stretched = t32 * torch.tensor([1.3, 0.8, 1.0])
    m = trimesh.Trimesh(stretched.numpy(), faces)
    pts, idx = trimesh.sample.sample_surface(m, 3000, seed=0)
    normals = torch.tensor(m.face_normals[idx], dtype=torch.float32)[None]
    cfg = DDKConfig(steps=60, interval=20, eta=0.2, lambda_p=0.0, solver="arap", noise_std_start=0.0,
                    arap_weight_start=10.0, arap_weight_end=0.1)
    kernel = DeformationKernel(cfg, t32, topology_from_faces(faces, len(t32)))
    out = kernel.run(torch.tensor(pts, dtype=torch.float32)[None], normals, seeds=[0])
    assert out.frames.shape == (1, 4, len(t32), 3)
    targets = kernel.prepare(torch.tensor(pts, dtype=torch.float32)[None], normals)
    start = kernel.gradient(t32[None], targets)[1].item()
    floor = kernel.gradient(stretched[None], targets)[1].item()  # the true vertices: sampling floor
    assert out.final_chamfer.item() < floor + 0.05 * (start - floor), (start, floor, out.final_chamfer)
    err = (out.frames[0, 0] - stretched).norm(dim=-1).mean()
    # the linear stretch is not the only surface-preserving correspondence; ARAP keeps close to it
    assert err < 0.7 * (stretched - t32).norm(dim=-1).mean()


def _face_spec(tmp_path, ddk: str):
    path = tmp_path / "s.toml"
    path.write_text(f'[experiment]\nname = "x"\ntask = "face"\n[source]\npath = "x"\n'
                    f'[template]\nkind = "given"\npath = "n.obj"\n[ddk]\n{ddk}\n')
    return path


@pytest.mark.parametrize("ddk, field", [
    ('solver = "arap"\nlambda_e = 0.8', "ddk.lambda_e"),
    ('solver = "arap"\nlambda_p = 0.0\neta = 2.0', "ddk.eta"),
    ('solver = "newton"', "ddk.solver"),
    ('point_to_plane = 1.5', "ddk.point_to_plane"),
    ('tangential_smoothing = 1.5', "ddk.tangential_smoothing"),
    ('tangential_smoothing = -0.1', "ddk.tangential_smoothing"),
    ('tangential_smoothing_end = 2.0', "ddk.tangential_smoothing_end"),
    ('lambda_e_off_target = 1.5', "ddk.lambda_e_off_target"),
    ('lambda_e_off_target = -0.5', "ddk.lambda_e_off_target"),
    ('feature_size_cap = 0.0', "ddk.feature_size_cap"),
    ('feature_density_ratio = 0.5', "ddk.feature_density_ratio"),
    ('feature_density_fraction = 0.0', "ddk.feature_density_fraction"),
    ('feature_density_fraction = 1.5', "ddk.feature_density_fraction"),
    ('lambda_s = -0.1', "ddk.lambda_s"),
    ('surface_samples = 0.0', "ddk.surface_samples"),
    ('lambda_s_start_fraction = 1.0', "ddk.lambda_s_start_fraction"),
    ('surface_quadrature = "grid"', "ddk.surface_quadrature"),
    ('lambda_s_start_fraction = -0.1', "ddk.lambda_s_start_fraction"),
    ('solver = "arap"\nlambda_p = 0.0\nlambda_s = 0.3', "ddk.lambda_s"),
])
def test_bad_arap_fields_are_named(tmp_path, ddk, field):
    section, name = field.split(".")
    with pytest.raises(SpecError, match=rf"\[{section}\]\.{name}"):
        load_spec(_face_spec(tmp_path, ddk))


def test_new_ddk_fields_at_their_defaults_keep_the_spec_hash(tmp_path):
    """Stores written before the face kernel existed stay valid for specs that do not use it."""
    import dataclasses
    import hashlib
    import json

    from data_specs import SPECS_DIR
    from data_specs.spec import FIELDS_ADDED_LATER

    spec = load_spec(SPECS_DIR / "demo.toml")
    d = spec.precompute_dict()
    d["experiment"] = {k: v for k, v in d["experiment"].items() if k != "output"}
    for section, names in FIELDS_ADDED_LATER.items():
        for name in names:
            del d[section][name]
    old = hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()
    assert spec.precompute_sha256() == old
    changed = dataclasses.replace(spec, ddk=dataclasses.replace(spec.ddk, point_to_plane=0.9))
    assert changed.precompute_sha256() != old


# The [ddk] and [template] fields of the first stores (schema 1): every later field must be listed
# in FIELDS_ADDED_LATER, or every spec's hash changes and every existing store is refused
FIRST_STORE_FIELDS = {
    "ddk": {"batch_size", "eta", "interval", "lambda_c", "lambda_e", "lambda_l", "lambda_n", "lambda_p",
            "laplacian_reference", "noise_std_end", "noise_std_start", "potential_k", "relaxation_steps", "steps"},
    "template": {"average_batch", "average_eta", "average_lambda_p", "average_steps", "gaussian_std", "kind",
                 "n_vertices", "path"},
}


def test_every_field_added_after_the_first_stores_is_registered():
    import dataclasses

    from data_specs.spec import FIELDS_ADDED_LATER, SECTIONS

    for section, first in FIRST_STORE_FIELDS.items():
        later = set(FIELDS_ADDED_LATER[section])
        unregistered = {f.name for f in dataclasses.fields(SECTIONS[section])} - first - later
        assert not unregistered, f"add {sorted(unregistered)} to FIELDS_ADDED_LATER[{section!r}] (data_specs/spec.py)"


def test_the_shipped_specs_keep_the_hash_of_their_stores_before_the_transport_fields():
    """The hashes the shipped specs had before `transport_every` (commit c5379c3) was added: the
    fields added since, at their defaults, leave them as they were."""
    from data_specs import SPECS_DIR

    before = {"demo": "98bc10492b5f", "mesh_shared": "e0639cdd803a", "face_ict": "5936b79ebe9c",
              "pointcloud_pottery": "841f9a143b3d"}
    now = {name: load_spec(SPECS_DIR / f"{name}.toml").precompute_sha256()[:12] for name in before}
    assert now == before, ("a shipped spec's hash changed: if a value in it changed on purpose (its old stores are "
                           "then refused), update this table; otherwise register the new field in FIELDS_ADDED_LATER")


def test_normal_weighted_matches_keep_a_thin_slab_s_layers_apart():
    """A slab 0.04 thick moved up by 0.05: by position alone the top layer's vertices match the
    moved slab's bottom (nearer, facing the other way) and the fit lags; matched in (position,
    0.1 * normal) they keep to their own side. Measured mean error 0.0052 by position, 0.0024 with
    normals (1538 vertices, 100 ARAP steps)."""
    import trimesh

    from pipeline.geometry.ddk import DDKConfig, DeformationKernel
    from pipeline.geometry.topology import topology_from_faces

    box = trimesh.creation.box(extents=(1.0, 1.0, 0.04))
    for _ in range(4):
        box = box.subdivide()
    v, f = np.asarray(box.vertices), np.asarray(box.faces)
    shift = np.array([0.0, 0.0, 0.05])
    target = trimesh.Trimesh(v + shift, f, process=False)
    points, face_index = trimesh.sample.sample_surface(target, 6000, seed=0)
    normals = target.face_normals[face_index]
    errors = {}
    for nw in (0.0, 0.1):
        cfg = DDKConfig(steps=100, interval=100, solver="arap", eta=0.2, lambda_e=0, lambda_n=0, lambda_l=0, lambda_p=0,
                        arap_weight_start=10.0, arap_weight_end=10.0, point_to_plane=0.8, reverse_weight=0.1,
                        noise_std_start=0.0, normal_weight=nw, normal_weight_end=nw)
        kernel = DeformationKernel(cfg, torch.tensor(v, dtype=torch.float32), topology_from_faces(f, len(v)))
        out = kernel.run(torch.tensor(points, dtype=torch.float32)[None], torch.tensor(normals, dtype=torch.float32)[None],
                         [0]).frames[0, 0].numpy()
        errors[nw] = np.linalg.norm(out - (v + shift), axis=1).mean()
    assert errors[0.1] < 0.6 * errors[0.0], errors
    with pytest.raises(ValueError, match="normal_weight > 0 needs target normals"):
        kernel.run(torch.tensor(points, dtype=torch.float32)[None], None, [0])


def test_spec_refuses_normal_weight_without_the_arap_solver():
    from data_specs.spec import DDKSection

    with pytest.raises(SpecError, match="normal_weight"):
        DDKSection(normal_weight=0.1).check("[ddk]")
    with pytest.raises(SpecError, match="normal_weight_end"):
        DDKSection(solver="arap", lambda_p=0.0, normal_weight_end=-1.0).check("[ddk]")
    DDKSection(solver="arap", lambda_p=0.0, normal_weight=0.1, normal_weight_end=0.1).check("[ddk]")


def test_ddk_stage_gives_the_arap_solver_the_target_normals(tmp_path, monkeypatch):
    """The ARAP solver's point-to-plane pull and normal-weighted matches need the target normals;
    the stage once passed them only with lambda_n > 0, so point_to_plane did nothing in face stores."""
    from rich.console import Console

    from data_specs import SPECS_DIR
    from pipeline.stages.deform import run_ddk
    from pipeline.stages.normalize import run_normalize
    from pipeline.stages.template import run_template

    quiet = Console(quiet=True)
    spec = load_spec(SPECS_DIR / "mesh_demo.toml").replace("experiment", output=str(tmp_path / "out"))
    spec = spec.replace("source", count=1).replace("normalize", n_points=500)
    spec = spec.replace("ddk", steps=2, interval=1, batch_size=1, solver="arap", eta=0.5, lambda_e=0.0, lambda_n=0.0,
                        lambda_l=0.0, lambda_p=0.0, tangential_smoothing=0.0, tangential_smoothing_end=0.0)
    run_normalize(spec, console=quiet)
    run_template(spec, console=quiet, device="cpu")
    seen = []
    original = DeformationKernel.run

    def spy(self, points, normals, seeds, progress=None, levels=None):
        seen.append(normals)
        return original(self, points, normals, seeds, progress, levels)

    monkeypatch.setattr(DeformationKernel, "run", spy)
    run_ddk(spec, device="cpu", console=quiet)
    assert len(seen) == 1 and seen[0] is not None and seen[0].shape[-1] == 3
