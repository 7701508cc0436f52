"""Why does a plan collide? For the rows the collision stage leaves under the clearance, an
independent brute force (every bead ball printed by then against each tool shape) names the
nearest shape and the ball it meets: the row that laid that ball, how long before the tip's own
row and how far back along the path, the ball's radius; and the clearance the pose would have
with the file's own tool direction instead of the plan's: -n without the tilt cap for a 5-axis
file, straight down for a 3-axis one (what its printer did).

usage: python experiments/collision_diagnose.py FILE.gcode [--machine M] [--rows 12]
       [--clearance 1] [--tool NAME|FILE]
"""
from __future__ import annotations

import argparse
import sys
from collections import Counter
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from planner import dwell  # noqa: E402
from planner.cell import load_cell, tool_rotations  # noqa: E402
from planner.collision import CollisionOptions, clearance, tool_shapes  # noqa: E402
from planner.collision.part import bead_samples, layer_height_mm  # noqa: E402
from planner.collision.shapes import lowest_offset, signed_distance  # noqa: E402
from planner.collision.stage import printing_rows  # noqa: E402
from planner.gcode import read_gcode  # noqa: E402
from planner.kinematics import matrix_to_quat, quat_to_matrix  # noqa: E402
from planner.machine import load_machine  # noqa: E402
from planner.orient import plan_orientation  # noqa: E402
from planner.orient.options import FILE_DIRECTION_DEV_DEG  # noqa: E402
from planner.pipeline import PlanOptions, _collision_stage, plan_normals  # noqa: E402
from planner.reduce import reduce_points  # noqa: E402


