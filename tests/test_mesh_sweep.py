"""bench.mesh_sweep's picture of a run (the frames it draws, in step order), and its notice of a
store spec whose [ddk] values drifted from the shipped spec."""

import numpy as np

from bench import mesh_sweep
from bench.mesh_sweep import drift_from_shipped
from data_specs import SPECS_DIR, load_spec


def test_frames_are_drawn_in_step_order(monkeypatch, tmp_path):
    drawn = {}

    def fake_render(items, path, titles, cols, views):
        drawn.update(items=items, path=path, titles=titles, views=views)

    monkeypatch.setattr("pipeline.render.render_meshes", fake_render)
    steps, interval = 200, 10
    k = steps // interval
    # frame 0 is the last step (the store's order); frame i holds the value of step (k - i) * interval
    frames = np.stack([np.full((4, 3), float((k - i) * interval)) for i in range(k + 1)])
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    mesh_sweep.draw_frames(frames, faces, interval, tmp_path / "x_frames.png")
    shown = [int(v[0, 0]) for v, _ in drawn["items"]]
    assert shown == [20, 40, 60, 80, 100, 120, 160, 200]
    assert drawn["titles"] == [f"step {s}" for s in shown]
    assert drawn["views"] == mesh_sweep.FRAME_VIEWS and drawn["path"] == tmp_path / "x_frames.png"


def test_drift_from_the_shipped_spec_is_named_field_by_field():
    shipped = load_spec(SPECS_DIR / "mesh_shared_grown.toml")
    assert drift_from_shipped(shipped, {}) == []
    # a store's spec file written while a default was different (and bench.thin_parts' batch_size 1)
    old = shipped.replace("ddk", feature_size_cap=0.2, feature_density_ratio=4.0, batch_size=1)
    assert drift_from_shipped(old, {}) == ["feature_size_cap: 0.2 (shipped 0.15)",
                                           "feature_density_ratio: 4.0 (shipped 9.0)"]
    # a field the sweep sets itself is no drift
    assert drift_from_shipped(old, {"feature_size_cap": 0.3}) == ["feature_density_ratio: 4.0 (shipped 9.0)"]
    # no shipped spec of that name: nothing to compare with
    assert drift_from_shipped(old.replace("experiment", name="my_own"), {}) == []


def test_a_sweep_without_overrides_reproduces_the_stored_trajectories(tmp_path):
    """`bench.mesh_sweep` is how kernel settings are compared: with no override it must give the
    final mesh the pipeline stored (here written by two processes, `precompute --jobs 2`), up to
    the store's rounding, so that a sweep's rows stand for the spec's. The spec uses the surface
    pull at the centroids, untangling and the orientation guard, the paths that keep state."""
    import trimesh
    from typer.testing import CliRunner

    from data_specs import TrajectoryStore
    from pipeline.cli import app

    text = (SPECS_DIR / "mesh_demo.toml").read_text()
    for old, new in (('output = "runs/mesh_demo"', f'output = "{tmp_path / "out"}"'), ("count = 12", "count = 3"),
                     ("n_vertices = 642", "n_vertices = 162"), ("steps = 400", "steps = 60"),
                     ("batch_size = 4", 'batch_size = 1\nlambda_s = 0.3\nsurface_quadrature = "centroids"\n'
                                        "untangle_every = 10\norientation_backtracks = 2\nnoise_std_start = 1e-3")):
        assert old in text, old
        text = text.replace(old, new, 1)
    spec_path = tmp_path / "mesh.toml"
    spec_path.write_text(text)
    result = CliRunner().invoke(app, ["precompute", str(spec_path), "--device", "cpu", "--jobs", "2"])
    assert result.exit_code == 0, result.output
    assert "2 processes" in result.output
    store = TrajectoryStore(load_spec(spec_path).trajectory_store)
    ids = list(store.shape_ids)
    rows = mesh_sweep.sweep_rows(spec_path, ids, {}, save=tmp_path / "sweep")
    assert [r["shape"] for r in rows] == ids
    quantum = 2.0 ** -store.info.quantum_bits if store.info.quantum_bits else 0.0
    for s, name in enumerate(ids):
        swept = np.asarray(trimesh.load(tmp_path / "sweep" / f"{name}.obj", process=False).vertices)
        stored = store.frames(s, 0).astype(np.float64)
        assert np.abs(swept - stored).max() <= quantum + 1e-6, name
    other = mesh_sweep.sweep_rows(spec_path, ids[:1], {}, base_seed=7, save=tmp_path / "seed7")
    moved = np.asarray(trimesh.load(tmp_path / "seed7" / f"{ids[0]}.obj", process=False).vertices)
    assert other and np.abs(moved - store.frames(0, 0)).max() > 10 * quantum  # another seed: other noise
