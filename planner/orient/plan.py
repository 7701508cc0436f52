"""The orientation of a whole toolpath: every run through the fast path and the repair, the runs
that still fail through the search, then the binding constraint of what remains.

Runs are independent, so the points are processed in blocks of whole runs
(OrientOptions.block_points): memory stays bounded and the cost per point stays flat up to
millions of points. Infeasible points are not an exception here: they get a REACH_* code and are
listed in the report; the CLI decides (exit 3).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

from .. import kinematics as kin
from ..progress import Progress
from ..toolpath import Toolpath
from ..trajectory import REACH_OK, REACH_REASONS, REACH_TILT, Trajectory
from .axis import (axis_rate_deg_mm, clip_tilt_vector, plan_axes, seed_axes_rotation, tilt_deg,
                   tilt_vector, tool_rotation)
from .classify import classify
from .joints import finish_joints, ik_on_branch, pick_branch_q, slack_deg
from .options import FILE_DIRECTION_DEV_DEG, OrientOptions, OrientReport
from .place import place
from .repair import RepairBudget, RefineWeights, RepairCounts, repair
from .runs import arc_steps_mm, blocks, cumulative_s, group_bounds, groups_of
from .spin import Limits, choose_branches, flange_targets, plan_spins, score_deg


@dataclass(frozen=True)
class Strategy:
    """One way of planning a set of runs; the search tries several on the runs that fail."""
    name: str = "fast path"
    method: str = "optimize"              # optimize | clip | seed
    axis_tilt_deg: float | None = None    # cone of the axis stage (None: the user's --max-tilt)
    margin_boost_deg: float = 0.0         # branch and spin chosen as if margins were this larger
    exclude: np.ndarray | None = None     # (R, 8) bool: branches each run must not take
    repair: bool = True
    repair_grow: int = 2                  # retries of a failed repair window (larger budget)


@dataclass
class RunPlan:
    """One attempt's result over a set of whole runs (arrays per point)."""
    R: np.ndarray            # (N,3,3) tool rotation in the wobj frame
    q: np.ndarray            # (N,6) joints (NaN where the branch has no solution)
    branch: np.ndarray       # (N,) planned IK branch
    slack: np.ndarray        # (N,) deg, min over joints and wrist (-inf: no joints)
    refined: np.ndarray      # (N,) bool: joints changed by the repair
    stations: int
    counts: RepairCounts

    def take(self, idx: np.ndarray) -> "RunPlan":
        return RunPlan(self.R[idx], self.q[idx], self.branch[idx], self.slack[idx],
                       self.refined[idx], 0, RepairCounts())

    def put(self, idx: np.ndarray, other: "RunPlan") -> None:
        self.R[idx], self.q[idx], self.branch[idx] = other.R, other.q, other.branch
        self.slack[idx], self.refined[idx] = other.slack, other.refined


def attempt(cell, opts: OrientOptions, lim: Limits, xyz_mm: np.ndarray, n: np.ndarray,
            group: np.ndarray, strategy: Strategy = Strategy()) -> RunPlan:
    """axis -> spin and branch -> joints -> repair for a set of whole runs."""
    plan, axis = fast_path(cell, opts, lim, xyz_mm, n, group, strategy)
    if _repairs(opts, strategy):
        plan = repaired(cell, opts, lim, xyz_mm, group, plan, axis, strategy.repair_grow)
    return plan


def _repairs(opts: OrientOptions, strategy: Strategy) -> bool:
    return strategy.repair and opts.refine and opts.method == "optimize"


def fast_path(cell, opts: OrientOptions, lim: Limits, xyz_mm: np.ndarray, n: np.ndarray,
              group: np.ndarray, strategy: Strategy = Strategy()) -> tuple[RunPlan, np.ndarray]:
    """axis -> spin and branch -> joints for a set of whole runs; also the axes the axis stage
    chose (what the repair stays near)."""
    robot = cell.robot
    xyz_m = xyz_mm * 1e-3
    ds = arc_steps_mm(xyz_mm, group)
    s_mm = cumulative_s(ds, group)
    N = len(group)
    method = strategy.method
    lim_choice = lim
    if strategy.margin_boost_deg > 0:
        m = np.radians(strategy.margin_boost_deg)
        lim_choice = Limits(lim.lower + m, lim.upper - m, lim.wrist_rad + m)
    stations = 0
    if method == "seed":
        R = seed_axes_rotation(n)
        axis = R[:, :, 2]
        qall = kin.ik(robot, flange_targets(cell, xyz_m, R))
        b_run, _ = choose_branches(score_deg(qall, lim_choice), group, strategy.exclude)
        branch = np.repeat(b_run, group_bounds(group)[1])
        q = pick_branch_q(qall, branch)
        del qall
    else:
        tilt = opts.max_tilt_deg if strategy.axis_tilt_deg is None else strategy.axis_tilt_deg
        smooth = opts.smooth_mm if method == "optimize" else 0.0
        curve = opts.curve_mm if method == "optimize" else 0.0
        if tilt <= 0:
            axis = np.tile([0.0, 0.0, -1.0], (N, 1))
        else:
            max_dev = (opts.max_dev_deg or 0.0) if method == "optimize" else 0.0
            axis, _ = plan_axes(n, xyz_mm, group, tilt, smooth, curve, max_dev_deg=max_dev)
        spin, branch, stations = plan_spins(kin, cell, opts, lim_choice, xyz_m, axis, group, ds,
                                            s_mm, fixed_spin=method == "clip",
                                            exclude=strategy.exclude)
        R = tool_rotation(axis, spin)
        q = ik_on_branch(cell, xyz_m, R, branch)
    q = finish_joints(q, group, lim)
    return (RunPlan(R, q, branch, slack_deg(q, lim), np.zeros(N, bool), stations,
                    RepairCounts()), axis)


