"""Pictures for the trainer side (matplotlib, headless): loss curves and sample grids."""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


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
    ax.set_xlabel("step")
    ax.set_ylabel("squared error per point / step scale^2")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(png)
    plt.close(fig)
    return Path(png)


def plot_sample_grid(samples: np.ndarray, png: str | Path, faces: np.ndarray | None = None, cols: int = 4,
                     titles: list[str] | None = None) -> Path:
    """A grid of point clouds (scatter coloured by height) or meshes (shaded triangles)."""
    n = len(samples)
    rows = max(1, (n + cols - 1) // cols)
    fig = plt.figure(figsize=(2.4 * cols, 2.4 * rows), dpi=90)
    for i, pts in enumerate(samples):
        ax = fig.add_subplot(rows, cols, i + 1, projection="3d")
        if faces is not None and len(faces):
            ax.plot_trisurf(pts[:, 0], pts[:, 2], pts[:, 1], triangles=faces, color="lightsteelblue",
                            edgecolor="none", linewidth=0, shade=True)
        else:
            ax.scatter(pts[:, 0], pts[:, 2], pts[:, 1], c=pts[:, 1], s=1.5, cmap="viridis", depthshade=False)
        lim = float(np.abs(pts).max()) or 1.0
        ax.set_xlim(-lim, lim)
        ax.set_ylim(-lim, lim)
        ax.set_zlim(-lim, lim)
        ax.set_box_aspect((1, 1, 1))
        ax.view_init(elev=20, azim=30)
        ax.set_axis_off()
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
