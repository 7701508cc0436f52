"""The joint-space repair on a hard cell: a synthetic dome placed at the edge of the IRB 1200's
reach, so that a large share of its points leave the fast path (axis, spin, branch) below a joint
or wrist margin and go to the CasADi/IPOPT repair.

Run: python experiments/bench_repair.py [--sizes 100000] [--place -1375] [--search] [--collision]
     [--workers N]

Per size, in one fresh process each (so the NLPs are built inside the measured time): the G-code
is generated (not timed), then `plan_gcode` (read, normals, orientation, timing; no RAPID) is
timed, wall and CPU. The share of points that need the repair is measured separately with the
fast path alone (`refine=False, search=False`): points below the margins after it. Printed: a
markdown row per size with the points, that share, what the repair tried / fixed, windows and
failed windows, the orientation and whole-plan seconds, microseconds per point, the exit the CLI
would give, and the load average (the machine is shared: wall seconds under load mean little).
The issue's bar: >= 30 % of 100k points need the repair, the whole plan <= 30 s, and the per-point
cost at 1M at most 1.3 x that at 100k. The collision stage is off unless --collision: the dome at
the edge of the reach meets the reference hot end at its first layers (exit 3 whatever the
orientation does), and the stage's own cost is measured by bench_collision.py. --workers N plans
the orientation's blocks on a LocalCluster of N processes started inside the timed plan (as
`nps plan --workers N` does); CPU seconds are then the main process's and the workers' together.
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

ROOT = Path(__file__).resolve().parents[1]
PARTS = {100_000: (70.0, 4), 1_000_000: (150.0, 9)}     # as bench_scaling: side mm, top layers


def child(size: int, place_mm: float, search: bool, collision: bool, workers: int) -> dict:
    from planner.collision import CollisionOptions
    from planner.orient import OrientOptions, plan_orientation
    from planner.pipeline import PlanOptions, plan_gcode
    from planner.synth import make_part

    side, k = PARTS.get(size, (round((size / (5.0 * 4)) ** 0.5, 1), 4))
    part = make_part("sphere", "square", size_mm=side, n_nonplanar=k)
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "part.gcode"
        path.write_text(part.gcode)
        place = f"{place_mm:g},0"
        opts = PlanOptions(robot="irb1200", rapid=False,
                           orient=OrientOptions(place=place, search=search),
                           collision=CollisionOptions(enabled=collision))
        w0, c0 = time.perf_counter(), time.process_time()
        client = None
        if workers:
            from planner.sweep import local_client
            client = local_client(workers)
            w_cpu0 = sum(client.run(time.process_time).values())
        res = plan_gcode(str(path), opts, client=client)
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
        if client is not None:
            cpu += sum(client.run(time.process_time).values()) - w_cpu0
            cluster = client.cluster
            client.close()
            cluster.close()
    # the share that needs the repair: the fast path alone on the plan's own points and normals
    _, fast = plan_orientation(res.toolpath, res.normals, res.cell,
                               OrientOptions(place=place, refine=False, search=False))
    o = res.orient
    return dict(size=size, points=int(o.points), need=int(fast.unreachable_count),
                tried=int(o.repair_points_tried), fixed=int(o.repair_points_fixed),
                windows=int(o.refine_windows), failed=int(o.refine_failures),
                splits=int(o.run_splits), left=int(o.unreachable_count),
                orient_s=float(res.stage_s.get("orient", float("nan"))), wall_s=wall, cpu_s=cpu,
                exit=0 if res.feasible else 3, load=os.getloadavg()[0], workers=workers)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="100000")
    ap.add_argument("--place", type=float, default=-1375.0, help="part centre x in the wobj, mm")
    ap.add_argument("--search", action="store_true", help="also run the search after the repair")
    ap.add_argument("--collision", action="store_true", help="plan with the collision stage")
    ap.add_argument("--workers", type=int, default=0,
                    help="plan the orientation's blocks on a LocalCluster of N processes")
    ap.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child is not None:
        print(json.dumps(child(a.child, a.place, a.search, a.collision, a.workers)))
        return
    print("| target | points | need the repair | tried / fixed | windows (failed) | left | "
          "orientation s | plan s (CPU s) | us/point | exit | load |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    rows = []
    for size in (int(s) for s in a.sizes.split(",")):
        cmd = [sys.executable, __file__, "--child", str(size), "--place", str(a.place)]
        cmd += ["--search"] if a.search else []
        cmd += ["--collision"] if a.collision else []
        cmd += ["--workers", str(a.workers)] if a.workers else []
        r = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True,
                                      cwd=ROOT).stdout.strip().splitlines()[-1])
        rows.append(r)
        who = f" on {r['workers']} workers" if r["workers"] else ""
        print(f"| {size:,}{who} | {r['points']:,} | {r['need']:,} ({100 * r['need'] / r['points']:.1f} %) "
              f"| {r['tried']:,} / {r['fixed']:,} | {r['windows']} ({r['failed']}) | {r['left']:,} "
              f"| {r['orient_s']:.1f} | {r['wall_s']:.1f} ({r['cpu_s']:.1f}) "
              f"| {1e6 * r['wall_s'] / r['points']:.0f} | {r['exit']} | {r['load']:.1f} |",
              flush=True)
    if len(rows) > 1:
        per = [r["cpu_s"] / r["points"] for r in rows]
        print(f"\nper-point CPU cost, largest / smallest size: {per[-1] / per[0]:.2f}")


if __name__ == "__main__":
    main()
