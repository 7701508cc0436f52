"""The whole job as one function: G-code -> normals -> orientation -> timing -> outputs.

`plan_gcode` computes (pure: no printing, no files written); `write_outputs` writes everything
atomically in one go. The CLI and notebooks call these; each stage stays usable on its own.
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from . import dwell
from . import kinematics as kin
from .atomic import StagedOutputs
from .cell import Cell, load_cell
from .collision import CollisionOptions, CollisionReport
from .errors import InfeasiblePlan, InputError
from .file_normals import normals_from_file
from .machine import load_machine
from .gcode import read_gcode, z_drops
from .normals import NormalOptions, Normals, estimate_normals
from .orient import OrientOptions, OrientReport, plan_orientation
from .progress import Progress
from .refit import MoveLimits
from .reduce import (ReduceOptions, ReduceReport, reduce_points, slowed_move_caps,
                     undo_too_fast)
from .retract import ActionReport, add_standstill_actions, primes_as_standstill, stand_rows
from .timing import TimingLimits, TimingReport, TravelSpec, time_trajectory
from .toolpath import Toolpath
from .trajectory import Trajectory

# progress_for(stage) -> callback for that stage (or None)
ProgressFactory = Optional[Callable[[str], Progress]]

EXTRUDERS = ("ao", "triggspeed", "do", "none")
CORNER_SPEEDS = ("polyline", "path")
TIMING_SOLVERS = ("reachability", "toppra")


@dataclass(frozen=True)
class PlanOptions:
    orient: OrientOptions = OrientOptions()
    normals: NormalOptions = NormalOptions()
    cell: str | None = None             # packaged cell name or TOML path; None = default cell
    robot: str | None = None            # replaces the cell's robot
    tool: str | None = None             # replaces the cell's tool
    speed_mm_s: float | None = None     # one TCP speed for all extrusion instead of the G-code F
    speed_scale: float = 1.0            # multiplies every G-code feed
    vel_scale: float | None = None      # fraction of datasheet joint speeds (None: the cell's)
    tcp_acc_mm_s2: float = 2000.0       # tangential TCP acceleration on extrusion runs
    acc_scale: float = 1.0              # multiplies the cell's joint accelerations
    # what the feed bounds: "polyline" the speed along the G-code's points (what PART_traj.csv
    # lists), "path" the TCP's speed on the rounded corners (the polyline speed then exceeds the
    # feed inside corner zones)
    corner_speed: str = "polyline"
    lift_mm: float = 2.0                # travel clearance above the printed part nearby
    # TOPP-RA on the runs: the vectorised reachability pass, or toppra's own solver (the
    # reference implementation: the same constraints, much slower on long paths)
    timing_solver: str = "reachability"
    max_lines: int = 20000              # RAPID lines per module before splitting
    extruder: str = "ao"                # ao | triggspeed | do | none
    rapid: bool = True                  # write the RAPID program (feasible plans only)
    fix_z_drops: bool = False           # repair the fork's Z-drop bug while reading
    machine: str | None = None          # 5-axis machine (name in models/machines or TOML path)
    reduce: ReduceOptions = ReduceOptions()  # point reduction between orientation and timing
    ao_step: float = 0.01               # RAPID: a new extruder value only past this relative change
    collision: CollisionOptions = CollisionOptions()   # --clearance, --no-collision
    rotate_deg: float = 0.0             # part turned about the bed normal before placing it
    place_objective: str = "margin"     # what orient.place = "auto" maximises (placement.py)

    def validate(self) -> None:
        self.orient.validate()
        self.reduce.validate()
        self.collision.validate()
        if self.extruder not in EXTRUDERS:
            raise InputError(f"--extruder must be one of {', '.join(EXTRUDERS)}")
        # `not 0 < x < inf` also refuses NaN, which every comparison lets through
        for name, flag in (("speed_scale", "--speed-scale"), ("tcp_acc_mm_s2", "--tcp-acc"),
                           ("acc_scale", "--acc-scale")):
            if not 0 < getattr(self, name) < np.inf:
                raise InputError(f"{flag} must be a positive number, not {getattr(self, name)}")
        if self.speed_mm_s is not None and not 0 < self.speed_mm_s < np.inf:
            raise InputError(f"--speed must be a positive number, not {self.speed_mm_s}")
        if self.speed_mm_s is not None and self.speed_scale != 1.0:
            raise InputError("--speed sets one speed for all extrusion and --speed-scale scales "
                             "the G-code's feeds: give one of them, not both")
        if self.vel_scale is not None and not 0 < self.vel_scale <= 1:
            raise InputError("--vel-scale must be in (0, 1]")
        if self.timing_solver not in TIMING_SOLVERS:
            raise InputError(f"--timing-solver must be one of {', '.join(TIMING_SOLVERS)}")
        if self.corner_speed not in CORNER_SPEEDS:
            raise InputError(f"--corner-speed must be one of {', '.join(CORNER_SPEEDS)}")
        if not 0 <= self.ao_step < 1:
            raise InputError(f"--ao-step must be a fraction in [0, 1), not {self.ao_step}")
        if self.max_lines < 100:
            raise InputError("--max-lines must be at least 100")
        if not 0 <= self.lift_mm < np.inf:
            raise InputError(f"--lift must be a number of mm >= 0, not {self.lift_mm}")
        if not -np.inf < self.rotate_deg < np.inf:
            raise InputError(f"--rotate must be a finite number of deg, not {self.rotate_deg}")
        from .placement import OBJECTIVES
        if self.place_objective not in OBJECTIVES:
            raise InputError(f"--place-objective must be one of {', '.join(OBJECTIVES)}")


@dataclass
class PlanResult:
    gcode: Path
    options: PlanOptions
    toolpath: Toolpath
    normals: Normals
    cell: Cell
    trajectory: Trajectory              # timed when feasible
    orient: OrientReport
    timing: TimingReport | None
    stage_s: dict = field(default_factory=dict)
    travel_problem: str | None = None   # why a travel between runs cannot be planned
    reduction: ReduceReport | None = None
    actions: ActionReport | None = None  # the G-code's retract / prime at standstill
    rapid_warnings: list = field(default_factory=list)  # what the RAPID export could not make safe
    collision: CollisionReport | None = None
    clearance: object = None            # collision.Clearance per trajectory row (None: off)

    @property
    def collision_count(self) -> int:
        return self.collision.unresolved_count if self.collision is not None else 0
    placement: dict | None = None       # --place auto: the chosen placement and runners-up

    @property
    def feasible(self) -> bool:
        return (self.orient.unreachable_count == 0 and self.travel_problem is None
                and self.collision_count == 0)

    @property
    def warnings(self) -> list[str]:
        extra = [f"travel: {self.travel_problem}"] if self.travel_problem else []
        extra += [f"rapid: {w}" for w in self.rapid_warnings]
        return list(self.toolpath.warnings) + list(self.normals.warnings) + extra


# ---- robot callables in the wobj frame ---------------------------------------------------------

def tcp_fk(cell: Cell, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Joints -> TCP pose in the wobj frame: (xyz_m (K,3), quat_wxyz (K,4))."""
    T = kin.inv_pose(cell.wobj) @ kin.fk(cell.robot, np.atleast_2d(q)) @ cell.tool.tcp
    return T[:, :3, 3].copy(), kin.matrix_to_quat(T)


