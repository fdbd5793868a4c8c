"""The DDK's compiled CPU path: exact grid and Verlet-list neighbours, the fused terms, and the
kernel that uses them against the torch terms (the GPU path)."""

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial import cKDTree

from pipeline.geometry import energies as E
from pipeline.geometry.ddk import DDKConfig, DeformationKernel
from pipeline.geometry.fused_cpu import FusedTerms, csr_neighbours
from pipeline.geometry.grid_nn import UniformGrid, median_spacing
from pipeline.geometry.template import sphere_mesh
from pipeline.geometry.topology import topology_from_faces
from pipeline.geometry.verlet import FAST_STEPS, ForwardLists, MovingLists, RowLists

MESH = dict(lambda_c=1.0, lambda_e=0.8, lambda_n=0.01, lambda_l=0.15, lambda_p=0.01, laplacian_reference="template")


def kd_knn(ref, queries, k, skip_self=False):
    d, i = cKDTree(ref).query(queries, k=k + skip_self)
    d, i = d.reshape(len(queries), -1), i.reshape(len(queries), -1)
    return (d[:, 1:] ** 2, i[:, 1:]) if skip_self else (d**2, i)


@pytest.fixture
def clouds():
    rng = np.random.default_rng(0)
    surface = rng.normal(size=(3000, 3))
    surface /= np.linalg.norm(surface, axis=1, keepdims=True)
    near = surface[:800] * 1.02 + rng.normal(0, 0.01, (800, 3))
    far = rng.normal(size=(200, 3)) * 3.0  # many of them far outside every grid ring
    return surface, np.concatenate([near, far])


def test_grid_hand_values():
    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 2, 0], [0, 0, 3.0]])
    grid = UniformGrid(pts, 0.5)
    idx, d2, _ = grid.query(np.array([[0.9, 0.1, 0.0], [0.0, 0.0, 10.0]]), 2)
    assert idx.tolist() == [[1, 0], [3, 0]]
    np.testing.assert_allclose(d2, [[0.02, 0.82], [49.0, 100.0]])
    own, own_d2, _ = grid.query(pts, 1, skip_self=True)
    assert own[:, 0].tolist() == [1, 0, 0, 0] and own_d2[:, 0].tolist() == [1.0, 1.0, 4.0, 9.0]
    off, cand = grid.within(np.array([[0, 0, 0.0]]), np.array([2.0]))
    assert sorted(cand[off[0]:off[1]].tolist()) == [0, 1, 2]


@pytest.mark.parametrize("cell_factor", [0.5, 2.0, 8.0])
def test_grid_answers_are_the_kdtree_answers(clouds, cell_factor):
    surface, queries = clouds
    grid = UniformGrid(surface, cell_factor * median_spacing(surface))
    for k in (1, 9):
        idx, d2, kd_rows = grid.query(queries, k)
        ref_d2, ref_idx = kd_knn(surface, queries, k)
        np.testing.assert_allclose(d2, ref_d2, rtol=1e-12, atol=1e-15)
        assert (idx == ref_idx).mean() > 0.999  # exact ties aside
    assert kd_rows > 0  # the far queries went to the KD-tree fallback
    idx, d2, _ = grid.query(surface, 9, skip_self=True)
    ref_d2, ref_idx = kd_knn(surface, surface, 9, skip_self=True)
    np.testing.assert_allclose(d2, ref_d2, rtol=1e-12, atol=1e-15)
    sub = np.array([5, 17, 2999])
    idx_sub, _, _ = grid.query(surface[sub], 9, skip_self=True, self_ids=sub)
    np.testing.assert_array_equal(idx_sub, idx[sub])


def test_grid_ball_query_is_complete(clouds):
    surface, queries = clouds
    grid = UniformGrid(surface, 2 * median_spacing(surface))
    radii = np.random.default_rng(1).uniform(0.0, 0.3, len(queries))
    off, cand = grid.within(queries, radii)
    tree = cKDTree(surface)
    for q in range(0, len(queries), 37):
        assert sorted(cand[off[q]:off[q + 1]].tolist()) == sorted(tree.query_ball_point(queries[q], radii[q]))


