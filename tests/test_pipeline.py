"""The precompute stages end to end on the embedded dataset: store contract, resume, shards, inspect."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh
import zarr
from typer.testing import CliRunner

from data_specs import load_spec, validate_store
from pipeline.cli import app
from pipeline.geometry.surface import sample_surface
from pipeline.sources import shape_seed
from pipeline.synthetic import synthetic_shapes

runner = CliRunner()
ROOT = Path(__file__).resolve().parents[1]


def write_spec(path: Path, output: Path, count=6, n_points=128, steps=40, interval=10, batch=2, extra="") -> Path:
    path.write_text(f"""
[experiment]
name = "t"
task = "pointcloud"
output = "{output}"
[source]
path = "synthetic:blobs"
count = {count}
[normalize]
n_points = {n_points}
[template]
kind = "average"
n_vertices = {n_points}
average_steps = 60
average_batch = 4
[ddk]
steps = {steps}
interval = {interval}
batch_size = {batch}
noise_std_start = 1e-3
{extra}
""")
    return path


def invoke(*args):
    result = runner.invoke(app, [str(a) for a in args])
    return result


def test_precompute_store_validates_and_converges(demo):
    info = validate_store(demo.trajectory_store, require_complete=True)
    S, N = demo.source.count, demo.normalize.n_points
    assert (info.n_shapes, info.n_frames, info.n_vertices) == (S, demo.ddk.n_frames, N)
    g = zarr.open_group(str(demo.trajectory_store), mode="r")
    final = np.asarray(g["final_chamfer"][:])
    # Sampling noise floor: chamfer between two independent samplings of the same shape.
    from scipy.spatial import cKDTree

    norm = zarr.open_group(str(demo.normalized_store), mode="r")
    family = demo.source.path.removeprefix("synthetic:")
    for s, shape in enumerate(synthetic_shapes(family, S, seed=0)):
        v = (shape.vertices - np.asarray(norm["center"][s])) / float(norm["scale"][s])
        a, _ = sample_surface(v, shape.faces, N, seed=101)
        b, _ = sample_surface(v, shape.faces, N, seed=202)
        floor = (cKDTree(b).query(a)[0] ** 2).mean() + (cKDTree(a).query(b)[0] ** 2).mean()
        assert final[s] < 2 * floor, (s, final[s], floor)
        assert g["shape_id"][s] == shape.shape_id
    assert (demo.output_dir / "template.png").stat().st_size > 0
    assert (demo.output_dir / "ddk_strip.png").stat().st_size > 0


def test_rerun_is_up_to_date_and_keeps_store(demo):
    before = np.asarray(zarr.open_group(str(demo.trajectory_store))["frames"][:])
    result = invoke("precompute", demo.path, "--device", "cpu")
    assert result.exit_code == 0, result.output
    assert "up to date" in result.output and "0 to compute" in result.output
    assert np.array_equal(before, np.asarray(zarr.open_group(str(demo.trajectory_store))["frames"][:]))


def test_other_spec_is_refused_unless_force(demo, tmp_path):
    text = Path(demo.path).read_text().replace("[ddk]", "[ddk]\nnoise_std_end = 1e-5")
    assert "noise_std_end" in text
    other = tmp_path / "other.toml"
    other.write_text(text)
    before = np.asarray(zarr.open_group(str(demo.trajectory_store))["frames"][0])
    result = invoke("ddk", other, "--device", "cpu")
    assert result.exit_code == 2 and "written by another spec" in result.output and "--force" in result.output
    assert np.array_equal(before, np.asarray(zarr.open_group(str(demo.trajectory_store))["frames"][0]))


def test_store_readable_with_zarr_alone(demo):
    code = f"""
import sys, zarr, numpy as np
import data_specs
info = data_specs.validate_store({str(demo.trajectory_store)!r}, require_complete=True)
g = zarr.open_group({str(demo.trajectory_store)!r}, mode="r")
x = np.asarray(g["frames"][0])
assert x.shape == (info.n_frames, info.n_vertices, 3)
assert np.array_equal(x[-1], g["template_vertices"][:])
bad = [m for m in sys.modules if m.split(".")[0] in ("pipeline", "trainer", "torch", "pymeshlab")]
assert not bad, bad
print("ok")
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0 and "ok" in out.stdout, out.stderr


