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
from conftest import chamfer

from data_specs import SPLITS
from trainer.evaluate import distances_to_shapes
from trainer.sample import load_network
from trainer.train import FitOptions, evaluate_pairs, fit


pytestmark = pytest.mark.slow  # trains the demo spec: about 4 minutes


@pytest.fixture(scope="module")
def demo_fit(demo, tmp_path_factory):
    opts = FitOptions.from_section(demo.train, demo.train_stores, tmp_path_factory.mktemp("demo_fit"), device="cpu")
    assert opts.max_steps <= 1000, "the demo budget is a few hundred steps"
    return fit(opts)


def test_demo_training_beats_the_identity_step(demo, demo_fit):
    net, _ = load_network(demo_fit.checkpoint, torch.device("cpu"))
    train = evaluate_pairs(net, demo.train_stores, split="train")
    val = evaluate_pairs(net, demo.train_stores, split="val")
    print(f"\ndemo step error / identity: train {train['model'] / train['identity']:.3f}, "
          f"val {val['model'] / val['identity']:.3f}")
    assert train["model"] < 0.8 * train["identity"], train
    assert val["model"] < 0.85 * val["identity"], val


def test_demo_samples_land_closer_to_the_training_shapes_than_the_template(demo, demo_fit):
    d = distances_to_shapes(demo_fit.checkpoint, demo.trajectory_store, split="train", n=16, n_reconstruct=8)
    print(f"\ndemo chamfer: {d}")
    assert d["samples_to_nearest"] < d["template_to_nearest"], d
    # conditional: reconstructing training shapes through the encoder lands near each one
    assert d["reconstructions_to_own"] < 0.85 * d["template_to_own"], d


def test_distances_to_shapes_by_hand(demo, demo_fit):
    """The helper's template figures, recomputed here from the store with an independent chamfer."""
    g = zarr.open_group(str(demo.trajectory_store), mode="r")
    train = np.flatnonzero(np.asarray(g["split"][:]) == SPLITS["train"])
    targets = np.asarray(g["target_points"][:])[train]
    template = np.asarray(g["template_vertices"][:])
    d = distances_to_shapes(demo_fit.checkpoint, demo.trajectory_store, split="train", n=1, n_reconstruct=2)
    assert d["shapes"] == len(train)
    assert d["template_to_nearest"] == pytest.approx(min(chamfer(template, t) for t in targets), rel=1e-5)
    assert d["template_to_own"] == pytest.approx(np.mean([chamfer(template, t) for t in targets[:2]]), rel=1e-5)
