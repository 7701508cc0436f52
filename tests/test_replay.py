"""Replay the RAPID program of a real plan (the bundled example, reduced, split into parts) with
an interpreter of its own (tests/rapid_replay.py) and check what the robot and extruder do."""
from __future__ import annotations

import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from planner import kinematics as kin
from planner.pipeline import PlanOptions, plan_gcode, rapid_cell
from planner.rapid import render_rapid

from rapid_replay import replay

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "dome_square.gcode"
MAX_LINES = 3000


@pytest.fixture(scope="module")
def plan():
    res = plan_gcode(EXAMPLE, PlanOptions())
    traj = res.trajectory
    conf = kin.confdata(res.cell.robot, traj.q_rad)
    out = {}
    for mode in ("ao", "triggspeed"):
        notes: list[str] = []
        files = render_rapid("dome", traj, rapid_cell(res.cell), conf, max_lines=MAX_LINES,
                             extruder=mode, notes=notes)
        out[mode] = (files, notes)
    return res, out


def _planned_rate(traj):
    """Filament mm/s the timing planned on each row's arriving segment."""
    return np.asarray(traj.e_rate_mm_s, float)


def test_every_bead_has_the_extruder_on_at_the_planned_rate(plan):
    res, out = plan
    files, notes = out["ao"]
    traj = res.trajectory
    rp = replay(files, ao_signal=res.cell.extruder_ao)
    assert len(rp.moves) == len(traj)
    ao = np.array([m.ao for m in rp.moves])
    ext = np.asarray(traj.extrude, bool).copy()
    ext[0] = False
    want = _planned_rate(traj) * rapid_cell(res.cell).ao_scale
    # one value per group of segments within the 1 % step, plus 4-decimal rounding
    assert np.all(np.abs(ao[ext] - want[ext]) <= 0.0101 * want[ext] + 5e-5)
    assert np.all(ao[ext] > 0)
    wait = np.array([m.instr == "WaitTime" for m in rp.moves])
    travel = ~ext & ~wait
    travel[0] = False
    assert np.all(ao[travel] == 0)
    assert np.array_equal(ao[wait], want[wait])        # the retract / prime rates (next test)
    # a new value where the rate leaves its 1 % band (and at every run start): the issue's
    # program had 99 % of its updates change the value by under 0.1 %
    vals = np.array([float(v) for f in sorted(files) for v in re.findall(
        r"TriggIO nps_trig, 0\\Start\\AOp:=\w+, ([\d.]+);", files[f])])
    change = np.abs(vals[1:] / vals[:-1] - 1)
    assert vals.size < 0.6 * ext.sum()
    assert np.mean(change < 0.001) < 0.05 and np.mean(change < 0.01) < 0.1


def test_triggspeed_scale_follows_the_filament_per_mm(plan):
    res, out = plan
    files, _ = out["triggspeed"]
    traj = res.trajectory
    rp = replay(files, ao_signal=res.cell.extruder_ao)
    scale = np.array([m.speed_scale for m in rp.moves])
    ext = np.asarray(traj.extrude, bool).copy()
    ext[0] = False
    want = np.asarray(traj.e_per_m, float)[ext] / 1e3 * rapid_cell(res.cell).ao_scale
    assert np.all(np.abs(scale[ext] - want) <= 0.0101 * want + 5e-4 * want)


