"""The trajectory store: the only interface between `pipeline` (writer) and `trainer` (reader).

A Zarr v3 group, `trajectories.zarr`.  Everything a reader needs is written down here; a
reader may re-implement this with zarr alone.

Frame convention: frame k holds diffusion time t = k * interval.  t = 0 is the *data end*
(the template deformed onto the shape), t = T = steps is the *template end*, so
``frames[s, K-1]`` equals the template for every shape.  A training pair is
(x_t, x_{t-1}) = (frames[s, k], frames[s, k-1]) for k = 1..K-1.

Root attributes (all required):

===================  ============================================================
schema               "ddm.trajectories"
schema_version       SCHEMA_VERSION (a reader refuses any other)
task                 "pointcloud" | "mesh" | "face"
n_shapes, n_frames,  S, K, V (checked against the arrays), M target points
n_vertices,
n_target_points
steps, interval      T and the frame spacing i, with K = T / i + 1
frame_times          [0, i, 2i, ..., T]
normalization        convention used by the pipeline (e.g. "unit_bbox")
spec                 the full resolved experiment spec (dict)
spec_sha256          hash of the precompute sections of the spec
pipeline_version     version string of the writer
===================  ============================================================

Arrays:

====================  =========  ============  =====================================
name                  dtype      shape         chunks
====================  =========  ============  =====================================
frames                float32    (S, K, V, 3)  (1, Kc, V, 3), Kc = frames_chunk(K, V)
template_vertices     float32    (V, 3)        whole
template_faces        int32      (F, 3)        whole (F = 0 for point clouds)
target_points         float32    (S, M, 3)     (1, M, 3)
target_normals        float32    (S, M, 3)     (1, M, 3)
shape_id              str        (S,)          whole
source_path           str        (S,)          whole
source_sha256         str        (S,)          whole
split                 uint8      (S,)          whole; 0 train, 1 val, 2 test
final_chamfer         float32    (S,)          (1,)  CD(frame t=0, target), mean-reduced
complete              bool       (S,)          (1,)  written last, per shape
====================  =========  ============  =====================================

Optional arrays (a reader takes an absent one as all zeros):

====================  =========  ============  =====================================
kernel_run            uint8      (S,)          (1,)  which try wrote the shape (mesh DDK):
                                                     2 k + r, r = 0 the spec's [ddk], 1 its
                                                     ``retry_with``, k its noise restart
                                                     (``retry_seeds``; 0 = the shape's own seed)
====================  =========  ============  =====================================

`final_chamfer` and `complete` are chunked one shape per chunk so that parallel writers
(`--shard I/N`) never share a chunk.  A shape counts only once `complete[s]` is true; the
writer sets it after its frames are on disk, so a killed run never leaves a half shape counted.

Precision (optional attributes ``coordinate_quantum_bits`` b and ``coordinate_max_abs_error``;
absent = 0, lossless float32): with b > 0 the frames, the template and the target points and
normals are stored as integer multiples of 2^-b (normalised units), so every value read back is
within 2^-(b+1) of what the writer computed.  The template is snapped to that grid *before* the
DDK starts from it, so ``frames[s, K-1]`` still equals it exactly.  The arrays stay float32 to a
reader: zarr decodes them (codecs: frames transposed so each coordinate's frames are adjacent,
``numcodecs.fixedscaleoffset`` to int32, ``numcodecs.delta`` along the frames, zstd; targets:
fixedscaleoffset and zstd).  At b = 13 (max error 6.1e-5) a pottery store is 3x smaller than
lossless (`python -m bench store`).

Integrity: the per-shape arrays (frames, target points and normals) carry a CRC-32C checksum per
chunk (zarr's ``crc32c`` codec), verified by zarr on every read, and `frames` are filled with
NaN where a chunk is missing, which the writer never stores.  `read_shape` turns either into a
StoreError naming the shape and the fix; `verify_store` reads every complete shape.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import warnings

import numpy as np
import zarr

# zarr-python warns on every open of an array with numcodecs codecs (the quantized stores) that
# other zarr implementations may not read them; the store is read by zarr-python, so say it once
# here (module docstring) instead of on every read.
warnings.filterwarnings("ignore", message="Numcodecs codecs are not in the Zarr version 3 specification")

SCHEMA = "ddm.trajectories"
SCHEMA_VERSION = 1
SPLITS = {"train": 0, "val": 1, "test": 2}
FRAME_CHUNK_BYTES = 4 * 1024 * 1024

REQUIRED_ATTRS = (
    "schema", "schema_version", "task", "n_shapes", "n_frames", "n_vertices", "n_target_points",
    "steps", "interval", "frame_times", "normalization", "spec", "spec_sha256", "pipeline_version",
)
ARRAYS: dict[str, tuple[str, str]] = {
    # name: (dtype kind, shape in the letters above)
    "frames": ("float32", "S,K,V,3"),
    "template_vertices": ("float32", "V,3"),
    "template_faces": ("int32", "F,3"),
    "target_points": ("float32", "S,M,3"),
    "target_normals": ("float32", "S,M,3"),
    "shape_id": ("str", "S"),
    "source_path": ("str", "S"),
    "source_sha256": ("str", "S"),
    "split": ("uint8", "S"),
    "final_chamfer": ("float32", "S"),
    "complete": ("bool", "S"),
}


class StoreError(ValueError):
    """A trajectory store is missing, malformed or from another schema version."""


# zstd level of the quantized arrays: 9 compresses 10% better than 3 for ~20 ms more per shape
_QUANTIZED_ZSTD_LEVEL = 9
MAX_QUANTUM_BITS = 20


def _checksummed(quantum_bits: int = 0, frames: bool = False) -> dict:
    """Codecs of the per-shape arrays: zstd, then a CRC-32C of each chunk (checked on every read).

    quantum_bits > 0: first (filters) the values become integer multiples of 2^-quantum_bits
    stored as int32; for `frames` (S, K, V, 3) the chunk is transposed to (S, V, 3, K) and
    delta-coded, so successive frames of one coordinate, which differ little, become small
    integers that zstd packs tightly.
    """
    from zarr.codecs import Crc32cCodec, ZstdCodec

    if quantum_bits <= 0:
        return {"compressors": [ZstdCodec(), Crc32cCodec()]}
    from zarr.codecs import TransposeCodec
    from zarr.codecs.numcodecs import Delta, FixedScaleOffset

    quantize = FixedScaleOffset(offset=0, scale=2 ** quantum_bits, dtype="<f4", astype="<i4")
    filters = [TransposeCodec(order=(0, 2, 3, 1)), quantize, Delta(dtype="<i4")] if frames else [quantize]
    return {"filters": filters, "compressors": [ZstdCodec(level=_QUANTIZED_ZSTD_LEVEL), Crc32cCodec()]}


def quantum_max_error(quantum_bits: int) -> float:
    """The largest |stored - computed| of a coordinate stored at `quantum_bits` (0: lossless)."""
    return 0.0 if quantum_bits <= 0 else 2.0 ** -(quantum_bits + 1)


def snap_to_quantum(x: np.ndarray, quantum_bits: int) -> np.ndarray:
    """x (any shape) as float32 on the storage grid of 2^-quantum_bits (x itself, as float32, at 0):
    the values a store at that precision reads back (round half to even, like numcodecs)."""
    x = np.asarray(x, np.float32)
    if quantum_bits <= 0:
        return x
    scale = 2.0 ** quantum_bits
    return (np.around(x.astype(np.float64) * scale) / scale).astype(np.float32)


def _fix_hint(group: zarr.Group, name: str) -> str:
    if name == "frames":
        return "recompute it with `ddm-pipeline ddk SPEC --redo SHAPE_ID` (the other shapes are kept)"
    return "the targets come from the normalize stage: rebuild the store with `ddm-pipeline precompute SPEC --force`"


def read_shape(group: zarr.Group, name: str, shape: int, frames: slice | int = slice(None), where: str = "") -> np.ndarray:
    """group[name][shape] (with `frames`, a frame index or range, for name = "frames"), verified.

    Raises StoreError naming the store, the shape index and id, and the fix when the chunk is
    unreadable (truncated, bit-flipped: its checksum or decompression fails) or missing (zarr
    fills a missing chunk with NaN, which the writer never stores).
    """
    where = where or str(group.store)
    try:
        arr = group[name]
        data = np.asarray(arr[shape, frames] if name == "frames" else arr[shape])
    except Exception as exc:  # zarr raises ValueError / RuntimeError / codec errors for a damaged chunk
        sid = _shape_id(group, shape)
        raise StoreError(f"{where}: shape {shape} ({sid}): {name} cannot be read, the chunk is truncated or corrupt "
                         f"({type(exc).__name__}: {exc}); {_fix_hint(group, name).replace('SHAPE_ID', sid)}") from exc
    if not np.isfinite(data).all():
        sid = _shape_id(group, shape)
        raise StoreError(f"{where}: shape {shape} ({sid}): {name} hold NaN, a chunk file is missing; "
                         f"{_fix_hint(group, name).replace('SHAPE_ID', sid)}")
    return data


def _shape_id(group: zarr.Group, shape: int) -> str:
    try:
        return str(group["shape_id"][shape])
    except Exception:  # the id array itself damaged: the index is all we have
        return str(shape)


def verify_store(path: str | Path) -> list[str]:
    """Read every complete shape's frames and targets in full; the problems found (empty = sound)."""
    group = open_store(path)
    info = validate_store(group, check_values=False)
    problems = []
    for s in np.flatnonzero(info.complete):
        for name in ("frames", "target_points", "target_normals"):
            try:
                read_shape(group, name, int(s), where=str(path))
            except StoreError as exc:
                problems.append(str(exc))
                break
    return problems


