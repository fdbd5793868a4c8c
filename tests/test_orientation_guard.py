"""Steps that turn no face over (`[ddk] orientation_backtracks`, pipeline/geometry/orientation_guard.py)."""

import numpy as np
import pytest
import torch
from data_specs import SpecError
from data_specs.spec import DDKSection
from pipeline.geometry.ddk import DDKConfig, DeformationKernel
from pipeline.geometry.orientation_guard import clip_reversing_step, face_normals_unnormalised, reversed_faces
from pipeline.geometry.template import sphere_mesh
from conftest import sphere_and_box_samples


def _two_apart():
    """Two separate triangles in the plane z = 0, both counter-clockwise (normal +z)."""
    before = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [5, 0, 0], [6, 0, 0], [5, 1, 0]]], dtype=torch.float64)
    return before, torch.tensor([[0, 1, 2], [3, 4, 5]])


def test_a_reversing_step_is_halved_by_hand():
    """Vertex 2 steps from (0, 1) to (0.2, -2), through the edge 0-1: the first triangle turns over.
    Half way back it is at (0.1, -0.5), still over; a quarter of the step, (0.05, 0.25), is not. The
    second triangle tilts without turning over and keeps its whole step."""
    before, faces = _two_apart()
    after = before.clone()
    after[0, 2] = torch.tensor([0.2, -2.0, 0.0])
    after[0, 5] = torch.tensor([5.0, 2.0, 1.0])
    clipped, n = clip_reversing_step(before, after, faces, backtracks=2)
    assert n == 1
    assert torch.allclose(clipped[0, 2], torch.tensor([0.05, 0.25, 0.0], dtype=torch.float64))
    assert torch.equal(clipped[0, 3:], after[0, 3:]) and torch.equal(clipped[0, :2], before[0, :2])
    once, _ = clip_reversing_step(before, after, faces, backtracks=1)  # one halving is not enough: undone
    assert torch.equal(once[0, 2], before[0, 2]) and torch.equal(once[0, 5], after[0, 5])
    same, n = clip_reversing_step(before, before + 0.01, faces, backtracks=2)  # nothing turns over
    assert n == 0 and torch.equal(same, before + 0.01)


def test_a_fixed_reference_orientation_is_kept_by_hand():
    """reference_normals: a face may turn slowly over a series of steps, none of which reverses it
    against the step before. The face (0,0,0), (1,0,0), c with c = (0, cos a, sin a) has normal
    (0, -sin a, cos a); c rotates from a = 70 to 130 degrees: against the normal before the step
    (dot 0.50) it is not reversed, against the reference +z (cos 130 < 0) it is. Half way, c =
    (0, -0.150, 0.853), still against +z; a quarter of the way, (0, 0.096, 0.896), is not."""
    def corner(degrees):
        a = np.radians(degrees)
        return [0.0, np.cos(a), np.sin(a)]

    before = torch.tensor([[[0.0, 0, 0], [1, 0, 0], corner(70)]], dtype=torch.float64)
    after = torch.tensor([[[0.0, 0, 0], [1, 0, 0], corner(130)]], dtype=torch.float64)
    faces = torch.tensor([[0, 1, 2]])
    unchanged, n = clip_reversing_step(before, after, faces, backtracks=3)
    assert n == 0 and torch.equal(unchanged, after)
    reference = torch.tensor([[[0.0, 0.0, 1.0]]], dtype=torch.float64)
    kept, n = clip_reversing_step(before, after, faces, backtracks=3, reference_normals=reference)
    assert n == 1
    assert torch.allclose(kept[0, 2], before[0, 2] + 0.25 * (after[0, 2] - before[0, 2]))
    assert abs(float(kept[0, 2, 1]) - 0.0959) < 1e-3 and float(face_normals_unnormalised(kept, faces)[0, 0, 2]) > 0


def test_no_face_turns_over_after_a_wild_step_and_the_rest_keep_theirs():
    v, f = sphere_mesh(300)
    before = torch.tensor(v, dtype=torch.float64)[None].repeat(2, 1, 1)
    faces = torch.tensor(f)
    after = before + 0.06 * torch.randn(before.shape, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    normals = face_normals_unnormalised(before, faces)
    assert reversed_faces(normals, after, faces).sum() > 10  # some faces turn over
    clipped, n = clip_reversing_step(before, after, faces, backtracks=3)
    assert n == int(reversed_faces(normals, after, faces).sum())
    assert not reversed_faces(normals, clipped, faces).any()
    first = torch.zeros(before.shape[:2], dtype=torch.bool)  # the corners of the faces turned over at first
    for b in range(2):
        first[b, faces[reversed_faces(normals[b:b + 1], after[b:b + 1], faces)[0]].flatten()] = True
    cut = ~(clipped == after).all(-1)  # (B, V): the vertices whose step was cut
    assert (cut | ~first).all()  # every corner of a face turned over is moved back
    assert cut.sum() < 0.9 * cut.numel()  # and most vertices keep their whole step


def _kernel_case(backtracks: int, compiled=None):
    """Sphere to box at eta = 1 with noise: a few faces turn over within a step unguarded. Returns
    (faces turned over within a step, summed over the run; the final chamfer)."""
    template, topo, y, normals = sphere_and_box_samples()
    cfg = DDKConfig(steps=60, interval=30, eta=1.0, lambda_c=1.0, lambda_e=0.6, lambda_n=0.01, lambda_l=0.15,
                    lambda_p=0.01, laplacian_reference="template", noise_std_start=1e-3,
                    orientation_backtracks=backtracks)
    kernel = DeformationKernel(cfg, template, topo, compiled=compiled)
    turned, step, faces = [0], kernel.step, topo.faces

    def counted(x, *args, **kwargs):
        moved = step(x, *args, **kwargs)
        turned[0] += int(reversed_faces(face_normals_unnormalised(x, faces), moved, faces).sum())
        return moved

    kernel.step = counted
    result = kernel.run(y, normals, [0])
    return turned[0], float(result.final_chamfer[0])


def test_the_kernel_turns_no_face_over_with_the_guard_on_both_paths():
    unguarded, _ = _kernel_case(0)
    assert unguarded > 0
    guarded, fit = _kernel_case(4)
    slow, slow_fit = _kernel_case(4, compiled=False)
    assert guarded == 0 and slow == 0
    assert fit == pytest.approx(slow_fit, rel=0.05)


def test_orientation_backtracks_is_validated_and_needs_a_mesh():
    with pytest.raises(SpecError, match="orientation_backtracks"):
        DDKSection(orientation_backtracks=-1).check("ddk")
    with pytest.raises(ValueError, match="orientation_backtracks"):
        DeformationKernel(DDKConfig(steps=4, interval=2, lambda_c=1.0, orientation_backtracks=2), torch.zeros((10, 3)))
    assert np.isfinite(_kernel_case(0)[1])