def test_no_module_boundary_while_the_robot_moves(plan):
    res, out = plan
    files, notes = out["ao"]
    rp = replay(files, ao_signal=res.cell.extruder_ao)
    assert len(rp.calls) == len(files) - 1 >= 3        # the example needs several parts
    assert rp.calls == sorted(f for f in files if not f.endswith("_main.mod"))
    assert rp.moving_boundaries == [] and rp.io_while_moving == []
    assert notes == []
    # the check can fail: the same program cut every 700 lines must cut inside runs or warn
    traj = res.trajectory
    conf = kin.confdata(res.cell.robot, traj.q_rad)
    small_notes: list[str] = []
    small = render_rapid("dome", traj, rapid_cell(res.cell), conf, max_lines=700,
                         notes=small_notes)
    rs = replay(small, ao_signal=res.cell.extruder_ao)
    assert rs.moving_boundaries == []
    assert any("runs longer than a module" in n for n in small_notes)
    assert any(t.count("\n") > 700 for t in small.values())
    # part boundaries cost no wait: each part loads while the one before runs (every part of
    # the example runs longer than MIN_PRELOAD_S); only the first load, before the first move,
    # waits. Parts shorter than that are named in the notes, and there the replay waits
    from planner.rapid import MIN_PRELOAD_S
    for prog, prog_notes in ((files, notes), (small, small_notes)):
        waits = replay(prog, ao_signal=res.cell.extruder_ao, load_s=MIN_PRELOAD_S).load_waits
        assert waits[0][1:] == (MIN_PRELOAD_S, 0)
        assert all(w == 0 for _, w, _ in waits[1:])
        assert not any("loads while part" in n for n in prog_notes)
    tiny_notes: list[str] = []
    tiny = render_rapid("dome", traj, rapid_cell(res.cell), conf, max_lines=300, notes=tiny_notes)
    waits = replay(tiny, ao_signal=res.cell.extruder_ao, load_s=MIN_PRELOAD_S).load_waits
    late = [k + 1 for k, (_, w, _) in enumerate(waits) if w > 0][1:]   # part numbers
    assert late and sorted(int(n.split()[1]) for n in tiny_notes if "loads while part" in n) == late
    # and the replay sees a boundary reached on the fly (a part ending in a fly-by move)
    first = sorted(f for f in files if not f.endswith("_main.mod"))[0]
    head, _, tail = files[first].rpartition(", fine, ")
    broken = dict(files, **{first: head + ", z1, " + tail})
    assert replay(broken, ao_signal=res.cell.extruder_ao).moving_boundaries


def test_program_time_is_the_cycle_time_and_no_move_is_too_short(plan):
    res, out = plan
    files, _ = out["ao"]
    traj = res.trajectory
    rp = replay(files, ao_signal=res.cell.extruder_ao)
    t = np.array([np.nan if m.t_s is None else m.t_s for m in rp.moves])
    assert np.isnan(t[0]) and np.all(t[1:] > 0)
    assert abs(np.nansum(t) - res.timing.cycle_s) < 1e-5
    min_s = res.options.reduce.min_move_ms * 1e-3
    ext = np.asarray(traj.extrude, bool)
    assert t[1:][ext[1:]].min() >= min_s - 1e-6
    # travel: the chained hops and the travel samples too
    short_travel = np.flatnonzero(~ext[1:] & (t[1:] < min_s - 1e-6)) + 1
    assert short_travel.size <= 0.01 * len(t), short_travel[:10]


def test_no_target_on_a_quadrant_boundary_under_confl_on(plan):
    res, out = plan
    files, _ = out["ao"]
    traj = res.trajectory
    rp = replay(files, ao_signal=res.cell.extruder_ao)
    q = np.degrees(np.asarray(traj.q_rad))[:, [0, 3, 5]]
    lin = [i for i, m in enumerate(rp.moves) if m.conf is not None]
    rows = [i for i in lin if rp.moves[i].confl_on]
    assert len(rows) > 0.9 * len(rp.moves)
    # under ConfL \On no target sits within 0.01 deg of a quadrant boundary (rounding the pose
    # could put the controller's solution on the other side); those run under ConfL \Off
    qa = q[rows]
    assert not np.any(np.abs(qa - 90.0 * np.round(qa / 90.0)) < 0.01)
    off = [i for i in lin if not rp.moves[i].confl_on]
    assert 0 < len(off) < 0.01 * len(lin)
    rows = lin
    conf = np.array([rp.moves[i].conf[:3] for i in rows])
    qr = q[rows]
    quadrant = np.floor(qr / 90.0).astype(int)
    near = np.abs(qr - 90.0 * np.round(qr / 90.0)) < 0.01
    assert near.any()                                   # the example has such targets
    assert np.array_equal(conf[~near], quadrant[~near])
    # a target on a boundary carries the quadrant of a neighbouring target clear of it
    for r, c in zip(*np.nonzero(near)):
        before = [k for k in range(r - 1, -1, -1) if not near[k, c]][:1]
        after = [k for k in range(r + 1, len(rows)) if not near[k, c]][:1]
        assert conf[r, c] in {quadrant[k, c] for k in before + after}, (rows[r], c)


def test_override_check_and_error_handler_switch_the_extruder_off(plan):
    res, out = plan
    files, _ = out["ao"]
    ao = res.cell.extruder_ao
    rp = replay(files, ao_signal=ao, speed_override=50)
    assert rp.exited and rp.moves == [] and any("100 %" in m for m in rp.messages)
    full = replay(files, ao_signal=ao)
    assert not full.exited and full.messages == []
    assert full.error_handlers["main"] == [f"SetAO {ao}, 0;", "RAISE;"]


