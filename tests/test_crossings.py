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
    masks = [C._crossing_mask(x, faces, cell) for cell in (0.01, 0.05, 0.3, 3.0)]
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
