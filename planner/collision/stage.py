"""The collision stage, between orientation and timing: clearance of every pose to the part printed
so far and the bed, and avoidance where it is under `--clearance`: first another spin about the
tool axis, then the axis leaned back toward vertical or toward the normal inside the tilt cone;
each change fades in and out along the run so the joints move smoothly; where no single change
clears a stretch, each row takes its own orientation (reorient.py). Rows nothing clears are
marked REACH_COLLISION (the plan is infeasible, exit 3) with what would touch what, in the
least close plan the fallbacks give (upright or toward the ideal axis, row by row: lessen.py).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from ..errors import InputError
from ..kinematics import branch_of, matrix_to_quat, quat_to_matrix
from ..trajectory import REACH_COLLISION, REACH_OK, Trajectory
from .clearance import Clearance, ToolShapes, clearance
from .grid import BeadGrid, build_grid
from .poses import rotate_about as _rotate_about, tilt_deg as _tilt_deg, toward as _toward
from .part import bead_samples
from .lessen import lessen as lessen_rows
from .reorient import local_frames, reorient_stretch
from .shapes import without_tip

LESSEN_MM = 0.1     # what no orientation clears is still moved where it comes this much less close


@dataclass(frozen=True)
class CollisionOptions:
    # on by default (README "Collision-aware printing": about 9-11 us per point on a 100k-point
    # part); `nps plan --no-collision` turns it off
    enabled: bool = True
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
    budget_passes: float = 16.0         # candidate poses tried <= this x rows + 200,000
    reorient_poses: int = 400_000       # poses the per-row reorientation measures <= this
    reorient_passes: float = 4.0        # + this x rows
    aim_tilts_deg: tuple = (20, 25, 30, 35, 40)     # axes tried anywhere in the cone, last
    warm_states: int = 192              # orientations of earlier stretches tried first
    lessen_poses: int = 400_000         # poses the row-by-row lessening measures <= this
    lessen_passes: float = 4.0          # + this x rows
    aim_azimuths_deg: tuple = (0, 30, -30, 60, -60, 90, -90, 120, -120, 180)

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
    robot_bed_min_mm: float | None = None  # robot link capsules to the bed (final trajectory)
    robot_rows_under: int = 0
    per_layer_min_mm: list = field(default_factory=list)
    stage_s: dict = field(default_factory=dict)

    @property
    def unresolved_count(self) -> int:
        return len(self.unresolved)


@dataclass(frozen=True)
class PrintedPart:
    """The part as the orientation stage's trajectory lays it: its bead grid (stamped with that
    trajectory's rows) and the toolpath row of each of those rows, so later trajectories of the
    same print (reduced, timed, with travels) are checked against the same part."""
    grid: BeadGrid
    source_row: np.ndarray
    # after avoidance: the clearance of every row of the stage's output, its poses and which
    # rows were printing; a later trajectory's row with the same pose has the same clearance
    known: Clearance | None = None
    xyz_m: np.ndarray | None = None
    quat_wxyz: np.ndarray | None = None
    printing: np.ndarray | None = None

    def rows_of(self, traj: Trajectory) -> np.ndarray | None:
        """For each row of traj, the last row of the part's trajectory printed by then (travel
        rows: the extrusion row before them); None where traj is not a print of this part."""
        src = np.asarray(traj.source_row, np.int64)
        mine = self.source_row
        if len(mine) and np.any(np.diff(mine) <= 0):
            return None
        pos = np.minimum(np.searchsorted(mine, src), max(len(mine) - 1, 0))
        found = (src >= 0) & (len(mine) > 0)
        found[found] &= mine[pos[found]] == src[found]
        if np.any((src >= 0) & ~found):
            return None
        return np.maximum.accumulate(np.where(found, pos, -1))


def printed_part(traj: Trajectory, opts: "CollisionOptions") -> PrintedPart:
    return PrintedPart(build_grid(bead_samples(traj, opts.sample_mm)),
                       np.asarray(traj.source_row, np.int64).copy())


def tool_shapes(cell, opts: CollisionOptions) -> ToolShapes:
    prims = tuple(cell.tool.collision)
    return ToolShapes(whole=prims, printing=without_tip(prims, opts.tip_exclude_mm * 1e-3))


def printing_rows(traj: Trajectory, near_mm: float = 1.5) -> np.ndarray:
    """Rows where the nozzle lays or is about to lay a bead, a standstill at a bead's end or start
    (the G-code's retract / prime there), and travel rows within near_mm of path from such a row
    (a short hop to the next line at print height): the tip slice may touch the beads there, as
    on every printer that does not lift for a hop."""
    from ..retract import standing_rows
    stand = standing_rows(traj)
    p = traj.extrude | stand
    p[:-1] |= traj.extrude[1:] | stand[1:]
    if len(p) == 0 or near_mm <= 0 or not p.any():
        return p
    step = np.zeros(len(p))
    step[1:] = np.linalg.norm(np.diff(traj.xyz_m, axis=0), axis=1) * 1e3
    s = np.cumsum(step)
    idx = np.arange(len(p))
    prev = np.maximum.accumulate(np.where(p, idx, -1))
    nxt = np.minimum.accumulate(np.where(p, idx, len(p))[::-1])[::-1]
    gap_prev = np.where(prev >= 0, s - s[np.maximum(prev, 0)], np.inf)
    gap_next = np.where(nxt < len(p), s[np.minimum(nxt, len(p) - 1)] - s, np.inf)
    return p | (np.minimum(gap_prev, gap_next) <= near_mm)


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


def _pool(new: np.ndarray, old: np.ndarray, size: int) -> np.ndarray:
    """The newest `size` distinct orientations of new then old (distinct: entries differing by
    more than about 2 deg)."""
    both = np.concatenate([new, old])
    if not len(both):
        return both
    _, first = np.unique(np.round(both.reshape(len(both), 9) / 0.035).astype(np.int64), axis=0,
                         return_index=True)
    return both[np.sort(first)[:size]]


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
                    joint_ok, part: PrintedPart | None = None
                    ) -> tuple[Trajectory, CollisionReport, Clearance | None,
                               PrintedPart | None]:
    """Clearance of every pose of traj and avoidance below the limit. `ik(xyz_m, quat, q_near)
    -> q` re-solves on q_near's branch (NaN where none); `joint_ok(q) -> bool (K,)` says whether
    joints keep the margins. `part`: the part model of the orientation stage's full trajectory
    when traj is its reduction (the beads of every point; only the kept targets are checked);
    None: the part traj lays. Also returns the part model, for `final_clearance`."""
    opts.validate()
    t0 = time.perf_counter()
    rep = CollisionReport(enabled=opts.enabled, clearance_mm=opts.clearance_mm,
                          cap_mm=opts.cap)
    if not opts.enabled or not cell.tool.collision:
        return traj, rep, None, None
    shapes = tool_shapes(cell, opts)
    up_to = part.rows_of(traj) if part is not None else None
    if up_to is None:
        part = printed_part(traj, opts)
        up_to = np.arange(len(traj))
    grid = part.grid
    rows_all = np.arange(len(traj))
    printing = printing_rows(traj, opts.tip_exclude_mm)
    cap, limit = opts.cap * 1e-3, opts.clearance_mm * 1e-3

    def measure(rows, xyz, quat):
        return clearance(xyz, quat, up_to[rows], printing[rows], shapes, grid, cap)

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
    # then the axis aimed anywhere in the cone: a tilt from vertical at an azimuth from the
    # local uphill direction, with spins. Where leaning in the plane of the normal cannot clear
    # bed and part at once, a sideways lean often can (the dome meeting the bed: the heater
    # block above the bed and the nozzle cone off the bead just laid uphill)
    candidates += [(("aim", np.radians(az)), np.radians(tilt), np.radians(a))
                   for tilt in opts.aim_tilts_deg if tilt <= max_tilt_deg
                   for az in opts.aim_azimuths_deg for a in opts.lean_spins_deg]
    # the candidate poses tried (IK + clearance each) are bounded by a budget in rows, so a part
    # where nothing clears costs a few passes, not hundreds
    budget = [opts.budget_passes * len(traj) + 200_000]
    pending = [(seg, *_weights(seg, group, s_mm, opts.ramp_mm))
               for seg in _window(bad, group, s_mm, opts.ramp_mm)]
    pending = _avoid(pending, candidates, traj, R, q, quat, d, ideal, limit,
                           max_tilt_deg, ik, joint_ok, cell, measure, moved_spin, moved_lean,
                           budget)
    # what no change faded along the path clears: each row its own orientation (reorient.py),
    # with a budget of its own (the dome meeting the bed measures about 250,000 poses here)
    budget = [opts.reorient_passes * len(traj) + opts.reorient_poses]
    left = []
    # what earlier stretches took, in the local frame of the slope: tried first on the next
    # (the rim of a dome clears at much the same tilt and spin all round)
    warm = np.zeros((0, 3, 3))
    for seg, rows, w in pending:
        free = (rows[0] == 0 or group[rows[0] - 1] != group[rows[0]],
                rows[-1] == len(traj) - 1 or group[rows[-1] + 1] != group[rows[-1]])
        got = None
        if budget[0] > 0:
            got, tried = reorient_stretch(rows, (rows >= seg[0]) & (rows <= seg[1]), free, traj,
                                          R, q, d, ideal, s_mm, limit, max_tilt_deg, ik,
                                          joint_ok, cell, measure, budget[0], warm=warm)
            budget[0] -= tried
        if got is None:
            left.append((seg, rows, w))
            continue
        Rk, qk_quat, qk, dk, changed = got
        r = rows[changed]
        F = local_frames(traj.normal[r])
        warm = _pool(np.swapaxes(F, 1, 2) @ Rk[changed], warm, opts.warm_states)
        R[r], quat[r], q[r], d[r] = Rk[changed], qk_quat[changed], qk[changed], dk[changed]
        moved_lean[r] = True
    pending = left
    # what nothing clears: the stretch leaned to vertical where that at least lessens the contact
    # (a 3-axis file's own nozzle; the NX part's heater block was 2 mm in the part at 40 deg of
    # tilt and clear of it upright)
    if pending:
        lessen = [("vertical", f, np.radians(a)) for f in (1.0, 0.6) for a in (0, 90, 180, -90)]
        _avoid(list(pending), lessen, traj, R, q, quat, d, ideal, limit, max_tilt_deg, ik,
               joint_ok, cell, measure, moved_spin, moved_lean,
               [opts.budget_passes * len(traj) + 200_000], clear=False)
    unresolved_rows = sorted(int(x) for seg, rows, _ in pending
                             for x in rows[(rows >= seg[0]) & (rows <= seg[1])]
                             if d[x] < limit - 1e-12)
    # and then row by row, where the stretch's one lean was refused for a row of its fade
    if unresolved_rows:
        t_l = time.perf_counter()
        (r, Rk, quat_k, qk, dk), tried = lessen_rows(
            np.array(unresolved_rows), traj, group, s_mm, R, q, d, ideal, limit, max_tilt_deg,
            ik, joint_ok, cell, measure, opts.lessen_passes * len(traj) + opts.lessen_poses)
        R[r], quat[r], q[r], d[r] = Rk, quat_k, qk, dk
        moved_lean[r] = True
        rep.stage_s["lessen"] = time.perf_counter() - t_l
        rep.stage_s["lessen_poses"] = tried
        unresolved_rows = [x for x in unresolved_rows if d[x] < limit - 1e-12]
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
    after = before
    if moved.any():     # only moved poses changed (the part is laid by positions alone)
        m = np.flatnonzero(moved)
        c = measure(m, out.xyz_m[m], out.quat_wxyz[m])
        after = Clearance(*(getattr(before, f).copy() for f in
                            ("distance_m", "shape", "against", "layer")))
        for f in ("distance_m", "shape", "against", "layer"):
            getattr(after, f)[m] = getattr(c, f)
    names = shapes.names
    rep.unresolved = [{"index": int(i), "layer": int(traj.layer[i]),
                       "xyz_mm": [float(v) for v in traj.xyz_m[i] * 1e3],
                       "reason": "collision", "clearance_mm": float(after.distance_m[i] * 1e3),
                       "what": after.describe(int(i), names)}
                      for i in unresolved_rows[:10_000]]
    # what is known, by row of the part's trajectory (rows traj does not keep: unknown)
    n = len(part.source_row)
    known = Clearance(np.zeros(n), np.full(n, -1, np.int64), np.zeros(n, np.int8),
                      np.full(n, -1, np.int32))
    xyz, quat_k, pr = np.full((n, 3), np.nan), np.full((n, 4), np.nan), np.zeros(n, bool)
    mine = (np.asarray(traj.source_row) >= 0) & (up_to >= 0)
    k = up_to[mine]
    for f in ("distance_m", "shape", "against", "layer"):
        getattr(known, f)[k] = getattr(after, f)[mine]
    xyz[k], quat_k[k], pr[k] = out.xyz_m[mine], out.quat_wxyz[mine], printing[mine]
    part = replace(part, known=known, xyz_m=xyz, quat_wxyz=quat_k, printing=pr)
    return out, rep, after, part


def final_clearance(traj: Trajectory, cell, opts: CollisionOptions,
                    part: PrintedPart | None = None) -> Clearance | None:
    """Clearance of every row of the timed trajectory (travel rows with the whole tool), against
    `part` (the orientation stage's part model) where given, else the part traj lays."""
    if not opts.enabled or not cell.tool.collision:
        return None
    shapes = tool_shapes(cell, opts)
    up_to = part.rows_of(traj) if part is not None else None
    printing = printing_rows(traj, opts.tip_exclude_mm)
    if up_to is None:
        part = printed_part(traj, opts)
        up_to = np.arange(len(traj))
    if part.known is None:
        return clearance(traj.xyz_m, traj.quat_wxyz, up_to, printing, shapes, part.grid,
                         opts.cap * 1e-3)
    # rows the orientation stage gave unchanged (same pose, same part, same tool slice) keep
    # their clearance; the rest (travels, approach moves) are measured
    src = np.asarray(traj.source_row)
    k = np.clip(up_to, 0, None)
    same = (src >= 0) & (up_to >= 0)
    same &= np.all(traj.xyz_m == part.xyz_m[k], axis=1)
    same &= np.all(traj.quat_wxyz == part.quat_wxyz[k], axis=1)
    same &= printing == part.printing[k]
    fields = ("distance_m", "shape", "against", "layer")
    out = Clearance(*(getattr(part.known, f)[k].copy() for f in fields))
    new = np.flatnonzero(~same)
    if new.size:
        c = clearance(traj.xyz_m[new], traj.quat_wxyz[new], up_to[new], printing[new], shapes,
                      part.grid, opts.cap * 1e-3)
        for f in fields:
            getattr(out, f)[new] = getattr(c, f)
    return out


def summarise(rep: CollisionReport, traj: Trajectory, c: Clearance | None, names: list[str],
              links=None) -> None:
    """Fill the report's figures over the final trajectory's clearance (tool to part and bed;
    `links`: robot links to bed). Rows under the limit not listed yet (a travel the lift did not
    clear, an approach move, a robot link) are listed as collisions: the plan is infeasible."""
    if c is None:
        return
    d = c.distance_m * 1e3
    rep.rows_checked = int(len(d))
    if len(d):
        rep.min_clearance_mm = float(d.min())
        rep.p1_clearance_mm = float(np.percentile(d, 1))
    under = d < rep.clearance_mm - 1e-9
    rep.rows_under_clearance = int(under.sum())
    listed = {u["index"] for u in rep.unresolved}

    def add(rows, dist_mm, what):
        for i in rows:
            if int(i) not in listed and len(rep.unresolved) < 10_000:
                listed.add(int(i))
                rep.unresolved.append({"index": int(i), "layer": int(traj.layer[i]),
                                       "xyz_mm": [float(v) for v in traj.xyz_m[i] * 1e3],
                                       "reason": "collision",
                                       "clearance_mm": float(dist_mm[i]), "what": what(int(i))})
    add(np.flatnonzero(under), d, lambda i: c.describe(i, names))
    if links is not None:
        dl = links.distance_m * 1e3
        rep.robot_bed_min_mm = float(dl.min()) if len(dl) else None
        rep.robot_rows_under = int((dl < rep.clearance_mm - 1e-9).sum())
        add(np.flatnonzero(dl < rep.clearance_mm - 1e-9), dl, links.describe)
    layers = traj.layer
    if len(d) and (layers >= 0).any():
        L = int(layers.max()) + 1
        m = np.full(L, np.inf)
        np.minimum.at(m, layers[layers >= 0], d[layers >= 0])
        rep.per_layer_min_mm = [None if not np.isfinite(v) else round(float(v), 3) for v in m]


def _avoid(pending, candidates, traj, R, q, quat, d, ideal, limit, max_tilt_deg, ik,
                 joint_ok, cell, measure, moved_spin, moved_lean, budget, clear=True):
    """Try the candidates in order on every pending segment (seg, rows, fade weights); a segment
    takes the first candidate that clears its core and leaves no row of its fade worse than it
    was (under the limit), within the cone, on the run's IK branch and joint margins. Updates
    R, q, quat, d and the moved flags in place; returns the segments left. `clear=False`: a
    candidate is taken where it only lifts the core's least clearance by LESSEN_MM with no row
    worse (the rows stay listed, nearer the truth of what touches)."""
    vertical = np.array([0.0, 0.0, -1.0])
    for kind, amount, spin in candidates:
        if not pending or budget[0] <= 0:
            break
        rows = np.concatenate([p[1] for p in pending])
        budget[0] -= len(rows)
        w = np.concatenate([p[2] for p in pending])
        sid = np.repeat(np.arange(len(pending)), [len(p[1]) for p in pending])
        core = np.concatenate([(p[1] >= p[0][0]) & (p[1] <= p[0][1]) for p in pending])
        Rr = R[rows]
        Rn = Rr @ _rotate_about(np.broadcast_to([0.0, 0.0, 1.0], (len(rows), 3)), spin * w)
        if isinstance(kind, tuple):
            # azimuth from the local uphill (the horizontal part of -n), so the aim follows the
            # part along the run
            u = -traj.normal[rows] * [1.0, 1.0, 0.0]
            flat = np.linalg.norm(u, axis=1) < 1e-6
            u[flat] = [1.0, 0.0, 0.0]
            u /= np.linalg.norm(u, axis=1, keepdims=True)
            h = np.cos(kind[1]) * u + np.sin(kind[1]) * np.cross([0.0, 0.0, 1.0], u)
            target = np.sin(amount) * h + [0.0, 0.0, -np.cos(amount)]
            Rn = _toward(Rn, target, w)
        elif kind != "spin":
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
        if clear:
            ok &= ~core | (c >= limit - 1e-12)
        seg_ok = np.ones(len(pending), bool)
        np.logical_and.at(seg_ok, sid, ok)
        if not clear:
            gain = np.full(len(pending), np.inf)
            before = np.full(len(pending), np.inf)
            np.minimum.at(gain, sid[core], c[core])
            np.minimum.at(before, sid[core], d[rows][core])
            seg_ok &= gain >= before + LESSEN_MM * 1e-3
        take = seg_ok[sid]
        r = rows[take]
        R[r], quat[r], q[r], d[r] = Rn[take], qn_quat[take], qn[take], c[take]
        (moved_spin if kind == "spin" else moved_lean)[r[w[take] > 0]] = True
        pending = [p for p, good in zip(pending, seg_ok) if not good]
    return pending
