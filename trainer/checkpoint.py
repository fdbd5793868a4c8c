"""Checkpoints: everything needed to resume bit-for-bit and to sample without the stores.

A checkpoint is a dict saved with torch.save:
``format`` CHECKPOINT_FORMAT, ``schema_version`` (of the stores it was trained on), ``model_config``,
``train`` (the resolved [train] options), ``kernel``, ``store_specs`` (sha256 of each store's
spec), ``template_vertices``/``template_faces``/``frame_times``/``steps``/``task``,
``model``/``optimizer``/``scheduler`` state dicts, ``step``, ``epoch``, ``batches_in_epoch``,
``rng`` (torch CPU RNG state) and ``noise_rng`` (state of the training-noise generator).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from data_specs import SCHEMA_VERSION

CHECKPOINT_FORMAT = "ddm.checkpoint.v1"


class CheckpointError(ValueError):
    """A checkpoint cannot be used here; the message says why and what to do."""


def save_checkpoint(path: str | Path, payload: dict[str, Any]) -> Path:
    """Write atomically (temp file + rename) so a kill never leaves a truncated checkpoint."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save({"format": CHECKPOINT_FORMAT, "schema_version": SCHEMA_VERSION, **payload}, tmp)
    os.replace(tmp, path)
    return path


# A network buffer of checkpoints written before step rules (the paper rule's scale, now in
# ``step_rule``); `trainer.schedules.rule_from_checkpoint` still reads it from ckpt["model"].
LEGACY_NETWORK_KEYS = ("offset_scale",)


def network_state(ckpt: dict[str, Any], key: str = "model") -> dict[str, Any]:
    """The state dict ckpt[key] ("model" or "ema") for `DDMNetwork.load_state_dict`, legacy keys
    dropped, and the flow prior's data-end affine map (added later) set to the identity it was."""
    state = {k: v for k, v in ckpt[key].items() if k not in LEGACY_NETWORK_KEYS}
    if "prior.layers.0.mask" in state and "prior.loc" not in state:
        dim = state["prior.layers.0.mask"].shape[0]
        state["prior.loc"], state["prior.log_scale"] = torch.zeros(dim), torch.zeros(dim)
    return state


def model_config_dict(ckpt: dict[str, Any]) -> dict[str, Any]:
    """ckpt["model_config"] with the fields added since it was written at their defaults then."""
    from .model import ModelConfig

    return ModelConfig.from_dict(ckpt["model_config"]).to_dict()


def load_checkpoint(path: str | Path, expect_model: dict | None = None, expect_kernel: str | None = None) -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no checkpoint here (train one with `ddm-train fit SPEC`)")
    try:
        # weights_only: tensors and plain containers only. A checkpoint is a pickle, and a full
        # unpickle of one from elsewhere would run whatever code it carries.
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except PermissionError as exc:
        raise CheckpointError(f"{path}: not readable (permission denied); fix its permissions") from exc
    except Exception as exc:
        if "weights_only" in str(exc) or "Unsupported global" in str(exc):
            raise CheckpointError(f"{path}: holds Python objects besides tensors and plain data, which a DDM "
                                  f"checkpoint never does; refused, since loading it would run its code") from exc
        raise CheckpointError(f"{path}: not a readable checkpoint ({type(exc).__name__}: {exc})") from exc
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: not a DDM checkpoint of format {CHECKPOINT_FORMAT!r}")
    if ckpt.get("schema_version") != SCHEMA_VERSION:
        raise CheckpointError(
            f"{path}: trained on trajectory schema version {ckpt.get('schema_version')}, this code uses "
            f"{SCHEMA_VERSION}; retrain on stores rewritten by this version"
        )
    trained = model_config_dict(ckpt) if expect_model is not None else None
    if trained is not None and trained != expect_model:
        diff = sorted(k for k in expect_model if trained.get(k) != expect_model.get(k))
        raise CheckpointError(
            f"{path}: model differs from the requested one in {diff} "
            f"(checkpoint size {ckpt['model_config'].get('size')!r}, requested {expect_model.get('size')!r}); "
            f"resume with the same --model-size/conditioning, or start a new --output"
        )
    if expect_kernel is not None and ckpt.get("kernel") != expect_kernel:
        raise CheckpointError(f"{path}: a {ckpt.get('kernel')} checkpoint, not {expect_kernel}")
    return ckpt
