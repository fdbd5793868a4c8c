"""`ddm-train fit`: imitation learning (paper Algorithm 2), one loop read top to bottom.

    ddm-train fit data_specs/specs/demo.toml --max-steps 600
    torchrun --nproc_per_node 2 -m trainer fit SPEC        # DDP: gloo on CPU, nccl on CUDA

The loss of a pair is the step rule's (:mod:`trainer.schedules`: the paper's x_{t-1} target, the
data-end target, or the GDK baseline's epsilon), averaged over the batch (+ kl_weight * KL in
latent mode); with ``step_sampling = "motion"`` each pair carries the importance weight of
:mod:`trainer.step_sampling`.  AdamW, optional linear warm-up, cosine schedule, optional
gradient-norm clipping and an exponential moving average of the weights (used for sampling).
With ``latent_schedule = "staged"`` the prior is fitted to the encoder's posterior after the
regressor (:mod:`trainer.prior_fit`).  Checkpoints hold model, EMA, optimizer, scheduler, RNG
states and the data-stream position (epoch, batches consumed), so that `--resume` continues
exactly where an interrupted run stopped.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from rich.console import Console
from torch.utils.data import DataLoader

from data_specs import StoreError, TrainSection, TrajectoryStore

from .checkpoint import CheckpointError, load_checkpoint, network_state, save_checkpoint
from .data import TrajectoryPairs
from .model import ModelConfig
from .shape_basis import fit_shape_basis
from .network import DDMNetwork
from .schedules import StepRule, build_rule, rule_from_checkpoint
from .step_sampling import store_repeats


@dataclass(frozen=True)
class FitOptions(TrainSection):
    """The resolved [train] options: the spec's section, command-line overrides, and run settings."""

    device: str = "auto"
    resume: bool = False
    allow_incomplete: bool = False  # train on a store whose DDK has not finished (its complete shapes)
    overwrite: bool = False  # replace an existing run in `output` (without it and --resume, fit refuses)
    gdk_steps: int = 100
    stop_at: int = 0  # stop (with a checkpoint) after this many steps; the schedule still spans max_steps
    sample_steps: int = 0  # the spec's [sample].steps: the checkpoint's default reverse steps (0 = every frame)
    threads: int = 1  # CPU threads for torch (2 were rarely faster here, and much slower under load)

    @classmethod
    def from_section(cls, section: TrainSection, stores, output, **overrides) -> "FitOptions":
        values = {**dataclasses.asdict(section), "stores": tuple(str(s) for s in stores), "output": str(output)}
        values.update({k: v for k, v in overrides.items() if v is not None})
        opts = cls(**values)
        opts.check("command-line options / [train]")  # the same validation as the spec's own
        return opts

    @property
    def checkpoint(self) -> Path:
        return Path(self.output) / "checkpoint.pt"


@dataclass
class FitResult:
    checkpoint: Path
    final_loss: float
    metrics: Path
    steps: int


def resolve_device(name: str, local_rank: int = 0) -> torch.device:
    """The torch device of a --device value (`data_specs.spec.device_kind`); CUDA: GPU local_rank."""
    from data_specs.spec import device_kind

    kind = device_kind(name, torch.cuda.is_available())
    return torch.device("cuda", local_rank) if kind == "cuda" else torch.device("cpu")