def tcp_ik(cell: Cell, xyz_m: np.ndarray, quat_wxyz: np.ndarray, q_near: np.ndarray) -> np.ndarray:
    """TCP poses in the wobj frame -> joints on the branch of q_near, nearest equivalents; NaN
    where that branch has no solution within the limits."""
    T = cell.wobj @ kin.pose_matrix(xyz_m, quat_wxyz) @ kin.inv_pose(cell.tool.tcp)
    sols = kin.ik_in_limits(cell.robot, T, 0.0, q_prev=q_near)
    br = kin.branch_of(cell.robot, q_near)
    return sols[np.arange(len(br)), br]


def timing_setup(cell: Cell, opts: PlanOptions = PlanOptions()) -> tuple[TimingLimits, TravelSpec]:
    """The timing stage's limits and travel callables for a cell and plan options."""
    limits = TimingLimits(
        vel_rad_s=cell.robot.vel_rad_s, acc_rad_s2=cell.acc_rad_s2 * opts.acc_scale,
        tcp_acc_m_s2=opts.tcp_acc_mm_s2 * 1e-3, speed_scale=opts.speed_scale,
        vel_scale=cell.vel_scale if opts.vel_scale is None else opts.vel_scale,
        feed_override_m_s=None if opts.speed_mm_s is None else opts.speed_mm_s * 1e-3,
        corner_path_speed=opts.corner_speed == "path")
    # travel samples no closer than the shortest move at the travel speed cap
    min_move_s = opts.reduce.min_move_ms * 1e-3 if opts.reduce.enabled else 0.0
    step_m = max(TravelSpec.travel_step_m, TravelSpec.travel_speed_m_s * min_move_s)
    # ... and no closer in tool turn than the wrist (axes 4, 5) turns in that time: a turn on
    # the spot sampled every 3 deg took 15-19 ms a sample
    wrist_deg_s = float(np.degrees(np.max(limits.vel_rad_s[3:5]))) * limits.vel_scale
    step_deg = max(TravelSpec.travel_step_deg, wrist_deg_s * min_move_s)
    travel = TravelSpec(ik=lambda x, qt, qn: tcp_ik(cell, x, qt, qn),
                        fk=lambda q: tcp_fk(cell, q), clearance_m=opts.lift_mm * 1e-3,
                        travel_step_m=step_m, travel_step_deg=step_deg, min_move_s=min_move_s,
                        memo={})
    return limits, travel


