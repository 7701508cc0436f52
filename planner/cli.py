"""`nps` command line: the only place that prints or exits.

Exit codes (DESIGN.md): 0 ok, 2 bad input or options, 3 infeasible plan.
"""
from __future__ import annotations

import argparse
import re
import sys
import time
import traceback
from pathlib import Path

from . import __version__
from .errors import InfeasiblePlan, InputError
from .progress import Bar

EXIT_OK, EXIT_INTERNAL, EXIT_INPUT, EXIT_INFEASIBLE = 0, 1, 2, 3


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # argparse's own errors follow our one-line form, exit 2
        raise InputError(message)


class Console:
    """Messages and progress bars on stderr; quiet turns both off."""

    def __init__(self, quiet: bool = False):
        self.quiet = quiet

    def bar(self, stage: str, unit: str = "pts") -> Bar:
        return Bar(stage, unit, enabled=False if self.quiet else None)

    def info(self, msg: str) -> None:
        if not self.quiet:
            print(msg, file=sys.stderr)

    def warn(self, msg: str) -> None:
        print(f"nps: warning: {msg}", file=sys.stderr)


# ---- nps normals -------------------------------------------------------------------------------

def _add_normals(sub) -> None:
    p = sub.add_parser("normals", help="estimate surface normals; write the x,y,z,i,j,k curve CSV")
    p.add_argument("gcode", help="G-code file")
    p.add_argument("-o", "--output", help="CSV to write (default: PART.csv beside the G-code)")
    _add_normal_options(p)
    _add_machine_option(p)
    p.set_defaults(func=_run_normals)


def _add_machine_option(p) -> None:
    p.add_argument("--machine", metavar="FILE",
                   help="5-axis printer whose rotary words (A B C U V W) the G-code carries: name "
                        "in models/machines or TOML file (README: 'Five-axis G-code')")


def _add_normal_options(p) -> None:
    g = p.add_argument_group("normals")
    g.add_argument("--normal-method", choices=("fit", "delaunay"), default="fit",
                   help="fit: local quadric fit over --fit-radius (default); delaunay: angle-"
                        "weighted per-layer mesh. Either way a layer with z noise switches to "
                        "a wider fit by itself and says so")
    g.add_argument("--fit-radius", type=float, default=1.0, metavar="MM",
                   help="radius of the local fit on clean layers (mm; the mesh's outline points)")
    g.add_argument("--verify", action="store_true",
                   help="the seed's check: chords to the nearest x/y neighbours must be "
                        "perpendicular to the normal (|dot| < 0.15), else use the neighbour mean")
    g.add_argument("--border-mm", type=float, default=0.0, metavar="MM",
                   help="the seed's border filter: replace normals within this band of the "
                        "outline by the band's mean (0 = off)")


def _normal_options(args):
    from .normals import NormalOptions
    return NormalOptions(method=args.normal_method, fit_radius_mm=args.fit_radius,
                         verify=args.verify, border_mm=args.border_mm)


def _read(args, console: Console):
    from .gcode import read_gcode
    from .machine import load_machine
    machine = load_machine(args.machine) if getattr(args, "machine", None) else None
    bar = console.bar("read", "lines")
    try:
        tp = read_gcode(args.gcode, progress=bar, machine=machine)
    finally:
        bar.close()
    for w in tp.warnings:
        console.warn(w)
    return tp


def _run_normals(args, console: Console) -> int:
    from .export import write_points_csv
    from .pipeline import plan_normals
    tp = _read(args, console)
    opts = _normal_options(args)
    bar = console.bar("normals")
    try:
        nr = plan_normals(tp, opts, progress=bar)
    finally:
        bar.close()
    for w in nr.warnings:
        console.warn(w)
    out = Path(args.output) if args.output else Path(args.gcode).with_suffix(".csv")
    write_points_csv(out, tp.xyz_mm[nr.rows], nr.normal)
    console.info(f"{out}: {len(nr.rows):,} points, {tp.n_layers} layers, "
                 f"{nr.corrected} normals corrected")
    return EXIT_OK


# ---- nps example -------------------------------------------------------------------------------

