"""Did a change alter the trajectories? Two trajectory stores of the same shapes, frame by frame.

    python -m bench.compare_stores STORE_A STORE_B

For every shape id in both stores (complete in both), prints whether its frames are bit-identical
and the largest coordinate difference over all its frames. Run `ddm-pipeline precompute` of one
spec before and after a kernel change, with `[experiment] output` pointed at two directories,
then compare the two `trajectories.zarr`.
"""

from __future__ import annotations

import argparse

import numpy as np

from data_specs import TrajectoryStore


def compare(a: TrajectoryStore, b: TrajectoryStore) -> list[dict]:
    """One row per shape id complete in both stores: {"shape_id", "identical", "max_abs_diff"}
    (max_abs_diff is inf where the frame counts or shapes differ)."""
    done_b = {b.shape_ids[s]: s for s in b.shapes()}
    rows = []
    for s in a.shapes():
        name = a.shape_ids[s]
        if name not in done_b:
            continue
        fa, fb = a.frames(s), b.frames(done_b[name])
        if fa.shape != fb.shape:
            rows.append({"shape_id": name, "identical": False, "max_abs_diff": float("inf")})
            continue
        rows.append({"shape_id": name, "identical": bool(np.array_equal(fa, fb)),
                     "max_abs_diff": float(np.abs(fa.astype(np.float64) - fb).max())})
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("store_a")
    parser.add_argument("store_b")
    args = parser.parse_args()
    rows = compare(TrajectoryStore(args.store_a), TrajectoryStore(args.store_b))
    if not rows:
        raise SystemExit("no shape id is complete in both stores")
    for r in rows:
        print(f"{r['shape_id']}: {'bit-identical' if r['identical'] else 'differs'}, max |difference| {r['max_abs_diff']:.3g}")
    print(f"{sum(r['identical'] for r in rows)} of {len(rows)} shapes bit-identical")


if __name__ == "__main__":
    main()
