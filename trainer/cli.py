"""`ddm-train`: the independent half. Streams trajectory stores, fits phi, samples, evaluates.

    ddm-train fit data_specs/specs/demo.toml --max-steps 600
    ddm-train sample runs/demo/train/checkpoint.pt --n 16
    ddm-train sample runs/mesh_demo/train/checkpoint.pt --n 4 --animate   # OBJ sequence + GIF per sample
    ddm-train evaluate runs/demo/train/samples/samples.npy runs/demo/trajectories.zarr
    ddm-train report data_specs/specs/eval_cpu.toml
"""

from __future__ import annotations

import sys

import json
from pathlib import Path
from typing import Annotated, Literal, Optional

import typer
from rich.console import Console

from data_specs.camera import parse_view
from data_specs.spec import (CONDITIONINGS, DATA_END_INPUTS, DEVICES, EMD_MODES, JSD_MODES, KERNELS, LATENT_CODES, LATENT_PATHWAYS,
                             LATENT_SCHEDULES, METRIC_NORMALIZATIONS, MODEL_SIZES, POINT_ENCODINGS, PRIORS,
                             STEP_SAMPLINGS, TARGETS)

app = typer.Typer(
    help="DDM trainer: fit the Point-Transformer regressor on DDK trajectory stores, sample shapes, "
         "and evaluate them with the PointFlow metrics. Never imports the pipeline: it reads the stores.",
    no_args_is_help=True, pretty_exceptions_show_locals=False, add_completion=False,
)
# Piped to a file or `tee` rich would cut every line at 80 columns; keep whole lines there.
console = Console() if sys.stdout.isatty() else Console(width=200)


# fit's override options default to None: the spec's value stands unless one is given
_FROM_SPEC = "the spec's [train] value"
_NORMALIZATION_HELP = ("Per cloud: shape_bbox (bbox centre to 0, longest side 2: paper Table 1), shape_unit (DPM3D's: "
                       "centroid to 0, divided by the std of all coordinates), shape_sphere (into the unit ball); "
                       "or global (one transform for both sets) or none.")
_JSD_HELP = ("JSD grid: dpm3d (PointFlow/DPM3D's, 28^3 inside radius 0.5: comparable with published tables) or "
             "cube (28^3 over [-1, 1]^3, every shape_bbox point inside; not comparable with published JSD).")


def _fail(message: str) -> None:
    from rich.markup import escape

    console.print(f"[bold red]error:[/] {escape(message)}", soft_wrap=True)
    raise typer.Exit(code=2)


def _guard(fn, *args, **kwargs):
    """Run a command's work, turning the project's expected errors into a one-line message and exit 2."""
    from data_specs import SpecError, StoreError
    from data_specs.errors import run_reporting

    from .checkpoint import CheckpointError

    expected = (SpecError, StoreError, CheckpointError, ValueError, FileNotFoundError, FloatingPointError)
    return run_reporting(fn, expected, _fail, *args, **kwargs)