def _add_example(sub) -> None:
    from .synth import SURFACES, OUTLINES
    p = sub.add_parser("example", help="write a synthetic non-planar G-code with exact normals")
    p.add_argument("output", help="G-code file to write")
    p.add_argument("--surface", choices=sorted(SURFACES), default="sphere")
    p.add_argument("--outline", choices=sorted(OUTLINES), default="square")
    p.add_argument("--size", type=float, default=None, metavar="MM",
                   help="side of the part (default 40) or diameter of the vase (default 30)")
    p.add_argument("--normals-csv", help="also write the exact normals (x,y,z,i,j,k)")
    from .synth_vase import VASES
    g = p.add_argument_group("vases (instead of a surface: a continuous spiral wall on a solid bottom)")
    g.add_argument("--vase", choices=VASES,
                   help="straight cylinder, flared (wall leaning out 20 deg) or wavy (a rim rising "
                        "and falling along the path); --size is then its diameter")
    g.add_argument("--vase-layers", choices=("turns", "one"), default="turns",
                   help="a layer-change comment per turn (slicers' vase mode) or one for the whole "
                        "spiral (a script's output)")
    m = p.add_argument_group("5-axis")
    m.add_argument("--machine", metavar="FILE",
                   help="write the part as this 5-axis machine's G-code (rotary words; the nozzle "
                        "along the exact normal): name in models/machines or TOML file")
    m.add_argument("--inverse-time", action="store_true",
                   help="with --machine: feeds as G93 inverse time (default G94 mm/min)")
    p.set_defaults(func=_run_example)


def _run_example(args, console: Console) -> int:
    if args.machine:
        from .machine import load_machine
        from .synth5 import write_five_axis_example
        info = write_five_axis_example(
            args.output, load_machine(args.machine), inverse_time=args.inverse_time,
            surface=args.surface, outline=args.outline, size_mm=args.size or 40.0,
            normals_csv=args.normals_csv)
        console.info(f"{args.output}: {info}")
        return EXIT_OK
    if args.inverse_time:
        raise InputError("--inverse-time needs --machine")
    from .synth import write_example
    from .synth_vase import write_vase
    if args.vase:
        info = write_vase(args.output, args.vase, radius_mm=0.5 * (args.size or 30.0),
                          layers=args.vase_layers, normals_csv=args.normals_csv)
    else:
        info = write_example(args.output, surface=args.surface, outline=args.outline,
                             size_mm=args.size or 40.0, normals_csv=args.normals_csv)
    console.info(f"{args.output}: {info}")
    return EXIT_OK


# ---- nps fk / nps ik ---------------------------------------------------------------------------

_JOINTS = ("J1", "J2", "J3", "J4", "J5", "J6")
_POSE = ("X", "Y", "Z", "QW", "QX", "QY", "QZ")


def _add_kin_parser(sub, name: str, help_: str, values: tuple[str, ...], values_help: str):
    p = sub.add_parser(name, help=help_, description=help_)
    g = p.add_mutually_exclusive_group()
    g.add_argument("--robot", metavar="NAME",
                   help="robot model (default: the default cell's); --tcp then uses the default "
                        "cell's tool")
    g.add_argument("--cell", metavar="FILE", help="cell name or .toml file (robot and tool)")
    p.add_argument("--tcp", action="store_true",
                   help="the pose is the tool's TCP (nozzle tip), not tool0 (the flange)")
    p.add_argument("--json", action="store_true", help="print JSON")
    for i, v in enumerate(values):
        p.add_argument(v, help=values_help if i == 0 else None)
    # argparse takes '-12.5' as a value but '-1e-3' as an option; these subcommands have no
    # option that looks like a number, so let every negative number be a value
    import re
    p._negative_number_matcher = re.compile(r"^-(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$")
    return p


def _numbers(texts: list[str], names: tuple[str, ...]):
    import math
    out = []
    for t, n in zip(texts, names):
        try:
            v = float(t)
        except ValueError:
            raise InputError(f"{n}: malformed number '{t}'") from None
        if not math.isfinite(v):
            raise InputError(f"{n}: number must be finite, not '{t}'")
        out.append(v)
    return out


