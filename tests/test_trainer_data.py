"""The streaming loader: exactly-once coverage across workers and ranks, shuffling, validation."""

from collections import Counter

import numpy as np
import pytest
import torch
import zarr
from torch.utils.data import DataLoader

from data_specs import StoreError, mock_trajectory_store
from trainer.data import TrajectoryPairs


@pytest.fixture
def two_stores(tmp_path):
    a = tmp_path / "a.zarr"
    b = tmp_path / "b.zarr"
    mock_trajectory_store(a, n_shapes=5, steps=12, interval=2, n_points=32, seed=0)
    mock_trajectory_store(b, n_shapes=3, steps=12, interval=2, n_points=32, seed=1)
    return [a, b]


def _keys(stores, rank, world, workers, epoch=0, split=None):
    ds = TrajectoryPairs(stores, split=split, shuffle_buffer=7, seed=3, epoch=epoch, rank=rank, world_size=world)
    loader = DataLoader(ds, batch_size=4, num_workers=workers)
    keys = []
    for batch in loader:
        keys += list(zip(batch["store"].tolist(), batch["shape"].tolist(), batch["k"].tolist()))
    return keys


def test_every_pair_exactly_once_across_two_workers_and_two_ranks(two_stores):
    keys = _keys(two_stores, 0, 2, 2) + _keys(two_stores, 1, 2, 2)
    expected = {(s, shape, k) for s, n in ((0, 5), (1, 3)) for shape in range(n) for k in range(1, 7)}
    counts = Counter(keys)
    assert set(counts) == expected
    assert max(counts.values()) == 1


def test_pairs_are_consecutive_frames(two_stores):
    ds = TrajectoryPairs(two_stores, split=None, shuffle=False)
    g = zarr.open_group(str(two_stores[0]), mode="r")
    item = next(iter(ds))
    s, k = int(item["shape"]), int(item["k"])
    assert np.array_equal(item["x_t"].numpy(), g["frames"][s, k])
    assert np.array_equal(item["x_prev"].numpy(), g["frames"][s, k - 1])
    assert float(item["t"]) == pytest.approx(k * 2 / 12) and float(item["t_prev"]) == pytest.approx((k - 1) * 2 / 12)


def test_epochs_reshuffle_but_cover_the_same_pairs(two_stores):
    e0, e1 = _keys(two_stores, 0, 1, 0, epoch=0), _keys(two_stores, 0, 1, 0, epoch=1)
    assert sorted(e0) == sorted(e1) and e0 != e1
    assert e0 == _keys(two_stores, 0, 1, 0, epoch=0), "same seed and epoch -> same order"


def test_chunked_frames_are_read_in_blocks(tmp_path, monkeypatch):
    """A store whose frames are chunked along K (faces: 501 frames) still yields every pair once."""
    import data_specs.store as st

    monkeypatch.setattr(st, "FRAME_CHUNK_BYTES", 32 * 12 * 3)  # 3 frames per chunk
    path = tmp_path / "c.zarr"
    mock_trajectory_store(path, n_shapes=2, steps=10, interval=1, n_points=32)
    assert zarr.open_group(str(path))["frames"].chunks[1] == 3
    keys = _keys([path], 0, 1, 0)
    assert sorted(keys) == [(0, s, k) for s in range(2) for k in range(1, 11)]


def test_incomplete_shapes_are_skipped_and_split_respected(tmp_path):
    path = tmp_path / "m.zarr"
    mock_trajectory_store(path, n_shapes=4, steps=4, interval=2, n_points=16)
    g = zarr.open_group(str(path), mode="r+")
    g["complete"][1] = False
    g["split"][:] = np.array([0, 0, 1, 2], np.uint8)
    train = {key[1] for key in _keys([path], 0, 1, 0, split="train")}
    assert train == {0}
    assert {key[1] for key in _keys([path], 0, 1, 0, split="test")} == {3}


def test_store_mismatch_and_empty_split_are_clear(tmp_path):
    a, b = tmp_path / "a.zarr", tmp_path / "b.zarr"
    mock_trajectory_store(a, n_points=16)
    mock_trajectory_store(b, n_points=32)
    with pytest.raises(StoreError, match="must match"):
        TrajectoryPairs([a, b])
    with pytest.raises(StoreError, match="no complete shapes in split 'val'"):
        TrajectoryPairs([a], split="val")
