"""The shape basis (a rig's blendshapes) fitted to unordered samples, and the face kernel that
measures its ARAP term from that fit (pipeline.geometry.rig_fit, DeformationKernel(basis=))."""

import dataclasses

import numpy as np
import pytest
import torch
import trimesh

from data_specs import SpecError, load_spec
from pipeline.geometry.arap_cpu import CompiledArap
from pipeline.geometry.ddk import DDKConfig, DeformationKernel
from pipeline.geometry.rig_fit import basis_deltas, bounded_least_squares, fit_basis
from pipeline.geometry.surface import point_chamfer
from pipeline.geometry.topology import topology_from_faces


def _grid(n=25):
    """A flat open sheet z = 0 over [0, 1]^2: vertices (n*n, 3) float64, faces."""
    u, v = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n), indexing="ij")
    vertices = np.stack([u.ravel(), v.ravel(), np.zeros(n * n)], 1)
    i = np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None]
    i = i.ravel()
    faces = np.concatenate([np.stack([i, i + n, i + 1], 1), np.stack([i + 1, i + n, i + n + 1], 1)])
    return vertices, faces


def _sliding_bumps(t):
    """Two basis shapes whose vertices move mostly along the sheet: each gathers the skin toward a
    centre (a shift along the sheet of up to 0.12) while raising it there (a bump of 0.05)."""
    shapes = []
    for centre in ((0.35, 0.4), (0.65, 0.6)):
        d = t[:, :2] - np.asarray(centre)
        g = np.exp(-(d ** 2).sum(1) / (2 * 0.12 ** 2))[:, None]
        s = t.copy()
        s[:, :2] -= 0.6 * d * g
        s[:, 2] += 0.05 * g[:, 0]
        shapes.append(s)
    return np.stack(shapes)


def _samples(vertices, faces, n=6000, seed=0):
    m = trimesh.Trimesh(vertices, faces, process=False)
    points, index = trimesh.sample.sample_surface(m, n, seed=seed)
    return np.asarray(points), np.asarray(m.face_normals[index])


def test_bounded_least_squares_by_hand():
    gram, rhs = np.diag([1.0, 4.0]), np.array([2.0, -4.0])  # unconstrained minimiser (2, -1)
    assert np.allclose(bounded_least_squares(gram, rhs, -10.0, 10.0), [2.0, -1.0], atol=1e-7)
    assert np.allclose(bounded_least_squares(gram, rhs, 0.0, 1.0), [1.0, 0.0], atol=1e-9)
    # coupled: min (w1 - w2)^2 + w2^2 - 2 w1 ... G = [[1, -1], [-1, 2]], rhs = (1, 0): w = (2, 1)
    gram, rhs = np.array([[1.0, -1.0], [-1.0, 2.0]]), np.array([1.0, 0.0])
    assert np.allclose(bounded_least_squares(gram, rhs, -5.0, 5.0), [2.0, 1.0], atol=1e-7)
    # within [0, 1.5]: w1 = 1.5 at its bound, then w2 minimises 2 w2^2 - 2 * 1.5 w2: w2 = 0.75
    assert np.allclose(bounded_least_squares(gram, rhs, 0.0, 1.5), [1.5, 0.75], atol=1e-7)


def test_basis_deltas_are_the_shapes_minus_the_template_by_vertex():
    t = np.arange(6.0).reshape(2, 3)
    shapes = np.stack([t + 1.0, t * 2.0])
    d = basis_deltas(t, shapes)
    assert d.shape == (6, 2)
    assert np.array_equal(d[:, 0], np.ones(6)) and np.array_equal(d[:, 1], t.ravel())
    with pytest.raises(ValueError, match=r"\(K, 2, 3\)"):
        basis_deltas(t, np.zeros((2, 3, 3)))


