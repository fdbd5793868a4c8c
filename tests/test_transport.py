"""Global vertex transport (pipeline.geometry.transport, [ddk] transport_every): the need by hand,
the moves' direction, size and plane, and the kernel with it on the ball with six spikes."""

import numpy as np
import pytest
import trimesh

from data_specs import SpecError
from data_specs.spec import DDKSection
from pipeline.geometry.surface import vertex_normals
from pipeline.geometry.transport import VertexTransport


def _tetrahedron():
    v = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    edges = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]])
    return v, f, edges


def _bunched_sphere():
    """A 2562-vertex icosphere with its vertices drawn toward the north pole (polar angle theta ->
    pi (theta / pi)^1.6): dense in the north, sparse in the south."""
    mesh = trimesh.creation.icosphere(4)
    v = mesh.vertices
    theta = np.pi * (np.arccos(np.clip(v[:, 2], -1, 1)) / np.pi) ** 1.6
    phi = np.arctan2(v[:, 1], v[:, 0])
    bunched = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], 1)
    return bunched, mesh.faces, mesh.edges_unique


def _area_spread(v, f):
    corners = v[f]
    area = np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
    return area.std() / area.mean()


def test_need_of_a_tetrahedron_by_hand():
    """Vertex 0 has three right triangles around it (area 3 x 0.5 / 3 = 0.5), the others two and the
    slanted face ((0.5 + 0.5 + sqrt(3) / 2) / 3 = 0.6220): mean 0.5915, so the needs are
    0.5 / 0.5915 - 1 = -0.1547 and 0.0516 (they sum to zero)."""
    v, f, edges = _tetrahedron()
    transport = VertexTransport(edges, f, 4)
    other = (1.0 + np.sqrt(3) / 2) / 3
    mean = (0.5 + 3 * other) / 4
    np.testing.assert_allclose(transport.need(v), [0.5 / mean - 1, *[other / mean - 1] * 3], atol=1e-12)
    # a held vertex asks for nothing, and the rest is centred again
    held = transport.need(v, held=np.array([0.0, 1.0, 0.0, 0.0]))
    raw = np.array([0.5 / mean - 1, 0.0, other / mean - 1, other / mean - 1])
    np.testing.assert_allclose(held, raw - raw.mean(), atol=1e-12)


def test_no_move_where_the_density_asked_for_is_met():
    """With the density asked for the inverse of each vertex's area, every need is 0 and so is every move."""
    v, f, edges = _bunched_sphere()
    transport = VertexTransport(edges, f, len(v))
    corners = v[f]
    doubled = np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
    area = np.bincount(f.ravel(), np.repeat(doubled / 6, 3), minlength=len(v))
    assert np.abs(transport.need(v, density=1.0 / area)).max() < 1e-12
    assert np.abs(transport.moves(v, 0.1, density=1.0 / area)).max() < 1e-12


def test_moves_go_toward_the_sparse_side_along_the_surface_and_within_the_cap():
    v, f, edges = _bunched_sphere()
    transport = VertexTransport(edges, f, len(v))
    moves = transport.moves(v, 0.1)
    assert moves[:, 2].mean() < 0  # south, where the vertices are sparse
    normals = vertex_normals(v, f)
    assert np.abs(np.einsum("ij,ij->i", moves, normals)).max() < 1e-12  # in the tangent plane
    i, j = edges[:, 0], edges[:, 1]
    length = np.linalg.norm(v[j] - v[i], axis=1)
    edge = (np.bincount(i, length, len(v)) + np.bincount(j, length, len(v))) / (
        np.bincount(i, minlength=len(v)) + np.bincount(j, minlength=len(v)))
    relative = np.linalg.norm(moves, axis=1) / edge
    assert relative.max() <= 0.1 + 1e-12
    assert np.quantile(relative, 0.99) == pytest.approx(0.1, rel=1e-3)  # the scale (far from the floor here)


