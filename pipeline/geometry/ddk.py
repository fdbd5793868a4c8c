"""The Differential Deformation Kernel (paper Algorithm 1): gradient steps plus Gaussian noise.

One DDK step, for a batch of B shapes sharing one template of V vertices::

    x <- x - (eta / tau) * grad( lc*l_c + le*l_e + ln*l_n + ll*l_l + lp*l_p )(x)  +  N(0, sigma_j^2 I)

with the terms of :mod:`pipeline.geometry.energies` as the paper writes them (sum reductions).

Loss normalisation (the paper leaves it open, see data_specs/README.md): the weighted sum is
divided by ``tau`` (in steps; ``steps / 2.5`` unless the spec sets ``relaxation_steps``).  With
sum reductions the chamfer pull on a vertex is ``2 (p - q)``, so an un-normalised step of
eta = 1 overshoots (p -> 2q - p) and diverges; with mean reductions it is ``2 (p - q) / V``, far
too slow for 500 steps.  Dividing by tau makes every vertex close a fraction ``2 eta / tau`` of
its gap per step, independent of V: the deformation converges geometrically within the spec's
steps (gap after T steps ~ exp(-5 eta)) and stays gradual, because an interval of i steps closes
at most ``1 - (1 - 2 eta / tau)^i`` of the remaining gap (0.39 for the paper's 500 steps / 50).

Face kernel (``solver = "arap"``): the paper's plain gradient step lets vertices slide along the
target surface (see :mod:`pipeline.geometry.arap`).  There each step moves x a fraction eta
toward the minimiser of the chamfer's quadratic model plus an as-rigid-as-possible term against
the template, whose weight falls geometrically from ``arap_weight_start`` to ``arap_weight_end``
(stiff first: the large coherent motions, then the detail).  A preconditioned (Gauss-Newton)
step on the same kind of loss; the noise is added as in the gradient kernel.  On an open template
(a face mask, ``border_weight`` > 0) the template's border vertices are also pulled onto the
borders found in the target's samples (:mod:`pipeline.geometry.borders`): where the jaw opens the
skin moves along itself, which no nearest-point match sees, but the lower lip's border and the
chin's outline move with it.  With a shape basis (a rig, ``basis=``) its combination is fitted to
each target first (:mod:`pipeline.geometry.rig_fit`; optionally untangled,
``basis_untangle_passes``), and the ARAP term and a pull on every vertex are measured from that
fit, reached along the rig's own blend over the first ``basis_ramp_fraction`` of the steps.

Gradient smoothing (``smoothing_passes`` > 0, point clouds and meshes alike): the chamfer pull
is a per-point field, so neighbouring points pulled to different nearest targets move apart and
the trajectories carry much high-frequency motion (``python -m bench.roughness``) that a network
regressing them can only average.  Before each step the gradient is smoothed by ``m_j`` passes of
``g <- (g + mean of g over the k nearest template neighbours) / 2``, a Sobolev-style
preconditioning whose fixed points are the plain kernel's (a zero gradient stays zero).  ``m_j``
falls linearly from ``smoothing_passes`` at the template to ``smoothing_passes_end``: coherent
motion first, detail last (coarse to fine).

Tangential relaxation (``tangential_smoothing`` = mu_j > 0, mesh templates): the chamfer pulls
the vertices of a shrinking sphere together on the parts of the target nearest to them and
leaves others stretched; compressed regions crumple into folds and slivers.  After each step
every vertex moves mu_j times the tangential part of its umbrella vector (mean of the neighbours
minus itself, its component along the vertex normal removed): the vertex spacing evens out
along the surface while the shape stays, to first order, where the step put it.  Not a gradient
of the loss: a redistribution of the vertices over the surface, as shrink-wrapping remeshers
do, with the topology kept.  ``mu_j`` falls linearly from ``tangential_smoothing`` to
``tangential_smoothing_end``.  With ``tangential_weights = "area"`` the neighbours' mean is
weighted by their vertex areas (isotropic remeshing's relaxation): vertices drift toward sparse
parts, the area per vertex evens out, thin parts and detail get more vertices (a closer fit, and
more folds). With ``"feature"`` each weight is also multiplied by the vertex density asked for
where the vertex lies (:mod:`.feature_size`: up to ``feature_density_ratio`` times where the
final target is thin or faces another part across a narrow gap, falling to the plain area
weights at ``feature_density_fraction`` of the steps, and faded out off the target): the stubs
of two legs get vertices to part with before they grow. On beast the web between the legs
shrinks, but it does not vanish (data_specs/README.md, "Sphere to mesh, feature-weighted relaxation").

Surface samples (``lambda_s`` > 0, mesh templates, solver 'gradient'): the chamfer above pulls
each vertex to the target, so a web whose vertices lie on two legs costs it little. With
``lambda_s`` the step also pulls ``surface_samples`` x V points drawn over the faces each step (as
PyTorch3D's mesh fitting measures the chamfer) toward their nearest target points, big faces
hardest (:mod:`.surface_pull`). The points are drawn on the CPU from a generator per shape, so
both paths draw the same ones. With ``surface_quadrature = "centroids"`` the faces' centroids
are pulled instead, each weighted by its face's area (no sampling noise), and with
``lambda_s_start_fraction`` the pull is held off over the first steps.

Faces pulled by the target (``lambda_s_reverse`` > 0, mesh templates, solver 'gradient'): the
chamfer's reverse half pulls each target point's nearest *vertex*, so the points at a hoof or a
horn tip all pull the one tip vertex, which ends as a spike short of the target. With it each
target point also pulls its nearest face (at its centroid), each corner by a third
(:meth:`DeformationKernel._reverse_face_pull`), toward the final target only.

Vertex transport (``transport_every`` = N > 0, mesh templates): the relaxation above is a
diffusion, so a limb that grows out of the body stays short of vertices (the deer's legs: 35% of
its area, 9% of the vertices). Every N steps from step TRANSPORT_START on, the whole mesh also
flows along the surface toward where its vertices are too sparse for the density the relaxation
asks for, by the gradient of one potential solved over the mesh (:mod:`.transport`, on the CPU),
the move falling to none at ``transport_until`` of the steps; a move that would turn a face over
is clipped (:mod:`.orientation_guard`).

Webs unzipped (``unzip_step`` > 0, mesh templates): over the first ``unzip_until`` of the steps,
the ends of every edge that bridges a gap of the final target (its ends' nearest samples on two
parts with empty space between them, their midpoint more than ``unzip_gap`` sample spacings in
front of the target: the strip that joins two limbs close together) slide
``unzip_step`` sample spacings per step along the surface toward the body, down the distance
through the target's inside (:mod:`.unzip`, on the CPU); a move that would turn a face over is
clipped. With ``transport_hold_webs`` the ends of the bridging edges and their two-ring are also
held out of the vertex transport's need (they neither ask for vertices nor give them).

Steps that turn no face over (``orientation_backtracks`` = N > 0, mesh templates): a face whose
normal turns against its normal before the step has its vertices' step halved, up to N times,
then undone (:mod:`.orientation_guard`), on both solvers and both paths.

Coarse to fine (``coarse_to_fine_levels`` = L > 0, mesh targets): deformed straight toward a
shape with limbs, the shrinking sphere reaches the limbs' convex hull first and the chamfer's
nearest-point pull then splits the surface spanning them into membranes and folds.  With levels
the first ``coarse_to_fine_fraction`` of the steps deform toward L levels of the target's
conformalized mean-curvature flow instead (:mod:`.scale_space`), the roundest first, each for an
equal share of those steps; the rest toward the target.  Each level is near the one before, so
the pull stays local and the limbs grow out of a blob.  The terms and the step are the kernel's
own; only the chamfer's target changes (and with it the neighbour lists, rebuilt per level).

Untangling (``untangle_every`` = N > 0, mesh templates): where the sphere folds over itself
(a stretched spike) or two of its sheets cross (between two limbs), faces intersect that the
chamfer cannot tell apart from a good fit. Every N steps, and after the last (up to
:data:`.untangle.FINAL_PASSES` passes), the vertices of the intersecting faces and their one-ring
move half way to their neighbours' mean (:mod:`.untangle`); the steps in between fit them to the
target again.

CPU path: on a CPU `run` answers the neighbour queries from Verlet lists carried from step to
step (:mod:`.verlet`: exact, most steps move a vertex far less than the lists' margin) and sums
the terms in one compiled pass (:mod:`.fused_cpu`). It is 4.3x faster than the torch terms
over a whole mesh run and 1.6x on the first point-cloud steps (`python -m bench mesh`, `ddk`).
The torch terms stay the GPU path. The two agree per step to float rounding (about 2e-6 of the
gradient); over thousands of steps a rounding can flip a nearest-neighbour tie, so trajectories
agree in their statistics and final chamfer, not bit for bit. Each path is deterministic on its own.
The face kernel (solver 'arap') has a CPU path of its own, shape by shape in float64: its 6-D
matches answered exactly from lists kept across the steps (:mod:`.kd_lists`), the anchors, the
one-ring rotations (each refined by Newton's method from the last step's instead of an SVD), the
right-hand side and the CG solve compiled (:mod:`.arap_cpu`). 500 steps from the neutral to
jawOpen take 8.9 s against 48.3 s for the torch path on one thread, the final frames 1.8e-6 apart
per vertex (`python -m bench mesh`, face paths row).

The DDK noise ``sigma_j`` falls linearly from ``noise_std_start`` to ``noise_std_end``; it is
separate from the training noise beta of the trainer.

Iterate j = 0 is the template and j = T the deformed shape.  The kept frames are returned in the
store's order: frame k holds diffusion time t = k * interval = T - j, so frame 0 is the data end
and frame K-1 the template.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree

from data_specs import DDKSection

from . import energies as E
from .arap import adjacency_matrix, arap_rhs, chamfer_anchors, one_ring_rotations, solve_screened_laplacian
from .arap_cpu import CompiledArap
from .kd_lists import NearestInMoving, NearestOfMoving
from .rig_fit import RESTART_ABOVE, basis_deltas, best_basis_fit
from .surface import point_chamfer, sample_surface
from .borders import (BORDER_PULL_MEMORY, BORDER_SMOOTHING_PASSES, border_anchors, border_edges,
                      mesh_border_outward, mesh_border_vertices, sample_borders, smooth_along_border)
from .fused_cpu import FusedTerms
from .neighbors import PointIndex, drop_self
from .grid_nn import UniformGrid, median_spacing
from .feature_size import density_factors, faded_off_target, feature_size
from . import surface_pull as SP
from .verlet import ForwardLists, MovingLists
from .topology import MeshTopology
from .orientation_guard import clip_reversing_step
from .untangle import FINAL_PASSES, Untangler
from .transport import VertexTransport
from .unzip import body_directions, bridging_edges, unzip_moves, web_vertices


# The compiled CPU path's neighbour search (.grid_nn, .verlet). Every value gives the same exact
# answers; these timed fastest over whole 2,000-step spot runs (nearby values within the noise).
GRID_CELL = 3.0  # cell side of the grids, in median point spacings
GRID_LEVELS = 4  # grids over the targets, cells growing 4x (far vertices search coarse cells)
# The positions of the last step the compiled path keeps in a run's state (a step's motion sizes
# the margins of the lists it builds); they outlive a change of chamfer target, the lists do not.
MOTION_KEYS = ("previous_x", "previous_centroids")
MIN_SKIN, MAX_SKIN = 0.05, 2.0  # bounds of a Verlet-list margin, in point spacings
# [ddk] transport_every: not over the sphere's first steps (its first shrink, whose areas stay even);
# a transport move that would turn a face over is halved up to this many times, then undone
TRANSPORT_START = 50
TRANSPORT_BACKTRACKS = 6


@dataclass(frozen=True)
class DDKConfig(DDKSection):
    """Hyper-parameters of one DDK run: the [ddk] section's fields (declared once, in
    `data_specs.DDKSection`, with `tau` its property: `relaxation_steps`, or steps / 2.5) plus the
    run's CPU threads. The section's storage fields (batch_size, store_quantum_bits) do not
    affect the kernel."""

    workers: int = 1

    @classmethod
    def from_section(cls, ddk: DDKSection, workers: int = 1) -> "DDKConfig":
        """From a `data_specs.DDKSection`: every field, and the run's threads."""
        return cls(**{f.name: getattr(ddk, f.name) for f in dataclasses.fields(ddk)}, workers=workers)

    def _linear(self, start: float, end: float, j: int) -> float:
        """start at step 0, end at the last step (steps - 1), linear in between."""
        return start + j / max(self.steps - 1, 1) * (end - start)

    def smoothing(self, j: int) -> int:
        """Gradient-smoothing passes of step j: linear from smoothing_passes (j = 0) to smoothing_passes_end."""
        return int(round(self._linear(self.smoothing_passes, self.smoothing_passes_end, j)))

    @property
    def uses_mesh(self) -> bool:
        return (self.lambda_e > 0 or self.lambda_n > 0 or self.lambda_l > 0 or self.solver == "arap"
                or max(self.tangential_smoothing, self.tangential_smoothing_end) > 0 or self.untangle_every > 0
                or self.lambda_s > 0 or self.lambda_s_reverse > 0 or self.orientation_backtracks > 0
                or self.transport_every > 0 or self.unzip_step > 0)

    def arap_weight(self, j: int) -> float:
        """ARAP weight of step j: geometric from arap_weight_start (j = 0) to arap_weight_end."""
        frac = j / max(self.steps - 1, 1)
        return self.arap_weight_start * (self.arap_weight_end / self.arap_weight_start) ** frac

    def normal_weight_at(self, j: int) -> float:
        """Weight of the normals in step j's correspondences (solver 'arap'): linear from
        normal_weight (j = 0) to normal_weight_end."""
        return self._linear(self.normal_weight, self.normal_weight_end, j)

    def basis_blend(self, j: int) -> float:
        """How far step j's reference lies along the blend from the template (0) to the basis'
        fit (1): (j + 1) / (basis_ramp_fraction * steps), at most 1; 1 throughout without a ramp."""
        ramp = self.basis_ramp_fraction * self.steps
        return 1.0 if ramp <= 0 else min(1.0, (j + 1) / ramp)

    def tangential(self, j: int) -> float:
        """Tangential relaxation of step j: linear from tangential_smoothing (j = 0) to tangential_smoothing_end."""
        return self._linear(self.tangential_smoothing, self.tangential_smoothing_end, j)

    def feature_ratio(self, j: int) -> float:
        """The density ratio of step j (tangential_weights "feature"): linear from
        feature_density_ratio at step 0 to 1 at feature_density_fraction of the steps, 1 after."""
        share = j / max(self.feature_density_fraction * (self.steps - 1), 1e-12)
        return 1.0 + max(0.0, 1.0 - share) * (self.feature_density_ratio - 1.0)

    def surface_weight(self, j: int) -> float:
        """lambda_s at step j: 0 over the first lambda_s_start_fraction of the steps, lambda_s after."""
        return self.lambda_s if j >= self.lambda_s_start_fraction * self.steps else 0.0

    def level(self, j: int) -> int | None:
        """Coarse-to-fine level row of step j (0 = the roundest), or None once the steps deform
        toward the target itself: the first coarse_to_fine_fraction of the steps are split evenly
        among the coarse_to_fine_levels levels."""
        n = self.coarse_to_fine_levels
        if n == 0:
            return None
        row = j // max(int(self.coarse_to_fine_fraction * self.steps) // n, 1)
        return row if row < n else None

    def transport_step_at(self, j: int) -> float:
        """The vertex transport's largest move at step j, in edge lengths (0 = none this step):
        every transport_every steps from TRANSPORT_START on, transport_step falling linearly to 0 at
        transport_until of the steps."""
        end = self.transport_until * self.steps
        if self.transport_every <= 0 or j < TRANSPORT_START or j % self.transport_every or j >= end:
            return 0.0
        return self.transport_step * (1.0 - j / end)

    def unzip_step_at(self, j: int) -> float:
        """The slide of a bridging edge's ends at step j, in sample spacings: unzip_step over the
        first unzip_until of the steps, 0 after (and when off)."""
        return self.unzip_step if j < self.unzip_until * self.steps else 0.0

    def noise_std(self, j: int) -> float:
        """Standard deviation of the noise added by step j (0-based, j < steps)."""
        return self._linear(self.noise_std_start, self.noise_std_end, j)