def test_inspect_json_export_render(demo, tmp_path):
    result = invoke("inspect", demo.trajectory_store, "--json")
    assert result.exit_code == 0, result.output
    d = json.loads(result.output[result.output.index("{"):])
    K, N = demo.ddk.n_frames, demo.normalize.n_points
    assert d["shapes"] == d["complete"] == demo.source.count and d["frames_chunks"] == [1, K, N, 3]
    assert d["bytes_on_disk"] > 0 and d["compression_ratio"] > 0.5
    shape_id = str(zarr.open_group(str(demo.trajectory_store), mode="r")["shape_id"][2])
    result = invoke("inspect", demo.trajectory_store, "--shape", shape_id, "--export", tmp_path / "ex", "--render", tmp_path / "s.png")
    assert result.exit_code == 0, result.output
    files = sorted((tmp_path / "ex").glob("*.ply"))
    assert len(files) == K
    cloud = trimesh.load(files[0])
    g = zarr.open_group(str(demo.trajectory_store))
    assert np.allclose(np.asarray(cloud.vertices), g["frames"][2, 0], atol=1e-6)
    from PIL import Image

    assert Image.open(tmp_path / "s.png").size[0] > 100
    bad = invoke("inspect", demo.trajectory_store, "--shape", "nope", "--export", tmp_path / "x")
    assert bad.exit_code == 2 and "no shape 'nope'" in bad.output


def _cli(*args, **kw):
    return subprocess.Popen([sys.executable, "-m", "pipeline", *map(str, args)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, **kw)


def _prepared(tmp_path: Path, name: str, count=8) -> Path:
    spec = write_spec(tmp_path / f"{name}.toml", tmp_path / name, count=count, n_points=256, steps=150, interval=30, batch=1)
    assert invoke("normalize", spec).exit_code == 0
    assert invoke("template", spec, "--device", "cpu").exit_code == 0
    return spec


def _frames(spec: Path) -> np.ndarray:
    g = zarr.open_group(str(load_spec(spec).trajectory_store), mode="r")
    assert np.asarray(g["complete"][:]).all()
    return np.asarray(g["frames"][:])


@pytest.mark.slow
def test_killed_run_resumes_to_identical_store(tmp_path):
    ref = _prepared(tmp_path, "ref")
    assert invoke("ddk", ref, "--device", "cpu").exit_code == 0
    spec = _prepared(tmp_path, "killed")
    store = load_spec(spec).trajectory_store
    proc = _cli("ddk", spec, "--device", "cpu")
    deadline = time.time() + 120
    done = 0
    while time.time() < deadline:
        time.sleep(0.2)
        if store.exists():
            try:
                done = int(np.asarray(zarr.open_group(str(store), mode="r")["complete"][:]).sum())
            except Exception:
                continue
            if done >= 2:
                break
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    partial = np.asarray(zarr.open_group(str(store), mode="r")["complete"][:])
    assert 2 <= partial.sum() < len(partial), "the kill must land mid-run"
    result = invoke("ddk", spec, "--device", "cpu")
    assert result.exit_code == 0, result.output
    assert f"{int(partial.sum())} already complete" in result.output
    assert np.array_equal(_frames(spec), _frames(ref))


@pytest.mark.slow
def test_two_shards_equal_one_process(tmp_path):
    ref = _prepared(tmp_path, "one", count=6)
    assert invoke("ddk", ref, "--device", "cpu").exit_code == 0
    spec = _prepared(tmp_path, "sharded", count=6)
    procs = [_cli("ddk", spec, "--device", "cpu", "--shard", f"{i}/2") for i in range(2)]
    outs = [p.communicate(timeout=300)[0] for p in procs]
    assert all(p.returncode == 0 for p in procs), outs
    assert np.array_equal(_frames(spec), _frames(ref))
    validate_store(load_spec(spec).trajectory_store, require_complete=True)


def _launcher_env(**extra) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("SLURM_", "RANK", "WORLD_SIZE", "LOCAL_RANK"))}
    return {**env, **{k: str(v) for k, v in extra.items()}}