# ---- the job -----------------------------------------------------------------------------------

def _refuse_z_drops(tp: Toolpath, gcode) -> None:
    """A move that dives to the bed through the printed part would drive the nozzle into it: the
    robot must never get such a program, so the plan stops unless the user repairs them."""
    rows = z_drops(tp)
    if rows.size:
        r = int(rows[0])
        raise InputError(f"Z falls to {tp.xyz_mm[r, 2]:.3f} mm, far below layer {tp.layer[r]}, on "
                         f"{rows.size} moves (the first here; a known bug of the non-planar fork): "
                         f"the nozzle would dive into the part; rerun with --fix-z-drops to set "
                         f"them to their layer's Z", str(gcode), int(tp.line[r]))


def plan_normals(tp: Toolpath, opts: NormalOptions = NormalOptions(),
                 progress: Progress = None) -> Normals:
    """The file's own tool directions where it gives them (5-axis, I J K), else estimated."""
    if tp.tool_dir is None:
        return estimate_normals(tp, opts, progress=progress)
    return normals_from_file(tp, lambda t: estimate_normals(t, opts, progress=progress))


def _note_steep_file_directions(nr: Normals, max_tilt_deg: float) -> Normals:
    """The file's directions are what its printer did; a robot plan keeps to the tilt cone, so
    say where that changes the nozzle's direction."""
    tilt = np.degrees(np.arccos(np.clip(nr.normal[:, 2], -1.0, 1.0)))
    steep = tilt > max_tilt_deg + 1e-9
    if not steep.any():
        return nr
    msg = (f"tool directions: {int(steep.sum()):,} of {tilt.size:,} points tilt more than "
           f"--max-tilt {max_tilt_deg:g} deg in the file (up to {tilt.max():.1f} deg): the plan "
           f"holds them to the tilt cone")
    return replace(nr, warnings=tuple(nr.warnings) + (msg,))


