"""The orientation search: the repair rescues NaN starts, large violations and failed windows;
runs that cannot be planned in one piece are split; the reasons name the constraint that fails;
a plan found with stricter settings is never lost with looser ones."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import orient_parts  # noqa: E402

from planner import kinematics as kin  # noqa: E402
from planner.cell import load_cell  # noqa: E402
from planner.orient import OrientOptions, place, plan_orientation  # noqa: E402
from planner.orient.joints import slack_deg  # noqa: E402
from planner.orient.plan import Strategy, attempt  # noqa: E402
from planner.orient.repair import RepairBudget, repair  # noqa: E402
from planner.orient.runs import arc_steps_mm, groups_of  # noqa: E402
from planner.orient.spin import Limits  # noqa: E402
from planner.toolpath import Toolpath, runs_from_extrude  # noqa: E402

from types import SimpleNamespace  # noqa: E402


@pytest.fixture(scope="module")
def cell():
    return load_cell(None)


@pytest.fixture(scope="module")
def saddle_plan(cell):
    """A feasible fast-path plan of one saddle layer, with what the repair needs."""
    tp, nr = orient_parts.saddle(layers=1)
    opts = OrientOptions()
    rows = np.asarray(nr.rows)
    xyz_mm = tp.xyz_mm[rows] + place(tp, opts.place)
    group = groups_of(tp, rows)
    lim = Limits.of(cell.robot, opts.joint_margin_deg, opts.wrist_margin_deg)
    out = attempt(cell, opts, lim, xyz_mm, np.asarray(nr.normal), group, Strategy())
    assert (out.slack >= 0).all()
    return SimpleNamespace(xyz_mm=xyz_mm, group=group, lim=lim, plan=out, opts=opts)


def _pose_error_mm(cell, q, xyz_mm):
    T = np.linalg.inv(cell.wobj) @ kin.fk(cell.robot, q) @ cell.tool.tcp
    return np.linalg.norm(T[:, :3, 3] * 1e3 - xyz_mm, axis=1)


def _repair(cell, s, q, budget=RepairBudget()):
    ds = arc_steps_mm(s.xyz_mm, s.group)
    return repair(cell, s.lim, q, s.xyz_mm * 1e-3, s.plan.R[:, :, 2], s.group, ds,
                  s.plan.branch, s.opts.max_tilt_deg, budget)


def _run_rows(group, k=3):
    """Rows of the k-th run (long enough to hold a stretch)."""
    ids, counts = np.unique(group, return_counts=True)
    g = ids[np.argsort(-counts)][k]
    return np.flatnonzero(group == g)


def test_repair_starts_from_nan(cell, saddle_plan):
    s = saddle_plan
    rows = _run_rows(s.group)
    q = s.plan.q.copy()
    hole = rows[20:60]
    q[hole] = np.nan                                  # the fast path found no joints here
    qn, repaired, counts = _repair(cell, s, q)
    assert np.isfinite(qn).all()
    assert (slack_deg(qn, s.lim) >= 0).all()
    assert _pose_error_mm(cell, qn[hole], s.xyz_mm[hole]).max() < 1e-3
    assert counts.points_fixed == hole.size and counts.points_left == 0
    assert repaired[hole].all()


def test_repair_fixes_violations_far_beyond_a_limit(cell, saddle_plan):
    s = saddle_plan
    rows = _run_rows(s.group, k=5)
    q = s.plan.q.copy()
    bad = rows[10:40]
    # J4 and J6 two turns out (the same pose, hundreds of degrees past their limits: the old
    # repair skipped anything more than 15 deg beyond a limit)
    q[bad, 3] += np.radians(720.0)
    q[bad, 5] -= np.radians(720.0)
    assert slack_deg(q[bad], s.lim).max() < -15
    qn, _, counts = _repair(cell, s, q)
    assert (slack_deg(qn, s.lim) >= 0).all()
    assert _pose_error_mm(cell, qn[bad], s.xyz_mm[bad]).max() < 1e-3
    assert counts.points_fixed == bad.size


def test_repair_budget_grows_on_failure(cell, saddle_plan):
    s = saddle_plan
    rows = _run_rows(s.group, k=2)
    q = s.plan.q.copy()
    bad = rows[30:90]
    q[bad] = np.nan
    # eight iterations cannot converge from an interpolated start on every point (stride 1: the
    # knots' smaller NLP may): the first window fails and is tried again larger with 3x and 9x
    # the iterations
    qn, _, counts = _repair(cell, s, q, RepairBudget(max_iter=8, stride=1))
    assert counts.windows_failed >= 1 and counts.windows_fixed >= 1
    assert (slack_deg(qn, s.lim) >= 0).all()
    _, _, none = _repair(cell, s, q, RepairBudget(max_iter=8, grow=0, stride=1))
    assert none.points_left == bad.size            # without growing it would give up


def test_repair_on_knots_matches_the_full_solve(cell, saddle_plan, monkeypatch):
    """A long window is first solved on every 4th point with IK on the slerped orientation
    between: pose-exact, inside every limit, no joint jumping between neighbours, and its
    joints within a few degrees of the full solve's."""
    s = saddle_plan
    rows = _run_rows(s.group)
    q = s.plan.q.copy()
    hole = rows[20:80]
    q[hole] = np.nan
    from planner.orient import repair as repair_mod
    densified = []
    real = repair_mod.densify
    monkeypatch.setattr(repair_mod, "densify", lambda *a: densified.append(1) or real(*a))
    knots, _, c_knots = _repair(cell, s, q, RepairBudget(stride=4))
    assert densified                                # the knot path ran
    full, _, c_full = _repair(cell, s, q, RepairBudget(stride=1))
    for qn in (knots, full):
        assert (slack_deg(qn, s.lim) >= 0).all()
        assert _pose_error_mm(cell, qn[hole], s.xyz_mm[hole]).max() < 1e-3
    assert c_knots.windows_failed == 0 and c_knots.points_fixed == hole.size
    steps = np.degrees(np.abs(np.diff(knots[rows], axis=0))).max(axis=0)
    ref = np.degrees(np.abs(np.diff(full[rows], axis=0))).max(axis=0)
    assert np.all(steps <= 2.5 * ref + 2.0), (steps, ref)
    assert np.degrees(np.abs(knots[hole] - full[hole])).max() < 10.0