@pytest.mark.slow
def test_torchrun_and_slurm_array_write_the_one_process_store(tmp_path):
    """`torchrun --nproc_per_node 2 -m pipeline ddk SPEC` and a 2-task Slurm array (simulated by
    its variables) take their shards from the environment and write the one-process store."""
    ref = _prepared(tmp_path, "one", count=6)
    assert invoke("ddk", ref, "--device", "cpu").exit_code == 0
    torchrun = Path(sys.executable).with_name("torchrun")
    spec = _prepared(tmp_path, "torchrun", count=6)
    done = subprocess.run([str(torchrun), "--nproc_per_node", "2", "-m", "pipeline", "ddk", str(spec), "--device", "cpu"],
                          cwd=ROOT, env=_launcher_env(), capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "shard 0/2 from torchrun rank 0/2" in done.stdout + done.stderr
    assert np.array_equal(_frames(spec), _frames(ref))
    slurm = _prepared(tmp_path, "slurm", count=6)
    procs = [_cli("ddk", slurm, "--device", "cpu", env=_launcher_env(SLURM_ARRAY_TASK_ID=5 + i, SLURM_ARRAY_TASK_MIN=5,
                                                                      SLURM_ARRAY_TASK_COUNT=2, SLURM_ARRAY_JOB_ID=1))
             for i in range(2)]
    outs = [p.communicate(timeout=300)[0] for p in procs]
    assert all(p.returncode == 0 for p in procs), outs
    assert "shard 1/2 from Slurm array task 6" in outs[1]
    assert np.array_equal(_frames(slurm), _frames(ref))
    validate_store(load_spec(slurm).trajectory_store, require_complete=True)


def test_shard_from_the_launchers_environment():
    import torch

    from pipeline.stages.deform import Shard, rank_device

    assert Shard.from_environment({}) == (Shard(0, 1), "no launcher")
    assert Shard.from_environment({"RANK": "1", "WORLD_SIZE": "4", "LOCAL_RANK": "1"})[0] == Shard(1, 4)
    slurm = {"SLURM_ARRAY_TASK_ID": "14", "SLURM_ARRAY_TASK_MIN": "10", "SLURM_ARRAY_TASK_STEP": "2",
             "SLURM_ARRAY_TASK_COUNT": "3"}
    assert Shard.from_environment(slurm)[0] == Shard(2, 3)  # tasks 10, 12, 14
    both, source = Shard.from_environment({**slurm, "RANK": "1", "WORLD_SIZE": "2"})
    assert both == Shard(2 * 2 + 1, 6) and "Slurm" in source and "torchrun" in source
    for bad, word in (({"RANK": "2", "WORLD_SIZE": "2"}, "0 <= index < count"), ({"RANK": "0"}, "WORLD_SIZE"),
                      ({"RANK": "x", "WORLD_SIZE": "2"}, "RANK='x'"),
                      ({**slurm, "SLURM_ARRAY_TASK_ID": "13"}, "not on the array")):
        with pytest.raises(ValueError, match=word):
            Shard.from_environment(bad)
    assert rank_device(torch.device("cpu"), {"LOCAL_RANK": "1"}) == torch.device("cpu")
    assert rank_device(torch.device("cuda", 0), {"LOCAL_RANK": "1"}) == torch.device("cuda", 0)  # an explicit index stays
    assert rank_device(torch.device("cuda"), {}) == torch.device("cuda")


def test_bad_launcher_environment_is_one_line_naming_the_variable(tmp_path):
    spec = write_spec(tmp_path / "s.toml", tmp_path / "out")
    env = _launcher_env(RANK=3, WORLD_SIZE=2)
    done = subprocess.run([sys.executable, "-m", "pipeline", "ddk", str(spec), "--device", "cpu"], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "launcher shard 3 of 2" in done.stdout and "--shard I/N" in done.stdout


def test_limit_then_rest(tmp_path):
    spec = _prepared(tmp_path, "limited", count=4)
    assert invoke("ddk", spec, "--device", "cpu", "--limit", "1").exit_code == 0
    g = zarr.open_group(str(load_spec(spec).trajectory_store), mode="r")
    assert np.asarray(g["complete"][:]).sum() == 1
    assert invoke("ddk", spec, "--device", "cpu").exit_code == 0
    assert np.asarray(g["complete"][:]).all()


@pytest.mark.slow
def test_precompute_jobs_writes_the_one_process_store(tmp_path):
    """`precompute --jobs 2` (shard 1 in a child process, shard 0 here) gives the same frames as one process."""
    ref = _prepared(tmp_path, "one", count=6)
    assert invoke("ddk", ref, "--device", "cpu").exit_code == 0
    spec = _prepared(tmp_path, "jobs", count=6)
    result = invoke("precompute", spec, "--device", "cpu", "--jobs", "2")
    assert result.exit_code == 0, result.output
    assert "2 processes" in result.output
    assert np.array_equal(_frames(spec), _frames(ref))
    validate_store(load_spec(spec).trajectory_store, require_complete=True)
    assert (load_spec(spec).output_dir / "ddk_shard_1.log").stat().st_size > 0


def _chunk_files(store: Path, shape: int) -> list[Path]:
    """The chunk files of one shape's frames (zarr v3 default key layout frames/c/S/K/0/0)."""
    return sorted((store / "frames" / "c" / str(shape)).rglob("*"), key=lambda p: str(p))


def test_a_damaged_or_missing_chunk_is_found_named_and_redone(tmp_path):
    """A deleted chunk (zarr would fill NaN) and a truncated one (its CRC fails): `inspect
    --verify` names both shapes and exits 1, the trainer's reader refuses them by name, and
    `ddk --redo` recomputes exactly those shapes, bit for bit, keeping the others."""
    from data_specs import StoreError
    from trainer.data import TrajectoryPairs

    spec = _prepared(tmp_path, "s", count=6)
    assert invoke("ddk", spec, "--device", "cpu").exit_code == 0
    store = load_spec(spec).trajectory_store
    good = _frames(spec)
    ids = [str(i) for i in zarr.open_group(str(store), mode="r")["shape_id"][:]]
    assert invoke("inspect", store, "--verify").exit_code == 0
    missing = [p for p in _chunk_files(store, 1) if p.is_file()][0]
    missing.unlink()
    truncated = [p for p in _chunk_files(store, 4) if p.is_file()][0]
    truncated.write_bytes(truncated.read_bytes()[:-9])
    result = invoke("inspect", store, "--verify")
    text = " ".join(result.output.split())
    assert result.exit_code == 1
    assert f"shape 1 ({ids[1]}): frames hold NaN, a chunk file is missing" in text
    assert f"shape 4 ({ids[4]}): frames cannot be read" in text and f"--redo {ids[4]}" in text
    with pytest.raises(StoreError, match=r"shape (1|4) \("):
        for _ in TrajectoryPairs([store], split=None, shuffle_buffer=1):
            pass
    redo = invoke("ddk", spec, "--device", "cpu", "--redo", ids[1], "--redo", "4")
    assert redo.exit_code == 0, redo.output
    assert "recomputing 2 shape(s)" in redo.output and "2 to compute" in " ".join(redo.output.split())
    assert invoke("inspect", store, "--verify").exit_code == 0
    assert np.array_equal(_frames(spec), good)
    assert invoke("ddk", spec, "--device", "cpu", "--redo", "no_such_shape").exit_code != 0


def test_leftovers_of_killed_store_creations_are_removed(tmp_path):
    import os

    from pipeline.stages.deform import STALE_CREATION_SECONDS

    spec = _prepared(tmp_path, "left", count=2)
    store = load_spec(spec).trajectory_store
    stale = store.with_name(store.name + ".creating-deadbeef")
    fresh = store.with_name(store.name + ".creating-0badcafe")  # another shard, creating right now
    for d in (stale, fresh):
        (d / "frames").mkdir(parents=True)
    old = time.time() - STALE_CREATION_SECONDS - 5
    os.utime(stale, (old, old))
    result = invoke("ddk", spec, "--device", "cpu")
    assert result.exit_code == 0, result.output
    assert not stale.exists() and fresh.exists()
    assert "removed 1 leftover folder" in result.output


def _three_spheres_spec(tmp_path):
    """A folder of three sphere meshes (m0-m2.obj) and a small spec reading it: (folder, spec path)."""
    import trimesh

    meshes = tmp_path / "meshes"
    meshes.mkdir()
    for i, r in enumerate((0.3, 0.4, 0.5)):
        trimesh.creation.icosphere(subdivisions=2, radius=r).export(meshes / f"m{i}.obj")
    spec = write_spec(tmp_path / "s.toml", tmp_path / "out", n_points=64, steps=20, interval=10, batch=1)
    spec.write_text(spec.read_text().replace('path = "synthetic:blobs"\ncount = 6',
                                             f'path = "{meshes}"\nsplit_fractions = [1.0, 0.0, 0.0]'))
    return meshes, spec


def test_new_times_on_the_same_bytes_cost_no_rebuild(tmp_path):
    """A copied or re-mounted dataset: every source gets a new modification time, its bytes stay.
    The later stages run alone accept the stores, normalize says up to date and records the new
    times; a source whose bytes then change is still refused."""
    import os

    import trimesh

    meshes, spec = _three_spheres_spec(tmp_path)
    assert invoke("precompute", spec, "--device", "cpu").exit_code == 0
    store = load_spec(spec).normalized_store
    fingerprint = zarr.open_group(str(store), mode="r").attrs["upstream_sha256"]
    for f in meshes.iterdir():
        os.utime(f, ns=(f.stat().st_atime_ns, f.stat().st_mtime_ns + 10**11))
    ddk = invoke("ddk", spec, "--device", "cpu")
    assert ddk.exit_code == 0 and "changed since" not in ddk.output, ddk.output
    # the ddk stage recorded the new times: normalize needs no second look at the bytes
    assert zarr.open_group(str(store), mode="r").attrs["upstream_sha256"] != fingerprint
    for f in meshes.iterdir():
        os.utime(f, ns=(f.stat().st_atime_ns, f.stat().st_mtime_ns + 10**11))
    again = invoke("normalize", spec)
    text = " ".join(again.output.split())
    assert again.exit_code == 0 and "up to date" in text and "times changed, not their bytes" in text, text
    # new bytes are still new inputs
    trimesh.creation.box(extents=(0.2, 0.9, 0.4)).export(meshes / "m1.obj")
    stale = invoke("ddk", spec, "--device", "cpu")
    assert stale.exit_code != 0 and "changed since it was written" in " ".join(stale.output.split())


def test_changed_inputs_are_seen_and_force_means_rebuild(tmp_path):
    """Edit a source mesh or add one: normalize rebuilds (not "up to date"), the template follows,
    the DDK refuses a store of the old inputs with the fix, and `precompute --force` rebuilds all."""
    import trimesh

    meshes, spec = _three_spheres_spec(tmp_path)
    first = invoke("precompute", spec, "--device", "cpu")
    assert first.exit_code == 0, first.output
    again = invoke("normalize", spec)
    assert "up to date" in again.output
    # an edited source: a box where a sphere was. The later stages run alone refuse the stale shapes
    trimesh.creation.box(extents=(0.2, 0.9, 0.4)).export(meshes / "m1.obj")
    for stage in ("template", "ddk"):
        stale = invoke(stage, spec, "--device", "cpu")
        text = " ".join(stale.output.split())
        assert stale.exit_code != 0 and "source files" in text and "changed since it was written" in text, text
        assert "ddm-pipeline normalize" in text
    edited = invoke("normalize", spec)
    assert edited.exit_code == 0 and "up to date" not in edited.output and "input files changed" in edited.output
    assert "up to date" not in invoke("template", spec, "--device", "cpu").output
    refused = invoke("ddk", spec, "--device", "cpu")
    text = " ".join(refused.output.split())
    assert refused.exit_code != 0 and "inputs changed since it was written" in text and "--force" in text
    # an added source, then --force: every stage rebuilt, the new shapes in the store
    trimesh.creation.icosphere(subdivisions=2, radius=0.45).export(meshes / "m3.obj")
    rebuilt = invoke("precompute", spec, "--device", "cpu", "--force")
    assert rebuilt.exit_code == 0, rebuilt.output
    g = zarr.open_group(str(load_spec(spec).trajectory_store), mode="r")
    assert len(g["shape_id"][:]) == 4 and np.asarray(g["complete"][:]).all()
    assert "already complete, 4 to compute" in " ".join(rebuilt.output.split())
    # a removed source is a change too
    (meshes / "m3.obj").unlink()
    removed = invoke("normalize", spec)
    assert removed.exit_code == 0 and "input files changed" in removed.output
    assert len(zarr.open_group(str(load_spec(spec).normalized_store), mode="r")["shape_id"][:]) == 3


def test_piped_output_keeps_long_paths_whole(tmp_path):
    """Piped to a file or `tee` (no terminal), output is not cut at 80 columns: a long store path
    comes out on one line, whole."""
    from data_specs import mock_trajectory_store

    deep = tmp_path / ("a_folder_name_long_enough_to_push_the_path_past_eighty_columns_" * 2)
    store = deep / "s.zarr"
    mock_trajectory_store(store, n_shapes=3, steps=10, interval=2, n_points=16)
    out = subprocess.run([sys.executable, "-m", "pipeline", "inspect", str(store)], capture_output=True, text=True,
                         cwd=ROOT, check=True).stdout
    assert len(str(store)) > 120
    assert any(str(store) in line for line in out.splitlines()), out


def test_leftovers_of_a_killed_normalize_are_removed_by_the_rerun(tmp_path):
    """A run killed while building (`.partial`) or while swapping stores in (`.old`) leaves folders
    behind; the rerun builds afresh and leaves neither, nor any file of theirs in the store."""
    spec = write_spec(tmp_path / "s.toml", tmp_path / "out", count=2, n_points=32, steps=10, interval=5, batch=1)
    store = load_spec(spec).normalized_store
    for suffix in (".partial", ".old"):
        leftover = store.with_name(store.name + suffix)
        leftover.mkdir(parents=True)
        (leftover / "junk").write_text("from a killed run")
    result = invoke("normalize", spec)
    assert result.exit_code == 0, result.output
    assert not store.with_name(store.name + ".partial").exists() and not store.with_name(store.name + ".old").exists()
    assert not (store / "junk").exists()
    assert len(zarr.open_group(str(store), mode="r")["shape_id"][:]) == 2
