"""`ddm-pipeline`: the offline half. normalize -> template -> ddk, each rerunnable alone.

    ddm-pipeline precompute data_specs/specs/demo.toml
    ddm-pipeline ddk SPEC --shard 0/2 &  ddm-pipeline ddk SPEC --shard 1/2
    ddm-pipeline inspect runs/demo/trajectories.zarr --shape 0 --render strip.png
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated, Literal, Optional

import typer
from rich.console import Console

from data_specs.spec import DEVICES

app = typer.Typer(
    help="DDM offline pipeline: normalize meshes/point clouds, build the template X(T), and write "
         "equispaced DDK trajectories into a chunked Zarr store that `ddm-train` reads.",
    no_args_is_help=True, pretty_exceptions_show_locals=False, add_completion=False,
)
# Piped to a file or `tee` rich would cut every line at 80 columns; keep whole lines there.
console = Console() if sys.stdout.isatty() else Console(width=200)

SpecArg = Annotated[Path, typer.Argument(help="Experiment spec (TOML), e.g. data_specs/specs/demo.toml.", show_default=False)]
ForceOpt = Annotated[bool, typer.Option("--force", help="Rebuild even if the output is up to date / discard an output written by another spec.")]
DeviceOpt = Annotated[Literal[DEVICES], typer.Option("--device", help="auto (CUDA if visible, else CPU), cpu or cuda.")]
WorkersOpt = Annotated[int, typer.Option("--workers", min=1, help="CPU threads for torch and KD-tree queries (1 is usually fastest here). The DDK's compiled CPU path (gradient solver) runs one thread per process whatever this says: use --jobs (precompute) or shards for more cores.")]


def _load(spec_path: Path):
    from data_specs import SpecError, load_spec

    try:
        return load_spec(spec_path)
    except SpecError as exc:
        _fail(str(exc))


def _fail(message: str) -> None:
    from rich.markup import escape

    # soft_wrap: keep the message one line per line (paths intact, greppable).
    console.print(f"[bold red]error:[/] {escape(message)}", soft_wrap=True)
    raise typer.Exit(code=2)


def _guard(fn, *args, **kwargs):
    """Run a stage, turning the project's expected errors into a one-line message and exit 2."""
    from data_specs import SpecError, StoreError
    from data_specs.errors import run_reporting

    from .io.meshes import InputError
    from .stages.interim import StageError

    return run_reporting(fn, (SpecError, StoreError, InputError, StageError, ValueError), _fail, *args, **kwargs)


@app.command()
def normalize(
    spec: SpecArg,
    strict: Annotated[bool, typer.Option("--strict", help="Fail on the first unusable input instead of skipping it.")] = False,
    force: ForceOpt = False,
):
    """Stage 1: load every source with pymeshlab, clean it, centre/scale it and sample points + normals."""
    from .stages.normalize import run_normalize

    _guard(run_normalize, _load(spec), strict=strict, force=force, console=console)


@app.command()
def template(spec: SpecArg, force: ForceOpt = False, device: DeviceOpt = "auto", workers: WorkersOpt = 1):
    """Stage 2: build X(T) (average shape, unit sphere, given mesh or Gaussian) and a PNG of it."""
    from .stages.deform import resolve_device
    from .stages.template import run_template

    s = _load(spec)
    _guard(lambda: run_template(s, force=force, console=console, device=str(resolve_device(device)), workers=workers))


@app.command()
def ddk(
    spec: SpecArg,
    shard: Annotated[str, typer.Option("--shard", help="I/N: compute only shard I of N (disjoint shapes, same store; run N processes in parallel). auto: from torchrun (RANK/WORLD_SIZE) or a Slurm array (SLURM_ARRAY_TASK_ID/COUNT), else 0/1.")] = "auto",
    resume: Annotated[bool, typer.Option("--resume/--no-resume", help="Skip shapes already complete (default) or recompute them.")] = True,
    limit: Annotated[int, typer.Option("--limit", min=0, help="Compute at most this many shapes (0 = all).")] = 0,
    redo: Annotated[Optional[list[str]], typer.Option("--redo", help="Recompute this shape (id or index) although it is complete, e.g. one that `inspect --verify` found damaged; repeatable. The other shapes are kept.")] = None,
    device: DeviceOpt = "auto",
    workers: WorkersOpt = 1,
    force: ForceOpt = False,
):
    """Stage 3: deform the template toward every shape and store every `interval`-th frame."""
    from .stages.deform import Shard, run_ddk

    s = _load(spec)
    if shard == "auto":
        part, source = _guard(Shard.from_environment)
        if part.count > 1:
            console.print(f"ddk: shard {part.index}/{part.count} from {source}")
    else:
        part = _guard(Shard.parse, shard)
    _guard(lambda: run_ddk(s, part, resume=resume, limit=limit, device=device, workers=workers,
                           force=force, console=console, redo=tuple(redo or ())))