def test_knot_step_rule_measures_each_step_against_its_own_interval():
    """A joint turning 1 rad per point up to a knot and standing still after it moves as its
    knots do: no step is too fast (the last step before a knot belongs to the interval it ends,
    not to the still one after it). A swing between two still knots is too fast. Over an
    interval with one long step the joints may move on that step what the knots move."""
    from planner.orient.repair import steps_too_fast
    knots = np.array([0, 4, 8])
    s_mm = np.arange(9.0)
    q = np.zeros((9, 6))
    q[:5, 0] = np.arange(5.0)
    q[5:, 0] = 4.0
    assert not steps_too_fast(q, knots, s_mm).any()
    q[6, 3] = 0.5                                  # J4 swings out and back between still knots
    assert np.flatnonzero(steps_too_fast(q, knots, s_mm)).tolist() == [5, 6]
    s_long = np.array([0.0, 0.5, 1.0, 31.0, 31.5])   # steps of 0.5, 0.5, 30, 0.5 mm
    q = np.zeros((5, 6))
    q[3:, 0] = 1.0                                 # J1 moves on the long step only
    assert not steps_too_fast(q, np.array([0, 4]), s_long).any()
    q[1:, 0] = 1.0                                 # ... or all of it on a short one
    assert steps_too_fast(q, np.array([0, 4]), s_long).tolist() == [True, False, False, False]


def _ring_around_base(cell, radius_mm=1000.0, z_mm=300.0, step_mm=5.0):
    """One flat closed run circling the robot's base: every point is reachable alone, but J1
    cannot turn a full circle within its limits in one continuous motion."""
    base_in_wobj = np.linalg.inv(cell.wobj)[:3, 3] * 1e3
    th = np.arange(0.0, 2 * np.pi, step_mm / radius_mm)
    pts = np.stack([base_in_wobj[0] + radius_mm * np.cos(th),
                    base_in_wobj[1] + radius_mm * np.sin(th), np.full(th.size, z_mm)], 1)
    xyz = np.vstack([[pts[0] + [0, 0, 50]], pts])
    ext = np.ones(len(xyz), bool)
    ext[:2] = False
    n = len(xyz)
    seg = np.r_[0, np.linalg.norm(np.diff(xyz, axis=0), axis=1)]
    tp = Toolpath(xyz_mm=xyz, e_mm=np.where(ext, 0.03 * seg, 0.0),
                  feed_mm_s=np.where(ext, 30.0, 150.0), layer=np.zeros(n, np.int32),
                  role=np.where(ext, 4, 1).astype(np.int16), extrude=ext,
                  run=runs_from_extrude(ext), line=np.arange(1, n + 1, dtype=np.int64))
    rows = tp.extrusion_points()
    return tp, SimpleNamespace(rows=rows, normal=np.tile([0.0, 0.0, 1.0], (len(rows), 1)))