def _distributed(device_name: str) -> tuple[int, int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1, 0
    local = int(os.environ.get("LOCAL_RANK", "0"))
    dist = torch.distributed
    if not dist.is_initialized():
        use_nccl = device_name != "cpu" and torch.cuda.is_available()
        dist.init_process_group(backend="nccl" if use_nccl else "gloo")
    return dist.get_rank(), dist.get_world_size(), local


def run_is_finished(ckpt: dict, opts: FitOptions) -> bool:
    """Whether `fit` has nothing left to do for this checkpoint: every step taken and, with the
    staged schedule, the prior fitted (its last checkpoint is written before that fit)."""
    return ckpt["step"] >= opts.max_steps and (opts.latent_schedule != "staged" or ckpt.get("prior_fit") is not None)


def build_network(opts: FitOptions, n_vertices: int = 0) -> DDMNetwork:
    """The network of a run; n_vertices: the template's vertex count (the "basis" pathway's V)."""
    return DDMNetwork(ModelConfig.from_size(opts.model_size, opts.conditioning, opts.latent_dim, opts.latent_pathway,
                                            opts.prior_layers, opts.prior_hidden, opts.point_encoding,
                                            n_vertices if opts.latent_pathway == "basis" else 0,
                                            opts.latent_codes), opts.prior)


def kernel_options(opts: FitOptions) -> tuple[FitOptions, list[str]]:
    """The options as the kernel trains with them (the checkpoint records these), and a note per
    DDK-only option GDK replaces: GDK draws its noise level per sample (no step sampling), and its
    points are fresh noise with no template identity (no basis over the template's vertices)."""
    notes = []
    if opts.kernel == "gdk" and opts.step_sampling != "uniform":
        notes.append("step_sampling applies to the DDK kernel only; GDK trains with 'uniform'")
        opts = dataclasses.replace(opts, step_sampling="uniform")
    if opts.kernel == "gdk" and opts.latent_pathway == "basis":
        notes.append("latent_pathway 'basis' needs the DDK's template vertices; GDK trains with 'film'"
                     + (" and latent_codes 'encoder'" if opts.latent_codes != "encoder" else ""))
        opts = dataclasses.replace(opts, latent_pathway="film", latent_codes="encoder")
    return opts, notes


def lr_lambda(warmup_steps: int, max_steps: int):
    """Multiplier of the base learning rate at step s: linear warm-up to 1, then a cosine to 0."""
    import math

    def factor(s: int) -> float:
        if s < warmup_steps:
            return (s + 1) / warmup_steps
        span = max(1, max_steps - warmup_steps)
        return 0.5 * (1.0 + math.cos(math.pi * min(1.0, (s - warmup_steps) / span)))

    return factor


@torch.no_grad()
def update_ema(ema: dict[str, torch.Tensor], net: torch.nn.Module, decay: float) -> None:
    """ema <- decay * ema + (1 - decay) * weights, for the floating-point entries of the state dict."""
    for name, value in net.state_dict().items():
        if value.is_floating_point():
            ema[name].mul_(decay).add_(value.detach(), alpha=1.0 - decay)
        else:
            ema[name].copy_(value)


def fit(opts: FitOptions, console: Console | None = None) -> FitResult:
    console = console or Console()
    rank, world, local = _distributed(opts.device)
    device = resolve_device(opts.device, local)
    if device.type == "cpu" and opts.threads > 0:
        torch.set_num_threads(opts.threads)
    is_main = rank == 0
    out = Path(opts.output)
    if opts.checkpoint.exists() and not (opts.resume or opts.overwrite):
        raise CheckpointError(f"{opts.checkpoint}: a run is already there; pass --resume to continue (or reuse) it, "
                              f"--overwrite to replace it, or --output for a new folder")
    out.mkdir(parents=True, exist_ok=True)

    opts, notes = kernel_options(opts)
    if is_main:
        for note in notes:
            console.print(f"fit: {note}")
    dataset = TrajectoryPairs(opts.stores, split="train", shuffle_buffer=opts.shuffle_buffer, seed=opts.seed,
                              rank=rank, world_size=world)
    for info in dataset.infos:
        if info.n_complete < info.n_shapes and not opts.allow_incomplete:
            raise StoreError(f"{info.path}: only {info.n_complete} of {info.n_shapes} shapes are complete (a killed or "
                             f"running `ddm-pipeline ddk`?); finish it with `ddm-pipeline ddk SPEC` (it resumes), or pass "
                             f"--allow-incomplete to train on the complete ones")
    if opts.batch_size > dataset.pairs_per_epoch:
        raise ValueError(f"batch size {opts.batch_size} exceeds the {dataset.pairs_per_epoch} training pairs of an epoch "
                         f"(per process); lower --batch-size to at most {dataset.pairs_per_epoch}")
    resuming = opts.resume and opts.checkpoint.exists()
    meta = _store_meta(opts.stores)
    meta["pairs_per_epoch"] = dataset.pairs_per_epoch
    # the rule's units come from a uniform stream, whatever the step sampling
    rule = None if resuming else build_rule(opts.kernel, opts.target, dataset, meta, opts.beta, opts.gdk_steps,
                                                chamfer_weight=opts.chamfer_weight, inputs=opts.inputs)
    if opts.step_sampling != "uniform":
        dataset.set_repeats(store_repeats(dataset.stores, opts.step_sampling))
    torch.manual_seed(opts.seed)  # same initial weights on every rank
    net = build_network(opts, int(meta["template_vertices"].shape[0]))
    if net.regressor.basis is not None and not resuming:
        # the same store reads on every rank: the same initial basis
        basis = fit_shape_basis(dataset.training_data_ends(), meta["template_vertices"].numpy(), opts.latent_dim)
        net.regressor.basis.initialize(basis.directions(rule.scale))
        if opts.latent_codes == "projection":
            net.encoder.set_projection(*basis.projection())
    net = net.to(device)
    net.standard_kl = opts.latent_schedule == "staged"
    if net.standard_kl:  # the prior is fitted after training (stage 2): no gradient reaches it before
        net.prior.requires_grad_(False)
    optimizer = torch.optim.AdamW(net.parameters(), lr=opts.lr, weight_decay=opts.weight_decay)
    if opts.warmup_steps:
        scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lr_lambda(opts.warmup_steps, opts.max_steps))
    else:  # the schedule of runs before warm-up existed (bit-identical resumes)
        scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=opts.max_steps)
    noise_rng = torch.Generator().manual_seed(opts.seed * 1009 + rank + 1)
    # Every random draw of training comes from a generator the checkpoint stores, never the global
    # RNG (which DataLoader iterators and libraries also draw from), so a resume is bit-identical.
    latent_rng = torch.Generator().manual_seed(opts.seed * 1013 + rank + 7)
    loader_rng = torch.Generator().manual_seed(opts.seed * 1019 + rank + 3)
    ema = {k: v.detach().clone() for k, v in net.state_dict().items()} if opts.ema_decay > 0 else None
    step, epoch, skip = 0, 0, 0
    if resuming:
        ckpt = load_checkpoint(opts.checkpoint, expect_model=net.config.to_dict(), expect_kernel=opts.kernel)
        trained_sampling = ckpt["train"].get("step_sampling", "uniform")
        if opts.kernel == "ddk" and trained_sampling != opts.step_sampling:
            raise CheckpointError(f"{opts.checkpoint}: trained with step_sampling '{trained_sampling}', requested "
                                  f"'{opts.step_sampling}'; resume with --step-sampling {trained_sampling}, or use another --output")
        _check_same_stores(opts.checkpoint, ckpt, meta)
        net.load_state_dict(network_state(ckpt))
        rule = rule_from_checkpoint(ckpt)
        if ema is not None:  # a checkpoint written without an average starts it at its own weights
            ema = ckpt.get("ema") or {k: v.detach().clone() for k, v in net.state_dict().items()}
        optimizer.load_state_dict(ckpt["optimizer"])
        scheduler.load_state_dict(ckpt["scheduler"])
        torch.set_rng_state(ckpt["rng"])
        noise_rng.set_state(ckpt["noise_rng"][rank] if isinstance(ckpt["noise_rng"], list) else ckpt["noise_rng"])
        if ckpt.get("latent_rng") is not None:  # checkpoints before it drew z from the global RNG
            latent_rng.set_state(ckpt["latent_rng"][rank])
        # each rank's own stream position (ranks can hold a different number of batches per epoch)
        positions = ckpt.get("positions") or [(ckpt["epoch"], ckpt["batches_in_epoch"])] * world
        if len(positions) != world:
            raise CheckpointError(f"{opts.checkpoint}: written by {len(positions)} ranks, resumed with {world}; "
                                  f"resume with the same number of processes")
        step, (epoch, skip) = ckpt["step"], positions[rank]
        if is_main:
            console.print(f"fit: resuming {opts.checkpoint} at step {step} (epoch {epoch}, batch {skip})")
    model = net
    if world > 1:
        model = torch.nn.parallel.DistributedDataParallel(net, device_ids=[local] if device.type == "cuda" else None)

    # the loader's generator only seeds worker processes; the stream order is the dataset's own
    loader_kwargs = dict(batch_size=opts.batch_size, num_workers=opts.workers, pin_memory=device.type == "cuda",
                         generator=loader_rng)
    dataset.set_epoch(epoch)
    batches = iter(DataLoader(dataset, **loader_kwargs))
    for _ in range(skip):  # replay the stream position of the checkpoint (same seeds -> same batches)
        next(batches)
    batches_in_epoch = skip

    metrics_path = out / "metrics.jsonl"
    if is_main and not (opts.resume and metrics_path.exists()):
        metrics_path.write_text("")
    elif is_main and resuming:  # a killed run may have logged past its last checkpoint: those steps are redone
        _cut_metrics(metrics_path, step)
    if is_main:
        console.print(f"fit: {opts.kernel} {opts.model_size}/{opts.conditioning} on {dataset.pairs_per_epoch} training pairs "
                      f"per epoch ({', '.join(opts.stores)}), device {device}, world {world}, batch {opts.batch_size}")
    window_loss, window_id, window_n, window_samples, t_window = 0.0, 0.0, 0, 0, time.perf_counter()
    last_loss = logged_loss = float("nan")
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    progress = Progress(TextColumn("[bold]fit"), BarColumn(), MofNCompleteColumn(),
                        TextColumn("loss {task.fields[loss]}  {task.fields[rate]} samples/s"), TimeRemainingColumn(),
                        console=console, disable=not is_main)
    with progress:
        task = progress.add_task("fit", total=opts.max_steps, completed=step, loss="-", rate="-")
        net.train()
        end = min(opts.max_steps, opts.stop_at) if opts.stop_at > 0 else opts.max_steps
        while step < end:
            try:
                batch = next(batches)
            except StopIteration:
                epoch += 1
                dataset.set_epoch(epoch)
                batches = iter(DataLoader(dataset, **loader_kwargs))
                batches_in_epoch = 0
                continue
            batches_in_epoch += 1
            batch = {k: v.to(device, non_blocking=True) for k, v in batch.items()}
            loss, recon, kl, identity = _loss(model, rule, batch, opts, noise_rng, latent_rng)
            if not torch.isfinite(loss):
                raise FloatingPointError(
                    f"fit: non-finite loss at step {step + 1} (shapes {batch['shape'].tolist()}); no checkpoint "
                    f"written from it. Lower --lr, set --grad-clip, or check the store with `ddm-pipeline inspect`")
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if opts.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(net.parameters(), opts.grad_clip)
            optimizer.step()
            scheduler.step()
            if ema is not None:
                update_ema(ema, net, opts.ema_decay)
            step += 1
            window_loss += float(recon)
            window_id += float(identity)
            window_n += 1
            window_samples += int(batch["weight"].shape[0])
            last_loss = float(loss.detach())
            if step % opts.log_every == 0 or step == opts.max_steps:
                dt = time.perf_counter() - t_window
                rate = window_samples * world / max(dt, 1e-9)
                record = {"step": step, "epoch": epoch, "loss": window_loss / window_n, "identity_loss": window_id / window_n,
                          "kl": float(kl), "lr": scheduler.get_last_lr()[0], "samples_per_s": rate}
                if is_main:
                    with metrics_path.open("a") as f:
                        f.write(json.dumps(record) + "\n")
                logged_loss = record["loss"]
                progress.update(task, completed=step, loss=f"{record['loss']:.3e}", rate=f"{rate:.0f}")
                window_loss, window_id, window_n, window_samples, t_window = 0.0, 0.0, 0, 0, time.perf_counter()
            if step % opts.checkpoint_every == 0 or step == end:
                noise_states = _gather(noise_rng.get_state(), world)
                latent_states = _gather(latent_rng.get_state(), world)
                positions = _gather((epoch, batches_in_epoch), world)
                if is_main:
                    save_checkpoint(opts.checkpoint, {
                        **meta, "model_config": net.config.to_dict(), "prior": opts.prior, "kernel": opts.kernel,
                        "train": dataclasses.asdict(opts), "gdk_steps": opts.gdk_steps, "step_rule": rule.to_dict(),
                        "sample_steps": opts.sample_steps,
                        "model": net.state_dict(), "ema": ema, "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(),
                        "step": step, "epoch": epoch, "batches_in_epoch": batches_in_epoch,
                        "positions": positions if world > 1 else [positions],
                        "rng": torch.get_rng_state(), "noise_rng": noise_states, "latent_rng": latent_states if world > 1 else [latent_states],
                    })
    if is_main and opts.latent_schedule == "staged" and step >= opts.max_steps:
        _fit_prior_stage(opts, dataset, console)
    digest = _weights_digest(net)
    if world > 1:
        digests = [None] * world
        torch.distributed.all_gather_object(digests, digest)
        if is_main:
            agree = len(set(digests)) == 1
            console.print(f"fit: {'all' if agree else 'NOT all'} {world} ranks agree on weights (sha256 {digest[:16]})")
            if not agree:
                raise RuntimeError(f"DDP ranks diverged: weight digests {digests}")
    if is_main:
        from .plots import plot_loss_curve

        png = plot_loss_curve(metrics_path, out / "loss.png")
        shown = (f"loss {logged_loss:.4g} (the last logged window's mean)" if logged_loss == logged_loss
                 else "no step this run")
        console.print(f"fit: {step} steps, {shown}; checkpoint {opts.checkpoint}, log {metrics_path}, curve {png}")
    return FitResult(opts.checkpoint, last_loss, metrics_path, step)


