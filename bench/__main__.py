"""Run every benchmark module and print one table of ratios.

    python -m bench              # all
    python -m bench ddk metrics  # some
    DDM_BENCH_QUICK=1 python -m bench   # smaller sizes, for a smoke run
"""

from __future__ import annotations

import importlib
import sys
import time

MODULES = ("ddk", "pipeline", "train", "metrics", "mesh")


def print_rows(rows: list[dict]) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title="DDM benchmarks (ratio = baseline time / ours, same run)")
    for col in ("benchmark", "baseline s", "ours s", "ratio", "note"):
        table.add_column(col, overflow="fold")
    for r in rows:
        base = "" if r.get("baseline_s") is None else f"{r['baseline_s']:.4g}"
        ours = "" if r.get("ours_s") is None else f"{r['ours_s']:.4g}"
        ratio = "" if r.get("ratio") is None else f"{r['ratio']:.1f}x"
        table.add_row(r["name"], base, ours, ratio, r.get("note", ""))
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
            rows.extend(module.run())
        except Exception as exc:  # one broken benchmark must not hide the others' figures
            rows.append({"name": f"bench_{name}", "note": f"FAILED: {type(exc).__name__}: {exc}"})
        print(f"bench_{name}: {time.perf_counter() - t0:.0f} s", file=sys.stderr)
        print_rows(rows)  # the table so far: a long run shows its figures as they come


if __name__ == "__main__":
    main(sys.argv[1:])
