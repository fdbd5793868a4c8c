"""The closed vocabularies of the specs and the command lines: one tuple per choice (the spec
validates against it, the CLIs type their options as Literal of it), and the --device rule."""

from __future__ import annotations

TASKS = ("pointcloud", "mesh", "face")
NORMALIZATIONS = ("unit_bbox", "unit_sphere", "none")
SAMPLINGS = ("montecarlo", "poisson")
TEMPLATE_KINDS = ("average", "sphere", "given", "gaussian")
LAPLACIAN_REFERENCES = ("previous", "template")
# How the tangential relaxation weighs a vertex's neighbours: equally, or by their vertex areas
TANGENTIAL_WEIGHTS = ("uniform", "area", "feature")
SURFACE_QUADRATURES = ("random", "centroids")
# What the levels cut to the target's inside are: the flow's levels cut to it, or its inside grown
# from a deep point by distance inside it
INSIDE_KINDS = ("flow", "grown")
DDK_SOLVERS = ("gradient", "arap")
MODEL_SIZES = ("tiny", "small", "paper")
CONDITIONINGS = ("none", "latent")
PRIORS = ("normal", "flow")
KERNELS = ("ddk", "gdk")
STEP_SAMPLINGS = ("uniform", "motion", "template", "template_only")
TARGETS = ("step", "data_end")
# What the data-end rule feeds phi: the stored DDK frames, or the states its sampler passes through
DATA_END_INPUTS = ("frames", "sampler")
LATENT_PATHWAYS = ("film", "concat", "basis")
# Where a training shape's z comes from: a PointNet encoder of its target points, or the
# standardised coefficients of its DDK data end on the basis's principal directions
LATENT_CODES = ("encoder", "projection")
# How phi sees a point: its coordinates, or those plus sin/cos of them at octave frequencies
POINT_ENCODINGS = ("xyz", "fourier")
LATENT_SCHEDULES = ("joint", "staged")
DEVICES = ("auto", "cpu", "cuda")  # --device of both command lines: auto = CUDA when visible
# The evaluation protocol's choices (trainer.metrics): per-cloud normalisation before the metrics
# (shape_unit is DPM3D's: std of the coordinates; shape_sphere: the unit ball), the JSD's grid
# (dpm3d: PointFlow/DPM3D's published one; cube: [-1, 1]^3) and how EMD is computed.
METRIC_NORMALIZATIONS = ("shape_bbox", "shape_unit", "shape_sphere", "global", "none")
JSD_MODES = ("dpm3d", "cube")
EMD_MODES = ("approx", "exact", "none")


def device_kind(requested: str, cuda_available: bool) -> str:
    """'cpu' or 'cuda' for a --device value (DEVICES; auto = CUDA when torch sees one). Both command
    lines turn it into a torch.device (data_specs does not import torch); ValueError names the fix."""
    if requested not in DEVICES:
        raise ValueError(f"--device must be one of {', '.join(DEVICES)}, got {requested!r}")
    if requested == "auto":
        return "cuda" if cuda_available else "cpu"
    if requested == "cuda" and not cuda_available:
        raise ValueError("--device cuda: torch sees no CUDA device (install a CUDA build of torch, or use --device cpu)")
    return requested
