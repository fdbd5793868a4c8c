"""EMD on a point subsample (`--emd-points`): recorded, seeded, and a no-op at the full size."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from trainer.cli import app
from trainer.metrics import compute_all_metrics, subsample_points

EMD_KEYS = ("MMD-EMD", "COV-EMD", "1-NNA-EMD")
CD_KEYS = ("MMD-CD", "COV-CD", "1-NNA-CD", "JSD")


def _sets(n=64):
    rng = np.random.default_rng(0)
    X = rng.normal(size=(4, n, 3)) * rng.uniform(0.5, 1.5, size=(4, 1, 3))
    Y = rng.normal(size=(4, n, 3)) * rng.uniform(0.5, 1.5, size=(4, 1, 3))
    return X, Y


def test_full_size_subsample_equals_default_and_is_recorded():
    X, Y = _sets()
    default = compute_all_metrics(X, Y, emd="exact")
    full = compute_all_metrics(X, Y, emd="exact", emd_points=64)
    more = compute_all_metrics(X, Y, emd="exact", emd_points=1000)
    for key in EMD_KEYS + CD_KEYS:
        assert full[key] == default[key] == more[key], key
    assert default["protocol"]["emd_points"] == full["protocol"]["emd_points"] == 64
    assert default["protocol"]["emd_subsample_seed"] is None


def test_subsample_changes_only_emd_and_is_seeded():
    X, Y = _sets()
    default = compute_all_metrics(X, Y, emd="exact")
    sub = compute_all_metrics(X, Y, emd="exact", emd_points=16)
    same = compute_all_metrics(X, Y, emd="exact", emd_points=16)
    other = compute_all_metrics(X, Y, emd="exact", emd_points=16, emd_seed=1)
    assert sub["protocol"]["emd_points"] == 16 and sub["protocol"]["emd_subsample_seed"] == 0
    for key in CD_KEYS:
        assert sub[key] == default[key], key  # CD and JSD keep every point
    assert sub["MMD-EMD"] != default["MMD-EMD"]
    assert sub["MMD-EMD"] == same["MMD-EMD"] and other["MMD-EMD"] != sub["MMD-EMD"]
    with pytest.raises(ValueError, match="emd_points"):
        compute_all_metrics(X, Y, emd="exact", emd_points=-1)


def test_subsample_draws_distinct_points_of_each_cloud():
    X, _ = _sets(n=50)
    S = subsample_points(X, 20, seed=4)
    assert S.shape == (4, 20, 3)
    picked = []
    for cloud, sub in zip(X, S):
        idx = [int(np.flatnonzero((cloud == p).all(1))[0]) for p in sub]
        assert len(set(idx)) == 20  # a subset, no point twice
        picked.append(frozenset(idx))
    assert len(set(picked)) > 1  # drawn per cloud, not one index set for all
    assert subsample_points(X, 0) is X and subsample_points(X, 50) is X


def test_evaluate_cli_records_emd_points(tmp_path):
    X, Y = _sets()
    np.save(tmp_path / "s.npy", X.astype(np.float32))
    np.save(tmp_path / "r.npy", Y.astype(np.float32))
    out = tmp_path / "m.json"
    result = CliRunner().invoke(app, ["evaluate", str(tmp_path / "s.npy"), str(tmp_path / "r.npy"), "--emd", "exact",
                                      "--emd-points", "32", "--output", str(out)])
    assert result.exit_code == 0, result.output
    assert json.loads(out.read_text())["protocol"]["emd_points"] == 32
    assert "32-point subsample" in " ".join(result.output.split())
