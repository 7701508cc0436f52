"""Point reduction: fewer, longer moves where the path allows, before timing.

A controller executes a few dozen moves per second at best (each `MoveL` / `TriggL` is planned
through its look-ahead); sliced curves arrive as hundreds of 0.1 mm segments that the robot
would have to take at 60+ moves per second. This stage drops interior targets of the extrusion
runs in two steps, both vectorised over all runs (each pass costs one sweep over the rows; the
number of passes grows with the logarithm of the longest merge):

1. within tolerance: a target goes where the straight move between its kept neighbours stays
   within `path_tol_mm` of every dropped point, the tool axis of the orientation the controller
   interpolates along that move (slerp by the fraction of the move) within `orient_tol_deg` of
   each dropped point's (the spin about the round nozzle does not shape the bead),
   and every dropped segment's filament per mm within `rate_tol` of the merged move's (which
   carries the run's filament exactly; segments shorter than `path_tol_mm` are exempt: their
   filament lands less than the tolerance away). Feeds must agree within `rate_tol` too.
2. no move shorter than `min_move_s` at its feed: of a short move's two end points the interior
   one (a run's start point and last target never go) whose removal stays within the
   tolerances and deviates less is dropped;
3. with the robot's forward kinematics given, chains of short moves that neither step removes
   get new targets (planner/refit.py: a chord fit with vertices off the path, or equal steps
   along it), where that stays within the tolerances and takes less time with the minimum;
4. a short move left keeps its geometry and gets the feed that makes it last `min_move_s` (a
   zero-length move over the timing stage's 1 um path), except a move shorter than the path
   tolerance next to a point inside a bead: it keeps path_tol / min_move_s (1 mm/s), since a
   slower nozzle stands in the bead, and is counted as under the minimum.

After timing, `slowed_move_caps` / `undo_too_fast` give the pipeline's second timing pass the
caps of slowed moves that took longer than the minimum (see there).

Only interior targets of a run go: a run's start point, its last target, rows where the layer,
the IK branch or the reachability changes stay. Kept rows keep their orient-stage pose and joints
unchanged (FK(q) = pose stays exact; a refit target's pose is the FK of its joints); the merged
moves get the run's filament per mm of the merged move and the slowest feed of the moves they
replace.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .errors import InputError
from .refit import FkFn, MoveLimits, Refit, ragged, refit_short_moves
from .timing import _MIN_SEG_M, slerp  # the timing stage's interpolation and shortest path
from .trajectory import Trajectory


E_RESOLUTION_MM = 1e-5      # filament a G-code's E rounding may move between two segments


@dataclass(frozen=True)
class ReduceOptions:
    path_tol_mm: float = 0.02      # largest distance of a dropped point from the merged move
    orient_tol_deg: float = 0.2    # largest orientation change of a dropped point
    rate_tol: float = 0.01         # relative change of filament per mm (and of the feed)
    min_move_ms: float = 20.0      # shortest move at its feed (run ends excepted)
    enabled: bool = True

    def validate(self) -> None:
        for name, flag in (("path_tol_mm", "--path-tol"), ("orient_tol_deg", "--orient-tol"),
                           ("rate_tol", "--rate-tol"), ("min_move_ms", "--min-move-ms")):
            v = getattr(self, name)
            if not 0 <= v < np.inf:
                raise InputError(f"{flag} must be a number >= 0, not {v}")


@dataclass(frozen=True)
class ReduceReport:
    targets_before: int
    targets_after: int
    dropped_tolerance: int         # targets merged within the tolerances
    dropped_short: int             # targets of short moves dropped within the tolerances
    max_path_dev_mm: float         # largest deviation, tolerance step
    max_orient_dev_deg: float
    max_rate_dev: float            # relative, filament per mm
    short_moves_slowed: int        # short moves kept, with a feed that makes them last the minimum
    short_moves_under_minimum: int = 0  # of them shorter than the path tolerance inside a bead:
    #                                     kept at path_tol / min_move, so under the minimum
    refit_stretches: int = 0       # chains of short moves given new targets (planner/refit.py)
    refit_moves_before: int = 0    # ... their moves before
    refit_moves_after: int = 0     # ... and after

    def summary(self) -> dict:
        return {k: (round(v, 6) if isinstance(v, float) else v) for k, v in self.__dict__.items()}


def _interior(traj: Trajectory) -> np.ndarray:
    """Rows that may be dropped: inside a run, with the next row in the same run and layer."""
    ext = np.asarray(traj.extrude, bool)
    run = np.asarray(traj.run)
    same = np.zeros(len(traj), bool)
    same[:-1] = (ext[1:] & ext[:-1] & (run[1:] == run[:-1])
                 & (np.asarray(traj.layer)[1:] == np.asarray(traj.layer)[:-1])
                 & (np.asarray(traj.branch)[1:] == np.asarray(traj.branch)[:-1]))
    ok = np.asarray(traj.unreachable) == 0
    same &= ok & np.append(ok[1:], False)
    # the row before must be in the run too (or be its start point): always true for ext rows
    return same


def _spans(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rows strictly between a and b for every pair (b - a >= 2), the pair each belongs to, and
    where each pair's rows start."""
    owner, j, start = ragged(b - a - 1)
    return j + a[owner] + 1, owner, start


