"""The collision stage, between orientation and timing: clearance of every pose to the part printed
so far and the bed, and avoidance where it is under `--clearance`: first another spin about the
tool axis, then the axis leaned back toward vertical or toward the normal inside the tilt cone;
each change fades in and out along the run so the joints move smoothly. Rows nothing clears are
marked REACH_COLLISION (the plan is infeasible, exit 3) with what would touch what.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from ..errors import InputError
from ..kinematics import branch_of, matrix_to_quat, quat_to_matrix
from ..trajectory import REACH_COLLISION, REACH_OK, Trajectory
from .clearance import AGAINST_BED, Clearance, ToolShapes, clearance
from .part import Beads, TimeForest, bead_samples
from .shapes import without_tip


@dataclass(frozen=True)
class CollisionOptions:
    # off by default until the check is fast enough for big files (README "Collision-aware
    # printing": about 1 ms per point, 30 ms with avoidance); `nps plan --collision` turns it on
    enabled: bool = False
    clearance_mm: float = 1.0           # smallest allowed distance tool to part / bed (0: contact ok)
    tip_exclude_mm: float = 1.5         # the nozzle within this of the tip may touch its bead
    cap_mm: float | None = None         # distances to the part above this are reported as this
                                        # (None: clearance + 1 mm; larger costs time)
    sample_mm: float = 1.0              # bead samples along the path
    ramp_mm: float = 8.0                # path length over which an avoidance fades in and out
    spins_deg: tuple = (30, -30, 60, -60, 90, -90, 120, -120, 150, -150, 180)
    leans: tuple = (0.15, 0.3, 0.45, 0.6, 0.8, 1.0)   # fractions of the way to vertical, then
                                                      # to the normal (each with a few spins)
    lean_spins_deg: tuple = (0, 45, -45, 90, -90)

    @property
    def cap(self) -> float:
        return self.clearance_mm + 1.0 if self.cap_mm is None else self.cap_mm

    def validate(self) -> None:
        if not 0 <= self.clearance_mm < 50:
            raise InputError(f"--clearance must be a number of mm in [0, 50), "
                             f"not {self.clearance_mm}")
        if not self.clearance_mm < self.cap:
            raise InputError("the clearance cap must exceed --clearance")


@dataclass
class CollisionReport:
    enabled: bool
    clearance_mm: float
    cap_mm: float
    min_clearance_mm: float | None = None
    p1_clearance_mm: float | None = None
    rows_under_clearance: int = 0        # rows of the final trajectory under the limit
    rows_checked: int = 0
    points_moved: int = 0                # extrusion points whose pose avoidance changed
    moved_by_spin: int = 0
    moved_by_lean: int = 0
    extra_deviation_mean_deg: float = 0.0   # moved points: added angle from the ideal axis -n
    extra_deviation_max_deg: float = 0.0
    under_before_mm: dict = field(default_factory=dict)   # min clearance before avoidance
    unresolved: list = field(default_factory=list)        # unreachable-style dicts
    travel_lift_mm: float | None = None
    per_layer_min_mm: list = field(default_factory=list)
    stage_s: dict = field(default_factory=dict)

    @property
    def unresolved_count(self) -> int:
        return len(self.unresolved)


def tool_shapes(cell, opts: CollisionOptions) -> ToolShapes:
    prims = tuple(cell.tool.collision)
    return ToolShapes(whole=prims, printing=without_tip(prims, opts.tip_exclude_mm * 1e-3))


def printing_rows(traj: Trajectory) -> np.ndarray:
    """Rows where the nozzle lays or is about to lay a bead: the tip slice may touch the bead.
    So does a standstill at a bead's end or start (the G-code's retract / prime there)."""
    from ..retract import standing_rows
    stand = standing_rows(traj)
    p = traj.extrude | stand
    p[:-1] |= traj.extrude[1:] | stand[1:]
    return p


def _groups(traj: Trajectory) -> np.ndarray:
    """Run of every row; a run's start point (a travel end) belongs to the run it starts."""
    g = traj.run.astype(np.int64).copy()
    start = (g < 0)
    start[:-1] &= traj.run[1:] >= 0
    start[-1] = False
    g[:-1][start[:-1]] = traj.run[1:][start[:-1]]
    return g


