"""Where the reduced plan's extra cycle time goes, and the least extra time the move rules allow.

- `time_breakdown(base, reduced, min_s)`: extruding time of the reduced plan against the
  unreduced one, split into the minimum itself (each slowed move's min_s against its length at
  the G-code's feed), the acceleration / joint-limit time above the feed (slowed moves and their
  two neighbours on either side apart from the rest), the change of path length (chords are
  shorter than the polyline they replace) and everything else (travel, standstill).
- `lower_bound(base, min_s, path_tol_m, rate_tol)`: an estimate of the least extra extruding
  time over the G-code's feeds that any program with moves of at least min_s needs, from two
  facts: a move cannot span two neighbouring segments whose filament per mm differ by more
  than 2 x rate_tol (the rate rule), so each such group of segments takes at least min_s; and
  on a curve of radius r no polyline within path_tol of it has chords longer than
  4 sqrt(r path_tol) (vertices outside, chords' middles inside the band), so a curve segment
  takes at least min_s per such chord. Curvature at a vertex = turn / mean adjacent length,
  counted on turns under 45 deg (a corner is a vertex of the polyline and costs nothing) and
  segments shorter than a shortest move at the feed (a long straight line has no curve).
  Acceleration is not counted: the plan's own dips come on top in both plans.
"""
from __future__ import annotations

import numpy as np


def _moves(traj):
    ext = np.asarray(traj.extrude, bool)
    run = np.asarray(traj.run)
    m = np.flatnonzero(ext[1:]) + 1           # moves arriving at an extruding row
    L = np.linalg.norm(traj.xyz_m[m] - traj.xyz_m[m - 1], axis=1)
    dt = np.diff(traj.t_s)[m - 1]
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


def lower_bound(base, min_s: float, path_tol_m: float, rate_tol: float) -> dict:
    m, L, _, run = _moves(base)
    f = np.asarray(base.feed_m_s, float)[m]
    e = np.asarray(base.e_per_m, float)[m]
    same = np.zeros(m.size, bool)           # move k continues the run of move k - 1
    same[1:] = (m[1:] == m[:-1] + 1) & (run[m[1:]] == run[m[:-1]])
    # rate groups: a new group where the filament per mm jumps by more than 2 x rate_tol
    # (segments shorter than the path tolerance merge whatever their rate, as in the reducer)
    rel = np.zeros(m.size)
    rel[1:] = np.abs(e[1:] - e[:-1]) / np.maximum(np.minimum(np.abs(e[1:]), np.abs(e[:-1])), 1e-12)
    jump = rel > 2 * rate_tol
    jump[1:] &= (L[1:] >= path_tol_m) & (L[:-1] >= path_tol_m)
    new = ~same | jump
    # curvature at the start vertex of each move (turn / mean adjacent length), corners and
    # long lines excluded
    d = np.zeros((m.size, 3))
    d[:] = base.xyz_m[m] - base.xyz_m[m - 1]
    turn = np.zeros(m.size)
    cosang = np.einsum("ij,ij->i", d[1:], d[:-1]) / np.maximum(L[1:] * L[:-1], 1e-30)
    turn[1:] = np.where(same[1:], np.arccos(np.clip(cosang, -1, 1)), 0.0)
    mean_len = np.zeros(m.size)
    mean_len[1:] = 0.5 * (L[1:] + L[:-1])
    curve = (turn > 0) & (turn < np.radians(45)) & (mean_len < f * min_s)
    kappa_v = np.where(curve, turn / np.maximum(mean_len, 1e-12), 0.0)
    kappa = kappa_v.copy()                   # a segment: the mean of its two end vertices
    kappa[:-1] = 0.5 * (kappa_v[:-1] + np.where(same[1:], kappa_v[1:], 0.0))
    chord = np.where(kappa > 0, 4.0 * np.sqrt(path_tol_m / np.maximum(kappa, 1e-12)), np.inf)
    per_seg = L * np.maximum(1.0 / f, min_s / chord)
    group = np.cumsum(new) - 1
    g_time = np.bincount(group, weights=per_seg)
    g_time = np.maximum(g_time, min_s)
    at_feed = float((L / f).sum())
    rate_only = np.maximum(np.bincount(group, weights=L / f), min_s).sum()
    return {"at_feed_s": at_feed, "bound_s": float(g_time.sum()),
            "extra_bound_s": float(g_time.sum()) - at_feed,
            "extra_rate_only_s": float(rate_only) - at_feed,
            "groups": int(group[-1] + 1) if group.size else 0}