def test_a_run_that_needs_a_split_is_split(cell):
    tp, nr = _ring_around_base(cell)
    # no repair here: no change of orientation shortens J1's sweep around the base, and IPOPT
    # would only spend its iterations proving that (the split is what is tested)
    fast = dict(place="gcode", refine=False)
    traj, rep = plan_orientation(tp, nr, cell, OrientOptions(max_splits=0, **fast))
    assert rep.unreachable_count > 0
    assert all(u["alone_reachable"] for u in rep.unreachable)
    assert {u["reason"] for u in rep.unreachable} == {"joint limit J1"}
    traj, rep = plan_orientation(tp, nr, cell, OrientOptions(**fast))
    assert rep.unreachable_count == 0
    assert rep.run_splits >= 1 and len(rep.splits) == rep.run_splits
    assert len(traj) == len(nr.rows) + rep.run_splits
    dup = np.flatnonzero(np.r_[False, traj.source_row[1:] == traj.source_row[:-1]])
    assert dup.size == rep.run_splits
    assert not traj.extrude[dup].any()                        # the robot stops, extruder off
    assert (traj.run[dup + 1] != traj.run[dup - 1]).all()     # the rest is a run of its own
    lim = Limits.of(cell.robot, 5.0, 10.0)
    assert (slack_deg(traj.q_rad, lim) >= 0).all()
    # each part is one continuous motion (no flip, no branch change inside it): the largest
    # joint step along the 5 mm steps of the ring is a spin change, far from a wrist flip
    same = np.r_[False, traj.run[1:] == traj.run[:-1]] & traj.extrude
    step = np.abs(np.diff(traj.q_rad, axis=0)).max(axis=1)
    assert np.degrees(step[same[1:]]).max() < 30.0
    assert (traj.branch[1:] == traj.branch[:-1])[same[1:]].all()


def test_reasons_name_the_joint_that_fails():
    # the IRB 1200 near its base: the fast path alone sweeps J4 through its limits along two
    # runs (the old report called these points "wrist singularity")
    from planner.gcode import read_gcode
    from planner.normals import estimate_normals
    from planner.synth import write_example
    cell = load_cell(None, robot="irb1200")
    path = Path(__file__).resolve().parent / "_tmp_reason_dome.gcode"
    try:
        write_example(path, size_mm=20.0)
        tp = read_gcode(path)
        nr = estimate_normals(tp)
    finally:
        path.unlink(missing_ok=True)
    opts = OrientOptions(place="-1300,0", refine=False, search=False)
    traj, rep = plan_orientation(tp, nr, cell, opts)
    assert rep.unreachable_count > 0
    assert all(u["alone_reachable"] for u in rep.unreachable)
    reasons = [u["reason"] for u in rep.unreachable]
    assert "joint limit J4" in reasons
    # every reason is true of the executed joints: the named joint is outside its limits with
    # the margin, a wrist singularity has |J5| under the wrist margin
    lim = Limits.of(cell.robot, opts.joint_margin_deg, opts.wrist_margin_deg)
    q = traj.q_rad[[u["index"] for u in rep.unreachable]]
    for u, qi in zip(rep.unreachable, q):
        if u["reason"] == "wrist singularity":
            assert abs(qi[4]) < lim.wrist_rad
        else:
            j = int(u["reason"][-1]) - 1
            assert not lim.lower[j] <= qi[j] <= lim.upper[j]
    _, rep = plan_orientation(tp, nr, cell, OrientOptions(place="-1300,0"))
    assert rep.unreachable_count == 0 and rep.repair_points_fixed > 0


# ---- monotone feasibility ------------------------------------------------------------------

STRICT = [dict(max_tilt_deg=10.0), dict(method="clip"), dict(method="seed"),
          dict(joint_margin_deg=10.0), dict(wrist_margin_deg=20.0)]
LOOSE = [dict(), dict(max_tilt_deg=60.0), dict(joint_margin_deg=2.0), dict(wrist_margin_deg=5.0)]


def _holds(traj, rep, opts: OrientOptions, cell) -> None:
    """Every margin the options ask for holds on every executed point."""
    assert rep.unreachable_count == 0
    lim = Limits.of(cell.robot, opts.joint_margin_deg, opts.wrist_margin_deg)
    assert (slack_deg(traj.q_rad, lim) >= -1e-6).all()
    assert rep.tilt_max_deg <= opts.max_tilt_deg + 1e-6