def _kin_cell(args):
    from .cell import load_cell
    return load_cell(args.cell, robot=args.robot)


def _fmt(x: float, nd: int) -> float:
    v = round(float(x), nd)
    return 0.0 if v == 0 else v   # no '-0.0' in the output


def _add_fk(sub) -> None:
    p = _add_kin_parser(sub, "fk", "forward kinematics: joint angles -> tool0 (or TCP) pose in the "
                        "robot base frame", _JOINTS, "joint angles (deg)")
    p.set_defaults(func=_run_fk)


def _run_fk(args, console: Console) -> int:
    import json
    import numpy as np
    from .kinematics import confdata, fk, margins, matrix_to_quat
    q_deg = _numbers([getattr(args, j) for j in _JOINTS], _JOINTS)
    cell = _kin_cell(args)
    robot = cell.robot
    q = np.radians(q_deg)
    T = fk(robot, q)
    if args.tcp:
        T = T @ cell.tool.tcp
    pos = [_fmt(v * 1000.0, 6) for v in T[:3, 3]]
    quat = [_fmt(v, 9) for v in matrix_to_quat(T)]
    cf = [int(v) for v in confdata(robot, q)]
    lim_deg = float(np.degrees(margins(robot, q).min_limit_rad[0]))
    frame = f"tcp ({cell.tool.name})" if args.tcp else "tool0"
    if args.json:
        print(json.dumps({"robot": robot.name, "frame": "tcp" if args.tcp else "tool0",
                          "tool": cell.tool.name if args.tcp else None,
                          "q_deg": [_fmt(v, 6) for v in q_deg], "position_mm": pos,
                          "quaternion_wxyz": quat, "confdata": cf,
                          "within_limits": lim_deg >= 0, "margin_deg": _fmt(lim_deg, 6)},
                         indent=2))
        return EXIT_OK
    print(f"robot       {robot.name} ({robot.title})")
    print("q (deg)     " + "  ".join(f"{v:.3f}" for v in q_deg))
    print(f"{frame} in base frame:")
    print("  position  " + "  ".join(f"{a} {v:.3f}" for a, v in zip("xyz", pos)) + " mm")
    print("  quat      " + "  ".join(f"{a} {v:.7f}" for a, v in zip("wxyz", quat)))
    print(f"confdata    [{', '.join(str(c) for c in cf)}]")
    state = "within limits" if lim_deg >= 0 else "OUTSIDE the joint limits"
    print(f"joints      {state}, nearest limit {lim_deg:.2f} deg away")
    return EXIT_OK


def _add_ik(sub) -> None:
    p = _add_kin_parser(sub, "ik", "inverse kinematics: every joint solution of a tool0 (or TCP) "
                        "pose in the robot base frame", _POSE,
                        "position (mm) and unit quaternion w x y z")
    p.set_defaults(func=_run_ik)


def _ik_unreachable_reason(robot, flange) -> str:
    import numpy as np
    wc = flange[:3, 3] - robot.c4 * flange[:3, 2]
    k = np.hypot(robot.a2, robot.c3)
    r = np.hypot(wc[0], wc[1])
    # distance of the wrist centre from axis 2, reaching forwards and over the back
    d = [np.hypot(r - s * robot.a1, wc[2] - robot.c1) for s in (1, -1)]
    lo, hi = abs(robot.c2 - k), robot.c2 + k
    return (f"out of reach: the wrist centre is {min(d) * 1e3:.1f} mm from axis 2, the arm "
            f"reaches {lo * 1e3:.1f} to {hi * 1e3:.1f} mm")


