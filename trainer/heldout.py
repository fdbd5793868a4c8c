"""Does a generator generate?  Four figures of samples against shapes it never trained on.

Each figure is a ratio against a yardstick that a do-nothing model cannot pass:

* ``coverage``: mean over held-out shapes of the chamfer to the nearest sample, divided by the
  same shapes' mean chamfer to the template.  Samples that stay at the template score 1;
  lower is better.
* ``fidelity``: mean over samples of the chamfer to the nearest held-out shape, divided by the
  same figure for training shapes replayed as samples (real shapes of another split).  About 1
  means the samples are as close to unseen data as real training shapes are; lower is better.
* ``diversity``: mean pairwise chamfer between samples over the mean pairwise chamfer between
  the held-out shapes.  Copies of one shape score 0; about 1 is the data's own spread.
* ``extent ratio``: per cloud, the smallest over the largest axis-aligned extent (1 for a cube
  or a sphere, small for rods and slabs).  The samples' spread of this ratio is compared with
  the interquartile range of the held-out shapes' ratios.

Chamfer here is :func:`trainer.metrics.chamfer_distance` (squared distances, mean per direction,
summed), on the clouds as given (no re-normalisation).  Shape letters: S samples, H held-out
shapes, R replayed shapes, N points.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from .metrics import chamfer_distance

__all__ = ["HeldOutFigures", "extent_ratio", "chamfer_matrix", "heldout_figures"]


def extent_ratio(clouds: np.ndarray) -> np.ndarray:
    """(S, N, 3) -> (S,): min over max of the per-axis extents (max - min) of each cloud."""
    clouds = np.asarray(clouds, dtype=np.float64)
    extents = clouds.max(axis=1) - clouds.min(axis=1)  # (S, 3)
    return extents.min(-1) / np.maximum(extents.max(-1), 1e-12)


def chamfer_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(A, N, 3), (B, M, 3) -> (A, B) chamfer distances."""
    return np.array([[chamfer_distance(x, y) for y in b] for x in a], dtype=np.float64).reshape(len(a), len(b))


def _mean_offdiagonal(d: np.ndarray) -> float:
    n = d.shape[0]
    if n < 2:
        raise ValueError("diversity needs at least 2 clouds")
    return float((d.sum() - np.trace(d)) / (n * (n - 1)))


@dataclass(frozen=True)
class HeldOutFigures:
    """The figures and their parts (chamfer in squared units of the clouds)."""

    coverage: float
    fidelity: float
    diversity: float
    heldout_to_nearest_sample: float
    heldout_to_template: float
    samples_to_nearest_heldout: float
    replayed_to_nearest_heldout: float
    sample_pairwise: float
    heldout_pairwise: float
    sample_extent_ratio: tuple[float, float]  # (min, max) over the samples
    heldout_extent_iqr: tuple[float, float]  # (25th, 75th percentile) over the held-out shapes
    n_samples: int
    n_heldout: int
    n_replayed: int

    @property
    def extent_spread_covers_iqr(self) -> bool:
        lo, hi = self.sample_extent_ratio
        return lo <= self.heldout_extent_iqr[0] and hi >= self.heldout_extent_iqr[1]

    def to_dict(self) -> dict:
        return {**asdict(self), "extent_spread_covers_iqr": self.extent_spread_covers_iqr}

    def summary(self) -> str:
        lo, hi = self.sample_extent_ratio
        q1, q3 = self.heldout_extent_iqr
        return (f"coverage {self.coverage:.3f} (held-out to nearest sample / to template), "
                f"fidelity {self.fidelity:.3f} (samples / replayed training shapes), "
                f"diversity {self.diversity:.3f} (sample / held-out pairwise chamfer), "
                f"extent ratio of samples {lo:.2f}-{hi:.2f} vs held-out IQR {q1:.2f}-{q3:.2f} "
                f"({self.n_samples} samples, {self.n_heldout} held-out, {self.n_replayed} replayed)")


def heldout_figures(samples: np.ndarray, heldout: np.ndarray, replayed: np.ndarray, template: np.ndarray) -> HeldOutFigures:
    """The four figures of `samples` (S, N, 3) against `heldout` (H, M, 3).

    `replayed` (R, M, 3): training shapes used as samples (the fidelity yardstick); `template`
    (V, 3): where sampling starts (the coverage yardstick).
    """
    samples, heldout, replayed = (np.asarray(c, dtype=np.float64) for c in (samples, heldout, replayed))
    for name, c in (("samples", samples), ("heldout", heldout), ("replayed", replayed)):
        if c.ndim != 3 or c.shape[-1] != 3 or len(c) == 0:
            raise ValueError(f"{name} must be a non-empty (n, N, 3) array, got {c.shape}")
        if not np.isfinite(c).all():
            raise ValueError(f"{name} hold non-finite coordinates")
    s_h = chamfer_matrix(samples, heldout)  # (S, H)
    r_h = chamfer_matrix(replayed, heldout)  # (R, H)
    t_h = chamfer_matrix(np.asarray(template, np.float64)[None], heldout)[0]  # (H,)
    s_s = chamfer_matrix(samples, samples)
    h_h = chamfer_matrix(heldout, heldout)
    to_sample = float(s_h.min(0).mean())
    to_template = float(t_h.mean())
    fid_s = float(s_h.min(1).mean())
    fid_r = float(r_h.min(1).mean())
    pair_s, pair_h = _mean_offdiagonal(s_s), _mean_offdiagonal(h_h)
    er_s, er_h = extent_ratio(samples), extent_ratio(heldout)
    return HeldOutFigures(
        coverage=to_sample / to_template, fidelity=fid_s / fid_r, diversity=pair_s / pair_h,
        heldout_to_nearest_sample=to_sample, heldout_to_template=to_template,
        samples_to_nearest_heldout=fid_s, replayed_to_nearest_heldout=fid_r,
        sample_pairwise=pair_s, heldout_pairwise=pair_h,
        sample_extent_ratio=(float(er_s.min()), float(er_s.max())),
        heldout_extent_iqr=(float(np.percentile(er_h, 25)), float(np.percentile(er_h, 75))),
        n_samples=len(samples), n_heldout=len(heldout), n_replayed=len(replayed),
    )
