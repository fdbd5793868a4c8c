"""Inside-out coarse-to-fine levels (pipeline.geometry.inside_out): the inside test, the ball inside
the target, and the levels cut to the target's inside."""

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from data_specs import SpecError
from data_specs.spec import DDKSection
from pipeline.geometry.inside_out import (INSCRIBED_FRACTION, SolidTest, ball_samples, cut_to_inside,
                                          grown_levels, inscribed_ball, inside_distance, inside_out_levels,
                                          largest_piece)


def test_winding_of_a_box_by_hand_and_of_two_overlapping_balls():
    box = trimesh.creation.box(extents=(1.0, 2.0, 3.0))
    solid = SolidTest(box.vertices, box.faces)
    q = np.array([[0, 0, 0], [0.49, 0.99, 1.49], [0.51, 0, 0], [0, 1.01, 0], [0, 0, -1.51], [5, 5, 5]])
    assert solid.winding(q).tolist() == [1, 1, 0, 0, 0, 0]
    # two unit balls overlapping about x = 0.5: winding 2 there, which is inside (not parity's outside)
    a, b = trimesh.creation.icosphere(3), trimesh.creation.icosphere(3)
    b.apply_translation([1.0, 0, 0])
    both = trimesh.util.concatenate([a, b])
    solid = SolidTest(both.vertices, both.faces)
    q = np.array([[0.5, 0, 0], [-0.5, 0, 0], [1.5, 0, 0], [3, 0, 0], [0.5, 0.95, 0]])
    assert solid.winding(q).tolist() == [2, 1, 1, 0, 0]
    assert solid.inside(q).tolist() == [True, True, True, False, False]


def test_inside_agrees_with_the_radius_of_a_ball_and_refuses_a_broken_mesh():
    ball = trimesh.creation.icosphere(4)  # radius 1, faces within 0.0031 of the sphere
    solid = SolidTest(ball.vertices, ball.faces)
    q = np.random.default_rng(0).uniform(-1.3, 1.3, (20000, 3))
    r = np.linalg.norm(q, axis=1)
    clear = (r < 0.99) | (r > 1.0)
    assert np.array_equal(solid.inside(q[clear]), r[clear] < 0.99)
    v = np.array(ball.vertices)
    v[3] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        SolidTest(v, ball.faces)
    with pytest.raises(ValueError, match="no faces"):
        SolidTest(v[:3], np.zeros((0, 3), int))


def test_inscribed_ball_refuses_inward_normals():
    slab = trimesh.creation.box(extents=(2.0, 1.0, 0.5))
    points, face = trimesh.sample.sample_surface(slab, 2000, seed=0)
    with pytest.raises(ValueError, match="faces oriented outward"):
        inscribed_ball(points, -slab.face_normals[face], SolidTest(slab.vertices, slab.faces))


def test_inscribed_ball_of_a_slab_lies_in_its_middle():
    slab = trimesh.creation.box(extents=(2.0, 1.0, 0.5))
    points, face = trimesh.sample.sample_surface(slab, 6000, seed=0)
    centre, radius = inscribed_ball(points, slab.face_normals[face], SolidTest(slab.vertices, slab.faces))
    assert 0.2 < radius < 0.27  # half the slab's thickness, give or take a gap between samples
    assert abs(centre[2]) < 0.05
    inside = SolidTest(slab.vertices, slab.faces).inside(ball_samples(centre, radius * 0.99, 500,
                                                                      np.random.default_rng(1))[0])
    assert inside.all()


def test_largest_piece_keeps_the_bigger_cluster():
    rng = np.random.default_rng(0)
    big, small = rng.normal(0, 0.1, (300, 3)), rng.normal(0, 0.1, (100, 3)) + [5, 0, 0]
    keep = largest_piece(np.concatenate([big, small]), spacing=0.1)
    assert keep[:300].all() and not keep[300:].any()