def _cut_metrics(path: Path, step: int) -> None:
    """Keep the records of metrics.jsonl up to `step` (the checkpoint a resume starts from), so the
    resumed run's records follow them without repeating steps; unreadable lines are dropped."""
    kept = []
    for line in path.read_text().splitlines():
        try:
            record = json.loads(line)
        except json.JSONDecodeError:  # a line cut by the kill
            continue
        if isinstance(record, dict) and record.get("step", step + 1) <= step:
            kept.append(line)
    tmp = path.with_name(path.name + ".partial")
    tmp.write_text("".join(line + "\n" for line in kept))
    tmp.replace(path)


def _fit_prior_stage(opts: FitOptions, dataset: TrajectoryPairs, console: Console) -> None:
    """Staged schedule, stage 2: fit the flow prior to the posterior of the training shapes, in the
    checkpoint's sampling weights (EMA when kept) and its last weights; done once per checkpoint."""
    from .prior_fit import encode_shapes, fit_flow_prior, latent_two_sample

    ckpt = load_checkpoint(opts.checkpoint)
    if ckpt.get("prior_fit") is not None:
        return
    t0 = time.perf_counter()
    records = {}
    for key in ("ema", "model"):
        state = ckpt.get(key)
        if state is None:
            continue
        net = DDMNetwork(ModelConfig.from_dict(ckpt["model_config"]), opts.prior)
        net.load_state_dict(state)
        net.eval()
        codes_of = dataset.training_data_ends() if net.code_input == "x_end" else dataset.shape_targets()
        mu, logvar = encode_shapes(net, codes_of)
        history = fit_flow_prior(net.prior, mu, logvar, opts.prior_steps, seed=opts.seed)
        records[key] = {"nll": history, "shapes": int(mu.shape[0]), "selection": net.prior.fit_selection,
                        **latent_two_sample(net.prior, mu, logvar, seed=opts.seed)}
        state.update({k: v for k, v in net.state_dict().items() if k.startswith("prior.")})
    ckpt["prior_fit"] = {"steps": opts.prior_steps, "seconds": time.perf_counter() - t0, **records}
    save_checkpoint(opts.checkpoint, {k: v for k, v in ckpt.items() if k not in ("format", "schema_version")})
    r = records.get("ema") or records["model"]
    console.print(f"fit: flow prior fitted to the posterior of {r['shapes']} training shapes in "
                  f"{ckpt['prior_fit']['seconds']:.1f} s ({opts.prior_steps} steps; kept "
                  f"{_kept_state(r['selection']['step'])}, the closest to the posterior of the states checked); prior vs posterior energy distance "
                  f"{r['energy_distance']:.3g} (p = {r['p_value']:.2f}; N(0, I) would give {r['energy_distance_standard_normal']:.3g})")


