"""Chord fit with vertices off the path: the fewest moves whose polyline holds every original
point of a chain within the path tolerance (compiled, numba; planner/refit.py checks and uses it).

A sliced curve's points are not on one smooth curve: they wander by a few hundredths of a mm
(the slicer's rounding, the mesh's facets), so chords whose vertices stay on the original path
(the refit's equal steps) must be short where the points wander away from them. Here each move
goes as far as a straight line can hold the points: from the chain's start (a kept target) the
next vertex is the farthest place along the path (an original point, or a quarter, half or
three quarters along an original segment) where a line from the current vertex holds every point in between, the line
turned about the current vertex into the middle of the points' band (each point's offset over
its distance from the vertex: the centre of their box, per axis), its end at most `reach_m` off
the path (so the written path stays within the tolerance of the original one at its vertices
too). A line also keeps the tool axis the controller interpolates along it within `ori_tol` of
every point's, and every original segment it spans within `rate_tol` of its filament per mm
(with the reduction's allowances for the E rounding and for segments shorter than the path
tolerance). The chain's last vertex is its end (a kept target) as it stands. Greedy, one pass
per chain: linear in the points for the bounded number of points a move spans.

`fit_chains_dp` searches instead of choosing greedily: vertices at the original points and at
places every 1/10 of the length a move needs along the path between, each on the path or half
or all of `reach` outside the curve (the polyline within a band holds longest chords with its
vertices outside and its chords' middles inside), and the polyline of least cost (each move counted at least that length) over lines that
hold the points from one place to a later one, a shortest path in path order. The greedy
takes each move as far as it goes and then meets the chain's end, or a tight spot, with short
ones; the search spreads the length (on a clean 3.2 mm curve at 50 mm/s: 17 moves of 0.9 mm
against the greedy's 18 of 0.83 mm, 1.0 mm the most any polyline within 0.02 mm allows).
Lines are tried from a place only between 0.6 and 4 needed lengths on (nearer where none
holds), until 4 places in a row hold none; a place reached already for no more than a move
adds is not tried again (exact). Linear in the path's length for a bounded move length.

The result per chain: the arc positions of the new inner vertices along the original path and
their positions; the caller gives them joints (their poses' inverse kinematics near the joints
interpolated at that arc position) and checks the polyline again from the poses the joints give.
"""
from __future__ import annotations

import numpy as np
from numba import njit

_SUBSTEPS = 4          # places a move may end at along each original segment
_STOP_AFTER = 2 * _SUBSTEPS   # places past the last line that held, before a move is closed
_TURN_FROM = 0.3       # points nearer the vertex than this share of the line do not turn it
_BAND = 0.97            # share of the tolerance the turn plans with (the rest: across, rounding)


@njit(cache=True, error_model="numpy")
def _slerp_weights(a, b, f):
    """Weights (wa, wb) of unit quaternions a and b in their slerp at f, the shorter way round
    (wb carries the sign that turns b to a's side)."""
    d = a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3]
    s = 1.0
    if d < 0.0:
        s = -1.0
        d = -d
    if d > 1.0:
        d = 1.0
    om = np.arccos(d)
    so = np.sin(om)
    if so < 1e-6:
        wa, wb = 1.0 - f, f
    else:
        wa, wb = np.sin((1.0 - f) * om) / so, np.sin(f * om) / so
    return wa, wb * s


@njit(cache=True, error_model="numpy")
def _slerp1(a, b, f):
    wa, wb = _slerp_weights(a, b, f)
    out = np.empty(4)
    n = 0.0
    for i in range(4):
        out[i] = wa * a[i] + wb * b[i]
        n += out[i] * out[i]
    n = np.sqrt(n)
    for i in range(4):
        out[i] /= n
    return out


