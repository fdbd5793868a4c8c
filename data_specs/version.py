"""Where the code that wrote an artifact came from: the package version and the git checkout.

Both sides record it (the pipeline in every store, the trainer in every report), so it lives
here once. Standard library only.
"""

from __future__ import annotations

import subprocess
from functools import lru_cache
from importlib import metadata
from pathlib import Path

PROJECT_ROOT = Path(__file__).resolve().parents[1]


def _git(*args: str, root: Path = PROJECT_ROOT) -> str:
    """stdout of `git ARGS` in `root`, or "" (no git, not a checkout, a failing command)."""
    try:
        out = subprocess.run(["git", *args], cwd=root, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return ""
    return out.stdout.strip() if out.returncode == 0 else ""


def git_commit(root: Path = PROJECT_ROOT) -> str:
    """The checked-out commit (40 hex digits), or 'unknown'."""
    return _git("rev-parse", "HEAD", root=root) or "unknown"


@lru_cache(maxsize=1)
def code_version() -> str:
    """'<package version>+<git describe --always --dirty>' (the version alone outside a checkout)."""
    try:
        version = metadata.version("ddm3d")
    except metadata.PackageNotFoundError:
        version = "0+unknown"
    described = _git("describe", "--always", "--dirty")
    return f"{version}+{described}" if described else version
