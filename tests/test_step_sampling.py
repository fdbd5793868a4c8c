"""Step sampling: hand-computed visit counts and weights, the unbiased epoch mean, the stream."""

from collections import Counter

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

import zarr

from data_specs import SpecError, TrajectoryStore, load_spec, mock_trajectory_store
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


def _accelerating_store(path, n_shapes, steps, seed=0):
    """A mock store whose frame k sits at ((K-1)^2 - k^2) * 0.01 from the template: step k moves 2k - 1."""
    mock_trajectory_store(path, n_shapes=n_shapes, steps=steps, interval=2, n_points=32, seed=seed)
    g = zarr.open_group(str(path), mode="r+")
    template = np.asarray(g["template_vertices"][:], dtype=np.float64)
    K = g["frames"].shape[1]
    offsets = ((K - 1) ** 2 - np.arange(K) ** 2) * 0.01
    frames = template[None, None] + offsets[None, :, None, None] + np.zeros((n_shapes, 1, 1, 1))
    g["frames"][:] = frames.astype(np.float32)
    return path


def test_store_repeats_by_hand(tmp_path):
    path = _accelerating_store(tmp_path / "a.zarr", n_shapes=3, steps=10)  # K = 6, steps move 1, 3, 5, 7, 9
    (m, w), = store_repeats([TrajectoryStore(path)], "motion")
    # 2 * 5 * (1, 3, 5, 7, 9) / 25 = 0.4, 1.2, 2, 2.8, 3.6 -> 1, 1, 2, 3, 4 (at least 1); w = (11 / 5) / m
    assert m.tolist() == [0, 1, 1, 2, 3, 4]
    np.testing.assert_allclose(w, [0, 2.2, 2.2, 1.1, 2.2 / 3, 0.55])
    (mu, wu), = store_repeats([TrajectoryStore(path)], "uniform")
    assert mu.tolist() == [0, 1, 1, 1, 1, 1] and wu.tolist() == [0, 1, 1, 1, 1, 1]


def test_stream_yields_each_pair_m_k_times_with_its_weight(tmp_path):
    path = tmp_path / "m.zarr"
    mock_trajectory_store(path, n_shapes=4, steps=10, interval=2, n_points=32)
    paths = [str(path)]
    visits = np.array([0, 1, 2, 3, 4, 5])
    weights = np.array([0.0, 0.5, 0.6, 0.7, 0.8, 0.9])
    seen, seen_weights = Counter(), {}
    for rank in range(2):
        ds = TrajectoryPairs(paths, split=None, shuffle_buffer=5, seed=1, rank=rank, world_size=2,
                             repeats=[(visits, weights)])
        for batch in DataLoader(ds, batch_size=3, num_workers=2):
            for s, k, wt in zip(batch["shape"].tolist(), batch["k"].tolist(), batch["weight"].tolist()):
                seen[(s, k)] += 1
                seen_weights.setdefault(k, set()).add(round(wt, 6))
    assert seen == {(s, k): int(visits[k]) for s in range(4) for k in range(1, 6)}
    assert seen_weights == {k: {weights[k]} for k in range(1, 6)}
    assert ds.pairs_per_epoch == 4 * 15
    uniform = next(iter(DataLoader(TrajectoryPairs(paths, split=None), batch_size=4)))
    assert torch.equal(uniform["weight"], torch.ones(4))
    with pytest.raises(ValueError, match="need 6 entries"):
        TrajectoryPairs(paths, split=None, repeats=[(visits[:3], weights)])


def test_two_stores_weighted_epoch_mean_is_the_mean_over_all_pairs(tmp_path):
    """Stores of different K: one weight factor keeps the weighted epoch mean equal to the uniform one."""
    paths = [str(_accelerating_store(tmp_path / "a.zarr", 3, steps=10)),
             str(_accelerating_store(tmp_path / "b.zarr", 2, steps=16, seed=1))]
    reps = store_repeats([TrajectoryStore(p) for p in paths], "motion")
    assert reps[0][0].tolist() != [0] + [1] * 5 and len(reps[1][0]) == 9
    loss = {(st, k): 1.0 + 0.37 * k + st for st in range(2) for k in range(1, 9)}  # any per-pair loss
    def epoch_mean(ds):
        total = weight_sum = n = 0.0
        for item in ds:
            key = (int(item["store"]), int(item["k"]))
            total += float(item["weight"]) * loss[key]
            weight_sum += float(item["weight"])
            n += 1
        return total / n, weight_sum / n
    uniform_mean, _ = epoch_mean(TrajectoryPairs(paths, split="train"))
    weighted_mean, mean_weight = epoch_mean(TrajectoryPairs(paths, split="train", repeats=reps))
    assert weighted_mean == pytest.approx(uniform_mean, rel=1e-6)
    assert mean_weight == pytest.approx(1.0, rel=1e-6)


def test_step_sampling_is_validated(tmp_path):
    spec = tmp_path / "s.toml"
    spec.write_text('[experiment]\nname = "x"\ntask = "pointcloud"\n[train]\nstep_sampling = "often"\n')
    with pytest.raises(SpecError, match=r"\[train\]\.step_sampling: .often. is not one of"):
        load_spec(spec)


def test_template_repeats_give_the_template_pair_half_of_every_epoch(tmp_path):
    from trainer.step_sampling import template_repeats

    m, w = template_repeats(6)  # pairs k = 1..5: the template pair (k = 5) 4 times, the others once
    assert m.tolist() == [0, 1, 1, 1, 1, 4] and w.tolist() == [0, 1, 1, 1, 1, 1]
    assert template_repeats(2)[0].tolist() == [0, 1]
    path = tmp_path / "m.zarr"
    mock_trajectory_store(path, n_shapes=3, steps=10, interval=2, n_points=16)
    ds = TrajectoryPairs([str(path)], split=None, repeats=store_repeats([TrajectoryStore(path)], "template"))
    ks = Counter(int(item["k"]) for item in ds)
    assert ks == {1: 3, 2: 3, 3: 3, 4: 3, 5: 12}


def test_template_only_repeats_visit_the_template_pair_alone(tmp_path):
    from trainer.step_sampling import template_only_repeats

    m, w = template_only_repeats(6)  # pairs k = 1..5: only k = 5, as often as a uniform epoch's pairs
    assert m.tolist() == [0, 0, 0, 0, 0, 5] and w.tolist() == [0, 1, 1, 1, 1, 1]
    assert template_only_repeats(2)[0].tolist() == [0, 1]
    path = tmp_path / "m.zarr"
    mock_trajectory_store(path, n_shapes=3, steps=10, interval=2, n_points=16)
    ds = TrajectoryPairs([str(path)], split=None,
                         repeats=store_repeats([TrajectoryStore(path)], "template_only"))
    assert Counter(int(item["k"]) for item in ds) == {5: 15}
    assert ds.pairs_per_epoch == 15


def test_motion_step_sampling_reads_are_verified(tmp_path):
    # a missing frames chunk (zarr fills NaN) is an error naming the shape, not a NaN motion
    from conftest import mock_store_missing_chunk
    from data_specs import StoreError

    path = mock_store_missing_chunk(tmp_path, "frames", 1)
    with pytest.raises(StoreError, match="shape 1 .*mock_0001"):
        store_repeats([TrajectoryStore(path)], "motion")