def test_a_level_cut_to_the_inside_of_the_target_lies_in_both_and_the_ball():
    """A ball of radius 1 (the level) against one moved by 0.8 (the target): the cut is their lens,
    further cut by a ball of radius 0.7 about the lens' middle; its samples lie in all three, on
    the boundary of the intersection (on one of the three spheres)."""
    level, target = trimesh.creation.icosphere(4), trimesh.creation.icosphere(4)
    target.apply_translation([0.8, 0, 0])
    lp, lf = trimesh.sample.sample_surface(level, 4000, seed=1)
    tp, tf = trimesh.sample.sample_surface(target, 4000, seed=2)
    centre = np.array([0.4, 0, 0])
    pts, nrm = cut_to_inside(lp, level.face_normals[lf], SolidTest(level.vertices, level.faces), tp,
                             target.face_normals[tf], SolidTest(target.vertices, target.faces), centre, 0.7,
                             target.area, 0.03, np.random.default_rng(0))
    assert pts.shape == (4000, 3) and np.allclose(np.linalg.norm(nrm, axis=1), 1)
    r_level, r_target = np.linalg.norm(pts, axis=1), np.linalg.norm(pts - [0.8, 0, 0], axis=1)
    r_ball = np.linalg.norm(pts - centre, axis=1)
    assert (r_level < 1 + 1e-6).all() and (r_target < 1 + 1e-6).all() and (r_ball < 0.7 + 1e-6).all()
    on = [np.abs(r_level - 1) < 0.01, np.abs(r_target - 1) < 0.01, np.abs(r_ball - 0.7) < 1e-6]
    assert (on[0] | on[1] | on[2]).all()
    assert all(o.sum() > 100 for o in on)  # every bounding surface is sampled


def test_inside_out_levels_start_from_a_ball_inside_the_target_and_leave_the_rest():
    target = trimesh.creation.box(extents=(1.0, 0.6, 0.6))
    target = target.subdivide().subdivide()
    tp, tf = trimesh.sample.sample_surface(target, 3000, seed=0)
    tn = target.face_normals[tf]
    levels = np.stack([target.vertices * s for s in (1.3, 1.2, 1.1)])  # three "levels", roundest first
    lp = np.stack([trimesh.sample.sample_surface(trimesh.Trimesh(v, target.faces), 3000, seed=k)[0]
                   for k, v in enumerate(levels)])
    ln = np.stack([target.face_normals[trimesh.sample.sample_surface(trimesh.Trimesh(v, target.faces), 3000,
                                                                     seed=k)[1]] for k, v in enumerate(levels)])
    same_p, same_n = inside_out_levels(lp, ln, levels, target.faces, tp, tn, target.vertices, 0, seed=0)
    assert np.allclose(same_p, lp) and np.allclose(same_n, ln)
    cut_p, _ = inside_out_levels(lp, ln, levels, target.faces, tp, tn, target.vertices, 2, seed=0)
    assert np.allclose(cut_p[2], lp[2])  # rows past the cut are the levels themselves
    solid = SolidTest(target.vertices, target.faces)
    assert solid.inside(cut_p[0]).all()  # row 0: a ball inside the target
    centre = cut_p[0].mean(0)
    radius = np.linalg.norm(cut_p[0] - centre, axis=1)
    assert np.allclose(radius, radius.mean(), rtol=0.05) and radius.mean() <= INSCRIBED_FRACTION * 0.3 + 0.02
    with pytest.raises(ValueError, match="rows must lie in"):
        inside_out_levels(lp, ln, levels, target.faces, tp, tn, target.vertices, 4, seed=0)


