"""Where a sample file's dips are and what limits them: the limiting constraint's share of the
length, the turn angle of the path at each dip's slowest row, and whether one of the two segments
there is shorter than 1 mm (an infill connector, where the controller's zone - and the planner's
corner blend - shrinks to half the segment).

    python experiments/dip_corners.py FILE.gcode [FILE.gcode ...]

Prints, per file and per range of turn angle, the number of dips and their share of the
extrusion length (default options).
"""
from __future__ import annotations

import sys

import numpy as np

from planner.pipeline import PlanOptions, plan_gcode
from planner.timing import DIP_CAUSES

BINS_DEG = (0, 30, 60, 100, 150, 181)


def main(paths: list[str]) -> None:
    if not paths:
        raise SystemExit(__doc__)
    for path in paths:
        res = plan_gcode(path, PlanOptions(rapid=False))
        timed, rep = res.trajectory, res.timing
        if rep is None:
            print(f"{path}: not timed (infeasible plan)")
            continue
        d = rep.dips
        x = timed.xyz_m
        v = timed.v_m_s
        # the slowest row of each dip (dips are short: a few rows each)
        lens = d.end_row - d.start_row + 1
        rows = np.repeat(d.start_row, lens) + (np.arange(lens.sum()) - np.repeat(np.cumsum(lens) - lens, lens))
        owner = np.repeat(np.arange(len(d)), lens)
        order = np.lexsort((v[rows], owner))
        first = np.concatenate(([0], np.cumsum(lens)[:-1]))
        slow = rows[order][first]
        slow = np.clip(slow, 1, len(x) - 2)
        a, b = x[slow] - x[slow - 1], x[slow + 1] - x[slow]
        la, lb = np.linalg.norm(a, axis=1), np.linalg.norm(b, axis=1)
        cos = np.einsum("ij,ij->i", a, b) / np.maximum(la * lb, 1e-15)
        turn = np.degrees(np.arccos(np.clip(cos, -1, 1)))
        short = np.minimum(la, lb) < 1e-3
        total = rep.extrusion_length_m
        print(f"{path}: {len(d)} dips, {100 * rep.dip_fraction:.2f} % of the extrusion length")
        share = np.bincount(d.cause, weights=d.length_m, minlength=len(DIP_CAUSES)) / total
        print("  by cause: " + ", ".join(f"{DIP_CAUSES[i]} {100 * share[i]:.2f} %"
                                         for i in np.argsort(-share, kind="stable") if share[i] > 0))
        for lo, hi in zip(BINS_DEG[:-1], BINS_DEG[1:]):
            m = (turn >= lo) & (turn < hi)
            print(f"  turn {lo:3d}-{min(hi, 180):3d} deg: {m.sum():5d} dips, "
                  f"{100 * d.length_m[m].sum() / total:.2f} % "
                  f"(next to a segment < 1 mm: {100 * d.length_m[m & short].sum() / total:.2f} %)")


if __name__ == "__main__":
    main(sys.argv[1:])
