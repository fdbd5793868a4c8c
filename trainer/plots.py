"""Pictures for the trainer side (matplotlib, headless): loss curves and sample grids."""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from data_specs.camera import DEFAULT_VIEW, Camera  # noqa: E402


def read_metrics_jsonl(path: str | Path) -> list[dict]:
    """The records of a metrics.jsonl written by `fit`, in order (blank lines skipped)."""
    return [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]


def plot_loss_curve(metrics_jsonl: str | Path, png: str | Path, label: str = "") -> Path:
    """Training loss and the identity-step baseline against steps (log scale)."""
    rows = read_metrics_jsonl(metrics_jsonl)
    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=100)
    if rows:
        steps = [r["step"] for r in rows]
        ax.plot(steps, [r["loss"] for r in rows], label=f"{label} loss".strip())
        ax.plot(steps, [r["identity_loss"] for r in rows], "--", label="identity step x_{t-1} = x_t (noise-free input)")
        ax.set_yscale("log")
        ax.legend()
    else:  # fewer steps than --log-every: an empty curve that says so
        ax.text(0.5, 0.5, "no records yet (fewer steps than --log-every)", ha="center", va="center",
                transform=ax.transAxes)
    ax.set_xlabel("step")
    ax.set_ylabel("squared error per point / step scale^2")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(png)
    plt.close(fig)
    return Path(png)


def plot_sample_grid(samples: np.ndarray, png: str | Path, faces: np.ndarray | None = None, cols: int = 4,
                     titles: list[str] | None = None, view: tuple[float, float] = DEFAULT_VIEW) -> Path:
    """A grid of point clouds (coloured by height, +y) or meshes (shaded triangles), each framed
    by the cube [-L, L]^3 with L its largest absolute coordinate, seen from `view` (elevation,
    azimuth; the project's one camera convention, `data_specs/camera.py`)."""
    from matplotlib.colors import ListedColormap, Normalize

    from .render import draw_mesh, draw_points, is_closed

    n = len(samples)
    rows = max(1, (n + cols - 1) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(2.4 * cols, 2.4 * rows), dpi=90, squeeze=False)
    for ax in axes.flat[n:]:
        ax.set_axis_off()
    for i, pts in enumerate(samples):
        ax = axes.flat[i]
        pts = np.asarray(pts, dtype=np.float64)
        camera = Camera(np.zeros(3), float(np.abs(pts).max()) or 1.0, *view)
        if faces is not None and len(faces):
            draw_mesh(ax, pts, faces, camera, np.zeros(len(pts)), ListedColormap(["lightsteelblue"]), Normalize(0, 1),
                      cull=is_closed(faces))
        else:
            lo, hi = float(pts[:, 1].min()), float(pts[:, 1].max())
            draw_points(ax, pts, camera, pts[:, 1], plt.get_cmap("viridis"), Normalize(lo, hi if hi > lo else lo + 1))
        if titles:
            ax.set_title(titles[i], fontsize=8)
    fig.tight_layout()
    fig.savefig(png)
    plt.close(fig)
    return Path(png)


def plot_loss_curves(curves: dict[str, str | Path], png: str | Path, titles: dict[str, str] | None = None) -> Path:
    """One panel per run: training loss against steps (log scale) from each metrics.jsonl.

    curves: label -> metrics.jsonl written by `fit`. Panels, not one axis, because the DDK loss
    (squared error per point / step scale^2) and the GDK loss (epsilon MSE) are different units;
    the identity-step baseline is drawn for DDK runs, where it is the meaningful reference.
    """
    fig, axes = plt.subplots(1, len(curves), figsize=(5 * len(curves), 3.5), dpi=100, squeeze=False)
    for ax, (label, path) in zip(axes[0], curves.items()):
        rows = read_metrics_jsonl(path)
        if rows:
            steps = [r["step"] for r in rows]
            marker = "o" if len(rows) < 20 else None  # a short run's few points stay visible
            ax.plot(steps, [r["loss"] for r in rows], marker=marker, label=f"{label} loss")
            if label.lower().startswith("ddk"):
                ax.plot(steps, [r["identity_loss"] for r in rows], "--", marker=marker, label="identity step x_{t-1} = x_t")
            ax.set_yscale("log")
        ax.set_title((titles or {}).get(label, label), fontsize=9)
        ax.set_xlabel("step")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(png)
    plt.close(fig)
    return Path(png)
