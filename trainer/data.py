"""Streaming training pairs out of trajectory stores (read with zarr through `data_specs` only).

A *unit* of work is one block of frames of one shape: frames [k0-1, k0+Kc) where Kc is the
store's frame-chunk length, so a unit is one chunk read (plus one frame of the previous chunk)
and memory stays bounded by the shuffle buffer, whatever the store size.

Every epoch, all units of the split are shuffled with (seed, epoch) — the same order in every
process — and unit u goes to global worker ``u % (world_size * num_workers)``.  The pairs of a
worker's units pass through a bounded shuffle buffer.  So over an epoch every (shape, frame)
pair is yielded exactly once across all ranks and DataLoader workers, or exactly ``m_k`` times
with its loss weight ``w_k`` when `repeats` come from :mod:`trainer.step_sampling`.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import IterableDataset, get_worker_info

from data_specs import SPLITS, StoreError, StoreInfo, TrajectoryStore


@dataclass(frozen=True)
class Unit:
    store: int
    shape: int
    k_start: int  # first frame index k whose pair (k, k-1) this unit yields (k >= 1)
    k_stop: int


def open_stores(paths: Sequence[str | Path]) -> list[TrajectoryStore]:
    """Validate every store and check they can be batched together (same V, M, task)."""
    stores = [TrajectoryStore(p) for p in paths]
    if not stores:
        raise StoreError("no trajectory store given (set [train].stores or pass --store)")
    first = stores[0].info
    for info in (s.info for s in stores[1:]):
        if (info.n_vertices, info.n_target_points, info.task) != (first.n_vertices, first.n_target_points, first.task):
            raise StoreError(f"{info.path}: V={info.n_vertices}, M={info.n_target_points}, task={info.task} differ from "
                             f"{first.path}; stores trained together must match")
    return stores


def make_units(infos: Sequence[StoreInfo], split: str | None, chunk_frames: Sequence[int]) -> list[Unit]:
    """All units of complete shapes of a split (None = every split), in store/shape/frame order."""
    units = []
    for i, (info, kc) in enumerate(zip(infos, chunk_frames)):
        ok = info.complete.copy()
        if split is not None:
            ok &= info.split == SPLITS[split]
        for s in np.flatnonzero(ok):
            for k0 in range(0, info.n_frames, kc):
                start, stop = max(k0, 1), min(k0 + kc, info.n_frames)
                if start < stop:
                    units.append(Unit(i, int(s), start, stop))
    return units


class TrajectoryPairs(IterableDataset):
    """Yields dicts of training pairs, one per (shape, frame k >= 1):

    ``x_t`` (V, 3) frame k, ``x_prev`` (V, 3) frame k-1, ``t`` () float t_k / T in (0, 1],
    ``t_prev`` () float t_{k-1} / T, ``k`` () int64, ``shape`` () int64 (index in its store),
    ``store`` () int64, ``x_data`` (M, 3) the target points of the shape (for the latent encoder),
    ``x_end`` (V, 3) frame 0, the data end of the trajectory (the ``data_end`` target),
    ``weight`` () float32 the pair's loss weight (1 unless `repeats` say otherwise).

    Args:
        stores: trajectory store paths.
        split: "train" / "val" / "test" or None for all complete shapes.
        shuffle_buffer: pairs held for shuffling (memory bound: buffer * V * 24 bytes).
        seed, epoch: the shuffle order; call `set_epoch` between epochs.
        rank, world_size: distributed split (defaults read from torch.distributed if initialised).
        repeats: per store, (visits (K,), weights (K,)) from `trainer.step_sampling.store_repeats`:
            frame k's pair is yielded visits[k] times per epoch with loss weight weights[k].
            None: every pair once with weight 1.
    """

    def __init__(self, stores: Sequence[str | Path], split: str | None = "train", shuffle_buffer: int = 256,
                 seed: int = 0, epoch: int = 0, rank: int | None = None, world_size: int | None = None,
                 shuffle: bool = True, repeats: Sequence[tuple[np.ndarray, np.ndarray]] | None = None):
        super().__init__()
        self.paths = [str(p) for p in stores]
        self.stores = open_stores(self.paths)
        self.infos = [s.info for s in self.stores]
        self.units = make_units(self.infos, split, [s.frames_per_chunk for s in self.stores])
        if not self.units:
            raise StoreError(f"{self.paths}: no complete shapes in split {split!r}")
        self.split = split
        self.shuffle_buffer = max(1, shuffle_buffer)
        self.seed = seed
        self.epoch = epoch
        self.shuffle = shuffle
        if rank is None or world_size is None:
            dist = torch.distributed
            ready = dist.is_available() and dist.is_initialized()
            rank, world_size = (dist.get_rank(), dist.get_world_size()) if ready else (0, 1)
        self.rank, self.world_size = rank, world_size
        self.set_repeats(repeats)

    def set_repeats(self, repeats: Sequence[tuple[np.ndarray, np.ndarray]] | None) -> None:
        """Per store (visits (K,), weights (K,)), or None for every pair once with weight 1."""
        if repeats is not None and len(repeats) != len(self.paths):
            raise ValueError(f"repeats: need one (visits, weights) per store ({len(self.paths)}), got {len(repeats)}")
        for i, (visits, weights) in enumerate(repeats or ()):
            if len(visits) != self.infos[i].n_frames or len(weights) != self.infos[i].n_frames:
                raise ValueError(f"repeats[{i}]: visits and weights need {self.infos[i].n_frames} entries (one per "
                                 f"frame), got {len(visits)} and {len(weights)}")
        self.repeats = None if repeats is None else [(np.asarray(v, np.int64), np.asarray(w, np.float32)) for v, w in repeats]

    def _visits(self, store: int, k: int) -> tuple[int, float]:
        if self.repeats is None:
            return 1, 1.0
        visits, weights = self.repeats[store]
        return int(visits[k]), float(weights[k])

    @property
    def pairs_per_epoch(self) -> int:
        return sum(self._visits(u.store, k)[0] for u in self.units for k in range(u.k_start, u.k_stop))

    def _first_units(self, max_shapes: int | None = None) -> list[Unit]:
        """One unit per shape of this split (the one starting at the first pair), at most
        `max_shapes`, in store order (the same on every rank and every resume)."""
        return [u for u in self.units if u.k_start == 1][:max_shapes]

    def training_trajectories(self, max_shapes: int) -> Iterator[np.ndarray]:
        """The whole trajectories (K, V, 3) of the first `max_shapes` shapes of this split, one read at a time."""
        return (self.stores[u.store].frames(u.shape) for u in self._first_units(max_shapes))

    def training_data_ends(self, max_shapes: int | None = None) -> Iterator[np.ndarray]:
        """Frame 0 (V, 3) of the first `max_shapes` shapes of this split (all by default), one read at a time."""
        return (self.stores[u.store].frames(u.shape, 0) for u in self._first_units(max_shapes))

    def shape_targets(self) -> Iterator[np.ndarray]:
        """The target points (M, 3) of every shape of this split, one read at a time."""
        return (self.stores[u.store].target_points(u.shape) for u in self._first_units())

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def _my_units(self) -> tuple[list[Unit], int]:
        info = get_worker_info()
        n_workers, worker = (info.num_workers, info.id) if info is not None else (1, 0)
        order = np.arange(len(self.units))
        if self.shuffle:
            order = np.random.default_rng([self.seed, self.epoch]).permutation(len(self.units))
        slot = self.rank * n_workers + worker
        total = self.world_size * n_workers
        return [self.units[i] for i in order[slot::total]], slot

    def __iter__(self) -> Iterator[dict]:
        units, slot = self._my_units()
        rng = np.random.default_rng([self.seed, self.epoch, 1 + slot])
        buffer: list[dict] = []
        for unit in units:
            for item in self._read(unit):
                if not self.shuffle:
                    yield item
                    continue
                if len(buffer) < self.shuffle_buffer:
                    buffer.append(item)
                    continue
                j = int(rng.integers(len(buffer)))
                buffer[j], item = item, buffer[j]
                yield item
        if self.shuffle:
            for j in rng.permutation(len(buffer)):
                yield buffer[j]

    def _read(self, unit: Unit) -> Iterator[dict]:
        store = self.stores[unit.store]
        info = store.info
        # verified reads: a damaged or missing chunk is an error naming the shape, never NaN pairs
        frames = store.frames(unit.shape, slice(unit.k_start - 1, unit.k_stop))  # (n+1, V, 3)
        # frame 0 is in this unit's read unless the trajectory spans several chunks
        x_end = torch.from_numpy(frames[0] if unit.k_start == 1 else store.frames(unit.shape, 0))
        x_data = torch.from_numpy(store.target_points(unit.shape))
        T = float(info.steps)
        for k in range(unit.k_start, unit.k_stop):
            row = k - unit.k_start + 1
            visits, weight = self._visits(unit.store, k)
            item = {
                "x_t": torch.from_numpy(frames[row]), "x_prev": torch.from_numpy(frames[row - 1]),
                "t": torch.tensor(info.frame_times[k] / T, dtype=torch.float32),
                "t_prev": torch.tensor(info.frame_times[k - 1] / T, dtype=torch.float32),
                "k": torch.tensor(k), "shape": torch.tensor(unit.shape), "store": torch.tensor(unit.store),
                "x_data": x_data, "x_end": x_end, "weight": torch.tensor(weight, dtype=torch.float32),
            }
            for _ in range(visits):
                yield item
