"""`ddm-train`: the independent half. Streams trajectory stores, fits phi, samples, evaluates.

    ddm-train fit data_specs/specs/demo.toml --max-steps 600
    ddm-train sample runs/demo/train/checkpoint.pt --n 16
    ddm-train evaluate runs/demo/train/samples/samples.npy runs/demo/trajectories.zarr
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.console import Console

app = typer.Typer(
    help="DDM trainer: fit the Point-Transformer regressor on DDK trajectory stores, sample shapes, "
         "and evaluate them with the PointFlow metrics. Never imports the pipeline: it reads the stores.",
    no_args_is_help=True, pretty_exceptions_show_locals=False, add_completion=False,
)
console = Console()


def _fail(message: str) -> None:
    from rich.markup import escape

    console.print(f"[bold red]error:[/] {escape(message)}", soft_wrap=True)
    raise typer.Exit(code=2)


def _guard(fn, *args, **kwargs):
    from data_specs import SpecError, StoreError

    from .checkpoint import CheckpointError

    try:
        return fn(*args, **kwargs)
    except (SpecError, StoreError, CheckpointError, ValueError, FileNotFoundError) as exc:
        _fail(str(exc))


@app.command()
def fit(
    spec: Annotated[Path, typer.Argument(help="Experiment spec (TOML); its [train] section gives the defaults.", show_default=False)],
    store: Annotated[Optional[list[Path]], typer.Option("--store", help="Trajectory store(s) to train on (repeatable); default: [train].stores or the spec's own store.")] = None,
    output: Annotated[Optional[Path], typer.Option("--output", help="Folder for checkpoint.pt, metrics.jsonl, loss.png (default: [train].output or OUTPUT/train).")] = None,
    kernel: Annotated[Optional[str], typer.Option("--kernel", help="ddk (the paper) or gdk (Gaussian DDPM baseline, same network).")] = None,
    model_size: Annotated[Optional[str], typer.Option("--model-size", help="tiny (CPU minutes), small, or paper (PointNet++ widths).")] = None,
    conditioning: Annotated[Optional[str], typer.Option("--conditioning", help="none (Alg. 3 as written) or latent (PointNet encoder + prior).")] = None,
    prior: Annotated[Optional[str], typer.Option("--prior", help="Latent prior: normal or flow.")] = None,
    max_steps: Annotated[Optional[int], typer.Option("--max-steps", min=1, help="Optimizer steps (paper: 100k).")] = None,
    batch_size: Annotated[Optional[int], typer.Option("--batch-size", min=1, help="Pairs per step (paper: 32).")] = None,
    lr: Annotated[Optional[float], typer.Option("--lr", help="AdamW learning rate (paper: 2e-4).")] = None,
    beta: Annotated[Optional[float], typer.Option("--beta", help="Variance of the training noise added to x_t (paper: 0.05 pcl/mesh, 0.01 face).")] = None,
    checkpoint_every: Annotated[Optional[int], typer.Option("--checkpoint-every", min=1, help="Write checkpoint.pt every N steps.")] = None,
    workers: Annotated[Optional[int], typer.Option("--workers", min=0, help="DataLoader worker processes (0 = read in the main process).")] = None,
    seed: Annotated[Optional[int], typer.Option("--seed", help="Seed of weights, data order and noise.")] = None,
    device: Annotated[str, typer.Option("--device", help="auto, cpu or cuda.")] = "auto",
    resume: Annotated[bool, typer.Option("--resume/--no-resume", help="Continue from OUTPUT/checkpoint.pt if present.")] = False,
    threads: Annotated[int, typer.Option("--threads", min=1, help="CPU threads for torch (1 is usually fastest on a small, shared CPU).")] = 1,
    stop_at: Annotated[int, typer.Option("--stop-at", min=0, help="Stop after this many steps (checkpointed; --resume continues). The schedule still spans --max-steps.")] = 0,
):
    """Fit the regressor phi(x_t + eps, t) -> x_{t-1} on the equispaced DDK frames (paper Alg. 2)."""
    from data_specs import load_spec

    from .train import FitOptions, fit as run_fit

    s = _guard(load_spec, spec)
    stores = store or s.train_stores
    opts = _guard(FitOptions.from_section, s.train, stores, output or s.train_output, kernel=kernel, model_size=model_size,
                  conditioning=conditioning, prior=prior, max_steps=max_steps, batch_size=batch_size, lr=lr, beta=beta,
                  checkpoint_every=checkpoint_every, workers=workers, seed=seed, device=device, resume=resume,
                  stop_at=stop_at, threads=threads)
    _guard(run_fit, opts, console)


@app.command()
def sample(
    checkpoint: Annotated[Path, typer.Argument(help="checkpoint.pt written by `ddm-train fit`.", show_default=False)],
    n: Annotated[int, typer.Option("--n", min=1, help="Number of shapes.")] = 16,
    steps: Annotated[int, typer.Option("--steps", min=0, help="Reverse steps: 0 = every trained frame (10 pcl, 40 mesh); fewer = an evenly spaced subsequence.")] = 0,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the noise and latent draws.")] = 0,
    trajectory: Annotated[bool, typer.Option("--trajectory", help="Also keep every step (trajectory.npy).")] = False,
    output: Annotated[Optional[Path], typer.Option("--output", help="Output folder (default: next to the checkpoint, samples/).")] = None,
    condition: Annotated[Optional[Path], typer.Option("--condition", help=".npy (n, M, 3) shapes to reconstruct through the encoder (latent models).")] = None,
    beta: Annotated[float, typer.Option("--beta", help="Sampling noise variance (-1 = the training beta).")] = -1.0,
    device: Annotated[str, typer.Option("--device", help="auto, cpu or cuda.")] = "auto",
    threads: Annotated[int, typer.Option("--threads", min=1, help="CPU threads for torch.")] = 1,
):
    """Generate shapes from the template (paper Alg. 3): samples.npy, PLY/OBJ files and a PNG grid."""
    import numpy as np

    from .sample import sample as run_sample, write_samples
    from .train import resolve_device

    import torch

    dev = _guard(resolve_device, device)
    if dev.type == "cpu":
        torch.set_num_threads(threads)
    cond = np.load(condition) if condition else None
    if cond is not None:
        n = len(cond)
    result = _guard(run_sample, checkpoint, n=n, steps=steps, seed=seed, trajectory=trajectory, device=dev,
                    condition=cond, beta=beta)
    out = output or checkpoint.parent / "samples"
    files = write_samples(result, out)
    console.print(f"sample: {n} shapes x {result.samples.shape[1]} vertices in {result.seconds:.2f} s "
                  f"({n / max(result.seconds, 1e-9):.1f} shapes/s, {len(result.times) - 1} steps) -> "
                  f"{files['samples']}, {files['shapes']}/, {files['grid']}")


@app.command()
def evaluate(
    samples: Annotated[Path, typer.Argument(help="Generated shapes: .npy (S, N, 3) or a folder of point files.", show_default=False)],
    reference: Annotated[Path, typer.Argument(help="Reference shapes: .npy, a folder, or a trajectory store (its target points).", show_default=False)],
    split: Annotated[str, typer.Option("--split", help="With a store as REFERENCE: train, val, test or all.")] = "test",
    normalization: Annotated[str, typer.Option("--normalization", help="shape_bbox (paper Table 1), shape_unit, global or none.")] = "shape_bbox",
    emd: Annotated[str, typer.Option("--emd", help="approx (batched Sinkhorn), exact (assignment) or none.")] = "approx",
    jsd_mode: Annotated[str, typer.Option("--jsd-mode", help="self (grid on the normalised clouds) or dpm3d (DPM3D's compatibility grid).")] = "self",
    output: Annotated[Optional[Path], typer.Option("--output", help="Write the JSON result here.")] = None,
):
    """PointFlow-protocol metrics: MMD, COV, 1-NNA (CD and EMD) and JSD."""
    from .evaluate import load_clouds, run_evaluation

    S = _guard(load_clouds, samples)
    R = _guard(load_clouds, reference, split=split)
    result = _guard(run_evaluation, S, R, normalization=normalization, emd=emd, jsd_mode=jsd_mode, console=console)
    if output:
        output.parent.mkdir(parents=True, exist_ok=True)
        output.write_text(json.dumps(result, indent=2))
        console.print(f"evaluate: wrote {output}")


@app.command()
def score(
    checkpoint: Annotated[Path, typer.Argument(help="checkpoint.pt written by `ddm-train fit`.", show_default=False)],
    store: Annotated[list[Path], typer.Argument(help="Trajectory store(s) to score on.", show_default=False)],
    split: Annotated[str, typer.Option("--split", help="train, val, test or all.")] = "train",
    limit: Annotated[int, typer.Option("--limit", min=1, help="At most this many pairs.")] = 512,
):
    """Mean squared error of one reverse step, model vs the identity step (x_{t-1} = x_t), noise-free."""
    import torch

    from .sample import load_network
    from .train import evaluate_pairs

    torch.set_num_threads(1)
    net, _ = _guard(load_network, checkpoint, torch.device("cpu"))
    r = _guard(evaluate_pairs, net, store, split=None if split == "all" else split, limit=limit)
    console.print(f"score on {r['pairs']} {split} pairs: model {r['model']:.4g}, identity {r['identity']:.4g}, "
                  f"ratio {r['model'] / r['identity']:.3f}")


def main() -> None:  # pragma: no cover
    app()
