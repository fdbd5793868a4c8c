"""Mesh/point I/O, cleaning, sampling, decimation, normalisation and rendering."""

from __future__ import annotations

import pickle
from pathlib import Path

import matplotlib.image
import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from pipeline.geometry.normalize import denormalize_vertices, normalize_vertices
from pipeline.io.meshes import (
    InputError,
    clean_mesh,
    decimate,
    file_sha256,
    load_mesh,
    mesh_topology,
    write_obj,
    write_ply_mesh,
    write_ply_points,
)
from conftest import SHARED_DATA
from pipeline.geometry.surface import sample_surface, vertex_normals
from pipeline.io.points import MIN_POINTS, load_points
from pipeline.render import render_meshes, render_points, render_strip
from pipeline.synthetic import synthetic_shapes

SPOT = SHARED_DATA / "meshes" / "spot.obj"


@pytest.fixture(scope="module")
def blob() -> tuple[np.ndarray, np.ndarray]:
    shape = synthetic_shapes("blobs", 1, subdivisions=3)[0]
    return np.array(shape.vertices), np.array(shape.faces)


@pytest.fixture(scope="module")
def box() -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned cube of side 1 centred at 0, outward faces."""
    mesh = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64)


# ----------------------------------------------------------------------------- round trips


def test_obj_round_trip(tmp_path, blob):
    vertices, faces = blob
    path = write_obj(tmp_path / "blob.obj", vertices, faces)
    loaded_v, loaded_f = load_mesh(path)
    cleaned_v, cleaned_f, report = clean_mesh(loaded_v, loaded_f)
    assert np.array_equal(cleaned_v, vertices)
    assert np.array_equal(cleaned_f, faces)
    assert report["vertices_in"] == report["vertices_out"] == len(vertices)
    assert report["duplicate_vertices"] == report["null_faces"] == report["duplicate_faces"] == 0


def test_obj_with_normals_round_trip(tmp_path, blob):
    vertices, faces = blob
    normals = vertex_normals(vertices, faces)
    path = write_obj(tmp_path / "blob_n.obj", vertices, faces, normals=normals)
    text = path.read_text()
    assert text.count("\nvn ") == len(vertices) and "//" in text
    loaded_v, loaded_f = load_mesh(path)
    assert np.array_equal(loaded_v, vertices) and np.array_equal(loaded_f, faces)


def test_ply_mesh_round_trip(tmp_path, blob):
    vertices, faces = blob
    path = write_ply_mesh(tmp_path / "blob.ply", vertices, faces)
    loaded_v, loaded_f = load_mesh(path)
    assert np.array_equal(loaded_v, vertices) and np.array_equal(loaded_f, faces)


@pytest.mark.parametrize("suffix", [".off", ".stl", ".glb"])
def test_other_formats_load(tmp_path, blob, suffix):
    vertices, faces = blob
    path = tmp_path / f"blob{suffix}"
    trimesh.Trimesh(vertices, faces, process=False).export(path)
    loaded_v, loaded_f = load_mesh(path)
    loaded_v, loaded_f, _ = clean_mesh(loaded_v, loaded_f)  # STL stores unshared corners
    topology = mesh_topology(loaded_v, loaded_f)
    assert len(loaded_f) == len(faces) and topology["is_watertight"] and topology["euler_number"] == 2
    assert topology["volume"] == pytest.approx(mesh_topology(vertices, faces)["volume"], rel=1e-5)


def test_ply_points_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    points = rng.normal(size=(500, 3)).astype(np.float32)
    normals = points / np.linalg.norm(points, axis=1, keepdims=True)
    loaded, loaded_normals = load_points(write_ply_points(tmp_path / "pc.ply", points, normals))
    assert loaded.dtype == np.float32 and np.array_equal(loaded, points)
    np.testing.assert_allclose(loaded_normals, normals, atol=1e-6)
    loaded, loaded_normals = load_points(write_ply_points(tmp_path / "pc_plain.ply", points))
    assert np.array_equal(loaded, points) and loaded_normals is None


def test_npy_and_text_points(tmp_path):
    rng = np.random.default_rng(1)
    points = rng.uniform(-1, 1, size=(64, 3))
    normals = points / np.linalg.norm(points, axis=1, keepdims=True)
    np.save(tmp_path / "a.npy", np.hstack([points, normals]))
    loaded, loaded_normals = load_points(tmp_path / "a.npy")
    np.testing.assert_allclose(loaded, points, atol=1e-6)
    np.testing.assert_allclose(loaded_normals, normals, atol=1e-6)
    np.savetxt(tmp_path / "a.xyz", points)
    assert load_points(tmp_path / "a.xyz")[1] is None
    np.testing.assert_allclose(load_points(tmp_path / "a.xyz")[0], points, atol=1e-6)
    (tmp_path / "a.pts").write_text(f"{len(points)}\n" + "\n".join(" ".join(map(str, p)) for p in points))
    np.testing.assert_allclose(load_points(tmp_path / "a.pts")[0], points, atol=1e-6)
    np.savetxt(tmp_path / "a.txt", np.hstack([points, normals]), delimiter=",")
    np.testing.assert_allclose(load_points(tmp_path / "a.txt")[1], normals, atol=1e-5)
    colours = np.hstack([points, rng.integers(0, 256, size=(64, 3))])
    np.savetxt(tmp_path / "rgb.txt", colours)
    assert load_points(tmp_path / "rgb.txt")[1] is None


def test_file_sha256(tmp_path):
    path = tmp_path / "x.bin"
    path.write_bytes(b"abc")
    assert file_sha256(path) == "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"


# ----------------------------------------------------------------------------- sampling


@pytest.mark.parametrize("method", ["montecarlo", "poisson"])
def test_sample_surface_on_box(box, method):
    vertices, faces = box
    points, normals = sample_surface(vertices, faces, 1000, seed=3, method=method)
    assert points.shape == (1000, 3) and normals.shape == (1000, 3)
    assert points.dtype == np.float32 and normals.dtype == np.float32
    # on the surface of the cube [-0.5, 0.5]^3: the largest |coordinate| is 0.5
    np.testing.assert_allclose(np.abs(points).max(axis=1), 0.5, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-6)
    # outward: the normal is the axis of the face the point lies on, with its sign
    axis = np.argmax(np.abs(points), axis=1)
    expected = np.zeros_like(normals)
    expected[np.arange(len(points)), axis] = np.sign(points[np.arange(len(points)), axis])
    np.testing.assert_allclose(normals, expected, atol=1e-6)
    again = sample_surface(vertices, faces, 1000, seed=3, method=method)
    assert np.array_equal(points, again[0]) and np.array_equal(normals, again[1])
    assert not np.array_equal(points, sample_surface(vertices, faces, 1000, seed=4, method=method)[0])


@pytest.mark.parametrize("n", [1, 17, 2048])
def test_sample_surface_exact_count(blob, n):
    vertices, faces = blob
    for method in ("montecarlo", "poisson"):
        assert sample_surface(vertices, faces, n, seed=0, method=method)[0].shape == (n, 3)


def test_poisson_is_more_even_than_montecarlo(blob):
    vertices, faces = blob

    def nearest(points):
        return cKDTree(points).query(points, k=2)[0][:, 1]

    random = nearest(sample_surface(vertices, faces, 2048, seed=0)[0])
    blue = nearest(sample_surface(vertices, faces, 2048, seed=0, method="poisson")[0])
    assert np.percentile(blue, 5) > 2 * np.percentile(random, 5)


def test_samples_on_blob_surface_point_outward(blob):
    vertices, faces = blob
    points, normals = sample_surface(vertices, faces, 300, seed=0)
    assert _distance_to_mesh(points, vertices, faces).max() < 1e-5
    # a blob is star-shaped about the origin, so outward normals have positive radial part
    assert np.all(np.einsum("ij,ij->i", points, normals) > 0)


def _distance_to_mesh(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, k: int = 16) -> np.ndarray:
    """(N,) distance of each point to the closest of the k faces with the nearest centroids.

    (trimesh.proximity needs the optional rtree package; this needs only scipy.)
    """
    triangles = vertices[faces]
    _, nearest = cKDTree(triangles.mean(axis=1)).query(points, k=k)
    candidates = triangles[nearest.reshape(-1)]
    closest = trimesh.triangles.closest_point(candidates, np.repeat(points, k, axis=0).astype(np.float64))
    return np.linalg.norm(closest - np.repeat(points, k, axis=0), axis=1).reshape(-1, k).min(axis=1)


def test_sample_surface_rejects_bad_arguments(box):
    with pytest.raises(ValueError):
        sample_surface(*box, 10, seed=0, method="stratified")
    with pytest.raises(ValueError):
        sample_surface(*box, 0, seed=0)


# ----------------------------------------------------------------------------- cleaning, decimation, topology


def test_clean_mesh_removes_injected_defects(blob):
    vertices, faces = blob
    duplicate = len(vertices)
    midpoint = duplicate + 1
    dirty_v = np.vstack([vertices, vertices[faces[0, 0]], (vertices[0] + vertices[1]) / 2])
    dirty_f = faces.copy()
    dirty_f[0, 0] = duplicate  # the same corner, through a duplicated vertex
    # a zero-area face on three collinear vertices
    dirty_f = np.vstack([dirty_f, [0, midpoint, 1], faces[5]])  # ... and a duplicated face
    cleaned_v, cleaned_f, report = clean_mesh(dirty_v, dirty_f)
    assert report["duplicate_vertices"] == 1
    assert report["null_faces"] == 1
    assert report["duplicate_faces"] == 1
    assert report["unreferenced_vertices"] == 1  # the midpoint, once its face is gone
    assert (report["vertices_out"], report["faces_out"]) == (len(vertices), len(faces))
    assert cleaned_v.shape == vertices.shape and cleaned_f.shape == faces.shape
    topology = mesh_topology(cleaned_v, cleaned_f)
    assert topology["is_watertight"] and topology["euler_number"] == 2


def test_clean_mesh_splits_non_manifold_edge(box):
    vertices, faces = box
    # a fin: a third face on an existing edge of the cube
    fin_v = np.vstack([vertices, [[2.0, 2.0, 2.0]]])
    edge = faces[0, :2]
    fin_f = np.vstack([faces, [[edge[0], edge[1], len(vertices)]]])
    assert not mesh_topology(fin_v, fin_f)["is_edge_manifold"]
    cleaned_v, cleaned_f, report = clean_mesh(fin_v, fin_f)
    assert mesh_topology(cleaned_v, cleaned_f)["is_edge_manifold"]
    assert report["non_manifold_split_vertices"] + report["non_manifold_removed_faces"] > 0


def test_decimate_sphere():
    sphere = trimesh.creation.icosphere(subdivisions=5)
    vertices, faces = decimate(sphere.vertices, sphere.faces, 2000)
    assert 1000 < len(faces) <= 2000
    topology = mesh_topology(vertices, faces)
    assert topology["is_watertight"] and topology["euler_number"] == 2 and topology["volume"] > 0
    assert np.abs(np.linalg.norm(vertices, axis=1) - 1.0).max() < 0.05
    same_v, same_f = decimate(vertices, faces, 5000)
    assert np.array_equal(same_v, vertices) and np.array_equal(same_f, faces)


def test_topology_of_open_mesh(box):
    vertices, faces = box
    topology = mesh_topology(vertices, faces[1:])
    assert not topology["is_watertight"]
    assert topology["is_edge_manifold"]
    assert topology["n_boundary_edges"] == 3
    assert topology["euler_number"] == 1
    assert topology["volume"] is None


def test_vertex_normals_of_sphere():
    sphere = trimesh.creation.icosphere(subdivisions=3)
    normals = vertex_normals(sphere.vertices, sphere.faces)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-9)
    assert np.einsum("ij,ij->i", normals, sphere.vertices).min() > 0.99


@pytest.mark.skipif(not SPOT.exists(), reason=f"shared data absent: {SPOT}")
def test_shared_spot_mesh_topology():
    vertices, faces = load_mesh(SPOT)
    vertices, faces, _ = clean_mesh(vertices, faces)
    topology = mesh_topology(vertices, faces)
    assert topology["is_watertight"]
    assert topology["euler_number"] == 2


# ----------------------------------------------------------------------------- normalisation


def test_normalize_unit_bbox(blob):
    vertices, _ = blob
    shifted = vertices * 3.0 + np.array([5.0, -2.0, 1.0])
    normalized, center, scale = normalize_vertices(shifted, "unit_bbox")
    lo, hi = normalized.min(axis=0), normalized.max(axis=0)
    np.testing.assert_allclose((lo + hi) / 2, 0.0, atol=1e-12)
    assert np.max(hi - lo) == pytest.approx(1.0)
    assert np.all(hi <= 0.5 + 1e-12) and np.all(lo >= -0.5 - 1e-12)
    np.testing.assert_allclose(denormalize_vertices(normalized, center, scale), shifted, atol=1e-12)


def test_normalize_unit_sphere_and_none(blob):
    vertices, _ = blob
    normalized, center, scale = normalize_vertices(vertices + 4.0, "unit_sphere")
    assert np.linalg.norm(normalized, axis=1).max() == pytest.approx(1.0)
    lo, hi = normalized.min(axis=0), normalized.max(axis=0)
    np.testing.assert_allclose((lo + hi) / 2, 0.0, atol=1e-12)
    same, center, scale = normalize_vertices(vertices, "none")
    assert np.array_equal(same, vertices) and scale == 1.0 and np.array_equal(center, np.zeros(3))


def test_normalize_errors():
    with pytest.raises(ValueError, match="unknown"):
        normalize_vertices(np.eye(3), "unit_cube")
    with pytest.raises(ValueError, match="degenerate"):
        normalize_vertices(np.ones((5, 3)), "unit_bbox")
    with pytest.raises(ValueError):
        normalize_vertices(np.ones((5, 2)), "unit_bbox")


# ----------------------------------------------------------------------------- bad inputs


def _expect_input_error(path: Path, loader=load_mesh) -> InputError:
    with pytest.raises(InputError) as info:
        loader(path)
    assert path.name in str(info.value)
    assert info.value.path == str(path) and info.value.reason
    return info.value


def test_missing_and_empty_files(tmp_path):
    assert "not found" in _expect_input_error(tmp_path / "absent.obj").reason
    (tmp_path / "empty.obj").write_bytes(b"")
    assert "empty" in _expect_input_error(tmp_path / "empty.obj").reason
    (tmp_path / "mesh.fbx").write_text("x")
    assert "unsupported" in _expect_input_error(tmp_path / "mesh.fbx").reason


def test_truncated_binary_ply(tmp_path, blob):
    data = write_ply_mesh(tmp_path / "full.ply", *blob).read_bytes()
    (tmp_path / "half.ply").write_bytes(data[: len(data) // 2])
    _expect_input_error(tmp_path / "half.ply")


def test_truncated_binary_stl(tmp_path, blob):
    path = tmp_path / "full.stl"
    trimesh.Trimesh(*blob, process=False).export(path)
    data = path.read_bytes()
    (tmp_path / "half.stl").write_bytes(data[: len(data) // 2])
    _expect_input_error(tmp_path / "half.stl")


def test_nan_vertices(tmp_path, blob):
    vertices, faces = blob
    vertices = vertices.copy()
    vertices[7] = np.nan
    write_obj(tmp_path / "nan.obj", vertices, faces)
    assert "NaN" in _expect_input_error(tmp_path / "nan.obj").reason
    write_ply_mesh(tmp_path / "nan.ply", vertices, faces)
    assert "NaN" in _expect_input_error(tmp_path / "nan.ply").reason


def test_zero_area_mesh(tmp_path):
    collinear = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]])
    write_obj(tmp_path / "flat.obj", collinear, np.array([[0, 1, 2], [1, 2, 3]]))
    assert "area" in _expect_input_error(tmp_path / "flat.obj").reason
    # collinear up to rounding: the cross products are ~1e-17, not exactly 0
    direction = np.array([0.1, 0.7, 0.3])
    write_obj(tmp_path / "almost.obj", np.outer([0.0, 1.0, 3.0, 7.0], direction) + 0.3, np.array([[0, 1, 2], [1, 2, 3]]))
    assert "area" in _expect_input_error(tmp_path / "almost.obj").reason
    write_obj(tmp_path / "point.obj", np.ones((3, 3)), np.array([[0, 1, 2]]))
    assert "area" in _expect_input_error(tmp_path / "point.obj").reason


def test_non_mesh_files_with_mesh_extensions(tmp_path):
    (tmp_path / "notes.obj").write_text("dear diary,\ntoday I wrote no vertices.\n")
    _expect_input_error(tmp_path / "notes.obj")
    (tmp_path / "noise.stl").write_bytes(np.random.default_rng(0).bytes(3000))
    _expect_input_error(tmp_path / "noise.stl")
    (tmp_path / "noise.ply").write_bytes(np.random.default_rng(1).bytes(3000))
    _expect_input_error(tmp_path / "noise.ply")
    (tmp_path / "noise.glb").write_bytes(np.random.default_rng(2).bytes(3000))
    _expect_input_error(tmp_path / "noise.glb")


def test_point_cloud_ply_is_not_a_mesh(tmp_path):
    write_ply_points(tmp_path / "cloud.ply", np.random.default_rng(0).normal(size=(100, 3)))
    error = _expect_input_error(tmp_path / "cloud.ply")
    assert "no faces" in error.reason and "load_points" in str(error)


def test_input_error_pickles():
    error = pickle.loads(pickle.dumps(InputError("a/b.obj", "broken", "fix it")))
    assert (error.path, error.reason, error.hint) == ("a/b.obj", "broken", "fix it")
    assert str(error).startswith("a/b.obj: broken")


def test_bad_point_files(tmp_path, blob):
    (tmp_path / "empty.xyz").write_text("")
    _expect_input_error(tmp_path / "empty.xyz", load_points)
    np.save(tmp_path / "wrong.npy", np.zeros((100, 4)))
    assert "(N, 3)" in _expect_input_error(tmp_path / "wrong.npy", load_points).reason
    few = np.random.default_rng(0).normal(size=(MIN_POINTS - 1, 3))
    np.save(tmp_path / "few.npy", few)
    assert "points" in _expect_input_error(tmp_path / "few.npy", load_points).reason
    nan = np.random.default_rng(0).normal(size=(100, 3))
    nan[3, 1] = np.inf
    np.savetxt(tmp_path / "nan.txt", nan)
    assert "NaN" in _expect_input_error(tmp_path / "nan.txt", load_points).reason
    (tmp_path / "words.pts").write_text("a b c\nd e f\n" * 20)
    _expect_input_error(tmp_path / "words.pts", load_points)
    (tmp_path / "ragged.xyz").write_text("1 2 3\n4 5\n" * 20)
    _expect_input_error(tmp_path / "ragged.xyz", load_points)
    (tmp_path / "bytes.npy").write_bytes(np.random.default_rng(0).bytes(500))
    _expect_input_error(tmp_path / "bytes.npy", load_points)
    data = write_ply_points(tmp_path / "full.ply", np.random.default_rng(0).normal(size=(100, 3))).read_bytes()
    (tmp_path / "half.ply").write_bytes(data[: len(data) // 2])
    _expect_input_error(tmp_path / "half.ply", load_points)
    write_ply_mesh(tmp_path / "mesh.ply", *blob)
    assert "mesh" in _expect_input_error(tmp_path / "mesh.ply", load_points).reason


# ----------------------------------------------------------------------------- rendering


def _assert_png(path: Path) -> None:
    assert path.exists() and path.stat().st_size > 0
    image = matplotlib.image.imread(path)
    assert image.ndim == 3 and image.shape[0] > 50 and image.shape[1] > 50
    assert image[..., :3].std() > 0.01  # something was drawn on the white background


def test_render_points(tmp_path, blob):
    clouds = [sample_surface(*blob, 2048, seed=s)[0] for s in range(3)]
    path = render_points(clouds, tmp_path / "points.png", titles=["a", "b", "c"], cols=2, views=((20, 120), (60, 290)))
    _assert_png(path)


def test_render_meshes(tmp_path, blob):
    shapes = synthetic_shapes("blobs", 3) + synthetic_shapes("vases", 2)
    path = render_meshes([(s.vertices, s.faces) for s in shapes], tmp_path / "sub" / "meshes.png",
                         titles=[s.shape_id for s in shapes])
    _assert_png(path)
    big = trimesh.creation.icosphere(subdivisions=5)  # 20480 faces: decimated for display
    _assert_png(render_meshes([(big.vertices, big.faces)], tmp_path / "big.png"))


def test_render_strip(tmp_path, blob):
    vertices, faces = blob
    sphere = vertices / np.linalg.norm(vertices, axis=1, keepdims=True)
    frames = [(1 - t) * sphere + t * vertices for t in np.linspace(0, 1, 5)]
    _assert_png(render_strip(frames, faces, tmp_path / "strip_mesh.png", titles=[f"{t}" for t in range(5)]))
    _assert_png(render_strip(frames, None, tmp_path / "strip_points.png"))


def test_render_strip_draws_every_face_and_the_target_panel(tmp_path, monkeypatch):
    """A strip keeps the whole connectivity (no random face dropping above the display cap)
    and ends with the target points, framed with the frames."""
    import pipeline.render as R

    big = trimesh.creation.icosphere(subdivisions=6)  # 81920 faces, far over the 12000 cap
    drawn = []
    real_draw = R._draw
    monkeypatch.setattr(R, "_draw", lambda ax, v, f, cam: drawn.append(None if f is None else len(f)) or real_draw(ax, v, f, cam))
    targets = big.vertices[::7] * 1.1
    _assert_png(R.render_strip([big.vertices, big.vertices * 1.05], big.faces, tmp_path / "strip.png",
                               titles=["a", "b"], points=targets))
    assert drawn == [len(big.faces), len(big.faces), None]


def test_inspect_render_faces_frontal_with_targets(tmp_path, monkeypatch):
    """`inspect --render` on a face store looks at the front (+z) by default and draws the
    target points; --view overrides the camera."""
    import pipeline.render as R
    from data_specs import mock_trajectory_store
    from data_specs.camera import TASK_VIEWS
    from pipeline.inspect_store import render_shape_strip

    calls = []
    monkeypatch.setattr(R, "render_strip", lambda frames, faces, png, titles=None, view=None, points=None, **k:
                        calls.append((view, titles, points)) or Path(png))
    for task in ("face", "pointcloud"):
        store = tmp_path / f"{task}.zarr"
        mock_trajectory_store(store, n_shapes=2, task=task)
        render_shape_strip(store, "0", tmp_path / "x.png")
    (face_view, titles, points), (cloud_view, _, _) = calls
    assert face_view == TASK_VIEWS["face"] and cloud_view == R.DEFAULT_VIEW and face_view != cloud_view
    assert titles[0] == "t = 10" and titles[-1] == "t = 0" and points.shape == (64, 3)
    render_shape_strip(tmp_path / "face.zarr", "0", tmp_path / "x.png", view=(0.0, 0.0))
    assert calls[-1][0] == (0.0, 0.0)


def test_parse_view():
    from data_specs.camera import parse_view

    assert parse_view("5,20") == (5.0, 20.0) and parse_view(" -10.5 , 300") == (-10.5, 300.0)
    for bad in ("5", "a,b", "1,2,3", "nan,1"):
        with pytest.raises(ValueError, match="ELEVATION,AZIMUTH|finite"):
            parse_view(bad)


def test_render_rejects_empty(tmp_path):
    with pytest.raises(ValueError):
        render_points([], tmp_path / "none.png")
