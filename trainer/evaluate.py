"""`ddm-train evaluate`: load sample/reference clouds from files or a store, run the PointFlow metrics."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from rich.console import Console

from data_specs import SPLITS, TrajectoryStore

POINT_FILES = (".npy", ".ply", ".pts", ".txt", ".xyz")


def load_clouds(path: str | Path, split: str = "all") -> np.ndarray:
    """(S, N, 3) float32 clouds from an .npy array, a folder of point files, or a trajectory store.

    From a store, the target points of the complete shapes of `split` (train/val/test/all) are used.
    Raises ValueError naming the file for an empty set, empty clouds or non-finite coordinates.
    """
    clouds = _load_clouds(Path(path), split)
    if clouds.shape[0] == 0 or clouds.shape[1] == 0:
        raise ValueError(f"{path}: no points ({clouds.shape[0]} clouds of {clouds.shape[1]} points)")
    bad = np.flatnonzero(~np.isfinite(clouds).all(axis=(1, 2)))
    if bad.size:
        raise ValueError(f"{path}: {bad.size} of {len(clouds)} clouds hold NaN or inf coordinates (first: cloud "
                         f"{bad[0]}); regenerate them (a broken model or an unfinished file)")
    return clouds


def _load_clouds(path: Path, split: str) -> np.ndarray:
    if not path.exists():
        raise FileNotFoundError(f"{path}: not found")
    if path.suffix == ".zarr" or (path / "zarr.json").exists():
        if split != "all" and split not in SPLITS:
            raise ValueError(f"--split must be train, val, test or all, got {split!r}")
        # verified reads: a damaged chunk is an error naming the shape and the fix, never NaN clouds
        return TrajectoryStore(path).target_clouds(split)
    if path.is_dir():
        files = sorted(f for f in path.iterdir() if f.suffix.lower() in POINT_FILES)
        if not files:
            raise ValueError(f"{path}: no point files ({', '.join(POINT_FILES)})")
        clouds = [_read_points(f) for f in files]
        sizes = {len(c) for c in clouds}
        if len(sizes) != 1:
            raise ValueError(f"{path}: clouds have different point counts {sorted(sizes)}; resample them to one size")
        return np.stack(clouds).astype(np.float32)
    arr = np.load(path) if path.suffix == ".npy" else None
    if arr is None or arr.ndim != 3 or arr.shape[-1] != 3:
        raise ValueError(f"{path}: expected an .npy array of shape (S, N, 3), got {None if arr is None else arr.shape}")
    return arr.astype(np.float32)


def _read_points(f: Path) -> np.ndarray:
    if f.suffix == ".npy":
        return np.load(f)[:, :3]
    if f.suffix == ".ply":
        import trimesh

        return np.asarray(trimesh.load(f, process=False).vertices)
    return np.loadtxt(f)[:, :3]


def run_evaluation(samples: np.ndarray, references: np.ndarray, normalization: str = "shape_bbox", emd: str = "approx",
                   jsd_mode: str = "dpm3d", console: Console | None = None, emd_points: int = 0, emd_seed: int = 0,
                   progress=None, label: str = "ours", quiet: bool = False, workers: int = -1) -> dict:
    """Metrics of samples (S, N, 3) against references (R, N, 3); prints the table unless quiet.

    emd_points > 0: EMD on a seeded random subsample of that many points per cloud (recorded in
    the result's protocol); progress: None or a rich Progress that gets one task per matrix;
    workers: threads of the Chamfer KD-tree queries (-1 = every core).
    """
    from .metrics import compute_all_metrics
    from .tables import format_table

    console = console or Console()
    if samples.shape[1] != references.shape[1]:
        raise ValueError(f"samples have {samples.shape[1]} points, references {references.shape[1]}; "
                         "the protocol compares clouds of one size")
    result = compute_all_metrics(samples, references, normalization=normalization, emd=emd, jsd_mode=jsd_mode,
                                 emd_points=emd_points, emd_seed=emd_seed, progress=progress, workers=workers)
    if not quiet:
        console.print(format_table(result, label=label))
    return result



def generation_figures(checkpoint: str | Path, store: str | Path, n: int = 48, n_replayed: int = 32, seed: int = 1,
                       n_reconstruct: int = 8, device: str = "cpu", steps: int | None = None) -> dict:
    """The held-out figures of :mod:`trainer.heldout` for `n` samples of a checkpoint.

    Held-out shapes: the val and test splits of `store`; yardsticks: the checkpoint's template and
    `n_replayed` training shapes (a random subset, drawn with `seed`).  In latent mode also the mean chamfer of
    `n_reconstruct` held-out shapes reconstructed through the encoder (from their data ends for a
    latent_codes 'projection' model), over their chamfer to the template ("reconstruction"; 1 =
    no better than the template).
    """
    from .checkpoint import load_checkpoint
    from .heldout import heldout_figures
    from .metrics import chamfer_distance
    from .sample import sample

    ckpt = load_checkpoint(checkpoint)
    template = ckpt["template_vertices"].numpy()
    trajectories = TrajectoryStore(store, check_values=False)
    present = [s for s in ("val", "test") if len(trajectories.shapes(s))]
    parts = [load_clouds(store, s) for s in present]
    if not parts:
        raise ValueError(f"{store}: no val or test shapes to judge the samples on; give [source] a held-out split")
    heldout = np.concatenate(parts)
    from .ceilings import encoder_inputs, replayed_training_shapes

    replayed = replayed_training_shapes(store, n_replayed, seed)[0]
    generated = sample(checkpoint, n=n, seed=seed, device=device, steps=steps).samples
    if not np.isfinite(generated).all():
        raise ValueError(f"{checkpoint}: the samples hold non-finite coordinates; the model is broken (retrain it)")
    out = heldout_figures(generated, heldout, replayed, template).to_dict()
    if ckpt["model_config"]["conditioning"] == "latent" and n_reconstruct > 0:
        own = heldout[:n_reconstruct]
        rows = np.concatenate([trajectories.shapes(s) for s in present])[:n_reconstruct]
        codes_of = encoder_inputs(ckpt["model_config"], trajectories, rows, own)
        recon = sample(checkpoint, n=len(own), seed=seed, condition=codes_of, device=device, steps=steps).samples
        out["reconstruction"] = float(np.mean([chamfer_distance(r, s) for r, s in zip(recon, own)])
                                      / np.mean([chamfer_distance(template, s) for s in own]))
    return out