def _kept_state(step: int) -> str:
    return "the initial affine map (no coupling step)" if step == 0 else f"the state after {step} steps"


def _loss(model, rule: StepRule, batch: dict, opts: FitOptions, noise_rng: torch.Generator,
          latent_rng: torch.Generator | None = None):
    """(total, rule loss, kl, identity) of a batch: the rule's per-pair loss, weighted by the step
    sampling's weights (all 1 for uniform: the weighted mean is unbiased), plus the weighted KL.
    noise_rng draws the rule's noise, latent_rng the reparameterisation of z."""
    w = batch["weight"]
    inp = rule.training_input(batch, noise_rng)
    phi, kl = model(inp.x_in, inp.t, batch[_unwrap(model).code_input], generator=latent_rng)
    recon = (rule.loss(phi, inp) * w).mean()
    identity = (inp.identity * w).mean()
    kl_mean = kl.mean()
    return recon + opts.kl_weight * kl_mean, recon.detach(), kl_mean.detach(), identity


def _unwrap(model: torch.nn.Module) -> DDMNetwork:
    """The DDMNetwork inside a DistributedDataParallel wrapper (or the network itself)."""
    return getattr(model, "module", model)


def _weights_digest(net: torch.nn.Module) -> str:
    import hashlib

    h = hashlib.sha256()
    for name, tensor in sorted(net.state_dict().items()):
        h.update(name.encode())
        h.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def _gather(value, world: int):
    """`value` of every rank, in rank order (all ranks call it); with one process, `value` itself."""
    if world <= 1:
        return value
    values = [None] * world
    torch.distributed.all_gather_object(values, value)
    return values


