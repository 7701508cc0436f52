"""Where the reduced plan's extra cycle time goes, and the least extra time the move rules allow.

- `time_breakdown(base, reduced, min_s)`: extruding time of the reduced plan against the
  unreduced one, split into the minimum itself (each slowed move's min_s against its length at
  the G-code's feed), the acceleration / joint-limit time above the feed (slowed moves and their
  two neighbours on either side apart from the rest), the change of path length (chords are
  shorter than the polyline they replace) and everything else (travel, standstill).
- `lower_bound(base, min_s, path_tol_m, rate_tol)`: the least extra extruding time over the
  G-code's feeds that a program with moves of at least min_s needs, from facts any program
  within the reducer's rules obeys: a move cannot span two neighbouring segments whose filament
  per mm bands (rate_tol and the E rounding allowance) do not overlap, nor a sharp corner
  (>= 45 deg, both segments longer than path_tol over its sine), so each group of segments
  between such places takes at least min_s ("groups"); with curves: on a curve of radius r no
  polyline within path_tol has chords longer than 4 sqrt(r path_tol) (vertices outside, chords'
  middles inside the band), so a curve segment takes at least min_s per such chord, curvature
  at a vertex = turn / mean adjacent length on gentle turns of short segments (an estimate:
  a sliced curve's noise is not in it). Acceleration is not counted: the plan's own dips come
  on top in both plans.
  With the points' wander ("wander"), proven: a move holds a run of consecutive original
  points (taken in path order, each by the move nearest it) within path_tol of its line, so
  inside a slab 2 path_tol wide, so every three of them span a triangle no higher than
  2 path_tol at its lowest (its width). Where the points need G such parts between two of
  them, at least G - 2 moves lie wholly on the path between the two (`_wander_extra`), each
  at least min_s: what no program within the tolerance avoids (assumed: a program's moves
  hold the points in path order).
"""
from __future__ import annotations

import numpy as np
from numba import njit


_WINDOW = 24        # points of the longest window the wander bound looks at


@njit(cache=True)
def _wide(xyz, a, b, k, width):
    """Whether points a, b, k span a triangle wider than `width` (its lowest height)."""
    u = xyz[b] - xyz[a]
    v = xyz[k] - xyz[a]
    c = np.cross(u, v)
    longest = max(np.sqrt((u * u).sum()), np.sqrt((v * v).sum()),
                  np.sqrt(((xyz[k] - xyz[b]) ** 2).sum()))
    return longest > 0 and np.sqrt((c * c).sum()) / longest > width


@njit(cache=True)
def _wander_extra(xyz, t_seg, group_first, group_last, width, min_s):
    """Least extra time per group of points (group_first[g] .. group_last[g]; t_seg[k] the
    time at the feed from point k - 1 to point k). A move holds a part of consecutive points
    no three of which span a triangle wider than `width`; G(u, v), the fewest such parts for
    points u..v (greedy, optimal for a property every subset of a part has), means at least
    G - 2 moves lie wholly on the path between points u and v (all but the first and last
    part's: their vertices lie between their points and their neighbours'), each at least
    min_s long, so that stretch takes at least (G - 2) min_s - t(u, v) more than at the feed.
    Windows that do not overlap add up: the best such set (a DP over windows of up to
    _WINDOW points)."""
    out = np.zeros(group_first.size)
    for g in range(group_first.size):
        f0, f1 = group_first[g], group_last[g]
        n = f1 - f0 + 1
        T = np.zeros(n)
        for k in range(1, n):
            T[k] = T[k - 1] + t_seg[f0 + k]
        best = np.zeros(n)               # best[v]: the most extra from windows up to point v
        for u in range(n):
            if u > 0 and best[u - 1] > best[u]:
                best[u] = best[u - 1]
            start = u                    # the greedy's current part: start .. k - 1
            parts = 1
            for k in range(u + 1, min(n, u + _WINDOW)):
                wide = False
                for a in range(start, k - 1):
                    for b in range(a + 1, k):
                        if _wide(xyz, f0 + a, f0 + b, f0 + k, width):
                            wide = True
                            break
                    if wide:
                        break
                if wide:
                    parts += 1
                    start = k
                gain = (parts - 2) * min_s - (T[k] - T[u])
                if best[u] + gain > best[k]:
                    best[k] = best[u] + gain
        out[g] = best[n - 1]
    return out


