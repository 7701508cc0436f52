"""Plan every sample G-code in ../shared/data/gcode with the default options; print a markdown
table of what a lab checks: reach, tilt, margins, speed holding, cycle time.

    python experiments/sample_files.py [--data DIR] [--corner-speed polyline|path]
"""
from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

from planner.errors import InputError
from planner.pipeline import PlanOptions, plan_gcode

from collision_samples import MACHINES   # the machine each 5-axis sample file was written for

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "gcode"


def _standstills(traj) -> int:
    """Rows inside a run (extruding moves on both sides) where the TCP is below 1 mm/s."""
    ext = traj.extrude
    inner = ext[1:-1] & ext[:-2] & ext[2:]
    return int((inner & (traj.v_m_s[1:-1] < 1e-3)).sum())


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--corner-speed", choices=("polyline", "path"), default="polyline")
    a = ap.parse_args()
    opts = PlanOptions(corner_speed=a.corner_speed)
    files = sorted(a.data.rglob("*.gcode"))
    if not files:
        raise SystemExit(f"no G-code under {a.data}")
    print("| file | points | layers | feasible | tilt max deg | min joint margin deg | min abs q5 deg "
          "| dev from d* mean / p95 deg | within 2 % of feed | ramps | dips | zones slower "
          "| standstills in runs | chained travels | cycle s | plan s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for f in files:
        name = str(f.relative_to(a.data))
        t = time.perf_counter()
        try:
            res = plan_gcode(f, opts)
        except InputError as e:  # a file the planner refuses: say why, then plan it repaired
            print(f"| {name} | refused (exit 2): {e.message} |" + " |" * 14)
            if f.name in MACHINES:      # a 5-axis file: with the machine it was written for
                name += f" (--machine {MACHINES[f.name]})"
                res = plan_gcode(f, replace(opts, machine=MACHINES[f.name]))
            else:
                name += " (--fix-z-drops)"
                res = plan_gcode(f, replace(opts, fix_z_drops=True))
        el = time.perf_counter() - t
        o, tr = res.orient, res.timing
        timing = (f"{100 * tr.within_tol_fraction:.1f} % | {100 * tr.ramp_fraction:.1f} % | "
                  f"{100 * tr.dip_fraction:.1f} % ({len(tr.dips)}) | "
                  f"{100 * tr.zone_slow_fraction:.1f} % | {_standstills(res.trajectory)} | "
                  f"{tr.chained_travels}/{tr.chained.size} | {tr.cycle_s:.0f}"
                  if tr is not None else "- | - | - | - | - | - | -")
        print(f"| {name} | {o.points:,} | {res.toolpath.n_layers} | "
              f"{'yes' if res.feasible else 'NO'} | {o.tilt_max_deg:.2f} | "
              f"{min(o.joint_margin_min_deg):.1f} | {o.q5_min_abs_deg:.1f} | "
              f"{o.deviation_mean_deg:.2f} / {o.deviation_p95_deg:.2f} | {timing} | {el:.1f} |")


if __name__ == "__main__":
    main()