def test_fit_recovers_the_weights_of_a_combination_from_samples():
    t, faces = _grid()
    shapes = _sliding_bumps(t)
    truth = t + 0.7 * (shapes[0] - t) + 0.4 * (shapes[1] - t)
    points, normals = _samples(truth, faces)
    arap = CompiledArap(topology_from_faces(faces, len(t)), t)
    fit = fit_basis(arap, basis_deltas(t, shapes), points, normals, iterations=60, lower=0.0, upper=1.0,
                    point_to_plane=0.8, reverse_weight=0.1, normal_weight=0.005, early_reverse_weight=1.0,
                    early_fraction=0.5)
    assert np.allclose(fit.weights, [0.7, 0.4], atol=0.08), fit.weights
    floor = point_chamfer(truth, points)  # the true vertices against their own samples
    assert fit.chamfer < floor + 0.1 * (fit.template_chamfer - floor), (floor, fit.chamfer, fit.template_chamfer)
    assert np.allclose(fit.vertices, t + (basis_deltas(t, shapes) @ fit.weights).reshape(-1, 3))
    # the bounds hold: a target beyond the basis' range is fitted at the bound
    points, normals = _samples(t + 1.6 * (shapes[0] - t), faces)
    far = fit_basis(arap, basis_deltas(t, shapes), points, normals, iterations=60, lower=0.0, upper=1.0,
                    point_to_plane=0.8, reverse_weight=0.1, normal_weight=0.005, early_reverse_weight=1.0,
                    early_fraction=0.5)
    assert far.weights[0] == pytest.approx(1.0) and 0.0 <= far.weights[1] <= 1.0


def _face_kernel(t, faces, basis=None, compiled=None, steps=150, **fields):
    cfg = DDKConfig(steps=steps, interval=steps // 3, eta=0.05, lambda_p=0.0, solver="arap", noise_std_start=0.0,
                    arap_weight_start=100.0, arap_weight_end=10.0, point_to_plane=0.8, reverse_weight=0.1,
                    basis_iterations=60, **fields)
    tt = torch.tensor(t, dtype=torch.float32)
    return DeformationKernel(cfg, tt, topology_from_faces(faces, len(t)), compiled=compiled,
                             basis=None if basis is None else torch.tensor(basis, dtype=torch.float32))


@pytest.mark.parametrize("compiled", [None, False])
def test_the_basis_keeps_the_motion_along_the_skin_that_samples_do_not_show(compiled):
    """The shape moves its vertices mostly along the sheet; without the basis the face kernel
    moves them mostly across it (the samples do not show the sliding), with it the kernel follows
    the true motion. Both the compiled (CPU) and the torch path."""
    t, faces = _grid()
    shapes = _sliding_bumps(t)
    truth = t + 0.8 * (shapes[0] - t) + 0.5 * (shapes[1] - t)
    points, normals = (torch.tensor(a, dtype=torch.float32)[None] for a in _samples(truth, faces))
    motion = np.linalg.norm(truth - t, axis=1).mean()
    errors = {}
    for name, basis in (("plain", None), ("basis", shapes)):
        out = _face_kernel(t, faces, basis, compiled).run(points, normals, seeds=[0])
        errors[name] = np.linalg.norm(out.frames[0, 0].double().numpy() - truth, axis=1).mean() / motion
        if basis is not None:
            assert np.allclose(out.basis_weights[0].numpy(), [0.8, 0.5], atol=0.08)
        else:
            assert out.basis_weights is None
    assert errors["plain"] > 0.5, errors  # the sliding is unseen without the basis
    assert errors["basis"] < 0.25 * errors["plain"], errors


def test_a_basis_that_does_not_describe_the_target_is_not_used():
    """A target the basis cannot approach (its fit no nearer than the template) keeps the
    template as the ARAP reference: the run equals the plain kernel's."""
    t, faces = _grid()
    shapes = _sliding_bumps(t)
    target = t.copy()
    target[:, 2] -= 0.05 * np.sin(np.pi * t[:, 0])  # a dent: the bumps only rise
    points, normals = (torch.tensor(a, dtype=torch.float32)[None] for a in _samples(target, faces))
    with_basis = _face_kernel(t, faces, shapes, steps=30).run(points, normals, seeds=[0])
    plain = _face_kernel(t, faces, None, steps=30).run(points, normals, seeds=[0])
    assert torch.equal(with_basis.basis_weights, torch.zeros(1, 2))
    assert torch.equal(with_basis.frames, plain.frames)


