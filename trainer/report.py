"""`ddm-train report SPEC`: the DDK model next to the GDK baseline, one budget, one test split.

    ddm-train report data_specs/specs/eval_cpu.toml                 # what `make eval` runs
    ddm-train report SPEC --model-size paper --max-steps 100000 --device cuda

Steps, each reused when its output is already there (so a killed run picks up where it stopped):

1. fit a DDK and a GDK model with one budget: the spec's [train] network size, latent encoder,
   prior, batch, steps, learning rate and seed, only ``kernel`` differs
   (OUTPUT/{ddk,gdk}/train, continued with ``fit --resume``);
2. sample as many shapes as the reference split holds from each (OUTPUT/{ddk,gdk}/samples);
3. the PointFlow metrics of both sets against that split of the spec's trajectory store;
4. OUTPUT/metrics.json (raw values), report.md (paper scales), samples_ddk.png,
   samples_gdk.png, reference.png and loss.png.

The report never writes a store: the spec's trajectory store must exist (`make precompute`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import platform
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from rich.console import Console

from data_specs import SPLITS, Spec, StoreError, load_spec, validate_store
from data_specs.spec import EMD_MODES, JSD_MODES, KERNELS, METRIC_NORMALIZATIONS as NORMALIZATIONS
from data_specs.version import git_commit

from .ceilings import replayed_training_shapes
from .checkpoint import load_checkpoint
from .evaluate import load_clouds, run_evaluation
from .report_text import render_markdown, rich_table
from .train import FitOptions, fit, kernel_options, resolve_device, run_is_finished

# The [train] fields that make up the shared budget: a model trained under other values is not reused.
BUDGET_FIELDS = ("model_size", "conditioning", "latent_dim", "kl_weight", "prior", "batch_size", "max_steps", "lr",
                 "weight_decay", "beta", "shuffle_buffer", "seed", "latent_pathway", "latent_codes", "point_encoding", "latent_schedule", "prior_steps",
                 "prior_layers", "prior_hidden",
                 "ema_decay", "grad_clip", "warmup_steps")
# DDK-only fields: what the regressor imitates and which pairs it sees (GDK has no trajectories)
DDK_FIELDS = ("step_sampling", "target", "chamfer_weight", "inputs")


class ReportError(ValueError):
    """The report cannot run as asked; the message says what to do."""


@dataclass(frozen=True)
class ReportOptions:
    """Everything the report depends on besides the spec file.

    train_overrides: [train] fields replacing the spec's (e.g. max_steps, model_size), the same for
    both kernels. sample_steps: DDK reverse steps (None = [sample].steps; 0 = every trained frame).
    emd_points: EMD on a seeded subsample of that many points per cloud (0 = all).
    """

    output: Path = Path("report")
    split: str = "test"
    train_overrides: dict = field(default_factory=dict)
    gdk_steps: int = 100
    sample_steps: int | None = None
    sample_seed: int | None = None
    normalization: str = "shape_bbox"
    emd: str = "approx"
    emd_points: int = 0
    jsd_mode: str = "dpm3d"
    device: str = "auto"
    threads: int = 1
    train_only: str | None = None  # train this kernel and stop (what `--jobs 2` runs per kernel)


def reference_clouds(spec: Spec, split: str) -> np.ndarray:
    """(R, M, 3) target points of the complete shapes of `split` in the spec's own trajectory store."""
    store = spec.trajectory_store
    hint = f"run `make precompute SPEC={spec.path}` (or `ddm-pipeline precompute {spec.path}`) first"
    if not store.exists():
        raise ReportError(f"{store}: the trajectory store of {spec.path} does not exist; {hint}")
    try:
        info = validate_store(store, check_values=False)
    except StoreError as exc:
        raise ReportError(f"{exc}; {hint}") from exc
    if info.spec_sha256 != spec.precompute_sha256():
        raise ReportError(f"{store}: written by another spec (hash {info.spec_sha256[:12]}, {spec.path} has "
                          f"{spec.precompute_sha256()[:12]}), so its shapes are not this spec's; rebuild it with "
                          f"`ddm-pipeline precompute {spec.path} --force`, or set another [experiment].output")
    if info.n_complete < info.n_shapes:
        raise ReportError(f"{store}: only {info.n_complete} of {info.n_shapes} shapes are complete; {hint} (it resumes)")
    if split not in SPLITS:
        raise ReportError(f"--split must be one of {', '.join(SPLITS)}, got {split!r}")
    if not (info.split == SPLITS[split]).any():
        raise ReportError(f"{store}: the {split} split is empty; change [source].split_fractions or count")
    return load_clouds(store, split=split)


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _reusable(path: Path, key: dict, field: str = "key", artifacts: tuple[Path, ...] = ()) -> dict | None:
    """The record at `path` if it was written for `key` (its `field`) and its artifacts exist,
    else None: the one reuse rule of the report's stages (samples, metrics)."""
    record = _read_json(path)
    if record and record.get(field) == key and all(p.exists() for p in artifacts):
        return record
    return None


