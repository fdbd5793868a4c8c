"""Mesh quality measures against hand-checked cases."""

import numpy as np
import pytest

from pipeline.geometry.template import sphere_mesh
from pipeline.quality import flipped_fraction, mesh_quality, triangle_quality


def test_equilateral_triangle_quality():
    v = np.array([[0, 0, 0], [1, 0, 0], [0.5, np.sqrt(3) / 2, 0]])
    q = triangle_quality(v, np.array([[0, 1, 2]]))
    assert q["min_angle_min"] == pytest.approx(60.0)
    assert q["aspect_max"] == pytest.approx(1.0)
    # a right isosceles triangle: min angle 45, R = sqrt(2)/2, r = (2 - sqrt(2))/2
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]])
    q = triangle_quality(v, np.array([[0, 1, 2]]))
    assert q["min_angle_min"] == pytest.approx(45.0)
    assert q["aspect_max"] == pytest.approx((np.sqrt(2) / 2) / (2 - np.sqrt(2)))


def test_flips_and_self_intersections_are_counted():
    v, f = sphere_mesh(300)
    assert flipped_fraction(v, f, v) == 0.0
    plane = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]])
    tris = np.array([[0, 1, 2], [1, 3, 2]])
    assert flipped_fraction(plane * np.array([-1, 1, 1]), tris, plane) == 1.0  # mirrored: both faces flip
    clean = mesh_quality(v, f, v, target_points=v, target_normals=v)
    assert clean["self_intersecting_faces"] == 0 and clean["watertight"] and clean["euler_unchanged"]
    assert clean["chamfer"] == pytest.approx(0.0, abs=1e-12) and clean["normal_consistency"] > 0.95
    folded = v.copy()
    folded[v[:, 2] > 0.3, 2] = 0.3 - (v[v[:, 2] > 0.3, 2] - 0.3) * 3  # push the cap through the sphere
    assert mesh_quality(folded, f, v)["self_intersecting_faces"] > 0


def test_vertex_error_against_true_topology():
    v, f = sphere_mesh(100)
    true = v * 1.1
    q = mesh_quality(v, f, v, true_vertices=true, region=np.arange(10))
    assert q["vertex_error_mean"] == pytest.approx(0.1)
    assert q["error_to_displacement"] == pytest.approx(1.0)
    assert q["region_error_mean"] == pytest.approx(0.1)
