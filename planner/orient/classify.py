"""Classify stage: for every point the plan cannot execute, the constraint that really binds.

Two questions per failing point. Could the robot reach it on its own, within every limit, with
some tool axis inside the cone, some spin and some branch (`alone_reachable`)? And what fails:
for a point that is reachable alone, the constraint the run's motion violates there (read from
the executed joints); for one that is not, the constraint of its best candidate pose, or `out of
reach` when no axis reaches the point at all, or `tilt limit` when only an axis outside the cone
does.
"""
from __future__ import annotations

import numpy as np

from .. import kinematics as kin
from ..trajectory import REACH_BRANCH, REACH_POSITION, REACH_TILT, REACH_WRIST, joint_limit_code
from .axis import axis_from_tilt_vector, tilt_vector, tool_rotation
from .spin import Limits, flange_targets, joint_slack, score_deg

N_SPINS = 12
N_AZIMUTHS = 8


def _ring(tilt_rad: float, n: int) -> np.ndarray:
    az = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.stack([tilt_rad * np.cos(az), tilt_rad * np.sin(az)], 1)


def candidate_axes(planned: np.ndarray, dstar: np.ndarray, tilts_rad: list[float]) -> np.ndarray:
    """(F, A, 3): the planned axis, the wanted axis clipped to the largest tilt, vertical, and a
    ring of axes at each tilt."""
    F = len(planned)
    tmax = max(tilts_rad)
    p = tilt_vector(dstar)
    r = np.hypot(p[:, 0], p[:, 1])
    p = p * np.minimum(1.0, tmax / np.maximum(r, 1e-12))[:, None]
    own = [planned, axis_from_tilt_vector(p), np.tile([0.0, 0.0, -1.0], (F, 1))]
    rings = [axis_from_tilt_vector(_ring(t, N_AZIMUTHS)) for t in tilts_rad if t > 0]
    ring = np.concatenate(rings) if rings else np.zeros((0, 3))
    return np.concatenate([np.stack(own, 1), np.broadcast_to(ring, (F,) + ring.shape)], axis=1)


