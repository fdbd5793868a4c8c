"""The regressor phi(x_t, t[, z]) -> per-vertex offset (DDM, appendix "Point transformer network").

A PointNet++ single-scale-grouping segmentation backbone with:

* a two-layer MLP on the vertex coordinates as the only input (no normals, no faces);
* a sinusoidal time embedding driving scale-and-shift (FiLM) modulation before the feature
  layers of the input stem and of every set-abstraction / feature-propagation block;
* one transformer block over the centroids between two consecutive set-abstraction blocks;
* a three-layer linear head regressing the offset, its last layer zero-initialised so an
  untrained model is the identity step x_{t-1} = x_t + 0.

Shape letters: B batch, N points, M centroids, K neighbours per centroid, C channels,
D latent dimension, E time-embedding dimension.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import torch
from torch import Tensor, nn

from data_specs.spec import CONDITIONINGS, LATENT_CODES, LATENT_PATHWAYS, MODEL_SIZES, POINT_ENCODINGS

from .pointnet import ball_query, farthest_point_sample, index_points, three_nn_interpolate

__all__ = [
    "SIZES",
    "CONDITIONINGS",
    "ModelConfig",
    "PointTransformerRegressor",
    "SinusoidalTimeEmbedding",
    "SetAbstraction",
    "FeaturePropagation",
    "TransformerBlock",
    "FiLM",
    "VertexBasis",
    "sinusoidal_embedding",
    "fourier_features",
    "fourier_width",
    "FOURIER_OCTAVES",
    "build_model",
    "count_parameters",
]

SIZES = MODEL_SIZES
# LATENT_PATHWAYS, how z reaches the per-point features: "film" only through the FiLM modulations
# (with the time embedding); "concat" also concatenated to every point's input and to the head's;
# "basis" FiLM plus a linear shape basis over the template's vertices (`VertexBasis`).

# --------------------------------------------------------------------------------------------
# Time embedding and modulation
# --------------------------------------------------------------------------------------------


def sinusoidal_embedding(t: Tensor, dim: int, scale: float = 1000.0, max_period: float = 10000.0) -> Tensor:
    """DDPM sinusoidal features of t (B,) in [0, 1] -> (B, dim); t is scaled by `scale` first."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=t.device, dtype=t.dtype) / half)
    args = (t * scale).unsqueeze(-1) * freqs
    return torch.cat([torch.sin(args), torch.cos(args)], dim=-1)


FOURIER_OCTAVES = 6  # frequencies pi * 2^0 .. pi * 2^5: down to 1/32 of a unit box


def fourier_width(octaves: int = FOURIER_OCTAVES) -> int:
    """Width of `fourier_features` of one 3D point: the 3 coordinates, a sine and a cosine per octave each."""
    return 3 + 6 * octaves


def fourier_features(x: Tensor, octaves: int = FOURIER_OCTAVES) -> Tensor:
    """x (*, 3) -> (*, 3 + 6 * octaves): x, then sin(pi 2^j x_c) for every j, c (j outer), then the
    same cosines. An MLP on raw coordinates is biased to smooth functions of them (Tancik et al.
    2020); these features let phi's per-point offsets vary as fast as a vessel's lip or neck does."""
    freqs = math.pi * 2.0 ** torch.arange(octaves, device=x.device, dtype=x.dtype)
    angles = (x.unsqueeze(-2) * freqs.unsqueeze(-1)).flatten(-2)  # (*, octaves * 3)
    return torch.cat([x, torch.sin(angles), torch.cos(angles)], dim=-1)


class SinusoidalTimeEmbedding(nn.Module):
    """t (B,) in [0, 1] (normalised diffusion time t/T) -> embedding (B, dim)."""

    def __init__(self, dim: int):
        super().__init__()
        if dim % 2:
            raise ValueError(f"time embedding dim must be even, got {dim}")
        self.dim = dim
        self.mlp = nn.Sequential(nn.Linear(dim, 4 * dim), nn.SiLU(), nn.Linear(4 * dim, dim))

    def forward(self, t: Tensor) -> Tensor:
        return self.mlp(sinusoidal_embedding(t, self.dim))


