"""Spin and branch stage: closed-form IK over a sweep of spins, one branch per run, spin by Viterbi.

Work is done on *stations*: points of each run spaced by arc length (plus its first and last
point), because the spin needs to change slowly along the path anyway. At every station, every
candidate spin and every OPW branch gets a score: the smallest remaining joint margin (deg) after
the required margins (joint limits, |q5|). Per run the branch that is feasible at the most stations
(then the largest worst-station margin) is taken; the spin path over the stations is a Viterbi
shortest path whose node cost penalises margins under a comfort level and whose edge cost is the
spin rate per mm. The DP advances all runs in lock step (runs sorted by length), so the Python loop
runs over station index within a run, with numpy over runs x candidates.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .axis import axis_turn_deg, smooth_along_runs, tool_rotation
from .runs import group_bounds, interp_by_group

BIG = 1e6


@dataclass(frozen=True)
class Limits:
    lower: np.ndarray      # (6,) rad, already shrunk by the joint margin
    upper: np.ndarray      # (6,) rad
    wrist_rad: float       # |q5| must stay >= this

    @classmethod
    def of(cls, robot, joint_margin_deg: float, wrist_margin_deg: float) -> "Limits":
        m = np.radians(joint_margin_deg)
        return cls(np.asarray(robot.lower_rad, float) + m, np.asarray(robot.upper_rad, float) - m,
                   float(np.radians(wrist_margin_deg)))


def joint_slack(q: np.ndarray, lim: Limits) -> np.ndarray:
    """Per-joint slack (rad) inside the margin-shrunk limits of the best 2*pi equivalent.

    min(q' - lower, upper - q') is a tent in q' peaking at the middle of the range, so the best
    equivalent is the one nearest the middle: one rounding instead of a search over k."""
    mid = 0.5 * (lim.lower + lim.upper)
    qk = q + 2 * np.pi * np.rint((mid - q) / (2 * np.pi))
    return np.minimum(qk - lim.lower, lim.upper - qk)


def score_deg(q: np.ndarray, lim: Limits) -> np.ndarray:
    """Smallest slack (deg) over joints and the wrist; -inf where IK has no solution.

    Same as joint_slack(...).min(-1) with the wrist term, but joint by joint into one buffer
    (this runs on every candidate of the sweep, so memory traffic matters); only joints whose
    range leaves [-pi, pi] look at 2*pi equivalents (IK returns wrapped angles)."""
    s = np.abs(q[..., 4]) - lim.wrist_rad
    mid = 0.5 * (lim.lower + lim.upper)
    for j in range(6):
        qj = q[..., j]
        if lim.lower[j] < -np.pi or lim.upper[j] > np.pi:
            qj = qj + 2 * np.pi * np.rint((mid[j] - qj) / (2 * np.pi))
        np.minimum(s, qj - lim.lower[j], out=s)
        np.minimum(s, lim.upper[j] - qj, out=s)
    s = np.degrees(s, out=s)
    s[np.isnan(s)] = -np.inf
    return s


def flange_targets(cell, xyz_m: np.ndarray, R_wobj: np.ndarray) -> np.ndarray:
    """tool0 poses in the base frame for TCP poses (position, rotation) in the wobj frame."""
    shape = R_wobj.shape[:-2]
    T = np.zeros(shape + (4, 4))
    T[..., :3, :3] = R_wobj
    T[..., :3, 3] = xyz_m
    T[..., 3, 3] = 1.0
    tcp_inv = np.linalg.inv(np.asarray(cell.tool.tcp, float))
    return np.asarray(cell.wobj, float) @ T @ tcp_inv


def sweep_scores(kin, cell, xyz_m: np.ndarray, axis: np.ndarray, spins: np.ndarray, lim: Limits,
                 chunk: int = 16384, wrist_deg: np.ndarray | None = None) -> np.ndarray:
    """Score (S, K, 8) float32 for S stations, K candidate spins, all IK branches; with
    `wrist_deg` (S, K, 8) float32 given, |q5| (deg) of every candidate goes there too."""
    S, K = len(xyz_m), len(spins)
    out = np.empty((S, K, 8), np.float32)
    per = max(1, chunk // max(K, 1))
    for a in range(0, S, per):
        b = min(S, a + per)
        R = tool_rotation(axis[a:b], np.broadcast_to(spins, (b - a, K)))
        T = flange_targets(cell, np.broadcast_to(xyz_m[a:b, None, :], (b - a, K, 3)), R)
        q = kin.ik(cell.robot, T.reshape(-1, 4, 4)).reshape(b - a, K, -1, 6)
        if wrist_deg is not None:
            wrist_deg[a:b] = np.degrees(np.abs(q[..., 4]))
        out[a:b] = score_deg(q, lim)
    return out


def pick_stations(s_mm: np.ndarray, group: np.ndarray, station_mm: float,
                  max_per_run: int) -> np.ndarray:
    """Indices of stations: every station_mm of arc length per run, first and last points too."""
    n = len(s_mm)
    starts, lengths = group_bounds(group)
    run_len = s_mm[starts + lengths - 1]
    spacing = np.maximum(station_mm, run_len / max(max_per_run - 2, 1))
    sp = np.repeat(spacing, lengths)
    bucket = np.floor(s_mm / sp)
    keep = np.zeros(n, bool)
    keep[starts] = True
    keep[starts + lengths - 1] = True
    keep[1:] |= bucket[1:] != bucket[:-1]
    return np.flatnonzero(keep)


def choose_branches(best: np.ndarray, sgroup: np.ndarray,
                    exclude: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per station-run (contiguous in sgroup): the branch feasible at most stations, then the one
    with the largest worst-station margin; among branches feasible everywhere, the branch that is
    feasible everywhere in most runs is preferred (fewer reconfigurations between runs).

    best: (S, B) best score over spins; exclude (R, B) bool: branches a run must not take.
    Returns (branch per run, feasible-everywhere per run)."""
    starts, lengths = group_bounds(sgroup)
    if exclude is not None:
        best = np.where(np.repeat(exclude, lengths, axis=0), -np.inf, best)
    ok = best >= 0
    count = np.add.reduceat(ok.astype(np.int64), starts, axis=0)          # (R, B)
    worst = np.minimum.reduceat(np.where(np.isfinite(best), best, -BIG), starts, axis=0)
    full = count == lengths[:, None]
    pref = np.argmax(full.sum(axis=0) * BIG + np.clip(worst, -BIG, BIG).mean(axis=0)) \
        if len(starts) else 0
    key = count * 1e4 + np.clip(worst, -1e3 + 1, 1e3 - 1)
    br = np.argmax(key, axis=1)
    good = np.take_along_axis(full, br[:, None], axis=1)[:, 0]
    use_pref = full[:, pref] & (worst[:, pref] >= np.take_along_axis(worst, br[:, None], 1)[:, 0]
                                - 10.0)
    br = np.where(use_pref, pref, br)
    return br.astype(np.int64), good


