"""A tiny face model, trained briefly, animates the neutral face toward a given expression.

The store is the face configuration (face_ict.toml's [ddk] weights) at reduced size: one
expression (jawOpen, the largest motion, around the mouth), 60 DDK steps kept every 4th.  The
tiny latent model is trained for 150 steps and sampled conditioned on the expression's target
points; the per-vertex error along the sampled animation must fall step by step.

Its references are the DDK's own final frame (the model's training target) and the true
expression, which the face kernel only partly reaches (about 0.9 of the neutral's distance at
this reduced size), so the margin toward the truth is small by construction.

One expression, not several: while writing this test, the tiny model trained on two expressions
(jawOpen, jawForward) for 400 steps barely learned them (one-step error 0.996 of the identity
step's), because the kernel's motion is mostly per-shape sliding along the surface that only the
latent could tell apart.
"""

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
import zarr
from typer.testing import CliRunner

from conftest import shared_path
from data_specs import SPECS_DIR, load_spec
from pipeline.cli import app as pipeline_app
from trainer.sample import sample
from trainer.train import FitOptions, fit

EXPRESSION = "jawOpen"
STEPS, INTERVAL = 60, 4
# relaxation (gradient solver) over the same fraction of the run as the shipped 20 of 500 steps,
# rounded up; every other [ddk] field, the solver included, is the shipped one
REDUCED = {"steps": STEPS, "interval": INTERVAL, "relaxation_steps": 3.0, "batch_size": 1}


def _toml_value(value) -> str:
    return json.dumps(list(value) if isinstance(value, tuple) else value)  # JSON scalars/lists are TOML literals


def _face_spec(tmp: Path, faces: Path) -> Path:
    """face_ict.toml's [ddk] weights (whatever fields they have) at the reduced size, one expression."""
    import dataclasses

    ddk = {**dataclasses.asdict(load_spec(SPECS_DIR / "face_ict.toml").ddk), **REDUCED}
    ddk_lines = "\n".join(f"{k} = {_toml_value(v)}" for k, v in ddk.items() if v is not None)
    spec = tmp / "face_tiny.toml"
    spec.write_text(f"""
[experiment]
name = "face_tiny"
task = "face"
seed = 0
output = "{tmp / 'out'}"
[source]
path = "{faces / (EXPRESSION + '.obj')}"
split_fractions = [1.0, 0.0, 0.0]
[normalize]
convention = "unit_bbox"
shared = true
n_points = 2048
[template]
kind = "given"
path = "{faces / 'neutral.obj'}"
[ddk]
{ddk_lines}
""")
    return spec


def _mean_error(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a - b, axis=-1).mean())


@pytest.mark.slow
def test_tiny_face_model_animates_toward_expression(tmp_path):
    faces = shared_path("faces")
    shared_path("faces", "neutral.obj")
    result = CliRunner().invoke(pipeline_app, ["precompute", str(_face_spec(tmp_path, faces)), "--device", "cpu"])
    assert result.exit_code == 0, result.output
    store = tmp_path / "out" / "trajectories.zarr"
    g = zarr.open_group(str(store), mode="r")
    norm = zarr.open_group(str(tmp_path / "out" / "normalized.zarr"), mode="r")
    assert list(g["shape_id"][:]) == [EXPRESSION]
    ddk_final = np.asarray(g["frames"][0, 0], dtype=np.float64)  # frame 0: t = 0, the kernel's end
    template = np.asarray(g["template_vertices"][:], dtype=np.float64)
    true = (trimesh.load(faces / f"{EXPRESSION}.obj", process=False).vertices - np.asarray(norm["center"][0])) \
        / float(norm["scale"][0])
    assert true.shape == template.shape, "the expression has the neutral's topology"

    fitted = fit(FitOptions(stores=(str(store),), output=str(tmp_path / "fit"), model_size="tiny",
                            conditioning="latent", batch_size=2, max_steps=150, lr=1e-3, beta=1e-8,
                            log_every=10, checkpoint_every=150, device="cpu", shuffle_buffer=32))
    condition = np.asarray(g["target_points"][:1])  # the expression as surface samples, no correspondence
    out = sample(fitted.checkpoint, n=1, trajectory=True, condition=condition, seed=0)
    traj = out.trajectory[0]
    assert traj.shape == (STEPS // INTERVAL + 1, *template.shape)
    np.testing.assert_allclose(traj[0], template, atol=1e-6)

    errors = np.array([_mean_error(x, ddk_final) for x in traj])  # (S + 1,) data units
    noise = 0.01 * errors[0]  # "monotonically, allowing small noise": 1% of the neutral's error per step
    rises = np.diff(errors)
    assert np.all(rises <= noise), f"error to the DDK final frame rises along the animation: {errors / errors[0]}"
    assert errors[-1] < 0.95 * errors[0], f"final error {errors[-1] / errors[0]:.3f} of the neutral's"

    # and toward the true expression, as far as the kernel itself gets there
    to_true = np.array([_mean_error(x, true) for x in traj])
    print("error to the DDK final frame", (errors / errors[0]).round(3), "to the true expression",
          (to_true / to_true[0]).round(3), "kernel's own", round(_mean_error(ddk_final, true) / to_true[0], 3))
    assert np.all(np.diff(to_true) <= 0.01 * to_true[0]), f"error to the true {EXPRESSION}: {to_true / to_true[0]}"
    assert to_true[-1] < 0.95 * to_true[0], f"error to the true {EXPRESSION}: {to_true / to_true[0]}"
