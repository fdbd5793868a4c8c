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
