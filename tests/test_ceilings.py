"""`ddm-train score --ceilings`: samples beside the ceilings that say where a generator loses."""

import numpy as np
import pytest
import zarr
from typer.testing import CliRunner

from data_specs import mock_trajectory_store
from trainer.ceilings import CEILING_ROWS, format_ceilings, generator_ceilings, replayed_training_shapes
from trainer.cli import app
from trainer.metrics import compute_all_metrics
from trainer.train import FitOptions, fit

TEST_ROWS = [1, 4, 7, 10]  # interleaved with the training shapes, so row bookkeeping is tested


@pytest.fixture(scope="module")
def latent_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ceilings")
    store = tmp / "s.zarr"
    g = mock_trajectory_store(store, n_shapes=12, steps=10, interval=2, n_points=64)
    split = np.zeros(12, np.uint8)
    split[TEST_ROWS] = 2
    g["split"][:] = split
    opts = FitOptions(stores=(str(store),), output=str(tmp / "fit"), batch_size=4, max_steps=4, lr=1e-3, beta=1e-6,
                      conditioning="latent", latent_dim=4, log_every=2, checkpoint_every=4, device="cpu")
    return fit(opts).checkpoint, store


def test_replayed_subset_is_seeded_random_and_in_store_order(latent_run):
    _, store = latent_run
    clouds, rows = replayed_training_shapes(store, 4, seed=1)
    train = np.asarray(zarr.open_group(str(store), mode="r")["target_points"][:])[[0, 2, 3, 5, 6, 8, 9, 11]]
    assert rows.tolist() == sorted(set(rows.tolist())) and len(rows) == 4
    assert np.array_equal(clouds, train[rows])
    assert np.array_equal(replayed_training_shapes(store, 4, seed=1)[1], rows)
    assert replayed_training_shapes(store, 20, seed=1)[1].tolist() == list(range(8))  # capped at the split


def test_ceiling_rows_against_the_test_split(latent_run):
    ckpt, store = latent_run
    result = generator_ceilings(ckpt, store, split="test", seed=1)
    assert list(result["rows"]) == list(CEILING_ROWS) and result["n_references"] == len(TEST_ROWS)
    for row, m in result["rows"].items():
        assert m["n"] == len(TEST_ROWS) and m["MMD-CD"] > 0 and 0 <= m["COV-CD"] <= 1 and 0 <= m["1-NNA-CD"] <= 1, row
    # the mock's frame 0 is its target: the data ends of the replayed shapes are those shapes,
    # which holds only if the replayed rows are mapped to the right store rows
    ends = dict(result["rows"]["ddk_data_ends"])
    assert ends.pop("own_chamfer") == 0.0 and ends == result["rows"]["replayed"]
    assert result["rows"]["reconstructions"]["own_chamfer"] > 0 and "own_chamfer" not in result["rows"]["samples"]
    g = zarr.open_group(str(store), mode="r")
    refs = np.asarray(g["target_points"][:])[TEST_ROWS]
    replayed, _ = replayed_training_shapes(store, len(TEST_ROWS), 1)
    direct = compute_all_metrics(replayed, refs, normalization="shape_bbox", emd="none")
    assert result["rows"]["replayed"]["COV-CD"] == direct["COV-CD"]
    assert result["rows"]["replayed"]["MMD-CD"] == pytest.approx(direct["MMD-CD"])
    table = format_ceilings(result)
    assert "| reconstructions (4) |" in table and "| samples (4) |" in table and "| - |" in table and "against 4 test shapes" in table


def test_score_cli_prints_the_ceilings(latent_run, tmp_path):
    ckpt, store = latent_run
    out = tmp_path / "c.json"
    cli = CliRunner().invoke(app, ["score", str(ckpt), str(store), "--split", "all", "--ceilings", "test", "--output", str(out)])
    assert cli.exit_code == 0, cli.output
    assert "| ddk_data_ends (4) |" in cli.output and out.exists()
    cli = CliRunner().invoke(app, ["score", str(ckpt), str(store), "--split", "all", "--ceilings", "test",
                                   "--ceiling-rows", "reconstructions"])
    assert cli.exit_code == 0, cli.output
    assert "| reconstructions (4) |" in cli.output and "ddk_data_ends (4)" not in cli.output
    cli = CliRunner().invoke(app, ["score", str(ckpt), str(store), "--split", "all", "--ceilings", "test",
                                   "--ceiling-rows", "reconstructions,posterior"])
    assert cli.exit_code != 0 and "unknown rows ['posterior']" in cli.output
    cli = CliRunner().invoke(app, ["score", str(ckpt), str(store), "--split", "all", "--ceilings", "train"])
    assert cli.exit_code != 0 and "--ceilings must be val or test" in cli.output


def test_projection_models_reconstruct_the_test_shapes_from_their_data_ends(tmp_path):
    """A latent_codes 'projection' model encodes data ends, not points: its reconstructions row is
    the metric set of the test shapes' own data ends decoded (rows mapped to the right shapes)."""
    from data_specs import TrajectoryStore
    from trainer.sample import sample

    # the mock's data ends are its target points in vertex order: shuffle the test shapes' points,
    # so that encoding the points instead of the data ends gives other codes
    store = tmp_path / "s.zarr"
    g = mock_trajectory_store(store, n_shapes=12, steps=10, interval=2, n_points=64)
    split = np.zeros(12, np.uint8)
    split[TEST_ROWS] = 2
    g["split"][:] = split
    rng = np.random.default_rng(0)
    for row in TEST_ROWS:
        g["target_points"][row] = np.asarray(g["target_points"][row])[rng.permutation(64)]
    opts = FitOptions(stores=(str(store),), output=str(tmp_path / "fit"), batch_size=4, max_steps=4, lr=1e-3, beta=1e-6,
                      conditioning="latent", latent_dim=4, target="data_end", latent_pathway="basis",
                      latent_codes="projection", log_every=2, checkpoint_every=4, device="cpu")
    ckpt = fit(opts).checkpoint
    result = generator_ceilings(ckpt, store, split="test", seed=1, rows=("reconstructions",))
    ends = TrajectoryStore(store).data_ends(TEST_ROWS)
    refs = np.asarray(zarr.open_group(str(store), mode="r")["target_points"][:])[TEST_ROWS]
    direct = compute_all_metrics(sample(ckpt, n=len(ends), seed=1, condition=ends).samples, refs,
                                 normalization="shape_bbox", emd="none")
    assert result["rows"]["reconstructions"]["MMD-CD"] == pytest.approx(direct["MMD-CD"])
    assert result["rows"]["reconstructions"]["COV-CD"] == direct["COV-CD"]
    from_points = compute_all_metrics(sample(ckpt, n=len(refs), seed=1, condition=refs).samples, refs,
                                      normalization="shape_bbox", emd="none")
    assert from_points["MMD-CD"] != pytest.approx(direct["MMD-CD"])  # the test can tell them apart

    # the held-out figures of `ddm-train score --samples` reconstruct from the same data ends
    from trainer.evaluate import generation_figures
    from trainer.metrics import chamfer_distance

    figures = generation_figures(ckpt, store, n=4, n_replayed=4, n_reconstruct=4, seed=1)
    recon = sample(ckpt, n=len(ends), seed=1, condition=ends).samples
    template = TrajectoryStore(store).template_vertices
    expected = (np.mean([chamfer_distance(r, t) for r, t in zip(recon, refs)])
                / np.mean([chamfer_distance(template, t) for t in refs]))
    assert figures["reconstruction"] == pytest.approx(expected)