def test_repeated_moves_even_out_the_areas():
    """60 moves, each put back onto the unit sphere: the faces' area spread (std / mean) falls from
    0.62 to under 0.35 (measured 0.29)."""
    v, f, edges = _bunched_sphere()
    transport = VertexTransport(edges, f, len(v))
    before = _area_spread(v, f)
    for _ in range(60):
        v = v + transport.moves(v, 0.1)
        v /= np.linalg.norm(v, axis=1, keepdims=True)
    assert before > 0.6 and _area_spread(v, f) < 0.35


def test_spec_checks_the_transport_fields():
    for field, value in (("transport_every", -1), ("transport_step", 0.0), ("transport_step", 1.5),
                         ("transport_until", 0.0), ("transport_until", 1.2)):
        with pytest.raises(SpecError, match=field):
            DDKSection(**{field: value}).check("ddk")
    DDKSection(transport_every=5, transport_step=0.3, transport_until=1.0).check("ddk")


def test_the_kernel_carries_vertices_into_the_spikes():
    """Sphere (642 vertices) to the ball with six spikes through 12 grown rows (test_inside_out): with
    the transport every step, at up to one edge length falling to none at the last step, more of
    the vertices reach the spikes (beyond radius 0.6 of the target's centre: 13.7% against 8.1%),
    the fit is closer (chamfer 1.18e-3 against 1.58e-3), and the mesh stays valid."""
    import torch

    from pipeline.geometry.ddk import DDKConfig, DeformationKernel
    from pipeline.geometry.inside_out import grown_levels
    from pipeline.geometry.template import sphere_mesh
    from pipeline.geometry.topology import topology_from_faces
    from pipeline.quality import mesh_quality
    from test_inside_out import _spiky_target
    from test_scale_space import MESH

    v, f = sphere_mesh(642)
    target_v, target_f, points, normals = _spiky_target()
    p, n = (a.astype(np.float32) for a in grown_levels(points, normals, target_v, target_f, 12, 4000, 0))
    template = torch.tensor(v, dtype=torch.float32)
    out = {}
    for every in (0, 1):
        cfg = DDKConfig(steps=600, interval=10, relaxation_steps=40, coarse_to_fine_levels=12,
                        transport_every=every, transport_step=1.0, transport_until=1.0, **MESH)
        out[every] = DeformationKernel(cfg, template, topology_from_faces(f, len(v))).run(
            torch.tensor(points, dtype=torch.float32)[None], torch.tensor(normals, dtype=torch.float32)[None], [0],
            levels=(torch.from_numpy(p)[None], torch.from_numpy(n)[None])).frames[0, 0].double().numpy()
    centre = target_v.mean(0)
    in_spikes = {k: (np.linalg.norm(x - centre, axis=1) > 0.6).mean() for k, x in out.items()}
    quality = {k: mesh_quality(x, f, v, points, normals) for k, x in out.items()}
    assert quality[1]["watertight"] and quality[1]["euler_unchanged"] and quality[1]["edge_manifold"]
    assert in_spikes[1] > 1.4 * in_spikes[0], in_spikes
    assert quality[1]["chamfer"] < 0.85 * quality[0]["chamfer"], (quality[0]["chamfer"], quality[1]["chamfer"])


def test_the_transport_schedule():
    """Every transport_every steps from step 50 (TRANSPORT_START) on, the step falling linearly from
    transport_step to 0 at transport_until of the steps; none when transport_every is 0."""
    from pipeline.geometry.ddk import TRANSPORT_START, DDKConfig

    cfg = DDKConfig(steps=1000, transport_every=5, transport_step=0.1, transport_until=0.6)
    assert TRANSPORT_START == 50
    assert cfg.transport_step_at(45) == 0.0 and cfg.transport_step_at(52) == 0.0
    assert cfg.transport_step_at(50) == pytest.approx(0.1 * (1 - 50 / 600))
    assert cfg.transport_step_at(595) == pytest.approx(0.1 * (1 - 595 / 600))
    assert cfg.transport_step_at(600) == 0.0
    assert DDKConfig(steps=1000).transport_step_at(50) == 0.0


def test_the_transport_needs_a_mesh_template():
    import torch

    from pipeline.geometry.ddk import DDKConfig, DeformationKernel

    with pytest.raises(ValueError, match="transport_every and unzip_step need a mesh template"):
        DeformationKernel(DDKConfig(transport_every=5), torch.zeros(10, 3))
