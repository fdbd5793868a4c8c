"""bench.compare_stores: two stores' trajectories, shape by shape."""

import numpy as np

from bench.compare_stores import compare
from data_specs import TrajectoryStore


class _Frames:
    """The part of TrajectoryStore that `compare` reads."""

    def __init__(self, frames: dict[str, np.ndarray], complete: list[str]):
        self.shape_ids = list(frames)
        self._frames = list(frames.values())
        self._complete = [self.shape_ids.index(n) for n in complete]

    def shapes(self):
        return self._complete

    def frames(self, s):
        return self._frames[s]


def test_identical_different_and_missing_shapes():
    rng = np.random.default_rng(0)
    a = {n: rng.standard_normal((3, 5, 3)).astype(np.float32) for n in ("x", "y", "z", "w")}
    b = {"y": a["y"].copy(), "x": a["x"] + np.float32(0.25), "z": a["z"][:2], "w": a["w"]}
    rows = compare(_Frames(a, ["x", "y", "z", "w"]), _Frames(b, ["y", "x", "z"]))  # w incomplete in b
    by = {r["shape_id"]: r for r in rows}
    assert set(by) == {"x", "y", "z"}
    assert by["y"]["identical"] and by["y"]["max_abs_diff"] == 0.0
    assert not by["x"]["identical"] and abs(by["x"]["max_abs_diff"] - 0.25) < 1e-6
    assert not by["z"]["identical"] and by["z"]["max_abs_diff"] == float("inf")  # frame counts differ


def test_a_store_against_itself(demo):
    store = TrajectoryStore(demo.trajectory_store)
    rows = compare(store, TrajectoryStore(demo.trajectory_store))
    assert len(rows) == len(store.shapes()) and all(r["identical"] for r in rows)