@njit(cache=True, error_model="numpy")
def _axis_off(qk, qa, qb, f):
    """Angle between the tool z axis of unit quaternion qk (w, x, y, z) and that of
    slerp(qa, qb, f), in scalars (this runs for every point of every line tried)."""
    wa, wb = _slerp_weights(qa, qb, f)
    w = wa * qa[0] + wb * qb[0]
    x = wa * qa[1] + wb * qb[1]
    y = wa * qa[2] + wb * qb[2]
    z = wa * qa[3] + wb * qb[3]
    n2 = w * w + x * x + y * y + z * z
    za0, za1, za2 = 2 * (x * z + w * y) / n2, 2 * (y * z - w * x) / n2, 1 - 2 * (x * x + y * y) / n2
    zb0 = 2 * (qk[1] * qk[3] + qk[0] * qk[2])
    zb1 = 2 * (qk[2] * qk[3] - qk[0] * qk[1])
    zb2 = 1 - 2 * (qk[1] * qk[1] + qk[2] * qk[2])
    c = za0 * zb0 + za1 * zb1 + za2 * zb2
    return np.arccos(min(1.0, max(-1.0, c)))


@njit(cache=True, error_model="numpy")
def _line_holds(xyz, quat, cs, seg, cum_e, e_per_m, k0, w, qw, sw, r, f, end, mode, tol,
                ori_tol, rate_tol, short_m, e_res, reach, out_w, out_q):
    """Whether a line from vertex w (orientation qw, arc sw, on or after segment k0) to the
    place at fraction f of segment r (r - 1 -> r; `end`: the chain's end, which stays) holds
    the points between them, its end turned (mode 0) as far out as the points allow (away
    from them: on a curve the next line then has the most room), 1: into the middle of what
    they allow, 2: as little as holds them, 3: not at all (the end on the path); its end
    point and orientation go to out_w, out_q."""
    b = xyz[r - 1] + f * (xyz[r] - xyz[r - 1])
    qb = _slerp1(quat[r - 1], quat[r], f)
    s_end = cs[r - 1] + f * seg[r]
    length = np.sqrt(((b - w) ** 2).sum())
    if length < 1e-12:
        return False
    u = (b - w) / length
    wp = b.copy()
    if not end and mode < 3:
        # turn the line about w as little as holds the points: along the direction of the
        # largest offset each point allows an interval of turns (its offset +- most of the
        # tolerance, over its distance from w); the turn nearest zero in all of them (at the
        # farthest line that holds, the intervals leave little choice). Across it, the centre
        e1 = np.zeros(3)
        big = 0.0
        for k in range(k0, r):
            if cs[k] <= sw or cs[k] >= s_end:
                continue
            v0, v1, v2 = xyz[k, 0] - w[0], xyz[k, 1] - w[1], xyz[k, 2] - w[2]
            t = v0 * u[0] + v1 * u[1] + v2 * u[2]
            o0, o1, o2 = v0 - t * u[0], v1 - t * u[1], v2 - t * u[2]
            m = o0 * o0 + o1 * o1 + o2 * o2
            if t >= _TURN_FROM * length and m > big:
                big = m
                sm = np.sqrt(m)
                e1[0], e1[1], e1[2] = o0 / sm, o1 / sm, o2 / sm
        if big > 0.0:
            e2 = np.cross(u, e1)
            lo1, hi1 = -np.inf, np.inf
            lo2, hi2 = np.inf, -np.inf
            band = _BAND * tol
            for k in range(k0, r):
                if cs[k] <= sw or cs[k] >= s_end:
                    continue
                v0, v1, v2 = xyz[k, 0] - w[0], xyz[k, 1] - w[1], xyz[k, 2] - w[2]
                t = v0 * u[0] + v1 * u[1] + v2 * u[2]
                if t < _TURN_FROM * length:
                    continue
                a1 = v0 * e1[0] + v1 * e1[1] + v2 * e1[2]
                a2 = (v0 * e2[0] + v1 * e2[1] + v2 * e2[2]) / t
                lo1 = max(lo1, (a1 - band) / t)
                hi1 = min(hi1, (a1 + band) / t)
                lo2 = min(lo2, a2)
                hi2 = max(hi2, a2)
            lim = reach / length
            lo1, hi1 = max(lo1, -lim), min(hi1, lim)
            if lo1 > hi1:
                d1 = 0.5 * (lo1 + hi1)
            elif mode == 0:
                d1 = hi1
            elif mode == 1:
                d1 = 0.5 * (lo1 + hi1)
            else:
                d1 = min(max(0.0, lo1), hi1)
            shift = length * (d1 * e1 + 0.5 * (lo2 + hi2) * e2)
            n = np.sqrt((shift ** 2).sum())
            if n > reach:
                shift *= reach / n
            wp = b + shift
    if not _holds(xyz, quat, cs, seg, cum_e, e_per_m, k0, w, qw, sw, r, f, wp, qb, s_end, tol,
                  ori_tol, rate_tol, short_m, e_res):
        return False
    out_w[:] = wp
    out_q[:] = qb
    return True