def repaired(cell, opts: OrientOptions, lim: Limits, xyz_mm: np.ndarray, group: np.ndarray,
             plan: RunPlan, axis: np.ndarray, grow: int = 2) -> RunPlan:
    """The fast path's plan of whole runs with the CasADi repair on its points below the
    margin. Runs are repaired independently: any set of whole runs gives the same joints."""
    budget = RepairBudget(below_deg=opts.refine_below_deg, window=opts.window,
                          overlap=opts.overlap, grow=grow)
    weights = RefineWeights(axis_smooth_mm=max(3.0 * opts.smooth_mm, 0.5))
    ds = arc_steps_mm(xyz_mm, group)
    q, refined, counts = repair(cell, lim, plan.q, xyz_mm * 1e-3, axis, group, ds, plan.branch,
                                opts.max_tilt_deg, budget, weights)
    R = plan.R
    if refined.any():
        T = kin.fk(cell.robot, q[refined]) @ np.asarray(cell.tool.tcp, float)
        R = R.copy()
        R[refined] = (np.linalg.inv(np.asarray(cell.wobj, float)) @ T)[:, :3, :3]
    return RunPlan(R, q, plan.branch, slack_deg(q, lim), refined, plan.stations, counts)


def plan_orientation(tp: Toolpath, normals, cell, opts: OrientOptions = OrientOptions(),
                     progress: Progress = None, client=None) -> tuple[Trajectory, OrientReport]:
    """Tool pose and joints for every row of `normals` (extrusion points incl. run starts).
    With a Dask `client` the repair runs on its workers, in pieces of whole runs (the runs are
    repaired independently, so the plan is the one of a single process)."""
    from .search import search
    opts.validate()
    if opts.max_dev_deg is None:    # the file's own tool directions are followed, estimates not
        opts = replace(opts, max_dev_deg=FILE_DIRECTION_DEV_DEG if tp.tool_dir is not None else 0.0)
    t0 = time.perf_counter()
    stage_s = {"fast": 0.0, "search": 0.0, "check": 0.0}
    order = np.argsort(np.asarray(normals.rows), kind="stable")
    rows = np.asarray(normals.rows, np.int64)[order]
    n = np.asarray(normals.normal, float)[order]
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    N = len(rows)
    offset = place(tp, opts.place)
    xyz_mm = tp.xyz_mm[rows] + offset
    xyz_m = xyz_mm * 1e-3
    group = groups_of(tp, rows)
    lim = Limits.of(cell.robot, opts.joint_margin_deg, opts.wrist_margin_deg)
    dstar = -n
    _, clipped = clip_tilt_vector(tilt_vector(dstar), np.radians(opts.max_tilt_deg))
    if progress:
        progress(0, N)

    # the fast path and the repair, block by block of whole runs
    t = time.perf_counter()
    plan = RunPlan(np.empty((N, 3, 3)), np.empty((N, 6)), np.empty(N, np.int64), np.empty(N),
                   np.zeros(N, bool), 0, RepairCounts())
    cuts = blocks(group, opts.block_points)
    strategy = Strategy(method=opts.method)
    if client is None:
        for a, b in cuts:
            out = attempt(cell, opts, lim, xyz_mm[a:b], n[a:b], group[a:b], strategy)
            plan.put(np.arange(a, b), out)
            plan.stations += out.stations
            plan.counts.add(out.counts)
            if progress:
                progress(b, N)
    else:
        _on_workers(client, cell, opts, lim, xyz_mm, n, group, cuts, strategy, plan, progress)
    stage_s["fast"] = time.perf_counter() - t

    # the runs that still fail: further strategies, then splits
    t = time.perf_counter()
    found = search(cell, opts, lim, xyz_mm, n, dstar, group, plan) \
        if opts.method == "optimize" and opts.search else None
    stage_s["search"] = time.perf_counter() - t

    # what is executed, and what fails
    t = time.perf_counter()
    splits = found.splits if found else {}
    order_rows, dup = _with_splits(N, splits)
    R = plan.R[order_rows].copy()
    q = plan.q[order_rows].copy()
    br_plan = plan.branch[order_rows].copy()
    for pos, k in zip(np.flatnonzero(dup), order_rows[dup]):
        R[pos], q[pos], br_plan[pos] = splits[int(k)]
    slack = slack_deg(q, lim)
    axis_out = R[:, :, 2]
    tilt = tilt_deg(axis_out)
    bad = ~(slack >= 0)
    code = np.zeros(len(order_rows), np.int8)
    alone = np.zeros(len(order_rows), bool)
    bad_idx = np.flatnonzero(bad)
    if bad_idx.size:
        code[bad_idx], alone[bad_idx] = classify(
            cell, lim, xyz_m[order_rows[bad_idx]], q[bad_idx], axis_out[bad_idx],
            dstar[order_rows[bad_idx]], br_plan[bad_idx], opts.max_tilt_deg)
    tilt_bad = tilt > opts.max_tilt_deg + 1e-9     # only the seed method can exceed it
    code[tilt_bad & (code == REACH_OK)] = REACH_TILT
    stage_s["check"] = time.perf_counter() - t

    br = br_plan.copy()
    finite = np.isfinite(q).all(axis=1)
    br[finite] = kin.branch_of(cell.robot, q[finite])
    quat = kin.matrix_to_quat(R)
    traj = _trajectory(tp, rows, order_rows, dup, xyz_m, quat, n, tilt, q, br, code)
    report = _report(opts, offset, tilt, axis_out, dstar[order_rows], clipped[order_rows], q,
                     cell.robot, br, group[order_rows], dup, plan, found, code, alone, tp,
                     rows, order_rows, xyz_mm, stage_s, time.perf_counter() - t0)
    return traj, report


