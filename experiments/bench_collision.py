"""Cost of the collision stage: `plan_gcode` of synthetic non-planar parts with and without the
check + avoidance, each in a fresh Python process (the compiled kernel is loaded from its cache
there, as in a real `nps plan`), CPU time (time.process_time) and wall time.

Run: python experiments/bench_collision.py [--sizes 10000,100000] [--repeat N] [--json OUT]
     [--md OUT]

The parts are planner.synth spherical caps on a square, as in experiments/bench_scaling.py
(100k -> 70 mm side and 4 non-planar top layers, 1M -> 150 mm and 9). The bar (issue 13): check
and avoidance together cost at most 25 % more than the plan without them at 100k points, and the
per-point cost stays flat up to 1M. The load average is recorded: the machine is shared, and the
difference of two plans carries the other stages' noise; the stage's own CPU seconds (its calls
timed in the child) do not.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from tables import emit   # experiments/ is on the path when this script runs

ROOT = Path(__file__).resolve().parents[1]
PARTS = {10_000: (28.0, 2), 100_000: (70.0, 4), 1_000_000: (150.0, 9)}
BAR = 0.25


def _count_cpu(module, names, spent):
    """Wrap module.<name> for each name so the CPU seconds spent in it (outermost call only)
    add to spent[0]: the collision stage's own CPU time, whatever the other stages' noise."""
    depth = [0]

    def wrap(f):
        def inner(*a, **k):
            depth[0] += 1
            t = time.process_time()
            try:
                return f(*a, **k)
            finally:
                depth[0] -= 1
                if depth[0] == 0:
                    spent[0] += time.process_time() - t
        return inner
    for mod, name in ((m, n) for m in module for n in names if hasattr(m, n)):
        setattr(mod, name, wrap(getattr(mod, name)))


def child(gcode: str, on: bool) -> dict:
    import planner.collision
    import planner.pipeline
    from planner.collision import CollisionOptions
    from planner.pipeline import PlanOptions, plan_gcode
    spent = [0.0]
    # the stage's own calls: check + avoidance, and the final pass (also the one the travel
    # lift asks for) with the robot links
    _count_cpu([planner.pipeline, planner.collision],
               ["_collision_stage", "_final_clearance", "final_clearance"], spent)
    t, w = time.process_time(), time.perf_counter()
    res = plan_gcode(gcode, PlanOptions(collision=CollisionOptions(enabled=on)))
    out = {"cpu_s": time.process_time() - t, "wall_s": time.perf_counter() - w,
           "stage_cpu_s": spent[0],
           "stage_s": res.stage_s, "rows": len(res.trajectory),
           "points": int(res.toolpath.extrusion_points().size)}
    if res.collision is not None and on:
        c = res.collision
        out.update(min_clearance_mm=c.min_clearance_mm, rows_under=c.rows_under_clearance,
                   moved=c.points_moved, unresolved=c.unresolved_count,
                   collision_stage_s=c.stage_s)
    return out


def run_child(gcode: Path, on: bool, repeat: int = 1) -> dict:
    """The run of least CPU time of `repeat` fresh processes (the others' noise is the shared
    machine's, not the plan's)."""
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    runs = []
    for _ in range(max(1, repeat)):
        r = subprocess.run([sys.executable, __file__, "--child", str(gcode),
                            "on" if on else "off"], capture_output=True, text=True, env=env,
                           cwd=ROOT)
        if r.returncode != 0:
            raise RuntimeError(r.stderr[-2000:])
        runs.append(json.loads(r.stdout.strip().splitlines()[-1]))
    return min(runs, key=lambda x: x["cpu_s"])


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="10000,100000")
    ap.add_argument("--json")
    ap.add_argument("--md")
    ap.add_argument("--repeat", type=int, default=1, help="runs per plan; the least CPU kept")
    ap.add_argument("--child", nargs=2, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        print(json.dumps(child(a.child[0], a.child[1] == "on")))
        return 0
    from planner.synth import make_part
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for target in (int(s) for s in a.sizes.split(",")):
            side, k = PARTS[target]
            g = Path(tmp) / f"part{target}.gcode"
            g.write_text(make_part("sphere", "square", size_mm=side, n_nonplanar=k).gcode)
            load = os.getloadavg()[0]
            off = run_child(g, False, a.repeat)
            on = run_child(g, True, a.repeat)
            row = {"target": target, "points": off["points"], "rows": on["rows"],
                   "load_1min": round(load, 2),
                   "cpu_off_s": round(off["cpu_s"], 2), "cpu_on_s": round(on["cpu_s"], 2),
                   "wall_off_s": round(off["wall_s"], 2), "wall_on_s": round(on["wall_s"], 2),
                   "cpu_extra_pct": round(100 * (on["cpu_s"] / off["cpu_s"] - 1), 1),
                   "collision_us_per_point": round(1e6 * (on["cpu_s"] - off["cpu_s"])
                                                   / off["points"], 1),
                   "stage_cpu_s": round(on["stage_cpu_s"], 3),
                   "stage_pct": round(100 * on["stage_cpu_s"] / off["cpu_s"], 1),
                   "stage_us_per_point": round(1e6 * on["stage_cpu_s"] / off["points"], 2),
                   "min_clearance_mm": on.get("min_clearance_mm"),
                   "rows_under": on.get("rows_under"), "unresolved": on.get("unresolved"),
                   "stage_s_on": {k: round(v, 2) for k, v in on["stage_s"].items()}}
            rows.append(row)
            print(json.dumps(row), flush=True)
    by = {r["target"]: r for r in rows}
    ratio = None
    if 100_000 in by and 1_000_000 in by:
        ratio = by[1_000_000]["stage_us_per_point"] / by[100_000]["stage_us_per_point"]
    cols = ["points", "load_1min", "cpu_off_s", "cpu_on_s", "cpu_extra_pct", "stage_cpu_s",
            "stage_pct", "wall_off_s", "wall_on_s", "stage_us_per_point", "min_clearance_mm",
            "rows_under"]
    md = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    md += ["| " + " | ".join(str(r[c]) for c in cols) + " |" for r in rows]
    if ratio is not None:
        md.append(f"\nper-point stage CPU 1M / 100k: {ratio:.2f}")
    if 100_000 in by:
        r = by[100_000]
        ok = max(r["cpu_extra_pct"], r["stage_pct"]) <= 100 * BAR
        md.append(f"\n100k: +{r['cpu_extra_pct']} % CPU plan against plan, the stage's own CPU "
                  f"{r['stage_pct']} % of the plan without it "
                  f"({'within' if ok else 'over'} the {100 * BAR:.0f} % bar)")
    text = "\n".join(md) + "\n"
    emit(text, a.md)
    if a.json:
        Path(a.json).write_text(json.dumps({"rows": rows, "ratio_1m_100k": ratio}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