def _check_same_stores(path: Path, ckpt: dict, meta: dict) -> None:
    """A resumed run must stream the stores it was trained on: same stores, same specs, same pairs."""
    trained, now = ckpt.get("store_specs"), meta["store_specs"]
    if trained is not None and sorted(trained.values()) != sorted(now.values()):
        raise CheckpointError(f"{path}: trained on other stores ({', '.join(trained)}) than given ({', '.join(now)}), "
                              f"or on stores since rebuilt; resume with the same --store, or use another --output")
    trained_inputs, inputs_now = ckpt.get("store_inputs"), meta["store_inputs"]
    if trained_inputs is not None and sorted(trained_inputs.values()) != sorted(inputs_now.values()):
        raise CheckpointError(f"{path}: the stores now hold other shapes than the run was trained on (a source "
                              f"mesh edited, added or removed, or another split, and the store rebuilt); resume on "
                              f"the stores it was trained on, or start a new run with --output")
    pairs = ckpt.get("pairs_per_epoch")
    if pairs is not None and pairs != meta["pairs_per_epoch"]:
        raise CheckpointError(f"{path}: trained on {pairs} pairs per epoch, the stores now give {meta['pairs_per_epoch']} "
                              f"(shapes added or removed since); resume on the same stores, or use another --output")