def _on_workers(client, cell, opts: OrientOptions, lim: Limits, xyz_mm: np.ndarray,
                n: np.ndarray, group: np.ndarray, cuts: list, strategy: Strategy,
                plan: RunPlan, progress: Progress = None) -> None:
    """The fast path block by block here (it is cheap), then the repair on the Dask workers in
    pieces of whole runs holding about equal shares of the points below the margin (the repair
    is most of the work, and it sits where the cell is hard, not evenly over the blocks). The
    runs are repaired independently, so the plan is the one of a single process."""
    N = len(group)
    axis = np.empty((N, 3))
    for a, b in cuts:
        out, ax = fast_path(cell, opts, lim, xyz_mm[a:b], n[a:b], group[a:b], strategy)
        plan.put(np.arange(a, b), out)
        plan.stations += out.stations
        axis[a:b] = ax
    if not _repairs(opts, strategy):
        return
    starts, lengths = group_bounds(group)
    bad = np.add.reduceat((plan.slack < opts.refine_below_deg).astype(np.int64), starts)
    if not bad.any():
        return
    workers = max(1, len(client.scheduler_info().get("workers", {})))
    # several pieces per worker, so that one long hard piece does not leave the others idle
    share = np.cumsum(bad) / bad.sum()
    piece_of_run = np.minimum((share * 8 * workers - 1e-9).astype(np.int64), 8 * workers - 1)
    pieces = []
    for k in np.unique(piece_of_run[bad > 0]):
        runs = np.flatnonzero(piece_of_run == k)
        a, b = int(starts[runs[0]]), int(starts[runs[-1]] + lengths[runs[-1]])
        pieces.append((a, b))
    futures = [client.submit(repaired, cell, opts, lim, xyz_mm[a:b], group[a:b],
                             plan.take(np.arange(a, b)), axis[a:b], strategy.repair_grow,
                             pure=False) for a, b in pieces]
    for i, ((a, b), f) in enumerate(zip(pieces, futures)):
        out = f.result()
        plan.put(np.arange(a, b), out)
        plan.counts.add(out.counts)
        if progress:
            progress(N * (i + 1) // len(pieces), N)


def _with_splits(N: int, splits: dict) -> tuple[np.ndarray, np.ndarray]:
    """Point index of every output row, with each split point repeated (the repeat is the start
    of the run's next part, in its new configuration); mask of the repeats."""
    ks = np.array(sorted(splits), np.int64)
    order = np.insert(np.arange(N), ks + 1, ks) if ks.size else np.arange(N)
    dup = np.zeros(len(order), bool)
    if ks.size:
        dup[ks + 1 + np.arange(ks.size)] = True
    return order, dup


def _trajectory(tp, rows, order, dup, xyz_m, quat, n, tilt, q, branch, code) -> Trajectory:
    src = rows[order]
    prev = np.maximum(src - 1, 0)
    seg_m = np.linalg.norm(tp.xyz_mm[src] - tp.xyz_mm[prev], axis=1) * 1e-3
    ext = tp.extrude[src].copy()
    run = tp.run[src].astype(np.int32)
    # a split run: its next part starts at the repeated point, which the robot reaches again
    # after a reconfiguration (extruder off); the part after it is a run of its own
    ext[dup] = False
    if dup.any():
        base = int(tp.run.max()) + 1
        new_id = np.full(len(run), -1, np.int64)
        for i, s in enumerate(np.flatnonzero(dup)):
            r0, j = run[s - 1], s + 1
            stop = j + int(np.argmax(np.concatenate((run[j:] != r0, [True]))))
            new_id[j:stop] = base + i      # a later split of the same run overwrites its tail
        run = np.where(new_id >= 0, new_id, run).astype(np.int32)
        run[dup] = -1
    e_per_m = np.where(ext & (seg_m > 0), tp.e_mm[src] / np.where(seg_m > 0, seg_m, 1.0), 0.0)
    return Trajectory(
        xyz_m=xyz_m[order], quat_wxyz=quat, normal=n[order], tilt_deg=tilt, q_rad=q,
        extrude=ext, layer=tp.layer[src].astype(np.int32), run=run,
        feed_m_s=tp.feed_mm_s[src] * 1e-3, e_per_m=e_per_m, source_row=src.astype(np.int64),
        branch=branch.astype(np.int8), unreachable=code)


def _report(opts, offset, tilt, axis, dstar, clipped, q, robot, branch, group, dup, plan, found,
            code, alone, tp, rows, order, xyz_mm, stage_s, total) -> OrientReport:
    N = len(tilt)
    dev = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", axis, dstar), -1, 1)))
    inside = ~clipped

    def stat(x, f):
        return float(f(x)) if len(x) else 0.0
    xyz_rows = xyz_mm[order]
    ds = arc_steps_mm(xyz_rows, group)
    rate = axis_rate_deg_mm(axis, ds)
    ok = (code == REACH_OK) & np.isfinite(q).all(axis=1)
    # margins of what the robot can execute: an unreachable point has no margin to speak of
    qf = q[ok]
    jm = np.degrees(np.minimum(qf - robot.lower_rad, robot.upper_rad - qf).min(axis=0)) \
        if len(qf) else np.full(6, np.nan)
    same = np.zeros(N, bool)
    same[1:] = (group[1:] == group[:-1]) & ~dup[1:]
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
    src = rows[order]
    listed = [{"index": int(order[i]), "layer": int(tp.layer[src[i]]),
               "xyz_mm": [float(v) for v in xyz_rows[i]], "reason": REACH_REASONS[int(code[i])],
               "alone_reachable": bool(alone[i])}
              for i in bad[:10_000]]
    split_rows = np.flatnonzero(dup)
    splits = [{"index": int(order[i]), "layer": int(tp.layer[src[i]]),
               "xyz_mm": [float(v) for v in xyz_rows[i]]} for i in split_rows]
    c = plan.counts
    return OrientReport(
        points=int(len(rows)), method=opts.method, offset_mm=tuple(float(v) for v in offset),
        tilt_max_deg=stat(tilt, np.max), tilt_p95_deg=stat(tilt, lambda x: np.percentile(x, 95)),
        clipped_points=int(clipped[~dup].sum()),
        deviation_mean_deg=stat(dev[inside], np.mean),
        deviation_p95_deg=stat(dev[inside], lambda x: np.percentile(x, 95)),
        deviation_max_deg=stat(dev[inside], np.max),
        clipped_boundary_error_deg=stat(np.abs(tilt[clipped] - opts.max_tilt_deg), np.max),
        axis_rate_max_deg_mm=stat(rate, np.max),
        axis_rate_p99_deg_mm=stat(rate, lambda x: np.percentile(x, 99)),
        joint_margin_min_deg=tuple(float(v) for v in jm),
        q5_min_abs_deg=stat(np.degrees(np.abs(qf[:, 4])), np.min),
        branch_changes_in_runs=changes, j6_travel_deg=j6, joint_rate_max_deg_mm=jr,
        stations=int(plan.stations),
        refined_points=int(plan.refined.sum()), refine_windows=int(c.windows),
        refine_failures=int(c.windows_failed), repair_points_tried=int(c.points_tried),
        repair_points_fixed=int(c.points_fixed),
        rescued_runs=dict(found.rescued) if found else {},
        run_splits=int(len(split_rows)),
        unreachable_count=int(len(bad)), unreachable=listed, splits=splits,
        solve_s=float(total), stage_s={k: float(v) for k, v in stage_s.items()})
