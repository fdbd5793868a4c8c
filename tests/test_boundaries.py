"""The design card's boundaries: pipeline and trainer never import each other; data_specs imports
only numpy, zarr and the standard library."""

import ast
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def imported_roots(package: str) -> dict[str, set[str]]:
    found: dict[str, set[str]] = {}
    for f in (ROOT / package).rglob("*.py"):
        for node in ast.walk(ast.parse(f.read_text(), str(f))):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            for n in names:
                found.setdefault(n.split(".")[0], set()).add(str(f.relative_to(ROOT)))
    return found


@pytest.mark.parametrize("package, forbidden", [("pipeline", "trainer"), ("trainer", "pipeline")])
def test_sides_never_import_each_other(package, forbidden):
    roots = imported_roots(package)
    assert forbidden not in roots, f"{package} imports {forbidden} in {roots.get(forbidden)}"


def test_data_specs_imports_only_numpy_zarr_stdlib():
    allowed = {"numpy", "zarr", "data_specs", "__future__"} | set(sys.stdlib_module_names)
    roots = imported_roots("data_specs")
    bad = {k: v for k, v in roots.items() if k not in allowed}
    assert not bad, bad