def test_grid_ball_query_bands_order_each_row(clouds):
    """With bands, a row lists its points band by band (within bands[i, 0] first, ...) and
    band_end counts them; the entries are the same set. A small starting capacity makes the
    one-pass buffers grow."""
    from pipeline.geometry.grid_nn import _within

    surface, queries = clouds
    grid = UniformGrid(surface, 2 * median_spacing(surface))
    rng = np.random.default_rng(3)
    radii = rng.uniform(0.0, 0.3, len(queries))
    mult = np.array([0.3, 0.6, 0.9])
    bands = radii[:, None] * mult
    off, cand, band_end = grid.within(queries, radii, (np.zeros(len(queries)), mult, radii))
    plain_off, plain_cand = grid.within(queries, radii)
    np.testing.assert_array_equal(off, plain_off)
    small = _within(grid.sorted_points, grid.starts, grid.order, grid.origin, grid.cell, grid.dims, queries, radii,
                    np.zeros(len(queries)), mult, radii, 1)
    np.testing.assert_array_equal(small[0], off)
    np.testing.assert_array_equal(small[1], cand)
    for q in range(0, len(queries), 23):
        row = cand[off[q]:off[q + 1]]
        assert sorted(row.tolist()) == sorted(plain_cand[plain_off[q]:plain_off[q + 1]].tolist())
        dist = np.linalg.norm(surface[row] - queries[q], axis=1)
        band_of = np.searchsorted(bands[q], dist, side="left")  # the first band whose radius covers it
        assert (np.diff(band_of) >= 0).all()
        np.testing.assert_array_equal(band_end[q], [(dist <= b).sum() for b in bands[q]])


@pytest.mark.parametrize("k, skip_self", [(1, False), (9, True)])
def test_grid_query_lists_is_query_plus_ball_query(clouds, k, skip_self):
    """query_lists answers as query does and lists, in the same search, the points within the
    k-th distance plus add, banded as within bands them (self left out with skip_self); far
    queries (a KD-tree's) and near ones alike."""
    surface, queries = clouds
    if skip_self:
        queries = surface
    grid = UniformGrid(surface, 3 * median_spacing(surface))
    rng = np.random.default_rng(6)
    add = rng.uniform(0.0, 0.05, len(queries))
    mult, unit = np.array([0.5, 1.0, 2.0]), add / 2
    idx, d2, off, cand, band_end = grid.query_lists(queries, k, add, mult, unit, skip_self=skip_self)
    ref_idx, ref_d2, _ = grid.query(queries, k, skip_self=skip_self)
    np.testing.assert_array_equal(idx, ref_idx)
    np.testing.assert_allclose(d2, ref_d2, rtol=1e-12)
    r = np.sqrt(d2[:, -1])
    tree = cKDTree(surface)
    for q in range(0, len(queries), 17):
        want = set(tree.query_ball_point(queries[q], r[q] + add[q])) - ({q} if skip_self else set())
        row = cand[off[q]:off[q + 1]]
        assert set(row.tolist()) - ({q} if skip_self else set()) == want, q
        dist = np.linalg.norm(surface[row] - queries[q], axis=1)
        bands = r[q] + mult * unit[q]
        for b, radius in enumerate(bands):  # band b's entries come first and number band_end[q, b]
            assert (dist[:band_end[q, b]] <= radius * (1 + 1e-9)).all()
            assert (dist[band_end[q, b]:] > radius * (1 - 1e-9)).all()


def test_moving_lists_exact_when_neighbours_overtake_each_other():
    """Every vertex drifts its own way at up to the skin over a list's life, so the listed
    neighbours of a row are overtaken by farther listed ones: the scans' early stops (bands of
    build distances less the motion since) must still return the exact answers."""
    rng = np.random.default_rng(5)
    x = rng.uniform(-1, 1, (900, 3))
    y = rng.uniform(-1, 1, (700, 3))
    spacing = median_spacing(x)
    skin = 0.5 * spacing
    moving = MovingLists(y, 9, 3 * spacing, skin, skin)  # a fixed skin: the motion below spans it
    velocity = rng.normal(size=x.shape)
    velocity *= skin / 7 / np.linalg.norm(velocity, axis=1, keepdims=True)
    for step in range(40):
        moving.refresh(x, np.full(len(x), skin / 7))
        r_idx, r_d2 = moving.reverse(x)
        np.testing.assert_allclose(r_d2, kd_knn(x, y, 1)[0][:, 0], rtol=1e-12, atol=1e-15)
        k_idx, k_d2 = moving.knn(x)
        np.testing.assert_allclose(k_d2, kd_knn(x, x, 9, skip_self=True)[0], rtol=1e-12, atol=1e-15)
        x = x + velocity
    assert moving.resets < 10  # the lists lived several steps each