def test_kernel_refuses_a_basis_without_target_normals():
    t, faces = _grid(8)
    kernel = _face_kernel(t, faces, _sliding_bumps(t))
    with pytest.raises(ValueError, match="normals"):
        kernel.prepare(torch.zeros(1, 50, 3), None)


def _spec(tmp_path, template: str, ddk: str = 'solver = "arap"\nlambda_p = 0.0\neta = 0.05'):
    path = tmp_path / "s.toml"
    path.write_text(f'[experiment]\nname = "x"\ntask = "face"\n[source]\npath = "x"\n'
                    f'[template]\n{template}\n[ddk]\n{ddk}\n')
    return path


@pytest.mark.parametrize("template, ddk, match", [
    ('kind = "sphere"\nbasis = ["b/*.obj"]', 'solver = "arap"\nlambda_p = 0.0\neta = 0.05', r"\[template\]\.basis"),
    ('kind = "given"\npath = "n.obj"\nbasis_exclude = ["c*"]', 'solver = "arap"\nlambda_p = 0.0\neta = 0.05',
     r"\[template\]\.basis_exclude"),
    ('kind = "given"\npath = "n.obj"\nbasis = ["b/*.obj"]', 'solver = "gradient"', r"\[template\]\.basis.*solver"),
    ('kind = "given"\npath = "n.obj"\nbasis = ["b/*.obj"]',
     'solver = "arap"\nlambda_p = 0.0\neta = 0.05\nbasis_weight_min = 1.0', r"\[ddk\]\.basis_weight_min"),
    ('kind = "given"\npath = "n.obj"\nbasis = ["b/*.obj"]',
     'solver = "arap"\nlambda_p = 0.0\neta = 0.05\nbasis_iterations = -1', r"\[ddk\]\.basis_iterations"),
])
def test_bad_basis_fields_are_named(tmp_path, template, ddk, match):
    with pytest.raises(SpecError, match=match):
        load_spec(_spec(tmp_path, template, ddk))


def _write_rig(root, t, faces, shapes, targets):
    """OBJ files: the neutral, the basis shapes (rig/) and the targets (data/, with the neutral)."""
    from pipeline.io.meshes import write_obj

    (root / "rig").mkdir()
    (root / "data").mkdir()
    write_obj(root / "data" / "neutral.obj", t, faces)
    for k, s in enumerate(shapes):
        write_obj(root / "rig" / f"shape_{k}.obj", s, faces)
    for k, s in enumerate(targets):
        write_obj(root / "data" / f"target_{k}.obj", s, faces)


def _rig_spec(root, basis='["rig/*.obj"]', exclude="[]"):
    path = root / "rig.toml"
    path.write_text(f"""
[experiment]
name = "rig"
task = "face"
output = "out"
[source]
path = "data"
split_fractions = [1.0, 0.0, 0.0]
[normalize]
convention = "unit_bbox"
shared = true
n_points = 4000
[template]
kind = "given"
path = "data/neutral.obj"
basis = {basis}
basis_exclude = {exclude}
[ddk]
steps = 90
interval = 30
solver = "arap"
eta = 0.05
lambda_p = 0.0
noise_std_start = 0.0
arap_weight_start = 100.0
arap_weight_end = 10.0
point_to_plane = 0.8
basis_iterations = 60
batch_size = 2
store_quantum_bits = 0
""")
    return path