def plan_gcode(gcode: str | Path, opts: PlanOptions = PlanOptions(),
               progress_for: ProgressFactory = None, client=None) -> PlanResult:
    """Run every stage; an infeasible orientation stops before timing (no exception).
    orient.place = "auto" searches the placement first (its candidates on the Dask `client`
    when given); the result's options then hold the placement chosen."""
    opts.validate()
    bar = progress_for or (lambda stage: None)
    stage_s: dict[str, float] = {}

    t = time.perf_counter()
    cell = load_cell(opts.cell, robot=opts.robot, tool=opts.tool)
    stage_s["cell"] = time.perf_counter() - t

    t = time.perf_counter()
    machine = load_machine(opts.machine) if opts.machine else None
    tp = read_gcode(gcode, progress=bar("read"), fix_z_drops=opts.fix_z_drops, machine=machine)
    stage_s["read"] = time.perf_counter() - t
    _refuse_z_drops(tp, gcode)

    t = time.perf_counter()
    nr = plan_normals(tp, opts.normals, progress=bar("normals"))
    stage_s["normals"] = time.perf_counter() - t
    if tp.tool_dir is not None:
        nr = _note_steep_file_directions(nr, opts.orient.max_tilt_deg)

    placement = None
    if opts.orient.place == "auto":
        from .placement import search_placement
        t = time.perf_counter()
        found = search_placement(tp, nr, cell, opts, client)
        opts = replace(opts, rotate_deg=found.rotation_deg,
                       orient=replace(opts.orient, place=f"{found.x_mm!r},{found.y_mm!r}"))
        placement = found.record()
        stage_s["placement"] = time.perf_counter() - t
    if opts.rotate_deg:
        from .placement import rotate_toolpath
        tp, nr = rotate_toolpath(tp, nr, opts.rotate_deg)

    t = time.perf_counter()
    traj, orep = plan_orientation(tp, nr, cell, opts.orient, progress=bar("orient"),
                                   client=client)
    stage_s["orient"] = time.perf_counter() - t

    timing = None
    travel_problem = None
    reduction = None
    clear = None
    actions = None
    # collision after the point reduction: the beads come from every point, the checks and the
    # avoidance run on the targets the robot is sent to (a fifth of the rows on a sliced part)
    full = traj
    if orep.unreachable_count == 0:
        t = time.perf_counter()
        traj, _ = primes_as_standstill(traj, tp)     # primes written as nanometre moves
        stand = dwell.standing_seconds(tp, traj)     # G4 dwells: where the robot stands
        traj = dwell.split_runs(traj, stand)
        limits, travel = timing_setup(cell, opts)
        motion = MoveLimits(limits.vel_rad_s * limits.vel_scale, limits.acc_rad_s2,
                            limits.tcp_acc_m_s2, limits.blend_radius_m)
        traj, reduction = reduce_points(traj, opts.reduce, fk=lambda q: tcp_fk(cell, q),
                                        motion=motion)
        stage_s["reduce"] = time.perf_counter() - t
    t = time.perf_counter()
    traj, crep, part = _collision_stage(traj, cell, opts, full)
    stage_s["collision"] = time.perf_counter() - t

    if orep.unreachable_count == 0 and crep.unresolved_count == 0:
        t = time.perf_counter()
        firmware_mm = travel.retract_mm         # stands for a G10's length (not in the file)
        travel = _gcode_retraction(traj, tp, travel)
        try:
            untimed = traj
            traj, timing = time_trajectory(traj, limits, travel, solver=opts.timing_solver,
                                           progress=bar("timing"),
                                           stand_s=dwell.stand_rows(traj, stand))
            traj, timing = _retime_slowed(untimed, traj, timing, full, limits, travel, opts,
                                          stand)
            traj, timing, clear = _lift_travels(traj, timing, cell, opts, crep, limits, travel,
                                                part, stand)
            rows_before = traj.t_s.copy()
            traj, timing = dwell.insert_waits(traj, timing, stand)
            traj, timing = _thin_travel(traj, timing, travel)
            traj, timing, actions = _standstill_actions(traj, tp, timing, travel, firmware_mm)
            if len(traj) != len(rows_before) or not np.array_equal(traj.t_s, rows_before):
                clear = None        # rows dropped or added: the final pass checks them anew
        except InfeasiblePlan as e:
            # the path is reachable but a move between runs is not: same outcome as unreachable
            # points (exit 3, report, no RAPID), with the reason in the report
            travel_problem = str(e)
        except InputError as e:
            row = getattr(e, "row", None)
            if e.path is not None or row is None or traj.source_row[row] < 0:
                raise
            raise InputError(e.message.replace(f" (trajectory row {row})", ""), str(gcode),
                             int(tp.line[traj.source_row[row]])) from e
        stage_s["timing"] = time.perf_counter() - t
    t = time.perf_counter()
    clear = _final_clearance(traj, cell, opts, crep, part, clear)
    stage_s["collision"] += time.perf_counter() - t
    return PlanResult(gcode=Path(gcode), options=opts, toolpath=tp, normals=nr, cell=cell,
                      trajectory=traj, orient=orep, timing=timing, stage_s=stage_s,
                      travel_problem=travel_problem, reduction=reduction, collision=crep,
                      actions=actions,
                      placement=placement,
                      clearance=clear)