def frames_chunk(n_frames: int, n_vertices: int) -> int:
    """Frames per chunk along K: all of them unless one shape's frames exceed ~4 MiB."""
    per_frame = n_vertices * 3 * 4
    return int(max(1, min(n_frames, FRAME_CHUNK_BYTES // per_frame)))


def frame_times(steps: int, interval: int) -> np.ndarray:
    """(K,) int64 diffusion times of the kept frames, t = 0 (data) ... steps (template)."""
    return np.arange(0, steps + 1, interval, dtype=np.int64)


@dataclass(frozen=True)
class StoreInfo:
    """What a reader needs to know about a validated store."""

    path: str
    task: str
    n_shapes: int
    n_frames: int
    n_vertices: int
    n_target_points: int
    steps: int
    interval: int
    frame_times: np.ndarray
    spec_sha256: str
    spec: dict[str, Any]
    complete: np.ndarray  # (S,) bool
    split: np.ndarray  # (S,) uint8
    quantum_bits: int = 0  # coordinates stored as multiples of 2^-quantum_bits (0 = lossless float32)

    @property
    def max_abs_error(self) -> float:
        """The largest error of any stored coordinate against what the writer computed."""
        return quantum_max_error(self.quantum_bits)

    @property
    def n_complete(self) -> int:
        return int(self.complete.sum())


def open_store(path: str | Path, mode: str = "r") -> zarr.Group:
    path = Path(path)
    if not path.exists():
        raise StoreError(f"{path}: no trajectory store here (run `ddm-pipeline ddk SPEC` to write one)")
    try:
        group = zarr.open_group(str(path), mode=mode)
    except Exception as exc:  # zarr raises several types for a non-store folder
        raise StoreError(f"{path}: not a Zarr v3 group ({exc}); was it written by `ddm-pipeline ddk`?") from exc
    return group


def validate_store(path_or_group: str | Path | zarr.Group, require_complete: bool = False, check_values: bool = True) -> StoreInfo:
    """Check a trajectory store against this schema and return its StoreInfo.

    Cheap: reads attributes, array metadata, the per-shape flags and (if `check_values`)
    the last frame of up to 4 complete shapes.  Raises StoreError naming the store and the fix.
    """
    group = open_store(path_or_group) if not isinstance(path_or_group, zarr.Group) else path_or_group
    where = str(group.store) if isinstance(path_or_group, zarr.Group) else str(path_or_group)
    attrs = dict(group.attrs)
    if attrs.get("schema") != SCHEMA:
        raise StoreError(f"{where}: not a DDM trajectory store (schema attribute is {attrs.get('schema')!r}, expected {SCHEMA!r})")
    version = attrs.get("schema_version")
    if version != SCHEMA_VERSION:
        raise StoreError(
            f"{where}: written with trajectory schema version {version}, this code reads version {SCHEMA_VERSION}; "
            f"rewrite it with this version's `ddm-pipeline ddk SPEC --force` (or use the release that wrote it)"
        )
    missing = [a for a in REQUIRED_ATTRS if a not in attrs]
    if missing:
        raise StoreError(f"{where}: missing root attributes {missing}; the store is damaged, rewrite it with `ddm-pipeline ddk SPEC --force`")
    dims = {
        "S": attrs["n_shapes"], "K": attrs["n_frames"], "V": attrs["n_vertices"],
        "M": attrs["n_target_points"], "3": 3,
    }
    members = set(group.array_keys())
    for name, (dtype, shape_letters) in ARRAYS.items():
        if name not in members:
            raise StoreError(f"{where}: array {name!r} is missing; the store is damaged, rewrite it with `ddm-pipeline ddk SPEC --force`")
        arr = group[name]
        letters = shape_letters.split(",")
        for axis, letter in enumerate(letters):
            if letter == "F":
                continue
            if axis >= arr.ndim or arr.shape[axis] != dims[letter]:
                raise StoreError(f"{where}: array {name!r} has shape {arr.shape}, expected ({shape_letters}) with {dims}")
        if arr.ndim != len(letters):
            raise StoreError(f"{where}: array {name!r} has {arr.ndim} dims, expected ({shape_letters})")
        if dtype != "str" and np.dtype(arr.dtype) != np.dtype(dtype):
            raise StoreError(f"{where}: array {name!r} has dtype {arr.dtype}, expected {dtype}")
    times = np.asarray(attrs["frame_times"], dtype=np.int64)
    expect = frame_times(attrs["steps"], attrs["interval"])
    if times.shape != expect.shape or not np.array_equal(times, expect):
        raise StoreError(f"{where}: frame_times {times.tolist()} are not equispaced 0..{attrs['steps']} by {attrs['interval']}")
    complete = np.asarray(group["complete"][:], dtype=bool)
    split = np.asarray(group["split"][:], dtype=np.uint8)
    if split.size and split.max(initial=0) > 2:
        raise StoreError(f"{where}: split values must be 0/1/2 (train/val/test)")
    if require_complete and not complete.all():
        todo = int((~complete).sum())
        raise StoreError(f"{where}: {todo} of {complete.size} shapes are not complete; finish them with `ddm-pipeline ddk SPEC --resume`")
    if check_values and complete.any():
        template = np.asarray(group["template_vertices"][:])
        for s in np.flatnonzero(complete)[:4]:
            last = read_shape(group, "frames", int(s), -1, where)
            if not np.array_equal(last, template):
                raise StoreError(f"{where}: shape {s}: frame t=T differs from the template (frame order reversed?)")
    return StoreInfo(
        path=where, task=attrs["task"], n_shapes=int(attrs["n_shapes"]), n_frames=int(attrs["n_frames"]),
        n_vertices=int(attrs["n_vertices"]), n_target_points=int(attrs["n_target_points"]),
        steps=int(attrs["steps"]), interval=int(attrs["interval"]), frame_times=times,
        spec_sha256=str(attrs["spec_sha256"]), spec=dict(attrs["spec"]), complete=complete, split=split,
        quantum_bits=int(attrs.get("coordinate_quantum_bits", 0)),
    )


def create_store(
    path: str | Path,
    *,
    task: str,
    template_vertices: np.ndarray,
    template_faces: np.ndarray,
    target_points: np.ndarray,
    target_normals: np.ndarray,
    shape_id: list[str],
    source_path: list[str],
    source_sha256: list[str],
    split: np.ndarray,
    steps: int,
    interval: int,
    normalization: str,
    spec: dict[str, Any],
    spec_sha256: str,
    pipeline_version: str,
    quantum_bits: int = 0,
) -> zarr.Group:
    """Create an empty (no shape complete) trajectory store at `path` (which must not exist).

    Shared by the pipeline writer and by `mock_trajectory_store`, so both produce the schema.
    quantum_bits > 0 stores every coordinate as a multiple of 2^-quantum_bits (see the module
    docstring); the template is snapped to that grid here, so a writer must start the
    deformation from ``group["template_vertices"]``, not from its own copy.
    """
    if not 0 <= quantum_bits <= MAX_QUANTUM_BITS:
        raise StoreError(f"{path}: quantum_bits must be 0 (lossless) .. {MAX_QUANTUM_BITS}, got {quantum_bits}")
    S, M = target_points.shape[:2]
    V = template_vertices.shape[0]
    K = steps // interval + 1
    group = zarr.open_group(str(path), mode="w-")
    group.create_array("frames", shape=(S, K, V, 3), chunks=(1, frames_chunk(K, V), V, 3), dtype="float32", fill_value=np.nan,
                       dimension_names=("shape", "frame", "vertex", "xyz"), **_checksummed(quantum_bits, frames=True))
    group.create_array("template_vertices", data=snap_to_quantum(template_vertices, quantum_bits))
    faces = np.asarray(template_faces, np.int32).reshape(-1, 3)
    group.create_array("template_faces", shape=faces.shape, dtype="int32", chunks=(max(1, faces.shape[0]), 3))
    if faces.size:
        group["template_faces"][:] = faces
    for name, data in (("target_points", target_points), ("target_normals", target_normals)):
        data = np.asarray(data, np.float32)
        _check_range(data, quantum_bits, f"{path}: {name}")
        arr = group.create_array(name, shape=(S, M, 3), chunks=(1, M, 3), dtype="float32", fill_value=np.nan,
                                 **_checksummed(quantum_bits))
        arr[:] = data
    for name, values in (("shape_id", shape_id), ("source_path", source_path), ("source_sha256", source_sha256)):
        arr = group.create_array(name, shape=(S,), dtype=str, chunks=(max(S, 1),))
        arr[:] = np.asarray(values, dtype=str)
    group.create_array("split", data=np.asarray(split, np.uint8))
    group.create_array("final_chamfer", shape=(S,), chunks=(1,), dtype="float32", fill_value=np.nan)
    group.create_array("complete", shape=(S,), chunks=(1,), dtype="bool", fill_value=False)
    group.create_array("kernel_run", shape=(S,), chunks=(1,), dtype="uint8", fill_value=0)
    group.attrs.update({
        "schema": SCHEMA, "schema_version": SCHEMA_VERSION, "task": task,
        "n_shapes": int(S), "n_frames": int(K), "n_vertices": int(V), "n_target_points": int(M),
        "steps": int(steps), "interval": int(interval), "frame_times": frame_times(steps, interval).tolist(),
        "normalization": normalization, "spec": spec, "spec_sha256": spec_sha256, "pipeline_version": pipeline_version,
        "coordinate_quantum_bits": int(quantum_bits), "coordinate_max_abs_error": quantum_max_error(quantum_bits),
    })
    return group


def _check_range(x: np.ndarray, quantum_bits: int, what: str) -> None:
    """int32 holds |x| * 2^quantum_bits only below 2^31: refuse what would wrap around."""
    if quantum_bits > 0 and x.size and float(np.abs(x).max()) >= 2.0 ** (30 - quantum_bits):
        raise StoreError(f"{what}: coordinates up to {float(np.abs(x).max()):.3g} exceed the range of a store at "
                         f"quantum_bits={quantum_bits} (|x| < {2.0 ** (30 - quantum_bits):g}); the deformation diverged "
                         "(lower ddk.eta) or the shapes are not normalised")


def write_shape(group: zarr.Group, index: int, frames: np.ndarray, final_chamfer: float, kernel_run: int = 0) -> None:
    """Write one shape's (K, V, 3) frames, then its chamfer and which kernel ran it (`kernel_run`,
    where the store has that array), then (last) its completion flag."""
    frames = np.asarray(frames, np.float32)
    if not np.isfinite(frames).all():
        raise StoreError(f"shape {index}: refusing to write non-finite frames (the deformation diverged; lower ddk.eta)")
    _check_range(frames, int(group.attrs.get("coordinate_quantum_bits", 0)), f"shape {index}")
    group["frames"][index] = frames
    group["final_chamfer"][index] = np.float32(final_chamfer)
    if "kernel_run" in group.array_keys():
        group["kernel_run"][index] = np.uint8(kernel_run)
    elif kernel_run:
        raise StoreError(f"shape {index}: this store predates the kernel_run array and cannot record a retry's run; "
                         "rebuild it with `ddm-pipeline ddk SPEC --force`")
    group["complete"][index] = True
