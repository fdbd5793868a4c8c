"""Sampling animations: OBJ sequence, displacement-coloured GIF with a fixed colour scale, `sample --animate`."""

from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image
from typer.testing import CliRunner

from data_specs.store import create_store, write_shape
from trainer.animation import (AnimationStyle, colour_limit, render_frames, shown_frames, step_displacements,
                               write_animation)
from trainer.cli import app
from trainer.render import is_closed
from trainer.train import FitOptions, fit

SMALL = AnimationStyle(width=240, height=200, frame_ms=50, last_frame_ms=100)


def _sphere_trajectory(steps=6):
    """An icosphere growing from radius 0.5 by steps that halve each time: (steps + 1, V, 3), faces."""
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.5)
    radii = 0.5 + np.concatenate([[0.0], np.cumsum(0.2 * 0.5 ** np.arange(steps))])
    traj = np.stack([sphere.vertices * (r / 0.5) for r in radii])
    return traj, np.asarray(sphere.faces), radii


def test_displacements_and_fixed_scale():
    traj, _, radii = _sphere_trajectory()
    disp = step_displacements(traj)
    assert disp.shape == traj.shape[:2] and np.all(disp[0] == 0)
    np.testing.assert_allclose(disp[1:, 0], np.diff(radii), rtol=1e-9)
    assert colour_limit(disp) == pytest.approx(np.percentile(disp[1:], 99))
    assert colour_limit(np.zeros((3, 5))) > 0  # a still trajectory still has a valid scale
    assert shown_frames(101, 0) == list(range(101))
    picked = shown_frames(101, 10)
    assert picked[0] == 0 and picked[-1] == 100 and len(picked) == 10


def test_gif_and_obj_sequence(tmp_path):
    traj, faces, _ = _sphere_trajectory()
    out = write_animation(traj, faces, tmp_path / "anim", SMALL, times=list(range(6, -1, -1)))
    gif = Image.open(out["gif"])
    assert gif.format == "GIF" and gif.size == (SMALL.width, SMALL.height)
    assert gif.n_frames == len(traj)
    assert [p.name for p in out["objs"]] == [f"frame_{k:04d}.obj" for k in range(len(traj))]
    for k, path in enumerate(out["objs"]):
        mesh = trimesh.load(path, process=False)
        assert len(mesh.faces) == len(faces) and len(mesh.vertices) == traj.shape[1]
        np.testing.assert_allclose(mesh.vertices, traj[k], atol=1e-5)
        assert sum(line.startswith("vn ") for line in path.read_text().splitlines()) == traj.shape[1]


def test_colour_scale_is_fixed_across_frames():
    """Steps halve each frame: with one scale the mesh turns lighter frame by frame (YlOrRd: light = slow),
    and the colour bar is pixel-identical in every frame."""
    traj, faces, _ = _sphere_trajectory()
    images, top = render_frames(traj, faces, SMALL)
    assert top == pytest.approx(colour_limit(step_displacements(traj)))
    bar = [im[:, int(0.82 * SMALL.width):] for im in images]
    assert all(np.array_equal(bar[0], b) for b in bar[1:])
    mesh_area = [im[:, : int(0.78 * SMALL.width)].astype(float) for im in images]
    # YlOrRd's luminance falls from light (zero) to dark red (top): lit mesh pixels only (not the white background)
    light = [(a @ np.array([0.2126, 0.7152, 0.0722]))[a.sum(-1) < 3 * 250].mean() for a in mesh_area]
    assert all(b2 > b1 for b1, b2 in zip(light[1:], light[2:])), light
    assert light[0] > light[1]  # the template frame (no motion) is the lightest of the moving start


def test_point_cloud_gif_only(tmp_path):
    rng = np.random.default_rng(0)
    traj = np.cumsum(rng.normal(0, 0.01, (5, 300, 3)), axis=0)
    out = write_animation(traj, None, tmp_path / "pc", SMALL)
    assert "objs" not in out and not list((tmp_path / "pc").glob("*.obj"))
    assert Image.open(out["gif"]).n_frames == 5