def nearest(shapes, xyz, R, up_to, grid, reach_m=0.2):
    """Brute force: (distance m, shape name, ball index in grid order, 'part'|'bed')."""
    near = (grid.row <= up_to) & (np.linalg.norm(grid.xyz_m - xyz, axis=1) < reach_m)
    idx = np.flatnonzero(near)
    best = (np.inf, "", -1, "")
    for p in shapes:
        z = xyz[2] + float(lowest_offset(p, R[2:3, :])[0])
        if z < best[0]:
            best = (z, p.name, -1, "bed")
        if idx.size:
            local = ((grid.xyz_m[idx] - xyz) @ R - p.position_m) @ p.rotation
            d = signed_distance(p, local) - grid.radius_m[idx]
            k = int(np.argmin(d))
            if d[k] < best[0]:
                best = (float(d[k]), p.name, int(idx[k]), "part")
    return best


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("gcode")
    ap.add_argument("--machine")
    ap.add_argument("--tool")
    ap.add_argument("--rows", type=int, default=12)
    ap.add_argument("--clearance", type=float, default=1.0)
    a = ap.parse_args()
    opts = PlanOptions(collision=CollisionOptions(clearance_mm=a.clearance))
    cell = load_cell(tool=a.tool) if a.tool else load_cell()
    machine = load_machine(a.machine) if a.machine else None
    tp = read_gcode(a.gcode, machine=machine)
    nr = plan_normals(tp, opts.normals)
    # as plan_gcode: the smoothing keeps close to a file's own tool directions
    opts = replace(opts, orient=replace(opts.orient, max_dev_deg=(
        FILE_DIRECTION_DEV_DEG if tp.tool_dir is not None else 0.0)))
    full, orep = plan_orientation(tp, nr, cell, opts.orient)
    traj = full
    if orep.unreachable_count == 0:
        traj = dwell.split_runs(full, dwell.standing_seconds(tp, full))
        traj, _ = reduce_points(traj, opts.reduce)
    out, rep, part = _collision_stage(traj, cell, opts, full)
    shapes = tool_shapes(cell, opts.collision)
    printing = printing_rows(out, opts.collision.tip_exclude_mm)
    up_to = part.rows_of(out)
    grid = part.grid
    h = bead_samples(full).height_mm
    print(f"rows {len(out)} (full {len(full)}), bead height (median) {h:.3f} mm (from the layer "
          f"labels: {layer_height_mm(full):.3f}), balls {len(grid)}, "
          f"radius p50 {np.median(grid.radius_m) * 1e3:.3f} max {grid.radius_m.max() * 1e3:.3f}"
          f" mm; under before avoidance {rep.under_before_mm}; moved {rep.points_moved}; "
          f"unresolved {rep.unresolved_count}")
    bad = np.array([u["index"] for u in rep.unresolved], np.int64)
    if not bad.size:
        return 0
    print("what:", Counter(u["what"].split(",")[0] for u in rep.unresolved).most_common(6))
    print("layers:", Counter(int(out.layer[i]) for i in bad).most_common(8))
    print("printing rows among them:", int(printing[bad].sum()), "of", bad.size)
    # every unresolved row: in contact or only inside the margin, and with the file's own tool
    # direction (-n, no tilt cap, the best of 8 spins about it) instead of the plan's
    dist = np.array([u["clearance_mm"] for u in rep.unresolved])
    spins = np.radians(np.arange(0, 360, 45.0))
    own_axis = -out.normal if tp.tool_dir is not None else np.tile([0.0, 0.0, -1.0], (len(out), 1))
    Rf = tool_rotations(own_axis[bad], spins).reshape(-1, 3, 3)
    rep_rows = np.repeat(bad, len(spins))
    cf = clearance(np.repeat(out.xyz_m[bad], len(spins), 0), matrix_to_quat(Rf), up_to[rep_rows],
                   printing[rep_rows], shapes, grid, opts.collision.cap * 1e-3)
    best_file = cf.distance_m.reshape(len(bad), len(spins)).max(axis=1) * 1e3
    lim = a.clearance
    print(f"unresolved {bad.size}: plan clearance < 0 mm: {int((dist < 0).sum())}, 0..{lim:g} mm:"
          f" {int(((dist >= 0) & (dist < lim)).sum())}; with the file's own axis: < 0 mm: "
          f"{int((best_file < 0).sum())}, 0..{lim:g} mm: "
          f"{int(((best_file >= 0) & (best_file < lim)).sum())}, clears: "
          f"{int((best_file >= lim).sum())}")
    # the file's direction where it lies within the tilt cone (a 5-axis file's axis beyond it is
    # no pose the plan may take): the same counts over those rows
    unit = own_axis[bad] / np.linalg.norm(own_axis[bad], axis=1, keepdims=True)
    tilt_file = np.degrees(np.arccos(np.clip(-unit[:, 2], -1, 1)))
    inside = tilt_file <= opts.orient.max_tilt_deg + 1e-6
    print(f"file axis within the {opts.orient.max_tilt_deg:g} deg cone on {int(inside.sum())} of "
          f"{bad.size}: there plan < 0 mm: {int((dist[inside] < 0).sum())}, file axis < 0 mm: "
          f"{int((best_file[inside] < 0).sum())}; rows in contact where the file axis is not: "
          f"{int(((dist < 0) & (best_file >= 0)).sum())} "
          f"({int(((dist < 0) & (best_file >= 0) & inside).sum())} of them within the cone)")
    step = np.zeros(len(full))
    step[1:] = np.linalg.norm(np.diff(full.xyz_m, axis=0), axis=1) * 1e3
    s_full = np.cumsum(step)
    pick = bad[np.linspace(0, bad.size - 1, min(a.rows, bad.size)).astype(int)]
    R_all = quat_to_matrix(out.quat_wxyz).reshape(-1, 3, 3)
    print("| row | layer | tip z mm | printing | plan tilt deg | plan vs file axis deg | "
          "clearance mm | nearest | ball row lag | ball path mm back | same run | "
          "ball r mm, seen from the tip | "
          "file axis: clearance mm, nearest |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for i in pick:
        R = R_all[i]
        sh = shapes.printing if printing[i] else shapes.whole
        d, name, ball, what = nearest(sh, out.xyz_m[i], R, up_to[i], grid)
        axis_file = own_axis[i] / np.linalg.norm(own_axis[i])
        dev = np.degrees(np.arccos(np.clip(R[:, 2] @ axis_file, -1, 1)))
        tilt = np.degrees(np.arccos(np.clip(-R[2, 2], -1, 1)))
        # the file's own direction: the best of 24 spins about it
        Rf = tool_rotations(axis_file[None], np.radians(np.arange(0, 360, 15.0))).reshape(-1, 3, 3)
        fd = [nearest(sh, out.xyz_m[i], Rk, up_to[i], grid) for Rk in Rf]
        kb = int(np.argmax([x[0] for x in fd]))
        lag = path = run = rad = ""
        if ball >= 0:
            br = int(grid.row[ball])
            me = int(up_to[i])
            lag = me - br
            path = f"{s_full[me] - s_full[br]:.1f}"
            run = bool(full.run[br] == full.run[me] and full.run[me] >= 0)
            rad = f"{grid.radius_m[ball] * 1e3:.3f}"
            # where the ball is seen from the tip: up the nozzle axis, off it (mm)
            v = (grid.xyz_m[ball] - out.xyz_m[i]) @ R
            rad += f" at up {-v[2] * 1e3:.2f}, off {np.hypot(v[0], v[1]) * 1e3:.2f}"
            src = int(full.source_row[br])
            if src >= 0:
                rad += f", line {int(tp.line[src])}"
        print(f"| {i} | {out.layer[i]} | {out.xyz_m[i, 2] * 1e3:.2f} | {bool(printing[i])} | "
              f"{tilt:.1f} | {dev:.1f} | {d * 1e3:.2f} | {name} vs {what} | {lag} | {path} | "
              f"{run} | {rad} | {fd[kb][0] * 1e3:.2f}, {fd[kb][1]} vs {fd[kb][3]} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
