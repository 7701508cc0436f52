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
