"""Data initialisation of the "basis" z pathway: principal displacements of the DDK data ends.

The DDK gives every training shape as a displacement of the template's V vertices (its data end
minus the template).  The principal directions of those displacements are the basis a linear
shape model would use (PCA, as morphable models do), so :class:`trainer.model.VertexBasis` starts
there, in phi's units, and training refines it together with the encoder that must produce the
coefficients (Glow's data-initialised ActNorm and the flow prior's affine map do the same).
A shape's own coefficients on those directions (:meth:`ShapeBasis.coefficients`,
:meth:`ShapeBasis.projection`) are its code with ``latent_codes = "projection"``
(:class:`trainer.latent.DataEndProjection`) and the targets of ``bench.code_regression``.

Shape letters: S shapes, B batch, V vertices, D directions.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

__all__ = ["ShapeBasis", "fit_shape_basis", "project_codes"]


@dataclass(frozen=True)
class ShapeBasis:
    """PCA of data-end displacements from a template.

    template (V, 3), mean (V, 3): the mean displacement; axes (D, V, 3): orthonormal principal
    directions (sign-normalised: each one's largest entry is positive); std (D,): the training
    coefficients' standard deviations along them.  float64 throughout.
    """

    template: np.ndarray
    mean: np.ndarray
    axes: np.ndarray
    std: np.ndarray

    def directions(self, scale: float) -> Tensor:
        """(D, V, 3) float32: each axis times its std, divided by `scale` (phi's units), so that
        unit-variance codes give the data's spread."""
        if scale <= 0 or not np.isfinite(scale):
            raise ValueError(f"scale must be positive, got {scale}")
        return torch.from_numpy((self.axes * (self.std / scale)[:, None, None]).astype(np.float32))

    def coefficients(self, data_ends: Tensor) -> Tensor:
        """Standardised coefficients (B, D) of data ends (B, V, 3): <end - template - mean, axis_d> / std_d,
        the codes that `directions` maps back to the projection of each end (zero mean, unit
        variance over the training shapes; 0 along a direction without variance).  Same dtype and device as `data_ends`."""
        if data_ends.dim() != 3 or data_ends.shape[1:] != self.template.shape:
            raise ValueError(f"data ends must be (B, {self.template.shape[0]}, 3), got {tuple(data_ends.shape)}")
        offset, axes = self.projection()
        return project_codes(data_ends, offset.to(data_ends), axes.to(data_ends))

    def projection(self) -> tuple[Tensor, Tensor]:
        """(offset (V, 3), axes (D, V, 3)) float64 such that `project_codes(end, offset, axes)` are
        the standardised coefficients: offset = template + mean, axes = axis_d / std_d (0 for a
        direction without variance)."""
        # numerical rank: a std below 1e-9 of the largest, as np.linalg.matrix_rank would judge it
        spread = self.std > 1e-9 * max(float(self.std.max(initial=0.0)), 1e-300)
        inverse_std = np.divide(1.0, self.std, out=np.zeros_like(self.std), where=spread)
        return torch.from_numpy(self.template + self.mean), torch.from_numpy(self.axes * inverse_std[:, None, None])


def project_codes(data_ends: Tensor, offset: Tensor, axes: Tensor) -> Tensor:
    """(B, D) = <data_end - offset, axes_d> for data ends (B, V, 3), offset (V, 3), axes (D, V, 3)."""
    return torch.einsum("bvc,dvc->bd", data_ends - offset, axes)


def fit_shape_basis(data_ends: Iterable[np.ndarray], template: np.ndarray, n: int) -> ShapeBasis:
    """The top D = min(n, S - 1) principal directions of the displacements data_end - template
    (S shapes of (V, 3) each)."""
    template = np.asarray(template, dtype=np.float64)
    ends = np.stack([np.asarray(e, dtype=np.float64) for e in data_ends])
    if ends.ndim != 3 or ends.shape[1:] != template.shape:
        raise ValueError(f"data ends must be (S, V, 3) matching the template {template.shape}, got {ends.shape}")
    if len(ends) < 2:
        raise ValueError("the basis initialisation needs at least 2 training shapes")
    flat = (ends - template).reshape(len(ends), -1)
    mean = flat.mean(axis=0)
    _, sing, vt = np.linalg.svd(flat - mean, full_matrices=False)
    d = min(n, len(ends) - 1)
    vt = vt[:d]
    signs = np.sign(vt[np.arange(d), np.abs(vt).argmax(axis=1)])
    std = sing[:d] / np.sqrt(len(ends) - 1)
    return ShapeBasis(template, mean.reshape(template.shape), (vt * signs[:, None]).reshape(d, *template.shape), std)

