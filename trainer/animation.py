"""Animations of one sampled trajectory: an OBJ sequence and a displacement-coloured GIF (or MP4).

The colour of a vertex in frame k is |x_k - x_{k-1}|, how far the reverse step that produced
frame k moved it (zero in frame 0, the template): the paper's last-row visualisation.  One
camera and one colour scale hold for every frame, so motion and speed compare across frames.

    write_animation(trajectory (S+1, V, 3), faces (F, 3) or empty, folder)
      -> folder/frame_0000.obj ... frame_S.obj (meshes), folder/animation.gif [, animation.mp4]
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
from matplotlib import colormaps  # noqa: E402
from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: E402
from matplotlib.cm import ScalarMappable  # noqa: E402
from matplotlib.colors import Normalize  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from data_specs.camera import DEFAULT_VIEW  # noqa: E402

from .render import Camera, draw_mesh, draw_points, is_closed  # noqa: E402

# light at zero, so the shading of still regions stays readable; dark red at the scale top
CMAP = "YlOrRd"
# The colour map's first 35% (near-white yellows) is dropped: points that do not move (the
# first frame) must still show on the white background.
CMAP_START = 0.35


def displacement_cmap():
    """The colour map of per-step displacement: CMAP from CMAP_START to its dark end."""
    from matplotlib.colors import ListedColormap

    return ListedColormap(colormaps[CMAP](np.linspace(CMAP_START, 1.0, 256)), name=f"{CMAP}_visible")


@dataclass(frozen=True)
class AnimationStyle:
    """Frame size in pixels, frame time in ms, the hold on the last frame, and the view."""

    width: int = 480
    height: int = 400
    frame_ms: int = 120
    last_frame_ms: int = 1200
    view: tuple[float, float] = DEFAULT_VIEW
    max_frames: int = 0  # 0 = every step; else at most this many (evenly spaced, ends kept) in the GIF/MP4


def step_displacements(trajectory: np.ndarray) -> np.ndarray:
    """trajectory (S+1, V, 3) -> (S+1, V) |x_k - x_{k-1}| in data units, row 0 all zero."""
    traj = _as_trajectory(trajectory)
    out = np.zeros(traj.shape[:2])
    out[1:] = np.linalg.norm(np.diff(traj, axis=0), axis=-1)
    return out


def colour_limit(displacements: np.ndarray, percentile: float = 99.0) -> float:
    """The top of the fixed colour scale (data units): a high percentile of the per-step displacements
    (S+1, V) of every step of the animation, so a few fast vertices do not wash out the rest."""
    moving = np.asarray(displacements)[1:]
    top = float(np.percentile(moving, percentile)) if moving.size else 0.0
    return top if top > 0 else 1e-12


def shown_frames(n_frames: int, max_frames: int) -> list[int]:
    """Frame indices drawn in the GIF: all, or `max_frames` evenly spaced ones with both ends kept."""
    if max_frames <= 0 or max_frames >= n_frames:
        return list(range(n_frames))
    return sorted({int(round(v)) for v in np.linspace(0, n_frames - 1, max(max_frames, 2))})


def write_obj_sequence(trajectory: np.ndarray, faces: np.ndarray, folder: str | Path) -> list[Path]:
    """One OBJ with per-vertex normals per frame: folder/frame_0000.obj, ... (opens in Blender, MeshLab)."""
    import trimesh

    traj = _as_trajectory(trajectory)
    faces = _as_faces(faces, traj.shape[1])
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for k, vertices in enumerate(traj):
        path = folder / f"frame_{k:04d}.obj"
        trimesh.Trimesh(vertices, faces, process=False).export(path, include_normals=True)
        paths.append(path)
    return paths


def render_frames(trajectory: np.ndarray, faces: np.ndarray | None, style: AnimationStyle = AnimationStyle(),
                  times: Sequence[int] | None = None) -> tuple[list[np.ndarray], float]:
    """RGB images (height, width, 3) uint8 of the shown frames, and the colour-scale top (data units).

    Args:
        trajectory: (S+1, V, 3), the template first.
        faces: (F, 3) for meshes; None or empty for point clouds.
        style: size, view and frame cap.
        times: the diffusion time of each frame (S+1,), shown in the frame titles.
    """
    traj = _as_trajectory(trajectory)
    mesh = faces is not None and len(faces) > 0
    if mesh:
        faces = _as_faces(faces, traj.shape[1])
    disp = step_displacements(traj)
    norm = Normalize(0.0, colour_limit(disp))
    cmap = displacement_cmap()
    camera = Camera.framing(traj, *style.view)
    cull = mesh and is_closed(faces)
    dpi = 100
    figure = Figure(figsize=(style.width / dpi, style.height / dpi), dpi=dpi)
    canvas = FigureCanvasAgg(figure)
    ax = figure.add_axes((0.0, 0.0, 0.8, 0.92))
    cax = figure.add_axes((0.83, 0.1, 0.035, 0.75))
    bar = figure.colorbar(ScalarMappable(norm=norm, cmap=cmap), cax=cax, extend="max")
    bar.set_label("|x_k - x_(k-1)|  (data units)", fontsize=8)
    bar.ax.tick_params(labelsize=7)
    bar.formatter.set_powerlimits((-2, 3))
    title = figure.text(0.4, 0.95, "", ha="center", va="center", fontsize=9)
    images, n = [], len(traj) - 1
    for k in shown_frames(len(traj), style.max_frames):
        ax.clear()
        if mesh:
            draw_mesh(ax, traj[k], faces, camera, disp[k], cmap, norm, cull=cull)
        else:
            draw_points(ax, traj[k], camera, disp[k], cmap, norm)
        when = f", t = {times[k]}" if times is not None else ""
        title.set_text(f"step {k} / {n}{when}")
        canvas.draw()
        images.append(np.asarray(canvas.buffer_rgba())[..., :3].copy())
    return images, norm.vmax


def write_gif(images: Sequence[np.ndarray], path: str | Path, style: AnimationStyle = AnimationStyle()) -> Path:
    """An endlessly looping GIF of RGB frames (pillow), the last frame held for `style.last_frame_ms`."""
    from PIL import Image

    if not images:
        raise ValueError("write_gif: no frames")
    frames = [Image.fromarray(im) for im in images]
    durations = [style.frame_ms] * (len(frames) - 1) + [style.last_frame_ms]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=durations, loop=0, disposal=1)
    return path


def mp4_available() -> bool:
    try:
        import imageio_ffmpeg  # noqa: F401
    except ImportError:
        return False
    return True


def write_mp4(images: Sequence[np.ndarray], path: str | Path, style: AnimationStyle = AnimationStyle()) -> Path:
    """H.264 MP4 of RGB frames through imageio-ffmpeg's bundled ffmpeg (an optional dependency)."""
    import imageio_ffmpeg

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    height, width = images[0].shape[:2]
    writer = imageio_ffmpeg.write_frames(str(path), (width, height), fps=1000.0 / style.frame_ms,
                                         macro_block_size=8, quality=7)
    try:
        writer.send(None)
        for im in images:
            writer.send(np.ascontiguousarray(im))
    finally:
        writer.close()
    return path


