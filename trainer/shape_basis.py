"""Data initialisation of the "basis" z pathway: principal displacements of the DDK data ends.

The DDK gives every training shape as a displacement of the template's V vertices (its data end
minus the template).  The principal directions of those displacements are the basis a linear
shape model would use (PCA, as morphable models do), so :class:`trainer.model.VertexBasis` starts
there, in phi's units, and training refines it together with the encoder that must produce the
coefficients (Glow's data-initialised ActNorm and the flow prior's affine map do the same).

Shape letters: S shapes, V vertices, D directions.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
import torch

__all__ = ["principal_displacements"]


def principal_displacements(data_ends: Iterable[np.ndarray], template: np.ndarray, n: int, scale: float) -> torch.Tensor:
    """(D, V, 3) float32: the top D = min(n, S - 1) principal directions of the displacements
    data_end - template (S shapes of (V, 3) each), each scaled to its coefficients' standard
    deviation and divided by `scale` (phi's units), so unit-variance codes give the data's spread.

    Directions come out sign-normalised (largest entry positive), so the result does not depend
    on the SVD's sign choices.
    """
    ends = np.stack([np.asarray(e, dtype=np.float64) for e in data_ends])
    if ends.ndim != 3 or ends.shape[1:] != np.shape(template):
        raise ValueError(f"data ends must be (S, V, 3) matching the template {np.shape(template)}, got {ends.shape}")
    if len(ends) < 2:
        raise ValueError("the basis initialisation needs at least 2 training shapes")
    if scale <= 0 or not np.isfinite(scale):
        raise ValueError(f"scale must be positive, got {scale}")
    flat = (ends - np.asarray(template, dtype=np.float64)).reshape(len(ends), -1)
    flat = flat - flat.mean(axis=0)
    _, sing, vt = np.linalg.svd(flat, full_matrices=False)
    d = min(n, len(ends) - 1)
    vt = vt[:d]
    signs = np.sign(vt[np.arange(d), np.abs(vt).argmax(axis=1)])
    std = sing[:d] / np.sqrt(len(ends) - 1)
    directions = vt * (signs * std / scale)[:, None]
    return torch.from_numpy(directions.reshape(d, *np.shape(template)).astype(np.float32))
