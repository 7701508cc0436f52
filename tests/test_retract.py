"""The G-code's retract and prime as standstill actions (planner/retract.py), and firmware
retraction (G10 / G11) in the reader."""
from __future__ import annotations

import numpy as np

from planner.gcode import parse_gcode_text
from planner.retract import add_standstill_actions, gcode_actions, stand_rows, standing_rows
from planner.trajectory import Trajectory

GCODE = """G21
G90
M83
G1 X0 Y0 Z0.3 F3000
G1 X10 E1 F1200
G10
G1 X20 Y0 F6000
G11
G1 X30 E1 F1200
G10 P0 S200 ; RepRapFirmware: a tool's temperature, not a retraction
G1 X40 F6000
G1 X50 E1 F1200
G1 E-2 F2400
G1 X60 F6000
G1 X60 Y5
G1 E1.5 F1800
G1 X70 E1 F1200
"""


def _trajectory(tp, timed: bool = False) -> Trajectory:
    """The orient stage's rows of a Toolpath (run start points and extruding rows), with joints
    made up; timed: one second a row, the robot standing at every row."""
    rows = tp.extrusion_points()
    M = rows.size
    fields = dict(
        xyz_m=tp.xyz_mm[rows] * 1e-3, quat_wxyz=np.tile([0.0, 1, 0, 0], (M, 1)),
        normal=np.tile([0, 0, 1.0], (M, 1)), tilt_deg=np.zeros(M),
        q_rad=np.arange(M)[:, None] * 0.01 + np.zeros((M, 6)), extrude=tp.extrude[rows],
        layer=np.zeros(M, np.int32), run=tp.run[rows], feed_m_s=tp.feed_mm_s[rows] * 1e-3,
        e_per_m=np.full(M, 100.0), source_row=rows.astype(np.int64),
        branch=np.zeros(M, np.int8), unreachable=np.zeros(M, np.int8))
    if timed:
        fields.update(t_s=np.arange(M, dtype=float), v_m_s=np.zeros(M),
                      e_rate_mm_s=np.where(tp.extrude[rows], 1.0, 0.0))
    return Trajectory(**fields)


def test_firmware_retraction_is_read_after_the_move_before_it():
    tp = parse_gcode_text(GCODE)
    at = np.flatnonzero(tp.firmware_retract)
    assert tp.firmware_retract[at].tolist() == [1, -1]          # G10 P0 is no retraction
    assert tp.xyz_mm[at, 0].tolist() == [10.0, 20.0]
    assert parse_gcode_text(GCODE.replace("G10\n", "").replace("G11\n", "")
                            ).firmware_retract is None


def test_each_gap_retracts_at_the_run_end_and_primes_at_the_next_start():
    tp = parse_gcode_text(GCODE)
    traj = _trajectory(tp)
    retract, retract_s, prime, prime_s = gcode_actions(traj, tp, default_mm_s=40.0,
                                                       firmware_mm=0.8)
    x = np.round(traj.xyz_m[:, 0] * 1e3, 3)
    r9 = lambda *v: tuple(round(float(c), 9) for c in v)  # noqa: E731
    back = {float(x[i]): r9(retract[i], retract_s[i]) for i in np.flatnonzero(retract)}
    fwd = {(float(x[i]), round(float(traj.xyz_m[i, 1] * 1e3), 3)): r9(prime[i], prime_s[i])
           for i in np.flatnonzero(prime)}
    # G10 after X10: the firmware's 0.8 mm at 40 mm/s; E-2 at F2400 after X50
    assert back == {10.0: (0.8, 0.02), 50.0: (2.0, 2.0 / 40.0)}
    # G11 after the travel to X20; E1.5 at F1800 (30 mm/s) once the travel reached (60, 5)
    assert fwd == {(20.0, 0.0): (0.8, 0.02), (60.0, 5.0): (1.5, 0.05)}
    # the run ends and start points the robot must stand at, as Toolpath rows
    src = traj.source_row
    assert stand_rows(traj, tp).tolist() == sorted(src[(retract > 0) | (prime > 0)].tolist())


