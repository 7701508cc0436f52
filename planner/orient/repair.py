"""Repair stage: the joint-space CasADi problem, solved by IPOPT on windows of points.

The fast stages (axis, spin, joints) leave some points unreachable or close to a limit; here the
joints of a window of such points are optimised directly.

Variables are the joints q_i of every point of the window (the branch is the one of the warm
start, kept by the bounds on q5 and by starting there). Constraints: the TCP position equals the
path point, the tool axis stays inside the tilt cone, joints inside the margin-shrunk limits and
|q5| above the wrist margin. Objective: stay near the axis chosen by the axis stage, a smooth axis
per mm of path and small joint steps (which also keeps the spin smooth). The first/last point of a
window can be pinned to its current joints so that consecutive windows join without a kink.

Every point below the margin is tried, however far it is from feasible and whether or not it has
joints at all (NaN: warm start from the run's reachable neighbours, else from a spin sweep on the
run's branch). A window that fails is tried again larger and with more iterations before its
points are left to the next strategy of the search (planner.orient.search).

A long window is first solved on knots: every 4th point (and both ends of every step over 1 mm),
a little inside the limits; the points between take the TCP orientation slerped between their
knots at their own position, by IK on the knots' branch (`densify`). That costs about a quarter
of the full solve, and is kept only where every point passes the same checks as a full solve
(pose exact, inside the cone and the limits) and no joint moves much faster between two points
than its knots move it. Where some points fail, every point of their knot intervals becomes a
knot and the knots are solved again from the last solution (up to _KNOT_ROUNDS times); the
window is solved at every point only when that still fails or the knots grow past _KNOT_SHARE
of it.
"""
from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np


@dataclass(frozen=True)
class RefineWeights:
    axis: float = 1.0          # |z - z_ref|^2 per point
    axis_smooth_mm: float = 1.0  # L^2 |dz|^2 / ds per step (L in mm)
    joint_step: float = 0.05   # |dq|^2 per step (rad^2)


SIZES = (8, 12, 16, 24, 32, 48, 64, 96, 128, 192, 256, 384, 512, 768, 1024)   # window lengths built