@app.command()
def fit(
    spec: Annotated[Path, typer.Argument(help="Experiment spec (TOML); its \\[train] section gives the defaults.", show_default=False)],
    store: Annotated[Optional[list[Path]], typer.Option("--store", help="Trajectory store(s) to train on (repeatable); default: \\[train].stores or the spec's own store.")] = None,
    output: Annotated[Optional[Path], typer.Option("--output", help="Folder for checkpoint.pt, metrics.jsonl, loss.png (default: \\[train].output or OUTPUT/train).")] = None,
    kernel: Annotated[Optional[Literal[KERNELS]], typer.Option("--kernel", help="ddk (the paper) or gdk (Gaussian DDPM baseline, same network).", show_default=_FROM_SPEC)] = None,
    model_size: Annotated[Optional[Literal[MODEL_SIZES]], typer.Option("--model-size", help="tiny (CPU minutes), small, or paper (PointNet++ widths).", show_default=_FROM_SPEC)] = None,
    conditioning: Annotated[Optional[Literal[CONDITIONINGS]], typer.Option("--conditioning", help="none (Alg. 3 as written) or latent (PointNet encoder + prior).", show_default=_FROM_SPEC)] = None,
    prior: Annotated[Optional[Literal[PRIORS]], typer.Option("--prior", help="Latent prior: normal or flow.", show_default=_FROM_SPEC)] = None,
    latent_dim: Annotated[Optional[int], typer.Option("--latent-dim", min=1, help="Size of the shape latent z (latent mode).", show_default=_FROM_SPEC)] = None,
    kl_weight: Annotated[Optional[float], typer.Option("--kl-weight", min=0.0, help="Weight of KL(q(z|x) || prior) in the loss (latent mode).", show_default=_FROM_SPEC)] = None,
    step_sampling: Annotated[Optional[Literal[STEP_SAMPLINGS]], typer.Option("--step-sampling", help="DDK only: uniform (the paper: every pair once per epoch), motion (steps visited in proportion to their motion, loss reweighted so the objective is unchanged) or template (the pair out of the template as often as all others together, weights 1; for --target data_end) or template_only (that pair alone: for one-step sampling).", show_default=_FROM_SPEC)] = None,
    target: Annotated[Optional[Literal[TARGETS]], typer.Option("--target", help="DDK only: what phi regresses. step (the paper: x_{t-1}) or data_end (the trajectory's frame 0; a sampling step covers the DDK's share of the remaining way).", show_default=_FROM_SPEC)] = None,
    chamfer_weight: Annotated[Optional[float], typer.Option("--chamfer-weight", min=0.0, help="DDK only: weight of a set term, the chamfer distance of phi's prediction to its target frame, beside the per-point error (0 = the paper's per-point loss alone).", show_default=_FROM_SPEC)] = None,
    inputs: Annotated[Optional[Literal[DATA_END_INPUTS]], typer.Option("--inputs", help="--target data_end only: what phi sees at frame k. frames (the stored DDK frames) or sampler (the state the reverse steps reach there when every prediction is the data end: x_0 + (r_k / r_K)(template - x_0), so training and sampling see the same states).", show_default=_FROM_SPEC)] = None,
    latent_pathway: Annotated[Optional[Literal[LATENT_PATHWAYS]], typer.Option("--latent-pathway", help="How z reaches the points (latent mode): film (FiLM with the time embedding), concat (also concatenated to every point's input and head) or basis (FiLM plus a linear shape basis over the template's vertices, initialised from the principal displacements of the training data ends; DDK with target data_end only).", show_default=_FROM_SPEC)] = None,
    latent_codes: Annotated[Optional[Literal[LATENT_CODES]], typer.Option("--latent-codes", help="Where a training shape's z comes from (latent mode): encoder (a PointNet of its target points) or projection (its DDK data end's standardised coefficients on the basis's principal directions, with a learned width; needs --latent-pathway basis; reconstructions then take data ends in the template's vertex order).", show_default=_FROM_SPEC)] = None,
    point_encoding: Annotated[Optional[Literal[POINT_ENCODINGS]], typer.Option("--point-encoding", help="What phi's input stem sees of a point: xyz (its coordinates, the paper) or fourier (plus sin/cos of them at 6 octave frequencies: sharper per-point offsets).", show_default=_FROM_SPEC)] = None,
    latent_schedule: Annotated[Optional[Literal[LATENT_SCHEDULES]], typer.Option("--latent-schedule", help="joint (prior trained with the model) or staged (KL to N(0, I) while training, then the flow prior fitted to the posterior; needs --prior flow).", show_default=_FROM_SPEC)] = None,
    prior_steps: Annotated[Optional[int], typer.Option("--prior-steps", min=0, help="Staged schedule: optimizer steps of the prior fit.", show_default=_FROM_SPEC)] = None,
    prior_layers: Annotated[Optional[int], typer.Option("--prior-layers", min=1, help="Flow prior: coupling layers (DPM3D uses 14).", show_default=_FROM_SPEC)] = None,
    prior_hidden: Annotated[Optional[int], typer.Option("--prior-hidden", min=1, help="Flow prior: width of each coupling's MLP.", show_default=_FROM_SPEC)] = None,
    ema_decay: Annotated[Optional[float], typer.Option("--ema-decay", min=0.0, max=0.999999, help="Decay of the weights' moving average used for sampling (0 = off).", show_default=_FROM_SPEC)] = None,
    grad_clip: Annotated[Optional[float], typer.Option("--grad-clip", min=0.0, help="Clip the gradient norm to this (0 = off).", show_default=_FROM_SPEC)] = None,
    warmup_steps: Annotated[Optional[int], typer.Option("--warmup-steps", min=0, help="Linear learning-rate warm-up steps before the cosine decay (0 = none).", show_default=_FROM_SPEC)] = None,
    max_steps: Annotated[Optional[int], typer.Option("--max-steps", min=1, help="Optimizer steps (paper: 100k).", show_default=_FROM_SPEC)] = None,
    batch_size: Annotated[Optional[int], typer.Option("--batch-size", min=1, help="Pairs per step (paper: 32).", show_default=_FROM_SPEC)] = None,
    lr: Annotated[Optional[float], typer.Option("--lr", help="AdamW learning rate (paper: 2e-4).", show_default=_FROM_SPEC)] = None,
    weight_decay: Annotated[Optional[float], typer.Option("--weight-decay", min=0.0, help="AdamW weight decay (paper: 1e-6).", show_default=_FROM_SPEC)] = None,
    beta: Annotated[Optional[float], typer.Option("--beta", help="Variance of the training noise added to x_t (paper: 0.05 pcl/mesh, 0.01 face).", show_default=_FROM_SPEC)] = None,
    checkpoint_every: Annotated[Optional[int], typer.Option("--checkpoint-every", min=1, help="Write checkpoint.pt every N steps.", show_default=_FROM_SPEC)] = None,
    log_every: Annotated[Optional[int], typer.Option("--log-every", min=1, help="Append a metrics.jsonl record every N steps.", show_default=_FROM_SPEC)] = None,
    shuffle_buffer: Annotated[Optional[int], typer.Option("--shuffle-buffer", min=1, help="Pairs held by the streaming shuffle (memory bound).", show_default=_FROM_SPEC)] = None,
    workers: Annotated[Optional[int], typer.Option("--workers", min=0, help="DataLoader worker processes (0 = read in the main process).", show_default=_FROM_SPEC)] = None,
    seed: Annotated[Optional[int], typer.Option("--seed", help="Seed of weights, data order and noise.", show_default=_FROM_SPEC)] = None,
    device: Annotated[Literal[DEVICES], typer.Option("--device", help="auto, cpu or cuda.")] = "auto",
    resume: Annotated[bool, typer.Option("--resume/--no-resume", help="Continue from OUTPUT/checkpoint.pt if present.")] = False,
    allow_incomplete: Annotated[bool, typer.Option("--allow-incomplete", help="Train on a store whose DDK has not finished (its complete shapes only); without it fit refuses such a store.")] = False,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace the run in OUTPUT (checkpoint.pt, metrics.jsonl). Without it or --resume, fit refuses to touch a folder that holds a run.")] = False,
    threads: Annotated[int, typer.Option("--threads", min=1, help="CPU threads for torch (1 is usually fastest on a small, shared CPU).")] = 1,
    stop_at: Annotated[int, typer.Option("--stop-at", min=0, help="Stop after this many steps (checkpointed; --resume continues). The schedule still spans --max-steps.")] = 0,
    gdk_steps: Annotated[Optional[int], typer.Option("--gdk-steps", min=1, help="--kernel gdk only: DDPM steps, trained and sampled (DPM3D: 100).", show_default=_FROM_SPEC)] = None,
):
    """Fit the regressor phi(x_t + eps, t) -> x_{t-1} on the equispaced DDK frames (paper Alg. 2)."""
    given = dict(locals())  # the options, by the names of the FitOptions fields they override
    import dataclasses

    from data_specs import load_spec

    from .train import FitOptions, fit as run_fit

    s = _guard(load_spec, spec)
    fields = {f.name for f in dataclasses.fields(FitOptions)} - {"stores", "output", "sample_steps"}
    overrides = {name: value for name, value in given.items() if name in fields}
    opts = _guard(FitOptions.from_section, s.train, store or s.train_stores, output or s.train_output,
                  sample_steps=s.sample.steps, **overrides)
    _guard(run_fit, opts, console)


