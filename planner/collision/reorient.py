"""Per-row tool orientations where no single change clears a stretch of the path: the avoidance's
last step (stage.py). Each row of a stretch may take its own axis (a tilt from vertical at an
azimuth from the local uphill, every spin) or keep its pose; the sequence chosen is the one of
least deviation from the ideal axis and least turning between neighbours, with every changed row
clear of the limit, on the run's IK branch within the joint margins and the tilt cone, and no
step between neighbours turning more than `turn_deg_per_mm` of path (dynamic programming over
the stretch, the stretch's ends kept unchanged unless a run ends there).

On the dome whose rim meets the bed this is what is needed: the rim rows clear only at tilts of
28-40 deg with an axis each row picks for itself (experiments/dome_rim.py), which one change faded
over 8 mm cannot give. The orientations earlier stretches took, in the local frame of the slope,
are tried first (with the way to them from each row's own pose); the grids only where those
leave a row bare: on a dome with rasters 0.5 mm apart that is 9-25 poses a row instead of 3,900.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..kinematics import branch_of, matrix_to_quat
from .poses import between, tilt_deg


@dataclass(frozen=True)
class ReorientOptions:
    tilts_deg: tuple = (15, 20, 25, 27.5, 30, 32.5, 35, 37.5, 40)
    azimuths_deg: tuple = tuple(range(0, 360, 10))
    spins_deg: tuple = tuple(range(0, 360, 30))
    turn_deg_per_mm: float = 15.0       # largest turn between neighbouring rows per mm of path
    turn_free_deg: float = 5.0          # plus this much whatever the distance
    fine_tilts_deg: tuple = tuple(range(25, 41))           # rows the grid above does not clear
    fine_azimuths_deg: tuple = tuple(range(0, 360, 5))     # (and fine_reach rows each side)
    fine_spins_deg: tuple = tuple(range(0, 360, 30))
    fine_reach: int = 2
    max_states: int = 800
    probe_tilts_deg: tuple = (0, 20, 30, 40)
    probe_azimuths_deg: tuple = tuple(range(0, 360, 30))
    probe_spins_deg: tuple = (0, 90, 180, 270)
    hopeless_mm: float = 3.0
    joint_step_deg: float = 30.0        # largest joint step between neighbours
    bridge_fractions: tuple = (1 / 3, 2 / 3)   # of the way from a pose to a warm one


def _candidates(normal: np.ndarray, max_tilt_deg: float, tilts_deg, azimuths_deg,
                spins_deg) -> np.ndarray:
    """(K, M, 3, 3) orientations per row: axes at each tilt and azimuth from the row's uphill
    direction (the horizontal part of -n), each at every spin."""
    from ..cell import tool_rotations       # the cell module loads this package's shapes
    K = len(normal)
    u = -normal * [1.0, 1.0, 0.0]
    flat = np.linalg.norm(u, axis=1) < 1e-6
    u[flat] = [1.0, 0.0, 0.0]
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = np.cross([0.0, 0.0, 1.0], u)
    tilt = np.radians(_cone_tilts(tilts_deg, max_tilt_deg))
    az = np.radians(azimuths_deg)
    T, A = np.meshgrid(tilt, az, indexing="ij")
    T, A = T.ravel(), A.ravel()
    axes = (np.sin(T)[None, :, None] * (np.cos(A)[None, :, None] * u[:, None, :]
                                          + np.sin(A)[None, :, None] * v[:, None, :])
            + np.stack([np.zeros_like(T), np.zeros_like(T), -np.cos(T)], -1)[None])
    Rs = tool_rotations(axes.reshape(-1, 3), np.radians(spins_deg))
    return Rs.reshape(K, len(T) * len(spins_deg), 3, 3)


def _turn_deg(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """(Ma, Mb) rotation angle between every orientation of Ra (Ma, 3, 3) and of Rb."""
    tr = Ra.reshape(len(Ra), 9) @ Rb.reshape(len(Rb), 9).T
    return np.degrees(np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0)))


def measure_states(rows, Rc, skip, own, traj, q, ik, joint_ok, cell, max_tilt_deg, measure):
    """Candidate orientations Rc (K, M, 3, 3) per row measured: per row and state (K, M) quat,
    q, clearance (-inf where the pose is not allowed: no IK on the run's branch within the
    margins, or out of the cone, or `skip`; and for state 0 where `own`, the row's own pose,
    which is not measured). Also the poses measured."""
    K, M = Rc.shape[:2]
    flat = Rc.reshape(-1, 3, 3)
    quat = matrix_to_quat(flat)
    rr = np.repeat(rows, M)
    mine = np.zeros((K, M), bool)
    mine[:, 0] = own
    mine = mine.ravel()
    qn = np.full((K * M, q.shape[1]), np.nan)
    qn[mine] = q[rr[mine]]
    new = ~mine & ~skip.ravel()
    qn[new] = ik(traj.xyz_m[rr[new]], quat[new], q[rr[new]])
    ok = np.isfinite(qn).all(axis=1) & new
    ok[ok] &= tilt_deg(flat[ok]) <= max_tilt_deg + 1e-6
    ok[ok] &= joint_ok(qn[ok])
    ok[ok] &= branch_of(cell.robot, qn[ok]) == traj.branch[rr[ok]]
    c = np.full(K * M, -np.inf)
    idx = np.flatnonzero(ok)
    if idx.size:
        c[idx] = measure(rr[idx], traj.xyz_m[rr[idx]], quat[idx]).distance_m
    return (quat.reshape(K, M, 4), qn.reshape(K, M, -1), c.reshape(K, M)), int(idx.size)



def _clear_states(rows, Rc, keep, traj, q, d, limit_m, ik, joint_ok, cell, measure):
    """Of candidate orientations Rc (K, M, 3, 3) per row (state 0 the row's own pose where
    `keep`), the ones on the run's branch within the margins that clear the limit: per row
    (R, quat, q, clearance, own) of those, and the poses measured."""
    K, M = Rc.shape[:2]
    (quat, qn, c), n = measure_states(rows, Rc, np.zeros((K, M), bool), keep, traj, q, ik,
                                      joint_ok, cell, np.inf, measure)
    flatR, quat, qn, c = Rc.reshape(-1, 3, 3), quat.reshape(K * M, 4), qn.reshape(K * M, -1), \
        c.ravel()
    own = np.zeros((K, M), bool)
    own[:, 0] = keep
    own = own.ravel()
    c[own] = d[np.repeat(rows, M)[own]]
    ok = np.isfinite(c) & np.isfinite(qn).all(axis=1)
    good = (ok & (c >= limit_m - 1e-12)).reshape(K, M)
    out = []
    for k in range(K):
        j = k * M + np.flatnonzero(good[k])
        out.append((flatR[j], quat[j], qn[j], c[j], own[j]))
    return out, n


def local_frames(normal: np.ndarray) -> np.ndarray:
    """(K, 3, 3) per row: columns the local uphill (the horizontal part of -n), the horizontal
    across it, world z. An orientation F^T R found on one row, as F' (F^T R) on another, keeps
    its tilt and its place relative to the slope (the rim of a dome all round)."""
    u = -normal * [1.0, 1.0, 0.0]
    flat = np.linalg.norm(u, axis=1) < 1e-6
    u[flat] = [1.0, 0.0, 0.0]
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = np.cross([0.0, 0.0, 1.0], u)
    return np.stack([u, v, np.broadcast_to([0.0, 0.0, 1.0], u.shape)], axis=-1)


def _merge(states, more, rows_at):
    for k, st in zip(rows_at, more):
        states[k] = tuple(np.concatenate([x, y]) for x, y in zip(states[k], st))


def reorient_stretch(rows: np.ndarray, core: np.ndarray, free_ends: tuple[bool, bool],
                     traj, R: np.ndarray, q: np.ndarray, d: np.ndarray, ideal: np.ndarray,
                     s_mm: np.ndarray, limit_m: float, max_tilt_deg: float, ik, joint_ok, cell,
                     measure, budget: float, o: ReorientOptions = ReorientOptions(),
                     warm: np.ndarray | None = None):
    """One stretch (rows of one run, consecutive; `core` the rows under the limit and between
    them): returns (R (K, 3, 3), quat (K, 4), q (K, 6), d (K,), changed (K,)) for the rows, or None
    where no sequence clears, and the number of poses measured. `warm`: orientations (P, 3, 3)
    in the local frame (`local_frames`) that earlier stretches took; they are tried on every
    row first, and the grids below only on the rows they leave without a clearing pose (all
    rows if no sequence goes through them). A stretch whose grid would measure more than
    `budget` poses is not searched (None, 0)."""
    K = len(rows)
    tried = 0
    states, done = None, np.zeros(K, bool)     # rows the grids were measured on
    if warm is not None and len(warm) and K * len(warm) <= budget:
        Rw = local_frames(traj.normal[rows])[:, None] @ warm[None]
        Rc = np.concatenate([R[rows][:, None], Rw], axis=1)
        states, tried = _clear_states(rows, Rc, np.ones(K, bool), traj, q, d, limit_m, ik,
                                      joint_ok, cell, measure)
        lost = np.flatnonzero([len(st[0]) == 0 for st in states])
        got = None if lost.size else _sequence(states, rows, core, free_ends, ideal, s_mm, o)
        if got is not None:
            return got, tried
        # the way from a row's own pose to them: a third and two thirds of each turn (a
        # stretch's kept end is reached through these)
        if K * len(warm) * len(o.bridge_fractions) + tried <= budget:
            P = len(warm)
            Rb = np.concatenate(
                [between(np.repeat(R[rows], P, 0), Rw.reshape(-1, 3, 3), f).reshape(K, P, 3, 3)
                 for f in o.bridge_fractions], axis=1)
            more, n = _clear_states(rows, Rb, np.zeros(K, bool), traj, q, d, limit_m, ik,
                                    joint_ok, cell, measure)
            tried += n
            _merge(states, more, range(K))
            lost = np.flatnonzero([len(st[0]) == 0 for st in states])
            got = None if lost.size else _sequence(states, rows, core, free_ends, ideal, s_mm, o)
            if got is not None:
                return got, tried
        if lost.size and lost.size * _grid_size(o, max_tilt_deg) + tried <= budget:
            # the grids on the rows the warm poses leave bare (and their neighbours)
            near = np.abs(np.arange(K)[:, None] - lost[None, :]).min(axis=1) <= o.fine_reach
            got, states, n = _search(rows, np.flatnonzero(near), core, free_ends, traj, R, q, d,
                                     ideal, s_mm, limit_m, max_tilt_deg, ik, joint_ok, cell,
                                     measure, o, states)
            tried += n
            done |= near
            if got is not None:
                return got, tried
    # the grids on every row not measured yet, with what is known
    at = np.flatnonzero(~done)
    if not at.size or at.size * _grid_size(o, max_tilt_deg) > budget - tried:
        return None, tried
    got, _, n = _search(rows, at, core, free_ends, traj, R, q, d, ideal, s_mm, limit_m,
                        max_tilt_deg, ik, joint_ok, cell, measure, o, states)
    return got, tried + n


def _cone_tilts(tilts_deg, max_tilt_deg: float) -> list:
    """A grid's tilts inside the cone, and the cone's edge itself (where a lean clears most;
    under a small --max-tilt the only lean left: the grids are in degrees for a 40 deg cone)."""
    inside = [t for t in tilts_deg if t <= max_tilt_deg + 1e-9]
    if np.isfinite(max_tilt_deg) and not any(abs(t - max_tilt_deg) <= 1e-9 for t in inside):
        inside.append(max_tilt_deg)
    return inside


def _grid_size(o: ReorientOptions, max_tilt_deg: float) -> int:
    return len(_cone_tilts(o.tilts_deg, max_tilt_deg)) * len(o.azimuths_deg) * len(o.spins_deg)


def _search(rows, at, core, free_ends, traj, R, q, d, ideal, s_mm, limit_m, max_tilt_deg, ik,
            joint_ok, cell, measure, o, states):
    """The grids on rows[at] (states: what is known on every row already, or None), then the
    sequence; returns (got or None, the states per row, poses measured)."""
    K = len(rows)
    # a quick look first: a row that no probe brings within `hopeless_mm` of the limit is
    # deep in the part or the bed (a heat sink 7 mm inside a propeller's hub): not searched
    c_rows = rows[at][core[at]]
    tried = 0
    if c_rows.size:
        probe = _candidates(traj.normal[c_rows], max_tilt_deg, o.probe_tilts_deg,
                            o.probe_azimuths_deg, o.probe_spins_deg)
        seen, tried = _clear_states(c_rows, probe, np.zeros(len(c_rows), bool), traj, q, d,
                                    limit_m - o.hopeless_mm * 1e-3, ik, joint_ok, cell, measure)
        if any(len(st[0]) == 0 for st in seen):
            return None, states, tried
    cand = _candidates(traj.normal[rows[at]], max_tilt_deg, o.tilts_deg, o.azimuths_deg,
                       o.spins_deg)
    if states is None:      # state 0: keep the pose
        Rc = np.concatenate([R[rows][:, None], cand], axis=1)
        states, n = _clear_states(rows, Rc, np.ones(K, bool), traj, q, d, limit_m, ik, joint_ok,
                                  cell, measure)
    else:
        states = list(states)
        more, n = _clear_states(rows[at], cand, np.zeros(len(at), bool), traj, q, d, limit_m,
                                ik, joint_ok, cell, measure)
        _merge(states, more, at)
    tried += n
    # rows the grid does not clear: a finer grid near the cone's edge, where the rim clears
    lost = np.flatnonzero([len(st[0]) == 0 for st in states])
    # and their neighbours, so the sequence has states to pass through
    if lost.size:
        lost = np.flatnonzero(np.abs(np.arange(K)[:, None] - lost[None, :]).min(axis=1)
                              <= o.fine_reach)
        fine = _candidates(traj.normal[rows[lost]], max_tilt_deg, o.fine_tilts_deg,
                           o.fine_azimuths_deg, o.fine_spins_deg)
        more, n = _clear_states(rows[lost], fine, np.zeros(lost.size, bool), traj, q, d, limit_m,
                                ik, joint_ok, cell, measure)
        tried += n
        _merge(states, more, lost)
    return _sequence(states, rows, core, free_ends, ideal, s_mm, o), states, tried


def least_cost_path(node: list, step) -> np.ndarray | None:
    """Dynamic programming along rows: node[k] (M_k,) the cost of each state of row k, step(k)
    (M_{k-1}, M_k) the cost of going from row k-1's states to row k's (inf: not allowed). The
    state per row of least total cost, or None when every sequence is refused."""
    cost = node[0]
    back = []
    for k in range(1, len(node)):
        total = cost[:, None] + step(k)
        arg = np.argmin(total, axis=0)
        back.append(arg)
        cost = total[arg, np.arange(total.shape[1])] + node[k]
        if not np.isfinite(cost).any():
            return None
    pick = np.zeros(len(node), np.int64)
    pick[-1] = int(np.argmin(cost))
    for k in range(len(node) - 1, 0, -1):
        pick[k - 1] = back[k - 1][pick[k]]
    return pick


def _sequence(states, rows, core, free_ends, ideal, s_mm, o: ReorientOptions):
    """The DP over the clearing states of every row: (R, quat, q, d, changed) or None."""
    K = len(rows)
    states = list(states)
    # the stretch's ends keep their pose unless a run ends there
    for k, free in ((0, free_ends[0]), (K - 1, free_ends[1])):
        if not free and not core[k]:
            own = states[k][4]
            states[k] = tuple(x[own] for x in states[k])
    if any(len(st[0]) == 0 for st in states):
        return None
    dev = [np.degrees(np.arccos(np.clip(st[0][:, :, 2] @ ideal[r], -1.0, 1.0)))
           for st, r in zip(states, rows)]
    # the sequence's pairwise tables stay small: per row the states nearest the ideal axis and
    # those of most clearance, max_states in all
    for k in range(K):
        if len(dev[k]) > o.max_states:
            h = o.max_states // 2
            keep = np.union1d(np.argsort(dev[k], kind="stable")[:h],
                              np.argsort(-states[k][3], kind="stable")[:h])
            states[k] = tuple(x[keep] for x in states[k])
            dev[k] = dev[k][keep]

    def step(k):
        a, b = states[k - 1], states[k]
        turn = _turn_deg(a[0], b[0])
        reach = o.turn_free_deg + o.turn_deg_per_mm * max(s_mm[rows[k]] - s_mm[rows[k - 1]], 0.0)
        jump = np.degrees(np.abs(a[2][:, None, :] - b[2][None, :, :]).max(axis=2))
        return np.where((turn <= reach) & (jump <= o.joint_step_deg), turn * turn, np.inf)
    pick = least_cost_path(dev, step)
    if pick is None:
        return None
    out = [np.stack([st[f][j] for st, j in zip(states, pick)]) for f in range(5)]
    return out[0], out[1], out[2], out[3], ~out[4]