class WindowSolver:
    """NLPs built once per (window length, iteration budget) and reused (CasADi building is the
    slow part). A window is padded to the next built length with copies of its last point, which
    do not weigh on the real points (no smoothness coupling to them)."""

    def __init__(self, fk_tcp: ca.Function, weights: RefineWeights = RefineWeights()):
        self.fk = fk_tcp
        self.w = weights
        self._cache: dict[tuple[int, int], ca.Function] = {}

    def _solver(self, n: int, max_iter: int) -> ca.Function:
        key = (n, max_iter)
        if key in self._cache:
            return self._cache[key]
        # the problem is written in MX over a mapped FK (one FK long whatever the window) and
        # expanded to SX when built: the SX Hessian evaluates ~6x faster than the MX one and
        # the expansion of the map costs ~1 s for 256 points, once per window length
        Q = ca.MX.sym("q", 6, n)
        P = ca.MX.sym("p", 3, n)          # target TCP positions (base frame)
        Z = ca.MX.sym("z", 3, n)          # reference tool axes (base frame)
        E = ca.MX.sym("e", max(n - 1, 1))  # per-step axis smoothness weight L^2 / ds
        J = ca.MX.sym("j", max(n - 1, 1))  # per-step joint-step weight
        D = ca.MX.sym("d", 3)             # -wobj z in the base frame
        qs = ca.SX.sym("q1", 6)
        ps, Rs = self.fk(qs)
        pos, z = ca.Function("fkz", [qs], [ps, Rs[:, 2]]).map(n)(Q)
        f = self.w.axis * ca.sumsqr(z - Z)
        if n > 1:
            dz = z[:, 1:] - z[:, :-1]
            f += ca.sum2(ca.sum1(dz * dz) * E[: n - 1].T)
            dq = Q[:, 1:] - Q[:, :-1]
            f += ca.sum2(ca.sum1(dq * dq) * J[: n - 1].T)
        g = ca.vertcat(ca.vec(pos - P), (D.T @ z).T)
        nlp = {"x": ca.vec(Q), "p": ca.vertcat(ca.vec(P), ca.vec(Z), E, J, D), "f": f, "g": g}
        opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
                "ipopt.max_iter": max_iter, "ipopt.tol": 1e-10,
                "ipopt.constr_viol_tol": 1e-11, "ipopt.acceptable_iter": 0,
                "ipopt.bound_relax_factor": 0.0, "ipopt.mu_strategy": "adaptive",
                "expand": True}
        s = ca.nlpsol(f"repair{n}_{max_iter}", "ipopt", nlp, opts)
        self._cache[key] = s
        return s

    def solve(self, q0: np.ndarray, p_target: np.ndarray, z_ref: np.ndarray, ds_mm: np.ndarray,
              down: np.ndarray, cos_tilt: float, lower: np.ndarray, upper: np.ndarray,
              pin_first: bool, pin_last: bool,
              max_iter: int = 100) -> tuple[np.ndarray, bool, str]:
        """One window: q0 (m,6) warm start (finite), targets (m,3), reference axes (m,3), ds (m,).
        Returns the joints, IPOPT's success and its return status."""
        m = len(q0)
        n = next((k for k in SIZES if k >= m), None)
        if n is None:
            raise ValueError(f"window of {m} points is longer than {SIZES[-1]}")
        pad = n - m
        rep = np.concatenate((np.arange(m), np.full(pad, m - 1)))
        s = self._solver(n, max_iter)
        lbx = np.tile(lower, (n, 1))
        ubx = np.tile(upper, (n, 1))
        q0 = q0[rep]
        q0c = np.clip(q0, lbx, ubx)
        if pin_first:
            lbx[0] = ubx[0] = q0[0]
        if pin_last:        # the copies after it stay free: they follow it by the joint steps
            lbx[m - 1] = ubx[m - 1] = q0[m - 1]
        L2 = self.w.axis_smooth_mm ** 2
        E = np.zeros(max(n - 1, 1))
        Jw = np.zeros(max(n - 1, 1))
        if m > 1:
            E[:m - 1] = L2 / np.maximum(ds_mm[1:m], 1e-3)
            Jw[:m - 1] = self.w.joint_step
        Jw[m - 1:] = self.w.joint_step * (n > m)     # the copies follow the last real point
        p = np.concatenate([p_target[rep].ravel(), z_ref[rep].ravel(), E, Jw, down])
        lbg = np.concatenate([np.zeros(3 * n), np.full(n, cos_tilt)])
        ubg = np.concatenate([np.zeros(3 * n), np.full(n, np.inf)])
        r = s(x0=q0c.ravel(), p=p, lbx=lbx.ravel(), ubx=ubx.ravel(), lbg=lbg, ubg=ubg)
        st = s.stats()
        return (np.asarray(r["x"]).reshape(n, 6)[:m], bool(st.get("success", False)),
                str(st.get("return_status", "")))


@dataclass
class RepairCounts:
    points_tried: int = 0       # points inside a window that was solved
    windows: int = 0            # NLP solves (retries with a larger budget included)
    windows_fixed: int = 0
    windows_failed: int = 0     # solves that did not give a pose-exact, in-limit result
    points_fixed: int = 0       # points below the margin before, inside every limit after
    points_left: int = 0        # points still below a limit after the repair

    def add(self, other: "RepairCounts") -> None:
        for k in self.__dataclass_fields__:
            setattr(self, k, getattr(self, k) + getattr(other, k))


@dataclass(frozen=True)
class RepairBudget:
    below_deg: float = 0.5      # repair where the slack is below this (negative: infeasible)
    window: int = 200           # points per window at the first try
    overlap: int = 50
    pad: int = 10               # points added on both sides of a stretch of bad points
    max_iter: int = 300         # IPOPT iterations at the first try (hard windows need 100-200)
    stride: int = 4             # first try of a long window: the NLP on every stride-th point,
                                # the points between by IK on the slerped orientation (1 = off)
    grow: int = 2               # retries of a failed window, each longer (3x the iterations
                                # where the budget ran out)