# ---- collision (planner/collision): a stage of its own between orientation and timing ----------

def _collision_stage(traj: Trajectory, cell: Cell, opts: PlanOptions,
                     full: Trajectory | None = None):
    """Check and avoidance on traj; `full`: the unreduced trajectory traj was reduced from (its
    every point lays the part)."""
    from .collision import check_and_avoid
    from .collision.stage import printed_part
    o = opts.orient
    lo = cell.robot.lower_rad + np.radians(o.joint_margin_deg)
    hi = cell.robot.upper_rad - np.radians(o.joint_margin_deg)
    wrist = np.radians(o.wrist_margin_deg)

    def joint_ok(q):
        return np.all((q >= lo) & (q <= hi), axis=1) & (np.abs(q[:, 4]) >= wrist)
    part = None
    if full is not None and full is not traj and opts.collision.enabled and cell.tool.collision:
        part = printed_part(full, opts.collision)
    traj, crep, _, part = check_and_avoid(traj, cell, opts.collision,
                                          lambda x, qt, qn: tcp_ik(cell, x, qt, qn),
                                          o.max_tilt_deg, joint_ok, part)
    return traj, crep, part


def _lift_travels(traj, timing, cell, opts, crep, limits, travel, part, stand=None):
    """Travels whose tool body comes under the clearance fly again, higher (twice at most);
    also returns the clearance of the trajectory returned (None if not measured)."""
    from dataclasses import replace as _replace
    from .collision import final_clearance
    c = opts.collision
    if not c.enabled or not cell.tool.collision:
        return traj, timing, None
    lift = opts.lift_mm
    for attempt in range(3):
        clear = final_clearance(traj, cell, c, part)
        travel_rows = traj.source_row < 0
        short = clear.distance_m[travel_rows] * 1e3
        if attempt == 2 or not short.size or short.min() >= c.clearance_mm:
            break
        lift += c.clearance_mm - float(short.min()) + 1.0
        crep.travel_lift_mm = lift
        traj = _untimed(traj)
        traj, timing = time_trajectory(traj, limits,
                                       _replace(travel, clearance_m=lift * 1e-3),
                                       solver=opts.timing_solver,
                                       stand_s=dwell.stand_rows(traj, stand))
    return traj, timing, clear


def _retime_slowed(untimed: Trajectory, timed: Trajectory, timing: TimingReport,
                   full: Trajectory, limits: TimingLimits, travel: TravelSpec,
                   opts: PlanOptions, stand) -> tuple[Trajectory, TimingReport]:
    """A second timing pass where moves the reduction slowed to the minimum take longer than
    it (their caps raised, planner/reduce.py), and a third that gives any move it made too fast
    its cap back: the plan is the timing of the final caps, kept where it is shorter."""
    min_s = travel.min_move_s
    raised = slowed_move_caps(untimed, timed, full, min_s) if opts.reduce.enabled else None
    if raised is None:
        return timed, timing

    def run(feed):
        return time_trajectory(replace(untimed, feed_m_s=feed), limits, travel,
                               solver=opts.timing_solver, stand_s=dwell.stand_rows(untimed, stand))
    t2, r2 = run(raised)
    back = undo_too_fast(untimed, t2, raised, np.asarray(untimed.feed_m_s, float), min_s)
    if back is not None:
        t2, r2 = run(back)
    return (t2, r2) if r2.cycle_s < timing.cycle_s else (timed, timing)


