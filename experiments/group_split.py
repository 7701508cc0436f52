"""Where a reduced plan spends more than the rate-group floor of `move_time.lower_bound`, and why.

    python experiments/group_split.py FILE [--machine NAME] [--no-collision]

The floor counts each group of segments between rate jumps and sharp corners once, at least
the shortest move. A group the reduced plan takes in several moves costs more; of the groups
that take less than the shortest move at the feed (one move would do, if one could hold them)
it counts those no single move can hold by the reducer's own rules:
- path: the group's points stand more than 2 x the path tolerance off the chord between its
  ends (a move's ends may lie up to the tolerance off the points, so no line holds them);
- rate: no filament rate lies within the rate tolerance (plus the E rounding allowance) of
  every segment's (a move carries one rate).
Prints the counts and the extra seconds over the floor of each kind.
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from move_time import _moves, rate_groups  # noqa: E402

from planner.collision import CollisionOptions  # noqa: E402
from planner.pipeline import PlanOptions, plan_gcode  # noqa: E402
from planner.reduce import E_RESOLUTION_MM, ReduceOptions  # noqa: E402


def _groups(base, path_tol_m: float, rate_tol: float):
    """The base plan's moves, split into groups as `move_time.lower_bound` does."""
    m, L, f, e, _, _, _, _, new = rate_groups(base, path_tol_m, rate_tol, E_RESOLUTION_MM)
    return m, L, f, e, np.cumsum(new) - 1


def split_reasons(base, reduced, min_s: float, path_tol_m: float, rate_tol: float) -> dict:
    m, L, f, e, group = _groups(base, path_tol_m, rate_tol)
    t_group = np.bincount(group, weights=L / f)
    floor = np.maximum(min_s, t_group)
    # each reduced move to the group of the original row it ends on
    src_b = np.asarray(base.source_row)[m]
    order = np.argsort(src_b, kind="stable")
    mr, Lr, _, _ = _moves(reduced)
    pos = np.clip(np.searchsorted(src_b[order], np.asarray(reduced.source_row)[mr]), 0, m.size - 1)
    g_r, f_r = group[order][pos], f[order][pos]
    per_group = np.bincount(g_r, weights=np.maximum(min_s, Lr / f_r), minlength=floor.size)
    moves = np.bincount(g_r, minlength=floor.size)
    extra = per_group - floor
    short = np.flatnonzero((moves >= 2) & (t_group < min_s))
    first = np.searchsorted(group, short)
    last = np.searchsorted(group, short, side="right") - 1
    xyz = np.asarray(base.xyz_m, float)
    off_line = np.zeros(short.size, bool)
    no_rate = np.zeros(short.size, bool)
    for i, (a, b) in enumerate(zip(first, last)):
        P = xyz[m[a] - 1:m[b] + 1]
        dv = P[-1] - P[0]
        t = np.clip((P - P[0]) @ dv / max(dv @ dv, 1e-30), 0.0, 1.0)
        off_line[i] = np.linalg.norm(P - (P[0] + t[:, None] * dv), axis=1).max() > 2 * path_tol_m
        ll, ee = L[a:b + 1], e[a:b + 1]
        k = ll >= path_tol_m
        if k.any():
            lo = ((ee - E_RESOLUTION_MM / ll) / (1 + rate_tol))[k].max()
            hi = ((ee + E_RESOLUTION_MM / ll) / (1 - rate_tol))[k].min()
            no_rate[i] = lo > hi
    ex = extra[short]
    either = off_line | no_rate
    return {"groups": int(floor.size), "extra_over_floor_s": float(extra.sum()),
            "several_moves": int((moves >= 2).sum()),
            "short_groups": int(short.size), "short_groups_extra_s": float(ex.sum()),
            "off_line": int(off_line.sum()), "off_line_extra_s": float(ex[off_line].sum()),
            "no_rate": int(no_rate.sum()), "no_rate_extra_s": float(ex[no_rate].sum()),
            "either": int(either.sum()), "either_extra_s": float(ex[either].sum()),
            # such a group takes at least two moves of min_s: min_s more than its floor
            "either_least_s": float(either.sum() * min_s)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("gcode", type=Path)
    ap.add_argument("--machine", default=None)
    ap.add_argument("--no-collision", action="store_true")
    a = ap.parse_args()
    opts = PlanOptions(machine=a.machine)
    if a.no_collision:
        opts = replace(opts, collision=CollisionOptions(enabled=False))
    base = plan_gcode(a.gcode, replace(opts, reduce=ReduceOptions(enabled=False)))
    res = plan_gcode(a.gcode, opts)
    ro = res.options.reduce
    out = split_reasons(base.trajectory, res.trajectory, ro.min_move_ms * 1e-3,
                        ro.path_tol_mm * 1e-3, ro.rate_tol)
    for key, val in out.items():
        print(f"{key}: {val:.1f}" if isinstance(val, float) else f"{key}: {val}")


if __name__ == "__main__":
    main()