_SOLVERS: dict = {}     # (robot model, TCP in the last joint frame, weights) -> WindowSolver


def _solver_for(cell, weights: RefineWeights) -> WindowSolver:
    from .. import kinematics as kin
    from ..casadi_kin import fk_function
    tail = kin.tool0_placement(cell.robot) @ np.asarray(cell.tool.tcp, float)
    key = (cell.robot.urdf, tail.tobytes(), weights)
    solver = _SOLVERS.get(key)
    if solver is None:      # NLPs are built once per window length and kept for later blocks
        solver = _SOLVERS[key] = WindowSolver(fk_function(kin.chain(cell.robot), tail), weights)
    return solver


def windows(bad: np.ndarray, group: np.ndarray, window: int, overlap: int,
            pad: int) -> list[tuple[int, int]]:
    """Windows (start, stop) covering the bad points (+pad) inside their group, overlapping."""
    n = len(bad)
    if not bad.any():
        return []
    idx = np.flatnonzero(bad)
    # the padding stays inside the bad point's run: a neighbouring run has nothing to repair
    # there, and the windows of a run depend on that run alone (runs are repaired independently)
    starts = np.flatnonzero(np.concatenate(([True], group[1:] != group[:-1])))
    ends = np.concatenate((starts[1:], [n]))
    k = np.searchsorted(starts, idx, side="right") - 1
    lo = np.maximum(idx - pad, starts[k])
    hi = np.minimum(idx + pad + 1, ends[k])
    d = np.zeros(n + 1, int)
    np.add.at(d, lo, 1)
    np.add.at(d, hi, -1)
    mark = np.cumsum(d[:-1]) > 0
    edges = np.flatnonzero(np.diff(np.concatenate(([0], mark.astype(int), [0]))))
    segs = []
    for a, b in zip(edges[::2], edges[1::2]):
        gb = np.flatnonzero(group[a + 1:b] != group[a:b - 1]) + a + 1
        cuts = [a, *gb.tolist(), b]
        for s0, s1 in zip(cuts[:-1], cuts[1:]):
            if s1 - s0 >= 1:
                segs.append((s0, s1))
    out = []
    for a, b in segs:
        s = a
        while True:
            e = min(b, s + window)
            out.append((s, e))
            if e >= b:
                break
            s = e - overlap
    return out


def warm_start(cell, lim, q: np.ndarray, xyz_m: np.ndarray, axis: np.ndarray,
               group: np.ndarray, branch: np.ndarray) -> np.ndarray:
    """Finite joints everywhere a run has something to start from: NaN points take their run's
    reachable neighbours (interpolated); runs with no joints at all take, point by point, the
    best solution of a spin sweep on their branch (any limit violated), unwrapped along the run."""
    from .. import kinematics as kin
    from .joints import fill_from_neighbours
    from .spin import score_deg, flange_targets, unwrap_groups
    from .axis import tool_rotation
    q = fill_from_neighbours(q, group)
    empty = ~np.isfinite(q).all(axis=1)
    if empty.any():
        idx = np.flatnonzero(empty)
        spins = np.linspace(-np.pi, np.pi, 36, endpoint=False)
        R = tool_rotation(axis[idx], np.broadcast_to(spins, (idx.size, spins.size)))
        T = flange_targets(cell, np.broadcast_to(xyz_m[idx, None, :], (idx.size, spins.size, 3)), R)
        qa = kin.ik(cell.robot, T.reshape(-1, 4, 4)).reshape(idx.size, spins.size, -1, 6)
        qb = np.take_along_axis(qa, branch[idx][:, None, None, None], axis=2)[:, :, 0, :]
        sc = score_deg(qb, lim)                                           # (F, K)
        k = np.argmax(np.where(np.isfinite(sc), sc, -1e9), axis=1)
        pick = qb[np.arange(idx.size), k]
        q[idx] = pick
        q[idx] = unwrap_groups(q[idx], group[idx])
    return q