def _gcode_retractions(path):
    """(retract, prime) comment lines of the example's slicer after its first extrusion (the
    start code retracts once before it, and primes that back before the first bead)."""
    lines = path.read_text().splitlines()
    first = next(i for i, ln in enumerate(lines) if re.match(r"G1 X\S+ Y\S+ .*E", ln))
    retract = [ln for ln in lines[first:] if "; retract extruder" in ln]
    prime = [ln for ln in lines if "; unretract extruder" in ln]
    return retract, prime


def test_gcode_retract_and_prime_run_at_standstill(plan):
    res, out = plan
    files, _ = out["ao"]
    traj = res.trajectory
    rp = replay(files, ao_signal=res.cell.extruder_ao)
    retract, prime = _gcode_retractions(EXAMPLE)
    assert len(retract) == 62 and len(prime) == 62
    steps = rp.moves
    waits = [i for i, m in enumerate(steps) if m.instr == "WaitTime"]
    back = [i for i in waits if steps[i].ao < 0]
    fwd = [i for i in waits if steps[i].ao > 0]
    assert len(back) == len(retract) and len(fwd) == len(prime) and len(waits) == 124
    # 2 mm at the G-code's F2400 (40 mm/s): 50 ms each, filament exact
    assert np.allclose([steps[i].ao for i in back], -40.0)
    assert np.allclose([steps[i].t_s for i in waits], 0.05)
    assert np.isclose(sum(steps[i].ao * steps[i].t_s for i in back), -2.0 * len(retract))
    assert np.isclose(sum(steps[i].ao * steps[i].t_s for i in fwd), 2.0 * len(prime))
    # at standstill: every wait follows a fine move, and the extruder is set while standing
    assert rp.waits_while_moving == [] and rp.io_while_moving == []
    assert all(steps[i - 1].zone == "fine" for i in waits)
    ext = np.asarray(traj.extrude, bool)
    # a retract right after a run's last bead (no chained hop), a prime right before a bead
    assert all(ext[i - 1] and steps[i - 1].ao > 0 for i in back)
    assert all(ext[i + 1] and steps[i + 1].ao > 0 for i in fwd)
    assert all(steps[i + 1].ao == 0 for i in back) and all(steps[i - 1].ao == 0 for i in fwd)
    # the travel leaves the retracted bead and lowers onto the primed start in straight lines
    # (a joint move would swing the angled nozzle through the part)
    assert all(steps[i + 1].instr == "MoveL" for i in back if i + 1 < len(steps))
    assert all(steps[i - 1].instr == "MoveL" for i in fwd if i > 1)
    # the report says the same, and the plan's clock holds the waits
    a = res.actions
    assert (a.retracts, a.primes, a.skipped) == (62, 62, 0)
    assert np.isclose(a.standstill_s, 124 * 0.05)
    # with signals named in the cell, they carry the actions instead of the analog output
    cell = replace(rapid_cell(res.cell), retract_do="DO_Retract", prime_do="DO_Prime")
    conf = kin.confdata(res.cell.robot, traj.q_rad)
    sig = replay(render_rapid("dome", traj, cell, conf, max_lines=MAX_LINES), ao_signal=cell.ao_signal)
    sw = [m for m in sig.moves if m.instr == "WaitTime"]
    assert sum(m.signals.get("DO_Retract") == 1 for m in sw) == 62
    assert sum(m.signals.get("DO_Prime") == 1 for m in sw) == 62
    assert all(m.ao == 0 for m in sw)
    assert all(m.signals.get("DO_Retract", 0) == 0 and m.signals.get("DO_Prime", 0) == 0
               for m in sig.moves if m.instr != "WaitTime")
    # every mode writes a program the independent reader accepts; "do" without the signals and
    # "none" only wait (the same time), and "do" says so
    from planner.rapid_read import read_program
    io = (cell.ao_signal, cell.do_signal, "DO_Retract", "DO_Prime")
    for mode, c in (("do", cell), ("do", rapid_cell(res.cell)), ("none", rapid_cell(res.cell))):
        n: list[str] = []
        prog = render_rapid("dome", traj, c, conf, max_lines=MAX_LINES, extruder=mode, notes=n)
        rd = read_program(prog, signals=io)
        assert rd.problems == []
        w = rd.moves.instr == "WaitTime"
        assert w.sum() == 124 and np.isclose(np.nansum(rd.moves.t_s), res.timing.cycle_s)
        bare = mode == "do" and not c.retract_do
        assert any("waits without an extruder action" in x for x in n) == bare


