"""Tool orientation and joints for every extrusion point (pipeline steps 3 and 4).

Three stages, each linear in the number of points:
1. axis (orient_axis): d* = -n clipped to the tilt cone and smoothed per mm of path, one banded
   solve for all runs; points whose d* is outside the cone sit exactly on the cone boundary.
2. spin + branch (orient_spin): closed-form IK over a sweep of spins at stations every few mm of
   each run; per run the IK branch feasible everywhere with the largest worst margin; spin path by
   a Viterbi programme (margin comfort vs spin rate per mm), interpolated and smoothed; IK at every
   point with the run's branch, J4/J6 (and any joint) unwrapped along the run and shifted by 2*pi*k
   into the limits.
3. refinement (orient_refine): where a margin still binds, windows of points are re-solved by
   IPOPT over the joints with the CasADi FK built from the pinocchio chain (warm start = stage 2).

All three stages work run by run, so the points are processed in blocks of whole runs
(OrientOptions.block_points): memory stays bounded and the cost per point stays flat up to
millions of points.

Infeasible points are not an exception here: they get a REACH_* code and are listed in the
report; the CLI decides (exit 3).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from . import kinematics as kin
from .errors import InputError
from .orient_axis import (arc_steps_mm, axis_rate_deg_mm, axis_turn_deg, clip_tilt_vector,
                          plan_axes, seed_axes_rotation, smooth_along_runs, tilt_deg,
                          tilt_vector, tool_rotation)
from .orient_spin import (Limits, center_joints_in_limits, choose_branches, continue_runs,
                          flange_targets, group_bounds, node_cost, pick_stations, score_deg,
                          sweep_scores, unwrap_groups, viterbi_spin)
from .progress import Progress
from .toolpath import Toolpath
from .trajectory import (REACH_BRANCH, REACH_JOINT_LIMIT, REACH_OK, REACH_POSITION,
                         REACH_REASONS, REACH_TILT, REACH_WRIST, Trajectory)

METHODS = ("optimize", "clip", "seed")


@dataclass(frozen=True)
class OrientOptions:
    max_tilt_deg: float = 40.0
    joint_margin_deg: float = 5.0       # keep this far from every joint limit
    wrist_margin_deg: float = 10.0      # keep |q5| at least this
    smooth_mm: float = 1.5              # axis smoothing length along the path (0 = none)
    curve_mm: float = 2.0               # axis turn-rate smoothing length (0 = none): evens out
                                        # the turn rate, which the wrist must accelerate through
    method: str = "optimize"            # optimize | clip | seed
    place: str = "center"               # center | gcode | X,Y (mm)
    n_spins: int = 12                   # candidate spins of the sweep (evenly over 360 deg)
    station_mm: float = 5.0             # arc length between sweep stations
    max_stations_per_run: int = 2000
    comfort_deg: float = 15.0           # margins below this (beyond the required) cost in the DP
    wrist_comfort_deg: float = 45.0     # |q5| below this costs in the DP (a bent wrist moves less)
    wrist_weight: float = 0.05          # ... this much per deg^2 of shortfall and (deg/mm)^2 of
                                        # the run's mean tool turn rate (planar runs: no cost)
    spin_weight: float = 20.0           # DP cost of a spin change: weight * dspin^2 / ds_mm
    spin_smooth_mm: float = 3.0         # spin smoothing length after the DP
    refine: bool = True
    refine_below_deg: float = 0.5       # refine where the slack is below this
    refine_depth_deg: float = 15.0      # ... but not where a limit is violated by more than this
    window: int = 200
    overlap: int = 50
    block_points: int = 50_000          # points per block of whole runs (cache-sized work)

    def validate(self) -> None:
        if self.method not in METHODS:
            raise InputError(f"unknown orientation method '{self.method}' "
                             f"(choose {', '.join(METHODS)})")
        if not 0.0 < self.max_tilt_deg < 90.0:
            raise InputError(f"--max-tilt must be between 0 and 90 deg, not {self.max_tilt_deg}")
        if self.joint_margin_deg < 0 or self.wrist_margin_deg < 0:
            raise InputError("joint and wrist margins must not be negative")
        for name, flag in (("smooth_mm", "--smooth"), ("curve_mm", "--smooth-turn")):
            if not 0 <= getattr(self, name) < np.inf:
                raise InputError(f"{flag} must be a number of mm >= 0, not {getattr(self, name)}")
        if self.n_spins < 1 or self.window < 3 or not 0 <= self.overlap < self.window - 1:
            raise InputError("orientation sweep/window settings out of range")


@dataclass(frozen=True)
class OrientReport:
    points: int
    method: str
    offset_mm: tuple[float, float, float]
    tilt_max_deg: float
    tilt_p95_deg: float
    clipped_points: int                  # d* outside the cone
    deviation_mean_deg: float            # angle(tool z, d*) where d* is inside the cone
    deviation_p95_deg: float
    deviation_max_deg: float
    clipped_boundary_error_deg: float    # max |tilt - max_tilt| where d* is outside the cone
    axis_rate_max_deg_mm: float
    axis_rate_p99_deg_mm: float
    joint_margin_min_deg: tuple[float, ...]   # per joint, distance to the datasheet limit
    q5_min_abs_deg: float
    branch_changes_in_runs: int
    j6_travel_deg: float                 # summed |dq6| inside runs
    joint_rate_max_deg_mm: float         # largest joint step per mm of path inside runs
    stations: int
    refined_points: int
    refine_windows: int
    refine_failures: int
    unreachable_count: int
    unreachable: list = field(default_factory=list)   # dicts: index, layer, xyz_mm, reason
    solve_s: float = 0.0
    stage_s: dict = field(default_factory=dict)


# ---- placement ---------------------------------------------------------------------------------

def part_bottom_z_mm(tp: Toolpath, pts: np.ndarray) -> float:
    """Z of the part's underside in the G-code frame: the lowest extrusion less one first-layer
    height, because the nozzle prints the first layer that far above the bed. A flat-bed slicer's
    first layer sits within a millimetre of z = 0, and then the G-code's own bed (z = 0) is kept;
    otherwise (a part sliced onto a raised or curved bed) the first-layer height is the gap between
    the two lowest layers."""
    zmin = float(pts[:, 2].min())
    if zmin <= 1.0:
        return 0.0
    ext = tp.extrude & (tp.layer >= 0)
    layer_low = np.full(tp.n_layers, np.inf)
    np.minimum.at(layer_low, tp.layer[ext], tp.xyz_mm[ext, 2])
    levels = np.unique(np.round(layer_low[np.isfinite(layer_low)], 3))
    first_h = float(np.clip(levels[1] - levels[0], 0.05, 1.0)) if levels.size > 1 else 0.2
    return zmin - first_h


def place(tp: Toolpath, mode: str = "center") -> np.ndarray:
    """G-code -> wobj offset (mm, (3,)): center | gcode | "X,Y" (centre of the extrusion box there,
    the part's underside on z = 0, see part_bottom_z_mm)."""
    rows = tp.extrusion_points()
    pts = tp.xyz_mm[rows] if len(rows) else tp.xyz_mm
    if len(pts) == 0 or mode == "gcode":
        return np.zeros(3)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    lo[2] = part_bottom_z_mm(tp, pts)
    centre = 0.5 * (lo[:2] + hi[:2])
    if mode == "center":
        target = np.zeros(2)
    else:
        try:
            parts = [float(v) for v in mode.split(",")]
        except ValueError:
            parts = []
        if len(parts) != 2 or not np.all(np.isfinite(parts)):
            raise InputError(f"--place must be center, gcode or X,Y in mm, not '{mode}'")
        target = np.array(parts)
    return np.array([target[0] - centre[0], target[1] - centre[1], -lo[2]])


# ---- helpers -----------------------------------------------------------------------------------

def _groups(tp: Toolpath, rows: np.ndarray) -> np.ndarray:
    """Run a point belongs to for branch purposes: its own run, or for a run's start point (a
    travel end) the run that follows. Points of neither get unique negative ids."""
    run = tp.run[rows].astype(np.int64)
    nxt = np.where(rows + 1 < len(tp), tp.run[np.minimum(rows + 1, len(tp) - 1)], -1)
    g = np.where(run >= 0, run, nxt)
    lonely = g < 0
    g[lonely] = -1 - np.arange(int(lonely.sum()))
    return g


def _cumulative_s(ds: np.ndarray, group: np.ndarray) -> np.ndarray:
    """Arc length from each group's first point."""
    c = np.cumsum(ds)
    starts, lengths = group_bounds(group)
    return c - np.repeat(c[starts], lengths)


def _interp_by_group(s_all: np.ndarray, group: np.ndarray, idx: np.ndarray,
                     values: np.ndarray) -> np.ndarray:
    """Piecewise-linear interpolation of station values along each group's arc length."""
    starts, lengths = group_bounds(group)
    rank = np.repeat(np.arange(len(starts)), lengths).astype(float)
    span = (s_all.max() if len(s_all) else 0.0) + 1.0
    key = rank * span + s_all
    return np.interp(key, key[idx], values)


def _pick_branch_q(qall: np.ndarray, branch: np.ndarray) -> np.ndarray:
    return np.take_along_axis(qall, branch[:, None, None], axis=1)[:, 0, :]


def _ik_branch(cell, xyz_m: np.ndarray, R: np.ndarray, branch: np.ndarray,
               chunk: int = 100_000) -> np.ndarray:
    out = np.empty((len(xyz_m), 6))
    for a in range(0, len(xyz_m), chunk):
        b = min(len(xyz_m), a + chunk)
        T = flange_targets(cell, xyz_m[a:b], R[a:b])
        out[a:b] = _pick_branch_q(kin.ik(cell.robot, T), branch[a:b])
    return out


def _finish_joints(q: np.ndarray, group: np.ndarray, lim: Limits) -> np.ndarray:
    """Continuous joints along each run, each run moved by 2*pi*k to sit best inside limits,
    or to continue the run before it where that stays comfortably inside them."""
    q = unwrap_groups(q, group)
    q = center_joints_in_limits(q, group, lim.lower, lim.upper)
    return continue_runs(q, group, lim.lower, lim.upper, np.radians(15.0))


def _slack_deg(q: np.ndarray, lim: Limits) -> np.ndarray:
    """Slack of the actual joints (no 2*pi equivalents): the executed values must be in limits."""
    s = np.minimum(q - lim.lower, lim.upper - q).min(axis=1)
    s = np.minimum(s, np.abs(q[:, 4]) - lim.wrist_rad)
    s = np.degrees(s)
    return np.where(np.isfinite(s), s, -np.inf)


def _windows(bad: np.ndarray, group: np.ndarray, window: int, overlap: int,
             pad: int) -> list[tuple[int, int]]:
    """Windows (start, stop) covering the bad points (+pad) inside their group, overlapping."""
    n = len(bad)
    if not bad.any():
        return []
    idx = np.flatnonzero(bad)
    lo = np.maximum(idx - pad, 0)
    hi = np.minimum(idx + pad + 1, n)
    d = np.zeros(n + 1, int)
    np.add.at(d, lo, 1)
    np.add.at(d, hi, -1)
    mark = np.cumsum(d[:-1]) > 0
    # cut at group borders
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


# ---- stages ------------------------------------------------------------------------------------

_SOLVERS: dict = {}     # (robot model, TCP in the last joint frame, weights) -> WindowSolver

def _spin_stage(cell, opts: OrientOptions, lim: Limits, xyz_m, axis, group, ds, s_mm, fixed_spin):
    """Stations, sweep, per-run branch and spin (continuous, per point)."""
    spins = np.linspace(-np.pi, np.pi, opts.n_spins, endpoint=False)
    st = pick_stations(s_mm, group, opts.station_mm, opts.max_stations_per_run)
    use_wrist = opts.wrist_weight > 0 and opts.wrist_comfort_deg > 0 and not fixed_spin
    wrist = np.empty((len(st), len(spins), 8), np.float32) if use_wrist else None
    score = sweep_scores(kin, cell, xyz_m[st], axis[st], spins, lim, wrist_deg=wrist)  # (S, K, 8)
    sgroup = group[st]
    if fixed_spin:
        # one spin for the whole run: the (spin, branch) with the best worst-station margin
        starts, lengths = group_bounds(sgroup)
        okc = np.add.reduceat((score >= 0).astype(np.int64), starts, axis=0)   # (R, K, B)
        worst = np.minimum.reduceat(np.where(np.isfinite(score), score, -1e6), starts, axis=0)
        key = (okc * 1e4 + np.clip(worst, -999, 999)).reshape(len(starts), -1)
        kb = np.argmax(key, axis=1)
        k_run, b_run = kb // score.shape[2], kb % score.shape[2]
        sizes = group_bounds(group)[1]
        return np.repeat(spins[k_run], sizes), np.repeat(b_run, sizes), len(st), None
    best = score.max(axis=1)                                              # (S, B)
    b_run, _ = choose_branches(best, sgroup)
    starts, lengths = group_bounds(sgroup)
    b_st = np.repeat(b_run, lengths)
    sc = np.take_along_axis(score, b_st[:, None, None], axis=2)[:, :, 0]    # (S, K)
    # runs whose branch is feasible at some station (elsewhere a refinement has nothing to
    # start from)
    hope = np.repeat(np.logical_or.reduceat(sc.max(axis=1) >= 0, starts), group_bounds(group)[1])
    ds_st = np.zeros(len(st))
    ds_st[1:] = np.diff(s_mm[st])
    ds_st[np.concatenate(([True], sgroup[1:] != sgroup[:-1]))] = 0.0
    wr = weight = None
    if use_wrist:
        wr = np.take_along_axis(wrist, b_st[:, None, None], axis=2)[:, :, 0]
        # the wrist only matters where the tool axis turns along the run: weight by the run's
        # mean turn rate squared (planar runs keep the margin-only cost)
        gst, _ = group_bounds(group)
        turn = axis_turn_deg(axis)                  # deg turned on each step, inside a run
        turn[1:][group[1:] != group[:-1]] = 0.0
        run_len = np.add.reduceat(ds, gst)
        rate = np.add.reduceat(turn, gst) / np.maximum(run_len, 1e-9)
        # every run has stations (its first and last point at least), in the same order
        weight = opts.wrist_weight * np.repeat(rate ** 2, lengths)[:, None]
    cost = node_cost(sc, opts.comfort_deg, wr, opts.wrist_comfort_deg, weight)
    k = viterbi_spin(cost, ds_st, sgroup, spins, opts.spin_weight)
    spin_st = unwrap_groups(spins[k], sgroup)
    spin = _interp_by_group(s_mm, group, st, spin_st)
    if opts.spin_smooth_mm > 0:
        spin = smooth_along_runs(spin, ds, group, opts.spin_smooth_mm)
    sizes = group_bounds(group)[1]
    return spin, np.repeat(b_run, sizes), len(st), hope


def _refine(cell, opts: OrientOptions, lim: Limits, q, xyz_m, R_target, axis_ref, group, ds,
            slack, hope):
    from .casadi_kin import fk_function
    from .orient_refine import WindowSolver, RefineWeights
    # refine where a margin binds or is slightly violated; far beyond a limit a local NLP does
    # not recover (it would only burn iterations), those points go to the report
    bad = (slack < opts.refine_below_deg) & (slack > -opts.refine_depth_deg)
    bad &= np.isfinite(q).all(axis=1)
    if hope is not None:
        bad &= hope
    wins = _windows(bad, group, opts.window, opts.overlap, pad=10)
    if not wins:
        return q, R_target, np.zeros(len(q), bool), 0, 0
    robot = cell.robot
    wobj = np.asarray(cell.wobj, float)
    tail = kin.tool0_placement(robot) @ np.asarray(cell.tool.tcp, float)
    weights = RefineWeights(axis_smooth_mm=max(3.0 * opts.smooth_mm, 0.5))
    key = (robot.urdf, tail.tobytes(), weights)
    solver = _SOLVERS.get(key)
    if solver is None:      # NLPs are built once per window length and kept for later blocks
        solver = _SOLVERS[key] = WindowSolver(fk_function(kin.chain(robot), tail), weights)
    tail_tcp = np.asarray(cell.tool.tcp, float)
    p_base = xyz_m @ wobj[:3, :3].T + wobj[:3, 3]
    z_base = axis_ref @ wobj[:3, :3].T
    down = -wobj[:3, 2]
    cos_t = float(np.cos(np.radians(opts.max_tilt_deg)))
    q = q.copy()
    refined = np.zeros(len(q), bool)
    fails = 0
    sl = slack.copy()
    given_up = set()
    for a, b in wins:
        qa = q[a:b]
        if not np.isfinite(qa).all() or group[a] in given_up:
            fails += 1
            continue
        lower, upper = lim.lower.copy(), lim.upper.copy()
        if np.median(qa[:, 4]) >= 0:        # keep the branch's wrist side
            lower[4] = max(lower[4], lim.wrist_rad)
        else:
            upper[4] = min(upper[4], -lim.wrist_rad)
        # pin a window end to its current joints where it joins a neighbour, so windows meet
        # without a kink; tiny windows stay free (pinning would over-constrain them)
        big = b - a >= 3
        pin_first = big and a > 0 and group[a - 1] == group[a] and sl[a] >= 0
        pin_last = big and b < len(q) and group[b] == group[b - 1] and sl[b - 1] >= 0
        lower, upper = lower + 1e-7, upper - 1e-7      # land inside, not on, the bounds
        ds_w = ds[a:b].copy()
        ds_w[0] = 0.0
        qn, ok = solver.solve(qa, p_base[a:b], z_base[a:b], ds_w, down, cos_t + 1e-12,
                              lower, upper, pin_first, pin_last)
        new_sl = _slack_deg(qn, lim)
        Tn = kin.fk(robot, qn) @ tail_tcp
        pos_err = np.linalg.norm(Tn[:, :3, 3] - p_base[a:b], axis=1).max()
        tilt_ok = np.all(Tn[:, :3, 2] @ down >= cos_t - 1e-12)
        # accept when IPOPT converged, the poses hold and no margin got worse than before
        if ok and pos_err < 1e-7 and tilt_ok and np.all(new_sl >= np.minimum(sl[a:b], 0.0)):
            q[a:b] = qn
            sl[a:b] = new_sl
            refined[a:b] = True
        else:
            fails += 1
            # a run whose window cannot be repaired is rarely repaired further on: its points go
            # to the report instead of costing a failed NLP per window
            given_up.add(group[a])
    if refined.any():
        T = kin.fk(robot, q[refined]) @ np.asarray(cell.tool.tcp, float)
        Tw = np.linalg.inv(wobj) @ T
        R_target = R_target.copy()
        R_target[refined] = Tw[:, :3, :3]
    return q, R_target, refined, len(wins), fails


def _classify(cell, lim: Limits, xyz_m, axis, dstar, branch, bad_idx, spins) -> np.ndarray:
    """REACH_* reason for each failing point, from a full sweep of spins and branches."""
    codes = np.full(len(bad_idx), REACH_JOINT_LIMIT, np.int8)
    if len(bad_idx) == 0:
        return codes
    sc = sweep_scores(kin, cell, xyz_m[bad_idx], axis[bad_idx], spins, lim)     # (F, K, 8)
    anysol = np.isfinite(sc).any(axis=(1, 2))
    # joints alone (without the wrist condition)
    nowrist = Limits(lim.lower, lim.upper, -np.inf)
    scj = sweep_scores(kin, cell, xyz_m[bad_idx], axis[bad_idx], spins, nowrist)
    feas_any = (sc >= 0).any(axis=(1, 2))
    feas_own = (np.take_along_axis(sc, branch[bad_idx][:, None, None], 2)[:, :, 0] >= 0).any(1)
    joint_ok = (scj >= 0).any(axis=(1, 2))
    codes[:] = np.where(joint_ok, REACH_WRIST, REACH_JOINT_LIMIT)
    codes[feas_any & ~feas_own] = REACH_BRANCH
    # feasible on its own branch with another spin: the joint that failed tells the reason
    if (~anysol).any():
        # out of reach with the cone axis: tilt if the unclipped wanted axis reaches it
        miss = np.flatnonzero(~anysol)
        sd = sweep_scores(kin, cell, xyz_m[bad_idx[miss]], dstar[bad_idx[miss]], spins, lim)
        codes[miss] = np.where(np.isfinite(sd).any(axis=(1, 2)), REACH_TILT, REACH_POSITION)
    return codes


# ---- public API --------------------------------------------------------------------------------

def _blocks(group: np.ndarray, size: int) -> list[tuple[int, int]]:
    """Cut the points into blocks of whole runs of about `size` points (runs are independent)."""
    starts, _ = group_bounds(group)
    n = len(group)
    if n == 0:
        return []
    cuts = [0]
    # the first run start at or after each multiple of size
    for target in range(size, n, size):
        k = int(np.searchsorted(starts, target))
        if k < len(starts) and starts[k] > cuts[-1]:
            cuts.append(int(starts[k]))
    cuts.append(n)
    return list(zip(cuts[:-1], cuts[1:]))


def _plan_block(cell, opts: OrientOptions, lim: Limits, xyz_mm, n, group, stage_s) -> dict:
    """Stages 1-3 for a block of whole runs."""
    robot = cell.robot
    xyz_m = xyz_mm * 1e-3
    ds = arc_steps_mm(xyz_mm, group)
    s_mm = _cumulative_s(ds, group)
    N = len(group)

    # 1. axis
    t = time.perf_counter()
    stations = 0
    hope = None
    if opts.method == "seed":
        R = seed_axes_rotation(n)
        axis = R[:, :, 2]
    else:
        smooth = opts.smooth_mm if opts.method == "optimize" else 0.0
        curve = opts.curve_mm if opts.method == "optimize" else 0.0
        axis, _ = plan_axes(n, xyz_mm, group, opts.max_tilt_deg, smooth, curve)
    t1 = time.perf_counter()
    stage_s["axis"] += t1 - t

    # 2. spin + branch, IK at every point
    if opts.method == "seed":
        qall = kin.ik(robot, flange_targets(cell, xyz_m, R))
        b_run, _ = choose_branches(score_deg(qall, lim), group)
        branch = np.repeat(b_run, group_bounds(group)[1])
        q = _pick_branch_q(qall, branch)
        del qall
    else:
        spin, branch, stations, hope = _spin_stage(cell, opts, lim, xyz_m, axis, group, ds, s_mm,
                                             fixed_spin=opts.method == "clip")
        R = tool_rotation(axis, spin)
        q = _ik_branch(cell, xyz_m, R, branch)
    q = _finish_joints(q, group, lim)
    slack = _slack_deg(q, lim)
    t2 = time.perf_counter()
    stage_s["spin_ik"] += t2 - t1

    # 3. refinement where margins bind
    refined = np.zeros(N, bool)
    n_win = fails = 0
    if opts.method == "optimize" and opts.refine:
        q, R, refined, n_win, fails = _refine(cell, opts, lim, q, xyz_m, R, axis, group, ds,
                                              slack, hope)
        slack = _slack_deg(q, lim)
    stage_s["refine"] += time.perf_counter() - t2
    # what is executed: the branch read back from the joints, pose as quaternion
    br = branch.copy()
    finite = np.isfinite(q).all(axis=1)
    br[finite] = kin.branch_of(robot, q[finite])
    return dict(R=R, quat=kin.matrix_to_quat(R), tilt=tilt_deg(R[:, :, 2]), q=q, branch=br,
                plan_branch=branch, slack=slack, ds=ds, refined=refined, n_win=n_win,
                fails=fails, stations=stations)


def plan_orientation(tp: Toolpath, normals, cell, opts: OrientOptions = OrientOptions(),
                     progress: Progress = None) -> tuple[Trajectory, OrientReport]:
    """Tool pose and joints for every row of `normals` (extrusion points incl. run starts)."""
    opts.validate()
    t0 = time.perf_counter()
    stage_s = {"axis": 0.0, "spin_ik": 0.0, "refine": 0.0}
    order = np.argsort(np.asarray(normals.rows), kind="stable")
    rows = np.asarray(normals.rows, np.int64)[order]
    n = np.asarray(normals.normal, float)[order]
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    N = len(rows)
    offset = place(tp, opts.place)
    xyz_mm = tp.xyz_mm[rows] + offset
    xyz_m = xyz_mm * 1e-3
    group = _groups(tp, rows)
    robot = cell.robot
    lim = Limits.of(robot, opts.joint_margin_deg, opts.wrist_margin_deg)
    dstar = -n
    _, clipped = clip_tilt_vector(tilt_vector(dstar), np.radians(opts.max_tilt_deg))
    if progress:
        progress(0, N)

    # stages 1-3 per block of whole runs: every stage is per run, and blocks that fit the CPU
    # caches keep the cost per point flat from thousands to millions of points
    axis_out = np.empty((N, 3))
    quat = np.empty((N, 4))
    tilt = np.empty(N)
    q = np.empty((N, 6))
    branch = np.empty(N, np.int64)
    br_actual = np.empty(N, np.int64)
    slack = np.empty(N)
    ds = np.empty(N)
    refined = np.zeros(N, bool)
    n_win = fails = stations = 0
    for a, b in _blocks(group, opts.block_points):
        out = _plan_block(cell, opts, lim, xyz_mm[a:b], n[a:b], group[a:b], stage_s)
        axis_out[a:b], quat[a:b], tilt[a:b] = out["R"][:, :, 2], out["quat"], out["tilt"]
        q[a:b], branch[a:b], br_actual[a:b] = out["q"], out["plan_branch"], out["branch"]
        slack[a:b], ds[a:b], refined[a:b] = out["slack"], out["ds"], out["refined"]
        n_win += out["n_win"]
        fails += out["fails"]
        stations += out["stations"]
        if progress:
            progress(b, N)

    # 4. what is executed, and what fails
    t = time.perf_counter()
    spins = np.linspace(-np.pi, np.pi, max(opts.n_spins, 36), endpoint=False)
    bad = ~(slack >= 0)
    tilt_bad = tilt > opts.max_tilt_deg + 1e-9     # only the seed method can exceed it
    code = np.zeros(N, np.int8)
    bad_idx = np.flatnonzero(bad)
    code[bad_idx] = _classify(cell, lim, xyz_m, axis_out, dstar, branch, bad_idx, spins)
    code[tilt_bad & (code == REACH_OK)] = REACH_TILT
    stage_s["check"] = time.perf_counter() - t

    traj = _trajectory(tp, rows, xyz_m, quat, n, tilt, q, br_actual, code)
    report = _report(opts, offset, tilt, axis_out, dstar, clipped, ds, q, robot, br_actual,
                     group, refined, n_win, fails, stations, code, tp, rows, xyz_mm, stage_s,
                     time.perf_counter() - t0)
    return traj, report


def _trajectory(tp, rows, xyz_m, quat, n, tilt, q, branch, code) -> Trajectory:
    prev = np.maximum(rows - 1, 0)
    seg_m = np.linalg.norm(tp.xyz_mm[rows] - tp.xyz_mm[prev], axis=1) * 1e-3
    ext = tp.extrude[rows]
    e_per_m = np.where(ext & (seg_m > 0), tp.e_mm[rows] / np.where(seg_m > 0, seg_m, 1.0), 0.0)
    return Trajectory(
        xyz_m=xyz_m, quat_wxyz=quat, normal=n, tilt_deg=tilt, q_rad=q,
        extrude=ext.copy(), layer=tp.layer[rows].astype(np.int32),
        run=tp.run[rows].astype(np.int32), feed_m_s=tp.feed_mm_s[rows] * 1e-3,
        e_per_m=e_per_m, source_row=rows.astype(np.int64), branch=branch.astype(np.int8),
        unreachable=code)


def _report(opts, offset, tilt, axis, dstar, clipped, ds, q, robot, branch, group, refined,
            n_win, fails, stations, code, tp, rows, xyz_mm, stage_s, total) -> OrientReport:
    N = len(tilt)
    dev = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", axis, dstar), -1, 1)))
    inside = ~clipped

    def stat(x, f):
        return float(f(x)) if len(x) else 0.0
    rate = axis_rate_deg_mm(axis, ds)
    finite = np.isfinite(q).all(axis=1)
    qf = q[finite]
    jm = np.degrees(np.minimum(qf - robot.lower_rad, robot.upper_rad - qf).min(axis=0)) \
        if len(qf) else np.full(6, np.nan)
    same = np.zeros(N, bool)
    same[1:] = group[1:] == group[:-1]
    changes = int((same[1:] & (branch[1:] != branch[:-1])).sum()) if N else 0
    # J6 travel while extruding (between runs the robot is free to travel)
    j6 = float(np.degrees(np.nansum(np.abs(np.diff(q[:, 5])) * same[1:]))) if N > 1 else 0.0
    if N > 1:
        step = np.degrees(np.abs(np.diff(q, axis=0))).max(axis=1)
        jr = step / np.maximum(ds[1:], 0.05)
        jr = float(np.nanmax(np.where(same[1:], jr, 0.0)))
    else:
        jr = 0.0
    bad = np.flatnonzero(code != REACH_OK)
    listed = [{"index": int(i), "layer": int(tp.layer[rows[i]]),
               "xyz_mm": [float(v) for v in xyz_mm[i]], "reason": REACH_REASONS[int(code[i])]}
              for i in bad[:10_000]]
    return OrientReport(
        points=N, method=opts.method, offset_mm=tuple(float(v) for v in offset),
        tilt_max_deg=stat(tilt, np.max), tilt_p95_deg=stat(tilt, lambda x: np.percentile(x, 95)),
        clipped_points=int(clipped.sum()),
        deviation_mean_deg=stat(dev[inside], np.mean),
        deviation_p95_deg=stat(dev[inside], lambda x: np.percentile(x, 95)),
        deviation_max_deg=stat(dev[inside], np.max),
        clipped_boundary_error_deg=stat(np.abs(tilt[clipped] - opts.max_tilt_deg), np.max),
        axis_rate_max_deg_mm=stat(rate, np.max),
        axis_rate_p99_deg_mm=stat(rate, lambda x: np.percentile(x, 99)),
        joint_margin_min_deg=tuple(float(v) for v in jm),
        q5_min_abs_deg=stat(np.degrees(np.abs(qf[:, 4])), np.min),
        branch_changes_in_runs=changes, j6_travel_deg=j6, joint_rate_max_deg_mm=jr,
        stations=int(stations),
        refined_points=int(refined.sum()), refine_windows=int(n_win), refine_failures=int(fails),
        unreachable_count=int(len(bad)), unreachable=listed, solve_s=float(total),
        stage_s={k: float(v) for k, v in stage_s.items()})