def test_stages_store_the_basis_and_the_kernel_follows_it(tmp_path, monkeypatch):
    """template.zarr holds the basis in the template's frame; the trajectories' final frames
    follow the true motion along the sheet."""
    import zarr
    from rich.console import Console

    from pipeline.stages.deform import run_ddk
    from pipeline.stages.normalize import read_normalized, run_normalize
    from pipeline.stages.template import read_template, run_template

    t, faces = _grid(15)
    t = t * 10.0  # not the unit frame: the basis must be normalized with the template
    shapes = _sliding_bumps(t / 10.0) * 10.0
    truths = [t + 0.9 * (shapes[0] - t), t + 0.6 * (shapes[1] - t) + 0.3 * (shapes[0] - t)]
    _write_rig(tmp_path, t, faces, shapes, truths)
    monkeypatch.chdir(tmp_path)
    spec = load_spec(_rig_spec(tmp_path))
    quiet = Console(quiet=True)
    run_normalize(spec, console=quiet)
    run_template(spec, console=quiet, device="cpu")
    tmpl = read_template(spec)
    norm = read_normalized(spec)
    center, scale = np.asarray(norm["center"][0]), float(norm["scale"][0])
    assert tmpl.basis.shape == (2, len(t), 3) and tmpl.basis_names == ("shape_0.obj", "shape_1.obj")
    assert np.allclose(tmpl.basis, (shapes - center) / scale, atol=1e-5)
    run_ddk(spec, device="cpu", console=quiet)
    store = zarr.open_group(str(spec.trajectory_store), mode="r")
    names = [str(n) for n in store["shape_id"][:]]
    final = np.asarray(store["frames"][:, 0]) * scale + center  # (N, V, 3) in the data's frame
    for k, truth in enumerate(truths):
        row = [i for i, n in enumerate(names) if "target_" + str(k) in n][0]
        error = np.linalg.norm(final[row] - truth, axis=1).mean() / np.linalg.norm(truth - t, axis=1).mean()
        assert error < 0.2, (k, error, names)


def test_new_times_on_a_given_template_and_its_basis_cost_no_rebuild(tmp_path, monkeypatch):
    """A copied or re-mounted face dataset: the neutral, the basis and the sources get new times and
    keep their bytes. normalize and the template stage say up to date and keep their stores, a
    stage reading template.zarr accepts it; new bytes in one basis mesh are still refused."""
    import os

    import zarr
    from rich.console import Console

    from pipeline.io.meshes import write_obj
    from pipeline.stages.interim import StageError
    from pipeline.stages.normalize import run_normalize
    from pipeline.stages.template import read_template, run_template

    t, faces = _grid(10)
    shapes = _sliding_bumps(t)
    _write_rig(tmp_path, t, faces, shapes, [shapes[0]])
    monkeypatch.chdir(tmp_path)
    spec = load_spec(_rig_spec(tmp_path))
    quiet = Console(quiet=True)
    run_normalize(spec, console=quiet)
    run_template(spec, console=quiet, device="cpu")
    built = dict(zarr.open_group(str(spec.template_store), mode="r").attrs)
    # a rebuild writes the same bytes again: the arrays' files' times tell whether it ran
    written = {p: p.stat().st_mtime_ns for p in (spec.template_store / "basis").rglob("*") if p.is_file()}

    def touch_all():
        for f in [*(tmp_path / "data").iterdir(), *(tmp_path / "rig").iterdir()]:
            os.utime(f, ns=(f.stat().st_atime_ns, f.stat().st_mtime_ns + 10**11))

    touch_all()
    read_template(spec)  # a stage run alone accepts it, and records the new times
    attrs = dict(zarr.open_group(str(spec.template_store), mode="r").attrs)
    assert attrs["files_sha256"] != built["files_sha256"] and attrs["content_sha256"] == built["content_sha256"]
    touch_all()
    said = Console(record=True, width=200)
    assert run_normalize(spec, console=said).up_to_date
    run_template(spec, console=said, device="cpu")
    text = said.export_text()
    assert text.count("times changed, not their bytes") == 2 and "rebuilding" not in text, text
    assert {p: p.stat().st_mtime_ns for p in written} == written
    # new bytes in one basis mesh: refused by a reader, rebuilt by the stage
    write_obj(tmp_path / "rig" / "shape_1.obj", shapes[1] * 1.01, faces)
    with pytest.raises(StageError, match=r"basis file changed since it was built"):
        read_template(spec)
    rebuilt = Console(record=True, width=200)
    run_template(spec, console=rebuilt, device="cpu")
    assert "up to date" not in rebuilt.export_text()
    read_template(spec)


