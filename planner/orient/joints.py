"""Joints stage: IK on each run's branch at the chosen tool poses, made continuous along the run
and placed inside the joint limits; the slack says how far each point is inside every limit."""
from __future__ import annotations

import numpy as np

from .. import kinematics as kin
from .runs import group_bounds
from .spin import Limits, center_joints_in_limits, continue_runs, flange_targets, unwrap_groups


def pick_branch_q(qall: np.ndarray, branch: np.ndarray) -> np.ndarray:
    return np.take_along_axis(qall, branch[:, None, None], axis=1)[:, 0, :]


def ik_on_branch(cell, xyz_m: np.ndarray, R: np.ndarray, branch: np.ndarray,
                 chunk: int = 100_000) -> np.ndarray:
    """Joints (N,6) of TCP poses (wobj frame) on the given OPW branch per point; NaN where that
    branch has no solution."""
    out = np.empty((len(xyz_m), 6))
    for a in range(0, len(xyz_m), chunk):
        b = min(len(xyz_m), a + chunk)
        T = flange_targets(cell, xyz_m[a:b], R[a:b])
        out[a:b] = pick_branch_q(kin.ik(cell.robot, T), branch[a:b])
    return out


def finish_joints(q: np.ndarray, group: np.ndarray, lim: Limits) -> np.ndarray:
    """Continuous joints along each run, each run moved by 2*pi*k to sit best inside limits,
    or to continue the run before it where that stays comfortably inside them."""
    q = unwrap_groups(q, group)
    q = center_joints_in_limits(q, group, lim.lower, lim.upper)
    return continue_runs(q, group, lim.lower, lim.upper, np.radians(15.0))


def joint_slack_deg(q: np.ndarray, lim: Limits) -> np.ndarray:
    """(N,7) slack (deg) of the executed joints (no 2*pi equivalents: these values are sent to the
    robot) inside the margin-shrunk limits, joints 1..6 then the wrist (|q5| - margin); -inf where
    the joints are unknown (NaN)."""
    s = np.empty((len(q), 7))
    s[:, :6] = np.minimum(q - lim.lower, lim.upper - q)
    s[:, 6] = np.abs(q[:, 4]) - lim.wrist_rad
    s = np.degrees(s)
    return np.where(np.isfinite(s), s, -np.inf)


def slack_deg(q: np.ndarray, lim: Limits) -> np.ndarray:
    """Smallest slack (deg) of each point over joints and wrist; -inf where NaN."""
    return joint_slack_deg(q, lim).min(axis=1)


def fill_from_neighbours(q: np.ndarray, group: np.ndarray) -> np.ndarray:
    """NaN joints replaced by linear interpolation (by index) between the nearest finite points of
    the same run, held constant past a run's ends; runs with no finite point stay NaN. A warm
    start for the repair, not a solution: it need not satisfy the pose."""
    q = q.copy()
    bad = ~np.isfinite(q).all(axis=1)
    if not bad.any():
        return q
    starts, lengths = group_bounds(group)
    rank = np.repeat(np.arange(len(starts)), lengths).astype(float)
    key = rank * (len(q) + 1.0) + np.arange(len(q))      # keeps interpolation inside each run
    ok = ~bad
    has = np.zeros(len(starts), bool)
    has[np.unique(rank[ok].astype(int))] = True
    fill = bad & has[rank.astype(int)]
    if not ok.any():
        return q
    # per run: clamp beyond the ends of its own finite points (np.interp clamps globally, so
    # interpolate on a key whose runs are far apart and pad each run's end values)
    for j in range(6):
        q[fill, j] = _interp_within(key[fill], key[ok], q[ok, j], rank[fill], rank[ok])
    return q


def _interp_within(x, xp, fp, rx, rp):
    """np.interp whose extrapolation holds each run's own first/last finite value."""
    y = np.interp(x, xp, fp)
    # a point before its run's first finite point, or after its last, took the neighbour run's
    # value: take its own run's end value instead
    first = np.searchsorted(rp, rx, side="left")          # first finite point of the run
    last = np.searchsorted(rp, rx, side="right") - 1
    before = x < xp[np.minimum(first, len(xp) - 1)]
    after = x > xp[np.maximum(last, 0)]
    y = np.where(before, fp[np.minimum(first, len(fp) - 1)], y)
    y = np.where(after, fp[np.maximum(last, 0)], y)
    return y
