"""Mesh quality measures against hand-checked cases."""

import numpy as np
import pytest

from pipeline.geometry.template import sphere_mesh
from pipeline.geometry.surface import face_areas, sample_surface
from pipeline.quality import flipped_fraction, mesh_quality, target_reference, triangle_quality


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


def test_flips_against_the_truth_count_only_the_outputs_folds():
    """A truth that turns a face over (a lip rolling in) flips it against the template: an output
    equal to the truth has that flip against the template but none against the truth; an output
    left at the template has it against the truth."""
    plane = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]])
    tris = np.array([[0, 1, 2], [1, 3, 2]])
    truth = plane.copy()
    truth[3] = [0.2, 0.2, 0.0]  # face (1, 3, 2) now winds the other way: its normal is -z
    followed = mesh_quality(truth, tris, plane, true_vertices=truth)
    assert followed["flipped_fraction"] == 0.5 and followed["flipped_against_truth_fraction"] == 0.0
    stayed = mesh_quality(plane, tris, plane, true_vertices=truth)
    assert stayed["flipped_fraction"] == 0.0 and stayed["flipped_against_truth_fraction"] == 0.5
    assert followed["true_flipped_fraction"] == stayed["true_flipped_fraction"] == 0.5, "the truth's own, whatever the output"
    assert mesh_quality(truth, tris, plane, true_vertices=plane)["true_flipped_fraction"] == 0.0
    assert "flipped_against_truth_fraction" not in mesh_quality(plane, tris, plane)
    assert "true_flipped_fraction" not in mesh_quality(plane, tris, plane)


def test_inverted_counts_folds_not_rotations():
    """A sphere turned 180 degrees keeps every face outward (flipped against the template's own
    faces, not inverted against the target); the sphere mirrored through its centre is inside out."""
    v, f = sphere_mesh(300)
    turned = v * np.array([1.0, -1.0, -1.0])  # rotation by pi about x: orientation kept
    q = mesh_quality(turned, f, v, target_points=v, target_normals=v / np.linalg.norm(v, axis=1, keepdims=True))
    assert q["flipped_fraction"] > 0.3
    assert q["inverted_fraction"] == 0.0
    inside_out = -v  # a point reflection of R^3 reverses every face's orientation
    q = mesh_quality(inside_out, f, v, target_points=v, target_normals=v / np.linalg.norm(v, axis=1, keepdims=True))
    assert q["inverted_fraction"] == 1.0


def test_target_reference_floor_and_self_intersections():
    """The floor is the chamfer of a fresh seeded sample: zero when the targets are that very
    sample, the sampling noise otherwise, and it shrinks as the output's vertex count grows."""
    v, f = sphere_mesh(500)
    same, _ = sample_surface(v, f, 2000, seed=3)
    ref = target_reference(v, f, same, 2000, seed=3)
    assert ref["chamfer_floor"] == 0.0 and ref["target_self_intersecting_faces"] == 0
    targets, _ = sample_surface(v, f, 4000, seed=0)
    coarse = target_reference(v, f, targets, 500, seed=1)["chamfer_floor"]
    fine = target_reference(v, f, targets, 4000, seed=1)["chamfer_floor"]
    assert 0 < fine < coarse
    folded = v.copy()
    folded[v[:, 2] > 0.3, 2] = 0.3 - (v[v[:, 2] > 0.3, 2] - 0.3) * 3
    assert target_reference(folded, f, targets, 500)["target_self_intersecting_faces"] > 0


def test_vertex_error_against_true_topology():
    v, f = sphere_mesh(100)
    true = v * 1.1
    q = mesh_quality(v, f, v, true_vertices=true, regions={"mouth": np.arange(10), "eyes": np.array([], int)})
    assert q["vertex_error_mean"] == pytest.approx(0.1)
    assert q["error_to_displacement"] == pytest.approx(1.0)
    assert q["mouth_error_mean"] == pytest.approx(0.1) and q["mouth_error_to_displacement"] == pytest.approx(1.0)
    assert "eyes_error_mean" not in q  # an empty region has no column
    # half-way to the truth on the first 10 vertices only: their ratio 0.5, the rest's 1
    half = v.copy()
    half[:10] = v[:10] * 1.05
    q = mesh_quality(half, f, v, true_vertices=true, regions={"mouth": np.arange(10)})
    assert q["mouth_error_to_displacement"] == pytest.approx(0.5)
    assert q["error_to_displacement"] == pytest.approx((90 + 10 * 0.5) / 100)