def test_template_stage_names_a_basis_mesh_of_another_topology(tmp_path, monkeypatch):
    from rich.console import Console

    from pipeline.stages.interim import StageError
    from pipeline.stages.normalize import run_normalize
    from pipeline.stages.template import run_template
    from pipeline.io.meshes import write_obj

    t, faces = _grid(10)
    shapes = _sliding_bumps(t)
    _write_rig(tmp_path, t, faces, shapes, [shapes[0]])
    other, other_faces = _grid(9)
    write_obj(tmp_path / "rig" / "shape_9.obj", other, other_faces)
    monkeypatch.chdir(tmp_path)
    quiet = Console(quiet=True)
    spec = load_spec(_rig_spec(tmp_path))
    run_normalize(spec, console=quiet)
    with pytest.raises(StageError, match=r"shape_9\.obj.*100 vertices.*basis_exclude"):
        run_template(spec, console=quiet, device="cpu")
    spec = load_spec(_rig_spec(tmp_path, exclude='["shape_9*"]'))  # left out: the stage runs
    run_template(spec, console=quiet, device="cpu")
    spec = load_spec(_rig_spec(tmp_path, basis='["nothing/*.obj"]'))
    with pytest.raises(StageError, match=r"'nothing/\*\.obj' matches no file"):
        run_template(spec, console=quiet, device="cpu")


def test_the_shipped_face_spec_s_basis_is_the_rig_s_55_blendshapes():
    """face_ict.toml's patterns, read against the shared faces: every blendshape, no combination,
    not the neutral (the template's own file)."""

    from conftest import shared_path
    from data_specs import SPECS_DIR
    from pipeline.stages.template import basis_files

    faces = shared_path("faces", "neutral.obj").parent
    spec = load_spec(SPECS_DIR / "face_ict.toml")
    pattern = spec.template.basis[0].replace("../shared/data/faces", str(faces))
    spec = dataclasses.replace(spec, template=dataclasses.replace(
        spec.template, path=str(faces / "neutral.obj"), basis=(pattern,)))
    names = [p.name for p in basis_files(spec)]
    assert len(names) == 55 and "jawOpen.obj" in names and "eyeBlink_L.obj" in names
    assert not any(n.startswith("combo_") or n == "neutral.obj" for n in names)


def test_a_fit_far_above_the_sampling_floor_is_not_used():
    """The target is a basis shape plus a dent the basis cannot express: the fit gets nearer the
    samples than the template (its bump is right) but stays far above the sampling floor, so the
    kernel runs as without a basis; within [template] basis_max_chamfer_to_floor it is used."""

    t, faces = _grid()
    shapes = _sliding_bumps(t)
    target = t + 0.9 * (shapes[0] - t)
    target[:, 2] -= 0.02 * np.sin(np.pi * t[:, 0]) * np.sin(np.pi * t[:, 1])  # fit: 1.34x the floor
    points, normals = (torch.tensor(a, dtype=torch.float32)[None] for a in _samples(target, faces))
    kernel = _face_kernel(t, faces, shapes, steps=30)
    fit_only = kernel.prepare(points, normals)
    assert fit_only.basis_used == [False] and torch.equal(fit_only.basis_weights, torch.zeros(1, 2))
    with_basis = kernel.run(points, normals, seeds=[0])
    plain = _face_kernel(t, faces, None, steps=30).run(points, normals, seeds=[0])
    assert torch.equal(with_basis.frames, plain.frames)
    loose = DeformationKernel(dataclasses.replace(kernel.config, basis_max_chamfer_to_floor=1e6), kernel.template,
                              kernel.topology, basis=torch.tensor(shapes, dtype=torch.float32))
    assert loose.prepare(points, normals).basis_used == [True]


def _folded_sheet_rig():
    """The sheet and a one-shape basis that folds its half u > 0.5 back under the other half, with
    a bump along one line of the flap that pokes up through the half above (lips pressed past
    each other)."""
    t, faces = _grid()
    folded = t.copy()
    d = np.maximum(t[:, 0] - 0.5, 0.0)
    flap = t[:, 0] > 0.5
    folded[flap, 0] = 0.5 - d[flap] * np.cos(0.1)
    folded[flap, 2] = -d[flap] * np.sin(0.1) + 0.06 * np.exp(-(((d[flap] - 0.25) / 0.04) ** 2))
    return t, faces, folded[None]


