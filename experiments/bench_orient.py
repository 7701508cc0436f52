"""Orientation + IK speed: 100k and 1M points on a dome-topped part, optimiser method.

Run: python experiments/bench_orient.py [--cell NAME]
Prints seconds per stage, microseconds per point and the 1M / 100k per-point ratio.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
import orient_parts  # noqa: E402

from planner.orient import OrientOptions, plan_orientation  # noqa: E402


def part(points: int):
    """Dome R 400 mm over a 150 mm radius disc, 0.5 mm steps, 1 mm raster spacing; layers are
    added until the point count is reached, then the path is cut to exactly `points` rows."""
    per_layer = 141_000
    layers = max(1, int(np.ceil(points / per_layer)))
    tp, nr = orient_parts.dome(R=400.0, radius=150.0, layers=layers, step_mm=0.5,
                               spacing_mm=1.0)
    keep = nr.rows[nr.rows <= nr.rows[min(points, len(nr.rows)) - 1]]
    nr.rows, nr.normal = keep, nr.normal[: len(keep)]
    return tp, nr


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cell", default=None)
    ap.add_argument("--sizes", default="100000,1000000")
    args = ap.parse_args()
    from planner.cell import load_cell
    cell = load_cell(args.cell)
    rows = []
    for n in [int(v) for v in args.sizes.split(",")]:
        tp, nr = part(n)
        t = time.perf_counter()
        _, rep = plan_orientation(tp, nr, cell, OrientOptions())
        dt = time.perf_counter() - t
        rows.append((n, dt))
        stages = ", ".join(f"{k} {v:.2f}" for k, v in rep.stage_s.items())
        print(f"{n:>9,} points: {dt:6.2f} s ({1e6 * dt / n:.1f} us/point; {stages}); "
              f"stations {rep.stations:,}, refined {rep.refined_points:,}, "
              f"unreachable {rep.unreachable_count:,}, branch changes "
              f"{rep.branch_changes_in_runs}")
    if len(rows) >= 2:
        (n0, t0), (n1, t1) = rows[0], rows[-1]
        print(f"per-point cost ratio {n1:,} / {n0:,}: {(t1 / n1) / (t0 / n0):.2f}")


if __name__ == "__main__":
    main()
