"""Run every benchmark module and print one table of ratios.

    python -m bench              # all: ddk pipeline store parallel train metrics mesh
    python -m bench ddk metrics  # some
    DDM_BENCH_QUICK=1 python -m bench   # smaller sizes, for a smoke run
"""

from __future__ import annotations

import importlib
import sys
import time

MODULES = ("ddk", "pipeline", "store", "parallel", "train", "metrics", "mesh")


def print_rows(rows: list[dict], title: str = "DDM benchmarks") -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"{title} (ratio = baseline time / ours, both measured in this run)")
    for col in ("benchmark", "baseline", "baseline s", "ours s", "ratio", "note"):
        table.add_column(col, overflow="fold")
    for r in rows:
        base = "" if r.get("baseline_s") is None else f"{r['baseline_s']:.4g}"
        ours = "" if r.get("ours_s") is None else f"{r['ours_s']:.4g}"
        # a ratio is only shown against a named baseline, never a row against itself
        ratio = "" if r.get("ratio") is None or not r.get("baseline") else f"{r['ratio']:.2f}x"
        table.add_row(r["name"], r.get("baseline", ""), base, ours, ratio, r.get("note", ""))
    Console(width=200).print(table)


def main(argv: list[str]) -> None:
    names = argv or list(MODULES)
    rows: list[dict] = []
    for name in names:
        try:
            module = importlib.import_module(f"bench.bench_{name}")
        except ModuleNotFoundError as exc:
            print(f"skipping bench_{name}: {exc}", file=sys.stderr)
            continue
        t0 = time.perf_counter()
        try:
            new = module.run()
        except Exception as exc:  # one broken benchmark must not hide the others' figures
            new = [{"name": f"bench_{name}", "note": f"FAILED: {type(exc).__name__}: {exc}"}]
        rows.extend(new)
        # this group's rows as they come (a long run shows its figures early); the whole table once at the end
        print_rows(new, title=f"bench_{name} ({time.perf_counter() - t0:.0f} s)")
    if len(names) > 1:
        print_rows(rows)


if __name__ == "__main__":
    main(sys.argv[1:])
