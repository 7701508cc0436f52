"""Point reduction on every sample G-code: targets, move rate, deviation, modules, cycle time
against the same plan without reduction. Prints a markdown table.

    python experiments/reduce_files.py [--data DIR] [--max-lines N] [--rate-tol F] [--only NAME ...]
"""
from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from planner import kinematics as kin
from planner.errors import InputError
from planner.pipeline import PlanOptions, plan_gcode, rapid_cell
from planner.rapid import render_rapid
from planner.reduce import ReduceOptions, move_rate_stats

sys.path.insert(0, str(Path(__file__).resolve().parent))
from move_time import lower_bound, time_breakdown  # noqa: E402

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "gcode"


def hops_over_beads(traj, radius_mm: float, bead_mm: float = 0.1, step_mm: float = 0.05) -> int:
    """Chained hops (a non-extruding segment between two extruding ones, flown without a stop)
    whose straight line passes within radius_mm (xy) of material printed before it that stands
    less than bead_mm below the hop, away from the hop's own ends."""
    from scipy.spatial import cKDTree
    ext = np.asarray(traj.extrude, bool)
    xyz = np.asarray(traj.xyz_m) * 1e3
    moving = np.asarray(traj.v_m_s) > 1e-6      # flown through, not a stop-and-go travel
    hop = np.flatnonzero(~ext[1:-1] & ext[:-2] & ext[2:] & moving[:-2]) + 1
    # printed material: every extruding segment sampled every step_mm (a hop may cross the
    # middle of a long line), each sample tagged with the row that prints it
    rows = np.flatnonzero(ext[1:]) + 1
    seg = np.linalg.norm(xyz[rows] - xyz[rows - 1], axis=1)
    cnt = np.maximum(np.ceil(seg / step_mm), 1).astype(int)
    owner = np.repeat(rows, cnt)
    frac = (np.arange(owner.size) - np.repeat(np.cumsum(cnt) - cnt, cnt) + 1) / np.repeat(cnt, cnt)
    samples = xyz[owner - 1] + frac[:, None] * (xyz[owner] - xyz[owner - 1])
    tree = cKDTree(samples[:, :2])
    n = 0
    for i in hop:
        p0, p1 = xyz[i - 1], xyz[i]
        length = float(np.linalg.norm(p1[:2] - p0[:2]))
        end = radius_mm + 0.05
        if length <= 2 * end:
            continue
        s = np.arange(end, length - end, step_mm) / length
        pts = p0 + s[:, None] * (p1 - p0)
        for k, near in enumerate(tree.query_ball_point(pts[:, :2], radius_mm)):
            near = np.asarray(near, dtype=np.int64)
            near = near[owner[near] < i - 1]            # printed before the hop's own run end
            if np.any(samples[near, 2] > pts[k, 2] - bead_mm):
                n += 1
                break
    return n


# the 5-axis samples and the machine their rotary words are for (README: "Five-axis G-code")
MACHINES = {"open5x_propeller_UV.gcode": "open5x", "s4_pi_side_paint_BC_G93.gcode": "s4_core_r_theta"}


def _plan(f: Path, opts: PlanOptions, collision: bool = True):
    from planner.collision import CollisionOptions
    tag = ""
    if f.name in MACHINES:
        opts = replace(opts, machine=MACHINES[f.name])
        tag = f" (--machine {MACHINES[f.name]})"
    if not collision:
        opts = replace(opts, collision=CollisionOptions(enabled=False))
    try:
        res = plan_gcode(f, opts)
    except InputError:  # the quirks file: planned repaired, as in sample_files.py
        opts = replace(opts, fix_z_drops=True)
        tag += " (--fix-z-drops)"
        res = plan_gcode(f, opts)
    return res, tag


