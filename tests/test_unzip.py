"""Webs unzipped toward the body (pipeline.geometry.unzip, [ddk] unzip_step): the inside told from
oriented samples, the direction along a limb, bridging edges across a gap, the moves' size and
plane, the schedule, the spec's checks and the kernel with it on."""

import dataclasses

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from data_specs import SpecError
from data_specs.spec import DDKSection
from pipeline.geometry.surface import vertex_normals
from pipeline.geometry.unzip import FAR_SPACINGS, SampledSolid, body_directions, bridging_edges, unzip_moves


def _ball_with_an_arm(n=4000, seed=0):
    """Samples and outward normals of a ball (radius 0.5 at the origin) with an arm along +x: a
    cylinder of radius 0.1 from x = 0.45 to 1.2 closed by a half-ball; the parts inside the other
    left out."""
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    ball = 0.5 * u
    ball = ball[~((ball[:, 0] > 0.45) & (np.hypot(ball[:, 1], ball[:, 2]) < 0.1))]
    t = rng.uniform(0.45, 1.2, n // 2)
    a = rng.uniform(0, 2 * np.pi, n // 2)
    ring = np.stack([np.zeros_like(a), np.cos(a), np.sin(a)], 1)
    arm = np.stack([t, 0.1 * ring[:, 1], 0.1 * ring[:, 2]], 1)
    keep = np.linalg.norm(arm, axis=1) > 0.5
    cap_u = rng.normal(size=(n // 8, 3))
    cap_u[:, 0] = np.abs(cap_u[:, 0])
    cap_u /= np.linalg.norm(cap_u, axis=1, keepdims=True)
    points = np.concatenate([ball, arm[keep], np.array([1.2, 0, 0]) + 0.1 * cap_u])
    normals = np.concatenate([ball / 0.5, ring[keep], cap_u])
    return points, normals


def test_the_inside_from_oriented_samples():
    points, normals = _ball_with_an_arm()
    solid = SampledSolid(points, normals)
    inside = solid.inside(np.array([[0.0, 0.0, 0.0], [0.3, 0.2, 0.0], [0.9, 0.0, 0.02], [1.25, 0.0, 0.0]]))
    outside = solid.inside(np.array([[0.0, 0.7, 0.0], [0.9, 0.2, 0.0], [1.35, 0.0, 0.0], [0.6, 0.3, 0.3]]))
    assert inside.all() and not outside.any()
    # the depth is the distance to the nearest sample, signed
    np.testing.assert_allclose(solid.depth(np.array([[0.0, 0.0, 0.0]])), [0.5], atol=0.01)
    np.testing.assert_allclose(solid.depth(np.array([[0.0, 0.8, 0.0]])), [-0.3], atol=0.01)


def test_the_direction_toward_the_body_runs_down_the_arm():
    """On the arm beyond the ball (x > 0.7) the direction points back along it (-x); everywhere it
    lies in the sample's tangent plane."""
    points, normals = _ball_with_an_arm()
    toward = body_directions(points, normals)
    np.testing.assert_allclose(np.linalg.norm(toward, axis=1), 1.0, atol=1e-9)
    on_arm = (points[:, 0] > 0.7) & (points[:, 0] < 1.1)
    assert np.median(toward[on_arm, 0]) < -0.95 and np.quantile(toward[on_arm, 0], 0.9) < -0.8
    np.testing.assert_allclose(np.einsum("ij,ij->i", toward, normals), 0.0, atol=1e-9)


def test_edges_that_bridge_a_gap():
    """Two plates facing each other across a gap of 0.2 (z = 0, normal +z; z = 0.2, normal -z),
    samples 0.01 apart: an edge from one plate to the other bridges (midpoint 0.1 in front, farther
    than FAR_SPACINGS spacings); an edge along one plate, or across a thin slab (normals facing
    away: the midpoint lies behind), does not."""
    g = np.stack(np.meshgrid(np.arange(-0.1, 0.1, 0.01), np.arange(-0.1, 0.1, 0.01), indexing="ij"), -1).reshape(-1, 2)
    low = np.c_[g, np.zeros(len(g))]
    high = np.c_[g, np.full(len(g), 0.2)]
    points = np.concatenate([low, high])
    normals = np.concatenate([np.tile([0.0, 0.0, 1.0], (len(g), 1)), np.tile([0.0, 0.0, -1.0], (len(g), 1))])
    tree = cKDTree(points)
    x = np.array([[0.0, 0.0, 0.01], [0.0, 0.0, 0.19], [0.05, 0.0, 0.01]])
    _, nearest = tree.query(x)
    edges = np.array([[0, 1], [0, 2]])
    assert bridging_edges(nearest, edges, points, normals, tree, 0.01).tolist() == [True, False]
    assert 0.1 > FAR_SPACINGS * 0.01
    # the same plates as a slab, normals outward: the midpoint is inside, no bridge
    assert not bridging_edges(nearest, edges, points, -normals, tree, 0.01).any()
    # a concave corner, wider than a right angle (a wall leaning back from x = 0.2, normal 20 degrees
    # up from -x): the midpoint of an edge across the corner lies in front and far, but the normals
    # are less than 90 degrees apart
    lean = np.tan(np.radians(20))
    wall = np.c_[0.2 + lean * (g[:, 0] + 0.1), g[:, 1], g[:, 0] + 0.1]
    corner = np.concatenate([low, wall])
    tilted = np.array([-1.0, 0.0, lean]) / np.hypot(1.0, lean)
    corner_n = np.concatenate([normals[: len(g)], np.tile(tilted, (len(g), 1))])
    corner_tree = cKDTree(corner)
    xc = np.array([[0.09, 0.0, 0.01], [0.2 + lean * 0.1, 0.0, 0.1]])
    _, near_c = corner_tree.query(xc)
    mid = corner[near_c].mean(0)
    gap, q = corner_tree.query(mid)
    assert gap > FAR_SPACINGS * 0.01 and (mid - corner[q]) @ corner_n[q] > 0
    assert not bridging_edges(near_c, np.array([[0, 1]]), corner, corner_n, corner_tree, 0.01).any()
    # plates 0.06 apart, a crease: the midpoint lies 0.03 in front, 3 spacings: it bridges only
    # where the gap asked for (unzip_gap) is narrower than that
    near = np.concatenate([low, np.c_[g, np.full(len(g), 0.06)]])
    near_tree = cKDTree(near)
    _, near_i = near_tree.query(np.array([[0.0, 0.0, 0.005], [0.0, 0.0, 0.055]]))
    crease = np.array([[0, 1]])
    assert bridging_edges(near_i, crease, near, normals, near_tree, 0.01, far=2.0).tolist() == [True]
    assert bridging_edges(near_i, crease, near, normals, near_tree, 0.01, far=4.0).tolist() == [False]
    assert bridging_edges(near_i, crease, near, normals, near_tree, 0.01).tolist() == [False]  # FAR_SPACINGS = 4


def test_unzip_moves_are_tangential_of_the_length_asked_and_only_at_bridging_ends():
    mesh = trimesh.creation.icosphere(2)
    x, faces = mesh.vertices, mesh.faces
    edges = mesh.edges_unique
    bridging = np.zeros(len(edges), bool)
    bridging[[0, 5]] = True
    ends = np.unique(edges[[0, 5]].ravel())
    toward = np.tile([0.3, -0.2, 0.9], (len(x), 1))
    moves = unzip_moves(x, faces, edges, bridging, toward, 0.02)
    moved = np.flatnonzero(np.linalg.norm(moves, axis=1) > 0)
    assert set(moved) == set(ends)
    np.testing.assert_allclose(np.linalg.norm(moves[ends], axis=1), 0.02, atol=1e-12)
    n = vertex_normals(x, faces)
    np.testing.assert_allclose(np.einsum("ij,ij->i", moves[ends], n[ends]), 0.0, atol=1e-12)
    # along the tangential part of the direction, not against it
    assert (np.einsum("ij,ij->i", moves[ends], toward[ends]) > 0).all()


def test_spec_checks_the_unzip_fields():
    for field, value in (("unzip_step", -0.1), ("unzip_step", 5.0), ("unzip_step", float("nan")),
                         ("unzip_until", 0.0), ("unzip_until", 1.5), ("unzip_gap", 0.0), ("unzip_gap", -1.0),
                         ("unzip_gap", float("inf")), ("unzip_gap", 60.0)):
        with pytest.raises(SpecError, match=field):
            DDKSection(**{field: value}).check("ddk")
    DDKSection(unzip_step=1.0, unzip_until=1.0, unzip_gap=2.5).check("ddk")
    assert DDKSection().unzip_gap == FAR_SPACINGS


def test_the_unzip_schedule():
    from pipeline.geometry.ddk import DDKConfig

    cfg = DDKConfig(steps=1000, unzip_step=0.5, unzip_until=0.6)
    assert cfg.unzip_step_at(0) == 0.5 and cfg.unzip_step_at(599) == 0.5 and cfg.unzip_step_at(600) == 0.0
    assert DDKConfig(steps=1000).unzip_step_at(0) == 0.0


def test_unzipping_needs_a_mesh_template_and_normals():
    import torch

    from pipeline.geometry.ddk import DDKConfig, DeformationKernel
    from pipeline.geometry.template import sphere_mesh
    from pipeline.geometry.topology import topology_from_faces

    with pytest.raises(ValueError, match="transport_every and unzip_step need a mesh template"):
        DeformationKernel(DDKConfig(unzip_step=1.0), torch.zeros(10, 3))
    v, f = sphere_mesh(162)
    kernel = DeformationKernel(DDKConfig(steps=2, interval=1, unzip_step=1.0, lambda_e=0.1),
                               torch.tensor(v, dtype=torch.float32), topology_from_faces(f, len(v)))
    with pytest.raises(ValueError, match="unzip_step > 0 needs target normals"):
        kernel.run(torch.zeros(1, 50, 3) + torch.randn(1, 50, 3), None, [0])


def test_the_kernel_step_slides_only_the_bridging_ends():
    """One kernel step with everything else off (eta 0) on a five-vertex closed mesh spanning the gap
    between two plates (z = 0 and z = 0.2, facing each other), the body's direction given as +y:
    the ends of the edges across the gap (0-2, 1-2, 1-3) move exactly unzip_step sample spacings
    along the tangential part of +y; vertex 4, an end of 2-4 and 3-4 whose vertex normal is +y
    itself, has no tangential direction and stays; edge 0-1 along the low plate does not bridge."""
    import torch

    from pipeline.geometry.ddk import DDKConfig, DeformationKernel
    from pipeline.geometry.topology import topology_from_faces

    g = np.stack(np.meshgrid(np.arange(-0.3, 0.3, 0.01), np.arange(-0.3, 0.3, 0.01), indexing="ij"), -1).reshape(-1, 2)
    points = np.concatenate([np.c_[g[:, 0], np.zeros(len(g)), g[:, 1]], np.c_[g[:, 0], np.full(len(g), 0.2), g[:, 1]]])
    points = points[:, [0, 2, 1]]  # plates z = 0 and z = 0.2; +y runs along both
    normals = np.concatenate([np.tile([0.0, 0.0, 1.0], (len(g), 1)), np.tile([0.0, 0.0, -1.0], (len(g), 1))])
    # two vertices on each plate, and vertex 4 on the low plate below them in y
    x = np.array([[0.0, 0.0, 0.0], [0.05, 0.0, 0.0], [0.0, 0.0, 0.2], [0.05, 0.0, 0.2], [0.02, -0.1, 0.0]])
    faces = np.array([[0, 1, 2], [1, 3, 2], [0, 4, 1], [0, 2, 4], [1, 4, 3], [2, 3, 4]])
    cfg = DDKConfig(steps=10, interval=1, eta=0.0, lambda_c=0.0, lambda_p=0.0, lambda_e=0.0, noise_std_start=0.0,
                    noise_std_end=0.0, unzip_step=0.5, unzip_until=1.0)
    kernel = DeformationKernel(cfg, torch.tensor(x), topology_from_faces(faces, len(x)))
    tree = cKDTree(points)
    toward = np.tile([0.0, 1.0, 0.0], (len(points), 1))
    state = {"unzip": [(points, normals, tree, 0.01, toward)]}
    targets = kernel.prepare(torch.tensor(points)[None], torch.tensor(normals)[None])
    after = kernel.step(torch.tensor(x)[None], targets, 0, [torch.Generator().manual_seed(0)], state)[0].numpy()
    moved = after - x
    for i in (0, 1, 2, 3):  # 0.5 x 0.01 along the tangent part of +y
        assert moved[i, 1] > 0 and abs(np.linalg.norm(moved[i]) - 0.005) < 1e-9, (i, moved[i])
    np.testing.assert_array_equal(moved[4], 0.0)
    # the gap is 0.2, its midpoint 10 spacings in front: with unzip_gap 12 nothing bridges
    wide = DeformationKernel(dataclasses.replace(cfg, unzip_gap=12.0), torch.tensor(x), topology_from_faces(faces, len(x)))
    still = wide.step(torch.tensor(x)[None], targets, 0, [torch.Generator().manual_seed(0)], state)[0].numpy()
    np.testing.assert_array_equal(still, x)


def test_web_vertices_are_the_bridging_ends_and_their_ring():
    from pipeline.geometry.unzip import web_vertices

    # a path 0-1-2-3-4-5: edge 2-3 bridges
    edges = np.array([[0, 1], [1, 2], [2, 3], [3, 4], [4, 5]])
    bridging = np.array([False, False, True, False, False])
    assert np.flatnonzero(web_vertices(bridging, edges, 6, rings=0)).tolist() == [2, 3]
    assert np.flatnonzero(web_vertices(bridging, edges, 6, rings=1)).tolist() == [1, 2, 3, 4]
    assert np.flatnonzero(web_vertices(bridging, edges, 6, rings=2)).tolist() == [0, 1, 2, 3, 4, 5]
    longer = np.array([[i, i + 1] for i in range(9)])  # 0-1-...-9, edge 4-5 bridges
    across = np.arange(9) == 4
    assert np.flatnonzero(web_vertices(across, longer, 10)).tolist() == [2, 3, 4, 5, 6, 7]  # WEB_RINGS = 2
    assert not web_vertices(np.zeros(5, bool), edges, 6).any()


def test_spec_checks_transport_hold_webs():
    with pytest.raises(SpecError, match="transport_hold_webs.*unzip_step > 0 and transport_every > 0"):
        DDKSection(transport_hold_webs=True, transport_every=5).check("ddk")
    with pytest.raises(SpecError, match="transport_hold_webs"):
        DDKSection(transport_hold_webs=True, unzip_step=1.0).check("ddk")
    DDKSection(transport_hold_webs=True, unzip_step=1.0, transport_every=5).check("ddk")


def test_held_webs_ask_the_transport_for_nothing():
    """The kernel's transport with transport_hold_webs: the moves are those of
    VertexTransport.moves with the web vertices held, and they differ from the moves without it.
    A sphere squeezed flat between two plates (z = +-0.1, facing each other: the gap between them
    bridged by every edge from the top half to the bottom half, at the rim)."""
    import torch

    from pipeline.geometry.ddk import DDKConfig, DeformationKernel
    from pipeline.geometry.topology import topology_from_faces
    from pipeline.geometry.unzip import web_vertices

    mesh = trimesh.creation.icosphere(3)
    x = mesh.vertices * np.array([1.0, 1.0, 0.1])
    x[:, 0] *= 1.0 + 0.5 * (x[:, 0] > 0)  # uneven areas: the transport has work to do
    faces = mesh.faces
    g = np.stack(np.meshgrid(np.arange(-1.6, 1.6, 0.02), np.arange(-1.1, 1.1, 0.02), indexing="ij"), -1).reshape(-1, 2)
    points = np.concatenate([np.c_[g, np.full(len(g), -0.1)], np.c_[g, np.full(len(g), 0.1)]])
    normals = np.concatenate([np.tile([0.0, 0.0, 1.0], (len(g), 1)), np.tile([0.0, 0.0, -1.0], (len(g), 1))])
    tree = cKDTree(points)
    state = {"unzip": [(points, normals, tree, 0.02, np.zeros_like(points))]}
    cfg = DDKConfig(steps=1000, transport_every=5, unzip_step=1.0, unzip_gap=2.0, transport_hold_webs=True)
    topo = topology_from_faces(faces, len(x))
    kernel = DeformationKernel(cfg, torch.tensor(x), topo)
    held = kernel._webs(x[None], state)[0]
    edges = topo.edges.numpy()
    _, nearest = tree.query(x)
    bridging = bridging_edges(nearest, edges, points, normals, tree, 0.02, 2.0)
    assert 0 < held.sum() < len(x)
    np.testing.assert_array_equal(held > 0, web_vertices(bridging, edges, len(x)))
    j = 60  # a transport step: every 5th from TRANSPORT_START = 50
    assert cfg.transport_step_at(j) > 0
    after = kernel._transported(torch.tensor(x)[None], state, j)[0].numpy()
    expected = x + kernel._transport.moves(x, cfg.transport_step_at(j), None, held)
    plain = x + kernel._transport.moves(x, cfg.transport_step_at(j))
    np.testing.assert_allclose(after, expected, atol=1e-12)
    assert np.abs(expected - plain).max() > 1e-6
