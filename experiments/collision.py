"""Collision stage on sample files and analytic parts: clearance before and after avoidance, points
adjusted, extra deviation from the normal, seconds (orientation vs collision stage; wall, and the
collision stage's CPU seconds).

usage: python experiments/collision.py [--data DIR] [--max-points N] [--clearance MM] [--md OUT]
Files with more extrusion points than --max-points are listed as skipped (the check costs far more
than the budget on big files; see README "Collision-aware printing").
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from planner.cell import load_cell  # noqa: E402
from tables import emit, markdown_table  # noqa: E402
from planner.collision import CollisionOptions  # noqa: E402
from planner.gcode import read_gcode  # noqa: E402
from planner.normals import estimate_normals  # noqa: E402
from planner.orient import OrientOptions, plan_orientation  # noqa: E402
from planner.pipeline import PlanOptions, _collision_stage  # noqa: E402


def analytic_parts():
    import collision_parts as cp
    return {"dome meeting the bed (80 mm, R 50)": cp.dome_on_bed(layers=1),
            "dense dome meeting the bed (0.5 mm rasters)": cp.dome_on_bed(layers=1,
                                                                          spacing_mm=0.5),
            "bowl (r 30, R 45)": cp.bowl(layers=1),
            "wall beside a 35 deg slope": cp.wall_beside_slope(height=20.0, layers=1),
            "channel beside a post": cp.channel_beside_post(channel_mm=12.0, post_x=28.0,
                                                            end_x=36.0)}


def run(name, tp, nr, cell, clearance_mm):
    oo = OrientOptions(max_tilt_deg=40)
    t = time.perf_counter()
    traj, orep = plan_orientation(tp, nr, cell, oo)
    t_orient = time.perf_counter() - t
    t, c = time.perf_counter(), time.process_time()
    out, rep, part = _collision_stage(traj, cell, PlanOptions(
        orient=oo, collision=CollisionOptions(enabled=True, clearance_mm=clearance_mm)))
    t_coll, c_coll = time.perf_counter() - t, time.process_time() - c
    from planner.collision import final_clearance
    after = final_clearance(out, cell, CollisionOptions(enabled=True, clearance_mm=clearance_mm),
                            part)
    d = after.distance_m * 1e3
    # how abruptly the plan turns between neighbouring targets of a run (avoidance may swing it)
    from planner.kinematics import quat_to_matrix
    Rm = quat_to_matrix(out.quat_wxyz).reshape(-1, 3, 3)
    same = (out.run[1:] == out.run[:-1]) & (out.run[1:] >= 0)
    tr = np.einsum("kij,kij->k", Rm[1:], Rm[:-1])
    turn = np.degrees(np.arccos(np.clip((tr - 1) / 2, -1, 1)))[same]
    joint = np.degrees(np.abs(np.diff(out.q_rad, axis=0))).max(axis=1)[same]
    return {"part": name, "points": len(traj),
            "min before mm": rep.under_before_mm["min"], "rows under before": rep.under_before_mm["rows"],
            "min after mm": float(d.min()), "rows under after": int((d < clearance_mm - 1e-9).sum()),
            "moved": rep.points_moved, "by spin": rep.moved_by_spin, "by lean": rep.moved_by_lean,
            "extra dev mean deg": rep.extra_deviation_mean_deg,
            "extra dev max deg": rep.extra_deviation_max_deg,
            "unresolved": rep.unresolved_count,
            "max turn deg": float(turn.max()) if turn.size else 0.0,
            "max joint step deg": float(joint.max()) if joint.size else 0.0,
            "first unresolved": rep.unresolved[0]["what"] if rep.unresolved else "",
            "orient s": t_orient, "collision s": t_coll, "collision cpu s": c_coll}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data" / "gcode" / "public"))
    ap.add_argument("--max-points", type=int, default=6000)
    ap.add_argument("--clearance", type=float, default=1.0)
    ap.add_argument("--md", help="write the table as Markdown here")
    a = ap.parse_args()
    cell = load_cell()
    rows, skipped = [], []
    for name, (tp, nr) in analytic_parts().items():
        rows.append(run(name, tp, nr, cell, a.clearance))
        print(rows[-1], flush=True)
    data = Path(a.data)
    for f in sorted(data.glob("*.gcode")) if data.is_dir() else []:
        tp = read_gcode(f)
        n = int(len(tp.extrusion_points()))
        if n > a.max_points:
            skipped.append(f"{f.name} ({n:,} points)")
            continue
        try:
            nr = estimate_normals(tp)
            rows.append(run(f.name, tp, nr, cell, a.clearance))
        except Exception as e:  # noqa: BLE001 - a file the planner refuses is a row too
            skipped.append(f"{f.name} ({type(e).__name__}: {e})")
            continue
        print(rows[-1], flush=True)
    text = markdown_table(rows, list(rows[0]) if rows else [])
    if skipped:
        text += "\nSkipped: " + "; ".join(skipped) + "\n"
    emit(text, a.md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
