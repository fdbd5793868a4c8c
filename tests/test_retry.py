"""[ddk] retry_with: a second kernel for the meshes the first misses a goal on (pipeline/retry.py)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
import zarr
from typer.testing import CliRunner

from data_specs import SpecError, TrajectoryStore
from data_specs.spec import DDKSection
from pipeline.cli import app
from pipeline.geometry.surface import sample_surface
from pipeline.geometry.template import sphere_mesh
from pipeline.retry import Goals, Verdict, judge, keep_retry

runner = CliRunner()


@pytest.mark.parametrize("entries, message", [
    (("steps = 100",), "'steps' cannot differ in the retry"),
    (("batch_size = 2",), "'batch_size' cannot differ"),
    (("retry_inverted_above = 0.5",), "'retry_inverted_above' cannot differ"),
    (("no_such_field = 1",), "'no_such_field' is not a [ddk] field"),
    (("unzip_step 1.0",), "is not \"FIELD = VALUE\""),
    (("unzip_step = 1.0\neta = 0.5",), "must set exactly one field"),
    (("unzip_step = \"fast\"",), "retry_with[0]: expected a number"),
    (("eta = 0.5", "eta = 0.4"), "retry_with[1]: 'eta' is set twice"),
    (("unzip_step = 9.0",), "unzip_step: the slide of a bridging edge's ends"),
    (("transport_hold_webs = true",), "with retry_with's overrides applied"),
])
def test_retry_with_refuses_what_it_cannot_run_naming_the_entry(entries, message):
    with pytest.raises(SpecError) as caught:
        DDKSection(retry_with=entries).check("[ddk]")
    assert message in str(caught.value)
    assert "[ddk].retry_with" in str(caught.value)


def test_retry_section_applies_the_overrides_and_has_no_retry_of_its_own():
    first = DDKSection(lambda_e=0.6, retry_with=("unzip_step = 1.0", "transport_every = 5", "transport_hold_webs = true"))
    first.check("[ddk]")
    retry = first.retry_section()
    assert (retry.unzip_step, retry.transport_every, retry.transport_hold_webs, retry.lambda_e) == (1.0, 5, True, 0.6)
    assert retry.retry_with == ()
    assert (first.unzip_step, first.transport_every) == (0.0, 0)  # the first run is untouched


@pytest.mark.parametrize("name, value", [("retry_inverted_above", 1.5), ("retry_off_target_above", -0.1),
                                         ("retry_chamfer_above", 0.5)])
def test_retry_thresholds_are_checked(name, value):
    with pytest.raises(SpecError, match=name):
        DDKSection(**{name: value}).check("[ddk]")


def _ball_target(n_points=3000):
    """A unit-radius icosphere as the target mesh, its samples and normals, and a 642-vertex sphere
    template of the same radius."""
    ball = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    points, normals = sample_surface(np.asarray(ball.vertices), np.asarray(ball.faces), n_points, seed=1)
    v, f = sphere_mesh(642)
    return (np.asarray(ball.vertices), np.asarray(ball.faces)), points, normals, np.asarray(v, np.float64), np.asarray(f)


def test_judge_names_the_goals_a_mesh_misses():
    mesh, points, normals, template, faces = _ball_target()
    goals = Goals()
    on_target = judge(template, faces, template, points, normals, mesh, 0, goals)
    assert on_target.missed == () and on_target.inverted == 0.0 and on_target.off_target == 0.0
    assert 0.5 < on_target.chamfer_to_floor < 1.5  # a sample of the same surface scores near the floor
    # turned inside out: every face against the target's normals
    inside_out = judge(template, faces[:, ::-1], template, points, normals, mesh, 0, goals)
    assert "inverted" in inside_out.missed and inside_out.inverted == 1.0
    # shrunk to half the size: far from the samples, all of the area off the target
    shrunk = judge(0.5 * template, faces, template, points, normals, mesh, 0, goals)
    assert set(shrunk.missed) == {"chamfer", "off_target"} and shrunk.off_target == 1.0
    # a loose goal passes what a strict one refuses
    assert judge(1.05 * template, faces, template, points, normals, mesh, 0, Goals(chamfer_to_floor=1.0)).missed == ("chamfer",)
    assert judge(1.05 * template, faces, template, points, normals, mesh, 0, Goals(chamfer_to_floor=50.0)).missed == ()


def _verdict(*missed, excess=None):
    return Verdict(0.0, 1.0, 0.0, 0, 0, tuple(missed), float(len(missed)) * 1.5 if excess is None else excess)


def test_a_later_run_is_kept_when_it_misses_fewer_goals_or_as_many_by_less():
    assert keep_retry(_verdict("inverted", "chamfer"), _verdict("inverted"))
    assert keep_retry(_verdict("chamfer"), _verdict())
    assert keep_retry(_verdict("chamfer", excess=1.5), _verdict("off_target", excess=200.0)) is False
    assert not keep_retry(_verdict("chamfer"), _verdict("chamfer", "off_target"))
    # as many goals missed: the smaller excess wins, a full tie keeps the earlier run
    assert keep_retry(_verdict("chamfer", "off_target", excess=5.08), _verdict("chamfer", "off_target", excess=2.71))
    assert not keep_retry(_verdict("chamfer", "off_target", excess=2.95), _verdict("inverted", "off_target", excess=4.47))
    assert not keep_retry(_verdict("inverted", excess=2.0), _verdict("chamfer", excess=2.0))


def test_a_diverged_run_misses_every_goal_and_any_finite_run_replaces_it():
    mesh, points, normals, template, faces = _ball_target()
    broken = template.copy()
    broken[3] = np.nan
    diverged = judge(broken, faces, template, points, normals, mesh, 0, Goals())
    assert len(diverged.missed) == 4 and diverged.excess == float("inf")
    shrunk = judge(0.5 * template, faces, template, points, normals, mesh, 0, Goals())
    assert keep_retry(diverged, shrunk) and not keep_retry(shrunk, diverged)
    assert not keep_retry(diverged, diverged)


def test_the_excess_sums_each_missed_goal_over_its_threshold():
    mesh, points, normals, template, faces = _ball_target()
    inside_out = judge(template, faces[:, ::-1], template, points, normals, mesh, 0, Goals())
    assert inside_out.missed == ("inverted",) and inside_out.excess == pytest.approx(1.0 / 0.01)
    shrunk = judge(0.5 * template, faces, template, points, normals, mesh, 0, Goals())
    assert shrunk.excess == pytest.approx(shrunk.chamfer_to_floor / 2.0 + 1.0 / 0.02)
    assert judge(template, faces, template, points, normals, mesh, 0, Goals()).excess == 0.0


SPEC = """
[experiment]
name = "retry"
task = "mesh"
output = "{out}"
[source]
path = "{meshes}/*.obj"
split_fractions = [1.0, 0.0, 0.0]
[normalize]
convention = "unit_sphere"
n_points = 600
[template]
kind = "sphere"
n_vertices = 200
[ddk]
steps = 30
interval = 10
batch_size = 2
eta = {eta}
lambda_e = 0.5
lambda_n = 0.01
lambda_l = 0.1
untangle_every = 10
retry_with = {retry}
{extra}
"""


def _store(tmp_path, name, eta, retry, extra=""):
    """Precompute a ball (the first run meets the goals) and a slab (at eta 0.3 the first run
    folds) with the given first eta and retry_with: (the CLI's output, the frames by shape id)."""
    meshes = tmp_path / "meshes"
    if not meshes.exists():
        meshes.mkdir()
        trimesh.creation.icosphere(subdivisions=3, radius=0.6).export(meshes / "a_ball.obj")
        trimesh.creation.box(extents=(0.3, 1.2, 0.5)).export(meshes / "b_slab.obj")
    spec = tmp_path / f"{name}.toml"
    spec.write_text(SPEC.format(out=tmp_path / name, meshes=meshes, eta=eta, retry=retry, extra=extra))
    result = runner.invoke(app, ["precompute", str(spec)])
    assert result.exit_code == 0, result.output
    store = TrajectoryStore(tmp_path / name / "trajectories.zarr")
    frames = {sid: store.frames(s) for s, sid in enumerate(store.shape_ids)}
    return result.output, frames, dict(zip(store.shape_ids, store.kernel_runs.tolist()))


def test_the_stage_stores_the_run_that_misses_fewer_goals(tmp_path):
    out, retried, runs = _store(tmp_path, "retried", 0.3, '["eta = 1.0"]')
    _, plain, plain_runs = _store(tmp_path, "plain", 0.3, "[]")
    _, strong, _ = _store(tmp_path, "strong", 1.0, "[]")
    # the store records which kernel wrote each shape, and `inspect` names the retried ones
    assert runs == {"a_ball": 0, "b_slab": 1} and plain_runs == {"a_ball": 0, "b_slab": 0}
    shown = runner.invoke(app, ["inspect", str(tmp_path / "retried" / "trajectories.zarr")])
    assert shown.exit_code == 0 and "kept a later try" in shown.output and "b_slab (retry)" in shown.output
    # the ball meets the goals at once: not run again, its first run stored
    np.testing.assert_array_equal(retried["a_ball"], plain["a_ball"])
    assert "a_ball:" not in out
    # the slab folds at eta 0.3 and not at 1.0: the retry's run is stored, the same as a first run at 1.0
    np.testing.assert_array_equal(retried["b_slab"], strong["b_slab"])
    assert not np.array_equal(retried["b_slab"], plain["b_slab"])
    assert "b_slab: first run" in out and "misses inverted" in out and "misses none: kept" in out
    # a retry that misses as many or more is dropped: the first run stays
    out, worse, worse_runs = _store(tmp_path, "worse", 0.3, '["eta = 0.01"]')
    assert "b_slab: retry" in out and "dropped" in out and worse_runs["b_slab"] == 0
    np.testing.assert_array_equal(worse["b_slab"], plain["b_slab"])


def test_retry_with_needs_a_mesh_template(tmp_path):
    spec = tmp_path / "s.toml"
    spec.write_text(f"""
[experiment]
name = "t"
output = "{tmp_path / 'out'}"
[source]
path = "synthetic:blobs"
count = 2
[normalize]
n_points = 64
[template]
kind = "average"
n_vertices = 64
average_steps = 5
[ddk]
steps = 4
interval = 2
retry_with = ["eta = 0.5"]
""")
    result = runner.invoke(app, ["precompute", str(spec)])
    assert result.exit_code != 0
    assert "retry_with and retry_seeds judge the final meshes" in result.output and "point cloud" in result.output


def test_a_store_without_kernel_run_reads_as_first_runs_and_refuses_to_record_a_retry(tmp_path):
    from data_specs import StoreError, write_shape
    from data_specs.mock import mock_trajectory_store

    path = tmp_path / "old.zarr"
    mock_trajectory_store(path)
    group = zarr.open_group(str(path), mode="r+")
    assert "kernel_run" in group.array_keys()
    del group["kernel_run"]  # as a store written before the array existed
    store = TrajectoryStore(path)
    assert store.kernel_runs.tolist() == [0] * len(store.shape_ids)
    frames = store.frames(0)
    write_shape(group, 0, frames, 0.0)  # a first run is written as before
    with pytest.raises(StoreError, match="predates the kernel_run array"):
        write_shape(group, 0, frames, 0.0, kernel_run=1)


def test_noise_restarts_store_the_try_that_misses_fewest_and_say_which(tmp_path):
    """retry_seeds = 1 with a goal only the slab's last try meets (under 0.5% inverted): every try
    runs on it, the ball meets the goals at once, and each shape's stored frames are those of the try its
    kernel_run names, rerun by hand with that try's kernel and noise seed."""
    import dataclasses

    import torch

    from data_specs import load_spec, snap_to_quantum
    from pipeline.stages.deform import Retries, _kernel

    extra = "retry_seeds = 1\nretry_inverted_above = 0.005\nnoise_std_start = 0.01"
    out, frames, runs = _store(tmp_path, "seeds", 0.3, '["eta = 1.0"]', extra)
    assert "a_ball:" not in out and runs["a_ball"] == 0
    for label in ("first run", "retry", "first kernel, noise restart 1", "retry, noise restart 1"):
        assert f"b_slab: {label} " in out
    # on the slab only the last try folds under 0.5% (0.25%, against 1.01-4.04%): it is the one kept
    assert runs["b_slab"] == 3 and "b_slab: retry, noise restart 1" in out and "misses none: kept" in out
    spec = load_spec(tmp_path / "seeds.toml")
    group = zarr.open_group(str(spec.trajectory_store), mode="r")
    store = TrajectoryStore(spec.trajectory_store)
    retries = Retries(group, spec, torch.device("cpu"), 1, zarr.open_group(str(spec.normalized_store))["meshes"],
                      _kernel(group, spec, torch.device("cpu"), 1))
    for m, shape in enumerate(store.shape_ids):
        restart, which = divmod(runs[shape], 2)
        _, kernel = retries.kernels[which]
        points = torch.from_numpy(store.target_points(m))[None]
        normals = torch.from_numpy(store.target_normals(m))[None]
        again = kernel.run(points, normals, [retries.seed(m, restart)]).frames[0].numpy()
        np.testing.assert_array_equal(frames[shape], snap_to_quantum(again, 13))
        # another try's frames differ: the record is not trivially true
        other_restart, other_which = divmod((runs[shape] + 1) % 4, 2)
        other = retries.kernels[other_which][1].run(points, normals, [retries.seed(m, other_restart)]).frames[0].numpy()
        assert not np.array_equal(frames[shape], snap_to_quantum(other, 13))


def test_a_sweep_of_a_spec_with_a_retry_stores_what_the_stage_stored(tmp_path):
    """`bench.mesh_sweep` runs the stage's tries too: its rows stand for the spec's store."""
    from bench import mesh_sweep

    _, frames, runs = _store(tmp_path, "retried", 0.3, '["eta = 1.0"]')
    rows = mesh_sweep.sweep_rows(tmp_path / "retried.toml", ["a_ball", "b_slab"], {}, save=tmp_path / "sweep")
    assert [(r["shape"], r["kept"]) for r in rows] == [("a_ball", "first run"), ("b_slab", "retry")]
    for shape in ("a_ball", "b_slab"):
        swept = np.asarray(trimesh.load(tmp_path / "sweep" / f"{shape}.obj", process=False).vertices)
        assert np.abs(swept - frames[shape][0]).max() <= 2.0 ** -13 + 1e-6, shape
