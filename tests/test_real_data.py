"""The shipped specs on the shared real data, at small counts (skipped when the data is absent)."""

from pathlib import Path

import numpy as np
import pytest
import trimesh
import zarr
from rich.console import Console

from conftest import SHARED_DATA, shared_path
from data_specs import SPECS_DIR, load_spec, validate_store
from pipeline.stages.deform import run_ddk
from pipeline.stages.normalize import run_normalize
from pipeline.stages.template import run_template

QUIET = Console(quiet=True)


def _shipped(name: str, tmp_path: Path, **sections):
    spec = load_spec(SPECS_DIR / name)
    spec = spec.replace("experiment", output=str(tmp_path / "out"))
    for section, changes in sections.items():
        spec = spec.replace(section, **changes)
    return spec


def _run_all(spec):
    run_normalize(spec, console=QUIET)
    run_template(spec, console=QUIET, device="cpu")
    run_ddk(spec, device="cpu", console=QUIET)
    return validate_store(spec.trajectory_store, require_complete=True)


@pytest.mark.slow
def test_pottery_pointclouds_all_stages(tmp_path):
    shared_path("pointclouds", "pottery", "train")
    spec = _shipped("pointcloud_pottery.toml", tmp_path,
                    source={"path": str(SHARED_DATA / "pointclouds" / "pottery" / "*" / "0[06]0[0-2].npy")},
                    template={"average_steps": 40}, ddk={"steps": 100, "interval": 20, "batch_size": 3})
    info = _run_all(spec)
    assert info.n_shapes == 6 and info.n_vertices == 2048 and info.n_frames == 6
    g = zarr.open_group(str(spec.trajectory_store), mode="r")
    paths = list(g["source_path"][:])
    folder_split = np.array([{"train": 0, "val": 1, "test": 2}[Path(p).parent.name] for p in paths])
    assert np.array_equal(info.split, folder_split), "split must come from the train/val/test folders"
    assert set(folder_split) == {0, 1}
    assert all(p.endswith(".npy") for p in paths)
    assert np.all(np.asarray(g["final_chamfer"][:]) < 5e-3)


@pytest.mark.slow
def test_shared_meshes_all_stages(tmp_path):
    shared_path("meshes", "spot.obj")
    spec = _shipped("mesh_shared.toml", tmp_path,
                    source={"path": str(SHARED_DATA / "meshes" / "s*.obj")},
                    normalize={"n_points": 3000}, template={"n_vertices": 600},
                    ddk={"steps": 200, "interval": 20, "batch_size": 2})
    info = _run_all(spec)
    g = zarr.open_group(str(spec.trajectory_store), mode="r")
    assert sorted(g["shape_id"][:]) == ["spot", "stanford-bunny"]
    # At 600 vertices (measured): the bunny folds 0.25% of its faces against the target's normals
    # with the shipped coarse-to-fine levels (6.2% deformed straight toward it), with chamfer 2.5e-3
    # (3.4e-3); spot 0% (0.5%). Against the template sphere's own faces 2.5% of the bunny's turn
    # over (1.1% straight): its ears' faces turn past 90 degrees without folding. The 5k-vertex
    # figures are in data_specs/README.md, "Sphere to mesh, coarse to fine"
    _assert_valid_meshes(g, info, chamfer_below=0.003, flipped_below=0.04, inverted_below=0.01, crossing_faces=0)
    norm = zarr.open_group(str(spec.normalized_store), mode="r")
    radii = np.linalg.norm(np.asarray(norm["points"][:]), axis=-1)
    assert radii.max() <= 1.0 + 1e-5, "unit_sphere convention: targets inside the template sphere"


def _assert_valid_meshes(g, info, chamfer_below: float, flipped_below: float = 0.01,
                         inverted_below: float | None = None, crossing_faces: int | None = None) -> None:
    """Every final frame: edge-manifold, watertight, Euler unchanged, few flipped (and inverted)
    faces, close to its target (and with at most `crossing_faces` self-intersecting faces)."""
    from pipeline.quality import mesh_quality

    faces = np.asarray(g["template_faces"][:])
    template = np.asarray(g["template_vertices"][:])
    for s in range(info.n_shapes):
        q = mesh_quality(np.asarray(g["frames"][s, 0]), faces, template, np.asarray(g["target_points"][s]),
                         np.asarray(g["target_normals"][s]))
        assert q["edge_manifold"] and q["watertight"] and q["euler_unchanged"], (s, q)
        assert q["flipped_fraction"] < flipped_below, (s, q["flipped_fraction"])
        if inverted_below is not None:
            assert q["inverted_fraction"] < inverted_below, (s, q["inverted_fraction"])
        assert q["chamfer"] < chamfer_below, (s, q["chamfer"])
        if crossing_faces is not None:
            assert q["self_intersecting_faces"] <= crossing_faces, (s, q["self_intersecting_faces"])