@app.command()
def sample(
    checkpoint: Annotated[Path, typer.Argument(help="checkpoint.pt written by `ddm-train fit`.", show_default=False)],
    n: Annotated[int, typer.Option("--n", min=1, help="Number of shapes.")] = 16,
    steps: Annotated[Optional[int], typer.Option("--steps", min=0, help="Reverse steps: 0 = every trained frame (10 pcl, 40 mesh); fewer = an evenly spaced subsequence. Default: the \\[sample].steps of the spec the checkpoint was trained from.", show_default=False)] = None,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the noise and latent draws.")] = 0,
    trajectory: Annotated[bool, typer.Option("--trajectory", help="Also keep every step (trajectory.npy).")] = False,
    output: Annotated[Optional[Path], typer.Option("--output", help="Output folder (default: next to the checkpoint, samples/).")] = None,
    condition: Annotated[Optional[Path], typer.Option("--condition", help=".npy shapes to reconstruct through the encoder (latent models): (n, M, 3) target points, or for --latent-codes projection models (n, V, 3) DDK data ends in the template's vertex order.")] = None,
    beta: Annotated[float, typer.Option("--beta", help="Sampling noise variance (-1 = the training beta).")] = -1.0,
    device: Annotated[Literal[DEVICES], typer.Option("--device", help="auto, cpu or cuda.")] = "auto",
    threads: Annotated[int, typer.Option("--threads", min=1, help="CPU threads for torch.")] = 1,
    weights: Annotated[str, typer.Option("--weights", help="ema (the moving average of the weights, when the checkpoint holds one) or last (the last optimizer step's).")] = "ema",
    animate: Annotated[bool, typer.Option("--animate", help="Also write animation/sample_XXXX/: frame_XXXX.obj per step (meshes) and animation.gif coloured by per-step displacement, plus animation.mp4 when imageio-ffmpeg is installed (implies --trajectory).")] = False,
    animate_n: Annotated[int, typer.Option("--animate-n", min=1, help="With --animate: animate the first N samples.")] = 4,
    animate_frames: Annotated[int, typer.Option("--animate-frames", min=0, help="With --animate: at most this many GIF frames, evenly spaced (0 = every step; the OBJ sequence always has every step).")] = 0,
    view: Annotated[Optional[str], typer.Option("--view", help="With --animate: camera 'ELEVATION,AZIMUTH' in degrees (azimuth 0 looks from +z); default by task (faces: 5,20; else 20,30).")] = None,
):
    """Generate shapes from the template (paper Alg. 3): samples.npy, PLY/OBJ files and a PNG grid; --animate adds animations."""
    import numpy as np

    from .sample import sample as run_sample, write_samples
    from .train import resolve_device

    import torch

    camera = _guard(parse_view, view) if view else None
    trajectory = trajectory or animate
    dev = _guard(resolve_device, device)
    if dev.type == "cpu":
        torch.set_num_threads(threads)
    cond = np.load(condition) if condition else None
    if cond is not None:
        n = len(cond)
        from .ceilings import encodes_data_ends
        from .checkpoint import load_checkpoint

        if encodes_data_ends(_guard(load_checkpoint, checkpoint)["model_config"]):
            # its encoder projects vertices in template order: unordered points give codes of nothing
            console.print(f"sample: {checkpoint} encodes DDK data ends (latent_codes 'projection'): the rows of "
                          f"{condition} are read as data ends in the template's vertex order, not as point clouds")
    if weights not in ("ema", "last"):
        _fail(f"--weights must be ema or last, got {weights!r}")
    result = _guard(run_sample, checkpoint, n=n, steps=steps, seed=seed, trajectory=trajectory, device=dev,
                    condition=cond, beta=beta, weights=weights)
    out = output or checkpoint.parent / "samples"
    files = write_samples(result, out)
    console.print(f"sample: {n} shapes x {result.samples.shape[1]} vertices in {result.seconds:.2f} s "
                  f"({n / max(result.seconds, 1e-9):.1f} shapes/s, {len(result.times) - 1} steps) -> "
                  f"{files['samples']}, {files['shapes']}/, {files['grid']}")
    if animate:
        _animate(result, out, min(animate_n, n), animate_frames, camera)


