"""One camera convention for every picture: the shared `data_specs.camera` maths and both sides' drawing paths.

Convention (data_specs/camera.py): +y up; azimuth 0 looks from +z (screen-right +x); positive
azimuth moves the camera toward +x; positive elevation lifts it toward +y.  Expected values are
worked by hand from right = (cos a, 0, -sin a), up = (-sin e sin a, cos e, -sin e cos a),
towards = (cos e sin a, sin e, cos e cos a).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from matplotlib import colormaps
from matplotlib.colors import Normalize
from matplotlib.figure import Figure

import pipeline.render
import trainer.render
from data_specs.camera import Camera, camera_basis, shade_faces
from trainer.animation import DEFAULT_VIEW as TRAINER_DEFAULT_VIEW

UNIT = np.eye(3)  # the points (1,0,0), (0,1,0), (0,0,1)
H = math.sqrt(3.0) / 2.0  # cos 30
# view -> (screen (3, 2), depth (3,)) of UNIT, by hand
EXPECTED = {
    # elevation 30 from +z: x to the right, y up and foreshortened to cos 30, z toward the viewer,
    # seen from above so it lands below the centre (-sin 30)
    (30.0, 0.0): (np.array([[1.0, 0.0], [0.0, H], [0.0, -0.5]]), np.array([0.0, 0.5, H])),
    # level, from +x: x points at the viewer (projects to the centre), z goes to the left
    (0.0, 90.0): (np.array([[0.0, 0.0], [0.0, 1.0], [-1.0, 0.0]]), np.array([1.0, 0.0, 0.0])),
    # elevation 30 from +x: x at the viewer and below the centre, z to the left
    (30.0, 90.0): (np.array([[0.0, -0.5], [0.0, H], [-1.0, 0.0]]), np.array([H, 0.5, 0.0])),
}
VIEWS = list(EXPECTED)


@pytest.mark.parametrize("view", VIEWS)
def test_shared_camera_projects_unit_axes_as_worked_by_hand(view):
    screen, depth = Camera(np.zeros(3), 1.0, *view).project(UNIT)
    np.testing.assert_allclose(screen, EXPECTED[view][0], atol=1e-12)
    np.testing.assert_allclose(depth, EXPECTED[view][1], atol=1e-12)


@pytest.mark.parametrize("view", [(0.0, 0.0), (20.0, 30.0), (-35.0, 250.0), (90.0, 10.0)])
def test_basis_is_a_right_handed_orthonormal_frame(view):
    right, up, towards = camera_basis(*view)
    frame = np.stack([right, up, towards])
    np.testing.assert_allclose(frame @ frame.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(frame) == pytest.approx(1.0)  # no mirror image


def test_azimuth_zero_looks_from_plus_z_and_turns_toward_plus_x():
    np.testing.assert_allclose(camera_basis(0, 0)[2], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(camera_basis(0, 90)[2], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(camera_basis(90, 0)[2], [0, 1, 0], atol=1e-12)
    assert camera_basis(0, 10)[2][0] > 0  # a small positive azimuth moves the camera toward +x


def test_both_sides_use_the_one_camera():
    assert trainer.render.Camera is Camera and pipeline.render.Camera is Camera


# The octahedron's six vertices: bounding-box centre 0 and radius 1, so the pipeline's own
# framing (bbox centre) leaves the hand values unshifted.
OCTAHEDRON = np.concatenate([UNIT, -UNIT])


def _expected_octahedron(view):
    screen, depth = EXPECTED[view]
    return np.concatenate([screen, -screen]), np.concatenate([depth, -depth])


def _sorted_rows(a):
    a = np.round(np.asarray(a, dtype=np.float64), 9)
    return a[np.lexsort(a.T[::-1])]


@pytest.mark.parametrize("view", VIEWS)
def test_pipeline_and_trainer_pictures_put_points_at_the_same_place(view):
    screen, depth = _expected_octahedron(view)
    ax = Figure().add_subplot()
    pipeline_dots = pipeline.render._draw(ax, OCTAHEDRON, None, Camera.framing(OCTAHEDRON).looking(*view))
    ax = Figure().add_subplot()
    trainer_dots = trainer.render.draw_points(ax, OCTAHEDRON, Camera.framing(OCTAHEDRON, *view), np.zeros(6),
                                              colormaps["viridis"], Normalize(0, 1))
    far_to_near = np.argsort(depth, kind="stable")
    for dots in (pipeline_dots, trainer_dots):
        offsets = np.asarray(dots.get_offsets())
        np.testing.assert_allclose(_sorted_rows(offsets), _sorted_rows(screen), atol=1e-9)
        # painted far to near: the last dot drawn is the nearest point
        np.testing.assert_allclose(offsets[-1], screen[far_to_near[-1]], atol=1e-9)


OCTA_FACES = np.array([[0, 1, 2], [0, 2, 4], [0, 4, 5], [0, 5, 1],
                       [3, 2, 1], [3, 4, 2], [3, 5, 4], [3, 1, 5]])  # outward (counter-clockwise seen from outside)


@pytest.mark.parametrize("view", VIEWS)
def test_pipeline_and_trainer_meshes_draw_the_same_triangles(view):
    ax = Figure().add_subplot()
    ours = pipeline.render._draw(ax, OCTAHEDRON, OCTA_FACES, Camera.framing(OCTAHEDRON).looking(*view))
    ax = Figure().add_subplot()
    theirs = trainer.render.draw_mesh(ax, OCTAHEDRON, OCTA_FACES, Camera.framing(OCTAHEDRON, *view), np.zeros(6),
                                      colormaps["viridis"], Normalize(0, 1))
    screen, _ = _expected_octahedron(view)
    order, _ = shade_faces(OCTAHEDRON, OCTA_FACES, Camera(np.zeros(3), 1.0, *view))
    expected = screen[OCTA_FACES[order]]
    for polys in (ours, theirs):
        got = [np.asarray(p.vertices)[:3] for p in polys.get_paths()]
        np.testing.assert_allclose(np.stack(got), expected, atol=1e-9)


def test_front_facing_faces_of_the_octahedron():
    # a face's outward normal is (sx, sy, sz)/sqrt3; from (30, 0) towards = (0, 1/2, cos 30), so the
    # dot (sy/2 + sz cos 30)/sqrt3 is positive exactly for the four faces with a +z corner
    order, lambert = shade_faces(OCTAHEDRON, OCTA_FACES, Camera(np.zeros(3), 1.0, 30.0, 0.0))
    centroids = OCTAHEDRON[OCTA_FACES[order]].mean(axis=1)
    normals = np.sign(centroids)
    assert np.all(normals @ camera_basis(30.0, 0.0)[2] > 0)
    assert len(order) == 4 and np.all(normals[:, 2] == 1)
    assert np.all((lambert >= 0) & (lambert <= 1))
    depth = centroids @ camera_basis(30.0, 0.0)[2]
    assert np.all(np.diff(depth) >= -1e-12)  # far to near


def test_default_views_keep_their_orientation():
    # the pipeline's pictures looked from between +x and -z before the shared convention
    # (matplotlib-style azimuth 30 about display z, data y up): that is azimuth 120 now
    assert pipeline.render.DEFAULT_VIEW == (20.0, 120.0)
    np.testing.assert_allclose(camera_basis(*pipeline.render.DEFAULT_VIEW)[2],
                               [math.cos(math.radians(20)) * math.cos(math.radians(30)), math.sin(math.radians(20)),
                                -math.cos(math.radians(20)) * math.sin(math.radians(30))], atol=1e-12)
    assert TRAINER_DEFAULT_VIEW == (20.0, 30.0)  # the trainer's convention was already this one


def test_sample_grids_use_the_shared_camera(monkeypatch, tmp_path):
    # samples.png and the report's grids: the same convention as every other picture (they used
    # mplot3d with y and z swapped, which mirrors the shape)
    import numpy as np

    import trainer.render as render
    from data_specs.camera import DEFAULT_VIEW
    from trainer.plots import plot_sample_grid

    seen = []
    real = render.draw_points
    monkeypatch.setattr(render, "draw_points", lambda ax, pts, camera, *a: seen.append(camera) or real(ax, pts, camera, *a))
    clouds = np.random.default_rng(0).normal(size=(3, 50, 3))
    png = plot_sample_grid(clouds, tmp_path / "g.png", view=(10.0, 75.0))
    assert png.stat().st_size > 0 and len(seen) == 3
    assert all((c.elevation, c.azimuth) == (10.0, 75.0) for c in seen)
    assert seen[1].radius == np.abs(clouds[1]).max() and not seen[0].centre.any()
    seen.clear()
    plot_sample_grid(clouds[:1], tmp_path / "d.png")
    assert (seen[0].elevation, seen[0].azimuth) == DEFAULT_VIEW