def _run_ik(args, console: Console) -> int:
    import json
    import numpy as np
    from .kinematics import (confdata, ik, ik_in_limits, inv_pose, margins, pose_matrix,
                             wrap_angle)
    v = _numbers([getattr(args, k) for k in _POSE], _POSE)
    quat = np.array(v[3:])
    norm = float(np.linalg.norm(quat))
    if abs(norm - 1.0) > 1e-3:
        raise InputError(f"quaternion QW QX QY QZ is not unit (norm {norm:.6g}; "
                         "tolerance 1e-3)")
    cell = _kin_cell(args)
    robot = cell.robot
    T = pose_matrix(np.array(v[:3]) / 1000.0, quat / norm)
    flange = T @ inv_pose(cell.tool.tcp) if args.tcp else T
    raw = ik(robot, flange)
    inlim = ik_in_limits(robot, flange)
    sols = []
    for b in range(8):
        if np.isnan(raw[b, 0]):
            continue
        ok = not np.isnan(inlim[b, 0])
        q = inlim[b] if ok else raw[b]
        # 360 deg equivalents of this solution inside the limits (J4/J6 and wide axes)
        n_eq = 1
        for j in range(6):
            cand = wrap_angle(q[j]) + 2 * np.pi * np.arange(-3, 4)
            n_eq *= int(np.sum((cand >= robot.lower_rad[j]) & (cand <= robot.upper_rad[j])))
        sols.append({"branch": b, "q_deg": [_fmt(x, 6) for x in np.degrees(q)],
                     "confdata": [int(c) for c in confdata(robot, q)],
                     "within_limits": ok,
                     "margin_deg": _fmt(np.degrees(margins(robot, q).min_limit_rad[0]), 6),
                     "wrist_deg": _fmt(abs(np.degrees(q[4])), 6),
                     "equivalents": n_eq})
    reason = None
    if not sols:
        reason = _ik_unreachable_reason(robot, flange)
    elif not any(s["within_limits"] for s in sols):
        reason = "solutions exist only outside the joint limits"
    if args.json:
        print(json.dumps({"robot": robot.name, "frame": "tcp" if args.tcp else "tool0",
                          "tool": cell.tool.name if args.tcp else None,
                          "position_mm": [_fmt(x, 6) for x in v[:3]],
                          "quaternion_wxyz": [_fmt(x, 9) for x in quat / norm],
                          "solutions": sols,
                          "reason": reason}, indent=2))
        return EXIT_OK
    frame = f"tcp ({cell.tool.name})" if args.tcp else "tool0"
    print(f"robot {robot.name} ({robot.title}), {frame} pose in the base frame")
    if not sols:
        print(f"no solution: {reason}")
        return EXIT_OK
    head = (f"{'branch':>6} " + " ".join(f"{j + ' deg':>10}" for j in _JOINTS)
            + f"  {'confdata':<14} {'limits':<7} {'margin':>8} {'|J5|':>7} {'equiv':>5}")
    print(head)
    for s in sols:
        cf = "[" + ",".join(str(c) for c in s["confdata"]) + "]"
        print(f"{s['branch']:>6} " + " ".join(f"{x:10.3f}" for x in s["q_deg"])
              + f"  {cf:<14} {'ok' if s['within_limits'] else 'OUT':<7} "
              f"{s['margin_deg']:8.2f} {s['wrist_deg']:7.2f} {s['equivalents']:>5}")
    print("margin: degrees to the nearest joint limit; equiv: 360 deg equivalents within limits")
    if reason:
        print(f"note: {reason}")
    return EXIT_OK


# ---- nps plan ----------------------------------------------------------------------------------