# tangential_weights "feature": the density asked for fades out linearly with the distance to the final
# target, to none at this many feature_size_cap (the first rows' ball lies deep inside, where the
# nearest target samples say nothing about the vertices; asked for there, the density turned
# part of ogre inside out on all three seeds: data_specs/README.md, "Sphere to mesh, feature-weighted
# relaxation")
FEATURE_REACH = 1.0

# lambda_s: the surface samples' generators are seeded by (this, the shape's seed): a stream of their own
SURFACE_SEED = 0x5AF

# lambda_e_off_target: a vertex is on its target within the first many sample spacings of its
# nearest target point and fully off beyond the second (the quality report's membranes lie beyond 4)
OFF_TARGET_SPACINGS = (2.0, 4.0)

# basis_untangle_keep_orientation: halvings of a pass's moves before they are undone (as the
# orientation guard's 6 on the sphere-to-mesh kernel's steps)
UNTANGLE_BACKTRACKS = 6


@dataclass
class Targets:
    """A batch of target shapes prepared for repeated nearest-neighbour queries."""

    points: torch.Tensor  # (B, M, 3)
    normals: torch.Tensor | None  # (B, M, 3) unit, or None
    index: PointIndex
    # {normal weight w: (points, w * normals) (B, M, 6) and its index}, built on first use
    augmented: dict = dataclasses.field(default_factory=dict)
    # border_weight > 0: per shape, the border points found in its samples, their outward
    # directions and a KD-tree over them (`borders.sample_borders`), float64 numpy
    borders: list | None = None
    # per shape, the previous step's border pulls (Vb, 3) and weights (Vb,), for their running mean
    border_memory: dict = dataclasses.field(default_factory=dict)
    # with a shape basis: per shape, the basis' fit to its samples (B, V, 3), the shape the ARAP
    # term is measured from instead of the template, and its weights (B, K) (`rig_fit`)
    reference: torch.Tensor | None = None
    basis_weights: torch.Tensor | None = None
    basis_used: list[bool] | None = None  # per shape: the fit is nearer the samples than the template
    # lambda_e_off_target < 1: per shape, the median spacing of its points (B, 1), which says how
    # far off the target a vertex is
    spacing: torch.Tensor | None = None