def test_path_to_displacement_by_hand():
    from pipeline.quality import path_to_displacement

    # one vertex: t = T at 0, then 2, then back to 1 (t = 0 first in the array): path 2 + 1, straight 1
    frames = np.array([[[1.0, 0, 0]], [[2.0, 0, 0]], [[0.0, 0, 0]]])
    assert path_to_displacement(frames) == pytest.approx(3.0)
    line = np.linspace(0, 1, 6)[:, None, None] * np.array([[[0.0, 3.0, 4.0]]])
    assert path_to_displacement(line) == pytest.approx(1.0)


def test_face_meta_is_found_beside_the_template_first(tmp_path):
    """quality's mouth region: face_meta.json indexes the template's vertices, so it is looked
    for beside the given template, then beside the targets (targets outside the template's
    folder used to lose the columns without a word)."""
    import dataclasses
    import json

    from data_specs import SPECS_DIR, load_spec
    from pipeline.quality_report import face_regions, find_face_meta

    spec = load_spec(SPECS_DIR / "face_ict.toml")
    (tmp_path / "neutral").mkdir()
    (tmp_path / "targets").mkdir()
    template = tmp_path / "neutral" / "neutral.obj"
    spec = dataclasses.replace(spec, template=dataclasses.replace(spec.template, path=str(template)))
    targets = [str(tmp_path / "targets" / "a.obj")]
    assert find_face_meta(spec, targets) is None
    (tmp_path / "targets" / "face_meta.json").write_text("{}")
    assert find_face_meta(spec, targets) == tmp_path / "targets" / "face_meta.json"
    rng = np.random.default_rng(0)
    verts = rng.uniform(-1, 1, size=(200, 3))
    meta = tmp_path / "neutral" / "face_meta.json"
    meta.write_text(json.dumps({"landmarks_multi_pie68_vertex_ids": list(range(68))}))
    assert find_face_meta(spec, targets) == meta
    regions = face_regions(verts, meta, radius=0.08)
    region = regions["mouth"]
    mouth = verts[48:68]
    expect = np.flatnonzero(np.linalg.norm(verts[:, None] - mouth[None], axis=-1).min(1) < 0.08)
    np.testing.assert_array_equal(region, expect)
    assert set(range(48, 68)) <= set(region.tolist())
    assert set(range(0, 17)) <= set(regions["jaw"].tolist()) and set(range(36, 48)) <= set(regions["eyes"].tolist())
    assert face_regions(verts, tmp_path / "targets" / "face_meta.json") is None  # no landmark list


def test_the_error_split_across_and_along_the_surface_by_hand():
    # a flat 3 x 3 grid in z = 0: every vertex normal is (0, 0, +-1)
    xs, ys = np.meshgrid(np.arange(3.0), np.arange(3.0))
    grid = np.stack([xs.ravel(), ys.ravel(), np.zeros(9)], axis=1)
    f = np.array([[r * 3 + c, r * 3 + c + 1, r * 3 + c + 4] for r in range(2) for c in range(2)]
                 + [[r * 3 + c, r * 3 + c + 4, r * 3 + c + 3] for r in range(2) for c in range(2)])
    true = grid + [0.03, 0.0, 0.04]  # motion 0.05: 0.04 across the surface, 0.03 along it
    still = mesh_quality(grid, f, grid, true_vertices=true)
    assert still["error_to_displacement"] == pytest.approx(1.0)
    assert still["error_across_to_displacement"] == pytest.approx(0.8)
    assert still["error_along_to_displacement"] == pytest.approx(0.6)
    assert still["normal_only_error_to_displacement"] == pytest.approx(0.6)
    # the motion across the surface got exactly, none along it: what the normal-only yardstick scores
    lifted = mesh_quality(grid + [0.0, 0.0, 0.04], f, grid, true_vertices=true)
    assert lifted["error_to_displacement"] == pytest.approx(0.6)
    assert lifted["error_across_to_displacement"] == pytest.approx(0.0, abs=1e-12)
    assert lifted["error_along_to_displacement"] == pytest.approx(0.6)


