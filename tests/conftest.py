import os
from pathlib import Path

import numpy as np
import pytest
import torch

# One thread: the suite's numbers do not depend on the machine's core count, and two threads
# were rarely faster here.
torch.set_num_threads(1)

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("DDM_SHARED_DATA", ROOT.parent / "shared" / "data"))


def shared_path(*parts: str) -> Path:
    """A path under ../shared/data, or skip the test with the reason."""
    path = SHARED_DATA.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"shared data absent: {path} (set DDM_SHARED_DATA to its folder)")
    return path


@pytest.fixture
def rng():
    return np.random.default_rng(0)