def write_animation(trajectory: np.ndarray, faces: np.ndarray | None, folder: str | Path,
                    style: AnimationStyle = AnimationStyle(), times: Sequence[int] | None = None,
                    mp4: bool = True) -> dict[str, Path | list[Path] | float]:
    """The OBJ sequence (meshes), animation.gif and, when imageio-ffmpeg is installed, animation.mp4.

    Returns the written paths ("objs", "gif", optionally "mp4") and "colour_max", the top of the
    fixed colour scale in data units.
    """
    folder = Path(folder)
    out: dict[str, Path | list[Path] | float] = {}
    if faces is not None and len(faces):
        out["objs"] = write_obj_sequence(trajectory, faces, folder)
    images, top = render_frames(trajectory, faces, style, times)
    out["gif"] = write_gif(images, folder / "animation.gif", style)
    if mp4 and mp4_available():
        out["mp4"] = write_mp4(images, folder / "animation.mp4", style)
    out["colour_max"] = top
    return out


def _as_trajectory(trajectory: np.ndarray) -> np.ndarray:
    traj = np.asarray(trajectory, dtype=np.float64)
    if traj.ndim != 3 or traj.shape[2] != 3 or traj.shape[0] < 1 or traj.shape[1] < 1:
        raise ValueError(f"expected a trajectory of shape (steps + 1, V, 3), got {traj.shape}")
    return traj


def _as_faces(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    faces = np.asarray(faces, dtype=np.int64)
    if faces.ndim != 2 or faces.shape[1] != 3 or (faces.size and (faces.min() < 0 or faces.max() >= n_vertices)):
        raise ValueError(f"expected (F, 3) faces indexing {n_vertices} vertices, got shape {faces.shape}")
    return faces