@pytest.mark.parametrize("passes", [0, 30])
def test_a_self_intersecting_fit_is_untangled_before_it_becomes_the_reference(passes):
    """basis_untangle_passes: the fit of a target that crosses itself is smoothed until nothing
    crosses (a local repair: the hinge and the free ends, away from the two crossing strips at
    u = 0.25 and 0.75, keep their fitted place); 0 keeps the fit as it is."""
    from pipeline.geometry.untangle import self_intersection_mask

    t, faces, basis = _folded_sheet_rig()
    points, normals = (torch.tensor(a, dtype=torch.float32)[None] for a in _samples(basis[0], faces, n=8000))
    cfg = DDKConfig(steps=30, interval=10, eta=0.05, lambda_p=0.0, solver="arap", noise_std_start=0.0,
                    basis_iterations=30, basis_untangle_passes=passes)
    kernel = DeformationKernel(cfg, torch.tensor(t, dtype=torch.float32), topology_from_faces(faces, len(t)),
                               basis=torch.tensor(basis, dtype=torch.float32))
    targets = kernel.prepare(points, normals)
    assert targets.basis_used == [True] and float(targets.basis_weights[0, 0]) > 0.9
    reference = targets.reference[0].double().numpy()
    fit = t + float(targets.basis_weights[0, 0]) * (basis[0] - t)
    crossing = self_intersection_mask(reference, faces).sum()
    if passes == 0:
        assert np.allclose(reference, fit, atol=1e-6) and crossing > 0
    else:
        assert crossing == 0 and self_intersection_mask(fit, faces).sum() > 0
        moved = np.linalg.norm(reference - fit, axis=1) > 1e-6
        far = (np.abs(t[:, 0] - 0.25) > 0.15) & (np.abs(t[:, 0] - 0.75) > 0.15)
        assert moved.any() and not moved[far].any(), "a local repair"


def test_basis_untangle_passes_is_validated_and_named(tmp_path):
    with pytest.raises(SpecError, match=r"\[ddk\]\.basis_untangle_passes"):
        load_spec(_spec(tmp_path, 'kind = "given"\npath = "n.obj"\nbasis = ["b/*.obj"]',
                        'solver = "arap"\nlambda_p = 0.0\neta = 0.05\nbasis_untangle_passes = -1'))


def test_the_blend_toward_the_fit_by_hand():
    cfg = DDKConfig(steps=10, solver="arap", lambda_p=0.0, basis_ramp_fraction=0.5)
    assert [cfg.basis_blend(j) for j in (0, 1, 4, 9)] == pytest.approx([0.2, 0.4, 1.0, 1.0])
    assert DDKConfig(steps=10, solver="arap", lambda_p=0.0).basis_blend(0) == 1.0  # no ramp: the fit at once


@pytest.mark.parametrize("compiled", [None, False])
def test_a_ramp_spreads_the_motion_over_the_steps_and_ends_at_the_same_fit(compiled):
    """basis_ramp_fraction: the reference moves from the template to the fit along the rig's
    blend. Without it the kernel relaxes toward the fit at once (most of the motion in the first
    third of the steps); with a ramp over 80% of the steps it has done under half by then, and it
    ends as near the truth. Both the compiled (CPU) and the torch path."""
    t, faces = _grid()
    shapes = _sliding_bumps(t)
    truth = t + 0.8 * (shapes[0] - t) + 0.5 * (shapes[1] - t)
    points, normals = (torch.tensor(a, dtype=torch.float32)[None] for a in _samples(truth, faces))
    motion = np.linalg.norm(truth - t, axis=1).mean()
    done, error = {}, {}
    for ramp in (0.0, 0.8):
        frames = _face_kernel(t, faces, shapes, compiled, basis_ramp_fraction=ramp).run(points, normals, seeds=[0]).frames[0].double().numpy()[::-1]  # kernel order
        moved = np.linalg.norm(frames - t, axis=-1).mean(1)
        done[ramp] = moved[1] / moved[-1]  # after the first third of the steps
        error[ramp] = np.linalg.norm(frames[-1] - truth, axis=1).mean() / motion
    assert done[0.0] > 0.8 and done[0.8] < 0.55, done
    assert error[0.8] < 0.25 and abs(error[0.8] - error[0.0]) < 0.05, error