_CELLS = 16         # places per segment where the ends bound lets a vertex's nearest path point be
_CELL_WINDOW = 96   # cells of the longest move it looks at (longer ones count as free)


@njit(cache=True)
def _wide_pts(a, b, c, width):
    """Whether points a, b, c (3-vectors) span a triangle wider than `width` (scalars only)."""
    u0, u1, u2 = b[0] - a[0], b[1] - a[1], b[2] - a[2]
    v0, v1, v2 = c[0] - a[0], c[1] - a[1], c[2] - a[2]
    w0, w1, w2 = c[0] - b[0], c[1] - b[1], c[2] - b[2]
    x0, x1, x2 = u1 * v2 - u2 * v1, u2 * v0 - u0 * v2, u0 * v1 - u1 * v0
    longest2 = max(u0 * u0 + u1 * u1 + u2 * u2, v0 * v0 + v1 * v1 + v2 * v2,
                   w0 * w0 + w1 * w1 + w2 * w2)
    area2 = x0 * x0 + x1 * x1 + x2 * x2
    return longest2 > 0 and area2 > width * width * longest2


@njit(cache=True)
def _wide_with(held, nh, c, width):
    """Whether a triangle of c with any two of the first nh held points is too wide."""
    for i in range(nh):
        for j in range(i + 1, nh):
            if _wide_pts(held[i], held[j], c, width):
                return True
    return False