def _tool_z(q: np.ndarray) -> np.ndarray:
    """Tool z axes of unit quaternions (w, x, y, z)."""
    w, x, y, z = q.T
    return np.stack([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)], axis=1)


def _axis_angle(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Angle between the tool axes of two orientations: the spin about a round nozzle does not
    change the print (the orient stage keeps it smooth, and kept targets keep theirs)."""
    d = np.einsum("ij,ij->i", _tool_z(q1), _tool_z(q2))
    return np.arccos(np.clip(d, -1.0, 1.0))


class _Path:
    """Arrays of the input rows the deviation tests read."""

    def __init__(self, traj: Trajectory, short_m: float = 0.0):
        self.short_m = short_m      # segments shorter than this carry any filament per mm
        self.xyz = np.asarray(traj.xyz_m, float)
        q = np.asarray(traj.quat_wxyz, float)
        self.quat = q / np.linalg.norm(q, axis=1, keepdims=True)
        seg = np.zeros(len(traj))
        seg[1:] = np.linalg.norm(np.diff(self.xyz, axis=0), axis=1)
        self.seg = seg
        self.e_per_m = np.where(np.asarray(traj.extrude, bool),
                                np.asarray(traj.e_per_m, float), 0.0)
        self.e_per_m = np.where(np.isfinite(self.e_per_m), self.e_per_m, 0.0)
        self.feed = np.asarray(traj.feed_m_s, float)
        self.cum_e = np.cumsum(self.e_per_m * seg)

    def deviation(self, a: np.ndarray, b: np.ndarray):
        """Per pair (a, b) of kept rows: largest path distance (m), orientation angle (rad) and
        relative filament-per-mm change of the rows between them against the move a -> b, and
        the feed spread."""
        if a.size == 0:
            return (np.zeros(0),) * 4
        rows, owner, start = _spans(a, b)
        pa, pb = self.xyz[a[owner]], self.xyz[b[owner]]
        d = pb - pa
        dd = np.maximum(np.einsum("ij,ij->i", d, d), 1e-30)
        f = np.clip(np.einsum("ij,ij->i", self.xyz[rows] - pa, d) / dd, 0.0, 1.0)
        dist = np.linalg.norm(self.xyz[rows] - (pa + f[:, None] * d), axis=1)
        ang = _axis_angle(self.quat[rows], slerp(self.quat[a[owner]], self.quat[b[owner]], f))
        path = np.maximum.reduceat(dist, start)
        ori = np.maximum.reduceat(ang, start)
        # filament per mm of every replaced segment (rows a+1..b) against the merged move's
        chord = np.linalg.norm(self.xyz[b] - self.xyz[a], axis=1)
        merged = (self.cum_e[b] - self.cum_e[a]) / np.maximum(chord, 1e-12)
        seg_rows, seg_owner, seg_start = _spans(a, b + 1)
        e = self.e_per_m[seg_rows]
        # a slicer prints E to 5 decimals: on a 0.05 mm segment that rounding alone is a few %
        # of its filament per mm, which says nothing about the bead; it is allowed for
        m_s = np.abs(merged[seg_owner])
        excess = np.maximum(np.abs(e - merged[seg_owner]) * self.seg[seg_rows] - E_RESOLUTION_MM,
                            0.0)
        rel = excess / np.maximum(m_s * self.seg[seg_rows], 1e-15)
        # nor does the filament per mm of a segment shorter than the path tolerance (slicers
        # write 0.005 mm steps with 8 % more per mm than their neighbours): merged, its filament
        # lands less than its own length away
        rel = np.where(self.seg[seg_rows] < self.short_m, 0.0, rel)
        rate = np.maximum.reduceat(rel, seg_start)
        fmax = np.maximum.reduceat(self.feed[seg_rows], seg_start)
        fmin = np.minimum.reduceat(self.feed[seg_rows], seg_start)
        spread = fmax / np.maximum(fmin, 1e-12) - 1.0
        return path, ori, rate, spread


def _neighbours(keep: np.ndarray):
    """Kept rows, and for each its previous and next kept row (-1 at the ends)."""
    idx = np.flatnonzero(keep)
    prv = np.concatenate(([-1], idx[:-1]))
    nxt = np.concatenate((idx[1:], [-1]))
    return idx, prv, nxt


def _tolerance_passes(p: _Path, keep: np.ndarray, interior: np.ndarray, opts: ReduceOptions):
    path_tol = opts.path_tol_mm * 1e-3
    ori_tol = np.radians(opts.orient_tol_deg)
    max_path = max_ori = max_rate = 0.0
    parity = 0
    idle = 0
    while idle < 2:
        idx, prv, nxt = _neighbours(keep)
        pos = np.arange(idx.size)
        # every other candidate, so that no two neighbouring targets go in one pass and each
        # dropped target's span holds only rows this pass measures against its own chord
        cand = interior[idx] & (prv >= 0) & (nxt >= 0) & (pos % 2 == parity)
        c = np.flatnonzero(cand)
        parity ^= 1
        if c.size == 0:
            idle += 1
            continue
        a, b = prv[c], nxt[c]
        path, ori, rate, spread = p.deviation(a, b)
        ok = (path <= path_tol) & (ori <= ori_tol) & (rate <= opts.rate_tol) & \
             (spread <= opts.rate_tol)
        if not ok.any():
            idle += 1
            continue
        idle = 0
        keep[idx[c[ok]]] = False
        max_path = max(max_path, float(path[ok].max()))
        max_ori = max(max_ori, float(ori[ok].max()))
        max_rate = max(max_rate, float(rate[ok].max()))
    return max_path, max_ori, max_rate


def _spread(values: np.ndarray, mask: np.ndarray, fill: float) -> np.ndarray:
    out = np.full(mask.size, fill)
    out[mask] = values
    return out


def _short_passes(p: _Path, keep: np.ndarray, interior: np.ndarray, opts: ReduceOptions):
    """Drop an end of a short move where that stays within the tolerances; returns the count."""
    min_s = opts.min_move_ms * 1e-3
    path_tol = opts.path_tol_mm * 1e-3
    ori_tol = np.radians(opts.orient_tol_deg)
    max_path = max_ori = 0.0
    dropped = 0
    parity = 0
    idle = 0
    while idle < 2 and min_s > 0:
        idx, prv, nxt = _neighbours(keep)
        length = np.zeros(idx.size)
        length[1:] = np.linalg.norm(p.xyz[idx[1:]] - p.xyz[idx[:-1]], axis=1)
        short = np.zeros(idx.size, bool)
        short[1:] = length[1:] < p.feed[idx[1:]] * min_s
        # a short move (kept positions m-1 -> m) with an interior end that may go
        can_start = np.insert(interior[idx[:-1]], 0, False) & (np.arange(idx.size) >= 2)
        can_end = interior[idx] & (nxt >= 0)
        m = np.flatnonzero(short & (can_start | can_end))
        m = m[(m % 2) == parity]
        parity ^= 1
        # moves closer than three kept positions may share a row they would both drop or merge
        # across: of each chain of such moves take every other one
        brk = np.flatnonzero(np.diff(m) >= 3) + 1
        first_of = np.zeros(m.size, np.int64)
        first_of[brk] = brk
        first_of = np.maximum.accumulate(first_of)
        m = m[(np.arange(m.size) - first_of) % 2 == 0]
        if m.size == 0:
            idle += 1
            continue
        # drop the move's start (merged move m-2 -> m) or its end (m-1 -> m+1)
        cs, ce = can_start[m], can_end[m]
        m2 = np.maximum(m - 2, 0)
        m1 = np.minimum(m + 1, idx.size - 1)
        d1p, d1o, r1, f1 = p.deviation(idx[m2[cs]], idx[m[cs]])
        d2p, d2o, r2, f2 = p.deviation(idx[m[ce] - 1], idx[m1[ce]])
        d1p, d1o, r1, f1 = (_spread(v, cs, np.inf) for v in (d1p, d1o, r1, f1))
        d2p, d2o, r2, f2 = (_spread(v, ce, np.inf) for v in (d2p, d2o, r2, f2))
        ok1 = (d1p <= path_tol) & (d1o <= ori_tol) & (r1 <= opts.rate_tol) & (f1 <= opts.rate_tol)
        ok2 = (d2p <= path_tol) & (d2o <= ori_tol) & (r2 <= opts.rate_tol) & (f2 <= opts.rate_tol)
        first = ok1 & (~ok2 | (d1p <= d2p))
        sel = ok1 | ok2
        if not sel.any():
            idle += 1
            continue
        idle = 0
        keep[np.where(first, idx[m - 1], idx[m])[sel]] = False
        dropped += int(sel.sum())
        max_path = max(max_path, float(np.where(first, d1p, d2p)[sel].max()))
        max_ori = max(max_ori, float(np.where(first, d1o, d2o)[sel].max()))
    return dropped, max_path, max_ori


def reduce_points(traj: Trajectory, opts: ReduceOptions = ReduceOptions(),
                  fk: FkFn | None = None,
                  motion: MoveLimits | None = None) -> tuple[Trajectory, ReduceReport]:
    """The orient stage's trajectory with interior run targets merged (see the module notes);
    with the robot's forward kinematics `fk` (joints (K,6) -> TCP xyz, quat in the wobj frame)
    chains of short moves are also refit with new targets (planner/refit.py), their time
    estimated with the joints' limits `motion` where given."""
    opts.validate()
    M = len(traj)
    ext = np.asarray(traj.extrude, bool)
    keep = np.ones(M, bool)
    p = _Path(traj, short_m=opts.path_tol_mm * 1e-3)
    interior = _interior(traj) if opts.enabled else np.zeros(M, bool)
    mp, mo, mr = _tolerance_passes(p, keep, interior, opts)
    n_tol = int(M - keep.sum())
    n_short, sp, so = _short_passes(p, keep, interior, opts) if opts.enabled else (0, 0.0, 0.0)

    idx = np.flatnonzero(keep)
    fields = {}
    for name in ("xyz_m", "quat_wxyz", "normal", "tilt_deg", "q_rad", "extrude", "layer", "run",
                 "feed_m_s", "e_per_m", "source_row", "branch", "unreachable"):
        fields[name] = np.asarray(getattr(traj, name))[idx].copy()
    # merged moves: the filament of the segments they replace over their own length, at the
    # slowest of those segments' feeds (never faster than the G-code asks)
    a, b = idx[:-1], idx[1:]
    merged = np.flatnonzero(b - a > 1)
    if merged.size:
        aa, bb = a[merged], b[merged]
        chord = np.linalg.norm(p.xyz[bb] - p.xyz[aa], axis=1)
        fields["e_per_m"][merged + 1] = (p.cum_e[bb] - p.cum_e[aa]) / np.maximum(chord, 1e-12)
        rows, _, start = _spans(aa, bb + 1)
        fields["feed_m_s"][merged + 1] = np.minimum.reduceat(p.feed[rows], start)
    rf = Refit.empty()
    if opts.enabled and opts.min_move_ms > 0 and fk is not None:
        rf = refit_short_moves(p, idx, fields["feed_m_s"], fields["extrude"], interior,
                               np.asarray(traj.q_rad, float), fk, opts.path_tol_mm * 1e-3,
                               np.radians(opts.orient_tol_deg), opts.rate_tol,
                               opts.min_move_ms * 1e-3, E_RESOLUTION_MM, motion)
        if rf.a.size:
            fields = _with_refit(traj, fields, rf)
    # a short move that no merge within tolerance removes keeps its geometry and gets a feed
    # it takes min_move_s at (TCP speed <= feed in the timing stage); the extrusion rate follows
    # the real speed, so the bead stays right. These are mostly infill U-turns, where the robot
    # slows down anyway
    capped = under = 0
    if opts.enabled and opts.min_move_ms > 0:
        length = np.zeros(len(fields["xyz_m"]))
        length[1:] = np.linalg.norm(np.diff(fields["xyz_m"], axis=0), axis=1)
        # a zero-length move (a run of one point) lasts the minimum over the timing stage's
        # 1 um path. The one floor: a move shorter than the path tolerance next to a point
        # inside a bead keeps path_tol / min_move (1 mm/s): slower, the nozzle would stand in
        # the bead (a 4 um step that the rate rule keeps from merging would crawl at 0.2 mm/s);
        # such a move lasts less than the minimum and is counted. No floor relative to the
        # feed: a G93 file asks for 2 m/s beads on 0.4 mm moves, which 20 ms brings to 20 mm/s
        min_s = opts.min_move_ms * 1e-3
        ext_f = fields["extrude"]
        run_f = np.asarray(fields["run"])
        # a row with extruding moves on both sides (a run's first move, from the start point
        # where the robot stands anyway, is not inside)
        inside = np.zeros(ext_f.size, bool)
        inside[1:-1] = (ext_f[:-2] & ext_f[1:-1] & ext_f[2:] & (run_f[2:] == run_f[1:-1])
                        & (run_f[:-2] == run_f[1:-1]))
        touches = inside.copy()                      # the move arriving here starts or ends there
        touches[1:] |= inside[:-1]
        floor = np.where(touches & (length < opts.path_tol_mm * 1e-3),
                         opts.path_tol_mm * 1e-3 / min_s, 0.0)
        cap = np.maximum(np.maximum(length, _MIN_SEG_M) / min_s, floor)
        slow = ext_f & (cap < fields["feed_m_s"])
        slow[0] = False
        capped = int(slow.sum())
        under = int((slow & (floor > np.maximum(length, _MIN_SEG_M) / min_s)).sum())
        if motion is not None:
            fields["feed_end_m_s"] = _dip_ends(fields, slow & (floor < cap), cap, length,
                                               min_s, motion)
        fields["feed_m_s"] = np.where(slow, cap, fields["feed_m_s"])
    fields.setdefault("feed_end_m_s", None)
    out = replace(traj, **fields)
    rep = ReduceReport(
        targets_before=M, targets_after=len(out), dropped_tolerance=n_tol,
        dropped_short=n_short, max_path_dev_mm=max(mp, sp, rf.max_path_dev_m) * 1e3,
        max_orient_dev_deg=float(np.degrees(max(mo, so, rf.max_orient_dev_rad))),
        max_rate_dev=mr, short_moves_slowed=capped, short_moves_under_minimum=under,
        refit_stretches=int(rf.a.size),
        refit_moves_before=int((rf.b - rf.a).sum()), refit_moves_after=int(rf.n.sum()))
    return out, rep


DIP_ACC_SHARE = 1.0    # share of the acceleration a slowed move dips and recovers with


def _dip_ends(fields: dict, slowed: np.ndarray, cap: np.ndarray, length: np.ndarray,
              min_s: float, motion: MoveLimits) -> np.ndarray:
    """Speed each slowed move may enter and leave at (0: its cap throughout). A move slowed to
    last min_s need not crawl along its whole length: at its mean speed cap, dipping in its
    middle and back with constant acceleration a (planner/timing.py's V bound), it enters at
    cap + a min_s / 4 and still takes min_s, and the moves around it brake less. a: a share of
    the TCP's acceleration and of what the joints allow along the move; the ends never above
    the G-code's feed, the dip never below half the cap."""
    q = fields["q_rad"]
    dq = np.zeros_like(q)
    dq[1:] = np.abs(np.diff(q, axis=0)) / np.maximum(length[1:], 1e-12)[:, None]
    with np.errstate(divide="ignore"):
        joint_acc = np.where(dq > 0, motion.acc_rad_s2 / np.where(dq > 0, dq, 1.0),
                             np.inf).min(axis=1)
    a = DIP_ACC_SHARE * np.minimum(motion.tcp_acc_m_s2, joint_acc)
    ends = np.minimum(fields["feed_m_s"], cap + np.minimum(0.25 * a * min_s, 0.5 * cap))
    ok = slowed & (length > _MIN_SEG_M) & (ends > cap)
    return np.where(ok, ends, 0.0)


def _with_refit(traj: Trajectory, fields: dict, rf: Refit) -> dict:
    """The kept rows' fields with every refit stretch's inner targets replaced by its new ones
    and its moves' filament per m and feed set."""
    K = fields["xyz_m"].shape[0]
    inner, _, _ = _spans(rf.a, rf.b)
    keep = np.ones(K, bool)
    keep[inner] = False
    owner, j, _ = ragged(rf.n - 1)
    key = np.concatenate((np.arange(K, dtype=float)[keep],
                          rf.a[owner] + (j + 1) / rf.n[owner] * (rf.b - rf.a)[owner]))
    order = np.argsort(key, kind="stable")
    r0, r1 = rf.row0, rf.row0 + 1
    nrm = np.asarray(traj.normal, float)
    normal = nrm[r0] + rf.frac[:, None] * (nrm[r1] - nrm[r0])
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
    m_owner, m_j, m_start = ragged(rf.n)
    e_inner = rf.e_per_m[(m_start[owner] + j)]          # the move arriving at inner target j
    new = {"xyz_m": rf.xyz, "quat_wxyz": rf.quat, "normal": normal,
           "tilt_deg": np.degrees(np.arccos(np.clip(-_tool_z(rf.quat)[:, 2], -1.0, 1.0))),
           "q_rad": rf.q, "extrude": np.ones(owner.size, bool),
           "feed_m_s": rf.feed_m_s[owner], "e_per_m": e_inner,
           "source_row": np.asarray(traj.source_row)[rf.src]}
    for name in ("layer", "run", "branch", "unreachable"):
        new[name] = np.asarray(getattr(traj, name))[r1]
    fields = {k: v.copy() for k, v in fields.items()}
    last = m_start + rf.n - 1
    fields["e_per_m"][rf.b] = rf.e_per_m[last]
    fields["feed_m_s"][rf.b] = rf.feed_m_s
    out = {}
    for name, v in fields.items():
        cat = np.concatenate((v[keep], np.asarray(new[name]).astype(v.dtype, copy=False)))
        out[name] = cat[order]
    return out


def move_rate_stats(traj: Trajectory) -> dict:
    """Moves per second of a timed trajectory (one move per row after the first, rate = 1 / its
    time): p50, p99, max, and the shortest move in ms; the same over extruding moves only.
    Rows that do not move (a retract / prime at standstill) are waits, not moves."""
    from .retract import standing_rows
    t = np.asarray(traj.t_s, float)
    dt = np.diff(t)
    ext = np.asarray(traj.extrude, bool)[1:]
    moves = ~standing_rows(traj)[1:]
    out = {}
    for key, sel in (("all", moves), ("extruding", ext)):
        d = dt[sel]
        if d.size == 0:
            continue
        rate = 1.0 / np.maximum(d, 1e-9)
        out[key] = {"moves": int(d.size),
                    "moves_per_s_p50": round(float(np.percentile(rate, 50)), 3),
                    "moves_per_s_p99": round(float(np.percentile(rate, 99)), 3),
                    "moves_per_s_max": round(float(rate.max()), 3),
                    "shortest_move_ms": round(float(d.min()) * 1e3, 4)}
    return out


TRAVEL_JOINT_TOL_RAD = np.radians(0.01)   # a dropped travel row's joints off the interpolation


def thin_travel(traj: Trajectory, min_move_s: float,
                joint_tol_rad: float = TRAVEL_JOINT_TOL_RAD) -> tuple[Trajectory, np.ndarray]:
    """A timed trajectory with travel samples dropped so that the travel moves last at least
    `min_move_s`: the timing stage samples its travel legs by path length and tool turn, and a
    fast joint-space reconfiguration at 400 mm/s of TCP speed gets a row every 9 ms. Only rows
    inside a travel leg (non-extruding, inserted by the planner, the robot moving) go; of each
    stretch between two kept rows the first row at least `min_move_s` after the last kept one
    stays (a row too close to the stretch's end goes instead), and a dropped row whose joints
    are more than `joint_tol_rad` off the straight joint interpolation between its kept
    neighbours (by time) is kept again. Kept rows keep their times, so the timing stays exact
    where the controller is given targets. Returns the trajectory and the kept old rows."""
    M = len(traj)
    if min_move_s <= 0 or M < 3 or not traj.timed:
        return traj, np.arange(M)
    t = np.asarray(traj.t_s, float)
    q = np.asarray(traj.q_rad, float)
    cand = (~np.asarray(traj.extrude, bool) & (np.asarray(traj.source_row) < 0)
            & (np.asarray(traj.v_m_s, float) > 1e-6))
    cand[0] = cand[-1] = False
    if not cand.any():
        return traj, np.arange(M)
    # next kept row from every row: the first row of its stretch (or the stretch's end) at
    # least min_move_s later; a stretch ends at the next row that is not a candidate
    fixed = np.flatnonzero(~cand)
    end = fixed[np.searchsorted(fixed, np.arange(M), side="right").clip(max=fixed.size - 1)]
    nxt = np.minimum(np.searchsorted(t, t + min_move_s * (1 - 1e-9), side="left"), end)
    keep = ~cand
    front = fixed[:-1][cand[fixed[:-1] + 1]]          # anchors that start a stretch
    while front.size:
        front = nxt[front]
        front = front[cand[front]]
        keep[front] = True
    # the last kept row of a stretch too close to its end goes (the move before it then lasts
    # longer than the minimum)
    k_idx = np.flatnonzero(keep)
    nk = np.append(k_idx[1:], M - 1)
    late = cand[k_idx] & (t[nk] - t[k_idx] < min_move_s) & ~cand[nk]
    keep[k_idx[late]] = False
    for _ in range(20):
        k_idx = np.flatnonzero(keep)
        drop = np.flatnonzero(~keep)
        if drop.size == 0:
            break
        b = k_idx[np.searchsorted(k_idx, drop)]
        a = k_idx[np.searchsorted(k_idx, drop) - 1]
        f = (t[drop] - t[a]) / (t[b] - t[a])
        dev = np.abs(q[drop] - (q[a] + f[:, None] * (q[b] - q[a]))).max(axis=1)
        bad = dev > joint_tol_rad
        if not bad.any():
            break
        keep[drop[bad]] = True
    idx = np.flatnonzero(keep)
    if idx.size == M:
        return traj, idx
    return traj.take(idx), idx


SLOWED_SLACK = 0.02    # a slowed move lasting this much over the minimum gets a higher cap


def _gcode_feed_bound(untimed: Trajectory, full: Trajectory) -> np.ndarray:
    """Per row of the reduced trajectory: the slowest G-code feed of the original rows its move
    replaces (source rows after the previous row's, up to its own), inf where unknown."""
    src = np.asarray(untimed.source_row, np.int64)
    fsrc = np.asarray(full.source_row, np.int64)
    ffeed = np.asarray(full.feed_m_s, float)
    ok = fsrc >= 0
    order = np.argsort(fsrc[ok], kind="stable")
    keys, feeds = fsrc[ok][order], ffeed[ok][order]
    out = np.full(src.size, np.inf)
    if keys.size == 0 or src.size < 2:
        return out
    prev = np.concatenate(([-1], src[:-1]))
    valid = (src >= 0) & (prev >= 0) & (src > prev)
    lo = np.searchsorted(keys, prev[valid], side="right")
    hi = np.searchsorted(keys, src[valid], side="right")
    good = hi > lo
    mins = np.full(lo.size, np.inf)
    if good.any():
        mins[good] = _range_min(feeds, lo[good], hi[good])
    out[np.flatnonzero(valid)] = mins
    return out


def _range_min(values: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """min(values[lo:hi]) for every range (hi > lo), vectorised over ranges of any lengths."""
    rows, owner, start = _spans(lo - 1, hi)
    return np.minimum.reduceat(values[rows], start)


def slowed_move_caps(untimed: Trajectory, timed: Trajectory, full: Trajectory, min_s: float,
                     slack: float = SLOWED_SLACK) -> np.ndarray | None:
    """Feeds for a second timing pass. A move the reduction slowed to last min_s at its cap
    takes longer in the timed plan where it accelerates into or out of it below the cap; its
    cap goes up by the ratio of its planned time to min_s, never above the G-code's feed for
    it (`full`: the unreduced rows). None when no move would gain; the extruding rows of
    untimed and timed must correspond in order (else None)."""
    ext_in = np.flatnonzero(np.asarray(untimed.extrude, bool))
    ext_t = np.flatnonzero(np.asarray(timed.extrude, bool))
    if min_s <= 0 or ext_in.size != ext_t.size or ext_in.size == 0 or ext_t[0] == 0 \
            or ext_in[0] == 0:
        return None
    xyz = np.asarray(untimed.xyz_m, float)
    length = np.maximum(np.linalg.norm(xyz[ext_in] - xyz[ext_in - 1], axis=1), _MIN_SEG_M)
    feed = np.asarray(untimed.feed_m_s, float)
    bound = _gcode_feed_bound(untimed, full)[ext_in]
    f_in = feed[ext_in]
    at_min = np.abs(length - f_in * min_s) <= 1e-6 * min_s * np.maximum(f_in, 1e-12)
    capped = at_min & (f_in > 0) & (f_in < bound * (1 - 1e-9)) & np.isfinite(bound)
    t = np.asarray(timed.t_s, float)
    dur = t[ext_t] - t[ext_t - 1]
    long = capped & (dur > min_s * (1 + slack))
    if not long.any():
        return None
    new = feed.copy()
    rows = ext_in[long]
    new[rows] = np.minimum(bound[long], feed[rows] * dur[long] / min_s)
    return new


def undo_too_fast(untimed: Trajectory, timed: Trajectory, raised: np.ndarray,
                  before: np.ndarray, min_s: float) -> np.ndarray | None:
    """After a pass with raised caps: the moves it raised that now last less than min_s get
    their cap back (None when none does)."""
    ext_in = np.flatnonzero(np.asarray(untimed.extrude, bool))
    ext_t = np.flatnonzero(np.asarray(timed.extrude, bool))
    if ext_in.size != ext_t.size:
        return None
    t = np.asarray(timed.t_s, float)
    dur = t[ext_t] - t[ext_t - 1]
    up = raised[ext_in] > before[ext_in]
    fast = up & (dur < min_s * (1 - 1e-6))
    if not fast.any():
        return None
    out = raised.copy()
    out[ext_in[fast]] = before[ext_in[fast]]
    return out