def test_reverse_lists_find_a_vertex_that_leaves_and_comes_back():
    """A vertex jumps away (an outlier), the reverse row it answered is rebuilt without it, and it
    jumps back: the row must find it again (an outlier stays one until the next reset)."""
    rng = np.random.default_rng(4)
    x = rng.uniform(-1, 1, (400, 3))
    spacing = median_spacing(x)
    y = x[:1] + np.array([[0.1 * spacing, 0, 0]])  # a target whose nearest vertex is vertex 0
    moving = MovingLists(y, 0, 3 * spacing, 0.01 * spacing, 0.01 * spacing)
    home = x[0].copy()
    for step, at in enumerate([home, home + 10 * spacing, home]):
        x[0] = at
        moving.refresh(x, np.zeros(len(x)))
        idx, d2 = moving.reverse(x)
        ref_d2, ref_idx = kd_knn(x, y, 1)
        assert idx[0] == ref_idx[0, 0], f"step {step}"
        np.testing.assert_allclose(d2, ref_d2[:, 0], rtol=1e-12)
    assert moving.resets == 1 and moving.rows_built >= 1  # the row was rebuilt while vertex 0 was away


def test_verlet_lists_stay_exact_along_a_random_motion(clouds):
    """Forward, reverse and self answers equal a fresh KD-tree search at every step while the
    cloud drifts, jitters and a few points jump (outliers), through list rebuilds and resets."""
    surface, _ = clouds
    rng = np.random.default_rng(2)
    x = surface[:1500] * 1.3
    targets = surface[1500:]
    spacing = median_spacing(targets)
    levels = [UniformGrid(targets, 3 * spacing * 4**lv) for lv in range(3)]
    forward = ForwardLists(levels, 0.05 * spacing, 2 * spacing)
    moving = MovingLists(targets, 9, 3 * median_spacing(x), 0.05 * spacing, 0.5 * spacing)
    previous = x.copy()
    for step in range(60):
        x = x + (x / np.linalg.norm(x, axis=1, keepdims=True)) * -0.005 + rng.normal(0, 1e-3, x.shape)
        if step % 7 == 3:
            jump = rng.choice(len(x), 5, replace=False)
            x[jump] += rng.normal(0, 0.05, (5, 3))
        speed = np.linalg.norm(x - previous, axis=1)
        previous = x.copy()
        idx, d2 = forward.query(x, speed)
        ref_d2, ref_idx = kd_knn(targets, x, 1)
        np.testing.assert_allclose(d2, ref_d2[:, 0], rtol=1e-12, atol=1e-15)
        moving.refresh(x, speed)
        r_idx, r_d2 = moving.reverse(x)
        ref_d2, _ = kd_knn(x, targets, 1)
        np.testing.assert_allclose(r_d2, ref_d2[:, 0], rtol=1e-12, atol=1e-15)
        k_idx, k_d2 = moving.knn(x)
        ref_d2, ref_idx = kd_knn(x, x, 9, skip_self=True)
        np.testing.assert_allclose(k_d2, ref_d2, rtol=1e-12, atol=1e-15)
        assert (k_idx != np.arange(len(x))[:, None]).all()
    # the lists were reused, not rebuilt every step
    assert forward.rows_built < 0.5 * 61 * len(x)
    assert moving.resets < 60


