"""The embedded synthetic dataset: determinism, valid closed topology, variety."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.spatial import cKDTree

from pipeline.geometry.normalize import normalize_vertices
from pipeline.io.meshes import mesh_topology
from pipeline.synthetic import (
    SYNTHETIC_FAMILIES,
    SyntheticShape,
    shape_sha256,
    synthetic_shapes,
    synthetic_source_key,
)

COUNT = 24


@pytest.fixture(scope="module", params=SYNTHETIC_FAMILIES)
def family(request) -> tuple[str, list[SyntheticShape]]:
    return request.param, synthetic_shapes(request.param, COUNT, seed=0)


def test_families_include_blobs():
    assert "blobs" in SYNTHETIC_FAMILIES


def test_same_seed_gives_identical_arrays(family):
    name, shapes = family
    again = synthetic_shapes(name, COUNT, seed=0)
    for a, b in zip(shapes, again):
        assert a.shape_id == b.shape_id
        assert np.array_equal(a.vertices, b.vertices)
        assert np.array_equal(a.faces, b.faces)
        assert a.params == b.params
        assert shape_sha256(a.vertices, a.faces) == shape_sha256(b.vertices, b.faces)


def test_prefix_property(family):
    name, shapes = family
    prefix = synthetic_shapes(name, 10, seed=0)
    assert [s.shape_id for s in prefix] == [s.shape_id for s in shapes[:10]]
    for a, b in zip(prefix, shapes):
        assert np.array_equal(a.vertices, b.vertices)


def test_other_seed_gives_other_shapes(family):
    name, shapes = family
    other = synthetic_shapes(name, 3, seed=1)
    for a, b in zip(shapes, other):
        assert not np.allclose(a.vertices, b.vertices)


def test_ids_dtypes_and_readonly(family):
    name, shapes = family
    assert [s.shape_id for s in shapes[:3]] == [f"{name}_0000", f"{name}_0001", f"{name}_0002"]
    for s in shapes:
        assert s.vertices.dtype == np.float64 and s.vertices.ndim == 2 and s.vertices.shape[1] == 3
        assert s.faces.dtype == np.int64 and s.faces.shape[1] == 3
        assert all(isinstance(v, float) for v in s.params.values())
        with pytest.raises(ValueError):
            s.vertices[0, 0] = 1.0


def test_every_mesh_is_closed_genus0_outward(family):
    _, shapes = family
    for s in shapes:
        topology = mesh_topology(s.vertices, s.faces)
        assert topology["is_watertight"], s.shape_id
        assert topology["is_edge_manifold"], s.shape_id
        assert topology["is_winding_consistent"], s.shape_id
        assert topology["euler_number"] == 2, s.shape_id
        assert topology["n_components"] == 1, s.shape_id
        assert topology["volume"] > 0, s.shape_id
        assert np.isfinite(s.vertices).all()
        tri = s.vertices[s.faces]
        areas = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        assert areas.min() > 1e-3 * areas.mean(), s.shape_id


def test_subdivisions_set_resolution():
    coarse = synthetic_shapes("blobs", 1, subdivisions=3)[0]
    fine = synthetic_shapes("blobs", 1, subdivisions=4)[0]
    assert (len(coarse.vertices), len(coarse.faces)) == (642, 1280)
    assert (len(fine.vertices), len(fine.faces)) == (2562, 5120)
    assert mesh_topology(fine.vertices, fine.faces)["euler_number"] == 2


def _chamfer(a: np.ndarray, b: np.ndarray) -> float:
    return float(cKDTree(b).query(a)[0].mean() + cKDTree(a).query(b)[0].mean())


def test_family_is_varied(family):
    _, shapes = family
    clouds = [normalize_vertices(s.vertices, "unit_bbox")[0] for s in shapes[:8]]
    distances = [_chamfer(a, b) for a, b in itertools.combinations(clouds, 2)]
    # unit-bbox shapes on a 642-vertex tessellation: the same shape would score ~0
    assert min(distances) > 0.02
    params = np.array([list(s.params.values()) for s in shapes])
    assert np.all(params.std(axis=0) > 0)


def test_families_differ_from_each_other():
    if len(SYNTHETIC_FAMILIES) < 2:
        pytest.skip("only one synthetic family")
    a, b = (synthetic_shapes(name, 1)[0] for name in SYNTHETIC_FAMILIES[:2])
    assert a.params.keys() != b.params.keys()


def test_unknown_family_lists_the_families():
    with pytest.raises(ValueError) as info:
        synthetic_shapes("teapots", 3)
    for name in SYNTHETIC_FAMILIES:
        assert name in str(info.value)
    with pytest.raises(ValueError):
        synthetic_source_key("teapots", 0, 0)


def test_bad_arguments():
    with pytest.raises(ValueError):
        synthetic_shapes("blobs", -1)
    with pytest.raises(ValueError):
        synthetic_shapes("blobs", 1, seed=-3)
    assert synthetic_shapes("blobs", 0) == []


def test_source_key_and_hash():
    assert synthetic_source_key("blobs", 0, 3) == "synthetic:blobs/seed0/0003"
    assert synthetic_source_key("blobs", 7, 12) == "synthetic:blobs/seed7/0012"
    a, b = synthetic_shapes("blobs", 2)
    ha = shape_sha256(a.vertices, a.faces)
    assert len(ha) == 64 and ha == shape_sha256(a.vertices.copy(), a.faces.astype(np.int32))
    assert ha != shape_sha256(b.vertices, b.faces)
