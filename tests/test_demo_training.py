"""Acceptance of the trainer on the demo store: the shipped demo spec's [train], as `make demo` runs it.

The tiny latent model trained for the spec's few hundred steps must (1) predict the reverse
step better than the identity step by a margin, on training and on held-out shapes, and (2)
generate shapes from the template that lie closer (chamfer) to the training shapes than the
template does, both unconditionally (z from the prior) and when reconstructing a training shape.
"""

import numpy as np
import pytest
import torch
import zarr
from scipy.spatial import cKDTree

from data_specs import SPLITS
from trainer.sample import load_network, sample
from trainer.train import FitOptions, evaluate_pairs, fit


def chamfer(a: np.ndarray, b: np.ndarray) -> float:
    """Squared-distance chamfer, mean per direction, summed (the metrics' CD)."""
    return float((cKDTree(b).query(a)[0] ** 2).mean() + (cKDTree(a).query(b)[0] ** 2).mean())


@pytest.fixture(scope="module")
def demo_fit(demo, tmp_path_factory):
    opts = FitOptions.from_section(demo.train, demo.train_stores, tmp_path_factory.mktemp("demo_fit"), device="cpu")
    assert opts.max_steps <= 1000, "the demo budget is a few hundred steps"
    return fit(opts)


@pytest.fixture(scope="module")
def demo_arrays(demo):
    g = zarr.open_group(str(demo.trajectory_store), mode="r")
    train = np.flatnonzero(np.asarray(g["split"][:]) == SPLITS["train"])
    return np.asarray(g["target_points"][:])[train], np.asarray(g["template_vertices"][:])


def test_demo_training_beats_the_identity_step(demo, demo_fit):
    net, _ = load_network(demo_fit.checkpoint, torch.device("cpu"))
    train = evaluate_pairs(net, demo.train_stores, split="train")
    val = evaluate_pairs(net, demo.train_stores, split="val")
    print(f"\ndemo step error / identity: train {train['model'] / train['identity']:.3f}, "
          f"val {val['model'] / val['identity']:.3f}")
    assert train["model"] < 0.8 * train["identity"], train
    assert val["model"] < 0.85 * val["identity"], val


def test_demo_samples_land_closer_to_the_training_shapes_than_the_template(demo_fit, demo_arrays):
    targets, template = demo_arrays

    def nearest(x):
        return min(chamfer(x, t) for t in targets)

    generated = sample(demo_fit.checkpoint, n=16, seed=0).samples
    assert np.isfinite(generated).all()
    to_nearest = np.mean([nearest(x) for x in generated])
    # conditional: reconstructing training shapes through the encoder lands near each one
    own = targets[:8]
    recon = sample(demo_fit.checkpoint, n=8, seed=0, condition=own).samples
    to_own = np.mean([chamfer(r, t) for r, t in zip(recon, own)])
    template_to_own = np.mean([chamfer(template, t) for t in own])
    print(f"\ndemo chamfer to the nearest training shape: samples {to_nearest:.5f}, template {nearest(template):.5f}; "
          f"reconstructions to their own shape {to_own:.5f}, template {template_to_own:.5f}")
    assert to_nearest < nearest(template), (to_nearest, nearest(template))
    assert to_own < 0.85 * template_to_own, (to_own, template_to_own)