def test_basis_ramp_fraction_is_validated_and_named(tmp_path):
    with pytest.raises(SpecError, match=r"\[ddk\]\.basis_ramp_fraction"):
        load_spec(_spec(tmp_path, 'kind = "given"\npath = "n.obj"\nbasis = ["b/*.obj"]',
                        'solver = "arap"\nlambda_p = 0.0\neta = 0.05\nbasis_ramp_fraction = 1.5'))


def _fit_every_iteration(arap, deltas, points, normals, iterations, lower, upper, reverse_weight, normal_weight,
                         start=None):
    """fit_basis' loop run to the end, without its skip of repeated weights (the oracle)."""
    from scipy.spatial import cKDTree

    from pipeline.geometry import rig_fit as R

    t = arap.template
    by_vertex = deltas.reshape(len(t), 3, -1)
    queries = np.concatenate([points, normal_weight * normals], 1)
    tree = cKDTree(queries)
    weights = np.zeros(deltas.shape[1]) if start is None else np.asarray(start, np.float64)
    x = t + (deltas @ weights).reshape(-1, 3)
    early = int(round(R.EARLY_FRACTION * iterations))
    for i in range(iterations):
        xq = np.concatenate([x, normal_weight * arap.vertex_normals(x)], 1)
        idx_xy = tree.query(xq)[1]
        idx_yx = cKDTree(xq).query(queries)[1]
        rw = R.EARLY_REVERSE_WEIGHT if i < early else reverse_weight
        gram, rhs = R._match_equations(t, by_vertex, points, normals, idx_xy, idx_yx, R.FIT_POINT_TO_PLANE, rw)
        weights = R.bounded_least_squares(gram, rhs, lower, upper)
        x = t + (deltas @ weights).reshape(-1, 3)
    return weights


@pytest.mark.parametrize("case", ["bumps", "folded"])
def test_the_fit_skips_repeated_iterations_with_the_same_result(case, monkeypatch):
    """Within a phase an iteration depends only on the weights, so fit_basis stops a phase once
    they repeat (a fixed point, or two sets alternating): the weights equal those of every
    iteration run, with fewer iterations."""
    from pipeline.geometry import rig_fit as R

    if case == "bumps":
        t, faces = _grid()
        shapes = _sliding_bumps(t)
        truth = t + 0.7 * (shapes[0] - t) + 0.4 * (shapes[1] - t)
    else:
        t, faces, shapes = _folded_sheet_rig()
        truth = shapes[0]
    points, normals = _samples(truth, faces)
    arap = CompiledArap(topology_from_faces(faces, len(t)), t)
    deltas = basis_deltas(t, shapes)
    calls = []
    real = R._match_equations
    monkeypatch.setattr(R, "_match_equations", lambda *a: calls.append(1) or real(*a))
    for start in (None, np.full(len(shapes), 0.5)):
        calls.clear()
        fit = fit_basis(arap, deltas, points, normals, iterations=40, lower=0.0, upper=1.0, reverse_weight=0.1,
                        normal_weight=0.005, start=start)
        assert len(calls) < 40, "repeated weights end a phase early"
        every = _fit_every_iteration(arap, deltas, points, normals, 40, 0.0, 1.0, 0.1, 0.005, start)
        assert np.array_equal(fit.weights, every), (fit.weights, every)