def _add_plan(sub) -> None:
    p = sub.add_parser("plan", help="plan a G-code: orientation, joints, timing; write RAPID, CSVs "
                                    "and the report")
    p.add_argument("gcode", help="G-code file")
    p.add_argument("-o", "--output", metavar="OUTDIR", help="output folder (default: PART_nps/)")
    g = p.add_argument_group("orientation")
    g.add_argument("--max-tilt", type=float, default=40.0, metavar="DEG",
                   help="largest angle between the nozzle and vertical (default 40)")
    g.add_argument("--joint-margin", type=float, default=5.0, metavar="DEG",
                   help="keep this far from every joint limit (default 5)")
    g.add_argument("--wrist-margin", type=float, default=10.0, metavar="DEG",
                   help="keep |J5| at least this, away from the wrist singularity (default 10)")
    g.add_argument("--smooth", type=float, default=1.5, metavar="MM",
                   help="tool-axis smoothing length along the path (mm, 0 = none; default 1.5)")
    g.add_argument("--smooth-turn", type=float, default=2.0, metavar="MM",
                   help="tool-axis turn-rate smoothing length: evens out how fast the axis turns "
                        "along the path, which the wrist must accelerate through (mm, 0 = none; "
                        "default 2)")
    g.add_argument("--max-dev", type=float, default=None, metavar="DEG",
                   help="the smoothing keeps the tool axis this close to the wanted one (deg, "
                        "0 = free; default: 3 where the G-code gives the tool directions (5-axis, "
                        "I J K), free where they are estimated)")
    g.add_argument("--orient", choices=("optimize", "clip", "seed"), default="optimize",
                   help="optimize (default); clip: normal clipped to the tilt cone, no smoothing; "
                        "seed: the seed's rotation about the bed x axis")
    g.add_argument("--place", default="center", metavar="center|gcode|X,Y|auto",
                   help="where the part sits on the bed (wobj) frame (default center); auto: "
                        "search position and rotation about the bed normal inside the cell's "
                        "bed area ([wobj] area_mm) for the best --place-objective")
    g.add_argument("--rotate", type=float, default=0.0, metavar="DEG",
                   help="turn the part about the bed normal before placing it (default 0)")
    g.add_argument("--place-objective", choices=("margin", "cycle", "speed"), default="margin",
                   help="what --place auto maximises after feasibility: margin (the smaller of "
                        "the joint and wrist margins, then cycle time; default), cycle (shortest "
                        "cycle time), speed (most of the path at the feed)")
    g.add_argument("--scheduler", metavar="ADDR",
                   help="Dask scheduler (tcp://host:8786) whose workers run the orientation's "
                        "CasADi repair (in pieces of whole runs) and score --place auto "
                        "candidates in parallel; the plan is the same as in one process")
    g.add_argument("--workers", type=int, metavar="N",
                   help="as --scheduler, on a LocalCluster of N worker processes started for "
                        "this plan (a few seconds to start: worth it where the repair has much "
                        "to do, e.g. a cell at the edge of its reach)")
    c = p.add_argument_group("cell")
    c.add_argument("--cell", help="cell name (models/cells) or TOML file; default irb4600_angled")
    c.add_argument("--robot", help="replace the cell's robot (e.g. irb6700)")
    c.add_argument("--tool", help="replace the cell's tool (name in models/tools or TOML file)")
    t = p.add_argument_group("timing")
    t.add_argument("--speed", type=float, metavar="MM_S",
                   help="one TCP speed for all extrusion instead of the G-code's F")
    t.add_argument("--speed-scale", type=float, default=1.0, help="multiply every G-code feed")
    t.add_argument("--vel-scale", type=float, metavar="FRACTION",
                   help="fraction of the datasheet joint speeds to use (default: the cell's)")
    t.add_argument("--acc-scale", type=float, default=1.0, metavar="F",
                   help="multiply the cell's joint accelerations (they are conservative guesses: "
                        "ABB publishes none; default 1)")
    t.add_argument("--corner-speed", choices=("polyline", "path"), default="polyline",
                   help="what the feed bounds: the speed along the G-code's points (polyline, "
                        "default; PART_traj.csv's v) or the TCP's speed on the rounded corners "
                        "(path: the polyline speed then exceeds the feed inside corner zones)")
    t.add_argument("--tcp-acc", type=float, default=2000.0, metavar="MM_S2",
                   help="TCP acceleration along the path (default 2000)")
    t.add_argument("--timing-solver", choices=("reachability", "toppra"), default="reachability",
                   help="TOPP-RA on the runs: the vectorised reachability pass (default) or "
                        "toppra's own solver (reference, slower on long paths)")
    t.add_argument("--lift", type=float, default=2.0, metavar="MM",
                   help="travel clearance above the printed part nearby (default 2)")
    d = p.add_argument_group("point reduction (before timing)")
    d.add_argument("--path-tol", type=float, default=0.02, metavar="MM",
                   help="merge targets whose points stay this close to the merged move "
                        "(default 0.02)")
    d.add_argument("--orient-tol", type=float, default=0.2, metavar="DEG",
                   help="... and whose tool orientation stays this close (default 0.2)")
    d.add_argument("--rate-tol", type=float, default=0.01, metavar="FRACTION",
                   help="... and whose filament per mm and feed stay within this fraction "
                        "(default 0.01); looser: fewer, longer moves, the bead's width follows "
                        "the G-code less closely")
    d.add_argument("--min-move-ms", type=float, default=20.0, metavar="MS",
                   help="no move shorter than this at its feed, except at a run end (default 20)")
    d.add_argument("--no-reduce", action="store_true", help="keep every G-code point as a target")
    k = p.add_argument_group("collision")
    k.add_argument("--clearance", type=float, default=1.0, metavar="MM",
                   help="smallest distance kept between the tool and the printed part or the bed "
                        "(0: checked, contact allowed)")
    k.add_argument("--collision", dest="collision", action="store_true", default=True,
                   help="check the tool against the printed part and the bed and avoid contact "
                        "(the default)")
    k.add_argument("--no-collision", dest="collision", action="store_false",
                   help="no collision checks (the report says so)")
    r = p.add_argument_group("output")
    r.add_argument("--max-lines", type=int, default=20000,
                   help="RAPID lines per module before the program is split (default 20000)")
    r.add_argument("--extruder", choices=("ao", "triggspeed", "do", "none"), default="ao",
                   help="extruder control in RAPID (default ao)")
    r.add_argument("--ao-step", type=float, default=0.01, metavar="FRACTION",
                   help="a new extruder output value only where it changes by more than this "
                        "(default 0.01)")
    r.add_argument("--no-rapid", action="store_true", help="write no RAPID program")
    r.add_argument("--timings", action="store_true",
                   help="record per-stage seconds in the report (the outputs then differ "
                        "between runs)")
    r.add_argument("--fix-z-drops", action="store_true",
                   help="repair moves whose Z falls to 0 far below their layer (a fork bug)")
    _add_normal_options(p)
    _add_machine_option(p)
    p.set_defaults(func=_run_plan)


