"""Private helpers shared by :mod:`trainer.metrics` and :mod:`trainer.emd`: checking and converting
cloud arrays, and progress reporting. Imports nothing from either module."""
from __future__ import annotations

from typing import Any, Callable

import numpy as np
import torch

Progress = Any  # None, a callable(advance: int, total: int), or a rich.progress.Progress


def _np_clouds(X: Any, name: str = "clouds", ndim: int = 3) -> np.ndarray:
    """Any array-like -> float64 numpy array of shape (..., 3), checked."""
    if isinstance(X, torch.Tensor):
        X = X.detach().cpu().numpy()
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != ndim or X.shape[-1] != 3:
        want = "(N, 3)" if ndim == 2 else "(S, N, 3)"
        raise ValueError(f"{name} must have shape {want}, got {X.shape}")
    return X


class _Ticker:
    """Uniform progress reporting: None, a callable(advance, total) or a rich Progress."""

    def __init__(self, progress: Progress, total: int, description: str):
        self.total = total
        self._call: Callable[[int], None] | None = None
        if progress is None:
            return
        if hasattr(progress, "add_task") and hasattr(progress, "advance"):
            task = progress.add_task(description, total=total)
            self._call = lambda n: progress.advance(task, n)
        elif callable(progress):
            self._call = lambda n: progress(n, total)
        else:
            raise TypeError("progress must be None, a callable(advance, total) or a rich Progress")

    def __call__(self, n: int) -> None:
        if self._call is not None and n:
            self._call(n)
