"""`ddm-pipeline inspect`: describe a trajectory store, export a shape's frames, render a strip."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from data_specs import TrajectoryStore

from .retry import run_label


def _disk_bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in Path(path).rglob("*") if f.is_file())


def describe(path: str | Path) -> dict:
    """Summary of a store as plain JSON-able values."""
    store = TrajectoryStore(path, check_values=False)
    info = store.info
    V, M, K = info.n_vertices, info.n_target_points, info.n_frames
    raw = 4 * info.n_shapes * (K * V * 3 + 2 * M * 3)  # float32 frames, target points and normals
    disk = _disk_bytes(Path(path))
    cd = store.final_chamfer[info.complete]
    ids = store.shape_ids
    return {
        "path": str(path), "schema_version": int(store.attrs["schema_version"]), "task": info.task,
        "shapes": info.n_shapes, "complete": info.n_complete,
        "incomplete_ids": [ids[i] for i in np.flatnonzero(~info.complete)][:20],
        "frames": info.n_frames, "steps": info.steps, "interval": info.interval,
        "vertices": info.n_vertices, "template_faces": int(len(store.template_faces)),
        "target_points": info.n_target_points, "frames_chunks": [1, store.frames_per_chunk, V, 3],
        "bytes_on_disk": disk, "bytes_uncompressed": raw, "compression_ratio": raw / max(disk, 1),
        "bytes_per_shape": disk / max(info.n_complete, 1),
        "quantum_bits": info.quantum_bits, "coordinate_max_abs_error": info.max_abs_error,
        "final_chamfer": None if cd.size == 0 else {
            "min": float(cd.min()), "median": float(np.median(cd)), "mean": float(cd.mean()), "max": float(cd.max())},
        "retry_runs": {ids[i]: run_label(int(store.kernel_runs[i])) for i in np.flatnonzero(info.complete & (store.kernel_runs > 0))},
        "spec_sha256": info.spec_sha256, "pipeline_version": store.attrs.get("pipeline_version"),
        "splits": {name: int((info.split == code).sum()) for name, code in (("train", 0), ("val", 1), ("test", 2))},
    }


def print_description(d: dict, console: Console) -> None:
    # the path on a line of its own: a table title wraps at the table's width, a path must stay whole
    console.print(f"[bold]trajectory store[/bold] {d['path']}", soft_wrap=True, highlight=False)
    table = Table(show_header=False)
    table.add_column("field", style="bold")
    table.add_column("value", overflow="fold")
    cd = d["final_chamfer"]
    rows = [
        ("schema version / task", f"{d['schema_version']} / {d['task']}"),
        ("shapes (complete)", f"{d['shapes']} ({d['complete']} complete)"),
        ("splits", ", ".join(f"{k} {v}" for k, v in d["splits"].items())),
        ("frames K (t = 0..T step i)", f"{d['frames']} (T = {d['steps']}, i = {d['interval']})"),
        ("vertices V / template faces", f"{d['vertices']} / {d['template_faces']}"),
        ("target points M", str(d["target_points"])),
        ("frames chunks", str(tuple(d["frames_chunks"]))),
        ("bytes on disk", f"{d['bytes_on_disk'] / 2**20:.2f} MiB ({d['bytes_per_shape'] / 2**10:.0f} KiB per complete shape)"),
        ("compression ratio", f"{d['compression_ratio']:.2f}x"),
        ("coordinate precision", "lossless float32" if not d["quantum_bits"] else
         f"multiples of 2^-{d['quantum_bits']}, max error {d['coordinate_max_abs_error']:.2g}"),
        ("final chamfer (mean-reduced)", "-" if cd is None else
         f"min {cd['min']:.3g}  median {cd['median']:.3g}  mean {cd['mean']:.3g}  max {cd['max']:.3g}"),
        ("incomplete shapes", ", ".join(d["incomplete_ids"]) or "none"),
        ("kept a later try (retry_with, retry_seeds)", ", ".join(f"{k} ({v})" for k, v in d["retry_runs"].items()) or "none"),
        ("spec sha256", d["spec_sha256"][:16]),
        ("written by", str(d["pipeline_version"])),
    ]
    for k, v in rows:
        table.add_row(k, v)
    console.print(table)


def export_frames(path: str | Path, shape: str, out_dir: str | Path) -> list[Path]:
    """Every frame of one shape as PLY (point clouds) or OBJ with normals (meshes)."""
    from .geometry.surface import vertex_normals
    from .io.meshes import write_obj, write_ply_points

    store = TrajectoryStore(path, check_values=False)
    s = store.row(shape)
    if not store.info.complete[s]:
        raise ValueError(f"shape {shape!r} is not complete yet; finish it with `ddm-pipeline ddk SPEC --resume`")
    frames = store.frames(s)
    faces = store.template_faces
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for k, t in enumerate(store.info.frame_times):
        name = out_dir / f"{store.shape_ids[s]}_t{int(t):05d}"
        if faces.size:
            written.append(write_obj(name.with_suffix(".obj"), frames[k], faces, vertex_normals(frames[k], faces)))
        else:
            written.append(write_ply_points(name.with_suffix(".ply"), frames[k]))
    return written


def render_shape_strip(path: str | Path, shape: str, png: str | Path, panels: int = 6,
                       view: tuple[float, float] | None = None) -> Path:
    """A strip from the template (t = T) to the shape (t = 0), then the target points.

    view: (elevation, azimuth) in degrees (`data_specs.camera`); default by the store's task
    (faces: near-frontal, since they look toward +z; others: three-quarter).
    """
    from data_specs.camera import view_for_task

    from .render import DEFAULT_VIEW, render_strip

    store = TrajectoryStore(path, check_values=False)
    s = store.row(shape)
    frames = store.frames(s)
    targets = store.target_points(s)
    times = [int(t) for t in store.info.frame_times]
    faces = store.template_faces
    pick = np.unique(np.linspace(len(times) - 1, 0, min(panels, len(times))).round().astype(int))[::-1]
    items = [frames[k] for k in pick]
    titles = [f"t = {times[k]}" for k in pick]
    view = view or view_for_task(store.info.task, DEFAULT_VIEW)
    return render_strip(items, faces if faces.size else None, png, titles=titles, view=view, points=targets)
