"""Orientation baselines on the same parts: the seed's rotation about bed x, d* clipped to the cone
(one spin per run), a RoboDK-like discrete spin sweep (+-180 deg in 20 deg steps, first
reachable), and the optimiser. Prints a markdown table.

Run: python experiments/orient_baselines.py [--cell NAME] [--tool NAME] [--no-data]
Parts: analytic dome / saddle / wing (tests/orient_parts.py) and, where ../shared/data is present,
the fork's non-planar dome_box and wing and the public wing test (normals from planner.normals).
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
import orient_parts  # noqa: E402

from planner import kinematics as kin  # noqa: E402
from planner.orient import OrientOptions, place, plan_orientation  # noqa: E402
from planner.orient.joints import finish_joints as _finish_joints  # noqa: E402
from planner.orient.joints import slack_deg as _slack_deg  # noqa: E402
from planner.orient.runs import groups_of as _groups  # noqa: E402
from planner.orient.axis import (arc_steps_mm, axis_rate_deg_mm, tilt_deg,  # noqa: E402
                                 tool_rotation)
from planner.orient.spin import Limits, flange_targets, sweep_scores  # noqa: E402

DATA = ROOT.parent / "shared" / "data" / "gcode"


def robodk_like(tp, nr, cell, opts: OrientOptions) -> dict:
    """Per point: the wanted axis d* (no tilt limit, as a curve follow would), spins tried from
    -180 deg in 20 deg steps, the first spin with any branch inside the margins is taken, with the
    lowest-numbered such branch; joints unwrapped along the path as the controller would."""
    t0 = time.perf_counter()
    rows = np.sort(nr.rows)
    order = np.argsort(nr.rows, kind="stable")
    n = nr.normal[order] / np.linalg.norm(nr.normal[order], axis=1, keepdims=True)
    xyz_mm = tp.xyz_mm[rows] + place(tp, opts.place)
    xyz_m = xyz_mm * 1e-3
    axis = -n
    spins = np.radians(np.arange(-180.0, 180.0, 20.0))
    lim = Limits.of(cell.robot, opts.joint_margin_deg, opts.wrist_margin_deg)
    sc = sweep_scores(kin, cell, xyz_m, axis, spins, lim)                 # (N, K, 8)
    ok = sc >= 0
    anyk = ok.any(axis=2)
    k = np.where(anyk.any(axis=1), np.argmax(anyk, axis=1), 0)
    okb = ok[np.arange(len(k)), k]
    b = np.where(okb.any(axis=1), np.argmax(okb, axis=1), 0)
    R = tool_rotation(axis, spins[k])
    qall = kin.ik(cell.robot, flange_targets(cell, xyz_m, R))
    q = qall[np.arange(len(b)), b]
    group = _groups(tp, rows)
    q = _finish_joints(q, group, lim)
    slack = _slack_deg(q, lim)
    dt = time.perf_counter() - t0
    return _metrics(tp, rows, xyz_mm, R, n, q, kin.branch_of(cell.robot, np.nan_to_num(q)),
                    slack >= 0, group, cell, dt)


def _metrics(tp, rows, xyz_mm, R, n, q, branch, reach, group, cell, dt) -> dict:
    axis = R[:, :, 2]
    ds = arc_steps_mm(xyz_mm, group)
    same = np.zeros(len(rows), bool)
    same[1:] = group[1:] == group[:-1]
    robot = cell.robot
    qf = q[np.isfinite(q).all(axis=1)]
    jm = np.degrees(np.minimum(qf - robot.lower_rad, robot.upper_rad - qf)).min() if len(qf) \
        else np.nan
    # deviation from d* where d* is inside the 40 deg cone (elsewhere it cannot be followed)
    inside = tilt_deg(-n) <= OrientOptions().max_tilt_deg
    dev = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", axis, -n), -1, 1)))[inside]
    if not len(dev):
        dev = np.zeros(1)
    return dict(reach=100.0 * reach.mean(), jm=jm,
                q5=np.degrees(np.abs(qf[:, 4])).min() if len(qf) else np.nan,
                rate=axis_rate_deg_mm(axis, ds).max(),
                j6=np.degrees(np.nansum(np.abs(np.diff(q[:, 5])) * same[1:])),
                br=int((same[1:] & (branch[1:] != branch[:-1])).sum()),
                tilt=tilt_deg(axis).max(), dev_mean=dev.mean(), dev_max=dev.max(), s=dt)


def planner_method(tp, nr, cell, method: str) -> dict:
    t0 = time.perf_counter()
    opts = OrientOptions(method=method)
    traj, rep = plan_orientation(tp, nr, cell, opts)
    dt = time.perf_counter() - t0
    rows = traj.source_row
    R = kin.quat_to_matrix(traj.quat_wxyz)
    group = _groups(tp, rows)
    m = _metrics(tp, rows, traj.xyz_m * 1e3, R, traj.normal, traj.q_rad, traj.branch,
                 traj.unreachable == 0, group, cell, dt)
    m["refined"] = rep.refined_points
    return m


def parts(with_data: bool):
    yield "dome R40 (analytic)", orient_parts.dome()
    yield "saddle (analytic)", orient_parts.saddle()
    yield "wing (analytic)", orient_parts.wing()
    if not with_data or not DATA.is_dir():
        return
    from planner.gcode import read_gcode
    from planner.normals import estimate_normals
    for rel in ("fork-nonplanar/dome_box.gcode", "fork-nonplanar/wing.gcode",
                "public/wing_test_rel_ext.gcode"):
        f = DATA / rel
        if f.is_file():
            tp = read_gcode(str(f))
            yield rel, (tp, estimate_normals(tp))


def _example(size_mm: float = 40.0):
    """The bundled kind of part (`nps example`, a sphere on a square), read and normals estimated."""
    import tempfile
    from planner.gcode import read_gcode
    from planner.normals import estimate_normals
    from planner.synth import write_example
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "dome.gcode"
        write_example(path, size_mm=size_mm)
        tp = read_gcode(str(path))
    return tp, estimate_normals(tp)


def _ring(cell):
    sys.path.insert(0, str(ROOT / "tests"))
    from test_orient_search import _ring_around_base
    return _ring_around_base(cell)


def hard_cases(with_data: bool):
    """(label, part, cell name, robot, tool, orient options): cells at the edge of what plans."""
    from planner.cell import load_cell
    dome = _example()
    yield ("example dome, default cell at x 500 mm", dome, None, None, None,
           dict(place="500,0"))
    yield ("example dome, IRB 1200 at x -1225 mm, tilt 10", dome, None, "irb1200", None,
           dict(place="-1225,0", max_tilt_deg=10.0))
    yield ("example dome, IRB 1200 at x -1300 mm", dome, None, "irb1200", None,
           dict(place="-1300,0"))
    yield ("ring around the base (J1 must turn 360 deg)", _ring(load_cell(None)), None, None,
           None, dict(place="gcode"))
    yield ("wing (analytic), straight nozzle", orient_parts.wing(), "irb4600_straight", None,
           None, dict())
    f = DATA / "fork-nonplanar" / "wing.gcode"
    if with_data and f.is_file():
        from planner.gcode import read_gcode
        from planner.normals import estimate_normals
        tp = read_gcode(str(f))
        yield ("fork wing, straight nozzle", (tp, estimate_normals(tp)), "irb4600_straight",
               None, None, dict())


def _reconfigurations(traj) -> int:
    """Travels between runs whose joints differ by a branch or by more than 90 deg on a joint
    (the travel must reconfigure in joint space), splits included."""
    run = traj.run
    ends = np.flatnonzero(np.r_[run[1:] != run[:-1], True] & (run >= 0))
    starts = np.flatnonzero(np.r_[True, run[1:] != run[:-1]] & (run >= 0)) - 1
    if len(ends) < 2:
        return 0
    a, b = ends[:-1], np.maximum(starts[1:], 0)
    jump = np.degrees(np.abs(traj.q_rad[b] - traj.q_rad[a])).max(axis=1) > 90.0
    return int(((traj.branch[a] != traj.branch[b]) | jump).sum())


def hard_table(with_data: bool) -> None:
    from planner.cell import load_cell
    print("| case | method | exit | reachable % | points repaired | run splits | reconfig. "
          "travels | min joint margin deg | min abs q5 deg | dev mean / p95 / max deg | s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for label, (tp, nr), cname, robot, tool, kw in hard_cases(with_data):
        cell = load_cell(cname, robot=robot, tool=tool)
        for method in ("clip", "seed", "optimize"):
            t0 = time.perf_counter()
            traj, rep = plan_orientation(tp, nr, cell, OrientOptions(method=method, **kw))
            dt = time.perf_counter() - t0
            ok = traj.unreachable == 0
            jm = min(rep.joint_margin_min_deg) if np.isfinite(rep.joint_margin_min_deg).all() \
                else float("nan")
            print(f"| {label} | {method} | {0 if rep.unreachable_count == 0 else 3} | "
                  f"{100 * ok.mean():.1f} | {rep.repair_points_fixed} | {rep.run_splits} | "
                  f"{_reconfigurations(traj)} | {jm:.1f} | {rep.q5_min_abs_deg:.1f} | "
                  f"{rep.deviation_mean_deg:.2f} / {rep.deviation_p95_deg:.2f} / "
                  f"{rep.deviation_max_deg:.1f} | {dt:.1f} |", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cell", default=None)
    ap.add_argument("--tool", default=None, help="replace the cell's tool (e.g. nozzle_straight)")
    ap.add_argument("--no-data", action="store_true")
    ap.add_argument("--hard", action="store_true",
                    help="the hard cells (edge of reach, small robot, straight nozzle) instead")
    args = ap.parse_args()
    if args.hard:
        hard_table(not args.no_data)
        return
    from planner.cell import load_cell, load_tool
    cell = load_cell(args.cell)
    if args.tool:
        cell = dataclasses.replace(cell, tool=load_tool(args.tool))
    print(f"cell {cell.name}, tool {cell.tool.name}; margins 5 deg joints, 10 deg |q5|, "
          f"max tilt 40 deg\n")
    print("| part | method | reachable % | min joint margin deg | min abs q5 deg | max tilt deg "
          "| max axis rate deg/mm | J6 travel deg | branch changes in runs | dev from d* (inside "
          "cone) mean/max deg | refined pts | s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name, (tp, nr) in parts(not args.no_data):
        res = [("seed (rotation about x)", planner_method(tp, nr, cell, "seed")),
               ("clip, one spin per run", planner_method(tp, nr, cell, "clip")),
               ("RoboDK-like spin sweep", robodk_like(tp, nr, cell, OrientOptions())),
               ("optimiser", planner_method(tp, nr, cell, "optimize"))]
        for label, m in res:
            print(f"| {name} | {label} | {m['reach']:.1f} | {m['jm']:.1f} | {m['q5']:.1f} | "
                  f"{m['tilt']:.2f} | {m['rate']:.1f} | {m['j6']:.0f} | {m['br']} | "
                  f"{m['dev_mean']:.2f} / {m['dev_max']:.1f} | {m.get('refined', '-')} | "
                  f"{m['s']:.2f} |")


if __name__ == "__main__":
    main()
