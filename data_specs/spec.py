"""Experiment specs: one declarative TOML file per experiment, loaded into frozen dataclasses.

Every section is a frozen dataclass whose fields (names, types, defaults) *are* the schema of
that section; `load_spec` rejects unknown fields and wrong types with a `SpecError` that names
the file, the section and the field.  See `data_specs/README.md` for what each field means.

Only numpy-free standard library code lives here so that both `pipeline` and `trainer` can
import it cheaply.
"""

from __future__ import annotations

import dataclasses
import math
import hashlib
import json
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .store import MAX_QUANTUM_BITS

# re-exported: callers name them data_specs.spec.X
from .choices import (  # noqa: F401
    TASKS, NORMALIZATIONS, SAMPLINGS, TEMPLATE_KINDS, LAPLACIAN_REFERENCES, TANGENTIAL_WEIGHTS, SURFACE_QUADRATURES, INSIDE_KINDS, DDK_SOLVERS,
    MODEL_SIZES, CONDITIONINGS, PRIORS, KERNELS, STEP_SAMPLINGS, TARGETS, DATA_END_INPUTS,
    LATENT_PATHWAYS, LATENT_CODES, POINT_ENCODINGS, LATENT_SCHEDULES, DEVICES, METRIC_NORMALIZATIONS, JSD_MODES,
    EMD_MODES, device_kind,
)


class SpecError(ValueError):
    """A spec file is malformed: the message names the file, the section and the field."""


@dataclass(frozen=True)
class ExperimentSection:
    name: str = "experiment"
    task: str = "pointcloud"
    seed: int = 0
    output: str = "runs/experiment"

    def check(self, where: str) -> None:
        _choice(where, "task", self.task, TASKS)
        _nonempty(where, "name", self.name)
        _nonempty(where, "output", self.output)


@dataclass(frozen=True)
class SourceSection:
    path: str = "synthetic:blobs"
    count: int = 0
    split_file: str = ""
    split_fractions: tuple[float, float, float] = (0.8, 0.1, 0.1)

    def check(self, where: str) -> None:
        _nonempty(where, "path", self.path)
        _at_least(where, "count", self.count, 0)
        if len(self.split_fractions) != 3 or any(f < 0 for f in self.split_fractions):
            raise SpecError(f"{where}.split_fractions: expected three non-negative numbers (train, val, test), got {list(self.split_fractions)}")
        if abs(sum(self.split_fractions) - 1.0) > 1e-6:
            raise SpecError(f"{where}.split_fractions: must sum to 1, got {sum(self.split_fractions):g}")

    @property
    def is_synthetic(self) -> bool:
        return self.path.startswith("synthetic:")


@dataclass(frozen=True)
class NormalizeSection:
    convention: str = "unit_bbox"
    n_points: int = 2048
    sampling: str = "montecarlo"
    max_faces: int = 10000
    shared: bool = False

    def check(self, where: str) -> None:
        _choice(where, "convention", self.convention, NORMALIZATIONS)
        _choice(where, "sampling", self.sampling, SAMPLINGS)
        _at_least(where, "n_points", self.n_points, 16)
        _at_least(where, "max_faces", self.max_faces, 4)


@dataclass(frozen=True)
class TemplateSection:
    kind: str = "average"
    n_vertices: int = 2048
    path: str = ""
    gaussian_std: float = 0.2
    average_steps: int = 2000
    average_batch: int = 8
    average_lambda_p: float = 0.01
    average_eta: float = 1.0
    # kind = "given": a shape basis (a rig's blendshapes), meshes with the template's vertices and
    # faces, as file patterns (globs, relative to the run directory); the face kernel fits their
    # combination to each target and keeps its motion along the skin ([ddk] basis_iterations)
    basis: tuple[str, ...] = ()
    basis_exclude: tuple[str, ...] = ()  # file-name patterns left out of `basis` (e.g. "combo_*")

    def check(self, where: str) -> None:
        _choice(where, "kind", self.kind, TEMPLATE_KINDS)
        if self.basis and self.kind != "given":
            raise SpecError(f"{where}.basis: a shape basis deforms a given template (kind = 'given'), got "
                            f"kind = {self.kind!r}; remove basis or set kind = 'given' and path")
        if self.basis_exclude and not self.basis:
            raise SpecError(f"{where}.basis_exclude: set without basis; remove it or add basis = [\"DIR/*.obj\"]")
        _at_least(where, "n_vertices", self.n_vertices, 4)
        if self.kind == "given" and not self.path:
            raise SpecError(f"{where}.path: required when kind = 'given' (a mesh file, e.g. the neutral face)")
        _positive(where, "gaussian_std", self.gaussian_std)
        _at_least(where, "average_steps", self.average_steps, 1)
        _at_least(where, "average_batch", self.average_batch, 1)