def _path_mm(traj: Trajectory, group: np.ndarray) -> np.ndarray:
    """Arc length along each group (mm), restarting per group."""
    step = np.zeros(len(traj))
    step[1:] = np.linalg.norm(np.diff(traj.xyz_m, axis=0), axis=1) * 1e3
    same = np.zeros(len(traj), bool)
    same[1:] = group[1:] == group[:-1]
    step[~same] = 0.0
    s = np.cumsum(step)
    first = np.maximum.accumulate(np.where(~same, np.arange(len(s)), 0))
    return s - s[first]


def _rotate_about(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotation matrices (K, 3, 3) by angle (K,) about unit axes (K, 3) (Rodrigues)."""
    a = axis / np.maximum(np.linalg.norm(axis, axis=1, keepdims=True), 1e-15)
    c, s = np.cos(angle)[:, None, None], np.sin(angle)[:, None, None]
    K = np.zeros((len(a), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -a[:, 2], a[:, 1], -a[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = a[:, 2], -a[:, 1], a[:, 0]
    return np.eye(3) + s * K + (1 - c) * (K @ K)


def _toward(R: np.ndarray, target: np.ndarray, frac: np.ndarray) -> np.ndarray:
    """R with its z axis turned `frac` (K,) of the way to `target` (K, 3) by the smallest turn."""
    z = R[:, :, 2]
    axis = np.cross(z, target)
    ang = np.arctan2(np.linalg.norm(axis, axis=1), np.einsum("ij,ij->i", z, target))
    axis = np.where(np.linalg.norm(axis, axis=1, keepdims=True) > 1e-12, axis, [1.0, 0.0, 0.0])
    return _rotate_about(axis, ang * frac) @ R


def _tilt_deg(R: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip(-R[:, 2, 2], -1, 1)))


def _window(rows_bad: np.ndarray, group: np.ndarray, s_mm: np.ndarray, ramp_mm: float):
    """Segments of consecutive bad rows in one group, merged where their ramps meet: per segment
    (first, last) bad row and the fade weight of every row of the group near it."""
    if rows_bad.size == 0:
        return []
    cut = np.flatnonzero((np.diff(rows_bad) > 1) | (np.diff(group[rows_bad]) != 0)) + 1
    segs = [(int(a[0]), int(a[-1])) for a in np.split(rows_bad, cut)]
    merged = [list(segs[0])]
    for a, b in segs[1:]:
        pa, pb = merged[-1]
        if group[a] == group[pb] and s_mm[a] - s_mm[pb] <= 2 * ramp_mm:
            merged[-1][1] = b
        else:
            merged.append([a, b])
    return merged


def _weights(seg, group, s_mm, ramp_mm):
    a, b = seg
    g = group[a]
    lo = a
    while lo > 0 and group[lo - 1] == g and s_mm[a] - s_mm[lo - 1] <= ramp_mm:
        lo -= 1
    hi = b
    while hi + 1 < len(group) and group[hi + 1] == g and s_mm[hi + 1] - s_mm[b] <= ramp_mm:
        hi += 1
    rows = np.arange(lo, hi + 1)
    d = np.where(rows < a, s_mm[a] - s_mm[rows], np.where(rows > b, s_mm[rows] - s_mm[b], 0.0))
    w = 0.5 * (1 + np.cos(np.pi * np.clip(d / max(ramp_mm, 1e-9), 0, 1)))  # smooth fade
    return rows, w


def check_and_avoid(traj: Trajectory, cell, opts: CollisionOptions, ik, max_tilt_deg: float,
                    joint_ok) -> tuple[Trajectory, CollisionReport, Clearance]:
    """Clearance of every pose of the orientation stage's trajectory and avoidance below the
    limit. `ik(xyz_m, quat, q_near) -> q` re-solves on q_near's branch (NaN where none);
    `joint_ok(q) -> bool (K,)` says whether joints keep the margins."""
    opts.validate()
    t0 = time.perf_counter()
    rep = CollisionReport(enabled=opts.enabled, clearance_mm=opts.clearance_mm,
                          cap_mm=opts.cap)
    if not opts.enabled or not cell.tool.collision:
        return traj, rep, None
    shapes = tool_shapes(cell, opts)
    beads = bead_samples(traj, opts.sample_mm)
    forest = TimeForest(beads)
    rows_all = np.arange(len(traj))
    printing = printing_rows(traj)
    cap, limit = opts.cap * 1e-3, opts.clearance_mm * 1e-3

    def measure(rows, xyz, quat):
        return clearance(xyz, quat, rows, printing[rows], shapes, beads, forest, cap)

    before = measure(rows_all, traj.xyz_m, traj.quat_wxyz)
    rep.stage_s["check"] = time.perf_counter() - t0
    t = time.perf_counter()
    d = before.distance_m.copy()
    fine = traj.unreachable == REACH_OK
    bad = np.flatnonzero((d < limit - 1e-12) & fine)
    rep.under_before_mm = {"rows": int(bad.size),
                           "min": float(d.min() * 1e3) if len(d) else None}
    R = quat_to_matrix(traj.quat_wxyz).reshape(-1, 3, 3)
    q = traj.q_rad.copy()
    quat = traj.quat_wxyz.copy()
    moved_spin = np.zeros(len(traj), bool)
    moved_lean = np.zeros(len(traj), bool)
    unresolved_rows = []
    group = _groups(traj)
    s_mm = _path_mm(traj, group)
    vertical = np.array([0.0, 0.0, -1.0])
    # ideal axis: -n clipped into the cone (along the great circle toward vertical)
    ideal = -traj.normal
    tilt_ideal = np.degrees(np.arccos(np.clip(-ideal[:, 2], -1, 1)))
    over = tilt_ideal > max_tilt_deg
    if over.any():
        Rt = np.broadcast_to(np.eye(3), (int(over.sum()), 3, 3)).copy()
        Rt[:, :, 2] = ideal[over]
        back = (tilt_ideal[over] - max_tilt_deg) / np.maximum(tilt_ideal[over], 1e-9)
        ideal[over] = _toward(Rt, np.broadcast_to(vertical, (int(over.sum()), 3)), back)[:, :, 2]

    candidates = [("spin", 0.0, np.radians(a)) for a in opts.spins_deg]
    candidates += [(kind, f, np.radians(a)) for kind in ("vertical", "normal") for f in opts.leans
                   for a in opts.lean_spins_deg]
    pending = []
    for seg in _window(bad, group, s_mm, opts.ramp_mm):
        rows, w = _weights(seg, group, s_mm, opts.ramp_mm)
        pending.append((seg, rows, w))
    for kind, amount, spin in candidates:
        if not pending:
            break
        rows = np.concatenate([p[1] for p in pending])
        w = np.concatenate([p[2] for p in pending])
        sid = np.repeat(np.arange(len(pending)), [len(p[1]) for p in pending])
        core = np.concatenate([(p[1] >= p[0][0]) & (p[1] <= p[0][1]) for p in pending])
        Rr = R[rows]
        Rn = Rr @ _rotate_about(np.broadcast_to([0.0, 0.0, 1.0], (len(rows), 3)), spin * w)
        if kind != "spin":
            target = np.broadcast_to(vertical, (len(rows), 3)) if kind == "vertical" \
                else ideal[rows]
            Rn = _toward(Rn, target, amount * w)
        qn_quat = matrix_to_quat(Rn)
        qn = ik(traj.xyz_m[rows], qn_quat, q[rows])
        ok = np.isfinite(qn).all(axis=1) & (_tilt_deg(Rn) <= max_tilt_deg + 1e-6)
        ok[ok] &= joint_ok(qn[ok])
        ok[ok] &= branch_of(cell.robot, qn[ok]) == traj.branch[rows[ok]]
        # joints stay continuous along the run (no wrap-around between neighbours)
        step = np.zeros(len(rows))
        same = np.zeros(len(rows), bool)
        same[1:] = sid[1:] == sid[:-1]
        step[1:] = np.degrees(np.nan_to_num(np.abs(np.diff(qn, axis=0)), nan=1e9)).max(axis=1)
        ok &= ~(same & (step > 20.0))
        c = measure(rows, traj.xyz_m[rows], qn_quat).distance_m
        ok &= c >= np.minimum(limit, d[rows]) - 1e-12
        ok &= ~core | (c >= limit - 1e-12)
        seg_ok = np.ones(len(pending), bool)
        np.logical_and.at(seg_ok, sid, ok)
        take = seg_ok[sid]
        r = rows[take]
        R[r], quat[r], q[r], d[r] = Rn[take], qn_quat[take], qn[take], c[take]
        (moved_spin if kind == "spin" else moved_lean)[r[w[take] > 0]] = True
        pending = [p for p, good in zip(pending, seg_ok) if not good]
    for seg, rows, _ in pending:
        core = rows[(rows >= seg[0]) & (rows <= seg[1])]
        unresolved_rows.extend(int(x) for x in core[d[core] < limit - 1e-12])
    rep.stage_s["avoid"] = time.perf_counter() - t
    code = traj.unreachable.copy()
    if unresolved_rows:
        code[np.array(unresolved_rows)] = REACH_COLLISION
    moved = moved_spin | moved_lean
    axis_old = quat_to_matrix(traj.quat_wxyz).reshape(-1, 3, 3)[:, :, 2]
    dev_old = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", axis_old, -traj.normal), -1, 1)))
    dev_new = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", R[:, :, 2], -traj.normal), -1, 1)))
    extra = (dev_new - dev_old)[moved]
    rep.points_moved = int(moved.sum())
    rep.moved_by_spin = int((moved_spin & ~moved_lean).sum())
    rep.moved_by_lean = int(moved_lean.sum())
    if extra.size:
        rep.extra_deviation_mean_deg = float(extra.mean())
        rep.extra_deviation_max_deg = float(extra.max())
    out = replace(traj, quat_wxyz=quat, q_rad=q, tilt_deg=_tilt_deg(R), unreachable=code)
    after = measure(rows_all, out.xyz_m, out.quat_wxyz) if moved.any() else before
    names = shapes.names
    rep.unresolved = [{"index": int(i), "layer": int(traj.layer[i]),
                       "xyz_mm": [float(v) for v in traj.xyz_m[i] * 1e3],
                       "reason": "collision", "clearance_mm": float(after.distance_m[i] * 1e3),
                       "what": after.describe(int(i), names)}
                      for i in unresolved_rows[:10_000]]
    return out, rep, after


def final_clearance(traj: Trajectory, cell, opts: CollisionOptions) -> Clearance | None:
    """Clearance of every row of the timed trajectory (travel rows with the whole tool)."""
    if not opts.enabled or not cell.tool.collision:
        return None
    shapes = tool_shapes(cell, opts)
    beads = bead_samples(traj, opts.sample_mm)
    return clearance(traj.xyz_m, traj.quat_wxyz, np.arange(len(traj)), printing_rows(traj),
                     shapes, beads, TimeForest(beads), opts.cap * 1e-3)


def summarise(rep: CollisionReport, traj: Trajectory, c: Clearance | None) -> None:
    """Fill the report's figures over the final trajectory's clearance."""
    if c is None:
        return
    d = c.distance_m * 1e3
    rep.rows_checked = int(len(d))
    if len(d):
        rep.min_clearance_mm = float(d.min())
        rep.p1_clearance_mm = float(np.percentile(d, 1))
    rep.rows_under_clearance = int((d < rep.clearance_mm - 1e-9).sum())
    layers = traj.layer
    if len(d) and (layers >= 0).any():
        L = int(layers.max()) + 1
        m = np.full(L, np.inf)
        np.minimum.at(m, layers[layers >= 0], d[layers >= 0])
        rep.per_layer_min_mm = [None if not np.isfinite(v) else round(float(v), 3) for v in m]