def test_retractions_keep_the_robot_standing_and_cost_their_time(plan):
    """The same example with the retractions taken out of the G-code: no waits, more chained hops,
    a shorter cycle; the difference is at least the waits' time."""
    wet, _ = plan
    text = EXAMPLE.read_text()
    dry = "\n".join(ln for ln in text.splitlines() if "retract extruder" not in ln)
    import tempfile
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "dry.gcode"
        p.write_text(dry)
        res = plan_gcode(p, PlanOptions())
    assert res.actions.retracts == res.actions.primes == 0
    from planner.retract import standing_rows
    assert not standing_rows(res.trajectory).any()
    assert wet.timing.chained_travels < res.timing.chained_travels
    assert wet.timing.cycle_s - res.timing.cycle_s >= wet.actions.standstill_s


def test_joint_space_reconfigurations_run_as_checked():
    """The 'clip' orientation (one spin per run) makes travels that reconfigure in joint space.
    What the program drives between two MoveAbsJ targets is the straight joint line: read back
    from the written program, every such line clears what is printed by the lift clearance,
    and its moves last at least the shortest move."""
    from scipy.spatial import cKDTree
    from planner.orient import OrientOptions
    from planner.pipeline import tcp_fk

    res = plan_gcode(EXAMPLE, PlanOptions(orient=OrientOptions(method="clip")))
    assert res.feasible and res.timing.reconfigured_travels > 0
    traj = res.trajectory
    conf = kin.confdata(res.cell.robot, traj.q_rad)
    files = render_rapid("dome", traj, rapid_cell(res.cell), conf, max_lines=20000)
    rp = replay(files, ao_signal=res.cell.extruder_ao)
    assert len(rp.moves) == len(traj)
    absj = np.array([m.instr == "MoveAbsJ" for m in rp.moves])
    absj[0] = False
    t = np.array([m.t_s or 0.0 for m in rp.moves])
    min_s = res.options.reduce.min_move_ms * 1e-3
    # joint-space rows: MoveAbsJ from a MoveAbsJ, away from the straight lift and lower and off
    # the level legs across (Cartesian rows at the travel height, checked as such)
    xyz = np.asarray(traj.xyz_m)
    knot = np.flatnonzero(np.asarray(traj.source_row) >= 0)
    prev_k = knot[np.clip(np.searchsorted(knot, np.arange(len(traj))) - 1, 0, None)]
    next_k = knot[np.clip(np.searchsorted(knot, np.arange(len(traj))), None, knot.size - 1)]
    vertical = ((np.hypot(*(xyz[:, :2] - xyz[prev_k, :2]).T) < 1e-6)
                | (np.hypot(*(xyz[:, :2] - xyz[next_k, :2]).T) < 1e-6))
    dz = np.abs(np.diff(xyz[:, 2], prepend=xyz[0, 2]))
    rows = np.flatnonzero(absj & np.roll(absj, 1) & ~vertical & ~np.roll(vertical, 1)
                          & (dz > 1e-7))
    assert rows.size >= 50
    assert np.mean(t[rows] < min_s - 1e-6) <= 0.01
    q = np.radians(np.array([rp.moves[i].joints_deg for i in np.r_[rows - 1, rows]]))
    q0, q1 = q[:rows.size], q[rows.size:]
    f = np.linspace(0.0, 1.0, 9)[:, None, None]
    line = (q0[None] + f * (q1 - q0)[None]).reshape(-1, 6)
    tip = tcp_fk(res.cell, line)[0].reshape(9, rows.size, 3)
    ext = np.flatnonzero(np.asarray(traj.extrude, bool))
    tree = cKDTree(xyz[ext, :2])
    clr = res.options.lift_mm * 1e-3
    low = np.inf
    for k, i in enumerate(rows):
        done = ext < i
        for p in tip[:, k]:
            near = np.asarray(tree.query_ball_point(p[:2], 0.002), dtype=np.int64)
            near = near[done[near]]
            if near.size:
                low = min(low, p[2] - xyz[ext[near], 2].max())
        assert tip[:, k, 2].min() >= clr - 5e-5
    assert np.isfinite(low) and low >= clr - 5e-5