def viterbi_spin(cost: np.ndarray, ds_mm: np.ndarray, sgroup: np.ndarray, spins: np.ndarray,
                 spin_weight: float, min_step_mm: float = 0.5) -> np.ndarray:
    """Candidate index per station minimising node cost + spin_weight * dspin^2 / ds per run.

    cost (S, K); ds_mm (S,) arc length from the previous station of the same run."""
    S, K = cost.shape
    d = np.angle(np.exp(1j * (spins[None, :] - spins[:, None])))          # (K_prev, K) wrapped
    trans = spin_weight * d ** 2
    starts, lengths = group_bounds(sgroup)
    order = np.argsort(-lengths, kind="stable")
    st, ln = starts[order], lengths[order]
    bp = np.zeros((S, K), np.int16)
    acc = cost[st].astype(np.float64)
    R = len(st)
    for t in range(1, int(ln.max()) if R else 0):
        na = int(np.searchsorted(-ln, -t, side="left"))   # runs with length > t (a prefix)
        idx = st[:na] + t
        step = np.maximum(ds_mm[idx], min_step_mm)
        tot = acc[:na, :, None] + trans[None, :, :] / step[:, None, None]   # (na, Kp, K)
        arg = np.argmin(tot, axis=1)
        acc[:na] = np.take_along_axis(tot, arg[:, None, :], axis=1)[:, 0, :] + cost[idx]
        bp[idx] = arg
    choice = np.zeros(S, np.int64)
    k = np.argmin(acc, axis=1)
    last = st + ln - 1
    choice[last] = k
    cur = k.copy()
    for t in range(int(ln.max()) - 1 if R else 0, 0, -1):
        na = int(np.searchsorted(-ln, -t, side="left"))
        idx = st[:na] + t
        cur[:na] = bp[idx, cur[:na]]
        choice[idx - 1] = cur[:na]
    return choice


