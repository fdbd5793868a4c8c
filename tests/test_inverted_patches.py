"""bench.inverted_patches: inverted faces grouped into patches that share a vertex."""

import numpy as np

from bench.inverted_patches import inverted_patches
from pipeline.geometry.template import sphere_mesh
from pipeline.quality import face_normals


def test_a_turned_cap_and_a_lone_face_are_two_patches_largest_first():
    v, f = sphere_mesh(800)
    centres = v[f].mean(axis=1)
    normals = face_normals(v, f)  # the targets: the sphere's own face centres, normals outward
    assert not inverted_patches(v, f, centres, normals)
    turned = f.copy()
    cap = np.flatnonzero(centres[:, 2] > 0.95)  # the faces around the north pole
    lone = int(np.argmin(centres[:, 2]))  # one face at the south pole
    turned[cap] = turned[cap][:, ::-1]
    turned[lone] = turned[lone][::-1]
    patches = inverted_patches(v, turned, centres, normals)
    assert len(cap) > 5 and [len(p["faces"]) for p in patches] == [len(cap), 1]
    assert set(patches[0]["faces"]) == set(cap) and patches[1]["faces"].tolist() == [lone]
    assert patches[0]["centre"][2] > 0.95 and patches[0]["distance"] < 1e-9  # on the target


def test_off_target_mode_groups_the_lifted_cap():
    v, f = sphere_mesh(800)
    centres = v[f].mean(axis=1)
    targets = np.concatenate([centres, v])  # the sphere's own surface
    lifted = v.copy()
    lifted[v[:, 2] > 0.8] *= 1.3
    patches = inverted_patches(lifted, f, targets, np.zeros_like(targets), off_target=True)
    assert len(patches) == 1 and patches[0]["centre"][2] > 0.9
    inner = np.flatnonzero(np.all(v[f][:, :, 2] > 0.8, axis=1))  # faces with every corner lifted
    assert set(inner) <= set(patches[0]["faces"]) and patches[0]["area"] > 0