def test_spec_refuses_more_inside_levels_than_levels():
    with pytest.raises(SpecError, match=r"ddk\.coarse_to_fine_inside"):
        DDKSection(coarse_to_fine_levels=4, coarse_to_fine_inside=5).check("ddk")
    with pytest.raises(SpecError, match=r"ddk\.coarse_to_fine_inside"):
        DDKSection(coarse_to_fine_levels=4, coarse_to_fine_inside=-1).check("ddk")
    DDKSection(coarse_to_fine_levels=4, coarse_to_fine_inside=4).check("ddk")
    with pytest.raises(SpecError, match=r"ddk\.coarse_to_fine_inside_kind: 'outside' is not one of"):
        DDKSection(coarse_to_fine_levels=4, coarse_to_fine_inside=4, coarse_to_fine_inside_kind="outside").check("ddk")
    with pytest.raises(SpecError, match=r"ddk\.coarse_to_fine_inside_kind: 'grown' rows end at the whole target.*= 4 \(got 2\)"):
        DDKSection(coarse_to_fine_levels=4, coarse_to_fine_inside=2, coarse_to_fine_inside_kind="grown").check("ddk")
    DDKSection(coarse_to_fine_levels=4, coarse_to_fine_inside=4, coarse_to_fine_inside_kind="grown").check("ddk")


def _spiky_target():
    """The ball with six spikes of test_scale_space (3000 vertices) and 4000 samples of it:
    (vertices, faces, points, normals)."""
    from test_scale_space import _spiky

    target_v, target_f = _spiky(3000)
    target = trimesh.Trimesh(target_v, target_f, process=False)
    points, face_index = trimesh.sample.sample_surface(target, 4000, seed=0)
    return target_v, target_f, points, target.face_normals[face_index]


def test_the_kernel_grows_out_from_inside_the_target():
    """Sphere (642 vertices) to the ball with six spikes of test_scale_space, 12 flow levels: with the
    first 8 cut to the target's inside, the sphere is inside the target after the first level's 30
    steps (through the levels it wraps the roundest level, outside the target's ball), and it still
    ends a valid mesh that fits the spikes as well."""
    import torch

    from pipeline.geometry.ddk import DDKConfig, DeformationKernel
    from pipeline.geometry.scale_space import conformal_flow, level_targets
    from pipeline.geometry.template import sphere_mesh
    from pipeline.geometry.topology import topology_from_faces
    from pipeline.quality import mesh_quality
    from test_scale_space import MESH

    v, f = sphere_mesh(642)
    target_v, target_f, points, normals = _spiky_target()
    flow = conformal_flow(target_v, target_f, 12, 0.0025, 1.0)
    lp, ln = level_targets(target_v, target_f, 12, 0.0025, 4000, seed=0, flow=flow)
    solid = SolidTest(target_v, target_f)
    template = torch.tensor(v, dtype=torch.float32)
    share_inside, quality = {}, {}
    for rows in (0, 8):
        p, n = inside_out_levels(lp, ln, flow[:0:-1], target_f, points, normals, target_v, rows, seed=0)
        cfg = DDKConfig(steps=600, interval=10, relaxation_steps=40, coarse_to_fine_levels=12, **MESH)
        out = DeformationKernel(cfg, template, topology_from_faces(f, len(v))).run(
            torch.tensor(points, dtype=torch.float32)[None], torch.tensor(normals, dtype=torch.float32)[None], [0],
            levels=(torch.from_numpy(p)[None], torch.from_numpy(n)[None]))
        after_first_level = out.frames[0, -4].double().numpy()  # step 30 (frames run from t = 0, step 600)
        share_inside[rows] = solid.inside(after_first_level).mean()
        quality[rows] = mesh_quality(out.frames[0, 0].double().numpy(), f, v, points, normals)
    assert share_inside[0] < 0.2 and share_inside[8] > 0.95  # measured 0.08 and 1.00
    assert quality[8]["watertight"] and quality[8]["euler_unchanged"]
    assert quality[8]["chamfer"] < 1.05 * quality[0]["chamfer"]  # measured 1.43e-3 against 1.50e-3


def _u_shape() -> trimesh.Trimesh:
    """Two prongs (x in [-1, -0.6] and [0.6, 1], y in [0, 2]) on a bar (y in [0, 0.4]), z in [-0.2, 0.2]:
    three overlapping boxes, inside where any is (the winding number's nonzero rule)."""
    boxes = [trimesh.creation.box(bounds=[[x0, y0, -0.2], [x1, y1, 0.2]])
             for x0, x1, y0, y1 in ((-1, -0.6, 0, 2), (0.6, 1, 0, 2), (-1, 1, 0, 0.4))]
    return trimesh.util.concatenate(boxes)