class FiLM(nn.Module):
    """Scale-and-shift modulation: h (B, *, C), cond (B, Cc) -> h * (1 + scale) + shift."""

    def __init__(self, cond_dim: int, channels: int):
        super().__init__()
        self.proj = nn.Linear(cond_dim, 2 * channels)

    def forward(self, h: Tensor, cond: Tensor) -> Tensor:
        scale, shift = self.proj(cond).chunk(2, dim=-1)
        shape = (cond.shape[0],) + (1,) * (h.dim() - 2) + (h.shape[-1],)
        return h * (1 + scale.view(shape)) + shift.view(shape)


class ModulatedMLP(nn.Module):
    """Shared per-point MLP, Linear -> LayerNorm -> [FiLM on the first layer] -> SiLU.

    h (B, *, C_in), cond (B, Cc) -> (B, *, widths[-1]).
    """

    def __init__(self, in_channels: int, widths: tuple[int, ...], cond_dim: int):
        super().__init__()
        dims = (in_channels, *widths)
        self.linears = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:]))
        self.norms = nn.ModuleList(nn.LayerNorm(c) for c in widths)
        self.film = FiLM(cond_dim, widths[0])
        self.act = nn.SiLU()

    def forward(self, h: Tensor, cond: Tensor) -> Tensor:
        for i, (linear, norm) in enumerate(zip(self.linears, self.norms)):
            h = norm(linear(h))
            if i == 0:
                h = self.film(h, cond)
            h = self.act(h)
        return h


# --------------------------------------------------------------------------------------------
# PointNet++ blocks and the transformer block
# --------------------------------------------------------------------------------------------


class SetAbstraction(nn.Module):
    """Single-scale grouping: FPS + ball query + shared MLP on [relative xyz, feats] + max-pool.

    xyz (B, N, 3), feats (B, N, C), cond (B, Cc) -> centroids (B, M, 3), feats (B, M, C_out),
    with M = min(npoint, N).
    """

    def __init__(self, npoint: int, radius: float, nsample: int, in_channels: int,
                 widths: tuple[int, ...], cond_dim: int):
        super().__init__()
        self.npoint, self.radius, self.nsample = npoint, radius, nsample
        self.mlp = ModulatedMLP(in_channels + 3, widths, cond_dim)

    def forward(self, xyz: Tensor, feats: Tensor, cond: Tensor) -> tuple[Tensor, Tensor]:
        m = min(self.npoint, xyz.shape[1])
        centroids = index_points(xyz, farthest_point_sample(xyz.detach(), m))
        group = ball_query(self.radius, self.nsample, xyz.detach(), centroids.detach())  # (B, M, K)
        # Offsets in radius units keep the first layer's input O(1) at every level.
        rel = (index_points(xyz, group) - centroids.unsqueeze(2)) / self.radius
        h = torch.cat([rel, index_points(feats, group)], dim=-1)  # (B, M, K, 3 + C)
        return centroids, self.mlp(h, cond).amax(dim=2)


class FeaturePropagation(nn.Module):
    """3-NN interpolation of coarse features onto the denser level, concat skip, shared MLP.

    xyz_dense (B, N, 3), xyz_sparse (B, M, 3), feats_dense (B, N, C_skip),
    feats_sparse (B, M, C), cond (B, Cc) -> (B, N, C_out).
    """

    def __init__(self, in_channels: int, widths: tuple[int, ...], cond_dim: int):
        super().__init__()
        self.mlp = ModulatedMLP(in_channels, widths, cond_dim)

    def forward(self, xyz_dense: Tensor, xyz_sparse: Tensor, feats_dense: Tensor,
                feats_sparse: Tensor, cond: Tensor) -> Tensor:
        interp = three_nn_interpolate(xyz_dense.detach(), xyz_sparse.detach(), feats_sparse)
        return self.mlp(torch.cat([interp, feats_dense], dim=-1), cond)