@njit(cache=True, error_model="numpy")
def _holds(xyz, quat, cs, seg, cum_e, e_per_m, k0, w, qw, sw, r, f, wp, qb, s_end, tol,
           ori_tol, rate_tol, short_m, e_res):
    """Whether the line from vertex w (orientation qw, arc sw, on or after segment k0) to wp
    (orientation qb, standing for the place at fraction f of segment r, arc s_end) holds every
    original point between within tol and the tool axis within ori_tol, and every original
    segment it spans within rate_tol of its filament per m."""
    dv = wp - w
    dd = (dv * dv).sum()
    chord = np.sqrt(dd)
    if chord < 1e-12:
        return False
    tol2 = tol * tol
    # the cheap tests first (distance, filament), the tool axis (trigonometry) last
    for k in range(k0, r):
        if cs[k] <= sw or cs[k] >= s_end:
            continue
        if _along(xyz, k, w, dv, dd)[1] > tol2:
            return False
    # filament per m of the line (what the original path lays between its ends) against every
    # original segment it spans
    e0 = cum_e[k0 - 1] + (sw - cs[k0 - 1]) * e_per_m[k0]
    e_end = cum_e[r - 1] + f * seg[r] * e_per_m[r]
    e_new = (e_end - e0) / chord
    for k in range(k0, r + 1):
        if seg[k] < short_m:
            continue
        excess = abs(e_per_m[k] - e_new) * seg[k] - e_res
        if excess > rate_tol * abs(e_new) * seg[k]:
            return False
    for k in range(k0, r):
        if cs[k] <= sw or cs[k] >= s_end:
            continue
        if _axis_off(quat[k], qw, qb, _along(xyz, k, w, dv, dd)[0]) > ori_tol:
            return False
    return True


@njit(cache=True, error_model="numpy")
def _along(xyz, k, w, dv, dd):
    """Point k against the line from w along dv (dd = |dv|^2): the fraction of its nearest
    point on the line (clamped to the line) and its squared distance from it."""
    p0, p1, p2 = xyz[k, 0] - w[0], xyz[k, 1] - w[1], xyz[k, 2] - w[2]
    t = min(1.0, max(0.0, (p0 * dv[0] + p1 * dv[1] + p2 * dv[2]) / dd))
    q0, q1, q2 = p0 - t * dv[0], p1 - t * dv[1], p2 - t * dv[2]
    return t, q0 * q0 + q1 * q1 + q2 * q2