def test_inside_distance_runs_inside_the_solid():
    """In a ball the inside distance is the straight one, up to the 26-neighbour grid's 13% (along
    the axes and diagonals exact); across a U it runs down one
    prong, along the bar and up the other: from the top of one prong to the top of the other 1.6
    apart, at least 1.4 + 1.2 + 1.4 (each prong's top to the bar, centre to centre, less the corners)."""
    ball = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    voxels, d = inside_distance(SolidTest(ball.vertices, ball.faces), np.full(3, -1.1), np.full(3, 1.1), 0.05,
                                np.zeros(3))
    far = np.linalg.norm(voxels, axis=1) > 0.3
    ratio = d[far] / np.linalg.norm(voxels[far], axis=1)
    assert ratio.min() > 0.99 and ratio.max() < 1.14 and np.median(ratio) < 1.1, (ratio.min(), ratio.max())
    u = _u_shape()
    voxels, d = inside_distance(SolidTest(u.vertices, u.faces), np.array([-1.1, -0.1, -0.3]),
                                np.array([1.1, 2.1, 0.3]), 0.04, np.array([-0.8, 1.8, 0.0]))
    other = d[np.argmin(np.linalg.norm(voxels - [0.8, 1.8, 0.0], axis=1))]
    same = d[np.argmin(np.linalg.norm(voxels - [-0.8, 1.0, 0.0], axis=1))]
    assert other > 1.4 + 1.2 + 1.4 and abs(same - 0.8) < 0.05, (other, same)


def test_grown_levels_start_from_a_ball_hold_each_other_and_end_at_the_target():
    """The ball with six spikes grown from inside over 8 rows: row 0 a ball inside the target, every
    row inside the target (its samples within a sample spacing of it or inside), the share of the
    target's samples each row reaches never falling, and the last row the whole target."""
    target_v, target_f, points, normals = _spiky_target()
    p, n = grown_levels(points, normals, target_v, target_f, 8, 3000, seed=0)
    assert p.shape == n.shape == (8, 3000, 3) and np.allclose(np.linalg.norm(n, axis=-1), 1.0, atol=1e-6)
    solid = SolidTest(target_v, target_f)
    spacing = float(np.median(cKDTree(points).query(points, k=2)[0][:, 1]))
    centre, largest = inscribed_ball(points, normals, solid)
    assert np.allclose(np.linalg.norm(p[0] - centre, axis=1), INSCRIBED_FRACTION * largest) and solid.inside(p[0]).all()
    reached = []
    for row in range(8):
        gap, _ = cKDTree(points).query(p[row])
        assert (solid.inside(p[row]) | (gap < spacing)).all(), row
        reached.append(float((cKDTree(p[row]).query(points)[0] < 3 * spacing).mean()))
    assert all(b >= a - 0.01 for a, b in zip(reached, reached[1:])), reached
    assert reached[1] < 0.5 and reached[-1] > 0.99, reached  # the spikes' tips come last


