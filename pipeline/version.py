"""The writer's version string, recorded in every store (`data_specs.version.code_version`)."""

from __future__ import annotations

from data_specs.version import code_version


def pipeline_version() -> str:
    return code_version()
