"""Bad inputs get a clear message naming the file and the fix, and nothing written is lost."""

import re
from pathlib import Path

import numpy as np
import pytest
import trimesh
import zarr
from typer.testing import CliRunner

from data_specs import SCHEMA_VERSION, SpecError, StoreError, load_spec, mock_trajectory_store, validate_store
from pipeline.cli import app
from pipeline.io.meshes import write_obj

runner = CliRunner()


def _good_mesh(path: Path, scale: float) -> None:
    m = trimesh.creation.icosphere(subdivisions=2, radius=scale)
    write_obj(path, m.vertices, m.faces)


@pytest.fixture
def messy_folder(tmp_path):
    d = tmp_path / "meshes"
    d.mkdir()
    _good_mesh(d / "good_a.obj", 1.0)
    _good_mesh(d / "good_b.obj", 2.0)
    (d / "empty.obj").write_bytes(b"")
    m = trimesh.creation.box()
    ply = m.export(file_type="ply")
    (d / "truncated.ply").write_bytes(ply[: len(ply) // 2])
    (d / "nan.obj").write_text("v 0 0 0\nv 1 0 0\nv nan 1 0\nv 0 0 1\nf 1 2 3\nf 1 2 4\nf 2 3 4\nf 1 3 4\n")
    (d / "flat.obj").write_text("v 0 0 0\nv 1 0 0\nv 2 0 0\nv 3 0 0\nf 1 2 3\nf 2 3 4\n")
    (d / "notamesh.stl").write_bytes(b"this is a shopping list, not a mesh\n" * 3)
    return d


def _spec(tmp_path: Path, folder: Path, extra: str = "") -> Path:
    spec = tmp_path / "spec.toml"
    spec.write_text(f"""
[experiment]
task = "pointcloud"
output = "{tmp_path / 'out'}"
[source]
path = "{folder}"
[normalize]
n_points = 64
{extra}
""")
    return spec


def test_normalize_skips_bad_files_and_names_them(tmp_path, messy_folder):
    result = runner.invoke(app, ["normalize", str(_spec(tmp_path, messy_folder))])
    assert result.exit_code == 0, result.output
    out = " ".join(result.output.split())
    for name in ("empty.obj", "truncated.ply", "nan.obj", "flat.obj", "notamesh.stl"):
        assert name in out, f"{name} not reported:\n{result.output}"
    assert "2 of 7 inputs kept" in out
    g = zarr.open_group(str(tmp_path / "out" / "normalized.zarr"), mode="r")
    assert sorted(g["shape_id"][:]) == ["good_a", "good_b"]


def test_strict_fails_and_keeps_previous_store(tmp_path, messy_folder):
    spec = _spec(tmp_path, messy_folder)
    assert runner.invoke(app, ["normalize", str(spec)]).exit_code == 0
    store = tmp_path / "out" / "normalized.zarr"
    before = np.asarray(zarr.open_group(str(store), mode="r")["points"][:])
    result = runner.invoke(app, ["normalize", str(spec), "--strict", "--force"])
    assert result.exit_code == 2 and "--strict" in result.output
    assert np.array_equal(before, np.asarray(zarr.open_group(str(store), mode="r")["points"][:]))


def test_nothing_usable_is_an_error(tmp_path):
    d = tmp_path / "bad"
    d.mkdir()
    (d / "empty.obj").write_bytes(b"")
    result = runner.invoke(app, ["normalize", str(_spec(tmp_path, d))])
    assert result.exit_code == 2 and "no usable shape" in result.output


def test_unknown_spec_field_names_file_section_and_field(tmp_path):
    spec = tmp_path / "s.toml"
    spec.write_text('[ddk]\nstep = 10\n')
    with pytest.raises(SpecError, match=r"s\.toml: \[ddk\]\.step: unknown field \(did you mean 'steps'\?\)"):
        load_spec(spec)
    result = runner.invoke(app, ["normalize", str(spec)])
    assert result.exit_code == 2 and "unknown field" in result.output


@pytest.mark.parametrize("body, match", [
    ('[ddk]\nsteps = 100\ninterval = 30\n', r"\[ddk\]\.interval: must divide steps"),
    ('[experiment]\ntask = "volume"\n', r"\[experiment\]\.task: 'volume' is not one of"),
    ('[ddk]\ntangential_weights = "cotangent"\n', r"\[ddk\]\.tangential_weights: 'cotangent' is not one of"),
    ('[ddk]\neta = "fast"\n', r"\[ddk\]\.eta: expected a number"),
    ('[cooking]\nx = 1\n', r"unknown section \[cooking\]"),
    ('[template]\nkind = "given"\n', r"\[template\]\.path: required when kind = 'given'"),
    ('[ddk\nsteps=1', r"not valid TOML"),
    # NaN and inf pass every range check (nan < low is False): each float field is refused by name
    ('[ddk]\nnoise_std_start = nan\n', r"\[ddk\]\.noise_std_start: must be a finite number, got nan"),
    ('[ddk]\nlambda_c = nan\n', r"\[ddk\]\.lambda_c: must be a finite number"),
    ('[train]\nbeta = nan\n', r"\[train\]\.beta: must be a finite number"),
    ('[train]\nlr = inf\n', r"\[train\]\.lr: must be a finite number, got inf"),
    ('[train]\ninputs = "sampler"\n', r"\[train\]\.inputs: 'sampler' applies to target = \"data_end\" only"),
    ('[train]\nconditioning = "latent"\nlatent_pathway = "basis"\n',
     r"\[train\]\.latent_pathway: \"basis\" .* needs conditioning = \"latent\" and target = \"data_end\""),
    ('[source]\nsplit_fractions = [0.5, nan, 0.5]\n', r"\[source\]\.split_fractions: must be a finite number"),
])
def test_wrong_spec_values(tmp_path, body, match):
    spec = tmp_path / "s.toml"
    spec.write_text(body)
    with pytest.raises(SpecError, match=match):
        load_spec(spec)


def test_other_schema_version_is_refused(tmp_path):
    store = tmp_path / "t.zarr"
    mock_trajectory_store(store)
    g = zarr.open_group(str(store), mode="r+")
    g.attrs["schema_version"] = SCHEMA_VERSION + 1
    with pytest.raises(StoreError, match=rf"schema version {SCHEMA_VERSION + 1}.*--force"):
        validate_store(store)
    result = runner.invoke(app, ["inspect", str(store)])
    assert result.exit_code == 2 and "schema version" in result.output
    assert np.asarray(zarr.open_group(str(store), mode="r")["complete"][:]).all()  # untouched


def test_missing_store_and_non_store(tmp_path):
    with pytest.raises(StoreError, match="no trajectory store here"):
        validate_store(tmp_path / "nothing.zarr")
    (tmp_path / "folder.zarr").mkdir()
    with pytest.raises(StoreError):
        validate_store(tmp_path / "folder.zarr")


def test_write_shape_refuses_nan(tmp_path):
    from data_specs import write_shape

    g = mock_trajectory_store(tmp_path / "m.zarr", complete=False)
    frames = np.full((6, 64, 3), np.nan, np.float32)
    with pytest.raises(StoreError, match="non-finite"):
        write_shape(g, 0, frames, 0.0)
    assert not g["complete"][0]


def test_non_finite_command_line_override_is_refused(tmp_path):
    from trainer.train import FitOptions

    from data_specs.spec import TrainSection

    with pytest.raises(SpecError, match=r"command-line options / \[train\]\.kl_weight: must be a finite number"):
        FitOptions.from_section(TrainSection(), ["s.zarr"], tmp_path, kl_weight=float("nan"))


def test_evaluate_names_the_file_with_nan_or_no_points(tmp_path):
    from trainer.cli import app as trainer_app
    from trainer.evaluate import load_clouds

    good = np.random.default_rng(0).normal(size=(3, 16, 3)).astype(np.float32)
    nan = good.copy()
    nan[1, 4, 2] = np.nan
    np.save(tmp_path / "nan.npy", nan)
    np.save(tmp_path / "empty.npy", np.zeros((0, 16, 3), np.float32))
    np.save(tmp_path / "good.npy", good)
    with pytest.raises(ValueError, match=r"nan\.npy: 1 of 3 clouds hold NaN or inf coordinates \(first: cloud 1\)"):
        load_clouds(tmp_path / "nan.npy")
    with pytest.raises(ValueError, match=r"empty\.npy: no points"):
        load_clouds(tmp_path / "empty.npy")
    result = runner.invoke(trainer_app, ["evaluate", str(tmp_path / "nan.npy"), str(tmp_path / "good.npy")])
    assert result.exit_code == 2 and "nan.npy" in result.output and "NaN" in result.output


@pytest.mark.parametrize("exc, match", [
    (PermissionError(13, "Permission denied", "/out/store.zarr"), r"/out/store\.zarr: permission denied; make it"),
    (OSError(28, "No space left on device", "/out/x"), r"/out/x: no space left on the device"),
    (OSError(30, "Read-only file system", "/ro/x"), r"/ro/x: the file system is read-only"),
])
def test_os_errors_become_one_line_with_the_path_and_the_fix(exc, match, monkeypatch, tmp_path):
    """Permission denied, a read-only folder and a full disk: one line, exit 2, no traceback
    (tested through the CLI by making the stage raise; as root, chmod cannot provoke them)."""
    from data_specs.errors import os_error_message
    from pipeline.stages import normalize as stage

    assert re.search(match, os_error_message(exc)) and "rerun the same command" in os_error_message(exc)

    def boom(*a, **k):
        raise exc

    monkeypatch.setattr(stage, "run_normalize", boom)
    spec = tmp_path / "s.toml"
    spec.write_text('[source]\npath = "synthetic:primitives"\ncount = 4\n')
    result = runner.invoke(app, ["normalize", str(spec)])
    assert result.exit_code == 2 and re.search(match, " ".join(result.output.split()))
    assert "Traceback" not in result.output


def test_an_unreadable_mesh_is_reported_as_unreadable_not_corrupt(tmp_path, monkeypatch):
    from pipeline.io.meshes import InputError, check_input_file

    mesh = tmp_path / "m.obj"
    mesh.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    real_open = Path.open

    def denied(self, *a, **k):  # as root chmod cannot deny a read, so the open is made to fail
        if self == mesh:
            raise PermissionError(13, "Permission denied", str(self))
        return real_open(self, *a, **k)

    monkeypatch.setattr(Path, "open", denied)
    with pytest.raises(InputError, match=r"m\.obj.*permission denied.*chmod u\+r"):
        check_input_file(mesh, (".obj",), "mesh")


def test_evaluate_reads_store_targets_verified(tmp_path):
    # `evaluate`/`score` on a store with a missing target chunk: the shape and the fix, not "NaN clouds"
    from conftest import mock_store_missing_chunk
    from trainer.evaluate import load_clouds

    path = mock_store_missing_chunk(tmp_path, "target_points", 2)
    with pytest.raises(StoreError, match="shape 2 .*mock_0002"):
        load_clouds(path, "all")


def test_a_flipped_bit_in_a_chunk_is_caught_by_its_checksum(tmp_path):
    """Same length, one bit changed (bit rot, a bad copy): the chunk's CRC-32C refuses it, naming the
    shape and the fix, where zarr alone would decode wrong coordinates; the other shapes still read."""
    import zarr

    from data_specs import read_shape, verify_store

    path = tmp_path / "m.zarr"
    mock_trajectory_store(path, n_shapes=3, steps=10, interval=2, n_points=16)
    chunk = sorted(p for p in (path / "frames" / "c" / "1").rglob("*") if p.is_file())[0]
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0x10
    chunk.write_bytes(bytes(data))
    g = zarr.open_group(str(path), mode="r")
    with pytest.raises(StoreError, match=r"shape 1 \(mock_0001\): frames cannot be read.*--redo mock_0001"):
        read_shape(g, "frames", 1, where=str(path))
    assert np.isfinite(read_shape(g, "frames", 0)).all() and np.isfinite(read_shape(g, "frames", 2)).all()
    problems = verify_store(path)
    assert len(problems) == 1 and "shape 1 (mock_0001)" in problems[0], problems


def test_help_lists_the_choices_and_a_wrong_one_is_refused_before_any_work():
    """Choice options take their values from the spec's tuples (data_specs.spec), so `--help`
    shows them and a typo fails at once, naming the allowed values."""
    from typer.testing import CliRunner

    from pipeline.cli import app as pipeline_app
    from trainer.cli import app as trainer_app

    runner = CliRunner()
    text = runner.invoke(trainer_app, ["fit", "--help"], env={"COLUMNS": "250"}).output
    for shown in ("<ddk|gdk>", "<tiny|small|paper>", "<xyz|fourier>", "<film|concat|basis>", "<auto|cpu|cuda>",
                  "<uniform|motion|template|template_only>"):
        assert shown in text, shown
    assert "<auto|cpu|cuda>" in runner.invoke(pipeline_app, ["ddk", "--help"], env={"COLUMNS": "250"}).output
    bad = runner.invoke(trainer_app, ["fit", "no_such_spec.toml", "--point-encoding", "polar"])
    words = " ".join(bad.output.replace("│", " ").split())
    assert bad.exit_code != 0 and "'polar' is not one of 'xyz', 'fourier'" in words, words


def test_run_reporting_turns_expected_and_os_errors_into_one_line():
    """The CLIs' shared guard: expected errors keep their message, OS errors get the path and the
    fix, anything else propagates (a bug must show its traceback)."""
    from data_specs.errors import run_reporting

    said = []

    def fail(message):
        said.append(message)
        raise SystemExit(2)

    def boom(exc):
        raise exc

    with pytest.raises(SystemExit):
        run_reporting(boom, (ValueError,), fail, ValueError("spec.toml: [ddk].steps: must be >= 1"))
    with pytest.raises(SystemExit):
        run_reporting(boom, (ValueError,), fail, PermissionError(13, "Permission denied", "/out/store.zarr"))
    assert said[0] == "spec.toml: [ddk].steps: must be >= 1"
    assert said[1].startswith("/out/store.zarr: permission denied") and "rerun the same command" in said[1]
    with pytest.raises(KeyError):
        run_reporting(boom, (ValueError,), fail, KeyError("a bug"))
    assert run_reporting(lambda a, b=0: a + b, (ValueError,), fail, 2, b=3) == 5


def test_every_shipped_spec_saves_as_toml_and_loads_back_equal(tmp_path):
    """Spec.to_toml writes every field; the file loads to an equal spec (and one changed with
    `replace` saves its change)."""
    from data_specs import SPECS_DIR

    for path in sorted(SPECS_DIR.glob("*.toml")):
        spec = load_spec(path)
        out = tmp_path / path.name
        out.write_text(spec.to_toml())
        assert load_spec(out) == spec, path
        assert load_spec(out).precompute_sha256() == spec.precompute_sha256(), path
    changed = load_spec(SPECS_DIR / "mesh_shared.toml").replace("source", path="/elsewhere/*.obj")
    out.write_text(changed.to_toml())
    assert load_spec(out).source.path == "/elsewhere/*.obj"


def test_jobs_refuse_a_spec_that_differs_from_its_file(tmp_path):
    """The shards of `--jobs` reload the spec's file: a spec changed after loading would have them
    run the file's settings into the same store. Refused, with the fix."""
    from data_specs import SPECS_DIR
    from pipeline.stages.deform import run_ddk_jobs

    spec = load_spec(SPECS_DIR / "mesh_demo.toml").replace("experiment", output=str(tmp_path / "run"))
    with pytest.raises(ValueError, match=r"mesh_demo\.toml.*to_toml"):
        run_ddk_jobs(spec, 2, device="cpu")


def test_every_shipped_spec_loads():
    """Each spec in data_specs/specs passes validation (a field renamed or removed in the code would
    otherwise break a shipped spec only when a user runs it)."""
    from data_specs import SPECS_DIR

    specs = sorted(SPECS_DIR.glob("*.toml"))
    assert len(specs) >= 12
    for path in specs:
        spec = load_spec(path)
        assert spec.experiment.name == path.stem, path