def _write_json(path: Path, data: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=2, default=_jsonable))
    tmp.replace(path)


def _jsonable(v):
    if isinstance(v, (np.integer, np.floating)):
        return v.item()
    if isinstance(v, (np.ndarray, tuple)):
        return list(v)
    if isinstance(v, Path):
        return str(v)
    raise TypeError(f"not JSON-serialisable: {type(v).__name__}")


def _digest(*arrays: np.ndarray) -> str:
    h = hashlib.sha256()
    for a in arrays:
        h.update(np.ascontiguousarray(a, dtype=np.float32).tobytes())
    return h.hexdigest()


def train_kernel(spec: Spec, kernel: str, opts: ReportOptions, console: Console) -> dict:
    """Fit (or continue, or reuse) the `kernel` model; returns its budget and timing record.

    Wall seconds add up over resumed runs (OUTPUT/KERNEL/train/report_fit.json); a run killed
    hard loses the seconds since its start from the sum, an interrupted one (Ctrl-C) keeps them.
    """
    out = opts.output / kernel / "train"
    fo = FitOptions.from_section(spec.train, spec.train_stores, out, kernel=kernel, device=opts.device, resume=True,
                                 sample_steps=spec.sample.steps,
                                 threads=opts.threads, gdk_steps=opts.gdk_steps, **opts.train_overrides)
    trains_as, _ = kernel_options(fo)  # the budget is what the kernel trains with, as fit records it (and says)
    budget = {name: getattr(trains_as, name) for name in BUDGET_FIELDS}
    if kernel == "gdk":  # the DDK model does not depend on the DDPM step count
        budget["gdk_steps"] = fo.gdk_steps
    else:  # nor the GDK model on the DDK step sampling and target
        budget.update({name: getattr(fo, name) for name in DDK_FIELDS})
    record_path = out / "report_fit.json"
    record = _read_json(record_path) or {}
    done, finished = 0, False
    if fo.checkpoint.exists():
        ckpt = load_checkpoint(fo.checkpoint)
        defaults = FitOptions(stores=("-",), output="-")  # fields a checkpoint older than them did not record
        trained = {name: ckpt["train"].get(name, getattr(defaults, name)) for name in (*BUDGET_FIELDS, *DDK_FIELDS)}
        trained["gdk_steps"] = ckpt.get("gdk_steps")
        if ckpt.get("kernel") != kernel:
            raise ReportError(f"{fo.checkpoint}: a {ckpt.get('kernel')} model where the {kernel} one belongs; "
                              f"delete {opts.output / kernel} or pass another --output")
        changed = sorted(k for k in budget if trained[k] != budget[k])
        if changed:
            raise ReportError(f"{out}: holds a {ckpt['kernel']} model trained with another budget "
                              f"({', '.join(f'{k} {trained[k]} -> {budget[k]}' for k in changed)}); "
                              f"delete {opts.output / kernel} or pass another --output")
        done, finished = ckpt["step"], run_is_finished(ckpt, fo)
    record = {"budget": budget, "wall_seconds": float(record.get("wall_seconds", 0.0)),
              "fit_runs": int(record.get("fit_runs", 0))}
    if finished:
        console.print(f"report: {kernel}: reusing {fo.checkpoint} ({done} steps, trained in "
                      f"{record['wall_seconds']:.0f} s)")
    else:
        console.print(f"report: {kernel}: training {fo.max_steps} steps" + (f" (resuming at {done})" if done else ""))
        t0 = time.perf_counter()
        try:
            done = fit(fo, console).steps
        finally:
            record["wall_seconds"] += time.perf_counter() - t0
            record["fit_runs"] += 1
            _write_json(record_path, record)
    from .plots import read_metrics_jsonl

    rows = read_metrics_jsonl(out / "metrics.jsonl")
    rates = [r["samples_per_s"] for r in rows]
    return {**record, "checkpoint": str(fo.checkpoint), "checkpoint_step": done, "steps": fo.max_steps,
            "metrics_jsonl": str(out / "metrics.jsonl"),
            "final_loss": rows[-1]["loss"] if rows else None,
            "samples_per_s_median": float(np.median(rates)) if rates else None, "device": fo.device}