def test_closed_mesh_detection_decides_culling():
    grid = trimesh.creation.box().faces[:2]  # two triangles: an open square
    assert not is_closed(grid)
    assert is_closed(trimesh.creation.icosphere(subdivisions=1).faces)


def test_bad_trajectory_is_refused(tmp_path):
    with pytest.raises(ValueError, match="steps \\+ 1, V, 3"):
        write_animation(np.zeros((4, 3)), None, tmp_path)
    with pytest.raises(ValueError, match="faces indexing"):
        write_animation(np.zeros((2, 4, 3)), np.array([[0, 1, 9]]), tmp_path)


def _mesh_store(path: Path, steps=8, interval=2) -> Path:
    """A store of two icospheres deformed linearly into ellipsoids (same faces in every frame)."""
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.6)
    template = sphere.vertices.astype(np.float32)
    axes = np.array([[1.2, 0.7, 0.9], [0.8, 1.1, 0.6]], np.float32)
    targets = template[None] * axes[:, None]
    group = create_store(
        path, task="mesh", template_vertices=template, template_faces=sphere.faces.astype(np.int32),
        target_points=targets, target_normals=np.zeros_like(targets), shape_id=["a", "b"],
        source_path=["test://a", "test://b"], source_sha256=["0" * 64] * 2, split=np.zeros(2, np.uint8),
        steps=steps, interval=interval, normalization="none", spec={"test": True}, spec_sha256="test",
        pipeline_version="test")
    t = np.arange(0, steps + 1, interval, dtype=np.float32) / steps
    for s in range(2):
        frames = targets[s][None] + t[:, None, None] * (template[None] - targets[s][None])
        write_shape(group, s, frames, final_chamfer=0.0)
    return path


def test_sample_cli_animate_writes_obj_sequence_and_gif(tmp_path):
    store = _mesh_store(tmp_path / "mesh.zarr")
    result = fit(FitOptions(stores=(str(store),), output=str(tmp_path / "fit"), batch_size=2, max_steps=3,
                            beta=1e-6, log_every=1, checkpoint_every=3, device="cpu"))
    cli = CliRunner().invoke(app, ["sample", str(result.checkpoint), "--n", "3", "--animate", "--animate-n", "2",
                                   "--output", str(tmp_path / "s"), "--device", "cpu"])
    assert cli.exit_code == 0, cli.output
    folders = sorted((tmp_path / "s" / "animation").iterdir())
    assert [f.name for f in folders] == ["sample_0000", "sample_0001"]
    trajectory = np.load(tmp_path / "s" / "trajectory.npy")  # --animate keeps the trajectory
    assert trajectory.shape[:2] == (3, 5)
    n_faces = len(trimesh.creation.icosphere(subdivisions=2).faces)
    for i, folder in enumerate(folders):
        objs = sorted(folder.glob("frame_*.obj"))
        assert len(objs) == 5
        last = trimesh.load(objs[-1], process=False)
        assert len(last.faces) == n_faces
        np.testing.assert_allclose(last.vertices, trajectory[i, -1], atol=1e-5)
        assert Image.open(folder / "animation.gif").n_frames == 5
    bad = CliRunner().invoke(app, ["sample", str(result.checkpoint), "--animate", "--view", "up", "--device", "cpu"])
    assert bad.exit_code == 2 and "ELEVATION,AZIMUTH" in bad.output


def test_mp4_when_imageio_ffmpeg_is_installed(tmp_path):
    pytest.importorskip("imageio_ffmpeg", reason="MP4 output is optional (pip install imageio-ffmpeg)")
    traj, faces, _ = _sphere_trajectory(steps=3)
    out = write_animation(traj, faces, tmp_path / "mp4", SMALL)
    assert out["mp4"].stat().st_size > 0 and out["mp4"].read_bytes()[4:8] == b"ftyp"


def test_points_that_do_not_move_still_show_on_white():
    """The first frame (zero displacement) is drawn in the colour map's lowest colour: it must
    stand out from the white background (it was near-white yellow)."""
    from trainer.animation import displacement_cmap

    r, g, b, _ = displacement_cmap()(0.0)
    luminance = 0.2126 * r + 0.7152 * g + 0.0722 * b
    assert luminance < 0.85, (r, g, b)