def _gcode_retraction(traj: Trajectory, tp: Toolpath, travel: TravelSpec) -> TravelSpec:
    """Where the G-code retracts or primes between runs the robot stands for it (not chained),
    and those actions replace the timing stage's own retract during the lift."""
    rows = stand_rows(traj, tp)
    if not rows.size:
        return travel
    return replace(travel, stand_rows=rows, retract_mm=0.0)


def _thin_travel(traj: Trajectory, timing: TimingReport, travel: TravelSpec):
    """Travel samples no closer in time than the shortest move (planner/reduce.py)."""
    from .reduce import thin_travel
    traj, kept = thin_travel(traj, travel.min_move_s)
    d = timing.dips       # its rows are run rows, which all stay
    return traj, replace(timing, dips=replace(d, start_row=np.searchsorted(kept, d.start_row),
                                              end_row=np.searchsorted(kept, d.end_row)))


def _standstill_actions(traj: Trajectory, tp: Toolpath, timing: TimingReport,
                        travel: TravelSpec, firmware_mm: float):
    """The G-code's retract / prime as standstill rows; their time is in the cycle time."""
    traj, rep, new_index = add_standstill_actions(traj, tp, travel.retract_mm_s, firmware_mm)
    if rep.standstill_s > 0:
        d = timing.dips
        dips = replace(d, start_row=new_index[d.start_row], end_row=new_index[d.end_row])
        t = np.asarray(traj.t_s)
        timing = replace(timing, cycle_s=float(t[-1] - t[0]), dips=dips,
                         travel_s=timing.travel_s + rep.standstill_s)
    return traj, timing, rep


def _untimed(traj: Trajectory) -> Trajectory:
    """The extrusion rows of a timed trajectory, as the orientation stage gave them."""
    return replace(traj.take(traj.source_row >= 0), t_s=None, v_m_s=None, e_rate_mm_s=None,
                   dwell_s=None)


def _final_clearance(traj, cell, opts, crep, part, clear=None):
    from .collision import final_clearance, summarise, tool_shapes
    from .collision.robot import link_clearance
    if clear is None or len(clear.distance_m) != len(traj):
        clear = final_clearance(traj, cell, opts.collision, part)
    if clear is not None:
        shapes = tool_shapes(cell, opts.collision)
        summarise(crep, traj, clear, shapes.names,
                  link_clearance(cell, traj.q_rad, (traj.xyz_m, traj.quat_wxyz, shapes.whole)))
    return clear


# ---- outputs -----------------------------------------------------------------------------------

def rapid_cell(cell: Cell):
    from .rapid import RapidCell
    tcp, wobj = cell.tool.tcp, cell.wobj
    return RapidCell(robot_name=cell.robot.name, tool_name=cell.tool.name,
                     tcp_mm=tuple(tcp[:3, 3] * 1e3), tcp_quat_wxyz=tuple(kin.matrix_to_quat(tcp)),
                     tool_mass_kg=cell.tool.mass_kg, tool_cog_mm=tuple(cell.tool.cog_m * 1e3),
                     wobj_mm=tuple(wobj[:3, 3] * 1e3),
                     wobj_quat_wxyz=tuple(kin.matrix_to_quat(wobj)),
                     ao_signal=cell.extruder_ao, do_signal=cell.extruder_do,
                     retract_do=cell.signals.get("extruder_retract_do", ""),
                     prime_do=cell.signals.get("extruder_prime_do", ""),
                     ao_scale=float(cell.rapid.get("ao_scale", 1.0)))