_KNOT_MIN = 24          # windows shorter than this are solved at every point
_KNOT_STEP_MM = 1.0     # a step longer than this has knots at both ends
_KNOT_SHARE = 0.6       # windows whose knots are more than this share of the points: full solve
_KNOT_INSET_RAD = np.radians(1.0)   # knots solved this far inside the margins
_STEP_GAIN = 2.5        # a densified joint step may be this many times its knot interval's mean
_STEP_SLACK_RAD = np.radians(2.0)   # ... plus this (a joint reversing inside an interval moves more)
_KNOT_ROUNDS = 3        # knot solves of a window, each with the failing intervals at every point


def _knots(ds_mm: np.ndarray, stride: int) -> np.ndarray:
    """Every stride-th point of a window, its ends, and both ends of every step longer than
    _KNOT_STEP_MM (the orientation is slerped between knots: over a long step the joints need
    not move evenly)."""
    m = len(ds_mm)
    long_ = np.flatnonzero(ds_mm > _KNOT_STEP_MM)
    return np.unique(np.concatenate((np.arange(0, m, stride), [m - 1], long_, long_ - 1)))


def steps_too_fast(q: np.ndarray, knots: np.ndarray, s_mm: np.ndarray) -> np.ndarray:
    """(m-1,) bool: steps i -> i+1 of joints densified from knots where a joint moves more than
    _STEP_GAIN times its share of the knot interval's motion, plus _STEP_SLACK_RAD (IK between
    knots can swing the wrist where the knots do not). The share is by arc length, as the
    orientation is slerped (a long step of an interval moves the joints most); by point count
    where the interval has no length."""
    seg = np.clip(np.searchsorted(knots, np.arange(len(q) - 1), side="right") - 1,
                  0, len(knots) - 2)
    move = np.abs(np.diff(q[knots], axis=0))[seg]                    # (m-1, 6)
    span = (s_mm[knots[1:]] - s_mm[knots[:-1]])[seg]
    count = np.diff(knots)[seg]
    ds = np.diff(s_mm)
    share = np.where(span > 1e-9, ds / np.where(span > 1e-9, span, 1.0), 1.0 / count)
    with np.errstate(invalid="ignore"):
        return (np.abs(np.diff(q, axis=0)) > _STEP_GAIN * move * share[:, None]
                + _STEP_SLACK_RAD).any(axis=1)


def densify(robot, tcp: np.ndarray, q_knot: np.ndarray, knots: np.ndarray, s_mm: np.ndarray,
            p_base: np.ndarray) -> np.ndarray:
    """Joints at every point of a window from the NLP's joints at its knots: the TCP orientation
    slerped between the knots by arc length, the position the path point's (so the pose stays
    exact), IK on the knots' branch, each joint the 2*pi turn nearest the joints' linear
    interpolation. NaN where that branch has no solution."""
    from .. import kinematics as kin
    m = len(p_base)
    Tk = kin.fk(robot, q_knot) @ tcp
    quat = kin.matrix_to_quat(Tk[:, :3, :3])
    j = np.clip(np.searchsorted(knots, np.arange(m), side="right") - 1, 0, len(knots) - 2)
    s0, s1 = s_mm[knots[j]], s_mm[knots[j + 1]]
    span = s1 - s0
    f_idx = (np.arange(m) - knots[j]) / np.maximum(knots[j + 1] - knots[j], 1)
    f = np.where(span > 1e-9, (s_mm - s0) / np.where(span > 1e-9, span, 1.0), f_idx)
    f = np.clip(f, 0.0, 1.0)
    T = np.tile(np.eye(4), (m, 1, 1))
    T[:, :3, :3] = kin.quat_to_matrix(kin.slerp(quat[j], quat[j + 1], f))
    T[:, :3, 3] = p_base
    qa = kin.ik(robot, T @ np.linalg.inv(tcp))
    br = kin.branch_of(robot, q_knot)[j]
    q = qa[np.arange(m), br]
    q_lin = (1.0 - f)[:, None] * q_knot[j] + f[:, None] * q_knot[j + 1]
    q = q + 2.0 * np.pi * np.round((q_lin - q) / (2.0 * np.pi))
    q[knots] = q_knot
    return q


