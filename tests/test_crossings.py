"""The compiled crossing-face test (pipeline.geometry.crossings): pairs worked by hand, and the
same faces as pymeshlab's selection (the one `quality` counts) on folded meshes."""

import numpy as np
import pytest
import trimesh

from pipeline.geometry import crossings as C
from pipeline.geometry.untangle import self_intersection_mask

# Two triangles in the plane z = 0 and z = +-1 around it, by the vertex indices of their faces.
FLAT = [[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.0, 2.0, 0.0]]


def _mask(vertices, faces):
    return C.crossing_faces(np.asarray(vertices, np.float64), np.asarray(faces))


def test_two_faces_with_no_common_vertex_cross_when_an_edge_pierces_the_other():
    # a vertical triangle whose bottom edge passes through the flat one's interior
    piercing = [[0.5, 0.5, -1.0], [0.5, 0.5, 1.0], [1.0, 0.2, 0.5]]
    assert _mask(FLAT + piercing, [[0, 1, 2], [3, 4, 5]]).tolist() == [True, True]
    # the same triangle lifted above the plane: no crossing
    above = [[p[0], p[1], p[2] + 2.5] for p in piercing]
    assert _mask(FLAT + above, [[0, 1, 2], [3, 4, 5]]).tolist() == [False, False]
    # beside the flat triangle (x + y > 2 everywhere on it): it crosses the plane, not the face
    beside = [[1.5, 1.5, -1.0], [1.5, 1.5, 1.0], [2.0, 1.2, 0.5]]
    assert _mask(FLAT + beside, [[0, 1, 2], [3, 4, 5]]).tolist() == [False, False]


def test_faces_sharing_a_vertex_cross_only_where_the_opposite_edge_pierces():
    # shares vertex 0; its opposite edge (vertices 3-4) runs through the flat face's interior
    folded = [[0.6, 0.6, -1.0], [0.6, 0.6, 1.0]]
    assert _mask(FLAT + folded, [[0, 1, 2], [0, 3, 4]]).tolist() == [True, True]
    # the other face rises from the shared vertex above the plane: they meet only at that vertex
    clear = [[0.6, 0.6, 0.5], [0.3, 0.9, 1.0]]
    assert _mask(FLAT + clear, [[0, 1, 2], [0, 3, 4]]).tolist() == [False, False]


def test_neighbours_across_an_edge_never_cross_and_a_face_listed_twice_always_does():
    # folded flat onto each other across edge 0-1 (coplanar, overlapping): neighbours, not a crossing
    assert _mask(FLAT + [[1.0, 1.0, 0.0]], [[0, 1, 2], [0, 1, 3]]).tolist() == [False, False]
    assert _mask(FLAT, [[0, 1, 2], [0, 1, 2]]).tolist() == [True, True]
    assert _mask(FLAT, [[0, 1, 2], [2, 0, 1]]).tolist() == [True, True]  # the same face, turned


def test_touching_coplanar_and_degenerate_faces_do_not_cross():
    # the same as pymeshlab's selection: touching is not crossing
    assert _mask(FLAT + [[0.0, 0.0, 0.0], [1.0, -1.0, 1.0], [1.0, -1.0, -1.0]], [[0, 1, 2], [3, 4, 5]]).tolist() == [False, False]
    assert _mask(FLAT + [[0.5, 0.5, 0.0], [1.0, 0.2, 1.0], [0.2, 1.0, 1.0]], [[0, 1, 2], [3, 4, 5]]).tolist() == [False, False]
    # coplanar and apart, sharing a vertex: an in-plane edge's determinant is rounding noise
    rotation = np.linalg.qr(np.random.default_rng(0).standard_normal((3, 3)))[0]
    planar = np.array(FLAT + [[-1.0, -0.5, 0.0], [-0.5, -1.0, 0.0]]) @ rotation.T + 0.3
    assert _mask(planar, [[0, 1, 2], [0, 3, 4]]).tolist() == [False, False]
    # a face repeating an index is not a copy of the face it shares two vertices with
    assert _mask(FLAT, [[0, 1, 2], [0, 0, 1]]).tolist() == [False, False]


