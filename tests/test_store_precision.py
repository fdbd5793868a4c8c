"""The quantized trajectory store: every coordinate within its recorded bound, the template end
exact, the bound in the attributes, smaller than lossless, refusals that name the fix."""

from __future__ import annotations

import numpy as np
import pytest
import zarr

from data_specs import (SPECS_DIR, StoreError, load_spec, mock_trajectory_store, quantum_max_error,
                        snap_to_quantum, validate_store, verify_store, write_shape)
from data_specs.spec import SpecError, spec_from_dict


def _bytes(path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def test_snap_by_hand():
    # grid 2^-2 = 0.25: 0.3 -> 0.25; 0.375 = 1.5 quanta -> 2 (half to even, as numcodecs) = 0.5;
    # -0.125 = -0.5 quanta -> -0 ; 0.625 = 2.5 quanta -> 2 = 0.5
    np.testing.assert_array_equal(snap_to_quantum([0.3, 0.375, -0.125, 0.625], 2), [0.25, 0.5, 0.0, 0.5])
    assert quantum_max_error(2) == 0.125 and quantum_max_error(13) == 2.0 ** -14 and quantum_max_error(0) == 0.0
    x = np.float32([0.1234567])
    np.testing.assert_array_equal(snap_to_quantum(x, 0), x)  # 0: lossless


def test_quantized_store_reads_back_within_its_bound(tmp_path):
    exact = mock_trajectory_store(tmp_path / "exact.zarr", n_shapes=3, n_points=200, steps=20, interval=2)
    q = mock_trajectory_store(tmp_path / "q.zarr", n_shapes=3, n_points=200, steps=20, interval=2, quantum_bits=13)
    info = validate_store(tmp_path / "q.zarr")  # check_values: frame t=T equals the template bit for bit
    assert info.quantum_bits == 13 and info.max_abs_error == 2.0 ** -14
    assert q.attrs["coordinate_max_abs_error"] == 2.0 ** -14 and validate_store(tmp_path / "exact.zarr").quantum_bits == 0
    template = np.asarray(q["template_vertices"][:])
    np.testing.assert_array_equal(template, snap_to_quantum(np.asarray(exact["template_vertices"][:]), 13))
    for name in ("target_points", "target_normals"):
        a, b = np.asarray(exact[name][:]), np.asarray(q[name][:])
        err = np.abs(a - b).max()
        assert err <= info.max_abs_error, name
        assert err > info.max_abs_error / 4, name  # it is quantized, not silently lossless
        assert b.dtype == np.float32
    # frames the writer computed (from the stored template), read back within the bound
    rng = np.random.default_rng(1)
    written = (np.asarray(q["frames"][0]) + rng.normal(0, 0.01, size=q["frames"].shape[1:])).astype(np.float32)
    written[-1] = template
    write_shape(q, 0, written, 0.0)
    back = np.asarray(q["frames"][0])
    assert info.max_abs_error / 4 < np.abs(back - written).max() <= info.max_abs_error
    np.testing.assert_array_equal(back, snap_to_quantum(written, 13))
    assert np.array_equal(np.asarray(q["frames"][:, -1]), np.broadcast_to(template, (3, *template.shape)))
    assert verify_store(tmp_path / "q.zarr") == []
    # the frames move smoothly here: the delta-coded integers pack much tighter than float32
    assert _bytes(tmp_path / "exact.zarr" / "frames") > 2.5 * _bytes(tmp_path / "q.zarr" / "frames")


def test_quantized_store_refuses_what_int32_cannot_hold(tmp_path):
    g = mock_trajectory_store(tmp_path / "q.zarr", n_shapes=2, complete=False, quantum_bits=13)
    frames = np.zeros((6, 64, 3), np.float32)
    frames[2, 0, 0] = 1e6  # a diverged deformation
    with pytest.raises(StoreError, match="exceed the range.*quantum_bits=13.*lower ddk.eta"):
        write_shape(g, 0, frames, 0.0)
    assert not bool(g["complete"][0])


def test_store_quantum_bits_in_the_spec():
    spec = load_spec(SPECS_DIR / "demo.toml")
    assert spec.ddk.store_quantum_bits == 13
    lossless = spec.replace("ddk", store_quantum_bits=0)
    assert lossless.precompute_sha256() != spec.precompute_sha256()
    for bad in (-1, 21):
        with pytest.raises(SpecError, match="store_quantum_bits"):
            spec_from_dict({"ddk": {"store_quantum_bits": bad}})


def test_a_ddk_store_is_quantized_and_its_frames_are_the_kernels(tmp_path):
    """The pipeline writes at the spec's precision, starting the DDK from the snapped template, so
    the last frame is the stored template and every frame is on the grid; the deformation
    converges as well as the lossless run's."""
    from rich.console import Console

    from pipeline.stages.deform import run_ddk
    from pipeline.stages.normalize import run_normalize
    from pipeline.stages.template import run_template

    quiet = Console(quiet=True)
    frames, chamfer = {}, {}
    for bits in (0, 13):
        path = tmp_path / f"b{bits}.toml"
        path.write_text(f"""
[experiment]
task = "pointcloud"
output = "{tmp_path / f'b{bits}'}"
[source]
path = "synthetic:blobs"
count = 2
[normalize]
n_points = 128
[template]
n_vertices = 128
average_steps = 10
[ddk]
steps = 20
interval = 5
noise_std_start = 0.0
store_quantum_bits = {bits}
""")
        spec = load_spec(path)
        run_normalize(spec, console=quiet)
        run_template(spec, console=quiet, device="cpu")
        run_ddk(spec, device="cpu", console=quiet)
        info = validate_store(spec.trajectory_store, require_complete=True)
        assert info.quantum_bits == bits
        g = zarr.open_group(str(spec.trajectory_store), mode="r")
        frames[bits], chamfer[bits] = np.asarray(g["frames"][:]), np.asarray(g["final_chamfer"][:])
        assert np.array_equal(frames[bits][:, -1], np.broadcast_to(g["template_vertices"][:], frames[bits][:, -1].shape))
    np.testing.assert_array_equal(frames[13], snap_to_quantum(frames[13], 13))
    assert not np.array_equal(frames[0], snap_to_quantum(frames[0], 13))
    np.testing.assert_allclose(chamfer[13], chamfer[0], rtol=0.2)


def test_inspect_shows_the_precision(tmp_path):
    from rich.console import Console

    from pipeline.inspect_store import describe, print_description

    mock_trajectory_store(tmp_path / "q.zarr", quantum_bits=13)
    mock_trajectory_store(tmp_path / "x.zarr")
    d = describe(tmp_path / "q.zarr")
    assert d["quantum_bits"] == 13 and d["coordinate_max_abs_error"] == 2.0 ** -14
    console = Console(record=True, width=200)
    print_description(d, console)
    print_description(describe(tmp_path / "x.zarr"), console)
    text = console.export_text()
    assert "multiples of 2^-13, max error 6.1e-05" in text and "lossless float32" in text


def test_a_grid_coarser_than_the_motion_is_reported():
    """Every kept step moving 1e-5 (a face with interval 1) on the default 2^-13 grid: most steps
    round to zero, and the DDK stage says so with the fix; ordinary motion says nothing."""
    from rich.console import Console

    from pipeline.stages.deform import _warn_if_quantum_too_coarse

    t = np.arange(50, dtype=np.float32)[None, :, None, None]
    slow = (0.3 + 1e-5 * t * np.ones((1, 1, 20, 3))).astype(np.float32)
    console = Console(record=True, width=300)
    assert _warn_if_quantum_too_coarse(slow, 13, console)
    said = console.export_text()
    assert "round to zero at store_quantum_bits = 13" in said and "store_quantum_bits = 0 (lossless)" in said
    assert not _warn_if_quantum_too_coarse(slow, 0, console)  # lossless: nothing to say
    fast = (0.3 + 1e-2 * t * np.ones((1, 1, 20, 3))).astype(np.float32)
    assert not _warn_if_quantum_too_coarse(fast, 13, console)


def test_the_face_specs_keep_every_step_lossless():
    for name in ("face_ict.toml", "face_ict_paper.toml"):
        assert load_spec(SPECS_DIR / name).ddk.store_quantum_bits == 0