def node_cost(score: np.ndarray, comfort_deg: float, wrist_deg: np.ndarray | None = None,
              wrist_comfort_deg: float = 0.0, wrist_weight: float | np.ndarray = 0.0) -> np.ndarray:
    """Zero above the comfort margin, quadratic below it, +BIG where infeasible; plus, with
    wrist_deg (|q5|) given, wrist_weight (a number, or one per station broadcast over the
    candidates) x the squared shortfall of |q5| under wrist_comfort_deg.

    The wrist term is about speed, not reach: near q5 = 0 axes 4 and 6 turn against each other by
    about 1/sin|q5| per degree of tool turn, so a spin that bends the wrist more leaves the axes
    less to accelerate when the tool axis changes along the path."""
    s = np.where(np.isfinite(score), score, -1e3).astype(np.float64)
    short = np.maximum(comfort_deg - s, 0.0)
    cost = short ** 2 + np.where(s < 0, BIG, 0.0)
    if wrist_deg is not None:
        w = np.where(np.isfinite(wrist_deg), wrist_deg, 0.0).astype(np.float64)
        cost += wrist_weight * np.maximum(wrist_comfort_deg - w, 0.0) ** 2
    return cost


def unwrap_groups(x: np.ndarray, group: np.ndarray) -> np.ndarray:
    """Unwrap angles (rad) along each group, each group starting from its own first value."""
    if len(x) == 0:
        return x.copy()
    bad = ~np.isfinite(x)
    if bad.any():   # unwrap through gaps: carry the last finite value, put the gaps back after
        idx = np.where(~bad, np.arange(len(x)).reshape((-1,) + (1,) * (x.ndim - 1)), 0)
        idx = np.maximum.accumulate(idx, axis=0)
        filled = np.nan_to_num(np.take_along_axis(x, idx, axis=0))
        out = unwrap_groups(filled, group)
        out[bad] = np.nan
        return out
    d = np.diff(x, axis=0)
    turns = -np.round(d / (2 * np.pi))       # whole turns to add at each step
    turns[group[1:] != group[:-1]] = 0.0     # each group starts at its own value
    corr = np.concatenate((np.zeros_like(x[:1]), np.cumsum(turns, axis=0)), axis=0)
    starts, lengths = group_bounds(group)
    corr = corr - np.repeat(corr[starts], lengths, axis=0)
    return x + 2 * np.pi * corr


def center_joints_in_limits(q: np.ndarray, group: np.ndarray, lower: np.ndarray,
                            upper: np.ndarray) -> np.ndarray:
    """Shift each run's unwrapped joints by 2*pi*k so the run sits best inside the limits."""
    starts, _ = group_bounds(group)
    qmin = np.minimum.reduceat(np.where(np.isfinite(q), q, np.inf), starts, axis=0)
    qmax = np.maximum.reduceat(np.where(np.isfinite(q), q, -np.inf), starts, axis=0)
    best_k = np.zeros_like(qmin)
    best_s = np.full_like(qmin, -np.inf)
    for k in (-2, -1, 0, 1, 2):
        s = np.minimum(qmin + 2 * np.pi * k - lower, upper - qmax - 2 * np.pi * k)
        # ties favour k = 0 (the principal values), then small |k|
        s = s - 1e-9 * abs(k)
        better = s > best_s
        best_s = np.where(better, s, best_s)
        best_k = np.where(better, k, best_k)
    best_k = np.where(np.isfinite(best_s), best_k, 0)
    sizes = np.diff(np.concatenate((starts, [len(q)])))
    return q + 2 * np.pi * np.repeat(best_k, sizes, axis=0)


def continue_runs(q: np.ndarray, group: np.ndarray, lower: np.ndarray, upper: np.ndarray,
                  keep_rad: float) -> np.ndarray:
    """Place each run's joints (already centred) at the 2*pi turn that continues the run before it
    (as placed), where that keeps at least keep_rad inside the limits; else the centred turn.

    Centring each run on its own can put one run's axis 4 at +179 deg and the next at -179 deg
    (both centred equally well in a +-400 deg range): the travel between them would have to
    turn the wrist a full turn. Where no run has to keep its centred turn, the turns are chained
    in one pass (cumulative sums); from the first run that must, the runs are placed one after
    the other (a loop over runs, not points), since each follows where the one before really is."""
    starts, lengths = group_bounds(group)
    R = len(starts)
    if R < 2:
        return q
    lasts = starts + lengths - 1
    two_pi = 2 * np.pi
    q_first, q_last = q[starts], q[lasts]
    qmin = np.minimum.reduceat(np.where(np.isfinite(q), q, np.inf), starts, axis=0)
    qmax = np.maximum.reduceat(np.where(np.isfinite(q), q, -np.inf), starts, axis=0)

    def turns(prev_last, first):
        with np.errstate(invalid="ignore"):
            return np.nan_to_num(np.rint((prev_last - first) / two_pi))

    def fits(r, k):
        return np.minimum(qmin[r] + two_pi * k - lower, upper - qmax[r] - two_pi * k) >= keep_rad

    chain = np.concatenate((np.zeros((1, q.shape[1])),
                            np.cumsum(turns(q_last[:-1], q_first[1:]), axis=0)))   # (R, 6)
    ok = fits(slice(None), chain)
    k = np.where(ok, chain, 0.0)
    held = np.flatnonzero(~ok.all(axis=1) & (chain != 0).any(axis=1))
    if held.size:
        for r in range(int(held[0]), R):
            prev_end = q_last[r - 1] + two_pi * k[r - 1] if r > 0 else q_first[r]
            kr = turns(prev_end, q_first[r])
            k[r] = np.where(fits(r, kr), kr, 0.0)
    return q + two_pi * np.repeat(k, lengths, axis=0)


