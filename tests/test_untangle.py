"""Self-intersections found and smoothed away (pipeline.geometry.untangle) and the kernel's
`untangle_every` schedule."""

import numpy as np
import pytest
import torch
import trimesh

from pipeline.geometry import untangle as U
from pipeline.geometry.ddk import DDKConfig, DeformationKernel
from pipeline.geometry.topology import topology_from_faces
from pipeline.io.meshes import self_intersecting_faces


def _pierced_sphere():
    """An icosphere (642 vertices) whose vertex 0 is pushed through the sphere and out of the far
    side: its fan of faces crosses the faces it pierces."""
    m = trimesh.creation.icosphere(3)
    v = np.asarray(m.vertices, dtype=np.float64).copy()
    v[0] = -1.3 * v[0]
    return v, np.asarray(m.faces)


def test_the_mask_finds_the_crossing_faces_and_none_on_a_clean_sphere():
    m = trimesh.creation.icosphere(3)
    assert not U.self_intersection_mask(m.vertices, m.faces).any()
    v, f = _pierced_sphere()
    mask = U.self_intersection_mask(v, f)
    fan = np.flatnonzero((f == 0).any(axis=1))
    assert mask[fan].any(), "the spike's own faces cross the far side"
    far = np.flatnonzero(mask & ~(f == 0).any(axis=1))
    assert far.size > 0 and np.all(v[f[far]].mean(axis=1) @ v[0] > 0), "and the pierced faces lie on the far side"
    assert self_intersecting_faces(v, f) == mask.sum()  # the count `quality` reports


def test_one_pass_moves_the_crossing_faces_and_their_ring_half_way_to_the_umbrella():
    v, f = _pierced_sphere()
    untangler = U.Untangler(topology_from_faces(f, len(v)))
    out, _ = untangler.untangle(v, passes=1)
    mask = U.self_intersection_mask(v, f)
    active = np.zeros(len(v), dtype=bool)
    active[f[mask].ravel()] = True
    ring = {int(b) for a, b in trimesh.Trimesh(v, f, process=False).edges if active[a]}
    active[list(ring)] = True
    neighbours = trimesh.Trimesh(v, f, process=False).vertex_neighbors
    for i in np.flatnonzero(active):  # by hand: x + 0.5 (mean of the neighbours - x)
        expected = v[i] + 0.5 * (v[neighbours[i]].mean(axis=0) - v[i])
        assert np.allclose(out[i], expected, atol=1e-12)
    assert np.array_equal(out[~active], v[~active]), "nothing else moves"
    assert np.array_equal(v[0], -1.3 * trimesh.creation.icosphere(3).vertices[0]), "the input is not changed"


def test_passes_stop_once_nothing_crosses_and_the_spike_is_pulled_back():
    v, f = _pierced_sphere()
    before = U.self_intersection_mask(v, f).sum()
    out, left = U.Untangler(topology_from_faces(f, len(v))).untangle(v, passes=U.FINAL_PASSES)
    assert before > 0 and left == 0 and not U.self_intersection_mask(out, f).any()
    assert np.linalg.norm(out[0]) < 1.0, "the spike is pulled back inside the sphere (the passes stop there)"
    far = np.linalg.norm(out - v, axis=1) > 0
    assert far.sum() < 0.2 * len(v), "a local repair"
    clean = trimesh.creation.icosphere(3).vertices
    same, left = U.Untangler(topology_from_faces(f, len(v))).untangle(clean, passes=5)
    assert left == 0 and np.array_equal(same, clean)