def _pair(f: Path, rate_tol: float = ReduceOptions.rate_tol):
    """The file planned without and with reduction (at `rate_tol`), both with the collision
    check, or both without it where either plan has rows under the clearance (the table says
    how many)."""
    reduced = PlanOptions(reduce=ReduceOptions(rate_tol=rate_tol))
    base, tag = _plan(f, PlanOptions(reduce=ReduceOptions(enabled=False)))
    res, _ = _plan(f, reduced)
    under = max(base.collision_count, res.collision_count)
    if (res.timing is None or base.timing is None) and under and \
            res.orient.unreachable_count == 0 and base.orient.unreachable_count == 0:
        # rows under the collision clearance make the plan infeasible: the reduction and the
        # program are measured on the plans without the check
        base, tag = _plan(f, PlanOptions(reduce=ReduceOptions(enabled=False)), collision=False)
        res, _ = _plan(f, reduced, collision=False)
        tag += f" (--no-collision: {under:,} rows under the clearance with it)"
    return base, res, tag


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--max-lines", type=int, default=20000)
    ap.add_argument("--rate-tol", type=float, default=ReduceOptions.rate_tol,
                    help="the reduced plans' --rate-tol")
    ap.add_argument("--only", nargs="*", default=None, help="file names to plan (default all)")
    a = ap.parse_args()
    files = sorted(f for f in a.data.rglob("*.gcode") if not a.only or f.name in a.only)
    if not files:
        raise SystemExit(f"no G-code under {a.data}")
    print("| file | targets before / after | moves/s p50 / p99 / max (before p99) | shortest move ms "
          "| max deviation mm / deg | short moves slowed (under the minimum) | modules | cycle s before -> after | "
          "change | extra s: minimum / accelerations / travel | least extra s: rate, corners / + curves / wander | "
          "refit chains (moves before -> after) | "
          "hops over beads 0.25 / 0.45 mm | retracts / primes at standstill (s) | "
          "RAPID warnings |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    wall, cpu = time.perf_counter(), time.process_time()
    for f in files:
        base, res, tag = _pair(f, a.rate_tol)
        if a.rate_tol != ReduceOptions.rate_tol:
            tag += f" (--rate-tol {a.rate_tol:g})"
        if res.timing is None or base.timing is None:
            print(f"| {f.relative_to(a.data)}{tag} | infeasible |" + " |" * 13)
            continue
        rep = res.reduction
        mv = move_rate_stats(res.trajectory)["all"]
        mv0 = move_rate_stats(base.trajectory)["all"]
        notes: list[str] = []
        traj = res.trajectory
        files_out = render_rapid(f.stem, traj, rapid_cell(res.cell),
                                 kin.confdata(res.cell.robot, traj.q_rad), max_lines=a.max_lines,
                                 notes=notes)
        modules = len(files_out) - (1 if len(files_out) > 1 else 0)
        c0, c1 = base.timing.cycle_s, res.timing.cycle_s
        ro = res.options.reduce
        bd = time_breakdown(base.trajectory, traj, ro.min_move_ms * 1e-3)
        lb = lower_bound(base.trajectory, ro.min_move_ms * 1e-3, ro.path_tol_mm * 1e-3,
                         ro.rate_tol)
        accel = bd["accel_near_slowed_s"] + bd["accel_rest_s"] - bd["accel_base_s"]
        print(f"| {f.relative_to(a.data)}{tag} | {rep.targets_before:,} / {rep.targets_after:,} | "
              f"{mv['moves_per_s_p50']:.1f} / {mv['moves_per_s_p99']:.1f} / "
              f"{mv['moves_per_s_max']:.1f} ({mv0['moves_per_s_p99']:.1f}) | "
              f"{mv['shortest_move_ms']:.1f} | {rep.max_path_dev_mm:.4f} / "
              f"{rep.max_orient_dev_deg:.3f} | {rep.short_moves_slowed:,} "
              f"({rep.short_moves_under_minimum:,}) | {modules} | "
              f"{c0:.1f} -> {c1:.1f} | {100 * (c1 / c0 - 1):+.2f} % | "
              f"{bd['minimum_s']:.1f} / {accel:+.1f} / {bd['other_s'] + bd['path_s']:+.1f} | "
              f"{lb['extra_groups_s']:.1f} / {lb['extra_bound_s']:.1f} / "
              f"{lb['extra_wander_s']:.1f} | "
              f"{rep.refit_stretches:,} ({rep.refit_moves_before:,} -> {rep.refit_moves_after:,}) | "
              f"{hops_over_beads(traj, 0.25)} / {hops_over_beads(traj, 0.45)} | "
              f"{res.actions.retracts:,} / {res.actions.primes:,} ({res.actions.standstill_s:.1f}) | "
              f"{len(notes)} |",
              flush=True)
    print(f"\n{time.perf_counter() - wall:.0f} s wall, {time.process_time() - cpu:.0f} s CPU")


if __name__ == "__main__":
    main()