def plan_options(args):
    """nps plan's options (an argparse namespace of the plan parser) -> PlanOptions; `nps sweep`
    maps its study through the same function."""
    from .orient import OrientOptions
    from .collision import CollisionOptions
    from .pipeline import PlanOptions
    from .reduce import ReduceOptions
    return PlanOptions(
        reduce=ReduceOptions(path_tol_mm=args.path_tol, orient_tol_deg=args.orient_tol,
                             rate_tol=args.rate_tol, min_move_ms=args.min_move_ms,
                             enabled=not args.no_reduce),
        collision=CollisionOptions(enabled=args.collision, clearance_mm=args.clearance),
        orient=OrientOptions(max_tilt_deg=args.max_tilt, joint_margin_deg=args.joint_margin,
                             wrist_margin_deg=args.wrist_margin, smooth_mm=args.smooth,
                             max_dev_deg=args.max_dev,
                             curve_mm=args.smooth_turn,
                             method=args.orient, place=args.place),
        normals=_normal_options(args), cell=args.cell, robot=args.robot, tool=args.tool,
        speed_mm_s=args.speed, speed_scale=args.speed_scale, vel_scale=args.vel_scale,
        tcp_acc_mm_s2=args.tcp_acc, acc_scale=args.acc_scale, corner_speed=args.corner_speed,
        lift_mm=args.lift, max_lines=args.max_lines, timing_solver=args.timing_solver,
        extruder=args.extruder, rapid=not args.no_rapid, fix_z_drops=args.fix_z_drops,
        machine=args.machine, ao_step=args.ao_step,
        rotate_deg=args.rotate, place_objective=args.place_objective)


def infeasible_message(res, report_path) -> str | None:
    """Why a plan gets exit 3 (None: it does not), as `nps plan` says it (report_path None: no
    report was written)."""
    o = res.orient
    see = f"; see {report_path}" if report_path else ""
    if res.travel_problem:
        return f"{res.travel_problem}{see}; no RAPID written"
    if not res.feasible:
        listed = list(o.unreachable) + (list(res.collision.unresolved) if res.collision else [])
        count = o.unreachable_count + res.collision_count
        first = listed[:5]
        where = "; ".join(f"point {u['index']} layer {u['layer']} at "
                          f"({', '.join(f'{v:.1f}' for v in u['xyz_mm'])}) mm: {u['reason']}"
                          + (f" ({u['what']})" if "what" in u else "")
                          for u in first)
        return (f"{count:,} points cannot be reached ({where}"
                f"{'; ...' if count > len(first) else ''}){see}; "
                f"no RAPID written")
    return None