def _animate(result, out: Path, count: int, max_frames: int, view) -> None:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from .sample import write_animations

    with Progress(TextColumn("[bold]animate"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  console=console) as progress:
        task = progress.add_task("animate", total=count)
        folders = write_animations(result, out, count, max_frames, view, progress=lambda: progress.advance(task))
    what = "frame_XXXX.obj + animation.gif" if result.faces.size else "animation.gif"
    from .animation import shown_frames

    gif_frames = len(shown_frames(len(result.times), max_frames))
    console.print(f"animate: {len(folders)} sample(s), {len(result.times)} steps each, {gif_frames} in the GIF "
                  f"({what}) -> {out / 'animation'}/")


@app.command()
def evaluate(
    samples: Annotated[Path, typer.Argument(help="Generated shapes: .npy (S, N, 3) or a folder of point files.", show_default=False)],
    reference: Annotated[Path, typer.Argument(help="Reference shapes: .npy, a folder, or a trajectory store (its target points).", show_default=False)],
    split: Annotated[str, typer.Option("--split", help="With a store as REFERENCE: train, val, test or all.")] = "test",
    normalization: Annotated[Literal[METRIC_NORMALIZATIONS], typer.Option("--normalization", help=_NORMALIZATION_HELP)] = "shape_bbox",
    emd: Annotated[Literal[EMD_MODES], typer.Option("--emd", help="approx (certified auction, relative error <= 1%, the bound recorded), exact (assignment, 30-90x slower at 2048 points) or none.")] = "approx",
    jsd_mode: Annotated[Literal[JSD_MODES], typer.Option("--jsd-mode", help=_JSD_HELP)] = "dpm3d",
    emd_points: Annotated[int, typer.Option("--emd-points", min=0, help="EMD on a seeded random subsample of N points per cloud (0 = all points; CD and JSD always use all). `python -m bench metrics` gives the error and time per N.")] = 0,
    emd_seed: Annotated[int, typer.Option("--emd-seed", help="Seed of the --emd-points subsample.")] = 0,
    output: Annotated[Optional[Path], typer.Option("--output", help="Write the JSON result here.")] = None,
    threads: Annotated[int, typer.Option("--threads", min=1, help="CPU threads for the Chamfer KD-tree queries, the JSD and the EMD auction (one pair per thread); 2 on a 2-core machine.")] = 1,
):
    """PointFlow-protocol metrics: MMD, COV, 1-NNA (CD and EMD) and JSD."""
    import torch

    from .evaluate import load_clouds, run_evaluation

    torch.set_num_threads(threads)
    S = _guard(load_clouds, samples)
    R = _guard(load_clouds, reference, split=split)
    result = _guard(run_evaluation, S, R, normalization=normalization, emd=emd, jsd_mode=jsd_mode, console=console,
                    emd_points=emd_points, emd_seed=emd_seed, workers=threads)
    if output:
        output.parent.mkdir(parents=True, exist_ok=True)
        output.write_text(json.dumps(result, indent=2))
        console.print(f"evaluate: wrote {output}")


@app.command()
def report(
    spec: Annotated[Path, typer.Argument(help="Experiment spec (TOML) whose trajectory store exists (`make precompute SPEC=...`); its \\[train] section is the shared budget.", show_default=False)],
    output: Annotated[Path, typer.Option("--output", help="Report folder: metrics.json, report.md, samples_ddk.png, samples_gdk.png, reference.png, loss.png, and the two models under ddk/ and gdk/.")] = Path("report"),
    split: Annotated[str, typer.Option("--split", help="Reference shapes: the store's train, val or test split; as many shapes are sampled.")] = "test",
    model_size: Annotated[Optional[Literal[MODEL_SIZES]], typer.Option("--model-size", help="Override \\[train].model_size for both kernels: tiny, small or paper.")] = None,
    max_steps: Annotated[Optional[int], typer.Option("--max-steps", min=1, help="Override \\[train].max_steps for both kernels (paper: 100000).")] = None,
    batch_size: Annotated[Optional[int], typer.Option("--batch-size", min=1, help="Override \\[train].batch_size for both kernels (paper: 32).")] = None,
    lr: Annotated[Optional[float], typer.Option("--lr", help="Override \\[train].lr for both kernels.")] = None,
    seed: Annotated[Optional[int], typer.Option("--seed", help="Override \\[train].seed (weights, data order, noise) for both kernels.")] = None,
    checkpoint_every: Annotated[Optional[int], typer.Option("--checkpoint-every", min=1, help="Override \\[train].checkpoint_every: how much a killed run can lose.")] = None,
    log_every: Annotated[Optional[int], typer.Option("--log-every", min=1, help="Override \\[train].log_every (points of the loss curves).")] = None,
    gdk_steps: Annotated[int, typer.Option("--gdk-steps", min=1, help="DDPM steps of the GDK baseline (DPM3D: 100), trained and sampled.")] = 100,
    sample_steps: Annotated[Optional[int], typer.Option("--sample-steps", min=0, help="DDK reverse steps (default \\[sample].steps; 0 = every trained frame).")] = None,
    sample_seed: Annotated[Optional[int], typer.Option("--sample-seed", help="Seed of the sampling noise and latent draws (default \\[sample].seed).")] = None,
    normalization: Annotated[Literal[METRIC_NORMALIZATIONS], typer.Option("--normalization", help="Before the metrics. " + _NORMALIZATION_HELP)] = "shape_bbox",
    emd: Annotated[Literal[EMD_MODES], typer.Option("--emd", help="approx (certified auction, relative error <= 1%), exact (assignment, 30-90x slower at 2048 points) or none.")] = "approx",
    emd_points: Annotated[int, typer.Option("--emd-points", min=0, help="EMD on a seeded random subsample of N points per cloud (0 = all points).")] = 0,
    jsd_mode: Annotated[Literal[JSD_MODES], typer.Option("--jsd-mode", help=_JSD_HELP)] = "dpm3d",
    device: Annotated[Literal[DEVICES], typer.Option("--device", help="auto, cpu or cuda (training and sampling; metrics run on the CPU).")] = "auto",
    threads: Annotated[int, typer.Option("--threads", min=1, help="CPU threads for torch, the metrics' KD-tree queries and the EMD auction (one pair per thread).")] = 1,
    jobs: Annotated[int, typer.Option("--jobs", min=1, max=2, help="2: train the DDK and GDK models at once, one process each (two cores), then sample and compare as usual.")] = 1,
    train_only: Annotated[Optional[Literal[KERNELS]], typer.Option("--train-only", help="Train only this kernel (ddk or gdk) and stop; what --jobs 2 runs in each process.")] = None,
):
    """DDK vs the GDK baseline at one budget: train both, sample as many shapes as the reference split, compare.

    Rerunning reuses what is done (checkpoints via fit --resume, samples, metrics), so a killed
    report continues instead of retraining.
    """
    from .report import ReportOptions, budget_overrides, run_report

    overrides = _guard(budget_overrides, model_size=model_size, max_steps=max_steps, batch_size=batch_size, lr=lr,
                       seed=seed, checkpoint_every=checkpoint_every, log_every=log_every)
    opts = ReportOptions(output=output, split=split, train_overrides=overrides, gdk_steps=gdk_steps,
                         sample_steps=sample_steps, sample_seed=sample_seed, normalization=normalization, emd=emd,
                         emd_points=emd_points, jsd_mode=jsd_mode, device=device, threads=threads,
                         train_only=train_only)
    if jobs > 1 and train_only is None:
        import sys

        from .report import train_kernels_in_parallel

        # the children need only what training depends on
        command = [sys.executable, "-m", "trainer", "report", str(spec), "--output", str(output), "--gdk-steps",
                   str(gdk_steps), "--device", device, "--threads", str(threads)]
        for name, value in overrides.items():
            command += [f"--{name.replace('_', '-')}", str(value)]
        _guard(train_kernels_in_parallel, command, output, console)
    _guard(run_report, spec, opts, console)


@app.command()
def score(
    checkpoint: Annotated[Path, typer.Argument(help="checkpoint.pt written by `ddm-train fit`.", show_default=False)],
    store: Annotated[list[Path], typer.Argument(help="Trajectory store(s) to score on.", show_default=False)],
    split: Annotated[str, typer.Option("--split", help="Pairs of this split for the step error: train, val, test or all.")] = "val",
    limit: Annotated[int, typer.Option("--limit", min=1, help="At most this many pairs.")] = 512,
    samples: Annotated[int, typer.Option("--samples", min=0, help="Also draw this many shapes and judge them on the val + test shapes of the first store: coverage, fidelity, diversity, extent-ratio spread (see trainer/heldout.py). 0 = skip.")] = 0,
    replayed: Annotated[int, typer.Option("--replayed", min=1, help="With --samples: training shapes replayed as samples, the fidelity yardstick.")] = 32,
    seed: Annotated[int, typer.Option("--seed", help="With --samples: seed of the samples.")] = 1,
    steps: Annotated[Optional[int], typer.Option("--steps", min=0, help="With --samples: reverse steps (0 = every trained frame). Default: the checkpoint's, the \\[sample].steps of its spec.", show_default=False)] = None,
    output: Annotated[Optional[Path], typer.Option("--output", help="With --samples or --ceilings: also write the figures to this JSON file.")] = None,
    ceilings: Annotated[Optional[str], typer.Option("--ceilings", help="Also the PointFlow CD metrics (MMD, COV, 1-NNA) against this split (val or test) of the first store, for samples, reconstructions of those shapes through the encoder (a perfect prior), the DDK data ends of as many replayed training shapes (a perfect imitator) and the replayed shapes themselves: where the generator loses (trainer/ceilings.py).", show_default=False)] = None,
    ceiling_rows: Annotated[Optional[str], typer.Option("--ceiling-rows", help="With --ceilings: which rows, comma-separated, of samples, reconstructions, ddk_data_ends, replayed (the last two do not depend on the checkpoint: drop them to compare models faster). Default: all four.", show_default=False)] = None,
    threads: Annotated[int, typer.Option("--threads", min=1, help="CPU threads for torch and the metrics' KD-tree queries.")] = 1,
):
    """How good is a checkpoint?  The error of one reverse step against the identity step
    (x_{t-1} = x_t, noise-free), and with --samples the held-out figures of generated shapes.

    The figures: coverage (held-out shapes' chamfer to their nearest sample over their chamfer to
    the template; the template scores 1), fidelity (samples' chamfer to their nearest held-out
    shape over the same for replayed training shapes; real shapes score about 1), diversity (mean
    pairwise chamfer of the samples over that of the held-out shapes; copies score 0), and whether
    the samples' min/max axis-extent ratios span the held-out interquartile range.
    """
    import torch

    from .sample import load_network
    from .schedules import rule_from_checkpoint
    from .train import evaluate_pairs

    torch.set_num_threads(threads)
    net, ckpt = _guard(load_network, checkpoint, torch.device("cpu"))
    rule = _guard(rule_from_checkpoint, ckpt)
    if rule.deforms_template:
        r = _guard(evaluate_pairs, net, store, rule, split=None if split == "all" else split, limit=limit)
        console.print(f"score on {r['pairs']} {split} pairs: model {r['model']:.4g}, identity {r['identity']:.4g}, "
                      f"ratio {r['model'] / r['identity']:.3f}")
    if samples:
        from .evaluate import generation_figures
        from .heldout import HeldOutFigures

        d = _guard(generation_figures, checkpoint, store[0], n=samples, n_replayed=replayed, seed=seed, steps=steps)
        fields = {k: v for k, v in d.items() if k in HeldOutFigures.__dataclass_fields__}
        console.print("held-out: " + HeldOutFigures(**fields).summary(), soft_wrap=True)
        if "reconstruction" in d:
            console.print(f"held-out reconstructions through the encoder: {d['reconstruction']:.3f}x the template's chamfer")
    else:
        d = {}
    if ceilings:
        from .ceilings import CEILING_ROWS, format_ceilings, generator_ceilings

        if ceilings not in ("val", "test"):
            _fail(f"--ceilings must be val or test, got {ceilings!r}")
        rows = CEILING_ROWS if ceiling_rows is None else tuple(r.strip() for r in ceiling_rows.split(",") if r.strip())
        c = _guard(generator_ceilings, checkpoint, store[0], split=ceilings, seed=seed, steps=steps, rows=rows,
                   workers=threads)
        console.print(format_ceilings(c), soft_wrap=True)
        d["ceilings"] = c
    if output and d:
        output.parent.mkdir(parents=True, exist_ok=True)
        output.write_text(json.dumps(d, indent=2))
        console.print(f"score: figures -> {output}")


def main() -> None:  # pragma: no cover
    app()