@njit(cache=True, error_model="numpy")
def _next_vertex(xyz, quat, cs, seg, cum_e, e_per_m, k0, z, w, qw, sw, first_mode, tol, ori_tol,
                 rate_tol, short_m, e_res, reach, best_w, best_q):
    """The farthest place a line from vertex w holds the points to (see `_line_holds`): its
    segment and fraction (-1 where none holds), whether it is the chain's end z; its end
    point and orientation go to best_w, best_q."""
    cand_w = np.empty(3)
    cand_q = np.empty(4)
    best_r = -1
    best_f = 0.0
    fails = 0
    for r in range(k0, z + 1):
        for sub in range(1, _SUBSTEPS + 1):
            f = sub / _SUBSTEPS
            s = cs[r - 1] + f * seg[r]
            if s <= sw + 1e-12:
                continue
            end = r == z and sub == _SUBSTEPS
            held = False
            for mode in range(first_mode, 4):
                if _line_holds(xyz, quat, cs, seg, cum_e, e_per_m, k0, w, qw, sw, r, f, end,
                               mode, tol, ori_tol, rate_tol, short_m, e_res, reach, cand_w,
                               cand_q):
                    held = True
                    break
            if held:
                best_r, best_f = r, f
                best_w[:] = cand_w
                best_q[:] = cand_q
                fails = 0
                if end:
                    return best_r, best_f, True
            else:
                fails += 1
                if fails >= _STOP_AFTER:
                    return best_r, best_f, False
    return best_r, best_f, False


@njit(cache=True, error_model="numpy")
def fit_chains(xyz, quat, cs, seg, cum_e, e_per_m, ia, ib, off, tol, ori_tol, rate_tol,
               short_m, e_res, reach, first_mode, out_s, out_xyz, out_count):
    """Greedy off-path chord fit of every chain (original rows ia[c] .. ib[c]), each line's
    end turned by the first of the modes first_mode..3 of `_line_holds` that holds; chain c's
    inner vertices go to out_s (arc position) / out_xyz from off[c] (at most _SUBSTEPS (ib - ia)
    each), their number to out_count[c] (-1: no line held from some vertex). A vertex turned far
    out can leave the next line no room: then that vertex is chosen again with the least turn
    (modes 2, 3), once."""
    w = np.empty(3)
    qw = np.empty(4)
    pw = np.empty(3)                      # the vertex before the last one, to go back to
    pq = np.empty(4)
    best_w = np.empty(3)
    best_q = np.empty(4)
    for c in range(ia.size):
        a, z = ia[c], ib[c]
        base = off[c]
        w[:] = xyz[a]
        qw[:] = quat[a]
        sw = cs[a]
        k0 = a + 1                       # segment the current vertex lies on (or starts)
        ps, pk0 = sw, k0
        pw[:] = w
        pq[:] = qw
        cnt = 0
        ok_chain = True
        went_back = False
        while True:
            r, f, done = _next_vertex(xyz, quat, cs, seg, cum_e, e_per_m, k0, z, w, qw, sw,
                                      first_mode, tol, ori_tol, rate_tol, short_m, e_res, reach,
                                      best_w, best_q)
            if r < 0 and cnt > 0 and not went_back and first_mode < 2:
                cnt -= 1
                w[:] = pw
                qw[:] = pq
                sw, k0 = ps, pk0
                went_back = True
                r, f, done = _next_vertex(xyz, quat, cs, seg, cum_e, e_per_m, k0, z, w, qw, sw,
                                          2, tol, ori_tol, rate_tol, short_m, e_res, reach,
                                          best_w, best_q)
            else:
                went_back = False
            if done:
                break
            if r < 0 or cnt >= _SUBSTEPS * (z - a):
                ok_chain = False
                break
            pw[:] = w
            pq[:] = qw
            ps, pk0 = sw, k0
            out_s[base + cnt] = cs[r - 1] + f * seg[r]
            out_xyz[base + cnt] = best_w
            cnt += 1
            w[:] = best_w
            qw[:] = best_q
            sw = out_s[base + cnt - 1]
            k0 = r if f < 1.0 else r + 1
            if k0 > z:
                ok_chain = False
                break
        out_count[c] = cnt if ok_chain else -1


_DP_PLACES = 10         # places a vertex may take along the path per needed move length
_DP_OFFSETS = np.array([-1.0, -0.5, 0.0])   # ... and across it, x reach (- outside)
_DP_SHORTEST = 0.6      # moves shorter than this share of the needed length only to the end
_DP_LONGEST = 4.0       # ... nor longer than this many (a chain's straight neighbours: 3)
_DP_STOP = 4            # places that hold no line, one after the other, end a vertex's search


