"""Where does a latent DDK generator lose?  PointFlow metrics of its samples beside three ceilings.

Rows, each scored against the same reference split with the CD metrics of the PointFlow
protocol (MMD-CD, COV-CD, 1-NNA-CD; :func:`trainer.metrics.compute_all_metrics`):

* ``samples``: shapes drawn from the prior, one per reference;
* ``reconstructions``: the references themselves encoded (posterior mean) and decoded by the
  sampler: the model with a perfect prior, so the gap from here to ``samples`` is the prior's,
  and the gap from here to the rows below is the decoder's;
* ``ddk_data_ends``: frame 0 of the DDK trajectories of the replayed training shapes, the targets
  the decoder imitates: what a perfect imitator of the kernel would score;
* ``replayed``: those training shapes' own target points (a seeded random subset of the training
  split): real shapes of other vessels, the data's own ceiling.

Shape letters: R references, N points.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from data_specs import TrajectoryStore

from .metrics import chamfer_distance, compute_all_metrics

__all__ = ["CEILING_ROWS", "replayed_training_shapes", "data_ends", "generator_ceilings", "format_ceilings"]

CEILING_ROWS = ("samples", "reconstructions", "ddk_data_ends", "replayed")
_KEYS = ("MMD-CD", "COV-CD", "1-NNA-CD")


def _opened(store: str | Path | TrajectoryStore) -> TrajectoryStore:
    return store if isinstance(store, TrajectoryStore) else TrajectoryStore(store)


def replayed_training_shapes(store: str | Path | TrajectoryStore, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(clouds (n', M, 3), rows (n',)): a seeded random subset of n training shapes of the store,
    in store order (n' = min(n, training shapes)); `rows` index the store's complete training
    shapes. Random, because a store keeps its shapes in source order, often grouped."""
    trajectories = _opened(store)
    train = _training_rows(trajectories)
    rows = np.sort(np.random.default_rng(seed).choice(len(train), size=min(n, len(train)), replace=False))
    return trajectories.targets(train[rows]), rows


def _training_rows(store: TrajectoryStore) -> np.ndarray:
    """Store rows of the complete training shapes, in store order (ValueError when there are none)."""
    rows = store.shapes("train")
    if not len(rows):
        raise ValueError(f"{store.path}: no complete shapes in split 'train'")
    return rows


def data_ends(store: str | Path | TrajectoryStore, rows: np.ndarray) -> np.ndarray:
    """Frame 0 (the DDK's last state) of the complete training shapes `rows` (positions among
    them, as :func:`replayed_training_shapes` picks them): (n, V, 3)."""
    trajectories = _opened(store)
    return trajectories.data_ends(_training_rows(trajectories)[rows])


def encodes_data_ends(model_config: dict) -> bool:
    """Whether a checkpoint's model (its "model_config") encodes DDK data ends in the template's
    vertex order (latent_codes 'projection') rather than target points."""
    return model_config.get("latent_codes", "encoder") == "projection"


def encoder_inputs(model_config: dict, trajectories: TrajectoryStore, rows, clouds: np.ndarray) -> np.ndarray:
    """What the encoder of this model reconstructs the store `rows` from: their data ends for a
    projection model, else `clouds` (their target points, already read)."""
    return trajectories.data_ends(rows) if encodes_data_ends(model_config) else clouds


def generator_ceilings(checkpoint: str | Path, store: str | Path, split: str = "test", seed: int = 1,
                       steps: int | None = None, device: str = "cpu", rows: tuple[str, ...] = CEILING_ROWS,
                       normalization: str = "shape_bbox", progress=None, workers: int = -1) -> dict:
    """{"rows": {row: {MMD-CD, COV-CD, 1-NNA-CD, n}}, "n_references", "split", "seed"} for `rows` (of
    CEILING_ROWS) against the complete shapes of `split`; `reconstructions` needs a latent model.
    Reconstructions and data ends also carry `own_chamfer`: the mean chamfer (store units) of each
    cloud to the shape it stands for (its reference, its training shape's target points).
    workers: threads of the metrics' KD-tree queries (-1 = every core)."""
    from .checkpoint import load_checkpoint
    from .sample import sample

    unknown = set(rows) - set(CEILING_ROWS)
    if unknown:
        raise ValueError(f"unknown rows {sorted(unknown)}; choose from {', '.join(CEILING_ROWS)}")
    trajectories = TrajectoryStore(store)  # validated once for the three reads below
    refs = trajectories.target_clouds(split)
    config = load_checkpoint(checkpoint)["model_config"]
    latent = config["conditioning"] == "latent"
    replayed, picked = replayed_training_shapes(trajectories, len(refs), seed)
    clouds = {}
    for row in rows:
        if row == "samples":
            clouds[row] = sample(checkpoint, n=len(refs), seed=seed, steps=steps, device=device).samples
        elif row == "reconstructions" and latent:
            codes_of = encoder_inputs(config, trajectories, trajectories.shapes(split), refs)
            clouds[row] = sample(checkpoint, n=len(refs), seed=seed, steps=steps, device=device, condition=codes_of).samples
        elif row == "ddk_data_ends":
            clouds[row] = data_ends(trajectories, picked)
        elif row == "replayed":
            clouds[row] = replayed
    # the shapes each row's clouds stand for, one to one: the rows' own error in store units
    own = {"reconstructions": refs, "ddk_data_ends": replayed}
    out = {}
    for row, x in clouds.items():
        if not np.isfinite(x).all():
            raise ValueError(f"{checkpoint}: the {row} hold non-finite coordinates; the model is broken (retrain it)")
        if x.shape[1] != refs.shape[1]:
            raise ValueError(f"{row} have {x.shape[1]} points, the references {refs.shape[1]}: set [template].n_vertices "
                             f"= [normalize].n_points")
        r = compute_all_metrics(x, refs, normalization=normalization, emd="none", progress=progress, workers=workers)
        out[row] = {k: float(r[k]) for k in _KEYS}
        out[row]["n"] = int(len(x))
        if row in own:
            out[row]["own_chamfer"] = float(np.mean([chamfer_distance(a, b) for a, b in zip(x, own[row])]))
    return {"rows": out, "n_references": int(len(refs)), "split": split, "seed": seed, "normalization": normalization}


def format_ceilings(result: dict) -> str:
    """Markdown table of :func:`generator_ceilings` in the papers' scales (CD x10^3, %)."""
    lines = ["| row | MMD-CD (x10^3) | COV-CD (%) | 1-NNA-CD (%) | chamfer to own shape |", "|---|---:|---:|---:|---:|"]
    for row, m in result["rows"].items():
        own = f"{m['own_chamfer']:.3g}" if "own_chamfer" in m else "-"
        lines.append(f"| {row} ({m['n']}) | {m['MMD-CD'] * 1e3:.2f} | {m['COV-CD'] * 100:.2f} | {m['1-NNA-CD'] * 100:.2f} | {own} |")
    lines.append(f"\nagainst {result['n_references']} {result['split']} shapes, normalization {result['normalization']}, "
                 f"seed {result['seed']}")
    return "\n".join(lines)