def _store_meta(stores) -> dict:
    """What a checkpoint records of its stores: the first one's template and frame times, and per
    store its spec hash and inputs digest (a resume refuses stores rebuilt from other inputs)."""
    opened = [TrajectoryStore(s, check_values=False) for s in stores]
    first = opened[0].info
    return {
        "template_vertices": torch.from_numpy(opened[0].template_vertices),
        "template_faces": torch.from_numpy(opened[0].template_faces),
        "frame_times": [int(t) for t in first.frame_times], "steps": first.steps, "task": first.task,
        "store_specs": {str(s): t.info.spec_sha256 for s, t in zip(stores, opened)},
        "store_inputs": {str(s): t.inputs_digest() for s, t in zip(stores, opened)},
        "n_target_points": first.n_target_points,
    }


@torch.no_grad()
def evaluate_pairs(net: DDMNetwork, stores, rule: StepRule, split: str | None = None, beta: float = 0.0,
                   limit: int = 512, seed: int = 0) -> dict[str, float]:
    """Mean squared error of the model's reverse step x_t -> x_{t-1} and of the identity step
    (x_{t-1} = x_t) on up to `limit` pairs.  `rule`: the checkpoint's step rule (DDK rules only;
    its noise is replaced by `beta`)."""
    from .schedules import ReverseStep

    if not rule.deforms_template:
        raise ValueError(f"evaluate_pairs scores DDK reverse steps; a {rule.kind} model has none")
    rule = dataclasses.replace(rule, beta=beta)
    data = TrajectoryPairs(stores, split=split, shuffle=False)
    gen = torch.Generator().manual_seed(seed)
    model_sum = id_sum = 0.0
    n = 0
    net.eval()
    for batch in DataLoader(data, batch_size=32):
        x_t, x_prev = batch["x_t"], batch["x_prev"]
        z = net.encode(batch[net.code_input], sample=False)[0] if net.latent else None
        pred = torch.empty_like(x_t)
        for k in batch["k"].unique().tolist():  # one step (and one network call) per frame index
            rows = batch["k"] == k
            step = ReverseStep(k, k - 1, float(batch["t"][rows][0]))
            pred[rows] = rule.reverse_step(x_t[rows], step, net.phi(None if z is None else z[rows]), gen)
        model_sum += float(((pred - x_prev) ** 2).sum(-1).mean(-1).sum())
        id_sum += float(((x_t - x_prev) ** 2).sum(-1).mean(-1).sum())
        n += x_t.shape[0]
        if n >= limit:
            break
    return {"model": model_sum / n, "identity": id_sum / n, "pairs": n}
