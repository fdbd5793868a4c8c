"""The face kernel on the shared ICT faces: does the deformation follow the expression's motion?

Targets are given as shuffled surface samples (no vertex correspondence), and the error is
measured per vertex against the true expression mesh (same topology as the neutral).
"""

from dataclasses import replace

import numpy as np
import pytest
import torch

from conftest import shared_path
from data_specs import SPECS_DIR, load_spec
from pipeline.geometry.ddk import DDKConfig, DeformationKernel
from pipeline.geometry.normalize import normalize_vertices
from pipeline.geometry.topology import topology_from_faces
from pipeline.geometry.surface import sample_surface
from pipeline.io.meshes import load_mesh

EXPRESSIONS = ("jawOpen", "mouthSmile_L")
STEPS = 100  # reduced from the specs' 500, with the same total pull (tau and eta scaled below)


@pytest.fixture(scope="module")
def faces():
    folder = shared_path("faces", "neutral.obj").parent
    neutral, f = load_mesh(folder / "neutral.obj")
    template, center, scale = normalize_vertices(neutral, "unit_bbox")  # one frame for all: motion is kept
    rng = np.random.default_rng(0)
    points, normals, truth = [], [], []
    for i, name in enumerate(EXPRESSIONS):
        v, f_expr = load_mesh(folder / f"{name}.obj")
        assert np.array_equal(f_expr, f), "expressions share the neutral's topology"
        v = (v - center) / scale
        p, n = sample_surface(v, f, 10000, seed=10 + i)
        order = rng.permutation(len(p))  # no correspondence, in any order
        points.append(p[order])
        normals.append(n[order])
        truth.append(v)
    return template, f, np.stack(points), np.stack(normals), np.stack(truth)


def _run(section, faces) -> np.ndarray:
    template, f, points, normals, truth = faces
    shrink = section.steps / STEPS
    cfg = DDKConfig.from_section(section)
    if cfg.solver == "arap":
        cfg = replace(cfg, eta=min(1.0, cfg.eta * shrink))
    else:
        cfg = replace(cfg, relaxation_steps=cfg.tau / shrink)
    cfg = replace(cfg, steps=STEPS, interval=STEPS)
    t = torch.tensor(template, dtype=torch.float32)
    kernel = DeformationKernel(cfg, t, topology_from_faces(f, len(t)))
    out = kernel.run(torch.tensor(points), torch.tensor(normals), seeds=list(range(len(points))))
    final = out.frames[:, 0].numpy()
    err = np.linalg.norm(final - truth, axis=-1).mean(-1)
    moved = np.linalg.norm(truth - template, axis=-1).mean(-1)
    return err / moved  # (expressions,) error-to-displacement ratio


@pytest.mark.slow
def test_face_kernel_follows_the_motion_better_than_the_paper_kernel(faces):
    paper = _run(load_spec(SPECS_DIR / "face_ict_paper.toml").ddk, faces)
    ours = _run(load_spec(SPECS_DIR / "face_ict.toml").ddk, faces)
    print("error / true displacement, paper kernel", paper.round(3), "face kernel", ours.round(3))
    assert np.all(ours < 0.93 * paper), (paper, ours)
    assert np.all(ours < 0.95), ours


@pytest.mark.slow
def test_border_matches_open_the_jaw(faces):
    """jawOpen's chin moves along the skin, which nearest-point matches do not see; the mask's
    borders (the lower lip's, the chin's outline) move with it, and the border matches see them.
    Measured at these 100 steps: jawOpen 0.867 -> 0.353, mouthSmile_L 0.763 -> 0.747."""
    section = load_spec(SPECS_DIR / "face_ict.toml").ddk
    assert section.border_weight > 0
    with_borders = _run(section, faces)
    without = _run(replace(section, border_weight=0.0), faces)
    print("error / true displacement, without border matches", without.round(3), "with", with_borders.round(3))
    jaw_open = EXPRESSIONS.index("jawOpen")
    assert with_borders[jaw_open] < 0.7 * without[jaw_open], (without, with_borders)
    assert np.all(with_borders < without + 0.02), (without, with_borders)
