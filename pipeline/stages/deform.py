"""Stage 3, `ddk`: deform the template toward every normalized shape; write trajectories.zarr.

Batches are a fixed function of the shape index (batch b = shapes [b*B, (b+1)*B)), shard I/N
owns the batches with b % N == I, and a shape's noise depends only on its own seed, so a shape's
frames are bit-identical however the work is split, interrupted or resumed.

The store is created once, atomically (built under a temporary name and renamed), so several
shard processes may start together; each then writes only its own shapes, whose chunks no other
process touches (see data_specs/store.py).

Launchers: `Shard.from_environment` reads the shard from torchrun (RANK / WORLD_SIZE) or a
Slurm job array (SLURM_ARRAY_TASK_ID / _COUNT / _MIN / _STEP), or both (an array of torchrun
jobs), so `torchrun --nproc_per_node N -m pipeline ddk SPEC` and `sbatch --array=0-N-1` need no
--shard; a torchrun rank on a GPU machine takes GPU LOCAL_RANK.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import shutil
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import numpy as np
import torch
import zarr
from rich.console import Console

from data_specs import DDKSection, Spec, StoreError, create_store, load_spec, snap_to_quantum, validate_store, write_shape

from ..geometry.ddk import DDKConfig, DeformationKernel
from ..geometry.inside_out import grown_levels, inside_out_levels
from ..geometry.scale_space import conformal_flow, level_targets
from ..geometry.topology import topology_from_faces
from ..progress import progress_bar
from ..quality import target_reference
from ..retry import Goals, judge, keep_retry, run_label
from ..sources import shape_seed
from ..version import pipeline_version
from .interim import StageError, content_sha256
from .normalize import read_normalized
from .template import read_template


@dataclass(frozen=True)
class Shard:
    index: int = 0
    count: int = 1

    @classmethod
    def parse(cls, text: str) -> "Shard":
        try:
            i, n = (int(p) for p in text.split("/"))
        except ValueError:
            raise ValueError(f"--shard must look like I/N (e.g. 0/4), got {text!r}") from None
        if not (n >= 1 and 0 <= i < n):
            raise ValueError(f"--shard {text}: need 0 <= I < N")
        return cls(i, n)

    @classmethod
    def from_environment(cls, env: Mapping[str, str] | None = None) -> tuple["Shard", str]:
        """The shard a launcher gave this process, and where it came from (for the log).

        torchrun: shard RANK of WORLD_SIZE. Slurm job array: shard (SLURM_ARRAY_TASK_ID -
        SLURM_ARRAY_TASK_MIN) / SLURM_ARRAY_TASK_STEP of SLURM_ARRAY_TASK_COUNT. Both (every
        array task runs torchrun): shard array_index * WORLD_SIZE + RANK of the product.
        Neither: the whole dataset, 0/1. Raises ValueError naming the variable that is wrong.
        """
        env = os.environ if env is None else env
        parts, names = [], []
        if "SLURM_ARRAY_TASK_ID" in env:
            task, count = _env_int(env, "SLURM_ARRAY_TASK_ID"), _env_int(env, "SLURM_ARRAY_TASK_COUNT")
            first, step = _env_int(env, "SLURM_ARRAY_TASK_MIN", 0), _env_int(env, "SLURM_ARRAY_TASK_STEP", 1)
            if step < 1 or (task - first) % step:
                raise ValueError(f"SLURM_ARRAY_TASK_ID={task} is not on the array MIN={first} + k * STEP={step}")
            parts.append(((task - first) // step, count))
            names.append(f"Slurm array task {task}")
        if "WORLD_SIZE" in env or "RANK" in env:
            parts.append((_env_int(env, "RANK"), _env_int(env, "WORLD_SIZE")))
            names.append(f"torchrun rank {parts[-1][0]}/{parts[-1][1]}")
        index, count = 0, 1
        for i, n in parts:  # array task major, rank minor
            if not (n >= 1 and 0 <= i < n):
                raise ValueError(f"launcher shard {i} of {n} ({', '.join(names)}): need 0 <= index < count; "
                                 "check the launcher's variables or pass --shard I/N")
            index, count = index * n + i, count * n
        return cls(index, count), (" and ".join(names) or "no launcher")


def _env_int(env: Mapping[str, str], name: str, default: int | None = None) -> int:
    if name not in env:
        if default is None:
            raise ValueError(f"{name} is not set but its launcher's other variables are; pass --shard I/N")
        return default
    try:
        return int(env[name])
    except ValueError:
        raise ValueError(f"{name}={env[name]!r} is not an integer; pass --shard I/N") from None


def rank_device(device: torch.device, env: Mapping[str, str] | None = None) -> torch.device:
    """A torchrun rank's own GPU: cuda:LOCAL_RANK (modulo the visible GPUs) for a CUDA device
    without an index; any other device as given."""
    env = os.environ if env is None else env
    if device.type != "cuda" or device.index is not None or "LOCAL_RANK" not in env:
        return device
    return torch.device("cuda", _env_int(env, "LOCAL_RANK") % max(1, torch.cuda.device_count()))


@dataclass
class DeformReport:
    store: Path
    computed: int
    skipped_complete: int
    seconds: float


def resolve_device(device: str) -> torch.device:
    """The torch device of a --device value (`data_specs.spec.device_kind`); StageError if unusable."""
    from data_specs.spec import device_kind

    try:
        return torch.device(device_kind(device, torch.cuda.is_available()))
    except ValueError as exc:
        raise StageError(str(exc)) from None


# A `.creating-*` folder older than this is a killed run's leftover, not a shard creating the store now.
STALE_CREATION_SECONDS = 600


def remove_stale_creations(store: Path, console: Console | None = None) -> list[Path]:
    """Delete `<store>.creating-*` folders left by runs killed while creating the store."""
    now, removed = time.time(), []
    for tmp in store.parent.glob(f"{store.name}.creating-*"):
        try:
            stale = now - tmp.stat().st_mtime > STALE_CREATION_SECONDS
        except FileNotFoundError:  # a concurrent shard just renamed it into place
            continue
        if stale:
            shutil.rmtree(tmp, ignore_errors=True)
            removed.append(tmp)
    if removed and console is not None:
        console.print(f"ddk: removed {len(removed)} leftover folder(s) of killed runs: {', '.join(p.name for p in removed)}")
    return removed


def upstream_sha256(spec: Spec) -> str:
    """Fingerprint of the DDK's inputs: the normalized shapes' and the template's content hashes."""
    parts = [content_sha256(zarr.open_group(str(p), mode="r")) if p.exists() else ""
             for p in (spec.normalized_store, spec.template_store)]
    return hashlib.sha256("|".join(parts).encode()).hexdigest()