def test_actions_are_standing_rows_whose_time_shifts_the_clock():
    tp = parse_gcode_text(GCODE)
    traj = _trajectory(tp, timed=True)
    out, rep, new_index = add_standstill_actions(traj, tp, 40.0, firmware_mm=0.8)
    assert (rep.retracts, rep.primes, rep.skipped) == (2, 2, 0)
    assert np.isclose(rep.retract_mm, 2.8) and np.isclose(rep.prime_mm, 2.3)
    assert np.isclose(rep.standstill_s, 0.02 + 0.05 + 0.02 + 0.05)
    assert len(out) == len(traj) + 4
    stand = standing_rows(out)
    assert stand.sum() == 4
    i = np.flatnonzero(stand)
    # the pose and joints of the row before, standing, not extruding, filament exact
    assert np.array_equal(out.xyz_m[i], out.xyz_m[i - 1])
    assert np.array_equal(out.q_rad[i], out.q_rad[i - 1])
    assert not out.extrude[i].any() and np.all(out.v_m_s[i] == 0)
    dt = out.t_s[i] - out.t_s[i - 1]
    assert np.isclose(np.sum(out.e_rate_mm_s[i] * dt), 2.3 - 2.8)
    # every old row keeps its place in the new order; the clock runs later by the waits before
    assert np.array_equal(out.source_row[new_index], traj.source_row)
    assert np.isclose(out.t_s[-1] - out.t_s[0], traj.t_s[-1] - traj.t_s[0] + rep.standstill_s)
    assert np.all(np.diff(out.t_s) > 0)
    # a robot that does not stand at a run end (a chained hop) gets no action, counted
    moving = Trajectory(**{**traj.__dict__, "v_m_s": np.full(len(traj), 0.01)})
    _, rep2, _ = add_standstill_actions(moving, tp, 40.0, firmware_mm=0.8)
    assert rep2.retracts == rep2.primes == 0 and rep2.skipped == 4


PRIME_MOVES = """G21
G90
M83
G1 X0 Y0 Z0.3 F6000
G1 X0.00001 E1.8 F20000 ; a prime written as a 10 nm move
G1 X10 E0.4 F1200
G1 X10.0001 E0.004 ; a 0.1 um step inside the bead: a bead's filament, no prime
G1 X20 E0.4
G1 E-2 F2400
G1 X20 Y10 F6000
G1 X20.00001 Y10 E1.9 F20000 ; a run of nothing but a prime ...
G1 X20.00002 Y10 F20000 ; ... and the bead's start point next to it
G1 X30 Y10 E0.4 F1200
"""


def test_primes_written_as_nanometre_moves_become_standstill_primes():
    """The S4 sample writes its primes as extruding moves of a few nm from the run's start
    point: they are primes at the start point, not beads."""
    from planner.retract import PRIME_MOVE_MM, prime_moves, primes_as_standstill
    tp = parse_gcode_text(PRIME_MOVES)
    rows = np.flatnonzero(prime_moves(tp))
    assert np.round(tp.e_mm[rows], 6).tolist() == [1.8, 1.9]
    traj = _trajectory(tp)
    out, n = primes_as_standstill(traj, tp)
    assert n == 2
    seg = np.r_[np.inf, np.linalg.norm(np.diff(out.xyz_m, axis=0), axis=1)]
    # no extruding move at a run's start shorter than the threshold; every run keeps one
    # start point, the last row before its bead
    starts = np.flatnonzero(out.extrude[1:] & ~out.extrude[:-1]) + 1
    assert np.all(seg[starts] * 1e3 >= PRIME_MOVE_MM)
    assert not np.any(~out.extrude[:-1] & ~out.extrude[1:])
    assert len(out) == len(traj) - 3          # two start points and a prime-only run
    # the bead's own 0.1 um step stays a bead
    assert np.any(out.extrude & (seg * 1e3 < 1e-3 + 1e-9) & (seg > 0))
    retract, _, prime, prime_s = gcode_actions(out, tp, default_mm_s=40.0)
    x = np.round(out.xyz_m[:, :2] * 1e3, 4)
    fwd = {tuple(x[i]): (round(float(prime[i]), 9), round(float(prime_s[i]), 9))
           for i in np.flatnonzero(prime)}
    # each prime at its run's start point, timed at the default filament speed (F20000 is the
    # machine axes' speed)
    assert fwd == {(0.0, 0.0): (1.8, 1.8 / 40), (20.0, 10.0): (1.9, 1.9 / 40)}
    assert np.round(retract[retract > 0], 9).tolist() == [2.0]


def test_a_plan_primes_at_standstill_where_the_file_primes_with_a_nanometre_move(tmp_path):
    from planner.pipeline import PlanOptions, plan_gcode
    from planner.retract import standing_rows
    f = tmp_path / "nano_primes.gcode"
    f.write_text(PRIME_MOVES.replace("Z0.3", "Z0.3\nG1 X0 Y0 Z0.3 F6000").replace(
        "X0 Y0 Z0.3 F6000\nG1 X0 Y0", "X-5 Y0 Z0.3 F6000\nG1 X0 Y0"))
    res = plan_gcode(f, PlanOptions())
    act = res.actions
    assert act.primes == 2 and round(act.prime_mm, 9) == 3.7 == round(act.gcode_prime_mm, 9)
    tr = res.trajectory
    seg = np.r_[np.inf, np.linalg.norm(np.diff(tr.xyz_m, axis=0), axis=1)]
    # no bead starts with a sub-micrometre move; the primes are waits where the robot stands
    assert not np.any(tr.extrude & (seg < 1e-6) & ~np.r_[False, tr.extrude[:-1]])
    wait = standing_rows(tr) & (np.asarray(tr.e_rate_mm_s) > 0)
    assert np.round(np.diff(tr.t_s)[wait[1:]], 6).tolist() == [0.045, 0.048]