@app.command()
def precompute(spec: SpecArg, device: DeviceOpt = "auto", workers: WorkersOpt = 1, force: ForceOpt = False,
               jobs: Annotated[int, typer.Option("--jobs", min=1, help="Run the DDK as this many processes (one shard each, one store); 2 on a 2-core machine.")] = 1):
    """All three stages in order (each skips work that is already up to date)."""
    from .inspect_store import describe, print_description, render_shape_strip
    from .stages.deform import resolve_device, run_ddk_jobs
    from .stages.normalize import run_normalize
    from .stages.template import run_template

    s = _load(spec)
    _guard(run_normalize, s, force=force, console=console)
    _guard(lambda: run_template(s, force=force, console=console, device=str(resolve_device(device)), workers=workers))
    _guard(lambda: run_ddk_jobs(s, jobs, device=device, workers=workers, force=force, console=console))
    print_description(describe(s.trajectory_store), console)
    strip = _guard(render_shape_strip, s.trajectory_store, "0", s.output_dir / "ddk_strip.png")
    console.print(f"precompute done: store {s.trajectory_store}, pictures {s.output_dir / 'template.png'}, {strip}")


@app.command()
def inspect(
    store: Annotated[Path, typer.Argument(help="A trajectory store (trajectories.zarr).", show_default=False)],
    as_json: Annotated[bool, typer.Option("--json", help="Print the summary as JSON.")] = False,
    shape: Annotated[str, typer.Option("--shape", help="Shape id (or index) for --export/--render.")] = "",
    export: Annotated[Path | None, typer.Option("--export", help="Write every frame of --shape as PLY/OBJ into this folder.")] = None,
    render: Annotated[Path | None, typer.Option("--render", help="Draw a template-to-shape strip of --shape, then its target points, into this PNG.")] = None,
    view: Annotated[str | None, typer.Option("--view", help="With --render: camera 'ELEVATION,AZIMUTH' in degrees (azimuth 0 looks from +z, +y up). Default by task: faces 5,20 (frontal); others 20,120.", show_default=False)] = None,
    verify: Annotated[bool, typer.Option("--verify", help="Read every complete shape in full (chunk checksums, missing chunks); exit 1 naming each damaged shape and the fix.")] = False,
):
    """Summarise a trajectory store (shapes, frames, chunking, size, chamfer); export or render one shape."""
    from data_specs import verify_store

    from .inspect_store import describe, export_frames, print_description, render_shape_strip

    d = _guard(describe, store)
    if as_json:
        sys.stdout.write(json.dumps(d, indent=2) + "\n")
    else:
        print_description(d, console)
    if (export or render) and not shape:
        shape = "0"
    if export:
        files = _guard(export_frames, store, shape, export)
        console.print(f"exported {len(files)} frames of shape {shape} to {export}")
    if render:
        from data_specs.camera import parse_view

        camera = _guard(parse_view, view) if view else None
        console.print(f"rendered {_guard(render_shape_strip, store, shape, render, view=camera)}")
    if verify:
        problems = _guard(verify_store, store)
        for p in problems:
            console.print(f"[red]damaged[/red] {p}", soft_wrap=True)
        if problems:
            raise typer.Exit(1)
        console.print(f"verify: all {d.get('complete', '')} complete shapes read back whole (checksums and values)")


@app.command()
def quality(
    spec: SpecArg,
    as_json: Annotated[bool, typer.Option("--json", help="Print the per-shape reports as JSON.")] = False,
    samples: Annotated[Optional[Path], typer.Option("--samples", help="Assess sampled meshes instead: the samples.npy (n, V, 3) of `ddm-train sample`, on the store's template faces; chamfer/normals against each sample's nearest target.")] = None,
    render: Annotated[Optional[Path], typer.Option("--render", help="Also draw every shape's final frame next to its target mesh (from the front and from behind, titled with its inverted share and chamfer over the floor) into this PNG. Not with --samples.")] = None,
):
    """Mesh quality of the DDK final frames (or of sampled meshes): manifoldness, Euler, flips,
    inverted faces, membranes (area off the target), self-intersections, triangle shape,
    chamfer/normal fit, and where the targets share the topology the per-vertex error, split
    across and along the surface."""
    from .quality_report import print_quality, render_store_quality, samples_quality, store_quality

    if samples is not None and render is not None:
        console.print("[red]quality: --render draws the store's final frames; leave it out with --samples[/red]")
        raise typer.Exit(2)
    if samples is not None:
        rows = _guard(samples_quality, _load(spec), samples)
        title = f"mesh quality of {samples}"
    else:
        # with --json, stdout carries the JSON alone: notices go to stderr
        rows = _guard(store_quality, _load(spec), Console(stderr=True, width=200) if as_json else console)
        title = "mesh quality of the DDK final frames (t = 0)"
    if as_json:
        sys.stdout.write(json.dumps(rows, indent=2) + "\n")
    else:
        print_quality(rows, console, title)
    if render is not None:
        out = _guard(render_store_quality, _load(spec), rows, render)
        (Console(stderr=True) if as_json else console).print(f"quality: final frames drawn -> {out}", soft_wrap=True)


def main() -> None:  # pragma: no cover
    app()
