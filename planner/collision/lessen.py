"""What no avoidance clears, made as little close as the fallbacks allow, row by row: the
avoidance's last step (stage.py).

A stretch the earlier steps leave under the limit keeps the pose they left, unless leaning it
upright (a 3-axis file's own nozzle) or toward its ideal axis (a 5-axis file's own direction) at
one of a few spins lessens the contact. Faded in and out as one change over 8 mm, such a lean
is refused wherever one row of its fade comes closer to something else; here every row picks its
own pose from a set (its own; leaned 1/4 .. 4/4 of the way upright or to the ideal axis and spun
as much of up to 90 deg; or only spun), and dynamic programming picks the sequence with the
fewest rows in contact, then the least shortfall under the limit, then the least turning. No row
is ever made worse than it was (or brought under the limit from above it), every changed pose is
on the run's IK branch within the joint margins and the tilt cone, no step between neighbours
turns more than `turn_free_deg + turn_deg_per_mm` x its path length or moves any joint more than
`joint_step_deg`, and a window's ends keep their pose unless a run ends there.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .poses import spun, toward
from .reorient import _turn_deg, least_cost_path, measure_states


@dataclass(frozen=True)
class LessenOptions:
    fractions: tuple = (0.25, 0.5, 0.75, 1.0)       # of the way upright
    ideal_fractions: tuple = (0.5, 1.0)             # of the way to the ideal axis
    spins_deg: tuple = (0, 30, -30, 60, -60, 90, -90)
    probe_spins_deg: tuple = (0, 45, 90)            # full lean: does a row gain at all?
    gain_mm: float = 0.1                            # a row gains when it comes this much less close
    reach_mm: float = 8.0                           # rows this far (path) from one that gains
    turn_deg_per_mm: float = 15.0
    turn_free_deg: float = 10.0         # contact is worse than an abrupt turn: twice reorient.py's
    joint_step_deg: float = 30.0
    contact_weight: float = 1e4                     # per row in contact (clearance < 0)
    short_weight_per_mm: float = 100.0              # per mm under the limit
    turn_weight_per_deg2: float = 0.01              # turning between neighbours


def _states(R0: np.ndarray, ideal: np.ndarray, o: LessenOptions, probe: bool):
    """(K, M, 3, 3) poses per row, state 0 R0 itself (not in the probe), and (K, M) the states
    that repeat others (a lean toward an axis the row is within 2 deg of: its spins alone)."""
    K = len(R0)
    up = np.broadcast_to([0.0, 0.0, -1.0], (K, 3))
    out = [] if probe else [R0]
    same = [] if probe else [np.zeros(K, bool)]
    spins = o.probe_spins_deg if probe else o.spins_deg
    for target, fracs in ((up, (1.0,) if probe else o.fractions),
                          (ideal, (1.0,) if probe else o.ideal_fractions)):
        near = np.einsum("ij,ij->i", R0[:, :, 2], target) > np.cos(np.radians(2.0))
        for f in fracs:     # the spin goes the same part of the way (a smoother fade)
            Rf = toward(R0, target, np.full(K, f))
            out += [spun(Rf, np.full(K, np.radians(f * a))) for a in spins]
            same += [near] * len(spins)
    if not probe:       # spins alone
        out += [spun(R0, np.full(K, np.radians(a))) for a in o.spins_deg if a != 0]
        same += [np.zeros(K, bool)] * (len(o.spins_deg) - 1)
    return np.stack(out, axis=1), np.stack(same, axis=1)


def _windows(gain_rows: np.ndarray, group: np.ndarray, s_mm: np.ndarray, reach_mm: float):
    """Runs of consecutive rows of one group within reach_mm of path of a row that gains, or
    next to it."""
    n = len(group)
    idx = np.arange(n)
    mark = np.zeros(n, bool)
    mark[gain_rows] = True
    prev = np.maximum.accumulate(np.where(mark, idx, -1))
    nxt = np.minimum.accumulate(np.where(mark, idx, n)[::-1])[::-1]
    pi, ni = np.maximum(prev, 0), np.minimum(nxt, n - 1)
    near = ((prev >= 0) & (group[pi] == group) & (s_mm - s_mm[pi] <= reach_mm)) | \
           ((nxt < n) & (group[ni] == group) & (s_mm[ni] - s_mm <= reach_mm))
    # and a row's neighbours however far (a long straight the reduction kept as one move)
    same = group[1:] == group[:-1]
    near[:-1] |= mark[1:] & same
    near[1:] |= mark[:-1] & same
    rows = np.flatnonzero(near)
    if not rows.size:
        return []
    cut = np.flatnonzero((np.diff(rows) > 1) | (np.diff(group[rows]) != 0)) + 1
    return np.split(rows, cut)


def lessen(bad: np.ndarray, traj, group: np.ndarray, s_mm: np.ndarray, R: np.ndarray,
           q: np.ndarray, d: np.ndarray, ideal: np.ndarray, limit_m: float, max_tilt_deg: float,
           ik, joint_ok, cell, measure, budget: float, o: LessenOptions = LessenOptions()):
    """Rows `bad` are under the limit after the other steps. Returns (rows, R, quat, q, d) of the
    rows whose pose changes, and the poses measured (at most about `budget`)."""
    empty = (np.zeros(0, np.int64), np.zeros((0, 3, 3)), np.zeros((0, 4)),
             np.zeros((0, q.shape[1])), np.zeros(0))
    bad = np.asarray(bad, np.int64)
    if not bad.size or budget <= 0:
        return empty, 0
    # a quick look: which rows would come less close leaned the whole way
    bad = bad[:max(int(budget // (2 * len(o.probe_spins_deg))), 0)]
    probe, skip = _states(R[bad], ideal[bad], o, probe=True)
    (_, _, cp), tried = measure_states(bad, probe, skip, np.zeros(len(bad), bool), traj, q, ik,
                                 joint_ok, cell, max_tilt_deg, measure)
    best = cp.max(axis=1)
    gain = best >= np.minimum(d[bad] + o.gain_mm * 1e-3, limit_m) - 1e-12
    # windows where a row leaves contact first, then the others, as far as the budget goes
    first = _windows(bad[gain & (d[bad] < 0) & (best >= 0)], group, s_mm, o.reach_mm)
    mark = np.zeros(len(group), bool)
    for w in first:
        mark[w] = True
    wins = first + [w for w in _windows(bad[gain], group, s_mm, o.reach_mm) if not mark[w].any()]
    n_states = _states(R[:1], ideal[:1], o, probe=False)[0].shape[1]
    keep, used = [], tried
    for w in wins:
        if used + len(w) * (n_states - 1) <= budget:
            keep.append(w)
            used += len(w) * (n_states - 1)
    if not keep:
        return empty, tried
    keep.sort(key=lambda w: int(w[0]))
    rows = np.concatenate(keep)
    Rc, skip = _states(R[rows], ideal[rows], o, probe=False)
    (quat, qn, c), n = measure_states(rows, Rc, skip, np.ones(len(rows), bool), traj, q, ik, joint_ok,
                                cell, max_tilt_deg, measure)
    tried += n
    c[:, 0] = d[rows]
    allowed = c >= np.minimum(limit_m, d[rows])[:, None] - 1e-12
    allowed[:, 0] = True
    short_mm = np.maximum(limit_m - c, 0.0) * 1e3
    node = np.where(allowed, o.contact_weight * (c < 0) + o.short_weight_per_mm * short_mm,
                    np.inf)
    pick = np.zeros(len(rows), np.int64)
    at = 0
    n_rows = len(group)
    for w in keep:
        K = len(w)
        sl = slice(at, at + K)
        nd = node[sl].copy()
        # a window's ends keep their pose unless a run ends there
        if w[0] > 0 and group[w[0] - 1] == group[w[0]]:
            nd[0, 1:] = np.inf
        if w[-1] < n_rows - 1 and group[w[-1] + 1] == group[w[-1]]:
            nd[-1, 1:] = np.inf
        pick[sl] = _sequence(Rc[sl], qn[sl], nd, s_mm[w], o)
        at += K
    ch = np.flatnonzero(pick > 0)
    k = pick[ch]
    return (rows[ch], Rc[ch, k], quat[ch, k], qn[ch, k], c[ch, k]), tried


def _sequence(Rc, qn, node, s_mm, o: LessenOptions) -> np.ndarray:
    """Dynamic programming over one window: the state per row of least total cost (node costs
    plus turning), every step within the turn and joint bounds; own-to-own always allowed (the
    plan as it was)."""
    def step(k):
        turn = _turn_deg(Rc[k - 1], Rc[k])
        reach = o.turn_free_deg + o.turn_deg_per_mm * max(s_mm[k] - s_mm[k - 1], 0.0)
        jump = np.degrees(np.nan_to_num(np.abs(qn[k - 1][:, None, :] - qn[k][None, :, :]),
                                        nan=1e9)).max(axis=2)
        out = np.where((turn <= reach) & (jump <= o.joint_step_deg),
                       o.turn_weight_per_deg2 * turn * turn, np.inf)
        out[0, 0] = 0.0
        return out
    return least_cost_path(node, step)