def sample_kernel(kernel: str, train: dict, n: int, opts: ReportOptions, spec: Spec, console: Console) -> tuple[np.ndarray, dict]:
    """n samples of the trained `kernel` model (reused when the same checkpoint/n/steps/seed made them)."""
    from .sample import sample, write_samples

    out = opts.output / kernel / "samples"
    steps = spec.sample.steps if opts.sample_steps is None else opts.sample_steps
    seed = spec.sample.seed if opts.sample_seed is None else opts.sample_seed
    # the checkpoint's mtime too: a model retrained into the same folder must not reuse old samples
    key = {"n": n, "steps": steps if kernel == "ddk" else opts.gdk_steps, "seed": seed, "beta": spec.sample.beta,
           "checkpoint_step": train["checkpoint_step"], "checkpoint_mtime_ns": Path(train["checkpoint"]).stat().st_mtime_ns}
    record = _reusable(out / "report_sample.json", key, artifacts=(out / "samples.npy",))
    if record:
        console.print(f"report: {kernel}: reusing {n} samples in {out}")
        return np.load(out / "samples.npy"), record
    device = resolve_device(opts.device)
    with console.status(f"report: {kernel}: sampling {n} shapes"):
        result = sample(train["checkpoint"], n=n, steps=steps, seed=seed, device=device, beta=spec.sample.beta)
    write_samples(result, out)
    sampling_steps = len(result.times) - 1
    # One regressor evaluation per reverse step, for either kernel; the latent prior draw is one
    # extra (much cheaper) pass of the prior per shape and the encoder is not used.
    record = {"key": key, "sampling_steps": sampling_steps, "nfe_per_shape": sampling_steps,
              "seconds": result.seconds, "seconds_per_shape": result.seconds / n, "device": str(device),
              "samples": str(out / "samples.npy")}
    _write_json(out / "report_sample.json", record)
    console.print(f"report: {kernel}: {n} shapes, {sampling_steps} steps, {result.seconds / n:.3f} s per shape")
    return result.samples, record