def test_synthetic_meshes_stay_valid(tmp_path):
    spec = _shipped("mesh_demo.toml", tmp_path, source={"count": 2}, normalize={"n_points": 2000},
                    ddk={"steps": 200, "interval": 20, "batch_size": 2})
    info = _run_all(spec)
    g = zarr.open_group(str(spec.trajectory_store), mode="r")
    _assert_valid_meshes(g, info, chamfer_below=0.01)

    # the same report for sampled meshes (samples.npy of `ddm-train sample`)
    import pytest

    from pipeline.io.meshes import InputError
    from pipeline.quality_report import samples_quality

    finals = np.asarray(g["frames"][:, 0])
    mirrored = np.asarray(g["template_vertices"][:]) * np.array([-1.0, 1.0, 1.0])  # orientation reversed
    samples = tmp_path / "samples.npy"
    np.save(samples, np.concatenate([finals[::-1], mirrored[None]]).astype(np.float32))
    rows = samples_quality(spec, samples)
    ids = list(g["shape_id"][:])
    assert [r["shape_id"] for r in rows[:2]] == [f"sample_{i:04d} (nearest {ids[1 - i]})" for i in range(2)]
    assert all(r["watertight"] and r["flipped_fraction"] < 0.01 for r in rows[:2])
    assert rows[2]["flipped_fraction"] > 0.5 and rows[2]["inverted_fraction"] > 0.5

    # the store's report: the outputs against what their targets themselves score
    from pipeline.quality_report import store_quality

    rows = store_quality(spec)
    for r in rows:
        assert r["inverted_fraction"] < 0.01 and r["target_self_intersecting_faces"] == 0, r
        assert r["chamfer_to_floor"] == pytest.approx(r["chamfer"] / r["chamfer_floor"]) and r["chamfer_floor"] > 0
    # `quality --render`: each final frame next to its target, titled from the report
    from typer.testing import CliRunner

    from pipeline.cli import app

    spec_file = tmp_path / "spec.toml"
    spec_file.write_text(spec.to_toml())
    result = CliRunner().invoke(app, ["quality", str(spec_file), "--render", str(tmp_path / "q" / "quality.png")])
    assert result.exit_code == 0, result.output
    assert (tmp_path / "q" / "quality.png").stat().st_size > 10_000 and "final frames drawn" in result.output
    refused = CliRunner().invoke(app, ["quality", str(spec_file), "--samples", str(samples), "--render", str(tmp_path / "x.png")])
    assert refused.exit_code == 2 and "--samples" in refused.output and not (tmp_path / "x.png").exists()

    # bench.mesh_sweep reruns the kernel with overrides on the store's targets, writing nothing
    from bench.mesh_sweep import sweep_rows

    before = np.asarray(g["frames"][:])
    faces_shape = np.asarray(g["template_faces"][:]).shape
    swept = sweep_rows(spec, [ids[0]], {"steps": 200, "interval": 20}, save=tmp_path / "swept", frames=tmp_path / "frames")
    assert swept[0]["shape"] == ids[0] and swept[0]["valid"]
    assert (tmp_path / "frames" / f"{ids[0]}_frames.png").stat().st_size > 10_000
    saved = trimesh.load(tmp_path / "swept" / f"{ids[0]}.obj", process=False)
    assert saved.faces.shape == faces_shape
    # the spec's own kernel and seed reproduce the stored final frame (rounded to 2^-13 there)
    assert np.abs(np.asarray(saved.vertices) - before[0, 0]).max() <= 2.0**-14 + 1e-6
    assert swept[0]["chamfer_e4"] == pytest.approx(1e4 * rows[0]["chamfer"], rel=0.02)
    assert np.array_equal(np.asarray(g["frames"][:]), before)
    np.save(samples, finals[:, :10])
    with pytest.raises(InputError, match="samples.npy.*does not match the template"):
        samples_quality(spec, samples)
    diverged = finals.copy()
    diverged[1, 3] = np.nan  # a sample of a diverged model: refused by name, not scored as crossing-free
    np.save(samples, diverged)
    with pytest.raises(InputError, match=r"samples.npy.*sample 1 \(of 2\) has NaN or inf"):
        samples_quality(spec, samples)


@pytest.mark.slow
def test_face_spec_every_step_is_a_frame(tmp_path):
    shared_path("faces", "neutral.obj")
    spec = _shipped("face_ict.toml", tmp_path, source={"path": str(SHARED_DATA / "faces" / "jaw*.obj")},
                    template={"path": str(SHARED_DATA / "faces" / "neutral.obj"),
                              "basis": (str(SHARED_DATA / "faces" / "*.obj"),)},
                    ddk={"steps": 12, "interval": 1, "relaxation_steps": 3.0, "batch_size": 2})
    info = _run_all(spec)
    assert info.n_frames == 13 and info.n_vertices == 6706 and info.task == "face"
    g = zarr.open_group(str(spec.trajectory_store), mode="r")
    assert "neutral" not in list(g["shape_id"][:]), "the template is not one of its own targets"
    # one shared frame: the normalized neutral keeps its proportions (face ~ 0.75 wide, 1 tall)
    template = np.asarray(g["template_vertices"][:])
    extent = template.max(0) - template.min(0)
    assert extent.max() == np.float32(1.0) or abs(extent.max() - 1.0) < 1e-5
    assert np.all(np.asarray(g["final_chamfer"][:]) < 1e-3)
