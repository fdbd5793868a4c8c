import os
from pathlib import Path

import numpy as np
import pytest
import torch

# One thread: the suite's numbers do not depend on the machine's core count, and two threads
# were rarely faster here.
torch.set_num_threads(1)

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("DDM_SHARED_DATA", ROOT.parent / "shared" / "data"))


def shared_path(*parts: str) -> Path:
    """A path under ../shared/data, or skip the test with the reason."""
    path = SHARED_DATA.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"shared data absent: {path} (set DDM_SHARED_DATA to its folder)")
    return path


def chamfer(a: np.ndarray, b: np.ndarray) -> float:
    """Squared-distance chamfer, mean per direction, summed, with KD-trees: independent of trainer.metrics."""
    from scipy.spatial import cKDTree

    return float((cKDTree(b).query(a)[0] ** 2).mean() + (cKDTree(a).query(b)[0] ** 2).mean())


def sphere_and_box_samples(n_vertices: int = 400, n_points: int = 1500):
    """A small mesh-DDK case: the sphere template (V, 3) float32 with its topology, and samples of
    a 1 x 0.7 x 0.5 box with their face normals, each (1, M, 3) float32 (seeded)."""
    import trimesh

    from pipeline.geometry.template import sphere_mesh
    from pipeline.geometry.topology import topology_from_faces

    v, f = sphere_mesh(n_vertices)
    box = trimesh.creation.box(extents=(1.0, 0.7, 0.5))
    pts, face = trimesh.sample.sample_surface(box, n_points, seed=0)
    return (torch.tensor(v, dtype=torch.float32), topology_from_faces(f, len(v)),
            torch.tensor(pts, dtype=torch.float32)[None], torch.tensor(box.face_normals[face], dtype=torch.float32)[None])


@pytest.fixture
def rng():
    return np.random.default_rng(0)


def _precompute_demo(tmp: Path, small: bool):
    """The shipped demo spec precomputed into `tmp` (small: 24 shapes of 128 points, for the fast tier)."""
    from typer.testing import CliRunner

    from data_specs import SPECS_DIR, load_spec
    from pipeline.cli import app

    text = (SPECS_DIR / "demo.toml").read_text().replace('output = "runs/demo"', f'output = "{tmp / "out"}"')
    assert str(tmp / "out") in text
    if small:
        for old, new in (("count = 96", "count = 24\nsplit_fractions = [0.6, 0.2, 0.2]"),
                         ("n_points = 512", "n_points = 128"), ("n_vertices = 512", "n_vertices = 128"),
                         ("average_steps = 400", "average_steps = 60")):
            assert old in text, old
            text = text.replace(old, new)
    spec = tmp / "demo.toml"
    spec.write_text(text)
    result = CliRunner().invoke(app, ["precompute", str(spec), "--device", "cpu"])
    assert result.exit_code == 0, result.output
    return load_spec(spec)


@pytest.fixture(scope="session")
def demo(tmp_path_factory):
    """The demo spec at a small size, precomputed (what `make precompute` runs, in seconds).

    Used by the pipeline's store tests; only `precompute` reruns on it (and must leave it unchanged).
    """
    return _precompute_demo(tmp_path_factory.mktemp("demo_small"), small=True)


@pytest.fixture(scope="session")
def demo_full(tmp_path_factory):
    """The shipped demo spec exactly, precomputed (slow tier: the generator's acceptance)."""
    return _precompute_demo(tmp_path_factory.mktemp("demo"), small=False)


def mock_store_missing_chunk(tmp: Path, array: str, shape: int) -> Path:
    """A 3-shape mock trajectory store (ids mock_0000..2) whose `array` lost the first chunk file
    of `shape` (zarr v3 key layout ARRAY/c/SHAPE/...): zarr would read NaN there."""
    from data_specs import mock_trajectory_store

    path = tmp / "m.zarr"
    mock_trajectory_store(path, n_shapes=3, steps=10, interval=2, n_points=16)
    sorted(p for p in (path / array / "c" / str(shape)).rglob("*") if p.is_file())[0].unlink()
    return path
