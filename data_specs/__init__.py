"""The contract between `pipeline` and `trainer`: experiment specs and the trajectory-store schema.

Imports numpy and zarr only (never torch, pymeshlab or either side of the project).
"""

from .mock import mock_trajectory_store
from .reader import TrajectoryStore
from .spec import (
    DDKSection, ExperimentSection, NormalizeSection, SampleSection, SourceSection, Spec, SpecError,
    TemplateSection, TrainSection, load_spec, spec_from_dict,
)
from .store import (
    SCHEMA, SCHEMA_VERSION, SPLITS, StoreError, StoreInfo, create_store, frame_times, frames_chunk,
    open_store, quantum_max_error, read_shape, snap_to_quantum, validate_store, verify_store, write_shape,
)

SPECS_DIR = __import__("pathlib").Path(__file__).parent / "specs"

__all__ = [
    "DDKSection", "ExperimentSection", "NormalizeSection", "SampleSection", "SourceSection", "Spec", "SpecError",
    "TemplateSection", "TrainSection", "load_spec", "spec_from_dict", "SCHEMA", "SCHEMA_VERSION", "SPLITS",
    "StoreError", "StoreInfo", "create_store", "frame_times", "frames_chunk", "open_store", "validate_store",
    "read_shape", "verify_store", "write_shape", "mock_trajectory_store", "SPECS_DIR", "quantum_max_error",
    "snap_to_quantum", "TrajectoryStore",
]
