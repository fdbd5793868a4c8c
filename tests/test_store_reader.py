"""`data_specs.TrajectoryStore`: the one reader every consumer uses."""

from __future__ import annotations

import pickle
import re
from pathlib import Path

import numpy as np
import pytest
import zarr

from data_specs import SPLITS, StoreError, TrajectoryStore, mock_trajectory_store

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def store(tmp_path):
    g = mock_trajectory_store(tmp_path / "s.zarr", n_shapes=5, n_points=32)
    g["split"][:] = np.array([0, 0, 1, 2, 2], np.uint8)
    g["complete"][4] = False
    return tmp_path / "s.zarr"


def test_reads_in_the_schemas_terms(store):
    t = TrajectoryStore(store)
    g = zarr.open_group(str(store), mode="r")
    assert t.info.n_shapes == 5 and t.info.n_complete == 4
    assert t.shapes("train").tolist() == [0, 1] and t.shapes("val").tolist() == [2]
    assert t.shapes("test").tolist() == [3] and t.shapes().tolist() == t.shapes("all").tolist() == [0, 1, 2, 3]
    np.testing.assert_array_equal(t.frames(1), g["frames"][1])
    np.testing.assert_array_equal(t.frames(1, 0), g["frames"][1, 0])
    np.testing.assert_array_equal(t.target_points(2), g["target_points"][2])
    np.testing.assert_array_equal(t.target_normals(2), g["target_normals"][2])
    np.testing.assert_array_equal(t.data_ends([0, 3]), np.asarray(g["frames"][[0, 3], 0]))
    np.testing.assert_array_equal(t.target_clouds("train"), g["target_points"][:2])
    np.testing.assert_array_equal(t.template_vertices, g["template_vertices"][:])
    assert t.template_faces.shape == (0, 3) and t.shape_ids[3] == "mock_0003"
    assert t.row("mock_0003") == 3 and t.row("2") == 2
    with pytest.raises(ValueError, match="no shape 'nope'.*mock_0000"):
        t.row("nope")
    with pytest.raises(ValueError, match="split must be one of"):
        t.shapes("holdout")
    assert t.frames_per_chunk == g["frames"].chunks[1]


def test_refuses_what_is_not_there(store, tmp_path):
    t = TrajectoryStore(store)
    g = zarr.open_group(str(store), mode="r+")
    g["complete"][3] = False
    with pytest.raises(StoreError, match="no complete shapes in split 'test'"):
        TrajectoryStore(store).target_clouds("test")
    with pytest.raises(StoreError, match="not complete"):
        TrajectoryStore(store, require_complete=True)
    with pytest.raises(StoreError, match="not a DDM trajectory store"):
        zarr.open_group(str(tmp_path / "other.zarr"), mode="w")
        TrajectoryStore(tmp_path / "other.zarr")
    assert t.info.n_complete == 4  # validated once: a view does not change under it


def test_pickles_without_its_handle_and_reopens(store):
    t = TrajectoryStore(store)
    t.frames(0)  # opens the group
    clone = pickle.loads(pickle.dumps(t))
    assert clone._group is None and clone.info.n_shapes == 5
    np.testing.assert_array_equal(clone.frames(2), t.frames(2))


def test_inputs_digest_follows_the_inputs(store):
    before = TrajectoryStore(store).inputs_digest()
    assert TrajectoryStore(store).inputs_digest() == before
    zarr.open_group(str(store), mode="r+")["split"][0] = SPLITS["test"]
    assert TrajectoryStore(store).inputs_digest() != before


def test_readers_name_no_store_array():
    """The array names live in data_specs alone: the trainer and the pipeline's readers go
    through TrajectoryStore (the writer, pipeline/stages/, owns them too)."""
    names = "|".join(["frames", "target_points", "target_normals", "template_vertices", "template_faces", "shape_id",
                      "source_path", "source_sha256", "final_chamfer", "complete", "split"])
    pattern = re.compile(rf'\b(?:g|group|store|grp)\[\s*["\']({names})["\']')
    files = sorted((ROOT / "trainer").glob("*.py")) + [ROOT / "pipeline" / "inspect_store.py",
                                                       ROOT / "pipeline" / "quality_report.py"]
    hits = [f"{f.relative_to(ROOT)}:{i + 1}" for f in files for i, line in enumerate(f.read_text().splitlines())
            if pattern.search(line)]
    assert not hits, hits


def test_one_version_helper_for_both_sides(tmp_path):
    """The pipeline's store version and the report's commit come from data_specs.version."""
    from data_specs.version import code_version, git_commit
    from pipeline.version import pipeline_version

    assert pipeline_version() == code_version()
    commit = git_commit()
    assert commit == "unknown" or re.fullmatch(r"[0-9a-f]{40}", commit)
    assert git_commit(tmp_path) == "unknown"  # not a checkout


def test_one_device_rule_for_both_command_lines():
    import torch

    from data_specs.spec import device_kind
    from pipeline.stages.deform import resolve_device as pipeline_device
    from pipeline.stages.interim import StageError
    from trainer.train import resolve_device as trainer_device

    assert device_kind("auto", True) == "cuda" and device_kind("auto", False) == "cpu" and device_kind("cpu", True) == "cpu"
    with pytest.raises(ValueError, match="torch sees no CUDA device"):
        device_kind("cuda", False)
    with pytest.raises(ValueError, match="auto, cpu, cuda"):
        device_kind("tpu", True)
    assert pipeline_device("cpu") == trainer_device("cpu") == torch.device("cpu")
    if not torch.cuda.is_available():
        with pytest.raises(StageError, match="torch sees no CUDA device"):
            pipeline_device("cuda")
        with pytest.raises(ValueError, match="torch sees no CUDA device"):
            trainer_device("cuda")
