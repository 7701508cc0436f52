"""Refit of short moves: new targets spaced along the path where keeping a subset of the
original points cannot give moves as long as the shortest move needs.

A curve sliced into 1.05 mm chords at 60 mm/s takes 17.5 ms a move; merging two of them makes a
2.1 mm chord 0.034 mm off the curve (radius 16 mm), beyond the path tolerance, so the reduction
keeps every one and slows each to the minimum. Targets that are not original points do better:
the same stretch resampled into 1.2 mm chords stays 0.011 mm off the curve and runs at the feed.

A stretch is a chain of consecutive moves inside one run that holds a short move (the short
moves and one neighbouring move on either side no longer than three shortest moves), joined
where the kept target between two moves may go (`reduce._interior`): whole, and in pieces of
about eight moves. Three fits are tried, and of every stretch the accepted polyline that takes
least time is kept (a whole chain's where it beats the best of its pieces; the time estimated
with the robot's limits where they are given, `polyline_time`, else the moves' lengths over
the feed, each at least min_move_s):
- the chord fit with vertices off the path (planner/chord_fit.py, on pieces and whole chains,
  from their start and from their end): each move as long as a line can hold the original
  points;
- the search over vertex places (`chord_fit.fit_chains_dp`, on whole chains without a turn
  over 30 deg where the best fit so far still loses 0.25 min_move_s to the minimum): the
  polyline of least cost over places along and across the path;
- equal steps (on pieces): the original polyline (every row of the orient stage, not only the
  kept ones) resampled at n equal steps of arc length, n the fewest that give moves of at
  least `min_move_s` at the stretch's feed, then one more at a time, then by bisection up to
  the most moves that could still take less time than the stretch does now (each move counted
  at max(min_move_s, length / feed)); each inner vertex then moved from the path into the
  middle of the band its points span (`_centre_vertices`), at most 0.95 path_tol.
A new vertex's joints: Newton steps on the forward kinematics (`_pose_ik`) from the joints
interpolated at its arc position to its position and the tool orientation interpolated there,
so FK(q) = pose holds on every row and the joints stay on the branch of both ends. A polyline
is checked on the poses its joints give: accepted where every original point of the stretch is
within `path_tol` of the nearest new move, its tool axis within `orient_tol` of the axis the
controller interpolates there, every new vertex within both of the original path, and every
original segment's filament per mm within `rate_tol` of each new move it overlaps (with the
reduction's allowances for the G-code's E rounding and for segments shorter than the path
tolerance), and where the stretch then takes less time. The filament of the stretch is split
by arc length, so each new move carries what the original path lays along it and the
stretch's total is exact.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

FkFn = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]

_STEP_TRIES = 4       # polylines tried one move more at a time before the bisection
_PIECE_MOVES = 8      # chains are fit in pieces of about this many moves
_NEIGHBOUR_MOVES = 3  # a chain takes a neighbouring move up to this many shortest moves long
_CHORD_MARGIN = 1.01  # arc steps this much longer than the shortest move: a chord is shorter
_CENTRE_ITERS = 6     # vertex moves towards the middle of the points' band
_CENTRE_GAIN = 0.7    # ... each this share of the way (neighbouring vertices pull together)
_CENTRE_REACH = 0.95  # ... up to this share of the path tolerance from the path
_IK_STEPS = 3         # Newton steps to the joints of a vertex off the path
_IK_DQ = 1e-6         # rad, joint step of the difference Jacobian
_IK_DAMP = 1e-12      # damped least squares (m^2, rad^2)


@dataclass(frozen=True)
class Refit:
    """Accepted stretches (kept positions a -> b, n new moves each) and their new inner
    targets (stretch by stretch, n - 1 each, in path order)."""
    a: np.ndarray              # (S,) kept position where the stretch starts (stays)
    b: np.ndarray              # (S,) kept position where it ends (stays)
    n: np.ndarray              # (S,) moves after the refit
    e_per_m: np.ndarray        # (sum n,) filament per m of every new move
    feed_m_s: np.ndarray       # (S,) the stretch's feed (its slowest original)
    q: np.ndarray              # (sum n - 1, 6) inner targets: joints ...
    xyz: np.ndarray            # ... their forward kinematics
    quat: np.ndarray
    row0: np.ndarray           # original segment (row0 -> row0 + 1) each inner target lies on
    frac: np.ndarray           # ... and where on it
    src: np.ndarray            # original row each inner target takes its source row from
    max_path_dev_m: float
    max_orient_dev_rad: float

    @staticmethod
    def empty() -> "Refit":
        z = np.zeros(0)
        zi = np.zeros(0, np.int64)
        return Refit(zi, zi, zi, z, z, np.zeros((0, 6)), np.zeros((0, 3)), np.zeros((0, 4)),
                     zi, z, zi, 0.0, 0.0)


@dataclass(frozen=True)
class MoveLimits:
    """What the timing stage bounds a move by, for the refit's estimate of a polyline's time:
    joint velocity and acceleration, the TCP's tangential acceleration, the corner blend's
    largest half-width (planner/timing.py's path model)."""
    vel_rad_s: np.ndarray
    acc_rad_s2: np.ndarray
    tcp_acc_m_s2: float
    blend_m: float


def _corner_speed(d_in: np.ndarray, d_out: np.ndarray, l_in: np.ndarray, l_out: np.ndarray,
                  lim: MoveLimits) -> np.ndarray:
    """Fastest path speed through a vertex between moves of joint slopes d_in, d_out (rad per
    m): the timing stage blends the corner over a half-width w (the blend radius or half the
    shorter move), where q'' = (d_out - d_in) / 2w times the speed squared must stay within
    the joints' accelerations."""
    w = np.minimum(lim.blend_m, 0.5 * np.minimum(l_in, l_out))
    dd = np.abs(d_out - d_in)
    with np.errstate(divide="ignore", invalid="ignore"):
        v2 = np.where(dd > 0, 2.0 * w[:, None] * lim.acc_rad_s2 / np.where(dd > 0, dd, 1.0),
                      np.inf).min(axis=1)
    return np.sqrt(v2)


def _move_times(length: np.ndarray, dq: np.ndarray, feed: np.ndarray, v_a: np.ndarray,
                v_b: np.ndarray, lim: MoveLimits) -> np.ndarray:
    """Least time of straight moves (length, joint change dq) at most at feed and at the joint
    velocities, from speed v_a to v_b at most, with the tangential acceleration the TCP and the
    joints allow (a trapezoid, or a triangle where the move is too short to reach the top)."""
    L = np.maximum(length, 1e-9)
    d = np.abs(dq) / L[:, None]
    with np.errstate(divide="ignore"):
        top = np.minimum(feed, np.where(d > 0, lim.vel_rad_s / np.where(d > 0, d, 1.0),
                                        np.inf).min(axis=1))
        acc = np.minimum(lim.tcp_acc_m_s2,
                         np.where(d > 0, lim.acc_rad_s2 / np.where(d > 0, d, 1.0),
                                  np.inf).min(axis=1))
    va, vb = np.minimum(v_a, top), np.minimum(v_b, top)
    # an end speed the move cannot reach from the other within its length is not reached
    va = np.minimum(va, np.sqrt(vb * vb + 2 * acc * L))
    vb = np.minimum(vb, np.sqrt(va * va + 2 * acc * L))
    peak2 = 0.5 * (va * va + vb * vb) + acc * L
    tri = peak2 <= top * top
    vp = np.sqrt(np.minimum(peak2, top * top))
    t_tri = (2 * vp - va - vb) / acc
    cruise = L - (2 * top * top - va * va - vb * vb) / (2 * acc)
    t_trap = (2 * top - va - vb) / acc + np.maximum(cruise, 0.0) / top
    return np.where(tri, t_tri, t_trap)


def polyline_time(q: np.ndarray, x: np.ndarray, start: np.ndarray, n: np.ndarray,
                  feed: np.ndarray, before: tuple, after: tuple, lim: MoveLimits,
                  min_s: float) -> np.ndarray:
    """Estimated time of each polyline (vertices q / x from start[c], n[c] moves; feed per
    move), every move at least min_s: each vertex's speed bounded by its corner (inner
    vertices, and the ends against the moves before / after the polyline, `before` / `after`
    = (joints, position) of the vertex beyond, NaN where the robot stands there), each move a
    trapezoid between its vertices' speeds. A refit that adds vertices where the joints turn
    then shows what they cost, which the length over the feed does not."""
    m_owner = np.repeat(np.arange(n.size), n)
    m_j = np.arange(m_owner.size) - np.repeat(np.cumsum(n) - n, n)
    va_i = start[m_owner] + m_j
    dq = q[va_i + 1] - q[va_i]
    length = np.linalg.norm(x[va_i + 1] - x[va_i], axis=1)
    d = dq / np.maximum(length, 1e-9)[:, None]
    # speed at each move's start vertex: the corner with the move before (inside the
    # polyline, or the one arriving from `before`)
    mv_start = np.cumsum(n) - n
    first = np.zeros(m_owner.size, bool)
    first[mv_start] = True
    qb, xb = before
    lb = np.linalg.norm(x[start] - xb, axis=1)
    db = (q[start] - qb) / np.maximum(lb, 1e-9)[:, None]
    qa, xa = after
    last_v = start + n
    la = np.linalg.norm(xa - x[last_v], axis=1)
    da = (qa - q[last_v]) / np.maximum(la, 1e-9)[:, None]
    d_prev = np.where(first[:, None], db[m_owner], np.roll(d, 1, axis=0))
    l_prev = np.where(first, lb[m_owner], np.roll(length, 1))
    v_a = _corner_speed(d_prev, d, l_prev, length, lim)
    v_a = np.where(first & ~np.isfinite(lb[m_owner]), 0.0, np.nan_to_num(v_a, nan=0.0))
    lastm = np.zeros(m_owner.size, bool)
    lastm[mv_start + n - 1] = True
    d_next = np.where(lastm[:, None], da[m_owner], np.roll(d, -1, axis=0))
    l_next = np.where(lastm, la[m_owner], np.roll(length, -1))
    v_b = _corner_speed(d, d_next, length, l_next, lim)
    v_b = np.where(lastm & ~np.isfinite(la[m_owner]), 0.0, np.nan_to_num(v_b, nan=0.0))
    t = np.maximum(min_s, _move_times(length, dq, feed, v_a, v_b, lim))
    return np.bincount(m_owner, weights=t, minlength=n.size)


def ragged(count: np.ndarray):
    """Owner and index within the owner of every element of ragged blocks of `count` each."""
    owner = np.repeat(np.arange(count.size), count)
    start = np.cumsum(count) - count
    return owner, np.arange(owner.size) - start[owner], start


def _stretches(p, idx: np.ndarray, feed: np.ndarray, ext: np.ndarray, interior: np.ndarray,
               min_s: float, piece_moves: int = 1 << 40):
    """Kept positions (a, b) of every chain of consecutive moves inside one run, joined where
    the kept target between two moves may go, that holds a short move: the short moves with
    one neighbouring move on either side (a lone short move between two long ones shares their
    length), and the chain's time at its feeds with the minimum (sum of max(min_s, L / feed))."""
    K = idx.size
    length = np.zeros(K)
    length[1:] = np.linalg.norm(p.xyz[idx[1:]] - p.xyz[idx[:-1]], axis=1)
    short = np.zeros(K, bool)
    short[1:] = ext[1:] & (length[1:] < feed[1:] * min_s)
    # position m joins moves m and m + 1 where the target there may go
    link = np.zeros(K, bool)
    link[1:-1] = ext[1:-1] & ext[2:] & interior[idx[1:-1]]
    # a neighbour much longer than the minimum (a straight line) would spread the equal steps
    # over a line and a curve alike: not taken
    near = np.zeros(K, bool)
    near[1:] = ext[1:] & (length[1:] < _NEIGHBOUR_MOVES * feed[1:] * min_s)
    take = short.copy()
    take[2:] |= short[1:-1] & link[1:-1] & near[2:]     # the move after a short one
    take[1:-1] |= short[2:] & link[1:-1] & near[1:-1]   # the move before one
    joins = np.zeros(K, bool)
    joins[2:] = take[2:] & take[1:-1] & link[1:-1]
    start = take & ~joins
    starts = np.flatnonzero(start)
    chain_id = np.cumsum(start) - 1
    mv = np.flatnonzero(take)
    ends = np.zeros(starts.size, np.int64)
    np.maximum.at(ends, chain_id[mv], mv)
    a, b = starts - 1, ends
    # long chains in pieces of about piece_moves moves: equal steps then follow a curvature
    # that changes along the chain, and a failed fit costs only its piece
    pieces = np.maximum(np.ceil((b - a) / piece_moves).astype(np.int64), 1)
    owner, k, _ = ragged(pieces)
    cut_a = a[owner] + (k * (b - a)[owner]) // pieces[owner]
    cut_b = a[owner] + ((k + 1) * (b - a)[owner]) // pieces[owner]
    mc = np.zeros(K)
    mc[mv] = np.maximum(min_s, length[mv] / feed[mv])
    cmc = np.cumsum(mc)
    cost = cmc[cut_b] - cmc[cut_a]
    two = cut_b - cut_a >= 2
    return cut_a[two], cut_b[two], cost[two]


def _interp_cum(p, rows: np.ndarray, frac: np.ndarray) -> np.ndarray:
    """Filament laid from the path's start up to fraction frac of segment rows -> rows + 1."""
    r1 = rows + 1
    return p.cum_e[rows] + frac * p.e_per_m[r1] * p.seg[r1]


def refit_short_moves(p, idx: np.ndarray, feed: np.ndarray, ext: np.ndarray,
                      interior: np.ndarray, q_all: np.ndarray, fk: FkFn,
                      path_tol_m: float, orient_tol_rad: float, rate_tol: float,
                      min_s: float, e_resolution: float,
                      motion: MoveLimits | None = None) -> Refit:
    """Refit of the chains of short moves of the kept rows idx (see the module notes);
    p: reduce._Path of the unreduced rows; feed, ext: of the kept rows; with `motion` a
    polyline's time is estimated with the joints' limits (`polyline_time`), else it is its
    moves' lengths over the feed."""
    from .reduce import _axis_angle
    from .timing import slerp

    if min_s <= 0 or idx.size < 3:
        return Refit.empty()
    # pieces (for the equal steps and the chord fit) and whole chains of more than a piece
    # (for the chord fit, which loses at every end it must meet on the path)
    A, B, cost_old = _stretches(p, idx, feed, ext, interior, min_s, _PIECE_MOVES)
    Aw, Bw, cw = _stretches(p, idx, feed, ext, interior, min_s)
    long_chain = Bw - Aw > _PIECE_MOVES
    n_pieces = A.size
    A, B = np.concatenate((A, Aw[long_chain])), np.concatenate((B, Bw[long_chain]))
    cost_old = np.concatenate((cost_old, cw[long_chain]))
    whole = np.arange(A.size) >= n_pieces
    if A.size == 0:
        return Refit.empty()
    ia, ib = idx[A], idx[B]
    cs = np.cumsum(p.seg)
    base = cs[ia]
    lam = cs[ib] - base
    # the stretch's feed: its slowest original segment; feeds must agree within rate_tol
    seg_rows, seg_owner, seg_start = _spans(ia, ib + 1)
    fmin = np.minimum.reduceat(p.feed[seg_rows], seg_start)
    fmax = np.maximum.reduceat(p.feed[seg_rows], seg_start)
    n_cur = B - A
    need = fmin * min_s * _CHORD_MARGIN
    # the fewest moves that are all long enough (no more than the chain has), then more
    n0 = np.clip(np.floor(lam / need).astype(np.int64), 1, n_cur)
    pending = (fmax <= fmin * (1.0 + rate_tol)) & (lam > 0)
    # bisection on the number of moves between the fewest that are long enough (lo + 1) and
    # the most that could still save time (hi - 1): more moves stay within the tolerances
    # more easily, fewer save more
    lo = n0 - 1
    hi = np.minimum(n_cur + 1, np.ceil(cost_old / min_s - 1e-9).astype(np.int64))
    hi = np.where(whole, lo + 1, hi)             # no equal steps over a whole chain
    trial = n0.copy()
    # of every stretch the accepted polyline that takes the least time: its record, its time
    if motion is not None:
        before, after = _beyond(p, q_all, idx, ext, A, B)
        K0 = B - A
        v_rows, _, v_start = _spans(A - 1, B + 1)         # kept positions A .. B
        cost_old = polyline_time(q_all[idx[v_rows]], p.xyz[idx[v_rows]], v_start, K0,
                                 feed[v_rows[_move_rows(v_start, K0)]], before, after, motion,
                                 min_s)
    best_rec = np.full(A.size, -1)
    best_cost = cost_old * (1.0 - 1e-9)
    # time the minimum adds to each stretch's best polyline so far (its moves' min_s over
    # their length at the feed): where a fit leaves none, the search over places is not run
    kept_len = np.zeros(idx.size)
    kept_len[1:] = np.linalg.norm(p.xyz[idx[1:]] - p.xyz[idx[:-1]], axis=1)
    lost = np.where(ext, np.maximum(0.0, min_s - kept_len / np.maximum(feed, 1e-12)), 0.0)
    lost[0] = 0.0
    cum_lost = np.cumsum(lost)
    best_lost = cum_lost[B] - cum_lost[A]
    n_of = np.zeros(A.size, np.int64)
    dev_path, dev_ori = np.zeros(A.size), np.zeros(A.size)
    recs = []

    def take(act, n, res):
        if motion is None:
            cost = np.bincount(res["mv_owner"], minlength=act.size,
                               weights=np.maximum(min_s, res["chord"] / fmin[act][res["mv_owner"]]))
        else:
            cost = polyline_time(res["vq"], res["vx"], res["v_start"], n,
                                 fmin[act][res["mv_owner"]],
                                 (before[0][act], before[1][act]), (after[0][act], after[1][act]),
                                 motion, min_s)
        ok = ((res["path"] <= path_tol_m) & (res["ori"] <= orient_tol_rad)
              & (res["rate"] <= rate_tol) & res["src_ok"] & (cost < cost_old[act] * (1.0 - 1e-9)))
        better = ok & (cost < best_cost[act])
        if better.any():
            b = act[better]
            best_rec[b], best_cost[b], n_of[b] = len(recs), cost[better], n[better]
            lost_new = np.bincount(res["mv_owner"], minlength=act.size, weights=np.maximum(
                0.0, min_s - res["chord"] / fmin[act][res["mv_owner"]]))
            best_lost[b] = lost_new[better]
            dev_path[b], dev_ori[b] = res["path"][better], res["ori"][better]
            recs.append((act, n, res))
        return ok

    # the chord fit with vertices off the path (planner/chord_fit.py), then equal steps
    fit = pending & (n_cur >= 2)
    # -1: the shortest-path fit over vertex places (chord_fit.fit_chains_dp), on whole chains
    # only (a piece's best polyline is one the whole chain's search may take too) that turn
    # nowhere sharply (no line spans a corner: an infill U-turn gains nothing from it)
    K = idx.size
    chain = np.isin(A * K + B, Aw * K + Bw) & ~_sharp(p, ia, ib)
    for first_mode, backwards in ((0, False), (2, False), (0, True), (2, True), (-1, False)):
        if not fit.any():
            break
        act = (np.flatnonzero(fit & chain & (best_lost > _DP_WORTH * min_s)) if first_mode < 0
               else np.flatnonzero(fit))
        n, g, xyz = _chord_fit(p, cs, ia[act], ib[act], path_tol_m, orient_tol_rad, rate_tol,
                               e_resolution, first_mode, backwards,
                               fmin[act] * min_s if first_mode < 0 else None)
        held = n > 0
        if held.any():
            act, n = act[held], n[held]
            res = _polyline(p, q_all, fk, cs, ia[act], ib[act], n, g, xyz, slerp, _axis_angle,
                            e_resolution, 0.0)
            take(act, n, res)
    it = 0
    while True:
        act = np.flatnonzero(pending & (hi - lo > 1))
        if act.size == 0:
            break
        n = trial[act]
        res = _try(p, q_all, fk, cs, ia[act], ib[act], base[act], lam[act], n, slerp,
                   _axis_angle, e_resolution, path_tol_m)
        ok = take(act, n, res)
        hi[act[ok]] = n[ok]
        lo[act[~ok]] = n[~ok]
        # a few more moves at a time first (equal steps fit a curve of one radius at once,
        # and a fit is not monotone in n where the curvature varies), then bisection
        step = lo[act] + 1 if it < _STEP_TRIES else (lo[act] + hi[act]) // 2
        trial[act] = np.where(ok, (lo[act] + hi[act]) // 2, step)
        it += 1
    # a whole chain's fit against the best of its pieces
    if whole.any():
        w = np.flatnonzero(whole)
        piece_chain = np.searchsorted(A[w], A[:n_pieces], side="right") - 1
        inside = (piece_chain >= 0) & (B[:n_pieces] <= B[w][np.maximum(piece_chain, 0)])
        pieces_cost = np.bincount(piece_chain[inside], weights=best_cost[:n_pieces][inside],
                                  minlength=w.size)
        wins = (best_rec[w] >= 0) & (best_cost[w] < pieces_cost)
        best_rec[w[~wins]] = -1
        lost = inside & wins[np.maximum(piece_chain, 0)]
        best_rec[:n_pieces][lost] = -1
    acc = np.flatnonzero(best_rec >= 0)
    if acc.size == 0:
        return Refit.empty()
    parts = {key: [] for key in ("q", "xyz", "quat", "row0", "frac", "src")}
    e_parts, e_owner, p_owner = [], [], []
    for k, (act, n, res) in enumerate(recs):
        final = best_rec[act] == k
        pts_owner = res["pts_owner"]
        sel = final[pts_owner]
        for key in parts:
            parts[key].append(res["pts"][key][sel])
        p_owner.append(act[pts_owner[sel]])
        msel = final[res["mv_owner"]]
        e_parts.append(res["e_new"][msel])
        e_owner.append(act[res["mv_owner"][msel]])
    po = np.concatenate(p_owner)
    order = np.argsort(po, kind="stable")
    eo = np.concatenate(e_owner)
    e_order = np.argsort(eo, kind="stable")
    cat = {key: np.concatenate(v)[order] for key, v in parts.items()}
    return Refit(A[acc], B[acc], n_of[acc], np.concatenate(e_parts)[e_order], fmin[acc],
                 cat["q"], cat["xyz"], cat["quat"], cat["row0"], cat["frac"], cat["src"],
                 float(dev_path[acc].max()), float(dev_ori[acc].max()))


def _chord_fit(p, cs, ia, ib, path_tol_m, orient_tol_rad, rate_tol, e_resolution,
               first_mode: int, backwards: bool = False, need_m: np.ndarray | None = None):
    """The off-path chord fit of every stretch (planner/chord_fit.py), from its start or
    (`backwards`) from its end: moves per stretch (0 where no fit held) and the arc positions
    and positions of the inner vertices of those that held, stretch by stretch, in path order."""
    from .chord_fit import _SUBSTEPS, fit_chains, fit_chains_dp
    M = p.xyz.shape[0]
    xyz, quat, seg, e_per_m = p.xyz, p.quat, p.seg, p.e_per_m
    a, b, arc = ia, ib, cs
    if backwards:
        # the path read from its end: row i is row M - 1 - i, segment i (rows i - 1 -> i) is
        # the original segment M - i
        xyz, quat = xyz[::-1].copy(), quat[::-1].copy()
        seg = np.concatenate(([0.0], p.seg[::-1][:-1]))
        e_per_m = np.concatenate(([0.0], p.e_per_m[::-1][:-1]))
        arc = cs[-1] - cs[::-1]
        a, b = M - 1 - ib, M - 1 - ia
    cum_e = np.cumsum(e_per_m * seg) if backwards else p.cum_e
    cap = _SUBSTEPS * (b - a)                 # a vertex at every place at most
    off = np.cumsum(cap) - cap
    out_s = np.zeros(int(cap.sum()))
    out_xyz = np.zeros((out_s.size, 3))
    count = np.zeros(a.size, np.int64)
    if need_m is not None:
        fit_chains_dp(xyz, quat, arc, seg, cum_e, e_per_m, a.astype(np.int64),
                      b.astype(np.int64), off.astype(np.int64), cap.astype(np.int64),
                      np.asarray(need_m, float), path_tol_m, orient_tol_rad, rate_tol,
                      p.short_m, e_resolution, _CENTRE_REACH * path_tol_m, out_s, out_xyz,
                      count)
    else:
        fit_chains(xyz, quat, arc, seg, cum_e, e_per_m, a.astype(np.int64), b.astype(np.int64),
                   off.astype(np.int64), path_tol_m, orient_tol_rad, rate_tol, p.short_m,
                   e_resolution, _CENTRE_REACH * path_tol_m, first_mode, out_s, out_xyz, count)
    held = count >= 0
    owner, j, _ = ragged(np.where(held, count, 0))
    if backwards:                             # each stretch's vertices in path order
        j = np.where(held, count, 0)[owner] - 1 - j
    pos = off[owner] + j
    s_out = cs[-1] - out_s[pos] if backwards else out_s[pos]
    return np.where(held, count + 1, 0), s_out, out_xyz[pos]


_SHARP_COS = np.cos(np.radians(30.0))   # a turn sharper than this between two segments
_DP_WORTH = 0.25      # the search over places runs where the minimum still costs this many


def _sharp(p, ia: np.ndarray, ib: np.ndarray) -> np.ndarray:
    """Whether the original path of each stretch (rows ia -> ib) turns by more than 30 deg
    at some point inside it (segments shorter than the path tolerance aside)."""
    d = np.diff(p.xyz, axis=0)
    n = np.linalg.norm(d, axis=1)
    u = d / np.maximum(n, 1e-15)[:, None]
    turn = np.zeros(p.xyz.shape[0], bool)       # at row i, between segments i and i + 1
    turn[1:-1] = ((np.einsum("ij,ij->i", u[:-1], u[1:]) < _SHARP_COS)
                  & (n[:-1] >= p.short_m) & (n[1:] >= p.short_m))
    rows, owner, _ = _spans(ia, ib)
    out = np.zeros(ia.size, bool)
    out[owner[turn[rows]]] = True
    return out


def _move_rows(v_start: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Index, into vertex rows laid out stretch by stretch (n + 1 each from v_start), of each
    move's end vertex."""
    owner, j, _ = ragged(n)
    return v_start[owner] + j + 1


def _beyond(p, q_all, idx, ext, A, B):
    """(joints, position) of the kept target before each stretch's start (A) and after its
    end (B) where the run goes on there, NaN where it starts or ends (the robot stands)."""
    K = idx.size
    has_b = ext[A] & (A >= 1)
    nb = np.minimum(B + 1, K - 1)
    has_a = (B + 1 < K) & ext[nb]
    rb, ra = idx[np.maximum(A - 1, 0)], idx[nb]
    nan6, nan3 = np.full(6, np.nan), np.full(3, np.nan)
    before = (np.where(has_b[:, None], q_all[rb], nan6), np.where(has_b[:, None], p.xyz[rb], nan3))
    after = (np.where(has_a[:, None], q_all[ra], nan6), np.where(has_a[:, None], p.xyz[ra], nan3))
    return before, after


def _spans(a: np.ndarray, b: np.ndarray):
    from .reduce import _spans as spans
    return spans(a, b)


def _try(p, q_all, fk, cs, ia, ib, base, lam, n, slerp, axis_angle, e_resolution,
         path_tol_m: float, off_path: bool = True) -> dict:
    """One candidate polyline per stretch: n moves between arc breakpoints at equal steps, its
    inner vertices moved off the path into the middle of the points' band (`off_path`)."""
    owner, j, _ = ragged(n - 1)
    g = base[owner] + lam[owner] * (j + 1) / n[owner]
    return _polyline(p, q_all, fk, cs, ia, ib, n, g, None, slerp, axis_angle, e_resolution,
                     path_tol_m if off_path else 0.0)


def _polyline(p, q_all, fk, cs, ia, ib, n, g, xyz_want, slerp, axis_angle, e_resolution,
              centre_reach_m: float) -> dict:
    """A candidate polyline per stretch (original rows ia -> ib, n moves) with its inner
    vertices at arc positions g along the original path (n - 1 each, increasing), placed at
    xyz_want (off the path, from the chord fit), or on the path and, with centre_reach_m > 0,
    moved into the middle of the points' band: its targets (joints whose forward kinematics is
    the vertex, the tool orientation interpolated there), deviations and filament."""
    owner, j, pt_start = ragged(n - 1)
    r1 = np.clip(np.searchsorted(cs, g, side="left"), ia[owner] + 1, ib[owner])
    r0 = r1 - 1
    frac = np.clip((g - cs[r0]) / np.maximum(p.seg[r1], 1e-30), 0.0, 1.0)
    q = q_all[r0] + frac[:, None] * (q_all[r1] - q_all[r0])
    quat_want = slerp(p.quat[r0], p.quat[r1], frac) if q.shape[0] else np.zeros((0, 4))
    on_path = p.xyz[r0] + frac[:, None] * (p.xyz[r1] - p.xyz[r0])
    # source rows: the original row nearest in arc, then each at least one after the one
    # before (two vertices may lie on one segment); strictly increasing and inside the
    # stretch, so no two rows share one
    near = np.where(frac < 0.5, r0, r1)
    near = np.maximum(near, ia[owner] + 1)
    key = near - j                       # strictly increasing <=> near - j nondecreasing
    lift = np.zeros(key.size, np.int64)
    if key.size:
        # running maximum of key within each stretch (stretches in order, so shifted apart)
        span = 4 * q_all.shape[0] + 4
        run_max = np.maximum.accumulate(key + owner * span) - owner * span
        lift = run_max - key
    src = near + lift
    src_bad = src >= ib[owner]
    # vertices of every candidate polyline: start, inner targets, end
    v_owner, v_j, v_start = ragged(n + 1)
    V = np.empty((v_owner.size, 3))
    Q = np.empty((v_owner.size, 4))
    C = np.empty(v_owner.size)
    G = np.empty(v_owner.size)
    first, last = v_start, v_start + n
    inner = np.ones(v_owner.size, bool)
    inner[first] = inner[last] = False
    V[first], V[last] = p.xyz[ia], p.xyz[ib]
    Q[first], Q[last] = p.quat[ia], p.quat[ib]
    C[first], C[last] = p.cum_e[ia], p.cum_e[ib]
    G[first], G[last] = cs[ia], cs[ib]
    G[inner], C[inner] = g, _interp_cum(p, r0, frac)
    V[inner] = on_path if xyz_want is None else xyz_want
    # every original point inside a stretch, and the new move over its arc position
    rows, r_owner, r_start = _spans(ia, ib)
    lo_v, hi_v = v_start[r_owner], v_start[r_owner] + n[r_owner] - 1
    mv = np.clip(np.searchsorted(G, cs[rows], side="right") - 1, lo_v, hi_v)
    P = p.xyz[rows]
    if xyz_want is None and centre_reach_m > 0 and q.shape[0]:
        V = _centre_vertices(V, inner, P, mv, _CENTRE_REACH * centre_reach_m)
    if q.shape[0]:
        q = _pose_ik(fk, q, V[inner], quat_want)
        xyz, quat = (np.asarray(v, float) for v in fk(q))
        quat = quat / np.linalg.norm(quat, axis=1, keepdims=True)
    else:
        xyz, quat = np.zeros((0, 3)), np.zeros((0, 4))
    V[inner], Q[inner] = xyz, quat
    QJ = np.empty((v_owner.size, 6))
    QJ[first], QJ[last], QJ[inner] = q_all[ia], q_all[ib], q
    # a new target's distance to the original path (the three segments around its arc
    # position) and its tool axis against the original one interpolated there
    own_path = np.full(xyz.shape[0], np.inf)
    for k in (-1, 0, 1):
        s1 = np.clip(r1 + k, ia[owner] + 1, ib[owner])
        own_path = np.minimum(own_path, _point_segment(xyz, p.xyz[s1 - 1], p.xyz[s1])[0])
    own_ori = axis_angle(quat, quat_want)
    # new moves: chord, filament per m
    m_owner, m_j, mv_start = ragged(n)
    va, vb = v_start[m_owner] + m_j, v_start[m_owner] + m_j + 1
    chord = np.linalg.norm(V[vb] - V[va], axis=1)
    e_new = (C[vb] - C[va]) / np.maximum(chord, 1e-12)
    # every original point against the nearest of the new moves around its arc position (with
    # vertices off the path, a point just before a vertex may be nearer the next move)
    dist = np.full(rows.size, np.inf)
    ang = np.zeros(rows.size)
    for k in (-1, 0, 1):
        a_i = np.clip(mv + k, lo_v, hi_v)
        dk, fk_ = _point_segment(P, V[a_i], V[a_i + 1])
        ak = axis_angle(p.quat[rows], slerp(Q[a_i], Q[a_i + 1], fk_))
        better = dk < dist
        dist = np.where(better, dk, dist)
        ang = np.where(better, ak, ang)
    path = np.maximum.reduceat(dist, r_start)
    ori = np.maximum.reduceat(ang, r_start)
    if own_path.size:
        path = np.maximum(path, _group_max(own_path, owner, n.size))
        ori = np.maximum(ori, _group_max(own_ori, owner, n.size))
    # filament per m of every original segment against every new move it overlaps
    srows, s_owner, s_start = _spans(ia, ib + 1)
    lo_s, hi_s = v_start[s_owner], v_start[s_owner] + n[s_owner] - 1
    v0 = np.clip(np.searchsorted(G, cs[srows - 1], side="right") - 1, lo_s, hi_s)
    v1 = np.clip(np.searchsorted(G, cs[srows], side="left") - 1, lo_s, hi_s)
    seg = p.seg[srows]
    rel = np.zeros(srows.size)
    for vv in (v0, v1):
        e_m = e_new[vv - v_start[s_owner] + mv_start[s_owner]]
        excess = np.maximum(np.abs(p.e_per_m[srows] - e_m) * seg - e_resolution, 0.0)
        rel = np.maximum(rel, excess / np.maximum(np.abs(e_m) * seg, 1e-15))
    rel = np.where(seg < p.short_m, 0.0, rel)
    rate = np.maximum.reduceat(rel, s_start)
    src_ok = ~_group_max(src_bad.astype(float), owner, n.size).astype(bool)
    return dict(path=path, ori=ori, rate=rate, src_ok=src_ok, e_new=e_new, mv_start=mv_start,
                mv_owner=m_owner, chord=chord, pts_owner=owner, vx=V, vq=QJ, v_start=v_start,
                pt_start=pt_start,
                pts=dict(q=q, xyz=xyz, quat=quat, row0=r0, frac=frac, src=src))


def _point_segment(x: np.ndarray, a: np.ndarray, b: np.ndarray):
    """Distance of points x to segments a -> b, and the fraction of the nearest point."""
    d = b - a
    dd = np.maximum(np.einsum("ij,ij->i", d, d), 1e-30)
    f = np.clip(np.einsum("ij,ij->i", x - a, d) / dd, 0.0, 1.0)
    return np.linalg.norm(x - (a + f[:, None] * d), axis=1), f


def _centre_vertices(V: np.ndarray, inner: np.ndarray, P: np.ndarray, move: np.ndarray,
                     reach_m: float) -> np.ndarray:
    """Inner vertices moved so that the polyline runs through the middle of the band its points
    span: a polyline whose vertices lie on a curve keeps the whole sagitta on one side (its
    chords inside the curve), one through the band's middle splits it, so a chord may be
    sqrt(2) as long within the same tolerance (4 sqrt(r tol) against sqrt(8 r tol) on a curve
    of radius r). Each point P (assigned to the move starting at vertex `move`) pulls the
    vertex of its nearer half of the move: moving that vertex by D moves the polyline next to
    the point by w D (w the point's weight of that vertex, >= 0.5); each vertex moves by the
    middle of its points' offsets / w (per axis: the centre of their box), a few times over,
    never farther than reach_m from where it started on the path (so the written path stays
    within the tolerance of the original one at its vertices too, and a vertex that few points
    hold does not wander)."""
    V0 = V
    V = V.copy()
    nv = V.shape[0]
    for _ in range(_CENTRE_ITERS):
        a, b = V[move], V[move + 1]
        _, f = _point_segment(P, a, b)
        r = P - (a + f[:, None] * (b - a))
        end = f >= 0.5
        vid = np.where(end, move + 1, move)
        w = np.where(end, f, 1.0 - f)
        off = r / w[:, None]
        hi = np.full((nv, 3), -np.inf)
        lo = np.full((nv, 3), np.inf)
        np.maximum.at(hi, vid, off)
        np.minimum.at(lo, vid, off)
        has = inner & np.isfinite(hi[:, 0])
        V[has] += _CENTRE_GAIN * 0.5 * (hi[has] + lo[has])
        away = V - V0
        dist = np.linalg.norm(away, axis=1)
        far = dist > reach_m
        V[far] = V0[far] + away[far] * (reach_m / dist[far])[:, None]
    return V


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = np.moveaxis(a, -1, 0)
    w2, x2, y2, z2 = np.moveaxis(b, -1, 0)
    return np.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2],
                    axis=-1)


def _rot_err(target: np.ndarray, cur: np.ndarray) -> np.ndarray:
    """Small rotation (rad, world axes) from orientation cur to target."""
    conj = cur * np.array([1.0, -1.0, -1.0, -1.0])
    d = _quat_mul(target, conj)
    d = np.where(d[..., :1] < 0, -d, d)
    return 2.0 * d[..., 1:]


def _pose_ik(fk: FkFn, q0: np.ndarray, xyz: np.ndarray, quat: np.ndarray) -> np.ndarray:
    """Joints near q0 whose forward kinematics is the pose (xyz, quat): Newton steps on the
    Jacobian fk gives by differences at q0 (damped least squares, so a robot with fewer
    effective axes than the pose asks for, a gantry, takes the position alone). The poses are
    within a path tolerance of FK(q0), so the Jacobian of q0 serves every step and a few steps
    reach nanometres."""
    K = q0.shape[0]
    eye = np.eye(6)
    qs = np.concatenate([q0] + [q0 + _IK_DQ * eye[k] for k in range(6)])
    X, R = (np.asarray(v, float) for v in fk(qs))
    R = R / np.linalg.norm(R, axis=1, keepdims=True)
    x0, r0 = X[:K], R[:K]
    jx = (X[K:].reshape(6, K, 3) - x0) / _IK_DQ
    jw = _rot_err(R[K:].reshape(6, K, 4), r0) / _IK_DQ
    J = np.concatenate([jx, jw], axis=2).transpose(1, 2, 0)          # (K, 6 err, 6 q)
    JJt = J @ J.transpose(0, 2, 1) + _IK_DAMP * eye
    q = q0.copy()
    for step in range(_IK_STEPS):
        if step:
            x0, r0 = (np.asarray(v, float) for v in fk(q))
            r0 = r0 / np.linalg.norm(r0, axis=1, keepdims=True)
        e = np.concatenate([xyz - x0, _rot_err(quat, r0)], axis=1)
        q = q + np.einsum("kji,kj->ki", J, np.linalg.solve(JJt, e[..., None])[..., 0])
    return q


def _group_max(values: np.ndarray, owner: np.ndarray, size: int) -> np.ndarray:
    out = np.zeros(size)
    np.maximum.at(out, owner, values)
    return out