class TransformerBlock(nn.Module):
    """Pre-LayerNorm self-attention + MLP with residuals over centroid tokens.

    xyz (B, M, 3), feats (B, M, C) -> (B, M, C). A learned positional encoding of the centroid
    coordinates is added to the tokens first.
    """

    def __init__(self, channels: int, n_heads: int, mlp_ratio: int = 2):
        super().__init__()
        self.pos = nn.Sequential(nn.Linear(3, channels), nn.SiLU(), nn.Linear(channels, channels))
        self.norm1 = nn.LayerNorm(channels)
        self.attn = nn.MultiheadAttention(channels, n_heads, batch_first=True)
        self.norm2 = nn.LayerNorm(channels)
        self.mlp = nn.Sequential(
            nn.Linear(channels, mlp_ratio * channels), nn.SiLU(), nn.Linear(mlp_ratio * channels, channels)
        )

    def forward(self, xyz: Tensor, feats: Tensor) -> Tensor:
        h = feats + self.pos(xyz)
        q = self.norm1(h)
        h = h + self.attn(q, q, q, need_weights=False)[0]
        return h + self.mlp(self.norm2(h))


class VertexBasis(nn.Module):
    """A linear shape basis over the template's vertices, gated by time: the "basis" z pathway.

    forward(z (B, D), temb (B, E)) -> (B, V, 3) = g(t) * sum_d z_d W_d, with W (V, 3, D) and the
    gain g(t) = 1 + a linear map of the time embedding (zero-initialised, so g = 1 at the start).

    The DDK keeps every template vertex's identity along its trajectory, so a shape is a
    displacement field over the template's V vertices, and a linear map from z to that field is
    a morphable model (a learned PCA) of the data ends.  It carries the coarse shape, which a
    per-point network reaches only slowly (measured: PCA of the data ends covers the pottery test
    vessels better than phi's reconstructions); phi adds what is not linear in z.  The gain lets
    the same basis serve every frame: with the data-end target and sampler inputs the remaining
    displacement at frame k is a known fraction of the whole one.  V is fixed by the template.
    """

    def __init__(self, n_vertices: int, latent_dim: int, time_dim: int):
        super().__init__()
        if n_vertices < 1:
            raise ValueError("the basis pathway needs the template's vertex count (ModelConfig.n_vertices >= 1)")
        self.weight = nn.Parameter(torch.zeros(n_vertices, 3, latent_dim))
        self.gain = nn.Linear(time_dim, 1)
        nn.init.zeros_(self.gain.weight)
        nn.init.zeros_(self.gain.bias)

    @torch.no_grad()
    def initialize(self, directions: Tensor) -> None:
        """Set W from directions (D', V, 3), D' <= D (e.g. principal directions of the data ends
        in phi's units); the remaining columns stay as they are."""
        d = directions.shape[0]
        if directions.shape[1:] != self.weight.shape[:2] or d > self.weight.shape[2]:
            raise ValueError(f"basis directions must be (<= {self.weight.shape[2]}, {self.weight.shape[0]}, 3), "
                             f"got {tuple(directions.shape)}")
        self.weight[:, :, :d] = directions.permute(1, 2, 0).to(self.weight)

    def forward(self, z: Tensor, temb: Tensor) -> Tensor:
        field = torch.einsum("vcd,bd->bvc", self.weight, z)
        return (1.0 + self.gain(temb)).unsqueeze(-1) * field


# --------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------