@njit(cache=True)
def _ends_extra(xyz, t_seg, group_first, group_last, width, min_s):
    """Least extra time per group (as `_wander_extra`) when every vertex of a program also lies
    within the tolerance of the original path, as the reducer's rules ask (a kept point is on
    it, a refit vertex within the tolerance): a move from vertex Va to Vb then holds, within the
    tolerance of its line, the path points Ba, Bb nearest its vertices and every original point
    between them, so no three of those span a triangle wider than `width`; the same holds for
    any part of the path between them (the tube is convex). Each segment is cut into _CELLS
    cells; a move whose nearest path points lie in cells A and B holds at least the path from
    the end of cell A to the start of cell B (checked on those two places and the points
    between) and lasts at most the path from the start of A to the end of B at the feeds:
    extra >= min_s - that. The least sum over all chains of such moves from the group's first
    point to its last (a DP over cells; moves longer than _CELL_WINDOW cells count as free and
    feasible, which only lowers it)."""
    out = np.zeros(group_first.size)
    S = _CELLS
    for g in range(group_first.size):
        f0, f1 = group_first[g], group_last[g]
        nseg = f1 - f0
        if nseg < 1:
            continue
        nb = nseg * S + 1                       # cell boundaries
        pos = np.empty((nb, 3))
        tb = np.empty(nb)
        t_acc = 0.0
        for k in range(nseg):
            a = xyz[f0 + k]
            b = xyz[f0 + k + 1]
            for j in range(S):
                pos[k * S + j] = a + (j / S) * (b - a)
                tb[k * S + j] = t_acc + (j / S) * t_seg[f0 + k + 1]
            t_acc += t_seg[f0 + k + 1]
        pos[nb - 1] = xyz[f1]
        tb[nb - 1] = t_acc
        ncell = nb - 1
        # state c (0..ncell - 1): a vertex's nearest path point in cell c; state ncell: the
        # group's first point exactly (the start), reached at no cost
        best = np.full(ncell, 1e300)
        pmin = np.full(ncell, 1e300)            # running minimum of best
        final = 1e300
        for A in range(-1, ncell):
            if A >= 0:
                if A > 0 and pmin[A - 1] < pmin[A]:
                    pmin[A] = pmin[A - 1]
                # moves longer than the window: free
                lo_free = A - _CELL_WINDOW
                if lo_free >= 0 and pmin[lo_free] < best[A]:
                    best[A] = pmin[lo_free]
                if A > _CELL_WINDOW and 0.0 < best[A]:
                    best[A] = min(best[A], 0.0)   # a free move from the start
                if best[A] < pmin[A]:
                    pmin[A] = best[A]
                base = best[A]
                start_b = A + 1                     # the held path starts at the end of cell A
                t_from = tb[A]
            else:
                base = 0.0
                start_b = 0
                t_from = 0.0
            if base >= 1e299:
                continue
            # extend the move's end cell B = A .. A + window; the held set: pos[start_b], the
            # original points strictly after it and before pos[B], and pos[B]
            held = np.empty((S * 8 + 8, 3))
            nh = 1
            held[0] = pos[start_b]
            ok_all = True
            for B in range(max(A, 0), min(ncell, max(A, 0) + _CELL_WINDOW)):
                end_b = B                           # the held path ends at the start of cell B
                if end_b > start_b:
                    # a new original point passed (a boundary at a segment's start)?
                    if end_b % S == 0 and end_b - 1 >= start_b and nh < held.shape[0]:
                        pt = pos[end_b]
                        # the point itself is at boundary end_b: add it to the held set after
                        # checking its triangles with two held ones
                        if _wide_with(held, nh, pt, width):
                            ok_all = False
                            break
                        held[nh] = pt
                        nh += 1
                    else:
                        if _wide_with(held, nh, pos[end_b], width):
                            ok_all = False
                            break
                t_move = tb[min(B + 1, nb - 1)] - t_from
                c = base + max(0.0, min_s - t_move)
                if B < ncell and c < best[B]:
                    best[B] = c
            # the group's last point as the move's end (exactly there)
            if ok_all:
                e = pos[nb - 1]
                fine = True
                if nb - 1 - max(A, 0) <= _CELL_WINDOW:
                    fine = not _wide_with(held, nh, e, width)
                if fine:
                    c = base + max(0.0, min_s - (tb[nb - 1] - t_from))
                    if c < final:
                        final = c
        out[g] = final if final < 1e299 else 0.0
    return out


def _moves(traj):
    ext = np.asarray(traj.extrude, bool)
    run = np.asarray(traj.run)
    m = np.flatnonzero(ext[1:]) + 1           # moves arriving at an extruding row
    L = np.linalg.norm(traj.xyz_m[m] - traj.xyz_m[m - 1], axis=1)
    dt = np.diff(traj.t_s)[m - 1] if traj.timed else None
    return m, L, dt, run


def _gcode_feed(base, reduced, m):
    """The G-code feed of the reduced plan's moves, from the unreduced plan's row with the same
    source row (refit targets carry the source row of an original point they replace)."""
    src_b = np.asarray(base.source_row)
    rows_b = np.flatnonzero(src_b >= 0)
    order = np.argsort(src_b[rows_b], kind="stable")
    keys = src_b[rows_b][order]
    src = np.asarray(reduced.source_row)[m]
    pos = np.clip(np.searchsorted(keys, src), 0, keys.size - 1)
    return np.asarray(base.feed_m_s, float)[rows_b[order][pos]]