def repair(cell, lim, q: np.ndarray, xyz_m: np.ndarray, axis_ref: np.ndarray,
           group: np.ndarray, ds: np.ndarray, branch: np.ndarray, max_tilt_deg: float,
           budget: RepairBudget = RepairBudget(),
           weights: RefineWeights = RefineWeights()) -> tuple[np.ndarray, np.ndarray, RepairCounts]:
    """Joints with every point below the margin re-solved where IPOPT finds a pose-exact,
    in-limit solution. Returns (q, repaired mask, counts); points that stay infeasible keep
    their (possibly NaN) fast-path joints, so the search can try another strategy on them."""
    from .. import kinematics as kin
    from .joints import slack_deg
    counts = RepairCounts()
    sl = slack_deg(q, lim)
    bad = sl < budget.below_deg
    repaired = np.zeros(len(q), bool)
    if not bad.any():
        return q, repaired, counts
    infeasible_before = sl < 0
    robot = cell.robot
    wobj = np.asarray(cell.wobj, float)
    tail_tcp = np.asarray(cell.tool.tcp, float)
    solver = _solver_for(cell, weights)
    p_base = xyz_m @ wobj[:3, :3].T + wobj[:3, 3]
    z_base = axis_ref @ wobj[:3, :3].T
    down = -wobj[:3, 2]
    cos_t = float(np.cos(np.radians(max_tilt_deg)))
    start = warm_start(cell, lim, q, xyz_m, axis_ref, group, branch)
    q = q.copy()
    starts = np.flatnonzero(np.concatenate(([True], group[1:] != group[:-1])))
    g_start = starts[np.searchsorted(starts, np.arange(len(q)), side="right") - 1]
    ends = np.concatenate((starts[1:], [len(q)]))
    g_end = ends[np.searchsorted(starts, np.arange(len(q)), side="right") - 1]
    todo = [(a, b, 0, budget.max_iter)
            for a, b in windows(bad, group, budget.window, budget.overlap, budget.pad)]
    tried = np.zeros(len(q), bool)
    while todo:
        a, b, level, iters = todo.pop(0)
        qa = np.where(np.isfinite(q[a:b]).all(axis=1)[:, None] & (sl[a:b] >= 0)[:, None],
                      q[a:b], start[a:b])
        if not np.isfinite(qa).all():
            counts.windows_failed += 1
            continue
        lower, upper = lim.lower.copy(), lim.upper.copy()
        if np.median(qa[:, 4]) >= 0:        # keep the branch's wrist side
            lower[4] = max(lower[4], lim.wrist_rad)
        else:
            upper[4] = min(upper[4], -lim.wrist_rad)
        # pin a window end to its joints where it joins a feasible neighbour, so windows meet
        # without a kink; tiny windows stay free (pinning would over-constrain them)
        big = b - a >= 3
        pin_first = big and a > g_start[a] and sl[a] >= 0
        pin_last = big and b < g_end[a] and sl[b - 1] >= 0
        lower, upper = lower + 1e-7, upper - 1e-7      # land inside, not on, the bounds
        if np.any(lower > upper):       # the margins leave a joint no range at all
            counts.windows_failed += 1
            continue
        ds_w = ds[a:b].copy()
        ds_w[0] = 0.0
        s_w = np.cumsum(ds_w)
        tried[a:b] = True

        def faults(qn: np.ndarray, knots: np.ndarray | None = None) -> np.ndarray:
            """Points of a candidate that fail a check: joints missing, pose not exact, axis
            outside the cone, a margin worse than before (where it was not already negative),
            or, densified from knots, either end of a step where a joint moves much faster than
            its share of the knots' motion (`steps_too_fast`: IK between knots can swing the
            wrist)."""
            bad = ~np.isfinite(qn).all(axis=1)
            if bad.all():
                return bad
            if knots is not None:
                fast = steps_too_fast(qn, knots, s_w)
                bad[:-1] |= fast
                bad[1:] |= fast
            ok = ~bad
            Tn = kin.fk(robot, qn[ok]) @ tail_tcp
            pos_err = np.linalg.norm(Tn[:, :3, 3] - p_base[a:b][ok], axis=1)
            tilt_ok = Tn[:, :3, 2] @ down >= cos_t - 1e-9
            new_sl = slack_deg(qn[ok], lim)
            bad[ok] = ~((pos_err < 1e-6) & tilt_ok & (new_sl >= np.minimum(sl[a:b][ok], 0.0)))
            return bad

        def commit(qn: np.ndarray) -> None:
            q[a:b] = qn
            sl[a:b] = slack_deg(qn, lim)
            repaired[a:b] = True
            counts.windows_fixed += 1

        m = b - a
        kn = _knots(ds_w, budget.stride) if budget.stride > 1 and level == 0 else None
        if kn is not None and m >= _KNOT_MIN and kn.size <= _KNOT_SHARE * m:
            # the motion is smooth over a few points: the NLP on the knots and IK between them
            # costs a stride-th of the full solve. Where the points between fail a check, their
            # knot intervals are solved at every point and the knots solved again from there;
            # the full solve only where that still fails or stops being cheaper
            # the knots a little inside the limits: between two knots on a bound the joints
            # bow past it by up to a few tenths of a degree
            lo_k, hi_k = lower + _KNOT_INSET_RAD, upper - _KNOT_INSET_RAD
            q_in = np.clip(qa[kn], lo_k, hi_k)
            fixed = False
            for _ in range(_KNOT_ROUNDS):
                if pin_first:
                    q_in[0] = qa[0]
                if pin_last:
                    q_in[-1] = qa[m - 1]
                ds_k = np.concatenate(([0.0], np.diff(s_w[kn])))
                counts.windows += 1
                qk, ok, status = solver.solve(q_in, p_base[a:b][kn], z_base[a:b][kn], ds_k,
                                              down, cos_t + 1e-12, np.minimum(lo_k, hi_k), hi_k,
                                              pin_first, pin_last, max_iter=iters)
                if not ok:
                    break
                qd = densify(robot, tail_tcp, qk, kn, s_w, p_base[a:b])
                bad = faults(qd, kn)
                if not bad.any():
                    commit(qd)
                    fixed = True
                    break
                j = np.unique(np.clip(np.searchsorted(kn, np.flatnonzero(bad), side="right") - 1,
                                      0, kn.size - 2))
                span = np.zeros(m + 1, int)
                np.add.at(span, kn[j], 1)
                np.add.at(span, kn[j + 1] + 1, -1)
                more = np.union1d(kn, np.flatnonzero(np.cumsum(span[:-1]) > 0))
                if more.size == kn.size or more.size > _KNOT_SHARE * m:
                    break
                # warm start: the solved knots where they were, the densified joints between
                qd = np.where(np.isfinite(qd).all(axis=1)[:, None], qd, qa)
                qd[kn] = qk
                kn = more
                q_in = np.clip(qd[kn], lo_k, hi_k)
            if fixed:
                continue
            counts.windows_failed += 1
        counts.windows += 1
        qn, ok, status = solver.solve(qa, p_base[a:b], z_base[a:b], ds_w, down, cos_t + 1e-12,
                              lower, upper, pin_first, pin_last,
                              max_iter=iters)
        if ok and not faults(qn).any():
            commit(qn)
            continue
        counts.windows_failed += 1
        if level < budget.grow:
            # a larger window gives the solver room to bend the motion over a longer stretch
            extra = max(b - a, budget.window // 2)
            a2, b2 = max(g_start[a], a - extra), min(g_end[a], b + extra)
            if b2 - a2 > SIZES[-1]:
                mid = (a + b) // 2
                a2, b2 = max(g_start[a], mid - SIZES[-1] // 2), min(g_end[a], mid + SIZES[-1] // 2)
            # more iterations only help a solve that ran out of them; one that IPOPT found
            # locally infeasible needs the room of the longer window, not a longer search
            more = 3 if status == "Maximum_Iterations_Exceeded" else 1
            todo.insert(0, (a2, b2, level + 1, iters * more))
    counts.points_tried = int(tried.sum())
    counts.points_fixed = int((infeasible_before & (sl >= 0)).sum())
    counts.points_left = int((sl < 0).sum())
    return q, repaired, counts