def open_or_create_store(spec: Spec, force: bool, console: Console) -> zarr.Group:
    store = spec.trajectory_store
    sha = spec.precompute_sha256()
    if store.parent.exists():
        remove_stale_creations(store, console)
    if store.exists():
        try:
            info = validate_store(store, check_values=False)
        except StoreError as exc:
            if not force:
                raise StageError(f"{exc}\n(use --force to discard it and start again)") from exc
            info = None
        upstream = upstream_sha256(spec)
        if info is not None and info.spec_sha256 == sha and not force:
            recorded = zarr.open_group(str(store), mode="r").attrs.get("upstream_sha256")
            if recorded is None or recorded == upstream:  # stores before provenance: trusted as before
                if spec.normalized_store.exists():
                    read_normalized(spec)  # nor may the source files have changed since
                if info.quantum_bits != spec.ddk.store_quantum_bits:
                    console.print(f"ddk: {store} keeps the precision it was created with "
                                  f"({'lossless' if not info.quantum_bits else f'quantum_bits {info.quantum_bits}'}); "
                                  f"--force rebuilds it at store_quantum_bits = {spec.ddk.store_quantum_bits}",
                                  soft_wrap=True)
                return zarr.open_group(str(store), mode="r+")
            missing = [(p, stage) for p, stage in ((spec.normalized_store, "normalize"), (spec.template_store, "template"))
                       if not p.exists()]
            if missing:
                path, stage = missing[0]
                raise StageError(
                    f"{store}: its input {path} is missing, so its {info.n_complete} finished shapes cannot be checked "
                    f"against it. Rebuild it with `ddm-pipeline {stage} {spec.path or 'SPEC'}` (it is deterministic: "
                    f"the same spec and sources make the same store), then rerun this stage")
            raise StageError(
                f"{store}: its inputs changed since it was written (the normalized shapes or the template "
                f"differ); its {info.n_complete} finished shapes are of the old inputs. Rebuild it with "
                f"`ddm-pipeline ddk {spec.path or 'SPEC'} --force` (or `precompute --force`)")
        if info is not None and info.spec_sha256 != sha and not force:
            raise StageError(
                f"{store}: written by another spec (spec hash {info.spec_sha256[:12]}, this spec {sha[:12]}); "
                f"its {info.n_complete} finished shapes would not match. Use another [experiment].output, "
                f"or --force to discard the store and recompute"
            )
        console.print(f"[yellow]ddk --force: discarding {store}")
        shutil.rmtree(store)
    norm = read_normalized(spec)
    tmpl = read_template(spec)
    tmp = store.with_name(f"{store.name}.creating-{uuid.uuid4().hex[:8]}")
    created = create_store(
        tmp, task=spec.experiment.task, template_vertices=tmpl.vertices, template_faces=tmpl.faces,
        target_points=np.asarray(norm["points"][:]), target_normals=np.asarray(norm["normals"][:]),
        shape_id=list(norm["shape_id"][:]), source_path=list(norm["source_path"][:]),
        source_sha256=list(norm["source_sha256"][:]), split=np.asarray(norm["split"][:]),
        steps=spec.ddk.steps, interval=spec.ddk.interval, normalization=spec.normalize.convention,
        spec=spec.to_dict(), spec_sha256=sha, pipeline_version=pipeline_version(),
        quantum_bits=spec.ddk.store_quantum_bits,
    )
    created.attrs["upstream_sha256"] = upstream_sha256(spec)  # provenance: what the shapes were made from
    try:
        os.rename(tmp, store)  # atomic; fails if a concurrent shard created it first
    except OSError:
        shutil.rmtree(tmp, ignore_errors=True)
        if not store.exists():
            raise
    return zarr.open_group(str(store), mode="r+")