_PRESETS: dict[str, dict] = {
    # Sized for CPU training: >= 30 samples/s of 2048 points on 2 cores (forward+backward+AdamW).
    "tiny": dict(
        in_channels=32, time_dim=64, head_hidden=64,
        sa_npoint=(128, 32), sa_radius=(0.2, 0.4), sa_nsample=(16, 16),
        sa_mlps=((32, 32, 64), (64, 64, 128)), fp_mlps=((128, 64), (64,)),
        transformer_level=0, n_heads=2, transformer_mlp_ratio=2,
    ),
    # Half the paper's channels (about a quarter of its weights) and a quarter of its centroids.
    "small": dict(
        in_channels=32, time_dim=64, head_hidden=64,
        sa_npoint=(256, 64, 16, 8), sa_radius=(0.1, 0.2, 0.4, 0.8), sa_nsample=(32, 32, 32, 32),
        sa_mlps=((16, 16, 32), (32, 32, 64), (64, 64, 128), (128, 128, 256)),
        fp_mlps=((128, 128), (128, 128), (128, 64), (64, 64, 64)),
        transformer_level=2, n_heads=4, transformer_mlp_ratio=2,
    ),
    # PointNet++ SSG segmentation widths (Qi et al. 2017), as the paper keeps them.
    "paper": dict(
        in_channels=32, time_dim=128, head_hidden=128,
        sa_npoint=(1024, 256, 64, 16), sa_radius=(0.1, 0.2, 0.4, 0.8), sa_nsample=(32, 32, 32, 32),
        sa_mlps=((32, 32, 64), (64, 64, 128), (128, 128, 256), (256, 256, 512)),
        fp_mlps=((256, 256), (256, 256), (256, 128), (128, 128, 128)),
        transformer_level=2, n_heads=4, transformer_mlp_ratio=2,
    ),
}