@njit(cache=True, error_model="numpy")
def _inward(xyz, a, z, r):
    """Unit direction across the path at segment r (r - 1 -> r) towards the inside of its
    curve: from the middle of the segment to the middle of its neighbours' outer points; on a
    straight stretch the horizontal normal."""
    t = xyz[r] - xyz[r - 1]
    nt = np.sqrt((t * t).sum())
    if nt < 1e-12:
        return np.zeros(3)
    t = t / nt
    rm, rp = max(r - 2, a), min(r + 1, z)
    u = 0.5 * (xyz[rp] + xyz[rm]) - 0.5 * (xyz[r] + xyz[r - 1])
    u = u - (u * t).sum() * t
    nu = np.sqrt((u * u).sum())
    if nu < 1e-12:
        u = np.array([-t[1], t[0], 0.0])
        nu = np.sqrt((u * u).sum())
        if nu < 1e-12:
            return np.zeros(3)
    return u / nu


@njit(cache=True, error_model="numpy")
def _dp_edges(xyz, quat, cs, seg, cum_e, e_per_m, i, pj, O, need, tol, ori_tol, rate_tol,
              short_m, e_res, pos, arc, qn, k0n, rn, fn, ok, cost, pred):
    """Lines from node i to the nodes of place pj: each that holds (`_holds`) and lowers a
    node's cost sets it. Whether any place node is reached at no more than i's cost + need
    (2: a line held, 1: none was tried, the nodes reached for no more already, 0: none held)."""
    got = 1
    for o in range(O):
        j = 1 + pj * O + o
        if not ok[j]:
            continue
        # every move costs at least need: a node already reached for no more than that over
        # i's cost gains nothing from i (exact, and it saves most of the checks)
        if cost[j] <= cost[i] + need:
            continue
        if got == 1:
            got = 0
        if _holds(xyz, quat, cs, seg, cum_e, e_per_m, k0n[i], pos[i], qn[i], arc[i], rn[j],
                  fn[j], pos[j], qn[j], arc[j], tol, ori_tol, rate_tol, short_m, e_res):
            got = 2
            d = pos[j] - pos[i]
            c = cost[i] + max(need, np.sqrt((d * d).sum()))
            if c < cost[j] - 1e-15:
                cost[j] = c
                pred[j] = i
    return got


