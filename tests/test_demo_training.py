"""Acceptance of the generator on the demo: the shipped demo spec's [train], as `make demo` runs it.

Judged as a user judges a generator: on the val and test shapes, which it never trained on, with
figures a do-nothing model fails (trainer.heldout):

* coverage: held-out shapes lie closer to their nearest sample than to the template (<= 0.6x);
* fidelity: samples lie about as close to held-out shapes as replayed training shapes do (<= 1.3x);
* diversity: the samples differ from each other at least half as much as the data does;
* the samples' spread of min/max axis-extent ratio (rods and slabs vs spheres and cubes) covers
  the held-out interquartile range.

Slow tier (`make test-slow`): it precomputes and trains the demo, as `make demo` does.
"""

import numpy as np
import pytest
import torch
import zarr

from data_specs import SPLITS
from trainer.heldout import heldout_figures
from trainer.sample import load_network, sample
from trainer.schedules import rule_from_checkpoint
from trainer.train import FitResult, evaluate_pairs

pytestmark = pytest.mark.slow

N_SAMPLES = 48  # stable figures: about 4 samples per held-out shape
N_REPLAYED = 32


@pytest.fixture(scope="module")
def demo_fit(demo_full, tmp_path_factory):
    """Trained as `make demo` trains: two DDP processes (torchrun) on the shipped spec."""
    import subprocess
    import sys
    from pathlib import Path

    out = tmp_path_factory.mktemp("demo_fit")
    torchrun = Path(sys.executable).with_name("torchrun")
    subprocess.run([str(torchrun), "--standalone", "--nproc_per_node", "2", "-m", "trainer", "fit", demo_full.path,
                    "--store", str(demo_full.trajectory_store), "--output", str(out), "--device", "cpu"],
                   check=True, cwd=Path(__file__).resolve().parents[1])
    return FitResult(out / "checkpoint.pt", float("nan"), out / "metrics.jsonl", demo_full.train.max_steps)


@pytest.fixture(scope="module")
def figures(demo_full, demo_fit):
    demo = demo_full
    g = zarr.open_group(str(demo.trajectory_store), mode="r")
    split = np.asarray(g["split"][:])
    targets = np.asarray(g["target_points"][:])
    heldout = targets[split != SPLITS["train"]]
    replayed = targets[np.flatnonzero(split == SPLITS["train"])[:N_REPLAYED]]
    samples = sample(demo_fit.checkpoint, n=N_SAMPLES, seed=1).samples
    f = heldout_figures(samples, heldout, replayed, np.asarray(g["template_vertices"][:]))
    print(f"\ndemo, held-out figures: {f.summary()}")
    return f


def test_demo_samples_cover_the_heldout_shapes(figures):
    assert figures.coverage <= 0.6, figures


def test_demo_samples_are_as_close_to_unseen_shapes_as_real_shapes_are(figures):
    assert figures.fidelity <= 1.3, figures


def test_demo_samples_differ_from_each_other(figures):
    assert figures.diversity >= 0.5, figures


def test_demo_samples_span_rods_slabs_and_round_shapes(figures):
    assert figures.extent_spread_covers_iqr, figures


def test_demo_reverse_step_beats_the_identity_step_on_heldout_pairs(demo_full, demo_fit):
    demo = demo_full
    net, ckpt = load_network(demo_fit.checkpoint, torch.device("cpu"))
    val = evaluate_pairs(net, demo.train_stores, rule_from_checkpoint(ckpt), split="val")
    print(f"\ndemo step error / identity on val pairs: {val['model'] / val['identity']:.3f}")
    assert val["model"] < 0.5 * val["identity"], val