def _dome_example(size_mm=40.0):
    from planner.gcode import read_gcode
    from planner.normals import estimate_normals
    from planner.synth import write_example
    path = Path(__file__).resolve().parent / f"_tmp_dome_{size_mm:g}.gcode"
    try:
        write_example(path, size_mm=size_mm)
        tp = read_gcode(path)
        return tp, estimate_normals(tp)
    finally:
        path.unlink(missing_ok=True)


@pytest.fixture(scope="module")
def dome_example():
    return _dome_example()


def test_issue_cases_plan_with_the_looser_setting(cell, dome_example):
    tp, nr = dome_example
    # the bundled kind of dome at x 500 mm: it planned at --max-tilt 10 and not at 40
    strict = OrientOptions(place="500,0", max_tilt_deg=10.0)
    _holds(*plan_orientation(tp, nr, cell, strict), strict, cell)
    loose = OrientOptions(place="500,0")
    _holds(*plan_orientation(tp, nr, cell, loose), loose, cell)
    # the IRB 1200 near its base: --orient clip planned, the default did not
    small = load_cell(None, robot="irb1200")
    clip = OrientOptions(place="-1225,0", max_tilt_deg=10.0, method="clip")
    _holds(*plan_orientation(tp, nr, small, clip), clip, small)
    default = OrientOptions(place="-1225,0", max_tilt_deg=10.0)
    _holds(*plan_orientation(tp, nr, small, default), default, small)


CASES = [
    ("saddle", None, None, "-700,0"),
    ("wing", None, "irb1200", "-1250,0"),
    ("dome", "irb4600_straight", None, "300,200"),
]


@pytest.mark.parametrize("part, cell_name, robot, where", CASES)
def test_monotone_feasibility(part, cell_name, robot, where):
    tp, nr = getattr(orient_parts, part)(layers=1)
    c = load_cell(cell_name, robot=robot)
    strict_ok = []
    for kw in STRICT:
        _, rep = plan_orientation(tp, nr, c, OrientOptions(place=where, **kw))
        strict_ok.append(rep.unreachable_count == 0)
    if not any(strict_ok):
        pytest.skip("no stricter setting plans this case")  # the property says nothing then
    for kw in LOOSE:
        opts = OrientOptions(place=where, **kw)
        _holds(*plan_orientation(tp, nr, c, opts), opts, c)


def test_blocks_planned_on_dask_workers_give_the_same_plan(dome_example):
    """`nps plan --workers N` / `--scheduler`: the repair goes out to Dask workers in pieces of
    whole runs; the plan must be the one of a single process, repair included."""
    distributed = pytest.importorskip("distributed")
    tp, nr = dome_example
    small = load_cell(None, robot="irb1200")
    # several blocks of runs, and one block (the repair then still goes out in pieces of runs)
    cases = [OrientOptions(place="-1225,0", max_tilt_deg=10.0, block_points=1500),
             OrientOptions(place="-1225,0", max_tilt_deg=10.0)]
    alone = [plan_orientation(tp, nr, small, opts) for opts in cases]
    assert alone[0][1].refined_points > 0 and alone[0][1].unreachable_count == 0
    assert alone[0][1].points > 4 * cases[0].block_points
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=":0") as cluster, \
            distributed.Client(cluster) as client:
        spread = [plan_orientation(tp, nr, small, opts, client=client) for opts in cases]
        assert len(client.scheduler_info()["workers"]) == 2
    for (traj, rep), (traj2, rep2) in zip(alone, spread):
        assert np.array_equal(traj.q_rad, traj2.q_rad, equal_nan=True)
        assert np.array_equal(traj.quat_wxyz, traj2.quat_wxyz)
        assert (rep2.refined_points, rep2.refine_windows, rep2.repair_points_fixed) == \
            (rep.refined_points, rep.refine_windows, rep.repair_points_fixed)


def test_repair_windows_stay_inside_the_run_of_their_bad_points():
    """A bad point near the end of its run pads its window inside that run only: the next run
    has nothing to repair, and a run's windows must not depend on its neighbours (the repair
    is farmed out in pieces of runs, and each piece must give the single process's joints)."""
    from planner.orient.repair import windows
    group = np.repeat([0, 1, 2], [30, 30, 30])
    bad = np.zeros(90, bool)
    bad[[28, 61]] = True
    got = windows(bad, group, window=200, overlap=50, pad=10)
    assert [(int(a), int(b)) for a, b in got] == [(18, 30), (60, 72)]
    for a, b in got:
        assert np.unique(group[a:b]).size == 1