def _limits(res: PlanResult) -> dict:
    o = res.options
    rob = res.cell.robot
    vel_scale = res.cell.vel_scale if o.vel_scale is None else o.vel_scale
    return {
        "max_tilt_deg": o.orient.max_tilt_deg,
        "joint_margin_deg": o.orient.joint_margin_deg,
        "wrist_margin_deg": o.orient.wrist_margin_deg,
        "joint_limits_deg": np.degrees(np.stack([rob.lower_rad, rob.upper_rad], 1)).tolist(),
        "joint_speed_deg_s": np.degrees(rob.vel_rad_s * vel_scale).tolist(),
        "joint_acc_deg_s2": np.degrees(res.cell.acc_rad_s2 * o.acc_scale).tolist(),
        "tcp_acc_mm_s2": o.tcp_acc_mm_s2,
        "corner_speed": o.corner_speed,
        "speed_mm_s": o.speed_mm_s,
        "speed_scale": o.speed_scale,
    }


def build_plan_report(res: PlanResult, deterministic: bool = True):
    """The report dict and the arrays the HTML plots."""
    from .reduce import move_rate_stats
    from .report import ReportArrays, build_report
    traj = res.trajectory
    rob = res.cell.robot
    limits_deg = np.degrees(np.stack([rob.lower_rad, rob.upper_rad], 1))
    src = traj.source_row
    line = np.where(src >= 0, res.toolpath.line[np.maximum(src, 0)], -1)
    arrays = ReportArrays.from_trajectory(traj, limits_deg, source_line=line)
    orient = asdict(res.orient)
    unreachable = orient.pop("unreachable")
    orient.pop("stage_s", None)
    orient.pop("solve_s", None)
    metrics = {"normal_corrections": int(res.normals.corrected),
               "layers": int(res.toolpath.n_layers), "runs": int(res.toolpath.n_runs),
               "orient": orient}
    g4 = res.toolpath.dwell_s
    if g4 is not None:
        # G4 waits the G-code asks for; waited_s: those the timed plan stands for (in cycle_time_s)
        metrics["dwells"] = {"rows": int(np.count_nonzero(g4)), "total_s": float(g4.sum()),
                             "waited_s": float(res.timing.dwell_s) if res.timing else 0.0}
    if res.collision is not None:
        metrics["collision"] = collision_metrics(res.collision)
        unreachable = list(unreachable) + list(res.collision.unresolved)
    dips = None
    if res.placement is not None:
        metrics["placement"] = res.placement
    if res.timing is not None:
        tr = res.timing
        metrics["timing"] = tr.summary()
        metrics["cycle_time_s"] = tr.cycle_s
        metrics["moves"] = move_rate_stats(traj)
        # the timing stage knows the speed along every segment (its grid), not only the segment
        # mean, so its figure replaces the per-segment estimate measured from the rows
        metrics["tcp_speed_error"] = {
            "tolerance": 0.02,
            "within_tolerance_fraction": tr.within_tol_fraction,
            "ramp_fraction": tr.ramp_fraction,
            "dip_fraction": tr.dip_fraction,
            "max_fraction": tr.max_speed_error,
            "zone_slow_fraction": tr.zone_slow_fraction,
            "definition": "TCP speed along the timed path vs commanded feed, fraction of "
                          "extrusion length; ramps = speeding up from / slowing to rest where the "
                          "robot stops at run ends; dips = slower stretches inside runs, listed "
                          "with their cause; measured along the programmed path (the G-code "
                          "polyline): zone_slow_fraction is the part of the length in corner "
                          "zones where the rounded corner path itself runs more than the "
                          "tolerance slower, at corners where the plan holds the feed",
        }
        dips = res.timing.dips.records(limit=1000)
        for d in dips:  # rows of the timed trajectory -> G-code lines, which a user can open
            d["gcode_line"] = int(line[d["start_row"]])
    if res.reduction is not None:
        metrics["reduction"] = res.reduction.summary()
    if res.actions is not None:
        metrics["extruder_actions"] = res.actions.summary()
    stage_s = dict(res.stage_s)
    stage_s.update({f"orient.{k}": v for k, v in res.orient.stage_s.items()})
    report = build_report(
        gcode_path=res.gcode, dialect=res.toolpath.dialect, options=asdict(res.options),
        cell={"robot": rob.name, "wobj": res.cell.wobj, "tool": res.cell.tool.tcp,
              "name": res.cell.name, "tool_name": res.cell.tool.name},
        placement_offset_mm=res.orient.offset_mm, limits=_limits(res), timing_s=stage_s,
        metrics=metrics, arrays=arrays,
        unreachable=unreachable if unreachable else None, dips=dips,
        warnings=res.warnings, feasible=res.feasible, deterministic=deterministic)
    return report, arrays


