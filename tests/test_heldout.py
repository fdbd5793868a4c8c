"""The held-out generation figures (trainer.heldout): hand-computed values and the do-nothing yardsticks."""

import numpy as np
import pytest
from conftest import chamfer

from trainer.heldout import extent_ratio, heldout_figures


def _box(rng, extents, n=64):
    return (rng.uniform(-0.5, 0.5, size=(n, 3)) * np.asarray(extents)).astype(np.float64)


@pytest.fixture
def clouds(rng):
    heldout = np.stack([_box(rng, e) for e in ([1, 1, 1], [1, 0.2, 0.2], [1, 1, 0.1], [0.5, 0.5, 1])])
    replayed = np.stack([_box(rng, e) for e in ([1, 0.9, 1], [1, 0.3, 0.2], [0.9, 1, 0.15])])
    template = _box(rng, [0.8, 0.8, 0.8])
    return heldout, replayed, template


def test_extent_ratio_by_hand():
    c = np.array([[[0, 0, 0], [2, 1, 0.5]], [[0, 0, 0], [1, 1, 1]]], float)
    assert extent_ratio(c) == pytest.approx([0.25, 1.0])


def test_figures_by_hand(clouds):
    heldout, replayed, template = clouds
    samples = heldout[[0, 1]] + 0.01
    f = heldout_figures(samples, heldout, replayed, template)
    to_sample = np.mean([min(chamfer(h, s) for s in samples) for h in heldout])
    to_template = np.mean([chamfer(h, template) for h in heldout])
    fid = np.mean([min(chamfer(s, h) for h in heldout) for s in samples])
    fid_r = np.mean([min(chamfer(r, h) for h in heldout) for r in replayed])
    pair_s = chamfer(samples[0], samples[1])
    pair_h = np.mean([chamfer(a, b) for i, a in enumerate(heldout) for j, b in enumerate(heldout) if i != j])
    assert f.coverage == pytest.approx(to_sample / to_template, rel=1e-9)
    assert f.fidelity == pytest.approx(fid / fid_r, rel=1e-9)
    assert f.diversity == pytest.approx(pair_s / pair_h, rel=1e-9)
    assert f.n_samples == 2 and f.n_heldout == 4 and f.n_replayed == 3


def test_the_template_as_samples_covers_nothing_and_has_no_diversity(clouds):
    heldout, replayed, template = clouds
    f = heldout_figures(np.stack([template] * 5), heldout, replayed, template)
    assert f.coverage == pytest.approx(1.0)
    assert f.diversity == pytest.approx(0.0)
    assert not f.extent_spread_covers_iqr


def test_replaying_the_yardstick_scores_fidelity_one(clouds):
    heldout, replayed, template = clouds
    f = heldout_figures(replayed, heldout, replayed, template)
    assert f.fidelity == pytest.approx(1.0)
    # the held-out shapes themselves: perfect coverage and their own spread
    g = heldout_figures(heldout, heldout, replayed, template)
    assert g.coverage == pytest.approx(0.0) and g.diversity == pytest.approx(1.0) and g.extent_spread_covers_iqr


def test_non_finite_samples_are_refused(clouds):
    heldout, replayed, template = clouds
    bad = heldout.copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="samples hold non-finite"):
        heldout_figures(bad, heldout, replayed, template)