def time_breakdown(base, reduced, min_s: float) -> dict:
    mb, Lb, dtb, _ = _moves(base)
    fb = np.asarray(base.feed_m_s, float)[mb]
    mr, Lr, dtr, _ = _moves(reduced)
    fr = _gcode_feed(base, reduced, mr)
    model = np.maximum(min_s, Lr / fr)
    slowed = Lr / fr < min_s * (1 - 1e-9)
    near = slowed.copy()
    for k in (1, 2):
        near[k:] |= slowed[:-k]
        near[:-k] |= slowed[k:]
    excess_r = dtr - model
    excess_b = dtb - Lb / fb
    cyc_b = float(base.t_s[-1] - base.t_s[0])
    cyc_r = float(reduced.t_s[-1] - reduced.t_s[0])
    ext_b, ext_r = float(dtb.sum()), float(dtr.sum())
    return {
        "extra_s": cyc_r - cyc_b,
        "minimum_s": float((model - Lr / fr).sum()),
        "slowed_moves": int(slowed.sum()),
        "accel_near_slowed_s": float(excess_r[near].sum()),
        "accel_rest_s": float(excess_r[~near].sum()),
        "accel_base_s": float(excess_b.sum()),
        "path_s": float((Lr / fr).sum() - (Lb / fb).sum()),
        "other_s": (cyc_r - ext_r) - (cyc_b - ext_b),
    }


def rate_groups(base, path_tol_m: float, rate_tol: float, e_resolution_mm: float = 1e-5):
    """The base plan's extruding moves split where no move of any program within the rules
    can pass (`lower_bound`): (m, L, f, e, same, turn, jump, sharp, new), new marking the
    first move of each group."""
    m, L, _, run = _moves(base)
    f = np.asarray(base.feed_m_s, float)[m]
    e = np.asarray(base.e_per_m, float)[m]
    same = np.zeros(m.size, bool)           # move k continues the run of move k - 1
    same[1:] = (m[1:] == m[:-1] + 1) & (run[m[1:]] == run[m[:-1]])
    # rate groups: one move cannot hold two neighbouring segments whose filament per m bands
    # (rate_tol of it plus the E rounding the reducer allows on its length) do not overlap;
    # segments shorter than the path tolerance merge whatever their rate, as in the reducer
    band = rate_tol * np.abs(e) + e_resolution_mm / np.maximum(L, 1e-12)
    jump = np.zeros(m.size, bool)
    jump[1:] = np.abs(e[1:] - e[:-1]) > band[1:] + band[:-1]
    jump[1:] &= (L[1:] >= path_tol_m) & (L[:-1] >= path_tol_m)
    # turns at the start vertex of each move
    d = base.xyz_m[m] - base.xyz_m[m - 1]
    turn = np.zeros(m.size)
    cosang = np.einsum("ij,ij->i", d[1:], d[:-1]) / np.maximum(L[1:] * L[:-1], 1e-30)
    turn[1:] = np.where(same[1:], np.arccos(np.clip(cosang, -1, 1)), 0.0)
    # a sharp corner whose two segments are longer than the tolerance over its sine is a
    # target of any path within the tolerance (infill U-turn connectors stand between two)
    sharp = np.zeros(m.size, bool)
    sharp[1:] = (turn[1:] >= np.radians(45)) & (
        np.minimum(L[1:], L[:-1]) * np.sin(np.minimum(turn[1:], np.pi / 2)) > path_tol_m)
    return m, L, f, e, same, turn, jump, sharp, ~same | jump | sharp