def collision_metrics(c: CollisionReport) -> dict:
    """The collision stage's figures for the report (its unresolved rows go to `unreachable`)."""
    out = asdict(c)
    out.pop("unresolved")
    out.pop("stage_s")
    out["unresolved_count"] = c.unresolved_count
    out["checked"] = bool(c.enabled and c.rows_checked > 0)
    out["definition"] = ("clearance: smallest distance (mm) from the tool's [[collision]] shapes "
                         "to the beads printed up to that row and to the bed (z = 0); while "
                         "printing the nozzle within tip_exclude_mm of the tip is left out; "
                         "distances to the part above cap_mm are reported as cap_mm")
    return out


def write_outputs(res: PlanResult, outdir: str | Path, stem: str | None = None,
                  deterministic: bool = True) -> list[Path]:
    """Write PART.csv, PART_traj.csv, the RAPID program (feasible plans), the report JSON and HTML;
    all files appear together or none does."""
    from .export import write_points_csv, write_traj_csv
    from .rapid import remove_stale_modules, render_rapid
    from .report import render_html, report_json_text

    outdir = Path(outdir)
    stem = stem or res.gcode.stem
    t = time.perf_counter()
    rapid_files: dict[str, str] = {}
    if res.feasible and res.options.rapid:
        traj = res.trajectory
        conf = kin.confdata(res.cell.robot, traj.q_rad)
        res.rapid_warnings.clear()
        settings = res.cell.rapid
        rapid_files = render_rapid(stem, traj, rapid_cell(res.cell), conf,
                                   max_lines=res.options.max_lines,
                                   extruder=res.options.extruder, ao_step=res.options.ao_step,
                                   load_dir=settings.get("load_dir", "HOME:"),
                                   scale_lag_s=settings.get("scale_lag_s", 0.0),
                                   dip_lag_s=settings.get("dip_lag_s", 0.0),
                                   notes=res.rapid_warnings)
    res.stage_s["rapid"] = time.perf_counter() - t
    report, arrays = build_plan_report(res, deterministic)
    staged = StagedOutputs()
    try:
        nr = res.normals
        with staged.open(outdir / f"{stem}.csv", "wb") as f:
            write_points_csv(None, res.toolpath.xyz_mm[nr.rows], nr.normal, stream=f)
        with staged.open(outdir / f"{stem}_traj.csv", "wb") as f:
            write_traj_csv(None, res.trajectory, stream=f)
        if res.clearance is not None:
            from .export import write_clearance_csv
            with staged.open(outdir / f"{stem}_clearance.csv", "wb") as f:
                write_clearance_csv(f, res.clearance.distance_m * 1e3)
        for name in sorted(rapid_files):
            with staged.open(outdir / name) as f:
                f.write(rapid_files[name])
        with staged.open(outdir / f"{stem}_report.json") as f:
            f.write(report_json_text(report))
        with staged.open(outdir / f"{stem}_report.html") as f:
            f.write(render_html(report, arrays))
        paths = staged.commit()
    except BaseException:
        staged.discard()
        raise
    # a program from an earlier run must not sit beside a report it does not match
    remove_stale_modules(outdir, stem, {p.name for p in paths})
    return paths
