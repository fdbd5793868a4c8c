"""The pipeline-internal stores (normalized.zarr, template.zarr): up-to-date checks, checked
opening, and publishing a finished store atomically."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import zarr


class StageError(RuntimeError):
    """A stage cannot run; the message says why and what to do."""


def is_up_to_date(store: Path, sha: str, upstream: str | None = None) -> bool:
    """The store exists, was completed, and was written for this spec hash (and, when given,
    from these inputs: `upstream` is the fingerprint of the files or stores it was built from)."""
    if not store.exists():
        return False
    attrs = dict(zarr.open_group(str(store), mode="r").attrs)
    if upstream is not None and attrs.get("upstream_sha256") != upstream:
        return False
    return attrs.get("spec_sha256") == sha and bool(attrs.get("complete"))


def content_sha256(g: zarr.Group) -> str:
    """The content hash a stage recorded in its store when it wrote it ("" for older stores)."""
    return str(g.attrs.get("content_sha256", ""))


def files_fingerprint(paths) -> str:
    """sha256 of (path, size, mtime) of each existing file in `paths` (others: the name only):
    an edited, added or removed input changes it, without reading the files."""
    items = []
    for p in paths:
        path = Path(p)
        if path.is_file():
            st = path.stat()
            items.append([str(p), st.st_size, st.st_mtime_ns])
        else:
            items.append([str(p)])
    return hashlib.sha256(json.dumps(items).encode()).hexdigest()


def content_fingerprint(*parts) -> str:
    """sha256 of arrays and strings, in order: what a downstream stage records as its input."""
    h = hashlib.sha256()
    for part in parts:
        if isinstance(part, np.ndarray):
            h.update(str(part.dtype).encode() + str(part.shape).encode())
            h.update(np.ascontiguousarray(part).tobytes())
        else:
            h.update(str(part).encode())
    return h.hexdigest()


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