def _solutions(cell, xyz_m: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """IK (F, A, K, 8, 6) of every candidate axis and spin."""
    F, A = axes.shape[:2]
    spins = np.linspace(-np.pi, np.pi, N_SPINS, endpoint=False)
    R = tool_rotation(axes.reshape(-1, 3), np.broadcast_to(spins, (F * A, N_SPINS)))
    P = np.broadcast_to(xyz_m[:, None, None, :], (F, A, N_SPINS, 3)).reshape(-1, N_SPINS, 3)
    T = flange_targets(cell, P, R)
    return kin.ik(cell.robot, T.reshape(-1, 4, 4)).reshape(F, A, N_SPINS, -1, 6)


def binding_code(q: np.ndarray, lim: Limits, equivalents: bool) -> np.ndarray:
    """REACH_* code of the constraint with the least slack at finite joints q (K,6)."""
    js = joint_slack(q, lim) if equivalents else np.minimum(q - lim.lower, lim.upper - q)
    s = np.concatenate([js, (np.abs(q[:, 4]) - lim.wrist_rad)[:, None]], axis=1)
    j = np.argmin(s, axis=1)
    # |q5| held away from zero pushes J5 against its own limit: where both fail about equally,
    # the wrist margin is what binds
    wrist = (j == 6) | ((s[:, 6] < 0) & (s[:, 6] <= s.min(axis=1) + np.radians(1.0)))
    return np.where(wrist, REACH_WRIST, joint_limit_code(np.minimum(j, 5))).astype(np.int8)


def beyond_reach(cell, xyz_m: np.ndarray) -> np.ndarray:
    """TCP points (wobj frame) farther from the J2 height on the J1 axis than the arm, wrist and
    tool can stretch in any pose (a triangle-inequality bound on the OPW chain)."""
    r = cell.robot
    tcp = np.linalg.norm(np.asarray(cell.tool.tcp, float)[:3, 3])
    reach = np.hypot(r.a1, r.b) + r.c2 + np.hypot(r.c3, r.a2) + r.c4 + tcp
    w = np.asarray(cell.wobj, float)
    p = xyz_m @ w[:3, :3].T + w[:3, 3]
    return np.linalg.norm(p - [0.0, 0.0, r.c1], axis=1) > reach * (1 + 1e-9)


def classify(cell, lim: Limits, xyz_m: np.ndarray, q: np.ndarray, axis: np.ndarray,
             dstar: np.ndarray, branch: np.ndarray, max_tilt_deg: float,
             chunk: int = 500) -> tuple[np.ndarray, np.ndarray]:
    """(codes int8, alone_reachable bool) for the failing points given (all arrays (F, ...))."""
    F = len(xyz_m)
    codes = np.zeros(F, np.int8)
    alone = np.zeros(F, bool)
    far = beyond_reach(cell, xyz_m)
    if far.any():       # certainly out of reach: no IK sweep needed to say so
        codes[far] = REACH_POSITION
        near = np.flatnonzero(~far)
        if near.size:
            codes[near], alone[near] = classify(cell, lim, xyz_m[near], q[near], axis[near],
                                                dstar[near], branch[near], max_tilt_deg, chunk)
        return codes, alone
    tmax = np.radians(max_tilt_deg)
    wide = [t for t in (tmax + np.radians(15), tmax + np.radians(30), np.radians(85)) if t > tmax]
    for a in range(0, F, chunk):
        b = min(F, a + chunk)
        sl = slice(a, b)
        f = b - a
        axes = candidate_axes(axis[sl], dstar[sl], [tmax / 2, tmax])
        # the planned, wanted and vertical axes first: most points are decided by them, and
        # only the rest pays for the rings
        sol = np.full(axes.shape[:2] + (N_SPINS, 8, 6), np.nan)
        sol[:, :3] = _solutions(cell, xyz_m[sl], axes[:, :3])
        und = np.flatnonzero(~(score_deg(sol[:, :3], lim) >= 0).reshape(f, -1).any(axis=1))
        if und.size:
            sol[und, 3:] = _solutions(cell, xyz_m[sl][und], axes[und, 3:])
        sc = score_deg(sol, lim)                                          # (f, A, K, 8)
        flat = sc.reshape(f, -1)
        ok = (flat >= 0).any(axis=1)
        alone[sl] = ok
        finite = np.isfinite(flat).any(axis=1)
        c = np.zeros(f, np.int8)
        # not reachable alone: out of reach, tilt limit, or the best candidate's constraint
        no = np.flatnonzero(~ok)
        if no.size:
            solw = _solutions(cell, xyz_m[sl][no], candidate_axes(axis[sl][no], dstar[sl][no],
                                                                  wide))[:, 3:]   # rings only
            scw = score_deg(solw, lim).reshape(no.size, -1)
            finite_w = np.isfinite(scw).any(axis=1)
            c[no] = np.where(finite[no] | finite_w, 0, REACH_POSITION)
            c[no[(scw >= 0).any(axis=1) & (c[no] == 0)]] = REACH_TILT
            rest = c[no] == 0
            for cand, cs, use in ((sol[no], flat[no], rest & finite[no]),
                                  (solw, scw, rest & ~finite[no])):
                pick = np.flatnonzero(use)
                if pick.size:
                    best = np.argmax(np.where(np.isfinite(cs[pick]), cs[pick], -1e9), axis=1)
                    qs = cand[pick].reshape(pick.size, -1, 6)[np.arange(pick.size), best]
                    c[no[pick]] = binding_code(qs, lim, equivalents=True)
        # reachable alone: what the run's own motion violates here
        yes = np.flatnonzero(ok)
        if yes.size:
            qe = q[sl][yes]
            fin = np.isfinite(qe).all(axis=1)
            c[yes[fin]] = binding_code(qe[fin], lim, equivalents=False)
            nan = yes[~fin]
            if nan.size:
                # the planned pose has no joints on the run's branch: the constraint of the best
                # spin of the planned axis on that branch, or a branch change if it has none
                own = sol[nan][:, 0, :, :, :]                             # (k, K, 8, 6)
                ob = np.take_along_axis(own, branch[sl][nan][:, None, None, None], 2)[:, :, 0]
                so = score_deg(ob, lim)
                k = np.argmax(np.where(np.isfinite(so), so, -1e9), axis=1)
                qb = ob[np.arange(nan.size), k]
                has = np.isfinite(qb).all(axis=1)
                cc = np.full(nan.size, REACH_BRANCH, np.int8)
                cc[has] = binding_code(qb[has], lim, equivalents=True)
                c[nan] = cc
        codes[sl] = c
    return codes, alone