def evaluate_kernel(kernel: str, samples: np.ndarray, refs: np.ndarray, opts: ReportOptions, console: Console) -> dict:
    """The PointFlow metrics of samples against refs (reused when samples, refs and settings match)."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    settings = {"normalization": opts.normalization, "emd": opts.emd, "emd_points": opts.emd_points,
                "jsd_mode": opts.jsd_mode, "data": _digest(samples, refs)}
    path = opts.output / kernel / "metrics.json"
    cached = _reusable(path, settings, field="settings")
    if cached:
        console.print(f"report: {kernel}: reusing metrics in {path}")
        return cached["result"]
    t0 = time.perf_counter()
    with Progress(TextColumn(f"[bold]metrics {kernel}" + " {task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeRemainingColumn(), console=console) as progress:
        result = run_evaluation(samples, refs, normalization=opts.normalization, emd=opts.emd, jsd_mode=opts.jsd_mode,
                                emd_points=opts.emd_points, progress=progress, console=console, label=kernel.upper(),
                                quiet=True, workers=opts.threads)
    result["seconds"] = time.perf_counter() - t0
    _write_json(path, {"settings": settings, "result": result})
    return result


def run_report(spec_path: str | Path, opts: ReportOptions, console: Console | None = None) -> dict:
    """Train, sample and evaluate both kernels; write OUTPUT/{metrics.json, report.md, *.png}."""
    from .plots import plot_loss_curves, plot_sample_grid

    console = console or Console()
    _check_evaluation(opts)  # before hours of training, not after
    spec = load_spec(spec_path)
    if spec.experiment.task != "pointcloud":
        raise ReportError(f"{spec.path}: the report compares point-cloud generators; task is {spec.experiment.task!r}")
    if resolve_device(opts.device).type == "cpu":
        torch.set_num_threads(opts.threads)
    refs = reference_clouds(spec, opts.split)
    info = validate_store(spec.trajectory_store, check_values=False)
    if info.n_vertices != refs.shape[1]:  # DDK samples have the template's size: fail before training
        raise ReportError(f"{spec.path}: the template has {info.n_vertices} points, the references {refs.shape[1]}: "
                          "set [template].n_vertices = [normalize].n_points in the spec")
    opts.output.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    if opts.train_only is not None:
        if opts.train_only not in KERNELS:
            raise ReportError(f"--train-only must be one of {', '.join(KERNELS)}, got {opts.train_only!r}")
        return {"train": train_kernel(spec, opts.train_only, opts, console)}
    kernels: dict[str, dict] = {}
    for kernel in KERNELS:
        console.rule(f"{kernel.upper()}")
        train = train_kernel(spec, kernel, opts, console)
        samples, sampling = sample_kernel(kernel, train, len(refs), opts, spec, console)
        if samples.shape[1] != refs.shape[1]:
            raise ReportError(f"{kernel} samples have {samples.shape[1]} points, the references {refs.shape[1]}: "
                              "set [template].n_vertices = [normalize].n_points in the spec")
        metrics = evaluate_kernel(kernel, samples, refs, opts, console)
        kernels[kernel] = {"metrics": metrics, "train": train, "sampling": sampling}

    # The yardstick: real training shapes replayed as samples (train and reference splits are
    # different shapes, so even real data is told apart; see the README).  A seeded random subset:
    # the store keeps shapes in source order, so its first ones are a few vessel groups.
    console.rule("training shapes replayed")
    replay_seed = spec.sample.seed if opts.sample_seed is None else opts.sample_seed
    replayed_clouds, replayed_rows = replayed_training_shapes(spec.trajectory_store, len(refs), replay_seed)
    replayed = {"metrics": evaluate_kernel("replayed", replayed_clouds, refs, opts, console),
                "n": int(len(replayed_clouds)), "seed": replay_seed, "rows": replayed_rows.tolist()}

    counts = {name: int((info.split == code).sum()) for name, code in SPLITS.items()}
    report = {
        "spec": str(spec.path), "experiment": spec.experiment.name, "commit": git_commit(),
        "data": {"source": spec.source.path, "count": spec.source.count, "task": spec.experiment.task,
                 "store": str(spec.trajectory_store), "store_normalization": spec.normalize.convention,
                 "points_per_shape": int(refs.shape[1]), "splits": counts, "reference_split": opts.split,
                 "n_references": int(len(refs)), "ddk_steps": info.steps, "ddk_interval": info.interval},
        "evaluation": {"normalization": opts.normalization, "emd": opts.emd, "emd_points": opts.emd_points,
                       "jsd_mode": opts.jsd_mode},
        "budget": kernels["ddk"]["train"]["budget"],
        "seeds": {"experiment": spec.experiment.seed, "train": kernels["ddk"]["train"]["budget"]["seed"],
                  "sample": kernels["ddk"]["sampling"]["key"]["seed"], "emd_subsample": kernels["ddk"]["metrics"]["protocol"].get("emd_subsample_seed")},
        "environment": {"torch": torch.__version__, "python": platform.python_version(), "machine": platform.machine(),
                        "threads": opts.threads, "device": str(resolve_device(opts.device))},
        "kernels": kernels,
        "replayed": replayed,
        "seconds_this_run": time.perf_counter() - t_start,
    }
    _write_json(opts.output / "metrics.json", report)
    for k in KERNELS:  # `write_samples` drew each kernel's grid (its first 16 samples) already
        shutil.copyfile(Path(kernels[k]["sampling"]["samples"]).parent / "samples.png", opts.output / f"samples_{k}.png")
    plot_sample_grid(refs[:16], opts.output / "reference.png")
    plot_loss_curves({k.upper(): kernels[k]["train"]["metrics_jsonl"] for k in KERNELS}, opts.output / "loss.png",
                     titles={"DDK": "DDK: squared error per point / step scale^2",
                             "GDK": "GDK: epsilon-prediction MSE (DDPM)"})
    (opts.output / "report.md").write_text(render_markdown(report))
    console.print(rich_table(report))
    console.print(f"report: wrote {opts.output}/ (metrics.json, report.md, samples_ddk.png, samples_gdk.png, "
                  f"reference.png, loss.png) in {report['seconds_this_run']:.0f} s")
    return report


def train_kernels_in_parallel(command: list[str], output: Path, console: Console) -> None:
    """Fit both kernels at once, one child process each (`command` + ``--train-only KERNEL``).

    `command`: a ``ddm-train report`` command line with the training options; each child logs to
    OUTPUT/KERNEL/train/report_fit.log.  The report proper then reuses both models.
    Raises ReportError naming the log of a child that failed; what it trained is kept.
    """
    import subprocess

    children, logs = [], []
    for kernel in KERNELS:
        log = output / kernel / "train" / "report_fit.log"
        log.parent.mkdir(parents=True, exist_ok=True)
        logs.append(log)
        with log.open("a") as f:
            children.append(subprocess.Popen([*command, "--train-only", kernel], stdout=f,
                                             stderr=subprocess.STDOUT))
    console.print(f"report: training {' and '.join(KERNELS)} in {len(children)} processes "
                  f"(logs: {', '.join(str(p) for p in logs)})")
    try:
        codes = [c.wait() for c in children]
    except BaseException:
        for c in children:
            c.terminate()
        raise
    failed = [str(log) for log, code in zip(logs, codes) if code != 0]
    if failed:
        raise ReportError(f"training failed, see {', '.join(failed)}; what was trained is kept, rerun to continue")


def _check_evaluation(opts: ReportOptions) -> None:
    for name, value, allowed in (("--normalization", opts.normalization, NORMALIZATIONS),
                                 ("--emd", opts.emd, EMD_MODES), ("--jsd-mode", opts.jsd_mode, JSD_MODES)):
        if value not in allowed:
            raise ReportError(f"{name} must be one of {', '.join(allowed)}, got {value!r}")


def budget_overrides(**values) -> dict:
    """The [train] overrides given on the command line (None = keep the spec's value)."""
    known = {f.name for f in dataclasses.fields(FitOptions)}
    unknown = set(values) - known
    if unknown:
        raise ValueError(f"not [train] fields: {sorted(unknown)}")
    return {k: v for k, v in values.items() if v is not None}
