"""The pipeline-internal stores (normalized.zarr, template.zarr): up-to-date checks, checked
opening, and publishing a finished store atomically."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import zarr

from ..io.meshes import file_sha256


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


def files_bytes(paths) -> dict[str, str]:
    """{path: sha256 of its bytes} of each existing file in `paths`: recorded beside a
    `files_fingerprint`, so that new times on the same bytes (a copied or re-mounted dataset) can
    be told from an edit by `same_bytes`."""
    return {str(p): file_sha256(p) for p in paths if Path(p).is_file()}


def same_bytes(recorded: dict | None, paths) -> bool:
    """Whether `paths` are the files that `recorded` (a `files_bytes` dict) was taken of, byte for
    byte: the same paths, each with the recorded sha256. False when nothing was recorded (a store
    from before the bytes were kept) or a file cannot be read."""
    paths = [str(p) for p in paths]
    if not recorded or sorted(paths) != sorted(recorded):
        return False
    try:
        return all(file_sha256(p) == recorded[p] for p in paths)
    except OSError:
        return False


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