@dataclass(frozen=True)
class DDKSection:
    steps: int = 500
    interval: int = 50
    eta: float = 1.0
    lambda_c: float = 1.0
    lambda_e: float = 0.0
    lambda_n: float = 0.0
    lambda_l: float = 0.0
    lambda_p: float = 0.01
    potential_k: int = 8
    relaxation_steps: float = 0.0
    noise_std_start: float = 1e-4
    noise_std_end: float = 0.0
    laplacian_reference: str = "previous"
    solver: str = "gradient"
    arap_weight_start: float = 100.0
    arap_weight_end: float = 1.0
    point_to_plane: float = 0.5
    reverse_weight: float = 0.1
    smoothing_passes: int = 0
    smoothing_passes_end: int = 0
    smoothing_k: int = 8
    # Mesh templates: after each step every vertex moves this fraction of its umbrella vector's
    # tangential part (evens out the vertex spacing along the surface; 0 = off, the paper's kernel),
    # linear from the first value at the template to the second at the last step
    tangential_smoothing: float = 0.0
    tangential_smoothing_end: float = 0.0
    # the umbrella's neighbours weighted equally ("uniform": even edge lengths) or by their vertex
    # areas ("area": vertices drawn toward sparse parts, even area per vertex; a closer fit to thin
    # parts and detail, more folds: data_specs/README.md, "Sphere to mesh, area-weighted relaxation")
    tangential_weights: str = "uniform"
    # tangential_weights = "feature": the vertex areas times (cap / s)^2, s the feature size of the
    # target at each vertex's nearest sample (the distance to the nearest sample facing against it:
    # the far side of a thin part, or the part across a narrow gap), clipped to [cap / sqrt(ratio), cap]:
    # up to `ratio` times the vertex density where the target is thin; the ratio falls linearly to 1
    # (the "area" weights) at feature_density_fraction of the steps (data_specs/README.md, "Sphere
    # to mesh, feature-weighted relaxation")
    feature_size_cap: float = 0.15
    feature_density_ratio: float = 9.0
    feature_density_fraction: float = 0.3
    # Mesh templates: weight of the chamfer's forward half measured on surface_samples x V points
    # drawn over the faces each step (as PyTorch3D's mesh fitting measures it), on top of the vertex
    # term (0 = off, the paper's kernel as this project computes it): big faces off the target
    # (webs) are pulled in (data_specs/README.md, "Sphere to mesh, surface samples")
    lambda_s: float = 0.0
    surface_samples: float = 2.0
    # ... held off (0) over this share of the steps, full after: the pull on the early ball of a
    # grown run can split it open (data_specs/README.md, "Sphere to mesh, surface samples")
    lambda_s_start_fraction: float = 0.0
    # where the surface is measured: "random" (surface_samples x V points drawn each step, faces in
    # proportion to area) or "centroids" (each face's centroid, its pull weighted by the face's
    # area: no sampling noise, and the nearest target points come from Verlet lists)
    surface_quadrature: str = "random"
    # Mesh templates: weight of the chamfer's reverse half measured on the faces: each target point
    # also pulls its nearest face (at its centroid), each corner by a third, toward the final
    # target only (after any coarse-to-fine levels); 0 = off. A point at a hoof or a horn tip pulls
    # the tip's faces, not one vertex into a spike (data_specs/README.md, "Sphere to mesh, faces
    # pulled by the target")
    lambda_s_reverse: float = 0.0
    # Mesh templates: a face whose normal turns against its normal before the step has its
    # vertices' step halved, up to this many times, then undone (0 = off, the paper's kernel): no
    # face turns over within a step (data_specs/README.md, "Sphere to mesh, steps that turn no face over")
    orientation_backtracks: int = 0
    # Mesh templates: the edge term's weight on an edge with an end off the current target (farther
    # than 2 sample spacings from its nearest target point, fully off beyond 4, linear between) is
    # lambda_e times this (1 = lambda_e everywhere, the paper's kernel): a sheet that no target
    # point holds is under less tension (data_specs/README.md, "Sphere to mesh on thin parts")
    lambda_e_off_target: float = 1.0
    # Mesh templates: every transport_every steps (0 = off, the paper's kernel), from step
    # TRANSPORT_START on and over the first transport_until of the steps, the vertices also flow
    # along the surface toward where they are too sparse, by the gradient of one potential solved
    # over the whole mesh (pipeline/geometry/transport.py): a growing limb gets its vertices from the
    # whole body, not only from around its root. transport_step: the largest move, in the vertex's
    # mean edge lengths, at the first step, falling linearly to 0 at transport_until
    # (data_specs/README.md, "Sphere to mesh, vertices carried into the limbs")
    transport_every: int = 0
    transport_step: float = 0.1
    transport_until: float = 0.4
    # Mesh templates: over the first unzip_until of the steps, the ends of every edge that bridges
    # a gap of the target (its ends' nearest samples on two parts with empty space between them)
    # slide unzip_step sample spacings per step along the surface toward the body, down the
    # distance through the target's inside (pipeline/geometry/unzip.py; 0 = off, the paper's
    # kernel): the web between two limbs close together is pulled up to the crotch
    # (data_specs/README.md, "Sphere to mesh, webs unzipped")
    unzip_step: float = 0.0
    unzip_until: float = 0.8
    # ... an edge bridges only where the midpoint of its ends' nearest samples lies more than
    # unzip_gap sample spacings in front of the target: the narrower creases (an arm against the
    # body) are left alone (4, against 2: cheburashka 1.35% -> 0.17% inverted, the cow's fit 1.83x -> 1.46x)
    unzip_gap: float = 4.0
    # With unzip_step > 0 and transport_every > 0: the ends of the bridging edges and the vertices
    # within two edges of them neither ask the transport for vertices nor give them, so the web's
    # stretched faces do not draw vertices back into the gap (the deer, seed 0: 2.52x -> 1.86x)
    transport_hold_webs: bool = False
    # Mesh templates: "FIELD = VALUE" overrides of this section (TOML values, e.g. "unzip_step = 1.0")
    # for a second run of the kernel on a shape whose first run misses one of the goals below; the
    # run that misses fewer is kept, the first on a tie (() = off). The goals: inverted faces (turned
    # against the nearest target normal) at most retry_inverted_above, chamfer at most
    # retry_chamfer_above times the target's sampling floor, the area off the target (4 sample
    # spacings from every target point: webs, membranes) at most retry_off_target_above, and no more
    # self-intersecting faces than the target's own (pipeline/retry.py, data_specs/README.md,
    # "One kernel for all ten")
    retry_with: tuple[str, ...] = ()
    # ... and while a shape still misses a goal, both kernels (the section's, then the retry's) run
    # again on another noise seed (and level samples), up to this many times (0 = none)
    retry_seeds: int = 0
    retry_inverted_above: float = 0.01
    retry_chamfer_above: float = 2.0
    retry_off_target_above: float = 0.02
    # Mesh targets: deform toward this many levels of the target's conformalized mean-curvature
    # flow first (roundest first; flow step k has time step coarse_to_fine_dt * growth^k at unit
    # area), one after another over the first coarse_to_fine_fraction of the steps, then toward
    # the target (0 = off)
    coarse_to_fine_levels: int = 0
    coarse_to_fine_dt: float = 0.0025
    coarse_to_fine_growth: float = 1.0
    coarse_to_fine_fraction: float = 0.6
    # Mesh targets: the first this many of those levels (roundest first) are cut to the part
    # inside the target, and the first of them is a ball inside the target: the sphere shrinks
    # into the target and grows out into each limb separately, so no curtain spans the gap
    # between two legs (0 = off: every level is wrapped from outside)
    coarse_to_fine_inside: int = 0
    # what those rows are: "flow" (the flow's levels cut to the target's inside and to a growing
    # ball) or "grown" (the target's inside grown from a point deep in it by distance inside it,
    # the last row the whole target: every level is grown, and the flow is not computed)
    coarse_to_fine_inside_kind: str = "flow"
    # Mesh templates: every untangle_every steps, and after the last, the vertices of the faces
    # that intersect other faces (and their one-ring) move half way to their neighbours' mean, a
    # fold flattening within a few such passes (0 = off, the paper's kernel)
    untangle_every: int = 0
    # solver "arap": correspondences are nearest in (position, normal_weight * unit normal), the
    # vertex normals against the target normals; linear from the first value to the second (0 = by
    # position only)
    normal_weight: float = 0.0
    normal_weight_end: float = 0.0
    # solver "arap", open templates (a face mask): the template's border vertices are also pulled
    # onto the target's border, found in its samples (outline, mouth and eye openings), with this
    # weight (0 = off); each target border point pulls its nearest border vertex with
    # border_reverse_weight times that
    border_weight: float = 0.0
    border_reverse_weight: float = 3.0
    # solver "arap" with a [template] basis: iterations of its fit to each target (0 = not fitted),
    # the weight of the normals in its matches (as normal_weight: lower, since the fit moves a
    # whole shape at once and a strong normal weight holds it at the template's side), and the
    # bounds of its weights (a rig's blendshape weights lie in [0, 1])
    basis_iterations: int = 30
    basis_restarts: int = 3  # more fits, from the single basis shapes nearest the samples; the nearest fit is kept
    basis_normal_weight: float = 0.005
    basis_weight_min: float = 0.0
    basis_weight_max: float = 1.0
    # every vertex is also pulled toward its place in the basis' fit with this weight (the chamfer
    # anchors weigh at least 1): the fit says where along the skin a vertex goes, the samples do not
    basis_anchor_weight: float = 20.0
    # a fit farther from the samples than this many times the sampling floor (the template against
    # its own samples) is not used: the basis does not describe that target
    basis_max_chamfer_to_floor: float = 1.25
    # a used fit's self-intersecting faces smoothed away, up to this many untangling passes
    # (pipeline.geometry.untangle), before it becomes the reference (0 = off): a fit crosses
    # itself where the rig's weights are slightly off near lips and eyelids that nearly touch
    basis_untangle_passes: int = 0
    # those passes turn no face against its orientation in the fit (a pass that would has that
    # face's moves halved, then undone): the rig rolls the lips fully over, and the plain
    # umbrella unrolls them (false = the passes as first shipped)
    basis_untangle_keep_orientation: bool = False
    # the reference (and the pull toward it) moves from the template to the fit along the rig's
    # own blend, t + s (fit - t), s rising linearly to 1 over this fraction of the steps (0 = the
    # fit from the first step): the motion spread over the trajectory instead of front-loaded
    basis_ramp_fraction: float = 0.0
    batch_size: int = 16
    # Stored coordinates are multiples of 2^-bits (max error 2^-(bits+1)); 0 = lossless float32
    store_quantum_bits: int = 13

    def check(self, where: str) -> None:
        _at_least(where, "steps", self.steps, 1)
        _at_least(where, "store_quantum_bits", self.store_quantum_bits, 0)
        if self.store_quantum_bits > MAX_QUANTUM_BITS:
            raise SpecError(f"{where}.store_quantum_bits: at most {MAX_QUANTUM_BITS} (2^-20 is below float32's resolution at 1), "
                            f"got {self.store_quantum_bits}; 0 stores lossless float32")
        _at_least(where, "smoothing_passes", self.smoothing_passes, 0)
        _at_least(where, "smoothing_passes_end", self.smoothing_passes_end, 0)
        _at_least(where, "smoothing_k", self.smoothing_k, 1)
        for name in ("tangential_smoothing", "tangential_smoothing_end"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise SpecError(f"{where}.{name}: the fraction of the umbrella vector's tangential part a "
                                f"vertex moves per step must lie in [0, 1] (0 = off), got {getattr(self, name)}")
        if not 0.0 <= self.lambda_e_off_target <= 1.0:
            raise SpecError(f"{where}.lambda_e_off_target: the factor on lambda_e where an edge leaves the target "
                            f"must lie in [0, 1] (1 = off), got {self.lambda_e_off_target}")
        _at_least(where, "transport_every", self.transport_every, 0)
        if not 0.0 < self.transport_step <= 1.0:
            raise SpecError(f"{where}.transport_step: the largest transport move, in the vertex's mean edge lengths, "
                            f"must lie in (0, 1], got {self.transport_step}")
        if not 0.0 < self.transport_until <= 1.0:
            raise SpecError(f"{where}.transport_until: the share of the steps with the vertex transport must lie "
                            f"in (0, 1], got {self.transport_until}")
        if not (math.isfinite(self.unzip_step) and 0.0 <= self.unzip_step <= 4.0):
            raise SpecError(f"{where}.unzip_step: the slide of a bridging edge's ends, in target sample spacings "
                            f"per step, must lie in [0, 4] (0 = off), got {self.unzip_step}")
        if not (math.isfinite(self.unzip_gap) and 0.0 < self.unzip_gap <= 50.0):
            raise SpecError(f"{where}.unzip_gap: how far in front of the target a bridging edge's midpoint lies, in "
                            f"target sample spacings, must lie in (0, 50], got {self.unzip_gap}")
        if self.transport_hold_webs and not (self.unzip_step > 0 and self.transport_every > 0):
            raise SpecError(f"{where}.transport_hold_webs: holds the webs the unzipping finds out of the vertex "
                            f"transport, so it needs unzip_step > 0 and transport_every > 0 (got {self.unzip_step} "
                            f"and {self.transport_every}); set both, or set transport_hold_webs = false")
        if not 0.0 < self.unzip_until <= 1.0:
            raise SpecError(f"{where}.unzip_until: the share of the steps that unzip webs must lie in (0, 1], "
                            f"got {self.unzip_until}")
        _at_least(where, "coarse_to_fine_levels", self.coarse_to_fine_levels, 0)
        _positive(where, "coarse_to_fine_dt", self.coarse_to_fine_dt)
        _positive(where, "coarse_to_fine_growth", self.coarse_to_fine_growth)
        if not 0.0 < self.coarse_to_fine_fraction < 1.0:
            raise SpecError(f"{where}.coarse_to_fine_fraction: the share of the steps spent on the flow's levels "
                            f"before the target itself must lie in (0, 1), got {self.coarse_to_fine_fraction}")
        if self.coarse_to_fine_levels and self.steps * self.coarse_to_fine_fraction < self.coarse_to_fine_levels:
            raise SpecError(f"{where}.coarse_to_fine_levels: {self.coarse_to_fine_levels} levels need at least one step "
                            f"each, but coarse_to_fine_fraction * steps = {self.steps * self.coarse_to_fine_fraction:g}; "
                            f"use fewer levels or more steps")
        if not 0 <= self.coarse_to_fine_inside <= self.coarse_to_fine_levels:
            raise SpecError(f"{where}.coarse_to_fine_inside: the number of levels cut to the target's inside must lie "
                            f"in [0, coarse_to_fine_levels = {self.coarse_to_fine_levels}], got {self.coarse_to_fine_inside}")
        _at_least(where, "untangle_every", self.untangle_every, 0)
        _at_least(where, "normal_weight", self.normal_weight, 0.0)
        _at_least(where, "normal_weight_end", self.normal_weight_end, 0.0)
        if max(self.normal_weight, self.normal_weight_end) > 0 and self.solver != "arap":
            raise SpecError(f"{where}.normal_weight: normal-weighted correspondences are a part of solver = 'arap'; "
                            f"set normal_weight and normal_weight_end to 0 or use solver = 'arap'")
        _at_least(where, "border_weight", self.border_weight, 0.0)
        _at_least(where, "border_reverse_weight", self.border_reverse_weight, 0.0)
        _at_least(where, "basis_iterations", self.basis_iterations, 0)
        _at_least(where, "basis_restarts", self.basis_restarts, 0)
        _at_least(where, "basis_normal_weight", self.basis_normal_weight, 0.0)
        _at_least(where, "basis_anchor_weight", self.basis_anchor_weight, 0.0)
        _at_least(where, "basis_max_chamfer_to_floor", self.basis_max_chamfer_to_floor, 1.0)
        _at_least(where, "basis_untangle_passes", self.basis_untangle_passes, 0)
        if not 0.0 <= self.basis_ramp_fraction <= 1.0:
            raise SpecError(f"{where}.basis_ramp_fraction: must lie in [0, 1] (a fraction of the steps), "
                            f"got {self.basis_ramp_fraction:g}")
        if self.basis_weight_min >= self.basis_weight_max:
            raise SpecError(f"{where}.basis_weight_min: must be below basis_weight_max, got "
                            f"{self.basis_weight_min:g} >= {self.basis_weight_max:g}")
        if self.border_weight > 0 and self.solver != "arap":
            raise SpecError(f"{where}.border_weight: border matches are a part of solver = 'arap'; "
                            f"set border_weight = 0 or use solver = 'arap'")
        _at_least(where, "interval", self.interval, 1)
        if self.steps % self.interval:
            raise SpecError(f"{where}.interval: must divide steps ({self.steps}), got {self.interval}")
        _positive(where, "eta", self.eta)
        for name in ("lambda_c", "lambda_e", "lambda_n", "lambda_l", "lambda_p", "noise_std_start", "noise_std_end", "relaxation_steps"):
            _at_least(where, name, getattr(self, name), 0.0)
        _at_least(where, "potential_k", self.potential_k, 1)
        _choice(where, "laplacian_reference", self.laplacian_reference, LAPLACIAN_REFERENCES)
        _choice(where, "tangential_weights", self.tangential_weights, TANGENTIAL_WEIGHTS)
        _at_least(where, "lambda_s", self.lambda_s, 0.0)
        _positive(where, "surface_samples", self.surface_samples)
        _choice(where, "surface_quadrature", self.surface_quadrature, SURFACE_QUADRATURES)
        _at_least(where, "orientation_backtracks", self.orientation_backtracks, 0)
        if not 0.0 <= self.lambda_s_start_fraction < 1.0:
            raise SpecError(f"{where}.lambda_s_start_fraction: the share of the steps with the surface samples' pull "
                            f"held off must lie in [0, 1), got {self.lambda_s_start_fraction}")
        _at_least(where, "lambda_s_reverse", self.lambda_s_reverse, 0.0)
        for name, term in (("lambda_s_reverse", "the faces' pull"), ("lambda_s", "the surface samples' pull")):
            if getattr(self, name) > 0 and self.solver != "gradient":
                raise SpecError(f"{where}.{name}: {term} is a term of solver = 'gradient'; "
                                f"set {name} = 0 or use solver = 'gradient'")
        _positive(where, "feature_size_cap", self.feature_size_cap)
        _at_least(where, "feature_density_ratio", self.feature_density_ratio, 1.0)
        if not 0.0 < self.feature_density_fraction <= 1.0:
            raise SpecError(f"{where}.feature_density_fraction: the share of the steps over which the density ratio "
                            f"falls to 1 must lie in (0, 1], got {self.feature_density_fraction}")
        _choice(where, "coarse_to_fine_inside_kind", self.coarse_to_fine_inside_kind, INSIDE_KINDS)
        if self.coarse_to_fine_inside_kind == "grown" and self.coarse_to_fine_inside != self.coarse_to_fine_levels:
            raise SpecError(f"{where}.coarse_to_fine_inside_kind: 'grown' rows end at the whole target, and the flow's "
                            f"levels after them would wrap it from outside again; set coarse_to_fine_inside = "
                            f"coarse_to_fine_levels = {self.coarse_to_fine_levels} (got {self.coarse_to_fine_inside}), "
                            f"or use 'flow'")
        _choice(where, "solver", self.solver, DDK_SOLVERS)
        _positive(where, "arap_weight_start", self.arap_weight_start)
        _positive(where, "arap_weight_end", self.arap_weight_end)
        _at_least(where, "reverse_weight", self.reverse_weight, 0.0)
        if not 0.0 <= self.point_to_plane <= 1.0:
            raise SpecError(f"{where}.point_to_plane: must lie in [0, 1], got {self.point_to_plane}")
        if self.solver == "arap":
            if self.eta > 1.0:
                raise SpecError(f"{where}.eta: with solver = 'arap' eta is the fraction of the way to the "
                                f"step's minimiser and must be <= 1, got {self.eta}")
            unused = [n for n in ("lambda_e", "lambda_n", "lambda_l", "lambda_p") if getattr(self, n) > 0]
            if unused:
                raise SpecError(f"{where}.{unused[0]}: solver = 'arap' replaces the edge, normal, Laplacian and "
                                f"potential terms by the ARAP term; set {', '.join(unused)} to 0 or use solver = 'gradient'")
        _at_least(where, "batch_size", self.batch_size, 1)
        if self.retry_with:
            self.retry_section(where)
        for name in ("retry_inverted_above", "retry_off_target_above"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise SpecError(f"{where}.{name}: a share of the faces or of the area, in [0, 1], got {getattr(self, name)}")
        _at_least(where, "retry_chamfer_above", self.retry_chamfer_above, 1.0)
        if not 0 <= self.retry_seeds <= MAX_RETRY_SEEDS:
            raise SpecError(f"{where}.retry_seeds: the noise restarts of a shape that misses a goal must lie in "
                            f"[0, {MAX_RETRY_SEEDS}] (each costs up to two runs of the kernel), got {self.retry_seeds}")

    def retry_section(self, where: str = "[ddk]") -> "DDKSection":
        """This section with `retry_with`'s overrides applied and no retry of its own (validated).
        SpecError naming the entry: not "FIELD = VALUE", an unknown field, a field that sets the
        store's layout or the retry itself (RETRY_FIXED), a value of the wrong type, or a section
        the override makes invalid."""
        fields = {f.name: f for f in dataclasses.fields(self)}
        hints = typing.get_type_hints(DDKSection)
        changes: dict[str, Any] = {}
        for i, text in enumerate(self.retry_with):
            at = f"{where}.retry_with[{i}]"
            try:
                parsed = tomllib.loads(text)
            except tomllib.TOMLDecodeError as exc:
                raise SpecError(f"{at}: {text!r} is not \"FIELD = VALUE\" (a TOML value, e.g. \"unzip_step = 1.0\"): {exc}") from exc
            if len(parsed) != 1:
                raise SpecError(f"{at}: {text!r} must set exactly one field, e.g. \"unzip_step = 1.0\"")
            (name, value), = parsed.items()
            if name not in fields:
                raise SpecError(f"{at}: {name!r} is not a [ddk] field")
            if name in RETRY_FIXED or name.startswith("retry_"):
                raise SpecError(f"{at}: {name!r} cannot differ in the retry (it sets the store's frames, the batches or "
                                f"the retry itself); remove it from retry_with")
            if name in changes:
                raise SpecError(f"{at}: {name!r} is set twice in retry_with")
            changes[name] = _coerce(hints[name], value, at)
        retry = dataclasses.replace(self, retry_with=(), **changes)
        try:
            retry.check(f"{where}.retry_with")
        except SpecError as exc:
            raise SpecError(f"{exc} (with retry_with's overrides applied)") from exc
        return retry

    @property
    def retries(self) -> bool:
        """Whether a shape that misses a goal is run again (`retry_with` or `retry_seeds` set)."""
        return bool(self.retry_with) or self.retry_seeds > 0

    @property
    def n_frames(self) -> int:
        """K: kept frames t = 0, interval, ..., steps."""
        return self.steps // self.interval + 1

    @property
    def tau(self) -> float:
        """Loss normaliser in steps (see README): `relaxation_steps`, or steps / 2.5 when 0."""
        return self.relaxation_steps if self.relaxation_steps > 0 else self.steps / 2.5


@dataclass(frozen=True)
class TrainSection:
    stores: tuple[str, ...] = ()
    kernel: str = "ddk"
    model_size: str = "tiny"
    conditioning: str = "none"
    latent_dim: int = 64
    kl_weight: float = 1e-3
    prior: str = "normal"
    batch_size: int = 32
    max_steps: int = 100_000
    lr: float = 2e-4
    weight_decay: float = 1e-6
    beta: float = 0.05
    step_sampling: str = "uniform"
    target: str = "step"
    chamfer_weight: float = 0.0
    inputs: str = "frames"
    latent_pathway: str = "film"
    latent_codes: str = "encoder"
    point_encoding: str = "xyz"
    latent_schedule: str = "joint"
    prior_steps: int = 2000
    prior_layers: int = 4
    prior_hidden: int = 128
    ema_decay: float = 0.0
    grad_clip: float = 0.0
    warmup_steps: int = 0
    checkpoint_every: int = 1000
    log_every: int = 10
    shuffle_buffer: int = 256
    workers: int = 0
    seed: int = 0
    output: str = ""

    def check(self, where: str) -> None:
        check_finite(where, self)  # also reached from command-line overrides (FitOptions)
        _choice(where, "kernel", self.kernel, KERNELS)
        _choice(where, "model_size", self.model_size, MODEL_SIZES)
        _choice(where, "conditioning", self.conditioning, CONDITIONINGS)
        _choice(where, "prior", self.prior, PRIORS)
        _choice(where, "step_sampling", self.step_sampling, STEP_SAMPLINGS)
        _choice(where, "target", self.target, TARGETS)
        _choice(where, "inputs", self.inputs, DATA_END_INPUTS)
        if self.inputs != "frames" and self.target != "data_end":
            raise SpecError(f"{where}.inputs: {self.inputs!r} applies to target = \"data_end\" only (got target "
                            f"{self.target!r}); set inputs = \"frames\"")
        _choice(where, "latent_pathway", self.latent_pathway, LATENT_PATHWAYS)
        if self.latent_pathway == "basis" and (self.conditioning != "latent" or self.target != "data_end"):
            raise SpecError(f"{where}.latent_pathway: \"basis\" (a linear shape basis over the template's vertices) "
                            f"needs conditioning = \"latent\" and target = \"data_end\" (got {self.conditioning!r}, "
                            f"{self.target!r}); set latent_pathway = \"film\"")
        _choice(where, "latent_codes", self.latent_codes, LATENT_CODES)
        if self.latent_codes == "projection" and self.latent_pathway != "basis":
            raise SpecError(f"{where}.latent_codes: \"projection\" (z = the data end's coefficients on the basis's "
                            f"principal directions) needs latent_pathway = \"basis\" (got {self.latent_pathway!r}); "
                            f"set latent_codes = \"encoder\"")
        _choice(where, "point_encoding", self.point_encoding, POINT_ENCODINGS)
        _choice(where, "latent_schedule", self.latent_schedule, LATENT_SCHEDULES)
        for name in ("latent_dim", "prior_layers", "prior_hidden", "batch_size", "max_steps", "checkpoint_every",
                     "log_every", "shuffle_buffer"):
            _at_least(where, name, getattr(self, name), 1)
        for name in ("workers", "warmup_steps", "prior_steps"):
            _at_least(where, name, getattr(self, name), 0)
        _positive(where, "lr", self.lr)
        for name in ("weight_decay", "beta", "kl_weight", "grad_clip", "ema_decay", "chamfer_weight"):
            _at_least(where, name, getattr(self, name), 0.0)
        if self.latent_schedule == "staged" and (self.prior != "flow" or self.conditioning != "latent"):
            raise SpecError(f"{where}.latent_schedule: 'staged' fits a flow prior to a latent model's posterior; "
                            f"set conditioning = \"latent\" and prior = \"flow\" (got {self.conditioning!r}, {self.prior!r})")
        if not self.ema_decay < 1.0:
            raise SpecError(f"{where}.ema_decay: must be < 1 (0 turns the average off), got {self.ema_decay}")


@dataclass(frozen=True)
class SampleSection:
    n: int = 16
    steps: int = 0
    seed: int = 0
    beta: float = -1.0

    def check(self, where: str) -> None:
        _at_least(where, "n", self.n, 1)
        _at_least(where, "steps", self.steps, 0)


@dataclass(frozen=True)
class Spec:
    """A whole experiment. `path` is where it was loaded from (not part of the hash)."""

    experiment: ExperimentSection = field(default_factory=ExperimentSection)
    source: SourceSection = field(default_factory=SourceSection)
    normalize: NormalizeSection = field(default_factory=NormalizeSection)
    template: TemplateSection = field(default_factory=TemplateSection)
    ddk: DDKSection = field(default_factory=DDKSection)
    train: TrainSection = field(default_factory=TrainSection)
    sample: SampleSection = field(default_factory=SampleSection)
    path: str = field(default="", compare=False)

    # ---- derived paths (all under experiment.output) --------------------------------------
    @property
    def output_dir(self) -> Path:
        return Path(self.experiment.output)

    @property
    def normalized_store(self) -> Path:
        return self.output_dir / "normalized.zarr"

    @property
    def template_store(self) -> Path:
        return self.output_dir / "template.zarr"

    @property
    def trajectory_store(self) -> Path:
        return self.output_dir / "trajectories.zarr"

    @property
    def train_output(self) -> Path:
        return Path(self.train.output) if self.train.output else self.output_dir / "train"

    @property
    def train_stores(self) -> tuple[Path, ...]:
        return tuple(Path(s) for s in self.train.stores) or (self.trajectory_store,)

    # ---- serialisation --------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        out = {}
        for f in dataclasses.fields(self):
            if f.name == "path":
                continue
            out[f.name] = _jsonable(dataclasses.asdict(getattr(self, f.name)))
        return out

    def to_toml(self) -> str:
        """The spec as a TOML file's text, every field written out: `load_spec` of it gives an
        equal spec (a spec changed with `replace` can be saved and run by path, e.g. by the
        shards of `ddm-pipeline precompute --jobs`)."""
        lines = []
        for section, table in self.to_dict().items():
            lines.append(f"[{section}]")
            lines += [f"{key} = {_toml_value(value)}" for key, value in table.items()]
            lines.append("")
        return "\n".join(lines)

    def precompute_dict(self) -> dict[str, Any]:
        """The sections that determine the trajectories (train/sample excluded)."""
        d = self.to_dict()
        return {k: d[k] for k in ("experiment", "source", "normalize", "template", "ddk")}

    def precompute_sha256(self) -> str:
        """Identity of the trajectories a spec produces (what a store records and is checked against).

        Fields added after the first stores were written leave the hash unchanged while they keep
        their default, so those stores stay valid (see `FIELDS_ADDED_LATER`).
        """
        d = self.precompute_dict()
        d["experiment"] = {k: v for k, v in d["experiment"].items() if k != "output"}
        for section, names in FIELDS_ADDED_LATER.items():
            default = SECTIONS[section]()
            for name in names:
                if d[section].get(name) == _jsonable(getattr(default, name)):
                    d[section].pop(name, None)
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()

    def replace(self, section: str, **changes: Any) -> "Spec":
        """A copy with some fields of one section changed (validated again)."""
        new = dataclasses.replace(self, **{section: dataclasses.replace(getattr(self, section), **changes)})
        new.check()
        return new

    def check(self) -> None:
        where = self.path or "<spec>"
        for f in dataclasses.fields(self):
            if f.name != "path":
                check_finite(f"{where}: [{f.name}]", getattr(self, f.name))
                getattr(self, f.name).check(f"{where}: [{f.name}]")
        if self.template.basis and self.ddk.solver != "arap":
            raise SpecError(f"{where}: [template].basis: a shape basis is fitted by the face kernel (solver = 'arap'), "
                            f"got [ddk].solver = {self.ddk.solver!r}; remove basis or set solver = 'arap'")


def check_finite(where: str, section: Any) -> None:
    """Every float field (and float list) of a section dataclass is finite: NaN and inf fail every
    range check silently (``nan < low`` is False), so they are refused here, by name."""
    for f in dataclasses.fields(section):
        value = getattr(section, f.name)
        items = value if isinstance(value, tuple) else (value,)
        for v in items:
            if isinstance(v, float) and not math.isfinite(v):
                raise SpecError(f"{where}.{f.name}: must be a finite number, got {value}")


# Precompute fields introduced after stores of schema 1 existed, whose defaults reproduce the old
# behaviour; a new such field goes here, so that adding it does not orphan every store.
# store_quantum_bits is here too although its default (13) is not the old lossless storage: a
# store records its own precision (StoreInfo.quantum_bits), and a lossless one is within any bound.
# [ddk] fields a retry (retry_with) may not change: the frames' count and spacing, their precision
# and the batches
RETRY_FIXED = ("steps", "interval", "store_quantum_bits", "batch_size")
MAX_RETRY_SEEDS = 7  # kernel_run (uint8) holds 2 x restart + 1

FIELDS_ADDED_LATER: dict[str, tuple[str, ...]] = {
    "ddk": ("solver", "arap_weight_start", "arap_weight_end", "point_to_plane", "reverse_weight", "smoothing_passes",
            "smoothing_passes_end", "smoothing_k", "store_quantum_bits", "tangential_smoothing",
            "tangential_smoothing_end", "coarse_to_fine_levels", "coarse_to_fine_dt", "coarse_to_fine_growth",
            "coarse_to_fine_fraction", "normal_weight", "normal_weight_end", "border_weight",
            "border_reverse_weight", "untangle_every", "basis_iterations", "basis_restarts", "basis_normal_weight", "basis_weight_min", "basis_weight_max", "basis_anchor_weight", "basis_max_chamfer_to_floor",
            "basis_untangle_passes", "basis_ramp_fraction", "coarse_to_fine_inside", "tangential_weights",
            "coarse_to_fine_inside_kind", "lambda_e_off_target",
            "feature_size_cap", "feature_density_ratio", "feature_density_fraction", "lambda_s",
            "surface_samples", "lambda_s_start_fraction", "surface_quadrature",
            "orientation_backtracks", "basis_untangle_keep_orientation", "lambda_s_reverse",
            "transport_every", "transport_step", "transport_until", "unzip_step", "unzip_until", "unzip_gap",
            "transport_hold_webs", "retry_with", "retry_seeds", "retry_inverted_above", "retry_chamfer_above",
            "retry_off_target_above"),
    "template": ("basis", "basis_exclude"),
}

SECTIONS: dict[str, type] = {
    "experiment": ExperimentSection,
    "source": SourceSection,
    "normalize": NormalizeSection,
    "template": TemplateSection,
    "ddk": DDKSection,
    "train": TrainSection,
    "sample": SampleSection,
}


def load_spec(path: str | Path) -> Spec:
    """Load and validate a TOML spec. Raises SpecError naming the file and the field."""
    path = Path(path)
    if not path.is_file():
        raise SpecError(f"{path}: spec file not found (specs shipped with the project live in data_specs/specs/)")
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(f"{path}: not valid TOML: {exc}") from exc
    return spec_from_dict(raw, where=str(path))


def spec_from_dict(raw: dict[str, Any], where: str = "<spec>") -> Spec:
    unknown = sorted(set(raw) - set(SECTIONS))
    if unknown:
        raise SpecError(f"{where}: unknown section [{unknown[0]}]; allowed sections: {', '.join(SECTIONS)}")
    sections = {}
    for name, cls in SECTIONS.items():
        table = raw.get(name, {})
        if not isinstance(table, dict):
            raise SpecError(f"{where}: [{name}] must be a table")
        sections[name] = _build_section(cls, table, f"{where}: [{name}]")
    spec = Spec(**sections, path=where)
    spec.check()
    return spec


def _build_section(cls: type, table: dict[str, Any], where: str) -> Any:
    fields = {f.name: f for f in dataclasses.fields(cls)}
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for key, value in table.items():
        if key not in fields:
            close = [n for n in fields if n.startswith(key[:3])]
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise SpecError(f"{where}.{key}: unknown field{hint}; allowed: {', '.join(fields)}")
        kwargs[key] = _coerce(hints[key], value, f"{where}.{key}")
    return cls(**kwargs)


def _coerce(hint: Any, value: Any, where: str) -> Any:
    origin = typing.get_origin(hint)
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise SpecError(f"{where}: expected a list, got {type(value).__name__} {value!r}")
        args = typing.get_args(hint)
        item = args[0]
        return tuple(_coerce(item, v, where) for v in value)
    if hint is bool:
        if not isinstance(value, bool):
            raise SpecError(f"{where}: expected true/false, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise SpecError(f"{where}: expected an integer, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise SpecError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise SpecError(f"{where}: expected a string, got {value!r}")
        return value
    raise SpecError(f"{where}: unsupported field type {hint}")  # pragma: no cover


def _jsonable(d: Any) -> Any:
    if isinstance(d, dict):
        return {k: _jsonable(v) for k, v in d.items()}
    if isinstance(d, list | tuple):
        return [_jsonable(v) for v in d]
    return d


def _toml_value(value: Any) -> str:
    """One spec value (str, bool, int, finite float or a list of them) as TOML."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value)  # a TOML basic string: the same escapes
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"a spec value of type {type(value).__name__} has no TOML form: {value!r}")


def _choice(where: str, name: str, value: str, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise SpecError(f"{where}.{name}: {value!r} is not one of {', '.join(map(repr, allowed))}")


def _nonempty(where: str, name: str, value: str) -> None:
    if not value:
        raise SpecError(f"{where}.{name}: must not be empty")


def _at_least(where: str, name: str, value: float, low: float) -> None:
    if not value >= low:  # also refuses NaN
        raise SpecError(f"{where}.{name}: must be >= {low}, got {value}")


def _positive(where: str, name: str, value: float) -> None:
    if not value > 0:
        raise SpecError(f"{where}.{name}: must be > 0, got {value}")