def test_a_flat_grid_has_no_crossings_however_it_is_turned():
    xs, ys = np.meshgrid(np.linspace(0, 1, 30), np.linspace(0, 1, 30))
    grid = np.stack([xs.ravel(), ys.ravel(), np.zeros(900)], axis=1)
    quads = [(r * 30 + c, r * 30 + c + 1, r * 30 + c + 31, r * 30 + c + 30) for r in range(29) for c in range(29)]
    f = np.array([[a, b, c] for a, b, c, d in quads] + [[a, c, d] for a, b, c, d in quads])
    for seed in range(3):
        rotation = np.linalg.qr(np.random.default_rng(seed).standard_normal((3, 3)))[0]
        assert not C.crossing_faces(grid @ rotation.T, f).any()


def test_a_vertex_flown_far_off_keeps_the_answer():
    # its faces would cover thousands of grid cells: they are tested against every face instead
    m = trimesh.creation.icosphere(5)
    v, f = np.array(m.vertices), np.asarray(m.faces)
    v[0] *= -200.0  # through the sphere and far out of its far side
    lo, hi = v[f].min(axis=1), v[f].max(axis=1)
    origin, cell, dims = C._grid(lo, hi)
    first = np.clip(np.floor((lo - origin) / cell), 0, dims - 1)
    last = np.clip(np.floor((hi - origin) / cell), 0, dims - 1)
    assert ((last - first + 1).prod(axis=1) > C.MAX_CELLS_PER_FACE).sum() == (f == 0).any(axis=1).sum()
    ours, theirs = C.crossing_faces(v, f), self_intersection_mask(v, f)
    assert theirs.sum() > 0, "the long faces cross the sphere"
    assert np.array_equal(ours, theirs)


def _folded_sphere(seed: int, amplitude: float):
    """An icosphere (2562 vertices) with random bumps large enough to fold it in places."""
    m = trimesh.creation.icosphere(4)
    rng = np.random.default_rng(seed)
    v = np.asarray(m.vertices) * (1 + amplitude * rng.standard_normal((len(m.vertices), 1)))
    return v + 0.3 * amplitude * rng.standard_normal(v.shape), np.asarray(m.faces)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_same_faces_as_pymeshlab_on_folded_spheres(seed):
    v, f = _folded_sphere(seed, 0.06)
    ours, theirs = C.crossing_faces(v, f), self_intersection_mask(v, f)
    assert theirs.sum() > 20, "the bumps fold the sphere"
    assert np.array_equal(ours, theirs)


def test_the_answer_does_not_depend_on_the_grid():
    # each pair is tested once, in one cell of the grid; the cells' size must not change the answer
    v, f = _folded_sphere(0, 0.06)
    x, faces = np.ascontiguousarray(v, np.float64), np.ascontiguousarray(f, np.int64)
    lo, hi = x[faces].min(axis=1), x[faces].max(axis=1)
    masks = [C._crossing_mask(x, faces, lo, hi, *C._grid(lo, hi, cell)) for cell in (0.01, 0.05, 0.3, 3.0)]
    assert masks[0].sum() > 20
    for mask in masks[1:]:
        assert np.array_equal(mask, masks[0])


def test_a_clean_sphere_has_none_and_bad_input_is_refused_by_vertex():
    m = trimesh.creation.icosphere(4)
    assert not C.crossing_faces(m.vertices, m.faces).any()
    assert C.crossing_faces(m.vertices, np.zeros((0, 3), int)).shape == (0,)
    bad = np.array(m.vertices, dtype=np.float64)
    bad[7] = np.nan
    with pytest.raises(ValueError, match="vertex 7 is not finite"):
        C.crossing_faces(bad, m.faces)
    with pytest.raises(ValueError, match="face indices must lie in"):
        C.crossing_faces(m.vertices, np.asarray(m.faces) + 1)


@pytest.mark.parametrize("name", ["beast", "ogre", "nefertiti", "spot"])
def test_the_same_faces_as_pymeshlab_on_the_shared_meshes(name):
    # their own crossings: 88 (beast), 129 (ogre), 4 (nefertiti), none (spot)
    from conftest import shared_path

    m = trimesh.load(shared_path("meshes", f"{name}.obj"), process=False, force="mesh")
    v, f = np.asarray(m.vertices, np.float64), np.asarray(m.faces)
    ours, theirs = C.crossing_faces(v, f), self_intersection_mask(v, f)
    assert np.array_equal(ours, theirs)
    assert (ours.sum() > 0) == (name != "spot")