def _run_plan(args, console: Console) -> int:
    from .pipeline import plan_gcode, write_outputs
    opts = plan_options(args)
    gcode = Path(args.gcode)
    outdir = Path(args.output) if args.output else gcode.with_name(gcode.stem + "_nps")
    bars: list = []

    def progress_for(stage: str):
        bars.append(console.bar(stage))
        return bars[-1]

    if args.workers is not None and args.workers < 1:
        raise InputError("--workers must be at least 1")
    if args.workers and args.scheduler:
        raise InputError("--workers starts a LocalCluster, --scheduler uses an existing one: "
                         "give one of them")
    client = None
    try:
        if args.scheduler:
            from .sweep import connect
            client = connect(args.scheduler)
        elif args.workers:
            from .sweep import local_client
            client = local_client(args.workers)
        res = plan_gcode(gcode, opts, progress_for, client=client)
        paths = write_outputs(res, outdir, deterministic=not args.timings)
    finally:
        for b in bars:
            b.close()
        if client is not None:
            cluster = client.cluster if args.workers else None
            client.close()
            if cluster is not None:
                cluster.close()
    for w in res.warnings:
        console.warn(w)
    o = res.orient
    if res.placement is not None:
        pl = res.placement
        console.info(f"placement: part centre at ({pl['x_mm']:.1f}, {pl['y_mm']:.1f}) mm, turned "
                     f"{pl['rotation_deg']:.1f} deg, chosen from {pl['candidates']} candidates")
    console.info(f"{gcode}: {len(res.toolpath):,} moves, {res.toolpath.n_layers} layers, "
                 f"{o.points:,} points planned on {res.cell.robot.name} ({res.cell.name})")
    console.info(f"tilt max {o.tilt_max_deg:.2f} deg (limit {args.max_tilt:g}), min joint margin "
                 f"{min(o.joint_margin_min_deg):.1f} deg, min |J5| {o.q5_min_abs_deg:.1f} deg")
    if res.timing is not None:
        tr = res.timing
        console.info(f"cycle {tr.cycle_s:.1f} s (extrusion {tr.extrusion_s:.1f} s, travel "
                     f"{tr.travel_s:.1f} s), {100 * tr.within_tol_fraction:.1f} % of the path "
                     f"within 2 % of the feed, {len(tr.dips)} speed dips")
    console.info("wrote " + ", ".join(str(p) for p in paths))
    problem = infeasible_message(res, outdir / (gcode.stem + "_report.json"))
    if problem:
        raise InfeasiblePlan(problem)
    return EXIT_OK


# ---- nps sweep ---------------------------------------------------------------------------------

def _add_sweep(sub) -> None:
    p = sub.add_parser("sweep", help="plan every combination of a study's options on Dask; one "
                                     "table of results")
    p.add_argument("study", help="study TOML: gcode globs, [grid] and [fixed] nps plan options")
    p.add_argument("-o", "--output", metavar="DIR", required=True,
                   help="folder for results.parquet, results.csv and the finished rows")
    p.add_argument("--scheduler", metavar="ADDR",
                   help="an existing Dask scheduler (tcp://host:8786); default: a LocalCluster "
                        "with one worker per core")
    p.add_argument("--workers", type=int, metavar="N",
                   help="LocalCluster worker processes (default: one per core)")
    p.add_argument("--keep-outputs", action="store_true",
                   help="also write every plan's outputs to DIR/plans/PART_ID/")
    p.add_argument("--restart", action="store_true",
                   help="plan everything again instead of keeping the finished rows in DIR")
    p.set_defaults(func=_run_sweep)