def plan_spins(kin, cell, opts, lim: Limits, xyz_m: np.ndarray, axis: np.ndarray,
               group: np.ndarray, ds: np.ndarray, s_mm: np.ndarray, fixed_spin: bool,
               exclude: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, int]:
    """Stations, sweep, per-run branch and spin (continuous, per point).

    fixed_spin: one spin for the whole run (the clip baseline). exclude (R, 8): branches each run
    must not take (the search tries the next best branch of a failing run this way).
    Returns (spin (N,), branch (N,), stations)."""
    spins = np.linspace(-np.pi, np.pi, opts.n_spins, endpoint=False)
    st = pick_stations(s_mm, group, opts.station_mm, opts.max_stations_per_run)
    use_wrist = opts.wrist_weight > 0 and opts.wrist_comfort_deg > 0 and not fixed_spin
    wrist = np.empty((len(st), len(spins), 8), np.float32) if use_wrist else None
    score = sweep_scores(kin, cell, xyz_m[st], axis[st], spins, lim, wrist_deg=wrist)  # (S, K, 8)
    sgroup = group[st]
    starts, lengths = group_bounds(sgroup)
    sizes = group_bounds(group)[1]
    if exclude is not None:
        score = np.where(np.repeat(exclude, lengths, axis=0)[:, None, :], -np.inf, score)
    if fixed_spin:
        # one spin for the whole run: the (spin, branch) with the best worst-station margin
        okc = np.add.reduceat((score >= 0).astype(np.int64), starts, axis=0)   # (R, K, B)
        worst = np.minimum.reduceat(np.where(np.isfinite(score), score, -1e6), starts, axis=0)
        key = (okc * 1e4 + np.clip(worst, -999, 999)).reshape(len(starts), -1)
        kb = np.argmax(key, axis=1)
        k_run, b_run = kb // score.shape[2], kb % score.shape[2]
        return np.repeat(spins[k_run], sizes), np.repeat(b_run, sizes), len(st)
    best = score.max(axis=1)                                              # (S, B)
    b_run, _ = choose_branches(best, sgroup)
    b_st = np.repeat(b_run, lengths)
    sc = np.take_along_axis(score, b_st[:, None, None], axis=2)[:, :, 0]    # (S, K)
    ds_st = np.zeros(len(st))
    ds_st[1:] = np.diff(s_mm[st])
    ds_st[np.concatenate(([True], sgroup[1:] != sgroup[:-1]))] = 0.0
    wr = weight = None
    if use_wrist:
        wr = np.take_along_axis(wrist, b_st[:, None, None], axis=2)[:, :, 0]
        # the wrist only matters where the tool axis turns along the run: weight by the run's
        # mean turn rate squared (planar runs keep the margin-only cost)
        gst, _ = group_bounds(group)
        turn = axis_turn_deg(axis)                  # deg turned on each step, inside a run
        turn[1:][group[1:] != group[:-1]] = 0.0
        run_len = np.add.reduceat(ds, gst)
        rate = np.add.reduceat(turn, gst) / np.maximum(run_len, 1e-9)
        # every run has stations (its first and last point at least), in the same order
        weight = opts.wrist_weight * np.repeat(rate ** 2, lengths)[:, None]
    cost = node_cost(sc, opts.comfort_deg, wr, opts.wrist_comfort_deg, weight)
    k = viterbi_spin(cost, ds_st, sgroup, spins, opts.spin_weight)
    spin_st = unwrap_groups(spins[k], sgroup)
    spin = interp_by_group(s_mm, group, st, spin_st)
    if opts.spin_smooth_mm > 0:
        spin = smooth_along_runs(spin, ds, group, opts.spin_smooth_mm)
    return spin, np.repeat(b_run, sizes), len(st)
