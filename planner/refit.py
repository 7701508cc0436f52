"""Refit of short moves: new targets spaced along the path where keeping a subset of the
original points cannot give moves as long as the shortest move needs.

A curve sliced into 1.05 mm chords at 60 mm/s takes 17.5 ms a move; merging two of them makes a
2.1 mm chord 0.034 mm off the curve (radius 16 mm), beyond the path tolerance, so the reduction
keeps every one and slows each to the minimum. Targets that are not original points do better:
the same stretch resampled into 1.2 mm chords stays 0.011 mm off the curve and runs at the feed.

A stretch is a chain of consecutive moves inside one run that holds a short move (the short
moves and one neighbouring move on either side no longer than three shortest moves), joined
where the kept target between two moves may go (`reduce._interior`), in pieces of about eight
moves. Its original polyline (every row of the orient stage, not only the kept ones) is
resampled at n equal steps of arc length: n the fewest that give moves of at least `min_move_s`
at the stretch's feed, then one more at a time, then by bisection up to the most moves that
could still take less time than the stretch does now (each move counted at max(min_move_s,
length / feed)). A new target lies on an original segment:
its joints are interpolated linearly between the segment's ends and its pose is their forward
kinematics, so FK(q) = pose holds exactly on every row, and the joints stay inside the limits
and on the branch of both ends. Accepted where every original point of the stretch is within
`path_tol` of the new polyline, its tool axis within `orient_tol` of the axis the controller
interpolates there, every new target within both of the original path, and every original
segment's filament per mm within `rate_tol` of each new move it overlaps (with the reduction's
allowances for the G-code's E rounding and for segments shorter than the path tolerance), and
where the stretch then takes less time. The
filament of the stretch is split by arc length, so each new move carries what the original
path lays along it and the stretch's total is exact.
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


def ragged(count: np.ndarray):
    """Owner and index within the owner of every element of ragged blocks of `count` each."""
    owner = np.repeat(np.arange(count.size), count)
    start = np.cumsum(count) - count
    return owner, np.arange(owner.size) - start[owner], start


def _stretches(p, idx: np.ndarray, feed: np.ndarray, ext: np.ndarray, interior: np.ndarray,
               min_s: float):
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
    # long chains in pieces of about _PIECE_MOVES moves: equal steps then follow a curvature
    # that changes along the chain, and a failed fit costs only its piece
    pieces = np.maximum(np.ceil((b - a) / _PIECE_MOVES).astype(np.int64), 1)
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
                      min_s: float, e_resolution: float) -> Refit:
    """Refit of the chains of short moves of the kept rows idx (see the module notes);
    p: reduce._Path of the unreduced rows; feed, ext: of the kept rows."""
    from .reduce import _axis_angle
    from .timing import slerp

    if min_s <= 0 or idx.size < 3:
        return Refit.empty()
    A, B, cost_old = _stretches(p, idx, feed, ext, interior, min_s)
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
    trial = n0.copy()
    done_n = np.zeros(A.size, np.int64)
    dev_path, dev_ori = np.zeros(A.size), np.zeros(A.size)
    recs = []
    it = 0
    while True:
        act = np.flatnonzero(pending & (hi - lo > 1))
        if act.size == 0:
            break
        n = trial[act]
        res = _try(p, q_all, fk, cs, ia[act], ib[act], base[act], lam[act], n, slerp,
                   _axis_angle, e_resolution)
        cost = np.bincount(res["mv_owner"], minlength=act.size,
                           weights=np.maximum(min_s, res["chord"] / fmin[act][res["mv_owner"]]))
        ok = ((res["path"] <= path_tol_m) & (res["ori"] <= orient_tol_rad)
              & (res["rate"] <= rate_tol) & res["src_ok"] & (cost < cost_old[act] * (1.0 - 1e-9)))
        hi[act[ok]] = n[ok]
        lo[act[~ok]] = n[~ok]
        # a few more moves at a time first (equal steps fit a curve of one radius at once,
        # and a fit is not monotone in n where the curvature varies), then bisection
        step = lo[act] + 1 if it < _STEP_TRIES else (lo[act] + hi[act]) // 2
        trial[act] = np.where(ok, (lo[act] + hi[act]) // 2, step)
        it += 1
        if ok.any():
            done_n[act[ok]] = n[ok]
            dev_path[act[ok]], dev_ori[act[ok]] = res["path"][ok], res["ori"][ok]
            recs.append((act, n, ok, res))
    acc = np.flatnonzero(done_n > 0)
    if acc.size == 0:
        return Refit.empty()
    # of every stretch the last polyline accepted (the fewest moves found)
    parts = {key: [] for key in ("q", "xyz", "quat", "row0", "frac", "src")}
    e_parts, e_owner, p_owner = [], [], []
    for act, n, ok, res in recs:
        final = ok & (done_n[act] == n)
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
    return Refit(A[acc], B[acc], done_n[acc], np.concatenate(e_parts)[e_order], fmin[acc],
                 cat["q"], cat["xyz"], cat["quat"], cat["row0"], cat["frac"], cat["src"],
                 float(dev_path[acc].max()), float(dev_ori[acc].max()))


def _spans(a: np.ndarray, b: np.ndarray):
    from .reduce import _spans as spans
    return spans(a, b)


def _try(p, q_all, fk, cs, ia, ib, base, lam, n, slerp, axis_angle, e_resolution) -> dict:
    """One candidate polyline per stretch (n equal arc steps): its deviations and targets."""
    # inner targets: arc position, the original segment they lie on, joints, pose
    owner, j, pt_start = ragged(n - 1)
    g = base[owner] + lam[owner] * (j + 1) / n[owner]
    r1 = np.clip(np.searchsorted(cs, g, side="left"), ia[owner] + 1, ib[owner])
    r0 = r1 - 1
    frac = np.clip((g - cs[r0]) / np.maximum(p.seg[r1], 1e-30), 0.0, 1.0)
    q = q_all[r0] + frac[:, None] * (q_all[r1] - q_all[r0])
    if q.shape[0]:
        xyz, quat = (np.asarray(v, float) for v in fk(q))
    else:
        xyz, quat = np.zeros((0, 3)), np.zeros((0, 4))
    quat = quat / np.linalg.norm(quat, axis=1, keepdims=True)
    lin = p.xyz[r0] + frac[:, None] * (p.xyz[r1] - p.xyz[r0])
    own_path = np.linalg.norm(xyz - lin, axis=1)
    own_ori = axis_angle(quat, slerp(p.quat[r0], p.quat[r1], frac))
    # source rows: the segment's start where that is inside the stretch, else its end; strictly
    # increasing and inside the stretch, so no two rows share one
    src = np.where(r0 > ia[owner], r0, r1)
    src_bad = src >= ib[owner]
    src_bad[1:] |= (src[1:] <= src[:-1]) & (owner[1:] == owner[:-1])
    # vertices of every candidate polyline: start, inner targets, end
    v_owner, v_j, v_start = ragged(n + 1)
    V = np.empty((v_owner.size, 3))
    Q = np.empty((v_owner.size, 4))
    C = np.empty(v_owner.size)
    first, last = v_start, v_start + n
    inner = np.ones(v_owner.size, bool)
    inner[first] = inner[last] = False
    V[first], V[last] = p.xyz[ia], p.xyz[ib]
    Q[first], Q[last] = p.quat[ia], p.quat[ib]
    C[first], C[last] = p.cum_e[ia], p.cum_e[ib]
    V[inner], Q[inner], C[inner] = xyz, quat, _interp_cum(p, r0, frac)
    # new moves: chord, filament per m
    m_owner, m_j, mv_start = ragged(n)
    va, vb = v_start[m_owner] + m_j, v_start[m_owner] + m_j + 1
    chord = np.linalg.norm(V[vb] - V[va], axis=1)
    e_new = (C[vb] - C[va]) / np.maximum(chord, 1e-12)
    # every original point inside a stretch against the new move over its arc position
    rows, r_owner, r_start = _spans(ia, ib)
    nr = n[r_owner]
    jm = np.clip(np.floor((cs[rows] - base[r_owner]) / lam[r_owner] * nr).astype(np.int64),
                 0, nr - 1)
    a_i, b_i = v_start[r_owner] + jm, v_start[r_owner] + jm + 1
    d = V[b_i] - V[a_i]
    dd = np.maximum(np.einsum("ij,ij->i", d, d), 1e-30)
    f = np.clip(np.einsum("ij,ij->i", p.xyz[rows] - V[a_i], d) / dd, 0.0, 1.0)
    dist = np.linalg.norm(p.xyz[rows] - (V[a_i] + f[:, None] * d), axis=1)
    ang = axis_angle(p.quat[rows], slerp(Q[a_i], Q[b_i], f))
    path = np.maximum.reduceat(dist, r_start)
    ori = np.maximum.reduceat(ang, r_start)
    if own_path.size:
        path = np.maximum(path, _group_max(own_path, owner, n.size))
        ori = np.maximum(ori, _group_max(own_ori, owner, n.size))
    # filament per m of every original segment against the new moves at both its ends
    srows, s_owner, s_start = _spans(ia, ib + 1)
    ns = n[s_owner]
    scale = ns / lam[s_owner]
    j0 = np.clip(np.floor((cs[srows - 1] - base[s_owner]) * scale).astype(np.int64), 0, ns - 1)
    j1 = np.clip(np.ceil((cs[srows] - base[s_owner]) * scale).astype(np.int64) - 1, 0, ns - 1)
    seg = p.seg[srows]
    rel = np.zeros(srows.size)
    for jj in (j0, j1):
        m = np.abs(e_new[mv_start[s_owner] + jj])
        excess = np.maximum(np.abs(p.e_per_m[srows] - e_new[mv_start[s_owner] + jj]) * seg
                            - e_resolution, 0.0)
        rel = np.maximum(rel, excess / np.maximum(m * seg, 1e-15))
    rel = np.where(seg < p.short_m, 0.0, rel)
    rate = np.maximum.reduceat(rel, s_start)
    src_ok = ~_group_max(src_bad.astype(float), owner, n.size).astype(bool)
    return dict(path=path, ori=ori, rate=rate, src_ok=src_ok, e_new=e_new, mv_start=mv_start,
                mv_owner=m_owner, chord=chord, pts_owner=owner,
                pt_start=pt_start,
                pts=dict(q=q, xyz=xyz, quat=quat, row0=r0, frac=frac, src=src))


def _group_max(values: np.ndarray, owner: np.ndarray, size: int) -> np.ndarray:
    out = np.zeros(size)
    np.maximum.at(out, owner, values)
    return out
