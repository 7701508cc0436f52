"""How much of each sample file holds its feed (within 2 %) as a function of the robot's axis
accelerations and the TCP acceleration: the figures a lab needs to judge the defaults against its
own robot. Orientation is planned once per file with the default options; only the timing is
repeated.

    python experiments/timing_limits.py [--data DIR] [--scales 1,1.5,2,3] [--tcp 2000,5000]

Prints a markdown table: one row per file, one column per (axis acceleration scale, TCP
acceleration mm/s2), each cell "within 2 % / ramps / dips" in % of extrusion length.
"""
from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

from planner.cell import load_cell
from planner.gcode import read_gcode
from planner.normals import estimate_normals
from planner.orient import plan_orientation
from planner.pipeline import PlanOptions, timing_setup
from planner.timing import time_trajectory

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "gcode"


def _floats(text: str) -> list[float]:
    return [float(x) for x in text.split(",") if x]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--scales", type=_floats, default=[1.0, 1.5, 2.0, 3.0])
    ap.add_argument("--tcp", type=_floats, default=[2000.0, 5000.0])
    a = ap.parse_args()
    files = [f for f in sorted(a.data.rglob("*.gcode")) if "quirks" not in f.parts]
    if not files:
        raise SystemExit(f"no G-code under {a.data}")
    cell = load_cell()
    opts = PlanOptions()
    combos = [(s, t) for t in a.tcp for s in a.scales]
    acc = ", ".join(f"{x:g}" for x in cell.acc_rad_s2 * 57.29577951308232)
    print(f"axis accelerations at scale 1: [{acc}] deg/s2 (cell {cell.name})\n")
    print("| file | " + " | ".join(f"acc x{s:g}, TCP {t / 1000:g} m/s2" for s, t in combos) + " |")
    print("|---|" + "---|" * len(combos))
    for f in files:
        tp = read_gcode(f)
        nr = estimate_normals(tp, opts.normals)
        traj, orep = plan_orientation(tp, nr, cell, opts.orient)
        name = str(f.relative_to(a.data))
        if orep.unreachable_count:
            print(f"| {name} | unreachable points: {orep.unreachable_count} |")
            continue
        cells = []
        for scale, tcp in combos:
            lim, travel = timing_setup(cell, replace(opts, tcp_acc_mm_s2=tcp))
            lim = replace(lim, acc_rad_s2=lim.acc_rad_s2 * scale)
            _, rep = time_trajectory(traj, lim, travel)
            cells.append(f"{100 * rep.within_tol_fraction:.1f} / {100 * rep.ramp_fraction:.1f} / "
                         f"{100 * rep.dip_fraction:.1f}")
        print(f"| {name} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