def test_the_kernel_untangles_every_n_steps_and_after_the_last(monkeypatch):
    calls = []
    original = U.Untangler.untangle

    def spy(self, x, passes, **kwargs):
        calls.append(passes)
        return original(self, x, passes, **kwargs)

    monkeypatch.setattr(U.Untangler, "untangle", spy)
    m = trimesh.creation.icosphere(2)
    template = torch.tensor(m.vertices, dtype=torch.float32)
    target = 0.8 * template[None]
    cfg = DDKConfig(steps=10, interval=5, lambda_e=0.8, untangle_every=3)
    DeformationKernel(cfg, template, topology_from_faces(m.faces, len(template))).run(target, None, seeds=[0])
    assert calls == [1, 1, 1, U.FINAL_PASSES]  # after steps 3, 6, 9 and the last (10)
    calls.clear()
    DeformationKernel(DDKConfig(steps=10, interval=5, lambda_e=0.8), template,
                      topology_from_faces(m.faces, len(template))).run(target, None, seeds=[0])
    assert calls == [], "off by default: the paper's kernel"
    kernel = DeformationKernel(cfg, template, topology_from_faces(m.faces, len(template)))
    diverged = template[None].clone()
    diverged[0, 5] = float("nan")
    assert torch.equal(kernel._untangle(diverged, 3).isnan(), diverged.isnan()), \
        "a diverged shape is left for the store writer to refuse (with its fix), not failed here"
    with pytest.raises(ValueError, match="untangle_every.* need a mesh template"):
        DeformationKernel(DDKConfig(untangle_every=3), template)


def test_the_spec_refuses_a_negative_period():
    from data_specs import DDKSection, SpecError

    with pytest.raises(SpecError, match=r"ddk\.untangle_every"):
        DDKSection(untangle_every=-1).check("ddk")


def test_two_legs_end_without_crossing_faces_and_no_worse_a_fit():
    """Sphere (1200 vertices) to two upright capsules under a block, the mesh column's weights:
    the paper's kernel ends with crossing faces between the legs (5, measured); every 10 steps
    untangled it ends with none, and its chamfer is no worse (9.1e-4 against 9.3e-4)."""
    from pipeline.geometry.template import sphere_mesh
    from pipeline.quality import mesh_quality

    legs = [trimesh.creation.capsule(height=1.0, radius=0.12) for _ in range(2)]
    legs[0].apply_translation([0.18, 0, 0])
    legs[1].apply_translation([-0.18, 0, 0])
    body = trimesh.creation.box(extents=(0.6, 0.3, 0.3))
    body.apply_translation([0, 0, 0.55])
    shape = trimesh.util.concatenate([*legs, body])
    points, face = trimesh.sample.sample_surface(shape, 5000, seed=0)
    target = torch.tensor(points, dtype=torch.float32)
    normals = torch.tensor(shape.face_normals[face], dtype=torch.float32)
    v, f = sphere_mesh(1200)
    template = torch.tensor(v, dtype=torch.float32)
    weights = dict(lambda_c=1.0, lambda_e=0.8, lambda_n=0.01, lambda_l=0.15, lambda_p=0.01, laplacian_reference="template")
    quality = {}
    for every in (0, 10):
        cfg = DDKConfig(steps=400, interval=10, untangle_every=every, **weights)
        result = DeformationKernel(cfg, template, topology_from_faces(f, len(v))).run(target[None], normals[None], seeds=[0])
        quality[every] = mesh_quality(result.frames[0, 0].double().numpy(), f, v, target.numpy(), normals.numpy())
    assert quality[0]["self_intersecting_faces"] > 0  # the failure it mends
    assert quality[10]["self_intersecting_faces"] == 0 and quality[10]["watertight"]
    assert quality[10]["chamfer"] <= 1.05 * quality[0]["chamfer"]


def test_the_neighbours_of_an_open_mesh_count_once_and_nan_is_refused():
    """At an open border an edge belongs to one face, inside to two: each neighbour must count
    once either way, or the umbrella would lean toward the interior."""
    m = trimesh.creation.icosphere(2)
    keep = m.triangles_center[:, 2] < 0.5  # a cap cut off: an open border
    faces = m.faces[keep]
    v = np.asarray(m.vertices)
    untangler = U.Untangler(topology_from_faces(faces, len(v)))
    open_mesh = trimesh.Trimesh(v, faces, process=False)
    for i, nbrs in enumerate(open_mesh.vertex_neighbors):
        row = untangler.adjacency.getrow(i)
        assert sorted(row.indices) == sorted(nbrs) and np.all(row.data == 1.0), i
        assert untangler.degree[i] == max(len(nbrs), 1)
    assert len(open_mesh.outline().entities) == 1, "the cut really left a border"
    bad = v.copy()
    bad[7] = np.nan
    with pytest.raises(ValueError, match="vertex 7 is not finite"):
        U.self_intersection_mask(bad, faces)
    with pytest.raises(ValueError, match="not finite"):
        untangler.untangle(bad, 1)