@dataclass
class KernelResult:
    frames: torch.Tensor  # (B, K, V, 3), frame k at t = k * interval (0 = data end)
    final_chamfer: torch.Tensor  # (B,) mean-reduced CD(frame t=0, target)
    basis_weights: torch.Tensor | None = None  # (B, K_basis): the shape basis' fit to each target, if any


class DeformationKernel:
    """Deforms a template toward batches of targets. Pure tensors in and out; no I/O."""

    def __init__(self, config: DDKConfig, template: torch.Tensor, topology: MeshTopology | None = None,
                 compiled: bool | None = None, basis: torch.Tensor | None = None):
        """compiled: the CPU path (gradient solver: `_gradient_compiled`, Verlet lists and one
        compiled pass per shape; arap solver: :mod:`.arap_cpu`'s rotations and solve); None =
        whenever the template is on the CPU, False = the torch terms (the GPU path) everywhere.
        Both compute the same step to float rounding.

        basis: (K, V, 3) shapes in the template's vertex order (a rig's blendshapes; solver
        'arap'): `prepare` fits their combination to each target (:mod:`.rig_fit`,
        ``basis_iterations`` > 0) and the ARAP term is measured from that fit instead of the
        template. None or K = 0: from the template."""
        if compiled and template.device.type != "cpu":
            raise ValueError(f"DDK: the compiled path runs on the CPU; the template is on {template.device} "
                             "(pass compiled=None or False there: the torch path)")
        if config.uses_mesh and topology is None:
            raise ValueError("DDK: lambda_e/lambda_n/lambda_l/lambda_s, solver 'arap', tangential_smoothing, "
                             "untangle_every, orientation_backtracks, transport_every and unzip_step need a mesh template "
                             "(faces); for point clouds set them to 0 and use solver 'gradient'")
        if config.solver not in ("gradient", "arap"):
            raise ValueError(f"DDK: solver must be 'gradient' or 'arap', got {config.solver!r}")
        if config.laplacian_reference not in ("previous", "template"):
            raise ValueError(f"DDK: laplacian_reference must be 'previous' or 'template', got {config.laplacian_reference!r}")
        self.config = config
        self.template = template  # (V, 3)
        self.topology = topology.to(template.device, template.dtype) if topology is not None else None
        self._adjacency = (
            adjacency_matrix(self.topology, template.dtype) if config.solver == "arap" else None
        )
        self._delta_template = (
            E.laplacian_coordinates(template.unsqueeze(0), self.topology) if self.topology is not None else None
        )
        self._border = None
        if config.border_weight > 0:
            if config.solver != "arap" or self.topology is None:
                raise ValueError("DDK: border_weight > 0 is a part of solver 'arap' on a mesh template")
            faces = self.topology.faces.cpu().numpy()
            border_vertices = np.flatnonzero(mesh_border_vertices(faces, self.topology.n_vertices))
            if border_vertices.size == 0:
                raise ValueError("DDK: border_weight > 0 but the template has no border (a closed mesh); "
                                 "set [ddk] border_weight = 0")
            edges, opposite = border_edges(faces)
            position = np.full(self.topology.n_vertices, -1)
            position[border_vertices] = np.arange(border_vertices.size)
            along = position[edges]  # border-vertex neighbour pairs, both directions
            self._border = (border_vertices, (edges, opposite), np.concatenate([along, along[:, ::-1]]), faces)
        self._smoothing_graph = None
        if max(config.smoothing_passes, config.smoothing_passes_end) > 0:
            k = min(config.smoothing_k, template.shape[0] - 1)
            _, knn = PointIndex(template.unsqueeze(0)).query(template.unsqueeze(0), k + 1, distances=False)
            self._smoothing_graph = drop_self(knn.to(template.device))[0]  # (V, k)
        self._untangler = Untangler(self.topology) if config.untangle_every > 0 else None
        self._transport = (VertexTransport(self.topology.edges.cpu().numpy(), self.topology.faces.cpu().numpy(),
                                           self.topology.n_vertices) if config.transport_every > 0 else None)
        self._slack_edges = self.topology is not None and config.lambda_e > 0 and config.lambda_e_off_target < 1.0
        use_compiled = template.device.type == "cpu" if compiled is None else compiled
        self._fused = FusedTerms(self.topology, self._delta_template) if use_compiled and config.solver == "gradient" else None
        self._template_spacing = median_spacing(template.detach().double().cpu().numpy()) if self._fused else 0.0
        self._compiled_arap = (CompiledArap(self.topology, template.detach().double().cpu().numpy())
                               if use_compiled and config.solver == "arap" else None)
        self._basis = None
        self._floors: dict[int, float] = {}  # the sampling floor per sample count (`_sampling_floor`)
        if basis is not None and len(basis) and config.basis_iterations > 0:
            if config.solver != "arap":
                raise ValueError("DDK: a shape basis is a part of solver 'arap' (its fit is the ARAP term's reference)")
            t = template.detach().double().cpu().numpy()
            self._basis = (basis_deltas(t, basis.detach().double().cpu().numpy()),
                           self._compiled_arap or CompiledArap(self.topology, t))
            self._fit_untangler = ((self._untangler or Untangler(self.topology)) if config.basis_untangle_passes > 0
                                   else None)

    def prepare(self, points: torch.Tensor, normals: torch.Tensor | None = None) -> Targets:
        points = points.to(self.template.device, self.template.dtype)
        if normals is not None:
            normals = normals.to(self.template.device, self.template.dtype)
        index = PointIndex(points, self.config.workers)
        borders = None
        if self._border is not None:
            if normals is None:
                raise ValueError("DDK: border_weight > 0 needs target normals (the border test looks in each "
                                 "sample's tangent plane)")
            borders = []
            trees = index.trees or [None] * len(points)  # the index's KD-trees, where it has them (CPU)
            for y, n, tree in zip(points.detach().double().cpu().numpy(), normals.detach().double().cpu().numpy(), trees):
                on_border, outward, edge = sample_borders(y, n, tree=tree)
                borders.append((edge[on_border], outward[on_border], cKDTree(edge[on_border])))
        reference = basis_weights = used = None
        if self._basis is not None:
            reference, basis_weights, used = self._fit_basis(points, normals)
        spacing = None
        if self._slack_edges:
            trees = index.trees or [None] * len(points)
            spacing = torch.tensor([[median_spacing(y, tree)] for y, tree in
                                    zip(points.detach().double().cpu().numpy(), trees)]).to(points)
        return Targets(points, normals, index, borders=borders, reference=reference, basis_weights=basis_weights,
                       basis_used=used, spacing=spacing)

    def _sampling_floor(self, n_points: int) -> float:
        """The chamfer of the template against n_points of its own surface samples: what a
        perfect fit scores against samples of that density (a fixed seed; cached per count)."""
        if n_points not in self._floors:
            t, faces = self._basis[1].template, self.topology.faces.cpu().numpy()
            samples, _ = sample_surface(t, faces, n_points, seed=0)
            self._floors[n_points] = point_chamfer(t, samples)
        return self._floors[n_points]

    def _fit_basis(self, points: torch.Tensor, normals: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor, list[bool]]:
        """Per target, the shape basis' fit to its samples (:func:`.rig_fit.fit_basis`, on
        the CPU in float64): the ARAP reference (B, V, 3) and the weights (B, K). A fit whose
        chamfer is no better than the template's, or above ``basis_max_chamfer_to_floor`` times
        the sampling floor (:meth:`_sampling_floor`), is not used (the template is the
        reference, the weights 0, no anchors toward it): the basis does not describe that target,
        and a partial fit puts the skin in the wrong place (measured with each blendshape held
        out of the rig: cheekPuff_L's fit reaches 2.3x the floor, 1.30 of its motion wrong,
        where the kernel alone ends at 0.47; fits of expressions the rig holds end within 1.1x).
        With ``basis_untangle_passes`` a used fit's self-intersecting faces are smoothed away
        first (:mod:`.untangle`): the kernel follows the fit, crossings included; with
        ``basis_untangle_keep_orientation`` those passes turn no face against the fit's own
        orientation (the rig's rolled lips stay rolled)."""
        if normals is None:
            raise ValueError("DDK: a shape basis needs target normals (its fit matches as the face kernel does)")
        c = self.config
        deltas, arap = self._basis
        floor = self._sampling_floor(points.shape[1])
        references, weights, used = [], [], []
        for y, n in zip(points.detach().double().cpu().numpy(), normals.detach().double().cpu().numpy()):
            fit = best_basis_fit(arap, deltas, y, n, restarts=c.basis_restarts, good_enough=RESTART_ABOVE * floor,
                                 iterations=c.basis_iterations, lower=c.basis_weight_min, upper=c.basis_weight_max,
                                 reverse_weight=c.reverse_weight, normal_weight=c.basis_normal_weight)
            better = fit.chamfer < fit.template_chamfer and fit.chamfer <= c.basis_max_chamfer_to_floor * floor
            reference = fit.vertices
            if better and self._fit_untangler is not None:
                keep = UNTANGLE_BACKTRACKS if c.basis_untangle_keep_orientation else None
                reference = self._fit_untangler.untangle(fit.vertices, c.basis_untangle_passes, count_left=False,
                                                           keep_orientation=keep)[0]
            references.append(reference if better else arap.template)
            weights.append(fit.weights if better else np.zeros_like(fit.weights))
            used.append(bool(better))
        to = lambda a: torch.from_numpy(np.stack(a)).to(self.template.device, self.template.dtype)  # noqa: E731
        return to(references), to(weights), used

    def gradient(self, x: torch.Tensor, targets: Targets, chamfer: bool = True,
                 state: dict | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Gradient of the normalised DDK loss at x (B, V, 3), and the mean-reduced chamfer (B,)
        (None with ``chamfer=False``: a step needs only the assignments, not their distances).

        state: a dict kept across the steps of one run; with it, a compiled kernel (CPU) keeps its
        neighbour lists from step to step (`run` passes one)."""
        if self._fused is not None and state is not None:
            return self._gradient_compiled(x, targets, chamfer, state)
        c = self.config
        d2_xy, idx_xy = targets.index.query(x, 1, distances=chamfer or self._slack_edges)
        idx_xy = idx_xy[..., 0].to(x.device)
        # One KD-tree over x answers both the reverse chamfer and the potential's kNN.
        x_index = PointIndex(x, c.workers)
        d2_yx, idx_yx = x_index.query(targets.points, 1, distances=chamfer)
        idx_yx = idx_yx[..., 0].to(x.device)
        grad = c.lambda_c * E.chamfer_grad(x, targets.points, idx_xy, idx_yx)
        if c.lambda_p > 0:
            _, knn = x_index.query(x, c.potential_k + 1, distances=False)
            grad += c.lambda_p * E.potential_grad(x, drop_self(knn.to(x.device)))
        topo = self.topology
        if topo is not None:
            if c.lambda_e > 0:
                factors = self._edge_factors(d2_xy[..., 0].to(x.device), targets.spacing) if self._slack_edges else None
                grad += c.lambda_e * E.edge_length_grad(x, topo, factors)
            # With the previous state as reference the Laplacian term and its gradient vanish exactly
            # at x itself, so an explicit step sees no Laplacian force (data_specs/README.md).
            if c.lambda_l > 0 and c.laplacian_reference == "template":
                grad += c.lambda_l * E.laplacian_grad(x, topo, self._delta_template.expand_as(x))
            if c.lambda_n > 0:
                if targets.normals is None:
                    raise ValueError("DDK: lambda_n > 0 needs target normals")
                grad += c.lambda_n * E.normal_consistency_grad(x, topo, E.gather_points(targets.normals, idx_xy))
        # The queries already returned the squared distances of the assignments.
        return grad / c.tau, (E.chamfer_mean(d2_xy[..., 0], d2_yx[..., 0]) if chamfer else None)

    def _edge_factors(self, d2: torch.Tensor, spacing: torch.Tensor) -> torch.Tensor:
        """lambda_e's factor (B, E) on every edge, from the squared distances (B, V) of the vertices
        to their nearest target points (lambda_e_off_target)."""
        off = E.off_target_ramp(d2.clamp_min(0.0).sqrt(), spacing, *OFF_TARGET_SPACINGS)
        return E.slack_edge_factors(off, self.topology, self.config.lambda_e_off_target)

    def _gradient_compiled(self, x: torch.Tensor, targets: Targets, chamfer: bool,
                           state: dict) -> tuple[torch.Tensor, torch.Tensor | None]:
        """`gradient` on the CPU, shape by shape: the same neighbour queries answered exactly from
        :mod:`.verlet`'s lists (kept in `state`), the same terms summed by :mod:`.fused_cpu`."""
        c = self.config
        xs = x.detach().double().numpy()
        if "lists" not in state:
            ys = targets.points.double().numpy()
            state["targets_np"] = ys
            state["normals_np"] = targets.normals.double().numpy() if targets.normals is not None else None
            lists = []
            for y, tree in zip(ys, targets.index.trees):  # the targets' KD-trees, built by `prepare`
                lists.append((_forward_lists(y, tree),
                              MovingLists(y, c.potential_k if c.lambda_p > 0 else 0, GRID_CELL * self._template_spacing,
                                          MIN_SKIN * self._template_spacing, MAX_SKIN / 4 * self._template_spacing)))
            state["lists"] = lists
            state.setdefault("previous_x", xs.copy())  # kept from the last level: its speeds size the margins
        if c.lambda_n > 0 and state["normals_np"] is None:
            raise ValueError("DDK: lambda_n > 0 needs target normals")
        grads, cds = [], []
        for b, (forward, moving) in enumerate(state["lists"]):
            ys = state["targets_np"][b]
            step_b = xs[b] - state["previous_x"][b]
            speed = np.sqrt(np.einsum("ij,ij->i", step_b, step_b))
            idx_xy, d2_xy = forward.query(xs[b], speed)
            moving.refresh(xs[b], speed)
            idx_yx, d2_yx = moving.reverse(xs[b])
            knn = moving.knn(xs[b])[0] if c.lambda_p > 0 else None
            normals_at = state["normals_np"][b][idx_xy] if c.lambda_n > 0 else None
            # with slack edges the edge term is summed here, with its factors, instead of in the fused sum
            grad_b = self._fused.gradient(xs[b], ys, idx_xy, idx_yx, knn, normals_at,
                                          c.lambda_c, c.lambda_p, 0.0 if self._slack_edges else c.lambda_e,
                                          c.lambda_l, c.lambda_n, c.laplacian_reference == "template")
            if self._slack_edges:
                factors = self._edge_factors(torch.from_numpy(np.asarray(d2_xy, np.float64))[None],
                                             targets.spacing[b:b + 1].double())
                grad_b = grad_b + c.lambda_e * E.edge_length_grad(torch.from_numpy(xs[b])[None], self.topology,
                                                                  factors)[0].numpy()
            grads.append(grad_b)
            if chamfer:
                cds.append(d2_xy.mean() + d2_yx.mean())
        state["previous_x"] = xs
        grad = torch.from_numpy(np.stack(grads) / c.tau).to(x.dtype)
        return grad, (torch.tensor(cds, dtype=x.dtype) if chamfer else None)

    def arap_target(self, x: torch.Tensor, targets: Targets, j: int, warm: torch.Tensor | None = None,
                    state: dict | None = None) -> torch.Tensor:
        """Minimiser (B, V, 3) of the chamfer anchors plus the ARAP term of step j (solver 'arap').

        warm: a start for the linear solve (the previous step's minimiser; default x).
        state: a dict kept across the steps of one run; the compiled path (CPU) keeps its match
        lists and the one-ring rotations there (each step's refined from the last's).
        """
        c, topo = self.config, self.topology
        state = {} if state is None else state
        if self._compiled_arap is not None:
            return self._arap_target_compiled(x, targets, j, x if warm is None else warm, state)
        idx_xy, idx_yx = self._matches(x, targets, c.normal_weight_at(j))
        q, w = chamfer_anchors(x, targets.points, targets.normals, idx_xy.to(x.device), idx_yx.to(x.device),
                               c.point_to_plane, c.reverse_weight)
        if self._border is not None:
            q, w = self._with_border_anchors(x, targets, q, w)
        reference = None if targets.reference is None else _blend(self.template, targets.reference, c.basis_blend(j))
        if reference is not None and c.basis_anchor_weight > 0:
            q, w = q.clone(), w.clone()
            every = torch.arange(x.shape[1], device=x.device)
            for b in (b for b in range(len(q)) if targets.basis_used[b]):
                _add_anchors(q[b], w[b], every, reference[b], torch.full_like(w[b], c.basis_anchor_weight))
        w = c.lambda_c * w
        lam = c.arap_weight(j)
        reference = self.template if reference is None else reference
        rotations = one_ring_rotations(x, reference, topo, self._adjacency)
        rhs = w.unsqueeze(-1) * q + lam * arap_rhs(reference, topo, rotations, self._adjacency)
        return solve_screened_laplacian(w, lam, rhs, topo, x0=x if warm is None else warm, adjacency=self._adjacency)

    def _matches(self, x: torch.Tensor, targets: Targets, nw: float) -> tuple[torch.Tensor, torch.Tensor]:
        """The chamfer's matches of the face kernel (torch path): (nearest target of every vertex
        (B, V), nearest vertex of every target (B, M)), int64, nearest in (position, nw * normal)."""
        y, y_index = self._match_targets(targets, nw)
        if nw > 0:
            x = torch.cat([x, nw * E.vertex_normals(x, self.topology)], -1)
        _, idx_xy = y_index.query(x, 1, distances=False)
        _, idx_yx = PointIndex(x, self.config.workers).query(y, 1, distances=False)
        return idx_xy[..., 0], idx_yx[..., 0]

    def _match_targets(self, targets: Targets, nw: float) -> tuple[torch.Tensor, PointIndex]:
        """The space the face kernel matches in: the targets as (position, nw * normal) (B, M, 6)
        and their index, or with nw = 0 the points (B, M, 3) and theirs. Across a thin feature
        (the lips, an eyelid) the two sides are near in position but not in normal: matched so, a
        vertex keeps to its own side."""
        if nw <= 0:
            return targets.points, targets.index
        if targets.normals is None:
            raise ValueError("DDK: normal_weight > 0 needs target normals")
        if nw not in targets.augmented:  # a constant weight builds the targets' index once
            targets.augmented.clear()
            y_aug = torch.cat([targets.points, nw * targets.normals], -1)
            targets.augmented[nw] = (y_aug, PointIndex(y_aug, self.config.workers))
        return targets.augmented[nw]

    def _arap_target_compiled(self, x: torch.Tensor, targets: Targets, j: int, warm: torch.Tensor,
                              state: dict) -> torch.Tensor:
        """`arap_target` on the CPU, shape by shape in float64: the same matches answered exactly
        from lists kept across the steps (:mod:`.kd_lists`), the same anchors, and the rotations
        (each refined from the last step's), right-hand side and solve of :mod:`.arap_cpu`."""
        c, arap = self.config, self._compiled_arap
        nw = c.normal_weight_at(j)
        matched = state.get("matched")
        if matched is None or matched[0] is not targets or matched[1] != nw:  # new targets or matching space
            y, y_index = self._match_targets(targets, nw)
            state["matched"] = (targets, nw)  # the object itself: an id can be reused once it is freed
            state["matches"] = [(NearestOfMoving(yb, tree), NearestInMoving(yb))
                                for yb, tree in zip(y.detach().double().numpy(), y_index.trees)]
            state["targets_np"] = (targets.points.double().numpy(),
                                   targets.normals.double().numpy() if targets.normals is not None else None)
            state["fits"] = ([None] * len(x) if targets.reference is None else  # the basis' fits, float64
                             [r if used else None for r, used in
                              zip(targets.reference.detach().double().cpu().numpy(), targets.basis_used)])
        xs, warms = x.detach().double().numpy(), warm.detach().double().numpy()
        ys, ns = state["targets_np"]
        if len(state.get("rotations", ())) != len(xs):  # refined from any start, one set per shape
            state["rotations"] = [arap.identity_rotations() for _ in range(len(xs))]
        rotations = state["rotations"]
        blend = c.basis_blend(j)
        references = [None if r is None else _blend(arap.template, r, blend) for r in state["fits"]]
        lam = c.arap_weight(j)
        solved = []
        for b, (forward, reverse) in enumerate(state["matches"]):
            xb = xs[b]
            xq = np.concatenate([xb, nw * arap.vertex_normals(xb)], 1) if nw > 0 else xb
            idx_xy, idx_yx = forward.query(xq)[0], reverse.query(xq)[0]
            q, w = arap.chamfer_anchors(xb, ys[b], ns[b] if ns is not None else None, idx_xy, idx_yx,
                                        c.point_to_plane, c.reverse_weight)
            if self._border is not None:
                _add_anchors(q, w, self._border[0], *self._border_anchors(xb, targets, b))
            if references[b] is not None and c.basis_anchor_weight > 0:
                _add_anchors(q, w, slice(None), references[b], np.full(len(w), c.basis_anchor_weight))
            w = c.lambda_c * w
            arap.refine_rotations(xb, rotations[b], references[b])
            rhs = w[:, None] * q + lam * arap.rhs(rotations[b], references[b])
            solved.append(arap.solve(w, lam, rhs, warms[b]))
        return torch.from_numpy(np.stack(solved)).to(x.dtype)

    def _untangle(self, x: torch.Tensor, passes: int) -> torch.Tensor:
        """x (B, V, 3) with each shape's self-intersecting faces smoothed, up to `passes` passes
        (:mod:`.untangle`; on the CPU in float64, whatever x's device). A shape that has diverged
        (NaN or inf) is left as it is, for the store writer to refuse with the fix."""
        moved = [self._untangler.untangle(xb, passes, count_left=False)[0] if np.isfinite(xb).all() else xb
                 for xb in x.detach().double().cpu().numpy()]
        return torch.from_numpy(np.stack(moved)).to(x.device, x.dtype)

    def _with_border_anchors(self, x: torch.Tensor, targets: Targets, q: torch.Tensor,
                             w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The chamfer anchors q (B, V, 3), w (B, V) with the border matches (weight border_weight)
        added at the border vertices: each such vertex's anchors are summed as weighted quadratics."""
        border_vertices = self._border[0]
        q, w = q.clone(), w.clone()
        xs = x.detach().double().cpu().numpy()
        idx = torch.from_numpy(border_vertices).to(x.device)
        for b in range(len(xs)):
            qb, wb = self._border_anchors(xs[b], targets, b)
            _add_anchors(q[b], w[b], idx, torch.from_numpy(qb).to(q.dtype).to(x.device),
                         torch.from_numpy(wb).to(w.dtype).to(x.device))
        return q, w

    def _border_anchors(self, x: np.ndarray, targets: Targets, b: int) -> tuple[np.ndarray, np.ndarray]:
        """Shape b's border matches at x (V, 3) float64: anchor positions (n, 3) and weights (n,)
        (border_weight included) of the template's n border vertices, in their order."""
        border_vertices, edges, along, faces = self._border
        edge, edge_outward, tree = targets.borders[b]
        xb = x[border_vertices]
        outward = mesh_border_outward(x, faces, edges)[border_vertices]
        qb, wb = border_anchors(xb, outward, edge, edge_outward, tree, self.config.border_reverse_weight)
        qb = smooth_along_border(qb, wb, xb, along, BORDER_SMOOTHING_PASSES)
        # a running mean over the steps: matches that switch on and off from step to step
        # would otherwise shake the border back and forth (the trajectories the model imitates)
        pull = (qb - xb) * wb[:, None]
        if b in targets.border_memory:
            old_pull, old_wb = targets.border_memory[b]
            pull = (1.0 - BORDER_PULL_MEMORY) * old_pull + BORDER_PULL_MEMORY * pull
            wb = (1.0 - BORDER_PULL_MEMORY) * old_wb + BORDER_PULL_MEMORY * wb
        targets.border_memory[b] = (pull, wb)
        qb = xb + pull / np.maximum(wb, 1e-300)[:, None]
        return qb, self.config.border_weight * wb

    def step(self, x: torch.Tensor, targets: Targets, j: int, generators: Sequence[torch.Generator],
             state: dict | None = None) -> torch.Tensor:
        """x_{j+1} = x_j - eta * grad L(x_j) + N(0, sigma_j^2 I); one generator per shape.

        With solver 'arap': x_{j+1} = x_j + eta (x*_j - x_j) + noise, x*_j from :meth:`arap_target`;
        `state` (a dict kept across the steps of one run) carries x*_j and x*_{j-1}: the next solve
        starts from 2 x*_j - x*_{j-1}.
        """
        start = x
        if self.config.solver == "arap":
            state = {} if state is None else state
            # the solve starts from the last two minimisers extrapolated: they move steadily from
            # step to step (a ramp toward a rig's fit most of all), so it needs fewer iterations
            # (CG's 1e-5 tolerance decides the result, not the start)
            warm, before = state.get("x_star"), state.get("x_star_before")
            state["x_star_before"] = warm
            if warm is not None and before is not None:
                warm = 2.0 * warm - before
            state["x_star"] = self.arap_target(x, targets, j, warm, state)
            x = x + self.config.eta * (state["x_star"] - x)
        else:
            grad, _ = self.gradient(x, targets, chamfer=False, state=state)
            surface = self.config.surface_weight(j)
            if surface > 0:
                grad = grad + (surface / self.config.tau) * self._surface_pull(x, targets, state)
            passes = self.config.smoothing(j) if self._smoothing_graph is not None else 0
            if passes:
                grad = E.smooth_over_graph(grad, self._smoothing_graph, passes)
            if self.config.lambda_s_reverse > 0 and self.config.level(j) is None:
                # after the smoothing: the pull is on whole faces already, and it is to reach the tips
                grad = grad + (self.config.lambda_s_reverse / self.config.tau) * self._reverse_face_pull(x, targets)
            x = x - self.config.eta * grad
        mu = self.config.tangential(j)
        if mu > 0:
            weights = self.config.tangential_weights
            density = self._vertex_density(x, state, j) if weights == "feature" else None
            weights = "area" if weights == "feature" and density is None else weights
            if self._fused is not None:
                moves = np.stack([self._fused.tangential(xb, weights, None if density is None else density[b])
                                  for b, xb in enumerate(x.detach().double().numpy())])
                x = x + mu * torch.from_numpy(moves).to(x.dtype)
            else:
                x = x + mu * E.tangential_relaxation(
                    x, self.topology, weights, None if density is None else torch.from_numpy(density).to(x))
        sigma = self.config.noise_std(j)
        if sigma > 0:
            x = x + sigma * _noise(x, generators)
        if self.config.orientation_backtracks > 0:
            x, _ = clip_reversing_step(start, x, self.topology.faces, self.config.orientation_backtracks)
        if self._transport is not None and self.config.transport_step_at(j) > 0:
            x = self._transported(x, state, j)
        if self.config.unzip_step_at(j) > 0:
            x = self._unzipped(x, state, j)
        return x

    def unzip_fields(self, points: torch.Tensor, normals: torch.Tensor | None) -> list[tuple]:
        """Per target of points (B, M, 3), normals (B, M, 3) (``unzip_step``): its samples and
        normals (M, 3), a KD-tree over them, their median spacing and their directions toward the
        body (M, 3) (:func:`.unzip.body_directions`), on the CPU in float64."""
        return [(y, n, tree, median_spacing(y, tree), body_directions(y, n, tree))
                for y, n, tree in _samples_on_cpu(points, normals, "unzip_step > 0 needs target normals (a bridging "
                                                  "edge's midpoint is tested against the samples' tangent planes)")]

    def _unzipped(self, x: torch.Tensor, state: dict | None, j: int) -> torch.Tensor:
        """x (B, V, 3) after step j's unzipping (:mod:`.unzip`): the ends of the edges that bridge
        a gap of the final target slide toward its body; a move that would turn a face over is
        clipped (TRANSPORT_BACKTRACKS)."""
        fields = _unzip_state(state, "unzip_step > 0")
        edges, faces = self.topology.edges.cpu().numpy(), self.topology.faces.cpu().numpy()
        moves = []
        for b, (xb, field) in enumerate(zip(x.detach().double().cpu().numpy(), fields)):
            _, _, _, spacing, toward = field
            nearest, bridging = self._bridging(xb, edges, field, state, b)
            moves.append(unzip_moves(xb, faces, edges, bridging, toward[nearest], self.config.unzip_step_at(j) * spacing))
        moves = np.stack(moves)
        moving = np.abs(moves).sum((0, 2)) > 0
        if not moving.any():
            return x
        # only the faces around a moved vertex can turn over: the guard checks those alone
        near = torch.from_numpy(np.flatnonzero(moving[faces].any(1))).to(x.device)
        after = x + torch.from_numpy(moves).to(x.device, x.dtype)
        return clip_reversing_step(x, after, self.topology.faces[near], TRANSPORT_BACKTRACKS)[0]

    def _webs(self, xs: np.ndarray, state: dict | None) -> list[np.ndarray]:
        """Per shape of xs (B, V, 3) float64: (V,) 1.0 at the ends of the edges that bridge a gap of
        its final target and within WEB_RINGS edges of them (:func:`.unzip.web_vertices`), else 0.0: the vertices
        ``transport_hold_webs`` holds out of the transport's need."""
        edges = self.topology.edges.cpu().numpy()
        return [web_vertices(self._bridging(xb, edges, field, state, b)[1], edges, len(xb)).astype(np.float64)
                for b, (xb, field) in enumerate(zip(xs, _unzip_state(state, "transport_hold_webs")))]

    def _bridging(self, xb: np.ndarray, edges: np.ndarray, field: tuple, state: dict | None,
                  b: int) -> tuple[np.ndarray, np.ndarray]:
        """Shape b's vertices xb (V, 3) float64 against its unzip field (:meth:`unzip_fields`):
        each vertex's nearest target sample (V,) and which edges (E, 2) bridge a gap of the target
        (E,) bool (:func:`.unzip.bridging_edges` at ``unzip_gap``)."""
        y, n, tree, spacing, _ = field
        _, nearest = _nearest_in_final(state, b, tree, xb)
        return nearest, bridging_edges(nearest, edges, y, n, tree, spacing, self.config.unzip_gap)

    def _transported(self, x: torch.Tensor, state: dict | None, j: int) -> torch.Tensor:
        """x (B, V, 3) after one vertex transport (:mod:`.transport`) of step j toward the density
        the tangential relaxation asks for (``tangential_weights = "feature"``; even area
        otherwise), on the CPU in float64; a move that would turn a face over is clipped
        (TRANSPORT_BACKTRACKS)."""
        density = self._vertex_density(x, state, j) if self.config.tangential_weights == "feature" else None
        step = self.config.transport_step_at(j)
        xs = x.detach().double().cpu().numpy()
        held = self._webs(xs, state) if self.config.transport_hold_webs else [None] * len(xs)
        moved = np.stack([xb + self._transport.moves(xb, step, None if density is None else density[b], held[b])
                          for b, xb in enumerate(xs)])
        after = torch.from_numpy(moved).to(x.device, x.dtype)
        return clip_reversing_step(x, after, self.topology.faces, TRANSPORT_BACKTRACKS)[0]

    def _surface_pull(self, x: torch.Tensor, targets: Targets, state: dict | None) -> torch.Tensor:
        """(B, V, 3) the pull of ``lambda_s``'s surface samples (:mod:`.surface_pull`) on x (B, V, 3):
        surface_samples x V points per shape, drawn on the CPU from each shape's generator (which
        `run` keeps in state["surface_rngs"], seeded by the shape's seed, so both paths draw the
        same points), their nearest target points from the targets' index."""
        if self.config.surface_quadrature == "centroids":
            return self._centroid_pull(x, targets, {} if state is None else state)
        if state is None or state.get("surface_rngs") is None:
            raise ValueError("DDK: lambda_s > 0 draws surface samples from per-shape generators; step through `run`, "
                             "or pass state={'surface_rngs': [numpy Generator per shape]}")
        faces = self.topology.faces
        faces_np = faces.cpu().numpy()
        n = max(1, int(round(self.config.surface_samples * x.shape[1])))
        drawn = [SP.sample_faces(xb, faces_np, n, rng)
                 for xb, rng in zip(x.detach().double().cpu().numpy(), state["surface_rngs"])]
        face = torch.from_numpy(np.stack([d[0] for d in drawn])).to(x.device)
        bary = torch.from_numpy(np.stack([d[1] for d in drawn])).to(x.device, x.dtype)
        points = torch.stack([SP.sample_points(x[b], faces, face[b], bary[b]) for b in range(len(x))])
        _, idx = targets.index.query(points, 1, distances=False)
        nearest = E.gather_points(targets.points, idx[..., 0].to(x.device))
        return torch.stack([SP.surface_pull(points[b], nearest[b], faces[face[b]], bary[b], SP.vertex_areas(x[b], faces),
                                             SP.SURFACE_AREA_CLIP) for b in range(len(x))])

    def _reverse_face_pull(self, x: torch.Tensor, targets: Targets) -> torch.Tensor:
        """(B, V, 3) ``lambda_s_reverse``: the gradient of sum_q |c(q) - q|^2 over the target points
        q, c(q) the centroid of the face of x (B, V, 3) whose centroid is nearest to q: each such
        face's corners get 2 (c - q) / 3. The nearest centroids come from a fresh index per step
        (a KD-tree per shape on the CPU)."""
        faces = self.topology.faces
        centroids = SP.face_centroids(x, faces)  # (B, F, 3)
        idx = PointIndex(centroids, self.config.workers).query(targets.points, 1, distances=False)[1][..., 0]
        idx = idx.to(x.device)
        pulls = (2.0 / 3.0) * (E.gather_points(centroids, idx) - targets.points)  # (B, M, 3)
        per_face = pulls.new_zeros(centroids.shape).scatter_add_(1, idx.unsqueeze(-1).expand_as(pulls), pulls)
        return sum(E.add_rows(per_face, faces[:, k], x.shape[1]) for k in range(3))

    def _centroid_pull(self, x: torch.Tensor, targets: Targets, state: dict) -> torch.Tensor:
        """(B, V, 3) ``surface_quadrature = "centroids"``: the pull of the faces' centroids
        (:func:`.surface_pull.centroid_pull`). On the compiled path their nearest target points
        come from Verlet lists of their own over the vertex lists' grids (kept in state; exact, as
        a KD-tree query), elsewhere from the targets' index."""
        faces = self.topology.faces
        centroids = SP.face_centroids(x, faces)  # (B, F, 3)
        if self._fused is not None and "lists" in state:
            cs = centroids.detach().double().numpy()
            if "centroid_lists" not in state:
                state["centroid_lists"] = [ForwardLists(forward.levels, forward.min_skin, forward.max_skin)
                                           for forward, _ in state["lists"]]
                state.setdefault("previous_centroids", cs.copy())
            idx = []
            for b, lists in enumerate(state["centroid_lists"]):
                moved = cs[b] - state["previous_centroids"][b]
                idx.append(lists.query(cs[b], np.sqrt(np.einsum("ij,ij->i", moved, moved)))[0])
            state["previous_centroids"] = cs.copy()
            idx = torch.from_numpy(np.stack(idx))
        else:
            idx = targets.index.query(centroids, 1, distances=False)[1][..., 0]
        nearest = E.gather_points(targets.points, idx.to(x.device))
        return torch.stack([SP.centroid_pull(x[b], faces, centroids[b], nearest[b], SP.vertex_areas(x[b], faces),
                                             SP.SURFACE_AREA_CLIP) for b in range(len(x))])

    def feature_sizes(self, points: torch.Tensor, normals: torch.Tensor | None) -> list[tuple[cKDTree, np.ndarray]]:
        """Per target of points (B, M, 3), normals (B, M, 3): a KD-tree over its samples and their
        feature sizes (M,) (``tangential_weights = "feature"``: :func:`.feature_size.feature_size`),
        on the CPU in float64."""
        return [(tree, feature_size(y, n, self.config.feature_size_cap, tree))
                for y, n, tree in _samples_on_cpu(points, normals, "tangential_weights = 'feature' needs target normals "
                                                  "(the feature size looks for samples facing against each other)")]

    def _vertex_density(self, x: torch.Tensor, state: dict | None, j: int) -> np.ndarray | None:
        """(B, V) the vertex density asked for at each vertex of x (B, V, 3) in step j: the
        `density_factors` of the feature size at its nearest sample of the final target (whatever
        level the step deforms toward: the limbs to come get their vertices before they grow),
        faded out with the distance to it (`faded_off_target`, FEATURE_REACH), or None once the
        ratio has fallen to 1 (the plain area weights)."""
        c = self.config
        ratio = c.feature_ratio(j)
        if ratio <= 1.0:
            return None
        if state is None or state.get("feature_sizes") is None:
            raise ValueError("DDK: tangential_weights = 'feature' needs the targets' feature sizes; step through "
                             "`run`, or pass state={'feature_sizes': kernel.feature_sizes(points, normals)}")
        xs = x.detach().double().cpu().numpy()
        reach = FEATURE_REACH * c.feature_size_cap
        out = []
        for b, (xb, (tree, size)) in enumerate(zip(xs, state["feature_sizes"])):
            distance, nearest = _nearest_in_final(state, b, tree, xb)
            out.append(faded_off_target(density_factors(size[nearest], c.feature_size_cap, ratio), distance, reach))
        return np.stack(out)

    def run_scope(self, points: torch.Tensor, normals: torch.Tensor | None, seeds: Sequence[int]) -> dict:
        """What `run` keeps for the whole run of the final targets points (B, M, 3), normals
        (B, M, 3) with these seeds, through every level: the state each level's steps start from
        (a caller stepping by hand passes a copy of it as `step`'s state)."""
        c = self.config
        # "feature": the final targets' sizes steer the relaxation from the start, through every level
        sizes = (self.feature_sizes(points, normals) if c.tangential_weights == "feature"
                 and max(c.tangential_smoothing, c.tangential_smoothing_end) > 0 else None)
        # lambda_s with random points: one generator per shape for them, kept across the levels
        rngs = ([np.random.default_rng([SURFACE_SEED, int(seed)]) for seed in seeds]
                if c.lambda_s > 0 and c.surface_quadrature == "random" else None)
        return {"feature_sizes": sizes, "surface_rngs": rngs,
                "unzip": self.unzip_fields(points, normals) if c.unzip_step > 0 else None,
                "final_nearest": {}}  # the final targets' nearest samples: they hold at every level

    def run(
        self,
        points: torch.Tensor,
        normals: torch.Tensor | None,
        seeds: Sequence[int],
        progress: Callable[[int], None] | None = None,
        levels: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> KernelResult:
        """Deform the template toward every target of the batch and keep the equispaced frames.

        Args:
            points: (B, M, 3) target points; normals: (B, M, 3) or None.
            seeds: one integer per shape; the noise of shape b depends only on seeds[b], so a
                shape's trajectory does not depend on which batch it was computed in.
            progress: called with the number of steps done after every step.
            levels: with ``coarse_to_fine_levels`` > 0, the coarse-to-fine targets: points and
                normals (B, L, M', 3), L = coarse_to_fine_levels, roundest first
                (`pipeline.geometry.scale_space.level_targets`); step j deforms toward row
                ``config.level(j)``, and toward `points` once that is None.
        """
        c = self.config
        if len(seeds) != points.shape[0]:
            raise ValueError(f"DDK: got {len(seeds)} seeds for {points.shape[0]} shapes")
        if c.coarse_to_fine_levels and (levels is None or levels[0].shape[:2] != (points.shape[0], c.coarse_to_fine_levels)):
            raise ValueError(f"DDK: coarse_to_fine_levels = {c.coarse_to_fine_levels} needs levels of shape "
                             f"(B={points.shape[0]}, {c.coarse_to_fine_levels}, M, 3), got "
                             f"{None if levels is None else tuple(levels[0].shape)}")
        generators = [torch.Generator().manual_seed(int(s)) for s in seeds]
        x = self.template.unsqueeze(0).expand(points.shape[0], -1, -1).clone()
        kept = [x]
        scope = self.run_scope(points, normals, seeds)
        state: dict = dict(scope)
        row = -1  # no row yet: level(j) is None or >= 0
        for j in range(c.steps):
            if c.level(j) != row:
                # a new chamfer target: the neighbour lists of the last one do not hold for it, but
                # the last positions do (the new lists' margins follow the vertices' speed)
                carried = {key: state[key] for key in MOTION_KEYS if key in state}
                row, state = c.level(j), {**scope, **carried}
                targets = (self.prepare(points, normals) if row is None
                           else self.prepare(levels[0][:, row], None if normals is None else levels[1][:, row]))
            x = self.step(x, targets, j, generators, state)
            if self._untangler is not None and ((j + 1) % c.untangle_every == 0 or j == c.steps - 1):
                x = self._untangle(x, FINAL_PASSES if j == c.steps - 1 else 1)
            if (j + 1) % c.interval == 0:
                kept.append(x)
            if progress is not None:
                progress(j + 1)
        _, final_cd = self.gradient(x, targets, state=state)
        frames = torch.stack(kept[::-1], dim=1)  # (B, K, V, 3), t = 0 first
        return KernelResult(frames=frames, final_chamfer=final_cd, basis_weights=targets.basis_weights)


def _unzip_state(state: dict | None, needed_by: str) -> list[tuple]:
    """The targets' unzip fields (:meth:`DeformationKernel.unzip_fields`) that `run` keeps in
    state["unzip"]; ValueError naming `needed_by` (the field that asked) when they are not there."""
    if state is None or state.get("unzip") is None:
        raise ValueError(f"DDK: {needed_by} needs the targets' unzip fields; step through `run`, or pass "
                         "state={'unzip': kernel.unzip_fields(points, normals)}")
    return state["unzip"]


def _forward_lists(y: np.ndarray, tree: cKDTree) -> ForwardLists:
    """Verlet lists for the nearest of the fixed samples y (M, 3) float64 (tree: a KD-tree over
    them) to moving points: grids of GRID_CELL sample spacings and coarser, margins in spacings."""
    spacing = median_spacing(y, tree)
    grids = [UniformGrid(y, GRID_CELL * spacing * 4**level, tree) for level in range(GRID_LEVELS)]
    return ForwardLists(grids, MIN_SKIN * spacing, MAX_SKIN * spacing)


def _nearest_in_final(state: dict | None, b: int, tree: cKDTree, xb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance (V,) and index (V,) of the nearest final-target sample (the points of `tree`) to
    each vertex of shape b's xb (V, 3) float64, as ``tree.query(xb)``. Within `run`
    (state["final_nearest"]) from Verlet lists over the samples kept across its steps and levels
    (exact; the relaxation's density, the unzipping and the transport ask it about nearby
    positions every step), else from the tree."""
    cache = None if state is None else state.get("final_nearest")
    if cache is None:
        return tree.query(xb)
    entry = cache.get(b)
    if entry is None:
        entry = cache[b] = [_forward_lists(np.ascontiguousarray(tree.data, dtype=np.float64), tree), xb]
    lists, previous = entry
    moved = xb - previous
    index, d2 = lists.query(xb, np.sqrt(np.einsum("ij,ij->i", moved, moved)))
    entry[1] = xb.copy()
    return np.sqrt(d2), index


def _samples_on_cpu(points: torch.Tensor, normals: torch.Tensor | None,
                    missing: str) -> list[tuple[np.ndarray, np.ndarray, cKDTree]]:
    """Per target of points (B, M, 3), normals (B, M, 3): its samples and normals (M, 3) float64 on
    the CPU and a KD-tree over the samples. Raises ValueError("DDK: " + missing) without normals."""
    if normals is None:
        raise ValueError(f"DDK: {missing}")
    return [(y, n, cKDTree(y)) for y, n in zip(points.detach().double().cpu().numpy(),
                                               normals.detach().double().cpu().numpy())]


def _add_anchors(q, w, rows, q_more, w_more) -> None:
    """Add the anchors (q_more, w_more) to one shape's q (V, 3), w (V,) at the given rows, in place
    (numpy arrays or torch tensors): w |x - q|^2 + w' |x - q'|^2 is (w + w') |x - m|^2 plus a
    constant, m the weighted mean of q and q'."""
    w_old = w[rows] * 1.0  # a copy: basic indexing (a slice) would give a view that the next line changes
    w[rows] = w_old + w_more
    q[rows] = (w_old[:, None] * q[rows] + w_more[:, None] * q_more) / w[rows][:, None]


def _blend(template, reference, s: float):
    """template + s (reference - template), or reference itself at s = 1 (numpy or torch)."""
    return reference if s >= 1.0 else template + s * (reference - template)


def _noise(x: torch.Tensor, generators: Sequence[torch.Generator]) -> torch.Tensor:
    # Drawn on the CPU from per-shape generators so that results do not depend on the batch
    # composition or the device.
    eps = torch.stack([torch.randn(x.shape[1:], generator=g, dtype=torch.float32) for g in generators])
    return eps.to(x.device, x.dtype)
