"""The pipeline-internal stores (normalized.zarr, template.zarr): up-to-date checks, checked
opening, and publishing a finished store atomically."""

from __future__ import annotations

import shutil
from pathlib import Path

import zarr


class StageError(RuntimeError):
    """A stage cannot run; the message says why and what to do."""


def is_up_to_date(store: Path, sha: str) -> bool:
    """The store exists, was completed, and was written for this spec hash."""
    if not store.exists():
        return False
    attrs = dict(zarr.open_group(str(store), mode="r").attrs)
    return attrs.get("spec_sha256") == sha and bool(attrs.get("complete"))


def open_checked(store: Path, sha: str, rerun: str) -> zarr.Group:
    """Open a finished interim store read-only, or say which command (`rerun`) rebuilds it."""
    if not store.exists():
        raise StageError(f"{store}: not found; run `{rerun}` first")
    g = zarr.open_group(str(store), mode="r")
    if g.attrs.get("spec_sha256") != sha:
        raise StageError(f"{store}: written for another spec; rerun `{rerun}`")
    return g


def partial_path(store: Path) -> Path:
    """A fresh `<store>.partial` folder to build into (any leftover of a killed run removed)."""
    partial = store.with_name(store.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    store.parent.mkdir(parents=True, exist_ok=True)
    return partial


def publish(partial: Path, store: Path) -> None:
    """Swap a finished `partial` in for `store`; the old store survives until the new one is in place."""
    old = store.with_name(store.name + ".old")
    shutil.rmtree(old, ignore_errors=True)
    if store.exists():
        store.rename(old)
    partial.rename(store)
    shutil.rmtree(old, ignore_errors=True)