def test_row_lists_replace_rows_and_pack():
    """Rows replaced a few at a time (appended to the buffer) read back as the lists last given,
    through the packings that drop the old entries; a row replaced by an empty list reads empty."""
    rng = np.random.default_rng(7)
    n = 300
    model = [list(rng.integers(0, 1000, rng.integers(0, 12))) for _ in range(n)]
    offsets = np.concatenate([[0], np.cumsum([len(r) for r in model])])
    lists = RowLists(offsets, np.concatenate([np.asarray(r, np.int64) for r in model]))
    packed = 0
    for _ in range(400):
        rows = rng.choice(n, rng.integers(1, 20), replace=False)
        new = [list(rng.integers(0, 1000, rng.integers(0, 30))) for _ in rows]
        new_offsets = np.concatenate([[0], np.cumsum([len(r) for r in new])])
        before = len(lists.buf)
        lists.replace(rows, new_offsets, np.asarray(sum(new, []), np.int64))
        packed += lists.used < before and lists.used == lists.live
        for r, entries in zip(rows, new):
            model[r] = entries
    assert packed > 0  # the garbage was dropped at least once
    assert lists.live == sum(len(r) for r in model) and lists.used <= 2 * lists.live + 4096
    for i in range(n):
        assert lists.row(i).tolist() == model[i]


def test_forward_lists_exact_for_rows_faster_than_any_margin(clouds):
    """Points that first rush in from far away (each step longer than the widest margin lasts:
    no lists, the nearest searched every step) and then crawl (lists kept) get the exact nearest
    target at every step, and the slow steps reuse their lists."""
    surface, _ = clouds
    rng = np.random.default_rng(8)
    targets = surface[:2000]
    spacing = median_spacing(targets)
    levels = [UniformGrid(targets, 3 * spacing * 4**lv) for lv in range(3)]
    forward = ForwardLists(levels, 0.05 * spacing, 2 * spacing)
    directions = surface[2000:2600]
    x = 4.0 * directions
    previous = x.copy()
    built = []
    for step in range(50):
        # 10 steps of 0.2 (over 5 spacings) toward the sphere, then steps of 0.001
        radius = 4.0 - 0.2 * (step + 1) if step < 10 else 2.0 - 0.001 * (step - 9)
        x = radius * directions + rng.normal(0, 1e-4, directions.shape)
        speed = np.linalg.norm(x - previous, axis=1)
        previous = x.copy()
        if step < 10:
            assert (speed * FAST_STEPS > 2 * spacing).all()  # every row outruns the widest margin
        rows_before = forward.rows_built
        idx, d2 = forward.query(x, speed)
        built.append(forward.rows_built - rows_before)
        ref_d2, ref_idx = kd_knn(targets, x, 1)
        np.testing.assert_allclose(d2, ref_d2[:, 0], rtol=1e-12, atol=1e-15)
        assert (idx == ref_idx[:, 0]).mean() > 0.999  # up to exact ties
    assert min(built[1:10]) == len(x)  # the fast rows had no list to keep
    assert sum(built[20:]) < 0.2 * 30 * len(x)  # the slow ones kept theirs


@pytest.fixture
def mesh_case():
    v, f = sphere_mesh(600)
    topo = topology_from_faces(f, len(v))
    rng = np.random.default_rng(3)
    x = torch.tensor(v * 0.8 + rng.normal(0, 0.02, v.shape), dtype=torch.float32)[None]
    box = trimesh.creation.box(extents=(1.0, 0.7, 0.5))
    pts, face = trimesh.sample.sample_surface(box, 1500, seed=0)
    y = torch.tensor(pts, dtype=torch.float32)[None]
    normals = torch.tensor(box.face_normals[face], dtype=torch.float32)[None]
    return torch.tensor(v, dtype=torch.float32), topo, x, y, normals


def test_csr_neighbours_are_the_one_rings(mesh_case):
    _, topo, *_ = mesh_case
    off, nbr, deg = csr_neighbours(topo)
    pairs = topo.pairs.numpy()
    for p in (0, 7, 599):
        assert sorted(nbr[off[p]:off[p + 1]].tolist()) == sorted(pairs[pairs[:, 0] == p, 1].tolist())
    np.testing.assert_array_equal(deg, topo.degree.numpy())


