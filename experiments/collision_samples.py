"""Every sample G-code file planned by `nps plan` with its defaults (collision checks on): the exit
code, the smallest clearance of the final trajectory, rows under the limit, the points listed
with reason "collision", and the seconds (CPU of the child, wall).

usage: python experiments/collision_samples.py [--data DIR] [--md OUT] [-- extra nps plan args]
DIR defaults to the shared data folder beside the repository (every *.gcode under it).
The bar (issue 13): every file has no row under the clearance, or exits 3 listing the colliding
points with reason "collision".
"""
from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from tables import emit, markdown_table

ROOT = Path(__file__).resolve().parents[1]
# files with rotary words are planned with the machine they were written for (as in the tests)
MACHINES = {"s4_pi_side_paint_BC_G93.gcode": "s4_core_r_theta",
            "open5x_propeller_UV.gcode": "open5x"}


def plan(gcode: Path, extra: list[str]) -> dict:
    with tempfile.TemporaryDirectory() as out:
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t = time.perf_counter()
        machine = ["--machine", MACHINES[gcode.name]] if gcode.name in MACHINES else []
        r = subprocess.run([sys.executable, "-m", "planner", "-q", "plan", str(gcode), "-o", out,
                            "--no-rapid", *machine, *extra], capture_output=True, text=True,
                           cwd=ROOT)
        wall = time.perf_counter() - t
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        row = {"file": str(gcode), "exit": r.returncode, "wall_s": round(wall, 1),
               "cpu_s": round(after.ru_utime + after.ru_stime - before.ru_utime
                              - before.ru_stime, 1)}
        reports = list(Path(out).glob("*_report.json"))
        if r.returncode not in (0, 3) or not reports:
            # the message names the file by its path here: the table names it by the data folder
            msg = (r.stderr.strip().splitlines() or [""])[-1]
            row["error"] = msg.replace(str(gcode), gcode.name)[:160]
            return row
        rep = json.loads(reports[0].read_text())
        c = (rep.get("metrics") or {}).get("collision") or {}
        pts = (rep.get("unreachable") or {}).get("points") or []
        coll = [p for p in pts if p.get("reason") == "collision"]
        row.update(points=rep.get("points") or (rep.get("metrics") or {}).get("points"),
                   checked=c.get("checked"), min_clearance_mm=c.get("min_clearance_mm"),
                   rows_under=c.get("rows_under_clearance"), moved=c.get("points_moved"),
                   collision_points=len(coll), other_unreachable=len(pts) - len(coll),
                   first_collision=coll[0]["what"] if coll else "",
                   travel_problem=rep.get("travel_problem") or "")
        ok_clear = (c.get("rows_under_clearance") or 0) == 0
        row["bar"] = "ok" if (r.returncode == 0 and ok_clear) or (r.returncode == 3 and coll) \
            or (r.returncode == 3 and ok_clear) else "NOT MET"
        return row


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data" / "gcode"))
    ap.add_argument("--md")
    ap.add_argument("--only", default="*.gcode", help="file name pattern")
    ap.add_argument("extra", nargs="*")
    a = ap.parse_args()
    files = sorted(Path(a.data).rglob(a.only))
    rows = []
    for f in files:
        rows.append(plan(f, a.extra))
        rows[-1]["file"] = str(f.relative_to(a.data))
        print(json.dumps(rows[-1]), flush=True)
    cols = ["file", "exit", "min_clearance_mm", "rows_under", "moved", "collision_points",
            "other_unreachable", "first_collision", "bar", "cpu_s", "wall_s"]
    # a file the planner refused shows its message where the first collision would stand
    text = markdown_table([dict(r, first_collision=r["error"]) if "error" in r else r
                           for r in rows], cols)
    emit(text, a.md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