@njit(cache=True, error_model="numpy")
def _dp_chain(xyz, quat, cs, seg, cum_e, e_per_m, a, z, need, tol, ori_tol, rate_tol, short_m,
              e_res, reach, out_s, out_xyz, base, cap):
    """The polyline of least length-cost (each move counted at least `need`, the length the
    shortest move needs at the feed) from row a to row z whose lines hold the points
    (`_holds`), over vertices at _DP_PLACES places along each original segment and
    _DP_OFFSETS across it: a shortest path over those places in path order, each place's
    best predecessor kept (every line is checked from the exact vertex it starts at). Returns
    the inner vertices' count (-1: no polyline), their arc positions / positions from base."""
    O = _DP_OFFSETS.size
    # places: every original point (a filament rate may change there, and a line cannot
    # span the change) and every need / _DP_PLACES of arc between, in path order
    total = cs[z] - cs[a]
    h = need / _DP_PLACES
    n_u = max(0, int(np.ceil(total / h - 1e-9)) - 1)
    pr = np.empty(n_u + z - a, np.int64)
    pf = np.empty(pr.size)
    ps = np.empty(pr.size)
    P = 0
    u = 1
    for r in range(a + 1, z + 1):
        while u <= n_u and cs[a] + u * h < cs[r] - 1e-6 * h:
            su = cs[a] + u * h
            if su > cs[r - 1] + 1e-6 * h:
                pr[P], ps[P] = r, su
                pf[P] = min(1.0, max(0.0, (su - cs[r - 1]) / max(seg[r], 1e-30)))
                P += 1
            u += 1
        if u <= n_u and cs[a] + u * h < cs[r] + 1e-6 * h:
            u += 1                    # a uniform place on the point itself
        pr[P], pf[P], ps[P] = r, 1.0, cs[r]
        P += 1
    N = 1 + P * O
    pos = np.empty((N, 3))
    arc = np.empty(N)
    qn = np.empty((N, 4))
    k0n = np.empty(N, np.int64)
    rn = np.empty(N, np.int64)
    fn = np.empty(N)
    ok = np.zeros(N, np.bool_)
    pos[0] = xyz[a]
    arc[0] = cs[a]
    qn[0] = quat[a]
    k0n[0] = a + 1
    ok[0] = True
    for p in range(P):
        r, f, s = pr[p], pf[p], ps[p]
        b = xyz[r - 1] + f * (xyz[r] - xyz[r - 1])
        q = _slerp1(quat[r - 1], quat[r], f)
        n = _inward(xyz, a, z, r)
        for o in range(O):
            i = 1 + p * O + o
            off = _DP_OFFSETS[o]
            ok[i] = (p < P - 1 or off == 0.0) and (off == 0.0 or (n * n).sum() > 0.0)
            pos[i] = b + off * reach * n
            arc[i] = s
            qn[i] = q
            k0n[i] = r if f < 1.0 else r + 1
            rn[i] = r
            fn[i] = f
    cost = np.full(N, np.inf)
    pred = np.full(N, -1, np.int64)
    cost[0] = 0.0
    lo = _DP_SHORTEST * need
    for i in range(N):
        if not ok[i] or cost[i] == np.inf:
            continue
        p_i = -1 if i == 0 else (i - 1) // O
        # the places at least lo on (the chain's end at any distance), until _DP_STOP in a
        # row hold no line; where none held, the nearer ones (a corner, a bend too tight)
        fails = 0
        reached = False
        for pj in range(p_i + 1, P):
            d = arc[1 + pj * O] - arc[i]
            if d < lo and pj != P - 1:
                continue
            if d > _DP_LONGEST * need:
                break
            got = _dp_edges(xyz, quat, cs, seg, cum_e, e_per_m, i, pj, O, need, tol, ori_tol,
                            rate_tol, short_m, e_res, pos, arc, qn, k0n, rn, fn, ok, cost, pred)
            if got == 2:
                reached = True
                fails = 0
            elif got == 0:
                fails += 1
                if fails >= _DP_STOP:
                    break
            else:
                reached = True
        if not reached:
            for pj in range(p_i + 1, P):
                if arc[1 + pj * O] - arc[i] >= lo:
                    break
                _dp_edges(xyz, quat, cs, seg, cum_e, e_per_m, i, pj, O, need, tol, ori_tol,
                          rate_tol, short_m, e_res, pos, arc, qn, k0n, rn, fn, ok, cost, pred)
    end = 1 + (P - 1) * O + np.argmin(np.abs(_DP_OFFSETS))
    if cost[end] == np.inf:
        return -1
    cnt = 0
    j = pred[end]
    while j > 0:
        cnt += 1
        j = pred[j]
    if cnt > cap:
        return -1
    j = pred[end]
    k = cnt - 1
    while j > 0:
        out_s[base + k] = arc[j]
        out_xyz[base + k] = pos[j]
        k -= 1
        j = pred[j]
    return cnt


@njit(cache=True, error_model="numpy")
def fit_chains_dp(xyz, quat, cs, seg, cum_e, e_per_m, ia, ib, off, cap, need, tol, ori_tol,
                  rate_tol, short_m, e_res, reach, out_s, out_xyz, out_count):
    """`_dp_chain` on every chain (rows ia[c] .. ib[c], need[c]); inner vertices from off[c]
    (at most cap[c]), their number to out_count[c] (-1: none)."""
    for c in range(ia.size):
        out_count[c] = _dp_chain(xyz, quat, cs, seg, cum_e, e_per_m, ia[c], ib[c], need[c], tol,
                                 ori_tol, rate_tol, short_m, e_res, reach, out_s, out_xyz,
                                 off[c], cap[c])