def test_the_area_off_the_target_is_the_lifted_cap():
    from pipeline.quality import off_target_area_fraction

    v, f = sphere_mesh(2000)
    targets, _ = sample_surface(v, f, 20000, seed=0)
    assert off_target_area_fraction(v, f, targets) == 0.0  # on its own surface
    lifted = v.copy()
    cap = v[:, 2] > 0.8
    lifted[cap] *= 1.2  # far beyond 4 sample spacings (about 0.05 here)
    share = off_target_area_fraction(lifted, f, targets)
    faces_off = np.all(cap[f], axis=1)  # faces with every corner lifted
    area = face_areas(lifted, f)
    low, high = area[faces_off].sum() / area.sum(), area[np.any(cap[f], axis=1)].sum() / area.sum()
    assert 0.05 < low <= share <= high  # the cap's faces, give or take its rim
    assert mesh_quality(lifted, f, v, targets)["off_target_area_fraction"] == share


def test_a_vertex_no_face_uses_stays_out_of_the_split():
    # one triangle in z = 0 plus a free vertex; everything moves 0.1 along +z (across the surface)
    v = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [5.0, 5.0, 5.0]])
    f = np.array([[0, 1, 2]])
    q = mesh_quality(v, f, v, true_vertices=v + [0.0, 0.0, 0.1])
    assert q["error_across_to_displacement"] == pytest.approx(1.0)
    assert q["error_along_to_displacement"] == pytest.approx(0.0, abs=1e-12)
    assert q["normal_only_error_to_displacement"] == pytest.approx(0.0, abs=1e-12)


def test_quality_json_is_stdout_alone_with_notices_on_stderr(monkeypatch):
    """`quality --json`: a notice (no face regions here) goes to stderr, so stdout parses as JSON
    (it used to start with the notice's line)."""
    import json

    from typer.testing import CliRunner

    import pipeline.quality_report as report
    from data_specs import SPECS_DIR
    from pipeline.cli import app

    def fake(spec, console=None):
        console.print("quality: no face-region columns: a notice")
        return [{"shape_id": "a", "chamfer": 1.0}]

    monkeypatch.setattr(report, "store_quality", fake)
    result = CliRunner().invoke(app, ["quality", str(SPECS_DIR / "face_ict.toml"), "--json"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout) == [{"shape_id": "a", "chamfer": 1.0}]
    assert "a notice" in result.stderr


def test_face_meta_is_found_beside_the_file_a_link_points_to(tmp_path):
    """A folder of symbolic links to the shared faces (a subset of them as the source) still finds
    the face_meta.json beside the real neutral."""
    import dataclasses

    from data_specs import SPECS_DIR, load_spec
    from pipeline.quality_report import find_face_meta

    (tmp_path / "faces").mkdir()
    (tmp_path / "subset").mkdir()
    (tmp_path / "faces" / "neutral.obj").write_text("v 0 0 0\n")
    (tmp_path / "faces" / "a.obj").write_text("v 0 0 0\n")
    (tmp_path / "faces" / "face_meta.json").write_text("{}")
    (tmp_path / "subset" / "neutral.obj").symlink_to(tmp_path / "faces" / "neutral.obj")
    (tmp_path / "subset" / "a.obj").symlink_to(tmp_path / "faces" / "a.obj")
    spec = load_spec(SPECS_DIR / "face_ict.toml")
    spec = dataclasses.replace(spec, template=dataclasses.replace(spec.template, path=str(tmp_path / "subset" / "neutral.obj")))
    assert find_face_meta(spec, [str(tmp_path / "subset" / "a.obj")]) == tmp_path / "faces" / "face_meta.json"
    (tmp_path / "subset" / "face_meta.json").write_text("{}")  # one beside the link itself comes first
    assert find_face_meta(spec, [str(tmp_path / "subset" / "a.obj")]) == tmp_path / "subset" / "face_meta.json"