def test_the_kernel_grows_out_through_grown_rows():
    """Sphere (642 vertices) to the ball with six spikes through 12 grown rows (no flow): inside the
    target after the first row's steps, and a valid mesh that fits the spikes about as well as through
    the flow's levels."""
    import torch

    from pipeline.geometry.ddk import DDKConfig, DeformationKernel
    from pipeline.geometry.scale_space import conformal_flow, level_targets
    from pipeline.geometry.template import sphere_mesh
    from pipeline.geometry.topology import topology_from_faces
    from pipeline.quality import mesh_quality
    from test_scale_space import MESH

    v, f = sphere_mesh(642)
    target_v, target_f, points, normals = _spiky_target()
    flow = conformal_flow(target_v, target_f, 12, 0.0025, 1.0)
    lp, ln = level_targets(target_v, target_f, 12, 0.0025, 4000, seed=0, flow=flow)
    template = torch.tensor(v, dtype=torch.float32)
    out = {}
    rows = {"flow": inside_out_levels(lp, ln, flow[:0:-1], target_f, points, normals, target_v, 0, seed=0),
            "grown": [a.astype(np.float32) for a in grown_levels(points, normals, target_v, target_f, 12, 4000, 0)]}
    for kind, (p, n) in rows.items():
        cfg = DDKConfig(steps=600, interval=10, relaxation_steps=40, coarse_to_fine_levels=12, **MESH)
        out[kind] = DeformationKernel(cfg, template, topology_from_faces(f, len(v))).run(
            torch.tensor(points, dtype=torch.float32)[None], torch.tensor(normals, dtype=torch.float32)[None], [0],
            levels=(torch.from_numpy(p)[None], torch.from_numpy(n)[None])).frames[0]
    assert SolidTest(target_v, target_f).inside(out["grown"][-4].double().numpy()).mean() > 0.95  # step 30
    quality = {k: mesh_quality(x[0].double().numpy(), f, v, points, normals) for k, x in out.items()}
    assert quality["grown"]["watertight"] and quality["grown"]["euler_unchanged"]
    assert quality["grown"]["chamfer"] < 1.1 * quality["flow"]["chamfer"], quality  # measured 1.58e-3 against 1.50e-3


def test_ddk_stage_grows_every_level_without_the_flow(tmp_path, monkeypatch):
    """mesh_demo.toml with all 6 levels grown inside the target and area-weighted relaxation: the
    conformal flow is not computed (it would not be read), and the meshes are valid and fit."""
    import zarr

    import pipeline.stages.deform as deform
    from test_scale_space import demo_mesh_store, final_frame_quality

    def no_flow(*args, **kwargs):
        raise AssertionError("the flow was computed although every level is grown")

    monkeypatch.setattr(deform, "conformal_flow", no_flow)
    spec, _ = demo_mesh_store(tmp_path, coarse_to_fine_inside=6, coarse_to_fine_inside_kind="grown",
                              tangential_weights="area")
    for s, q in enumerate(final_frame_quality(zarr.open_group(str(spec.trajectory_store), mode="r"))):
        assert q["watertight"] and q["euler_unchanged"] and q["chamfer"] < 0.01, (s, q)


def test_ddk_stage_cuts_the_levels_and_redoes_a_shape_alike(tmp_path, monkeypatch):
    """mesh_demo.toml with 6 levels, the first 3 cut to the target's inside: the stage reads the
    targets' samples and normals for the cut (also without the normal term), writes valid meshes,
    and recomputes a shape bit for bit; a target whose levels cannot be cut is named, with the
    field that turns the cut off."""
    import zarr

    import pipeline.stages.deform as deform
    from pipeline.stages.deform import run_ddk
    from pipeline.stages.interim import StageError
    from test_scale_space import demo_mesh_store, final_frame_quality

    # lambda_n = 0: the kernel itself needs no normals, the cut still does
    spec, quiet = demo_mesh_store(tmp_path, coarse_to_fine_inside=3, lambda_n=0.0)
    g = zarr.open_group(str(spec.trajectory_store), mode="r")
    first = np.asarray(g["frames"][0])
    for s, q in enumerate(final_frame_quality(g)):
        assert q["watertight"] and q["euler_unchanged"] and q["chamfer"] < 0.01, (s, q)
    run_ddk(spec, device="cpu", console=quiet, redo=("0",))
    assert np.array_equal(np.asarray(zarr.open_group(str(spec.trajectory_store), mode="r")["frames"][0]), first)

    def refuse(*args, **kwargs):
        raise ValueError("inscribed_ball: no point moved inward from the samples lies inside the mesh")

    monkeypatch.setattr(deform, "inside_out_levels", refuse)
    with pytest.raises(StageError, match=r"shape 0 of .*normalized.zarr.*outward faces.*coarse_to_fine_inside = 0"):
        run_ddk(spec, device="cpu", console=quiet, redo=("0",))
    assert np.array_equal(np.asarray(zarr.open_group(str(spec.trajectory_store), mode="r")["frames"][0]), first)