def _run_sweep(args, console: Console) -> int:
    from .sweep import connect, load_study, run
    study = load_study(args.study)
    if args.workers is not None and args.workers < 1:
        raise InputError("--workers must be at least 1")
    client = connect(args.scheduler) if args.scheduler else None
    bar = console.bar("sweep", "plans")
    try:
        df = run(study, client=client, outdir=args.output, keep_outputs=args.keep_outputs,
                 workers=args.workers, progress=bar, resume=not args.restart)
    finally:
        bar.close()
        if client is not None:
            client.close()
    counts = df["exit"].value_counts().to_dict() if len(df) else {}
    console.info(f"{len(df)} plans: {counts.get(0, 0)} feasible, {counts.get(3, 0)} infeasible, "
                 f"{counts.get(2, 0)} bad input, {counts.get(1, 0)} internal errors; wrote "
                 f"{Path(args.output) / 'results.parquet'}, {Path(args.output) / 'results.csv'}")
    return EXIT_OK


# ---- nps gui -----------------------------------------------------------------------------------

def _add_gui(sub) -> None:
    p = sub.add_parser("gui", help="a window: pick a G-code and the main options, plan it, see "
                                   "the summary and open the report")
    p.add_argument("gcode", nargs="?", help="G-code file to load (optional)")
    p.add_argument("--example", action="store_true", help="load the bundled example")
    p.set_defaults(func=_run_gui)


def _run_gui(args, console: Console) -> int:
    from .gui import main as gui_main
    return gui_main(gcode=args.gcode, example=args.example)


# ---- wiring ------------------------------------------------------------------------------------

_COMMANDS = [_add_normals, _add_example]
_COMMANDS += [_add_fk, _add_ik, _add_plan, _add_gui]
_COMMANDS += [_add_sweep]
# (more commands register here: fk, ik, plan, gui)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="nps", description="Toolpath planner for robotic non-planar 3D printing.")
    p.add_argument("--version", action="version", version=f"nps {__version__}")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress or info messages")
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for add in _COMMANDS:
        add(sub)
    # the common flags work after the command too (`nps plan x.gcode -q`); SUPPRESS keeps the
    # value given before the command when the command's parser does not see the flag
    for sp in sub.choices.values():
        sp.add_argument("-q", "--quiet", action="store_true", default=argparse.SUPPRESS,
                        help="no progress or info messages")
        sp.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                        help="show tracebacks")
    return p


_NEGATIVE = re.compile(r"^-\.?\d")


def _join_negative_values(parser: argparse.ArgumentParser, argv: list[str]) -> list[str]:
    """`--place -1200,0` as `--place=-1200,0`: argparse takes a value that starts with '-' and is
    not a plain number (a comma list) for an option, and the option then misses its value."""
    takes_value = set()
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    for sp in [parser] + [c for a in subs for c in a.choices.values()]:
        for a in sp._actions:
            if a.option_strings and a.nargs != 0:
                takes_value.update(o for o in a.option_strings if o.startswith("--"))
    out: list[str] = []
    i = 0
    while i < len(argv):
        tok = argv[i]
        if tok in takes_value and i + 1 < len(argv) and _NEGATIVE.match(argv[i + 1]):
            out.append(f"{tok}={argv[i + 1]}")
            i += 2
            continue
        out.append(tok)
        i += 1
    return out


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    try:
        parser = build_parser()
        args = parser.parse_args(_join_negative_values(parser, argv))
        if not getattr(args, "func", None):
            build_parser().print_help(sys.stderr)
            return EXIT_INPUT
        console = Console(quiet=args.quiet)
        return int(args.func(args, console) or 0)
    except InputError as e:
        if debug:
            traceback.print_exc()
        print(f"nps: error: {e}", file=sys.stderr)
        return EXIT_INPUT
    except InfeasiblePlan as e:
        if debug:
            traceback.print_exc()
        print(f"nps: infeasible: {e}", file=sys.stderr)
        return EXIT_INFEASIBLE
    except KeyboardInterrupt:
        print("nps: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # a bug, not bad input: say so in one line, keep the trace for --debug
        if debug:
            traceback.print_exc()
        print(f"nps: internal error: {type(e).__name__}: {e} (run with --debug for the "
              f"traceback)", file=sys.stderr)
        return EXIT_INTERNAL


if __name__ == "__main__":
    sys.exit(main())