def test_an_edited_basis_or_template_file_rebuilds_the_template_store(tmp_path, monkeypatch):
    """template.zarr records a fingerprint (path, size, mtime) of the given template's file and
    the basis files: after an edit the ddk stage's read is refused with the fix, and the template
    stage rebuilds instead of calling the store up to date."""
    from rich.console import Console

    from pipeline.io.meshes import write_obj
    from pipeline.stages.interim import StageError
    from pipeline.stages.normalize import run_normalize
    from pipeline.stages.template import read_template, run_template

    t, faces = _grid(10)
    shapes = _sliding_bumps(t)
    _write_rig(tmp_path, t, faces, shapes, [shapes[0]])
    monkeypatch.chdir(tmp_path)
    quiet = Console(record=True, width=200)
    spec = load_spec(_rig_spec(tmp_path))
    run_normalize(spec, console=Console(quiet=True))
    run_template(spec, console=quiet, device="cpu")
    before = read_template(spec).basis.copy()
    run_template(spec, console=quiet, device="cpu")
    assert "up to date" in quiet.export_text()
    write_obj(tmp_path / "rig" / "shape_1.obj", t + 2.0 * (shapes[1] - t), faces)  # the user edits a blendshape
    with pytest.raises(StageError, match=r"basis file changed.*rerun `ddm-pipeline template"):
        read_template(spec)
    quiet = Console(record=True, width=200)
    run_template(spec, console=quiet, device="cpu")
    assert "up to date" not in quiet.export_text()
    after = read_template(spec).basis
    assert np.array_equal(after[0], before[0]) and not np.allclose(after[1], before[1])
    (tmp_path / "data" / "neutral.obj").write_text((tmp_path / "data" / "neutral.obj").read_text() + "\n# edited\n")
    with pytest.raises(StageError, match="changed since"):
        read_template(spec)


def test_untangling_the_fit_keeps_the_rolled_lips_of_a_shared_combination():
    """basis_untangle_keep_orientation, on the shared combo_023 (a combination of the ICT rig's
    blendshapes, not one of them): the rig rolls its lips fully over (46 faces against the
    neutral). The plain untangling passes unroll them: 29 faces of the fit end turned against the
    true mesh, 5 with the orientation kept (measured 2026-12-24; 28 and 7 on the samples of the
    40 combinations' store), and the kept fit crosses itself no more than the true mesh does (82
    faces against 252)."""
    from conftest import shared_path
    from data_specs import SPECS_DIR
    from pipeline.geometry.normalize import normalize_vertices
    from pipeline.geometry.surface import sample_surface
    from pipeline.geometry.untangle import self_intersection_mask
    from pipeline.io.meshes import load_mesh
    from pipeline.quality import flipped_fraction

    folder = shared_path("faces", "neutral.obj").parent
    neutral, faces = load_mesh(folder / "neutral.obj")
    template, center, scale = normalize_vertices(neutral, "unit_bbox")
    truth = (load_mesh(folder / "combo_023.obj")[0] - center) / scale
    names = sorted(p for p in folder.glob("*.obj") if p.stem != "neutral" and not p.stem.startswith("combo_"))
    basis = np.stack([(load_mesh(p)[0] - center) / scale for p in names])
    assert len(basis) == 55
    points, normals = sample_surface(truth, faces, 10000, seed=3)
    order = np.random.default_rng(0).permutation(len(points))  # unordered samples
    points, normals = (torch.tensor(a[order], dtype=torch.float32)[None] for a in (points, normals))
    spec = load_spec(SPECS_DIR / "face_ict.toml")
    assert spec.ddk.basis_untangle_keep_orientation, "the shipped face spec keeps the orientation"

    def against_truth(keep: bool) -> tuple[int, int]:
        cfg = DDKConfig.from_section(dataclasses.replace(spec.ddk, basis_untangle_keep_orientation=keep))
        kernel = DeformationKernel(cfg, torch.tensor(template, dtype=torch.float32),
                                   topology_from_faces(faces, len(template)), basis=torch.tensor(basis))
        reference = kernel.prepare(points, normals).reference[0].double().numpy()
        turned = round(flipped_fraction(reference, faces, truth) * len(faces))
        return turned, int(self_intersection_mask(reference, faces).sum())

    plain, kept = against_truth(False), against_truth(True)
    truth_crossing = int(self_intersection_mask(truth, faces).sum())
    assert plain[0] >= 20 and kept[0] <= 10, (plain, kept)
    assert kept[1] <= truth_crossing and plain[1] <= truth_crossing, (plain, kept, truth_crossing)


def test_basis_untangle_keep_orientation_must_be_a_bool_and_is_named(tmp_path):
    with pytest.raises(SpecError, match=r"\[ddk\]\.basis_untangle_keep_orientation"):
        load_spec(_spec(tmp_path, 'kind = "given"\npath = "n.obj"\nbasis = ["b/*.obj"]',
                        'solver = "arap"\nlambda_p = 0.0\neta = 0.05\nbasis_untangle_keep_orientation = 1'))