def test_fused_gradient_equals_the_torch_terms(mesh_case):
    template, topo, x, y, normals = mesh_case
    _, idx_xy = cKDTree(y[0].numpy()).query(x[0].numpy())
    _, idx_yx = cKDTree(x[0].numpy()).query(y[0].numpy())
    _, knn = cKDTree(x[0].numpy()).query(x[0].numpy(), k=9)
    knn = knn[:, 1:]
    delta = E.laplacian_coordinates(template[None], topo)
    at = normals[0, idx_xy]
    torch_terms = {
        "chamfer": E.chamfer_grad(x, y, torch.from_numpy(idx_xy)[None], torch.from_numpy(idx_yx)[None]),
        "potential": E.potential_grad(x, torch.from_numpy(knn)[None]),
        "edge": E.edge_length_grad(x, topo),
        "laplacian": E.laplacian_grad(x, topo, delta),
        "normal": E.normal_consistency_grad(x, topo, at[None]),
    }
    fused = FusedTerms(topo, delta)
    xs, ys = x[0].double().numpy(), y[0].double().numpy()
    weights = dict(chamfer=(1, 0, 0, 0, 0), potential=(0, 1, 0, 0, 0), edge=(0, 0, 1, 0, 0), laplacian=(0, 0, 0, 1, 0),
                   normal=(0, 0, 0, 0, 1))
    for name, (lc, lp, le, ll, ln) in weights.items():
        g = fused.gradient(xs, ys, idx_xy, idx_yx, knn, at.double().numpy(), lc, lp, le, ll, ln, True)
        expected = torch_terms[name][0].double().numpy()
        assert np.abs(expected).max() > 0
        np.testing.assert_allclose(g, expected, rtol=1e-4, atol=1e-5 * np.abs(expected).max(), err_msg=name)
    np.testing.assert_allclose(fused.tangential(xs), E.tangential_relaxation(x, topo)[0].double().numpy(), atol=1e-6)
    np.testing.assert_allclose(fused.tangential(xs, "area"), E.tangential_relaxation(x, topo, "area")[0].double().numpy(),
                               atol=1e-6)


def test_compiled_kernel_steps_like_the_torch_kernel(mesh_case):
    """Along one run of the compiled kernel, its gradient equals the torch kernel's at every state
    (same assignments), and both runs end at the same chamfer."""
    template, topo, _, y, normals = mesh_case
    cfg = DDKConfig(steps=120, interval=20, relaxation_steps=50.0, noise_std_start=1e-4, tangential_smoothing=0.2, **MESH)
    compiled, plain = DeformationKernel(cfg, template, topo), DeformationKernel(cfg, template, topo, compiled=False)
    assert compiled._fused is not None and plain._fused is None
    targets = compiled.prepare(y, normals)
    x, state, gens = template[None].clone(), {}, [torch.Generator().manual_seed(0)]
    for j in range(cfg.steps):
        g_fast, cd_fast = compiled.gradient(x, targets, True, state)
        g_ref, cd_ref = plain.gradient(x, targets, True)
        assert float((g_fast - g_ref).abs().max()) <= 1e-4 * float(g_ref.abs().max())
        torch.testing.assert_close(cd_fast, cd_ref, rtol=1e-5, atol=0)
        x = compiled.step(x, targets, j, gens, state)
    fast, ref = compiled.run(y, normals, [0]), plain.run(y, normals, [0])
    assert fast.frames.shape == ref.frames.shape
    assert abs(float(fast.final_chamfer[0] - ref.final_chamfer[0])) <= 0.05 * float(ref.final_chamfer[0])
    again = compiled.run(y, normals, [0])
    assert torch.equal(again.frames, fast.frames)  # deterministic


def test_compiled_kernel_on_point_clouds_matches_torch():
    rng = np.random.default_rng(4)
    template = torch.tensor(rng.normal(0, 0.2, (400, 3)), dtype=torch.float32)
    targets = torch.tensor(rng.normal(0, 0.3, (2, 500, 3)), dtype=torch.float32)
    cfg = DDKConfig(steps=60, interval=20, lambda_c=1.0, lambda_p=0.01, noise_std_start=1e-3)
    compiled, plain = DeformationKernel(cfg, template), DeformationKernel(cfg, template, compiled=False)
    prepared = compiled.prepare(targets)
    x, state, gens = template[None].expand(2, -1, -1).clone(), {}, [torch.Generator().manual_seed(s) for s in (0, 1)]
    for j in range(cfg.steps):
        g_fast, _ = compiled.gradient(x, prepared, False, state)
        g_ref, _ = plain.gradient(x, prepared, False)
        assert float((g_fast - g_ref).abs().max()) <= 1e-4 * float(g_ref.abs().max())
        x = compiled.step(x, prepared, j, gens, state)


