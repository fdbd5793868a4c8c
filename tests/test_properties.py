"""Property tests (hypothesis) of the index arithmetic: training units, DDK shard and limit
planning, launcher shards, the storage grid."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from data_specs import SPLITS, quantum_max_error, snap_to_quantum
from data_specs.store import StoreInfo
from pipeline.stages.deform import Shard, plan_work
from trainer.data import make_units


def _info(n_frames: int, complete: np.ndarray, split: np.ndarray) -> StoreInfo:
    return StoreInfo(path="-", task="pointcloud", n_shapes=len(complete), n_frames=n_frames, n_vertices=4,
                     n_target_points=4, steps=n_frames - 1, interval=1, frame_times=np.arange(n_frames),
                     spec_sha256="-", spec={}, complete=complete, split=split)


store_layouts = st.integers(1, 12).flatmap(lambda S: st.tuples(
    st.integers(2, 15),  # K
    st.lists(st.booleans(), min_size=S, max_size=S),  # complete
    st.lists(st.sampled_from([0, 1, 2]), min_size=S, max_size=S),  # split
    st.integers(1, 16),  # frames per chunk
))


@settings(max_examples=150, deadline=None)
@given(st.lists(store_layouts, min_size=1, max_size=3), st.sampled_from([None, "train", "val", "test"]))
def test_units_cover_every_pair_of_the_split_once(layouts, split):
    infos = [_info(K, np.array(c, bool), np.array(sp, np.uint8)) for K, c, sp, _ in layouts]
    units = make_units(infos, split, [kc for *_, kc in layouts])
    seen = [(u.store, u.shape, k) for u in units for k in range(u.k_start, u.k_stop)]
    want = {(i, s, k) for i, info in enumerate(infos) for s in range(info.n_shapes)
            if info.complete[s] and (split is None or info.split[s] == SPLITS[split]) for k in range(1, info.n_frames)}
    assert len(seen) == len(set(seen)) and set(seen) == want
    for u in units:  # a unit is one chunk read: frames [k_start - 1, k_stop) span at most kc + 1 frames
        kc = layouts[u.store][3]
        assert 1 <= u.k_start < u.k_stop <= infos[u.store].n_frames and u.k_stop - u.k_start <= kc


@settings(max_examples=200, deadline=None)
@given(st.integers(1, 40), st.integers(1, 9), st.integers(1, 5), st.data())
def test_shards_partition_the_pending_shapes(S, B, N, data):
    complete = np.array(data.draw(st.lists(st.booleans(), min_size=S, max_size=S)), bool)
    plans = [plan_work(S, B, Shard(i, N), complete)[1] for i in range(N)]
    mine = [s for plan in plans for _, pending in plan for s in pending]
    assert sorted(mine) == np.flatnonzero(~complete).tolist()  # every pending shape, by exactly one shard
    for plan in plans:
        for b, pending in plan:
            assert all(b * B <= s < (b + 1) * B for s in pending)


@settings(max_examples=200, deadline=None)
@given(st.integers(1, 40), st.integers(1, 9), st.integers(1, 4), st.integers(1, 7))
def test_limited_runs_finish_the_shard_without_repeats(S, B, N, limit):
    """`ddk --limit L` again and again computes each of a shard's shapes once, L at most per run."""
    complete = np.zeros(S, bool)
    computed = []
    for i in range(N):
        for _ in range(S + 1):
            batches, todo = plan_work(S, B, Shard(i, N), complete, limit)
            done = [s for _, pending in todo for s in pending]
            assert len(done) <= limit
            if not done:
                break
            computed += done
            complete[done] = True
    assert sorted(computed) == list(range(S))


@settings(max_examples=100, deadline=None)
@given(st.integers(1, 6), st.integers(1, 6), st.integers(0, 3), st.integers(1, 3))
def test_launcher_shards_are_one_each(tasks, world, first, step):
    """An array of `tasks` torchrun jobs of `world` ranks: every process gets its own shard of tasks * world."""
    got = set()
    for t in range(tasks):
        for r in range(world):
            env = {"SLURM_ARRAY_TASK_ID": str(first + t * step), "SLURM_ARRAY_TASK_MIN": str(first),
                   "SLURM_ARRAY_TASK_STEP": str(step), "SLURM_ARRAY_TASK_COUNT": str(tasks),
                   "RANK": str(r), "WORLD_SIZE": str(world)}
            shard, _ = Shard.from_environment(env)
            assert shard.count == tasks * world
            got.add(shard.index)
    assert got == set(range(tasks * world))


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-100, 100, width=32), min_size=1, max_size=50), st.integers(1, 20))
def test_storage_grid_is_within_its_bound_and_idempotent(values, bits):
    x = np.array(values, np.float32)
    snapped = snap_to_quantum(x, bits)
    assert np.all(np.abs(snapped.astype(np.float64) - x) <= quantum_max_error(bits))
    np.testing.assert_array_equal(snap_to_quantum(snapped, bits), snapped)