def _check_choice(name: str, value: str, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise ValueError(f"{name} must be one of {allowed}, got {value!r}")


@dataclass(frozen=True)
class ModelConfig:
    """Architecture of PointTransformerRegressor; build one with `ModelConfig.from_size`.

    sa_* give one entry per set-abstraction level (finest first); fp_mlps one entry per
    feature-propagation block (coarsest first, the last one lands on the input points). The
    transformer sits after SA level `transformer_level`, before SA level `transformer_level + 1`.
    Radii are in the units of the input coordinates (unit-box normalised shapes).
    """

    size: str = "tiny"
    conditioning: str = "none"
    latent_dim: int = 64
    in_channels: int = 32
    time_dim: int = 64
    head_hidden: int = 64
    sa_npoint: tuple[int, ...] = (128, 32)
    sa_radius: tuple[float, ...] = (0.2, 0.4)
    sa_nsample: tuple[int, ...] = (16, 16)
    sa_mlps: tuple[tuple[int, ...], ...] = ((32, 32, 64), (64, 64, 128))
    fp_mlps: tuple[tuple[int, ...], ...] = ((128, 64), (64,))
    transformer_level: int = 0
    n_heads: int = 2
    transformer_mlp_ratio: int = 2
    latent_pathway: str = "film"
    point_encoding: str = "xyz"  # POINT_ENCODINGS: what the input stem sees of a point
    prior_layers: int = 4  # flow prior (latent mode, prior "flow"): coupling layers
    prior_hidden: int = 128  # and the width of their MLPs
    n_vertices: int = 0  # the template's vertex count: the "basis" pathway's V (0: unknown, no basis)
    latent_codes: str = "encoder"  # LATENT_CODES: z from a PointNet encoder, or the data end's projection

    def __post_init__(self) -> None:
        _check_choice("size", self.size, SIZES)
        _check_choice("conditioning", self.conditioning, CONDITIONINGS)
        _check_choice("latent_pathway", self.latent_pathway, LATENT_PATHWAYS)
        _check_choice("latent_codes", self.latent_codes, LATENT_CODES)
        _check_choice("point_encoding", self.point_encoding, POINT_ENCODINGS)
        levels = len(self.sa_npoint)
        if levels < 2:
            raise ValueError("need at least 2 set-abstraction levels (the transformer sits between two)")
        for name in ("sa_radius", "sa_nsample", "sa_mlps", "fp_mlps"):
            if len(getattr(self, name)) != levels:
                raise ValueError(f"{name} needs {levels} entries (one per SA level), got {len(getattr(self, name))}")
        if any(len(w) == 0 for w in (*self.sa_mlps, *self.fp_mlps)):
            raise ValueError("every SA/FP MLP needs at least one layer")
        if not 0 <= self.transformer_level <= levels - 2:
            raise ValueError(f"transformer_level must be in [0, {levels - 2}], got {self.transformer_level}")
        width = self.sa_mlps[self.transformer_level][-1]
        if width % self.n_heads:
            raise ValueError(f"transformer width {width} is not divisible by n_heads={self.n_heads}")
        if self.time_dim % 2:
            raise ValueError(f"time_dim must be even, got {self.time_dim}")
        for name in ("latent_dim", "prior_layers", "prior_hidden"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.latent_pathway == "basis" and (self.conditioning != "latent" or self.n_vertices < 1):
            raise ValueError("latent_pathway 'basis' needs conditioning 'latent' and n_vertices >= 1 (the template's "
                             f"vertex count), got {self.conditioning!r}, {self.n_vertices}")
        if self.latent_codes == "projection" and self.latent_pathway != "basis":
            raise ValueError(f"latent_codes 'projection' needs latent_pathway 'basis', got {self.latent_pathway!r}")

    @classmethod
    def from_size(cls, size: str, conditioning: str = "none", latent_dim: int = 64,
                  latent_pathway: str = "film", prior_layers: int = 4, prior_hidden: int = 128,
                  point_encoding: str = "xyz", n_vertices: int = 0, latent_codes: str = "encoder") -> "ModelConfig":
        """Preset widths for size in SIZES ("tiny" | "small" | "paper")."""
        _check_choice("size", size, SIZES)
        return cls(size=size, conditioning=conditioning, latent_dim=latent_dim, latent_pathway=latent_pathway,
                   prior_layers=prior_layers, prior_hidden=prior_hidden, point_encoding=point_encoding,
                   n_vertices=n_vertices, latent_codes=latent_codes, **_PRESETS[size])

    @property
    def cond_dim(self) -> int:
        """Width of the conditioning vector fed to every FiLM: E (+ D with latent conditioning)."""
        return self.time_dim + (self.latent_dim if self.conditioning == "latent" else 0)

    @property
    def point_input_dim(self) -> int:
        """Width of what the input stem sees of one point: 3 coordinates, or their Fourier features."""
        return fourier_width() if self.point_encoding == "fourier" else 3

    @property
    def point_latent_dim(self) -> int:
        """Width of z concatenated to every point's input and head features (0 unless pathway 'concat')."""
        return self.latent_dim if self.conditioning == "latent" and self.latent_pathway == "concat" else 0

    def to_dict(self) -> dict:
        """JSON-friendly dict (tuples become lists)."""
        return _lists(asdict(self))

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        """Inverse of `to_dict`; unknown keys raise ValueError."""
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown ModelConfig keys: {sorted(unknown)}")
        return cls(**{k: _tuples(v) for k, v in d.items()})


def _lists(v):
    if isinstance(v, dict):
        return {k: _lists(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_lists(x) for x in v]
    return v


def _tuples(v):
    return tuple(_tuples(x) for x in v) if isinstance(v, (list, tuple)) else v


# --------------------------------------------------------------------------------------------
# The regressor
# --------------------------------------------------------------------------------------------


class PointTransformerRegressor(nn.Module):
    """phi(x_t, t[, z]) -> per-vertex offset.

    forward(x (B, N, 3), t (B,) in [0, 1], z (B, D) | None) -> offset (B, N, 3), same dtype as x.
    Works for any N >= 1 (the number of centroids is clipped to the points available).
    """

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.config = config
        c0, cond, zp = config.in_channels, config.cond_dim, config.point_latent_dim
        self.time_embed = SinusoidalTimeEmbedding(config.time_dim)
        self.cond_act = nn.SiLU()
        self.input_mlp = nn.Sequential(nn.Linear(config.point_input_dim + zp, c0), nn.SiLU(), nn.Linear(c0, c0))
        self.input_norm = nn.LayerNorm(c0)
        self.input_film = FiLM(cond, c0)

        level_channels = [c0]
        self.sa = nn.ModuleList()
        for npoint, radius, nsample, widths in zip(
            config.sa_npoint, config.sa_radius, config.sa_nsample, config.sa_mlps
        ):
            self.sa.append(SetAbstraction(npoint, radius, nsample, level_channels[-1], widths, cond))
            level_channels.append(widths[-1])

        self.transformer = TransformerBlock(
            level_channels[config.transformer_level + 1], config.n_heads, config.transformer_mlp_ratio
        )

        self.fp = nn.ModuleList()
        coarse = level_channels[-1]
        for j, widths in enumerate(config.fp_mlps):
            skip = level_channels[len(config.sa_mlps) - 1 - j]
            self.fp.append(FeaturePropagation(coarse + skip, widths, cond))
            coarse = widths[-1]

        h = config.head_hidden
        self.head = nn.Sequential(
            nn.Linear(coarse + zp, h), nn.SiLU(), nn.Linear(h, h), nn.SiLU(), nn.Linear(h, 3)
        )
        # Zero last layer: the untrained model predicts no offset, i.e. the identity step.
        nn.init.zeros_(self.head[-1].weight)
        nn.init.zeros_(self.head[-1].bias)
        self.basis = (VertexBasis(config.n_vertices, config.latent_dim, config.time_dim)
                      if config.latent_pathway == "basis" else None)

    def _condition(self, t: Tensor, z: Tensor | None) -> tuple[Tensor, Tensor]:
        """t (B,), z (B, D) | None -> (conditioning vector (B, cond_dim), time embedding (B, E))."""
        temb = self.cond_act(self.time_embed(t))
        return (temb if z is None else torch.cat([temb, z], dim=-1)), temb

    def _check_inputs(self, x: Tensor, t: Tensor, z: Tensor | None) -> Tensor:
        """Validate shapes; returns t broadcast to (B,)."""
        if x.dim() != 3 or x.shape[-1] != 3:
            raise ValueError(f"x must be (B, N, 3), got {tuple(x.shape)}")
        b = x.shape[0]
        t = torch.as_tensor(t, device=x.device)
        if t.dim() == 0:
            t = t.expand(b)
        if t.shape != (b,):
            raise ValueError(f"t must be (B,) = ({b},), got {tuple(t.shape)}")
        if self.config.conditioning == "none":
            if z is not None:
                raise ValueError("this model has conditioning='none'; z must be None")
        elif z is None or z.shape != (b, self.config.latent_dim):
            got = None if z is None else tuple(z.shape)
            raise ValueError(f"conditioning='latent' needs z of shape ({b}, {self.config.latent_dim}), got {got}")
        if self.basis is not None and x.shape[1] != self.config.n_vertices:
            raise ValueError(f"this model's basis pathway is over the template's {self.config.n_vertices} vertices; "
                             f"x has {x.shape[1]} points")
        return t

    def forward(self, x: Tensor, t: Tensor, z: Tensor | None = None) -> Tensor:
        """x (B, N, 3), t (B,) in [0, 1], z (B, D) | None -> offset (B, N, 3)."""
        t = self._check_inputs(x, t, z)
        dtype = self.head[-1].weight.dtype
        xyz = x.to(dtype)
        cond, temb = self._condition(t.to(dtype), None if z is None else z.to(dtype))

        zp = None
        if self.config.point_latent_dim:
            zp = z.to(dtype).unsqueeze(1).expand(-1, xyz.shape[1], -1)  # (B, N, D)
        stem_in = fourier_features(xyz) if self.config.point_encoding == "fourier" else xyz
        if zp is not None:
            stem_in = torch.cat([stem_in, zp], -1)
        feats = self.input_film(self.input_norm(self.input_mlp(stem_in)), cond)
        xyzs, level_feats = [xyz], [feats]
        for level, sa in enumerate(self.sa):
            centroids, feats = sa(xyzs[-1], level_feats[-1], cond)
            if level == self.config.transformer_level:
                feats = self.transformer(centroids, feats)
            xyzs.append(centroids)
            level_feats.append(feats)

        h = level_feats[-1]
        for j, fp in enumerate(self.fp):
            dense = len(self.sa) - 1 - j
            h = fp(xyzs[dense], xyzs[dense + 1], level_feats[dense], h, cond)
        if zp is not None:
            h = torch.cat([h, zp], -1)
        out = self.head(h)
        if self.basis is not None:
            out = out + self.basis(z.to(dtype), temb)
        return out.to(x.dtype)


def build_model(config: ModelConfig) -> PointTransformerRegressor:
    """The regressor for `config`."""
    return PointTransformerRegressor(config)


def count_parameters(model: nn.Module) -> int:
    """Number of trainable scalars in `model`."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