def test_edges_off_the_target_are_slackened_on_both_paths(mesh_case):
    """lambda_e_off_target < 1: the gradient changes by lambda_e (f_e - 1) on the edges whose ends
    lie off the target (f_e from `slack_edge_factors`), not at all where every edge of a vertex
    lies on it; the compiled and the torch path agree."""
    template, topo, _, _, _ = mesh_case
    # the target: the upper half of the template's surface; x: the template, slightly moved
    pts, face = trimesh.sample.sample_surface(trimesh.Trimesh(template.numpy(), topo.faces.numpy(), process=False),
                                              4000, seed=1)
    upper = pts[:, 2] > 0
    y = torch.tensor(pts[upper], dtype=torch.float32)[None]
    normals = torch.nn.functional.normalize(y, dim=-1)
    x = template[None] + 0.005 * torch.randn(template[None].shape, generator=torch.Generator().manual_seed(2))
    base = DDKConfig(steps=10, interval=5, relaxation_steps=50.0, **MESH)
    slack = DDKConfig(steps=10, interval=5, relaxation_steps=50.0, lambda_e_off_target=0.25, **MESH)
    plain = DeformationKernel(base, template, topo, compiled=False)
    grads = {}
    for name, kernel in (("torch", DeformationKernel(slack, template, topo, compiled=False)),
                         ("compiled", DeformationKernel(slack, template, topo))):
        targets = kernel.prepare(y, normals)
        grads[name] = kernel.gradient(x, targets, True, {} if name == "compiled" else None)[0]
    targets = plain.prepare(y, normals)
    g_plain = plain.gradient(x, targets, True)[0]
    d = torch.from_numpy(cKDTree(y[0].double().numpy()).query(x[0].double().numpy())[0])[None]
    spacing = median_spacing(y[0].double().numpy())
    off = E.off_target_ramp(d, spacing)
    assert 0.1 < float((off > 0).double().mean()) < 0.9  # both kinds of vertex are there
    factors = E.slack_edge_factors(off, topo.to("cpu", torch.float64), 0.25)
    expected = g_plain.double() + MESH["lambda_e"] * E.edge_length_grad(
        x.double(), topo.to("cpu", torch.float64), factors - 1.0) / base.tau
    scale = float(g_plain.abs().max())
    for name, g in grads.items():
        assert float((g.double() - expected).abs().max()) <= 1e-4 * scale, name
    touched = torch.zeros(x.shape[1], dtype=torch.bool)
    for (i, j), f in zip(topo.edges.tolist(), factors[0].tolist()):
        if f < 1.0:
            touched[i] = touched[j] = True
    assert float((grads["torch"] - g_plain)[0, ~touched].abs().max()) <= 1e-6 * scale
    assert float((grads["torch"] - g_plain)[0, touched].abs().max()) > 1e-2 * scale


def test_nearest_in_final_target_is_the_kdtree_answer(clouds):
    """The final target's nearest samples that the density, unzip and transport steps ask for:
    from lists kept in the run's state, the KD-tree's answer at every step of a drifting cloud
    (and from the tree itself without that state)."""
    from pipeline.geometry.ddk import _nearest_in_final

    surface, _ = clouds
    rng = np.random.default_rng(9)
    tree = cKDTree(surface[:2000])
    x = surface[2000:2500] * 1.2
    state = {"final_nearest": {}}
    for step in range(30):
        x = x * 0.995 + rng.normal(0, 2e-3, x.shape)
        distance, index = _nearest_in_final(state, 0, tree, x)
        ref_distance, ref_index = tree.query(x)
        np.testing.assert_allclose(distance, ref_distance, rtol=1e-14, atol=0)
        assert (index == ref_index).all()
    lists = state["final_nearest"][0][0]
    assert lists.rows_built < 0.5 * 30 * len(x)  # the lists were kept, not rebuilt every step
    distance, index = _nearest_in_final(None, 0, tree, x)
    ref_distance, ref_index = tree.query(x)
    assert (index == ref_index).all() and np.array_equal(distance, ref_distance)