def plan_work(n_shapes: int, batch_size: int, shard: Shard, complete: np.ndarray,
              limit: int = 0) -> tuple[list[int], list[tuple[int, list[int]]]]:
    """Which batches shard I/N owns (b % N == I, batch b = shapes [b*B, (b+1)*B)), and of them
    (batch, shapes still to compute) in order, cut after `limit` shapes in all (0 = no limit)."""
    B = batch_size
    batches = [b for b in range((n_shapes + B - 1) // B) if b % shard.count == shard.index]
    todo = [(b, [s for s in range(b * B, min(n_shapes, (b + 1) * B)) if not complete[s]]) for b in batches]
    todo = [(b, pending) for b, pending in todo if pending]
    if limit:
        kept, total = [], 0
        for b, pending in todo:
            if total >= limit:
                break
            kept.append((b, pending[: limit - total]))
            total += len(kept[-1][1])
        todo = kept
    return batches, todo


def run_ddk(
    spec: Spec,
    shard: Shard = Shard(),
    resume: bool = True,
    limit: int = 0,
    device: str = "auto",
    workers: int = 1,
    force: bool = False,
    console: Console | None = None,
    redo: tuple[str, ...] = (),
) -> DeformReport:
    """Deform the template toward the shapes of `shard` that are not complete; `redo`: shape ids
    (or indices) to recompute although complete (a damaged chunk), the others are kept."""
    console = console or Console()
    dev = rank_device(resolve_device(device))
    torch.set_num_threads(max(1, workers))
    group = open_or_create_store(spec, force, console)
    S = int(group.attrs["n_shapes"])
    if redo:
        _mark_for_redo(group, redo, console)
    complete = np.asarray(group["complete"][:], dtype=bool)
    if not resume:
        complete[:] = False
    B = spec.ddk.batch_size
    batches, todo = plan_work(S, B, shard, complete, limit)
    n_todo = sum(len(p) for _, p in todo)
    n_mine = sum(min(S, (b + 1) * B) - b * B for b in batches)
    console.print(f"ddk: {spec.trajectory_store}: shard {shard.index}/{shard.count} owns {n_mine} of {S} shapes, "
                  f"{n_mine - n_todo if not limit else 'some'} already complete, {n_todo} to compute on {dev}")
    t0 = time.perf_counter()
    kernel = _kernel(group, spec, dev, workers)
    shape_ids = list(group["shape_id"][:])
    meshes = target_meshes(spec) if (spec.ddk.coarse_to_fine_levels or spec.ddk.retries) and todo else None
    retry = Retries(group, spec, dev, workers, meshes, kernel) if spec.ddk.retries and todo else None
    checked_grid = False
    with progress_bar(console) as bar:
        task = bar.add_task("ddk", total=n_todo)
        for b, pending in todo:
            members = list(range(b * B, min(S, (b + 1) * B)))
            # The whole batch is recomputed (fixed composition); only pending shapes are written.
            # With a limit, compute only what is written (trajectories don't depend on the batch).
            members = pending if limit else members
            points = _rows(group["target_points"], members)
            # the normal term, and the ARAP solver's point-to-plane pull and normal-weighted matches
            normals = _rows(group["target_normals"], members) if _needs_normals(spec) else None
            seeds = [shape_seed(spec.experiment.seed, shape_ids[m]) for m in members]
            cut_normals = (_rows(group["target_normals"], members) if normals is None and spec.ddk.coarse_to_fine_inside
                           else normals)  # the cut to the target's inside needs them
            levels = (coarse_to_fine_targets(spec, meshes, members, seeds, points.shape[1], dev, points, cut_normals)
                      if spec.ddk.coarse_to_fine_levels else None)
            result = kernel.run(points.to(dev), None if normals is None else normals.to(dev), seeds, levels=levels)
            frames = result.frames.cpu().numpy()
            chamfer = result.final_chamfer.cpu().numpy()
            runs = np.zeros(len(members), np.uint8)
            if retry is not None:
                runs = retry.improve(frames, chamfer, members, pending, points, levels, console)
            if not checked_grid:  # the first batch tells: a spec's trajectories all move alike
                _warn_if_quantum_too_coarse(frames, int(group.attrs.get("coordinate_quantum_bits", 0)), console)
                checked_grid = True
            for row, m in enumerate(members):
                if m in pending:
                    write_shape(group, m, frames[row], float(chamfer[row]), int(runs[row]))
                    bar.advance(task)
    seconds = time.perf_counter() - t0
    console.print(f"ddk: wrote {n_todo} shapes in {seconds:.1f} s -> {spec.trajectory_store}")
    return DeformReport(spec.trajectory_store, n_todo, n_mine - n_todo, seconds)


class Retries:
    """``[ddk] retry_with`` and ``retry_seeds``: the shapes of a batch whose first run misses a goal
    (:mod:`pipeline.retry`) are run again, with the retry's kernel, then with both kernels on other
    noise seeds, until a run misses none; the run that misses the fewest goals, by the least, is
    kept (the earliest on a full tie). A diverged first run misses every goal, so a try may rescue it."""

    def __init__(self, group: zarr.Group, spec: Spec, dev: torch.device, workers: int, meshes: zarr.Group,
                 first: DeformationKernel):
        self.faces = np.asarray(group["template_faces"][:], np.int64)
        if self.faces.size == 0:
            raise StageError(f"ddk: [ddk] retry_with and retry_seeds judge the final meshes, but {spec.trajectory_store}'s "
                             f"template is a point cloud; use template.kind = sphere/given or set retry_with = [] and "
                             f"retry_seeds = 0")
        self.spec = spec
        retry_spec = (dataclasses.replace(spec, ddk=spec.ddk.retry_section(f"{spec.path or 'spec'}: [ddk]"))
                      if spec.ddk.retry_with else None)
        # (spec, kernel) by kernel_run's low bit: 0 the spec's own, 1 its retry
        self.kernels = {0: (spec, first)}
        if retry_spec is not None:
            self.kernels[1] = (retry_spec, _kernel(group, retry_spec, dev, workers))
        # the tries after the first run, in order: (kernel, noise restart)
        self.tries = ([(1, 0)] if retry_spec is not None else []) + [
            (r, k) for k in range(1, spec.ddk.retry_seeds + 1) for r in sorted(self.kernels)]
        self.dev, self.meshes, self.goals = dev, meshes, Goals.from_section(spec.ddk)
        self.template = np.asarray(group["template_vertices"][:], np.float64)
        self.targets = group["target_points"], group["target_normals"]
        self.shape_ids = list(group["shape_id"][:])

    def _verdict(self, vertices: np.ndarray, m: int, known: dict[int, tuple]):
        """Store row m's final mesh `vertices` against its target. `known` keeps, per row, the
        target's samples, normals, mesh and target_reference, read and computed once for all the
        row's tries (the reference samples the mesh and tests its self-intersections)."""
        if m not in known:
            points, normals = (np.asarray(a[m], np.float64) for a in self.targets)
            mesh = _mesh_of(self.meshes, m, self.spec)
            known[m] = (points, normals, mesh, target_reference(mesh[0], mesh[1], points, len(self.template), seed=m))
        points, normals, mesh, reference = known[m]
        return judge(vertices, self.faces, self.template, points, normals, mesh, m, self.goals, reference=reference)

    def seed(self, m: int, restart: int) -> int:
        """The noise seed of store row m on noise restart `restart` (0: the shape's own)."""
        shape_id = self.shape_ids[m]
        return shape_seed(self.spec.experiment.seed, shape_id if restart == 0 else f"{shape_id}#{restart}")

    def improve(self, frames: np.ndarray, chamfer: np.ndarray, members: list[int], pending: list[int],
                points: torch.Tensor, levels: tuple[torch.Tensor, torch.Tensor] | None, console: Console) -> np.ndarray:
        """Replace, in place, the frames (B, K, V, 3) and final chamfers (B,) of the pending members
        whose first run misses a goal by a later try's where it misses fewer, or as many by less
        (:func:`pipeline.retry.keep_retry`); (B,) uint8, the kept
        try's kernel_run (2 x noise restart + 1 for the retry's kernel; 0 = the first run)."""
        runs = np.zeros(len(members), np.uint8)
        known: dict[int, tuple] = {}  # the batch's targets, for _verdict
        best = {row: self._verdict(frames[row, 0], m, known) for row, m in enumerate(members) if m in pending}
        for row, verdict in best.items():
            if verdict.missed:
                console.print(f"ddk: {self.shape_ids[members[row]]}: first run {verdict.summary()}, misses "
                              f"{', '.join(verdict.missed)}")
        if not any(verdict.missed for verdict in best.values()):
            return runs
        all_normals = _rows(self.targets[1], members)
        for which, restart in self.tries:
            rows = [row for row, verdict in best.items() if verdict.missed]
            if not rows:
                break
            spec, kernel = self.kernels[which]
            seeds = [self.seed(members[r], restart) for r in rows]
            if levels is not None and restart == 0 and all(
                    getattr(spec.ddk, f) == getattr(self.spec.ddk, f) for f in CTF_FIELDS):
                run_levels = tuple(a[rows] for a in levels)  # the first run's own
            elif spec.ddk.coarse_to_fine_levels:
                run_levels = coarse_to_fine_targets(spec, self.meshes, [members[r] for r in rows], seeds, points.shape[1],
                                                    self.dev, points[rows], all_normals[rows])
            else:
                run_levels = None
            normals = all_normals[rows].to(self.dev) if _needs_normals(spec) else None
            result = kernel.run(points[rows].to(self.dev), normals, seeds, levels=run_levels)
            again = result.frames.cpu().numpy()
            label = run_label(2 * restart + which)
            for k, row in enumerate(rows):
                verdict = self._verdict(again[k, 0], members[row], known)
                kept = keep_retry(best[row], verdict)
                console.print(f"ddk: {self.shape_ids[members[row]]}: {label} {verdict.summary()}, misses "
                              f"{', '.join(verdict.missed) or 'none'}: {'kept' if kept else 'dropped'}")
                if kept:
                    best[row] = verdict
                    frames[row] = again[k]
                    chamfer[row] = float(result.final_chamfer[k])
                    runs[row] = 2 * restart + which
        return runs


CTF_FIELDS = tuple(f for f in DDKSection.__dataclass_fields__ if f.startswith("coarse_to_fine"))


def _needs_normals(spec: Spec) -> bool:
    """Whether a spec's kernel reads the target normals (the normal term, the face kernel, the
    unzipping of webs)."""
    return spec.ddk.lambda_n > 0 or spec.ddk.solver == "arap" or spec.ddk.unzip_step > 0


def _warn_if_quantum_too_coarse(frames: np.ndarray, quantum_bits: int, console: Console) -> bool:
    """Say so when the store's grid is coarser than the motion between kept frames: then most
    stored steps are zero and the trajectory a staircase (a face with every step kept). True if said."""
    if quantum_bits <= 0 or frames.shape[1] < 2:
        return False
    zero = float((np.diff(snap_to_quantum(frames, quantum_bits), axis=1) == 0).mean())
    if zero <= 0.5:
        return False
    console.print(f"[yellow]ddk: {zero:.0%} of the coordinate steps between kept frames round to zero at "
                  f"store_quantum_bits = {quantum_bits} (a grid of {2.0 ** -quantum_bits:.2g}): the stored trajectories "
                  f"are staircases. Set [ddk] store_quantum_bits = 0 (lossless) or higher, and rebuild with --force",
                  soft_wrap=True)
    return True


def _mark_for_redo(group: zarr.Group, redo: tuple[str, ...], console: Console) -> None:
    """Clear the completion flag of the shapes `redo` names (ids or indices); unknown names fail."""
    ids = [str(i) for i in group["shape_id"][:]]
    index = {sid: i for i, sid in enumerate(ids)}
    picked = []
    for name in redo:
        if name in index:
            picked.append(index[name])
        elif name.isdigit() and int(name) < len(ids):
            picked.append(int(name))
        else:
            raise StageError(f"ddk --redo: no shape {name!r} in {group.store}; shape ids start {ids[:5]} (an index works too)")
    for i in sorted(set(picked)):
        group["complete"][i] = False
    console.print(f"ddk: recomputing {len(set(picked))} shape(s) on request: {', '.join(ids[i] for i in sorted(set(picked)))}")


def _rows(array: zarr.Array, members: list[int]) -> torch.Tensor:
    """Rows `members` (sorted) of a per-shape array, read as one contiguous slice."""
    block = np.asarray(array[members[0] : members[-1] + 1])
    return torch.from_numpy(block[np.asarray(members) - members[0]])


def coarse_to_fine_targets(spec: Spec, meshes: zarr.Group | None, members: list[int], seeds: list[int], n_points: int,
                           dev: torch.device, points: torch.Tensor | None = None,
                           normals: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The `levels` argument of `DeformationKernel.run` for store rows `members` (their noise
    seeds seed the level samples): points and normals (B, coarse_to_fine_levels, n_points, 3).
    meshes: `target_meshes(spec)`, or None to read it here. With `[ddk] coarse_to_fine_inside`
    the members' target points and normals (B, M, 3) are needed too: the first levels are cut to
    the target's inside (`pipeline.geometry.inside_out`)."""
    meshes = target_meshes(spec) if meshes is None else meshes
    c = spec.ddk
    if c.coarse_to_fine_inside and (points is None or normals is None):
        raise ValueError("coarse_to_fine_targets: [ddk] coarse_to_fine_inside needs the target points and normals")
    drawn = []
    for row, (m, seed) in enumerate(zip(members, seeds)):
        v, f = _mesh_of(meshes, m, spec)
        grown = c.coarse_to_fine_inside_kind == "grown"  # every level grown (the spec's check): no flow
        if not grown:
            flow = conformal_flow(v, f, c.coarse_to_fine_levels, c.coarse_to_fine_dt, c.coarse_to_fine_growth)
            lp, ln = level_targets(v, f, c.coarse_to_fine_levels, c.coarse_to_fine_dt, n_points, seed,
                                   c.coarse_to_fine_growth, flow=flow)
        if c.coarse_to_fine_inside:
            p, n = points[row].double().cpu().numpy(), normals[row].double().cpu().numpy()
            try:
                if grown:
                    lp, ln = (a.astype(np.float32) for a in grown_levels(p, n, v, f, c.coarse_to_fine_levels,
                                                                         n_points, seed))
                else:
                    lp, ln = inside_out_levels(lp, ln, flow[:0:-1], f, p, n, v, c.coarse_to_fine_inside, seed)
            except ValueError as exc:
                raise StageError(f"ddk: shape {m} of {spec.normalized_store}: its levels cannot be cut to its inside "
                                 f"({exc}); check that its mesh is closed with outward faces, or set "
                                 f"[ddk] coarse_to_fine_inside = 0 in {spec.path or 'the spec'}") from exc
        drawn.append((lp, ln))
    return tuple(torch.from_numpy(np.stack(a)).to(dev) for a in zip(*drawn))


def target_meshes(spec: Spec) -> zarr.Group:
    """The normalised target meshes that coarse_to_fine_levels smooths and retry_with / retry_seeds
    judge against (normalized.zarr/meshes); `read_normalized` names a missing or stale store and
    the command that rebuilds it."""
    norm = read_normalized(spec)
    if "meshes" not in norm:
        field, use = (("coarse_to_fine_levels", "smooths") if spec.ddk.coarse_to_fine_levels else
                      ("retry_with" if spec.ddk.retry_with else "retry_seeds", "judges the final meshes against"))
        off = "coarse_to_fine_levels = 0" if field == "coarse_to_fine_levels" else "retry_with = [] and retry_seeds = 0"
        raise StageError(f"ddk: [ddk] {field} {use} the target meshes, but {spec.normalized_store} "
                         f"holds point clouds only; set {off} for this source")
    return norm["meshes"]


def _mesh_of(meshes: zarr.Group, m: int, spec: Spec) -> tuple[np.ndarray, np.ndarray]:
    if str(m) not in meshes:
        raise StageError(f"ddk: {spec.normalized_store} keeps no mesh of shape {m}; rebuild it with "
                         f"`ddm-pipeline normalize {spec.path or 'SPEC'} --force`")
    return np.asarray(meshes[str(m)]["vertices"][:], np.float64), np.asarray(meshes[str(m)]["faces"][:], np.int64)


def _kernel(group: zarr.Group, spec: Spec, dev: torch.device, workers: int) -> DeformationKernel:
    template = torch.tensor(np.asarray(group["template_vertices"][:]), device=dev)
    faces = np.asarray(group["template_faces"][:])
    cfg = DDKConfig.from_section(spec.ddk, workers=workers)
    topo = topology_from_faces(faces, template.shape[0]) if cfg.uses_mesh else None
    if cfg.uses_mesh and faces.size == 0:
        raise StageError("ddk: lambda_e/lambda_n/lambda_l, solver 'arap' and tangential_smoothing "
                         "need a mesh template; use template.kind = sphere/given or set them to 0")
    basis = read_template(spec).basis if spec.template.basis else None  # [template] basis: the rig's shapes
    return DeformationKernel(cfg, template, topo,
                             basis=None if basis is None else torch.tensor(basis, device=dev))


def run_ddk_jobs(spec: Spec, jobs: int, device: str = "auto", workers: int = 1, force: bool = False,
                 console: Console | None = None) -> DeformReport:
    """`run_ddk` as `jobs` processes, shard i/jobs each, into the one store.

    The store is created (or, with `force`, rebuilt) here first, so the shards only add shapes.
    Shard 0 runs in this process with its progress bar; the others are `ddm-pipeline ddk --shard`
    child processes whose output goes to OUTPUT/ddk_shard_I.log.  A failed shard is reported with
    its log; the shapes every shard completed stay in the store (rerun to finish).
    """
    import subprocess
    import sys

    console = console or Console()
    if jobs <= 1:
        return run_ddk(spec, Shard(), device=device, workers=workers, force=force, console=console)
    if not spec.path:
        raise ValueError("--jobs needs a spec loaded from a file (the shards reload it)")
    if load_spec(spec.path) != spec:  # a spec changed in code (Spec.replace): the shards would run the file's
        raise ValueError(f"--jobs: the shards reload {spec.path}, and the spec to run differs from it (changed after "
                         f"loading); write it to a file first (Path(...).write_text(spec.to_toml())) or run one job")
    open_or_create_store(spec, force, console)
    logs, children = [], []
    for i in range(1, jobs):
        log = spec.output_dir / f"ddk_shard_{i}.log"
        logs.append(log)
        cmd = [sys.executable, "-m", "pipeline", "ddk", str(spec.path), "--shard", f"{i}/{jobs}", "--device", device,
               "--workers", str(workers)]
        with log.open("w") as f:
            children.append(subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT))
    console.print(f"ddk: {jobs} processes (shards 1..{jobs - 1} log to {spec.output_dir}/ddk_shard_I.log)")
    try:
        report = run_ddk(spec, Shard(0, jobs), device=device, workers=workers, console=console)
    finally:
        codes = [c.wait() for c in children]
    failed = [str(log) for log, code in zip(logs, codes) if code != 0]
    if failed:
        raise StoreError(f"{spec.trajectory_store}: DDK shard(s) failed, see {', '.join(failed)}; the shapes they "
                         f"completed are kept, rerun the same command to finish")
    info = validate_store(spec.trajectory_store, check_values=False)
    computed = info.n_complete - report.skipped_complete
    return DeformReport(spec.trajectory_store, computed, report.skipped_complete, report.seconds)
