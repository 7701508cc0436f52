"""Search stage: the runs that the fast path and the repair leave infeasible are planned again by
further strategies, each on the runs still failing, until every run is feasible or none helps.

1. the next best IK branches of the run (the fast path takes the one feasible at most stations);
2. the axis stage inside stricter cones: a plan inside a smaller cone is a plan inside the
   user's, so a looser --max-tilt never loses a plan that a stricter one finds;
3. branch and spin chosen with larger margins (the same argument for --joint-margin and
   --wrist-margin);
4. the clip and seed baselines (the default method is never less feasible than they are);
every one followed by the repair. A run that none of them plans in one piece, but whose points
are each reachable alone, is split at its best point into two runs with a reconfiguration
between them (a stop inside the bead, listed in the report), and each part is searched again.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..trajectory import REACH_POSITION
from .classify import classify
from .plan import RunPlan, Strategy, attempt
from .runs import group_bounds, rows_of_groups


@dataclass
class Found:
    rescued: dict = field(default_factory=dict)   # strategy name -> runs it made feasible
    splits: dict = field(default_factory=dict)    # point index -> (R, q, branch) of the next
                                                  # part's start (the repeated point)


def stricter_cones(max_tilt_deg: float) -> list[float]:
    caps = {round(f * max_tilt_deg, 6) for f in (0.75, 0.5, 0.25)}
    caps |= {float(c) for c in (30, 20, 15, 10, 5, 0)}
    return sorted((c for c in caps if c < max_tilt_deg - 1e-9), reverse=True)


def _ladder(opts) -> list[Strategy]:
    out = [Strategy("next branch"), Strategy("next branch")]    # exclude filled per call
    out += [Strategy(f"cone {c:g} deg", axis_tilt_deg=c) for c in stricter_cones(opts.max_tilt_deg)]
    out += [Strategy(f"margins +{m:g} deg", margin_boost_deg=m) for m in (5.0, 15.0)]
    out += [Strategy("clip", method="clip"), Strategy("seed", method="seed")]
    return out


def _short_ladder(opts) -> list[Strategy]:
    cones = stricter_cones(opts.max_tilt_deg)
    out = [Strategy("fast path"), Strategy("next branch"), Strategy("next branch")]
    out += [Strategy(f"cone {c:g} deg", axis_tilt_deg=c) for c in cones[:: max(1, len(cones) // 3)]]
    return out + [Strategy("clip", method="clip")]


def _run_ok(slack: np.ndarray, group: np.ndarray) -> np.ndarray:
    """Per point: its whole run is inside every limit."""
    starts, lengths = group_bounds(group)
    ok = np.minimum.reduceat(np.where(slack >= 0, 1, 0), starts) > 0
    return np.repeat(ok, lengths)


def _exclude(branches_tried: list[np.ndarray]) -> np.ndarray:
    ex = np.zeros((len(branches_tried[0]), 8), bool)
    for b in branches_tried:
        ex[np.arange(len(b)), b] = True
    return ex


def search(cell, opts, lim, xyz_mm: np.ndarray, n: np.ndarray, dstar: np.ndarray,
           group: np.ndarray, plan: RunPlan) -> Found:
    """Improve `plan` in place on its failing runs; the splits are returned."""
    found = Found()
    fail = np.unique(group[~_run_ok(plan.slack, group)])
    if fail.size == 0:
        return found
    first = group_bounds(group)[0]
    tried = {int(g): [int(plan.branch[s])] for g, s in zip(group[first], first)}
    # a run with a point that no tool axis, spin or branch reaches alone within the limits (by
    # a sweep) is tried without the repair: the strategies' own poses may still find that point,
    # but solving NLPs around it would only burn time
    bad = np.flatnonzero(plan.slack < 0)
    code, alone = classify(cell, lim, xyz_mm[bad] * 1e-3, plan.q[bad], plan.R[bad][:, :, 2],
                           dstar[bad], plan.branch[bad], opts.max_tilt_deg)
    hopeless = set(np.unique(group[bad[~alone]]).tolist())
    # a point that no tool axis reaches at all (not even outside the cone) cannot be planned by
    # any strategy: its runs are not searched (a part placed out of reach fails fast)
    dead = set(np.unique(group[bad[code == REACH_POSITION]]).tolist())
    fail = np.array([g for g in fail if g not in dead], np.int64)
    for strat in _ladder(opts):
        if fail.size == 0:
            break
        for part in (np.array([g for g in fail if g not in hopeless], np.int64),
                     np.array([g for g in fail if g in hopeless], np.int64)):
            if part.size:
                _try(cell, opts, lim, xyz_mm, n, group, plan, found, tried, strat, part,
                     repair=part[0] not in hopeless)
        fail = np.unique(group[~_run_ok(plan.slack, group)])
    fail = np.array([g for g in fail if g not in hopeless], np.int64)
    if fail.size and opts.max_splits > 0:
        _split_all(cell, opts, lim, xyz_mm, n, dstar, group, plan, fail, found)
    return found


def _try(cell, opts, lim, xyz_mm, n, group, plan, found, tried, strat, fail, repair) -> None:
    """One strategy on the failing runs `fail`; the runs it makes feasible go into `plan`."""
    idx = rows_of_groups(group, fail)
    sub = group[idx]
    if strat.name == "next branch":
        runs = sub[group_bounds(sub)[0]]
        ex = np.zeros((runs.size, 8), bool)
        for r, g in enumerate(runs):
            ex[r, tried[int(g)]] = True
        if ex.all(axis=1).any():
            keep = ~ex.all(axis=1)
            fail = runs[keep]
            if fail.size == 0:
                return
            idx = rows_of_groups(group, fail)
            sub = group[idx]
            ex = ex[keep]
        strat = Strategy(strat.name, exclude=ex)
    # the strategy's own poses first; the repair (one try per window: the fast path's repair
    # already grew its budgets on these runs) only on the runs where they start with fewer
    # infeasible points than the best plan so far: a run whose failure every strategy shares
    # (a joint that cannot sweep its range, which only a split cures) costs no NLPs here
    plain = Strategy(strat.name, strat.method, strat.axis_tilt_deg, strat.margin_boost_deg,
                     strat.exclude, repair=False)
    out = attempt(cell, opts, lim, xyz_mm[idx], n[idx], sub, plain)
    if repair:
        st, ln = group_bounds(sub)
        bad_new = np.add.reduceat((out.slack < 0).astype(np.int64), st)
        bad_old = np.add.reduceat((plan.slack[idx] < 0).astype(np.int64), st)
        better = np.repeat((bad_new > 0) & (bad_new < bad_old), ln)
        if better.any():
            rows = np.flatnonzero(better)
            ex = None if strat.exclude is None else strat.exclude[
                np.flatnonzero((bad_new > 0) & (bad_new < bad_old))]
            fixed = attempt(cell, opts, lim, xyz_mm[idx[rows]], n[idx[rows]], sub[rows],
                            Strategy(strat.name, strat.method, strat.axis_tilt_deg,
                                     strat.margin_boost_deg, ex, repair=True, repair_grow=0))
            plan.counts.add(fixed.counts)
            out.put(rows, fixed)
    if strat.exclude is not None:
        st = group_bounds(sub)[0]
        for g, b in zip(sub[st], out.branch[st]):
            tried[int(g)].append(int(b))
    ok = _run_ok(out.slack, sub)
    if ok.any():
        plan.put(idx[ok], out.take(np.flatnonzero(ok)))
        got = int(np.unique(sub[ok]).size)
        found.rescued[strat.name] = found.rescued.get(strat.name, 0) + got


def _split_all(cell, opts, lim, xyz_mm, n, dstar, group, plan, fail, found) -> None:
    starts, lengths = group_bounds(group)
    where = {int(g): (int(s), int(s + ln)) for g, s, ln in zip(group[starts], starts, lengths)}
    for g in fail:
        a, b = where[int(g)]
        bad = a + np.flatnonzero(plan.slack[a:b] < 0)
        _, alone = classify(cell, lim, xyz_mm[bad] * 1e-3, plan.q[bad], plan.R[bad][:, :, 2],
                            dstar[bad], plan.branch[bad], opts.max_tilt_deg)
        if not alone.all():
            continue                    # some point is unreachable however the run is cut
        saved = plan.take(np.arange(a, b))
        saved_splits = dict(found.splits)
        if _split_run(cell, opts, lim, xyz_mm, n, plan, found, a, b, False, 0):
            found.rescued["split"] = found.rescued.get("split", 0) + 1
        else:
            plan.put(np.arange(a, b), saved)
            found.splits = saved_splits


def _write(plan: RunPlan, found: Found, a: int, b: int, out: RunPlan, first_dup: bool) -> None:
    if first_dup:
        found.splits[a] = (out.R[0].copy(), out.q[0].copy(), int(out.branch[0]))
        plan.put(np.arange(a + 1, b), out.take(np.arange(1, b - a)))
    else:
        plan.put(np.arange(a, b), out)


_MIN_PIECE = 10       # shortest feasible prefix / suffix a split keeps as a run of its own


def _prefix(ok: np.ndarray) -> int:
    return int(np.argmin(np.concatenate((ok, [False]))))


def _split_run(cell, opts, lim, xyz_mm, n, plan, found, a, b, first_dup, depth) -> bool:
    """Plan points a..b-1 as one run, or split it and plan the parts (True when feasible)."""
    m = b - a
    cands = []
    best_bad = m + 1
    for strat in _short_ladder(opts):
        if strat.name == "next branch":
            tried = [int(c.branch[0]) for c in cands]
            if len(set(tried)) >= 8:
                continue
            ex = np.zeros((1, 8), bool)
            ex[0, tried] = True
            strat = Strategy(strat.name, exclude=ex)
        plain = Strategy(strat.name, strat.method, strat.axis_tilt_deg, strat.margin_boost_deg,
                         strat.exclude, repair=False)
        one = np.zeros(m, np.int64)
        out = attempt(cell, opts, lim, xyz_mm[a:b], n[a:b], one, plain)
        nbad = int((out.slack < 0).sum())
        if 0 < nbad < best_bad:       # as in the ladder: repair what starts better
            out = attempt(cell, opts, lim, xyz_mm[a:b], n[a:b], one,
                          Strategy(strat.name, strat.method, strat.axis_tilt_deg,
                                   strat.margin_boost_deg, strat.exclude, repair_grow=0))
            plan.counts.add(out.counts)
        best_bad = min(best_bad, int((out.slack < 0).sum()))
        ok = out.slack >= 0
        if ok.all():
            _write(plan, found, a, b, out, first_dup)
            return True
        cands.append(out)
    if depth >= opts.max_splits or m < 3:
        return False
    pre = [_prefix(c.slack >= 0) for c in cands]
    suf = [_prefix((c.slack >= 0)[::-1]) for c in cands]
    X, Y = int(np.argmax(pre)), int(np.argmax(suf))
    # a piece shorter than _MIN_PIECE points is no progress worth a stop in the bead (and would
    # let the recursion creep along the run a point per level, each level a ladder of NLPs)
    if pre[X] >= _MIN_PIECE and pre[X] >= suf[Y]:
        c, P = cands[X], pre[X]
        lo = max(1, P - 50)
        k = lo + int(np.argmax(c.slack[lo:P]))       # the roomiest point near the prefix end
        k = min(k, m - 2)
        _write(plan, found, a, a + k + 1, c.take(np.arange(k + 1)), first_dup)
        return _split_run(cell, opts, lim, xyz_mm, n, plan, found, a + k, b, True, depth + 1)
    if suf[Y] >= _MIN_PIECE:
        c, S = cands[Y], suf[Y]
        lo, hi = max(1, m - S), min(m - 2, m - S + 50)
        if hi < lo:
            return False
        k = lo + int(np.argmax(c.slack[lo:hi + 1]))
        _write(plan, found, a + k, b, c.take(np.arange(k, m)), True)
        return _split_run(cell, opts, lim, xyz_mm, n, plan, found, a, a + k + 1, first_dup,
                          depth + 1)
    return False
