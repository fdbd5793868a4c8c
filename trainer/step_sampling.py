"""Which reverse steps a training epoch visits, and how often (`[train] step_sampling`).

``uniform`` (the paper): every (shape, frame k) pair once per epoch, each weighted 1.

``motion``: importance sampling of the steps.  The DDK moves most in its first steps (with
eta = 1 the step out of the template carries about 40% of a trajectory's RMS motion), so a
uniform epoch spends most of its pairs on steps that barely move while the step that decides
the shape is seen once in K-1 pairs.  ``motion`` visits the pair of frame k ``m_k`` times per
epoch, with ``m_k`` about proportional to that step's RMS displacement, and weights its loss by
``w_k = (sum_j m_j / (K-1)) / m_k``.  The epoch's weighted mean loss is then exactly the uniform
mean over pairs (the paper's objective, unbiased), only with less variance where it matters.

``template``: the pair out of the template (frame K-1) is visited K-2 times per epoch, as often
as all the other pairs together, and every pair keeps weight 1.  Not unbiased on purpose: with
the ``data_end`` target that pair alone must produce the whole shape from z (every later frame
already carries it), so it gets half of every epoch.

``template_only``: that pair alone, K-1 times per epoch (an epoch as long as a uniform one),
weight 1: the limit of ``template`` for a model sampled in one step from the template, where
no other pair is ever visited by the sampler.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from data_specs import TrajectoryStore

__all__ = ["EPOCH_FACTOR", "step_motion", "motion_repeats", "uniform_repeats", "template_repeats",
           "template_only_repeats", "store_repeats"]

# Epochs of `motion` hold about this many times the pairs of a uniform epoch.
EPOCH_FACTOR = 2.0


def step_motion(frames: np.ndarray) -> np.ndarray:
    """RMS displacement per step: frames (S, K, V, 3) -> (K,), entry k the pair (k, k-1), entry 0 = 0.

    Root of the mean over shapes, vertices and coordinates of (x_k - x_{k-1})^2 (units of the
    store's coordinates).
    """
    frames = np.asarray(frames, dtype=np.float64)
    if frames.ndim != 4 or frames.shape[1] < 2 or frames.shape[-1] != 3:
        raise ValueError(f"frames must be (S, K >= 2, V, 3), got {frames.shape}")
    ms = np.square(np.diff(frames, axis=1)).mean(axis=(0, 2, 3))  # (K-1,)
    return np.concatenate([[0.0], np.sqrt(ms)])


def motion_repeats(motion: np.ndarray, factor: float = EPOCH_FACTOR) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame visit counts and loss weights from the step motion (K,) of `step_motion`.

    m_k = max(1, round(factor * (K-1) * p_k)) with p_k = motion_k / sum(motion), and
    w_k = (sum m / (K-1)) / m_k, so that sum_k m_k w_k L_k / sum_k m_k = mean_k L_k.
    Returns (repeats (K,) int64, weights (K,) float64); entry 0 (no pair) is 0.
    (For several stores, `store_repeats` rescales the weights by one common factor.)
    """
    motion = np.asarray(motion, dtype=np.float64)
    if motion.ndim != 1 or len(motion) < 2 or not np.isfinite(motion).all() or (motion < 0).any():
        raise ValueError(f"motion must be a finite non-negative (K >= 2,) array, got {motion}")
    steps = motion[1:]
    if steps.sum() <= 0:
        return uniform_repeats(len(motion))
    m = np.maximum(1, np.rint(factor * len(steps) * steps / steps.sum())).astype(np.int64)
    w = (m.sum() / len(steps)) / m
    return np.concatenate([[0], m]), np.concatenate([[0.0], w])


def uniform_repeats(n_frames: int) -> tuple[np.ndarray, np.ndarray]:
    """Every pair once, weight 1: (repeats (K,), weights (K,)), entry 0 = 0."""
    repeats = np.ones(n_frames, np.int64)
    repeats[0] = 0
    return repeats, repeats.astype(np.float64)


def template_repeats(n_frames: int) -> tuple[np.ndarray, np.ndarray]:
    """The template pair (frame K-1) K-2 times (at least once), the others once; all weights 1."""
    repeats, weights = uniform_repeats(n_frames)
    repeats[-1] = max(1, n_frames - 2)
    return repeats, weights


def template_only_repeats(n_frames: int) -> tuple[np.ndarray, np.ndarray]:
    """The template pair (frame K-1) K-1 times, no other pair; all weights 1."""
    repeats, weights = uniform_repeats(n_frames)
    repeats[1:-1] = 0
    repeats[-1] = max(1, n_frames - 1)
    return repeats, weights


def store_repeats(stores: Sequence[TrajectoryStore], mode: str,
                  max_shapes: int = 8) -> list[tuple[np.ndarray, np.ndarray]]:
    """(repeats, weights) per store (`data_specs.TrajectoryStore`) for `mode`.

    The motion is measured on the first `max_shapes` complete training shapes of each store,
    one shape read at a time (memory: one trajectory), so every rank and every resume computes
    the same counts.  With several stores the weights share one factor,
    w_k = (sum_s N_s sum_k m_sk) / (sum_s N_s (K_s - 1)) / m_k with N_s the store's training
    shapes, so the epoch's weighted mean is still the uniform mean over all pairs.
    """
    infos = [store.info for store in stores]
    if mode == "uniform":
        return [uniform_repeats(info.n_frames) for info in infos]
    if mode == "template":
        return [template_repeats(info.n_frames) for info in infos]
    if mode == "template_only":
        return [template_only_repeats(info.n_frames) for info in infos]
    if mode != "motion":
        raise ValueError(f"step_sampling must be 'uniform', 'motion', 'template' or 'template_only', got {mode!r}")
    repeats, counts = [], []
    for store, info in zip(stores, infos):
        train = store.shapes("train")
        ms = np.zeros(info.n_frames)
        for s in train[:max_shapes]:  # verified reads: a damaged chunk is an error naming the shape and the fix
            ms += step_motion(store.frames(s)[None]) ** 2
        repeats.append(motion_repeats(np.sqrt(ms / max(len(train[:max_shapes]), 1)))[0])
        counts.append(len(train))
    visits = sum(n * int(m.sum()) for n, m in zip(counts, repeats))
    pairs = sum(n * (len(m) - 1) for n, m in zip(counts, repeats))
    factor = visits / pairs if pairs else 1.0
    out = []
    for m in repeats:
        w = np.zeros(len(m))
        w[1:] = factor / m[1:]
        out.append((m, w))
    return out