def lower_bound(base, min_s: float, path_tol_m: float, rate_tol: float,
                e_resolution_mm: float = 1e-5, with_ends: bool = False) -> dict:
    m, L, f, e, same, turn, jump, sharp, new = rate_groups(base, path_tol_m, rate_tol,
                                                           e_resolution_mm)
    # curvature: turn / mean adjacent length, on gentle turns of segments shorter than a
    # shortest move at the feed (a long straight line has no curve)
    mean_len = np.zeros(m.size)
    mean_len[1:] = 0.5 * (L[1:] + L[:-1])
    curve = (turn > 0) & (turn < np.radians(45)) & (mean_len < f * min_s)
    kappa_v = np.where(curve, turn / np.maximum(mean_len, 1e-12), 0.0)
    kappa = kappa_v.copy()                   # a segment: the mean of its two end vertices
    kappa[:-1] = 0.5 * (kappa_v[:-1] + np.where(same[1:], kappa_v[1:], 0.0))
    chord = np.where(kappa > 0, 4.0 * np.sqrt(path_tol_m / np.maximum(kappa, 1e-12)), np.inf)
    per_seg = L * np.maximum(1.0 / f, min_s / chord)
    group = np.cumsum(new) - 1
    at_feed = float((L / f).sum())
    t_group = np.bincount(group, weights=L / f)
    groups_only = float(np.maximum(t_group, min_s).sum())
    with_curves = float(np.maximum(np.bincount(group, weights=per_seg), min_s).sum())
    # the wander: each group's points are its first move's start and every move's end
    first_move = np.flatnonzero(new)
    xyz = np.asarray(base.xyz_m, float)
    rows = np.empty(m.size + first_move.size, np.int64)
    t_pts = np.zeros(rows.size)                 # time at the feed from the point before
    gfirst = first_move + np.arange(first_move.size)
    rows[gfirst] = m[first_move] - 1
    rest = np.ones(rows.size, bool)
    rest[gfirst] = False
    rows[rest] = m
    t_pts[rest] = L / f
    glast = np.append(gfirst[1:] - 1, rows.size - 1)
    wander = _wander_extra(np.ascontiguousarray(xyz[rows]), t_pts, gfirst, glast,
                           2.0 * path_tol_m, min_s)
    ends = _ends_extra(np.ascontiguousarray(xyz[rows]), t_pts, gfirst, glast,
                       2.0 * path_tol_m, min_s) if with_ends else np.zeros(1)
    return {"at_feed_s": at_feed, "extra_groups_s": groups_only - at_feed,
            "extra_bound_s": with_curves - at_feed, "extra_wander_s": float(wander.sum()),
            "extra_ends_s": float(ends.sum()),
            "groups": int(group[-1] + 1) if group.size else 0,
            "rate_jumps": int(jump.sum()), "sharp_corners": int(sharp.sum())}


def main() -> None:
    """The least extra time (lower_bound) of G-code files, planned without reduction:
    python experiments/move_time.py FILE.gcode [--machine NAME] ..."""
    import argparse
    from dataclasses import replace
    from planner.collision import CollisionOptions
    from planner.pipeline import PlanOptions, plan_gcode
    from planner.reduce import ReduceOptions

    ap = argparse.ArgumentParser(description=main.__doc__.splitlines()[0])
    ap.add_argument("gcode", nargs="+")
    ap.add_argument("--machine", default=None)
    a = ap.parse_args()
    ro = ReduceOptions()
    # the extruding rows (positions, feeds, filament) do not depend on the collision check
    opts = PlanOptions(reduce=replace(ro, enabled=False), machine=a.machine,
                       collision=CollisionOptions(enabled=False))
    for f in a.gcode:
        res = plan_gcode(f, opts)
        lb = lower_bound(res.trajectory, ro.min_move_ms * 1e-3, ro.path_tol_mm * 1e-3,
                         ro.rate_tol, with_ends=True)
        cyc = res.timing.cycle_s if res.timing is not None else float("nan")
        print(f"{f}: cycle {cyc:.1f} s; at the feeds {lb['at_feed_s']:.1f} s; least extra "
              f"{lb['extra_groups_s']:.1f} s ({100 * lb['extra_groups_s'] / cyc:.2f} % of the "
              f"cycle) from {lb['rate_jumps']:,} rate jumps and {lb['sharp_corners']:,} sharp "
              f"corners, {lb['extra_bound_s']:.1f} s ({100 * lb['extra_bound_s'] / cyc:.2f} %) "
              f"with curves (estimate), {lb['extra_wander_s']:.1f} s "
              f"({100 * lb['extra_wander_s'] / cyc:.2f} %) with the points' wander, "
              f"{lb['extra_ends_s']:.1f} s ({100 * lb['extra_ends_s'] / cyc:.2f} %) with the "
              f"vertices within the tolerance of the path")


if __name__ == "__main__":
    main()
