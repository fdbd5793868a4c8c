"""Step sampling: hand-computed visit counts and weights, the unbiased epoch mean, the stream."""

from collections import Counter

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from data_specs import SpecError, load_spec, mock_trajectory_store
from trainer.data import TrajectoryPairs
from trainer.step_sampling import motion_repeats, step_motion, store_repeats, uniform_repeats


def test_step_motion_by_hand():
    # one shape, 2 vertices, frames 0 -> 1 move vertex 0 by (3, 0, 0); 1 -> 2 move both by (0, 1, 0)
    f = np.zeros((1, 3, 2, 3))
    f[0, 1, 0] = [3, 0, 0]
    f[0, 2] = f[0, 1] + [0, 1, 0]
    # mean over 2 vertices x 3 coordinates of the squared step: 9/6 and 2/6
    np.testing.assert_allclose(step_motion(f), [0.0, np.sqrt(9 / 6), np.sqrt(2 / 6)])


def test_motion_repeats_by_hand():
    # K-1 = 4 steps with motion 1, 1, 2, 4 (sum 8): factor 2 -> 2 * 4 * p = 1, 1, 2, 4
    repeats, weights = motion_repeats(np.array([0.0, 1, 1, 2, 4]))
    assert repeats.tolist() == [0, 1, 1, 2, 4]
    # sum m = 8, K-1 = 4: w = 2 / m
    np.testing.assert_allclose(weights, [0, 2, 2, 1, 0.5])
    # a step that barely moves is still visited once
    repeats, _ = motion_repeats(np.array([0.0, 1e-9, 1, 1]))
    assert repeats.tolist() == [0, 1, 3, 3]


def test_weighted_epoch_mean_equals_uniform_mean():
    rng = np.random.default_rng(0)
    motion = np.concatenate([[0.0], rng.uniform(0.01, 1.0, 9)])
    loss = rng.uniform(0, 5, 10)  # per-step loss, entry 0 unused
    m, w = motion_repeats(motion)
    assert (m[1:] >= 1).all()
    assert np.sum(m * w * loss) / m.sum() == pytest.approx(loss[1:].mean(), rel=1e-12)


def test_motion_repeats_reject_bad_input_and_handle_no_motion():
    with pytest.raises(ValueError, match="motion"):
        motion_repeats(np.array([0.0, np.nan, 1]))
    repeats, weights = motion_repeats(np.zeros(4))
    assert repeats.tolist() == [0, 1, 1, 1] and weights.tolist() == [0.0, 1.0, 1.0, 1.0]
    assert uniform_repeats(3)[1].tolist() == [0.0, 1.0, 1.0]


def test_stream_yields_each_pair_m_k_times_with_its_weight(tmp_path):
    path = tmp_path / "m.zarr"
    mock_trajectory_store(path, n_shapes=4, steps=10, interval=2, n_points=32)
    paths = [str(path)]
    base = TrajectoryPairs(paths, split=None)
    reps = store_repeats(paths, base.infos, "motion")
    m, w = reps[0]
    assert m[1:].min() >= 1 and m[1:].sum() > 5  # K = 6: 5 steps, longer epoch than uniform
    seen, weights = Counter(), {}
    for rank in range(2):
        ds = TrajectoryPairs(paths, split=None, shuffle_buffer=5, seed=1, rank=rank, world_size=2, repeats=reps)
        for batch in DataLoader(ds, batch_size=3, num_workers=2):
            for s, k, wt in zip(batch["shape"].tolist(), batch["k"].tolist(), batch["weight"].tolist()):
                seen[(s, k)] += 1
                weights[k] = wt
    assert seen == {(s, k): int(m[k]) for s in range(4) for k in range(1, 6)}
    np.testing.assert_allclose([weights[k] for k in range(1, 6)], w[1:], rtol=1e-6)
    assert ds.pairs_per_epoch == 4 * int(m[1:].sum())
    uniform = next(iter(DataLoader(TrajectoryPairs(paths, split=None), batch_size=4)))
    assert torch.equal(uniform["weight"], torch.ones(4))


def test_step_sampling_is_validated(tmp_path):
    spec = tmp_path / "s.toml"
    spec.write_text('[experiment]\nname = "x"\ntask = "pointcloud"\n[train]\nstep_sampling = "often"\n')
    with pytest.raises(SpecError, match=r"\[train\]\.step_sampling: .often. is not one of"):
        load_spec(spec)
