"""Timing stage: constant TCP speed on extrusion runs, limits respected, jerk-limited travel.

The robot here is a smooth invertible stand-in (a polar arm: J1 turns about a vertical axis at
BASE, J2 is the radius, J3 the height, J4-J6 smooth functions of the position), so the tests do
not depend on kinematics.py and a "tight turn" is easy to build: pass close to J1's axis.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from planner.errors import InputError
from planner.timing import DIP_CAUSES, TimingLimits, TravelSpec, time_trajectory
from planner.trajectory import Trajectory
from polar_robot import BASE, DOWN, fk, ik  # noqa: E402  (tests/ is on sys.path)

VEL = np.radians([175, 175, 175, 250, 250, 360])
LIM = TimingLimits(vel_rad_s=VEL, acc_rad_s2=np.full(6, 10.0), tcp_acc_m_s2=2.0)


TRAVEL = TravelSpec(ik=ik, fk=fk)


def make_traj(runs, feeds, layers=None, e_per_m=33.0):
    """Each run: its start point (travel row) then extruding rows; joints from the polar map."""
    xyz, ext, run, feed, lay = [], [], [], [], []
    for r, (p, f) in enumerate(zip(runs, feeds)):
        n = len(p)
        xyz.append(p)
        e = np.ones(n, bool)
        e[0] = False
        ext.append(e)
        rr = np.full(n, r, np.int32)
        rr[0] = -1
        run.append(rr)
        feed.append(np.full(n, f, float))
        lay.append(np.full(n, r if layers is None else layers[r], np.int32))
    xyz = np.concatenate(xyz)
    M = len(xyz)
    q = ik(xyz)
    q[:, 0] = np.unwrap(q[:, 0])
    q[:, 5] = -q[:, 0] + 0.2 * xyz[:, 0]
    return Trajectory(xyz_m=xyz, quat_wxyz=np.tile(DOWN, (M, 1)), normal=np.tile([0, 0, 1.0], (M, 1)),
                      tilt_deg=np.zeros(M), q_rad=q, extrude=np.concatenate(ext),
                      layer=np.concatenate(lay), run=np.concatenate(run), feed_m_s=np.concatenate(feed),
                      e_per_m=np.full(M, e_per_m), source_row=np.arange(M), branch=np.zeros(M, np.int8),
                      unreachable=np.zeros(M, np.int8))


def between_runs(out):
    """Rows from the first run's start point to the last run's end: without the program's
    approach from above and its depart upward."""
    kept = np.flatnonzero(out.source_row >= 0)
    m = np.zeros(len(out), bool)
    m[kept[0]:kept[-1] + 1] = True
    return m


def raster(x0, y0, w, h, pitch, z=0.0, step=1e-3):
    pts, y, d = [], y0, 1
    while y <= y0 + h + 1e-12:
        xs = np.linspace(x0, x0 + w, int(round(w / step)) + 1)
        pts += [(x, y, z) for x in (xs if d > 0 else xs[::-1])]
        y += pitch
        d = -d
    return np.array(pts)


def circle(cx, cy, r, n, z=0.0):
    a = np.linspace(0, 2 * np.pi, n)
    return np.stack([cx + r * np.cos(a), cy + r * np.sin(a), np.full(n, z)], 1)


def tight_line():
    """A line passing 5 mm from J1's axis: J1 would need 8 rad/s at 40 mm/s (limit 3.05)."""
    y = np.linspace(-0.05, 0.05, 201)
    return np.stack([np.full_like(y, BASE[0] + 0.005), y, np.zeros_like(y)], 1)


@pytest.fixture(scope="module")
def printed():
    runs = [raster(-0.03, -0.03, 0.06, 0.02, 0.0005), circle(0.0, 0.01, 0.015, 300, z=0.0003),
            raster(-0.02, 0.0, 0.04, 0.01, 0.0008, z=0.0006)]
    traj = make_traj(runs, [0.05, 0.03, 0.06])
    out, rep = time_trajectory(traj, LIM, TRAVEL, keep_profile=True)
    return traj, out, rep


def test_tcp_speed_holds_feed_over_98_percent(printed):
    traj, out, rep = printed
    assert rep.within_tol_fraction >= 0.98
    # never faster than commanded; everything not within 2 % is a run-end ramp or a listed dip
    assert rep.max_overspeed <= 1e-9
    assert rep.within_tol_fraction + rep.ramp_fraction + rep.dip_fraction == pytest.approx(1.0, abs=1e-9)
    for d in rep.dips.records():
        assert d["cause"] in DIP_CAUSES and d["min_speed_mm_s"] < 0.98 * d["feed_mm_s"]
    ex = out.extrude
    assert np.all(out.v_m_s[ex] <= out.feed_m_s[ex] * (1 + 1e-9))
    assert rep.extrusion_length_m == pytest.approx(
        np.linalg.norm(np.diff(out.xyz_m, axis=0), axis=1)[ex[1:]].sum(), rel=1e-9)


def test_clock_rows_and_extrusion_rate(printed):
    traj, out, rep = printed
    assert np.all(np.diff(out.t_s) > 0)
    assert out.t_s[0] == 0.0 and rep.cycle_s == pytest.approx(out.t_s[-1])
    assert rep.cycle_s == pytest.approx(rep.extrusion_s + rep.travel_s, rel=1e-9)
    # every input row survives once, in order, with its joints
    kept = out.source_row[out.source_row >= 0]
    assert np.array_equal(kept, np.arange(len(traj)))
    assert np.array_equal(out.q_rad[out.source_row >= 0], traj.q_rad)
    # e rate = e per m x the TCP speed over the arriving segment; where the speed is steady
    # that is the speed at the row
    ex = out.extrude
    mean_v = np.zeros(len(out))
    mean_v[1:] = np.linalg.norm(np.diff(out.xyz_m, axis=0), axis=1) / np.diff(out.t_s)
    assert np.allclose(out.e_rate_mm_s[ex], out.e_per_m[ex] * mean_v[ex])
    steady = ex.copy()
    steady[1:] &= np.abs(out.v_m_s[1:] - out.v_m_s[:-1]) < 1e-9
    assert steady.sum() > 100
    assert np.allclose(out.e_rate_mm_s[steady], out.e_per_m[steady] * out.v_m_s[steady], rtol=1e-6)


def test_joint_velocity_from_finite_differences_within_limits(printed):
    _, out, _ = printed
    dq = np.abs(np.diff(out.q_rad, axis=0)) / np.diff(out.t_s)[:, None]
    assert np.all(dq <= VEL * (1 + 1e-9))


def test_accelerations_hold_on_the_parameterised_path(printed):
    _, _, rep = printed
    p = rep.profile
    g = np.flatnonzero(p.has_interval)
    delta = p.s_m[g + 1] - p.s_m[g]
    assert np.all(np.abs(p.u_m_s2[g]) <= LIM.tcp_acc_m_s2 * (1 + 1e-9))
    x0 = p.v_m_s[g] ** 2
    # inside each interval: q'(s) affine, q'' constant, s-dot^2 affine, s-ddot constant
    worst = 0.0
    for tau in np.linspace(0.0, 1.0, 9):
        qp = p.dq_ds[g] + p.d2q_ds2[g] * (tau * delta)[:, None]
        x = x0 + 2 * p.u_m_s2[g] * tau * delta
        qdd = qp * p.u_m_s2[g][:, None] + p.d2q_ds2[g] * x[:, None]
        worst = max(worst, float((np.abs(qdd) / LIM.acc_rad_s2).max()))
    assert worst <= 1 + 1e-6
    assert worst > 0.01          # the check is not vacuous: accelerations are really there


def test_speed_agrees_with_position_finite_differences(printed):
    _, out, _ = printed
    ex = out.extrude[1:]
    seg = np.linalg.norm(np.diff(out.xyz_m, axis=0), axis=1)[ex]
    v_fd = seg / np.diff(out.t_s)[ex]
    v0, v1 = out.v_m_s[:-1][ex], out.v_m_s[1:][ex]
    steady = np.abs(v1 - v0) <= 0.01 * np.maximum(v0, v1)
    assert steady.mean() > 0.95
    assert np.all(np.abs(v_fd[steady] - 0.5 * (v0 + v1)[steady]) <= 0.01 * v1[steady])
    # where the speed changes along a segment the mean lies between the end speeds' envelope
    assert np.all(v_fd <= np.maximum(v0, v1) * (1 + 1e-9) + 1e-12)


def test_tight_turn_is_slowed_and_listed_with_its_joint():
    traj = make_traj([tight_line()], [0.04])
    out, rep = time_trajectory(traj, LIM)
    assert len(rep.dips) == 1
    d = rep.dips.records()[0]
    assert d["cause"] == "J1 velocity"
    # J1 at its limit at 5 mm from its axis: 3.05 rad/s * 5 mm
    assert d["min_speed_mm_s"] == pytest.approx(VEL[0] * 5.0, rel=0.02)
    assert 45.0 < d["s_mm"] < 55.0
    dq = np.abs(np.diff(out.q_rad, axis=0)) / np.diff(out.t_s)[:, None]
    assert dq[:, 0].max() == pytest.approx(VEL[0], rel=0.01)


def test_sharp_corner_dip_is_a_joint_acceleration():
    # a 90 degree corner between 0.2 mm steps at 60 mm/s: the blend is too tight for J2's
    # acceleration (q'' ~ 2 rad/m / 0.2 mm), so the TCP slows there and says why
    pts = np.concatenate([np.stack([np.linspace(0, 0.03, 151), np.zeros(151), np.zeros(151)], 1),
                          np.stack([np.full(150, 0.03), np.linspace(0.0002, 0.03, 150), np.zeros(150)], 1)])
    out, rep = time_trajectory(make_traj([pts], [0.06]), LIM, keep_profile=True)
    assert len(rep.dips) == 1
    cause = rep.dips.records()[0]["cause"]
    assert cause.endswith("acceleration")
    assert rep.dips.start_row[0] <= 151 <= rep.dips.end_row[0]


def test_default_solver_matches_toppra():
    runs = [tight_line(), raster(-0.02, -0.02, 0.01, 0.004, 0.0005, step=0.5e-3)]
    traj = make_traj(runs, [0.04, 0.05])
    _, ours = time_trajectory(traj, LIM, TRAVEL, keep_profile=True)
    _, ref = time_trajectory(traj, LIM, TRAVEL, keep_profile=True, solver="toppra")
    assert np.allclose(ours.profile.v_m_s, ref.profile.v_m_s, rtol=1e-3, atol=1e-5)
    assert ours.extrusion_s == pytest.approx(ref.extrusion_s, rel=1e-3)


def test_travel_lifts_over_printed_part_and_is_complete():
    # run 0: a 5 mm high ring at the origin; the travel from run 1 to run 2 crosses over it
    ring = circle(0.0, 0.0, 0.004, 80, z=0.005)
    r1 = np.stack([np.full(41, -0.03), np.linspace(-0.02, 0.02, 41), np.full(41, 0.0003)], 1)
    r2 = np.stack([np.full(41, 0.03), np.linspace(-0.02, 0.02, 41), np.full(41, 0.0003)], 1)
    traj = make_traj([ring, r1, r2], [0.03, 0.03, 0.03], layers=[0, 0, 0])
    out, rep = time_trajectory(traj, LIM, TRAVEL)
    # travel 0 (ring -> r1 start) passes within 10 mm of the ring only at its start; travel 1
    # (r1 end (-30, 20) -> r2 start (30, -20)) goes right over it
    assert rep.travel_z_m[1] == pytest.approx(0.005 + TRAVEL.clearance_m)
    assert rep.lift_m[1] == pytest.approx(0.005 + TRAVEL.clearance_m - 0.0003)
    tr = (out.source_row < 0) & between_runs(out)
    assert tr.sum() > 5 and not out.extrude[tr].any() and np.all(out.run[tr] == -1)
    # poses agree with the joints, heights reach the travel height, rows are dense in time
    xyz, _ = fk(out.q_rad[tr])
    assert np.allclose(out.xyz_m[tr], xyz)
    assert out.xyz_m[tr][:, 2].max() == pytest.approx(rep.travel_z_m.max(), abs=1e-9)
    # travel rows follow straight lines: at most travel_step_m apart
    steps = np.linalg.norm(np.diff(out.xyz_m, axis=0), axis=1)[tr[1:] | tr[:-1]]
    assert steps.max() <= TRAVEL.travel_step_m + 1e-9
    # retract while lifting, unretract while lowering
    assert out.e_rate_mm_s[tr].min() < 0 < out.e_rate_mm_s[tr].max()
    assert rep.travel_s > 0 and rep.extrusion_s > 0
    dq = np.abs(np.diff(out.q_rad, axis=0)) / np.diff(out.t_s)[:, None]
    assert np.all(dq <= VEL * (1 + 1e-6))


def test_short_runs_and_zero_length_moves_keep_the_clock_increasing():
    p2 = np.array([[0.0, 0.0, 0.0], [0.0005, 0.0, 0.0]])               # a 2-point run
    dup = np.array([[0.01, 0.0, 0.0], [0.011, 0.0, 0.0], [0.011, 0.0, 0.0], [0.012, 0.0, 0.0]])
    traj = make_traj([p2, dup, p2 + [0.02, 0, 0]], [0.03, 0.03, 0.03])
    out, rep = time_trajectory(traj, LIM, TRAVEL)
    assert np.all(np.diff(out.t_s) > 0) and np.all(np.isfinite(out.v_m_s))
    assert rep.within_tol_fraction + rep.ramp_fraction + rep.dip_fraction == pytest.approx(1.0)


def test_rejects_runs_without_start_point():
    traj = make_traj([circle(0, 0, 0.01, 20)], [0.03])
    bad = Trajectory(**{**traj.__dict__, "extrude": np.ones(len(traj), bool),
                        "run": np.zeros(len(traj), np.int32)})
    with pytest.raises(InputError):
        time_trajectory(bad, LIM)


# ---- one-segment runs and chaining across short travels ----------------------------------------

def serpentine(n_lines, length, pitch, z=0.0, x0=-0.01, y0=-0.01):
    """Rectilinear infill as Slic3r writes it: one G1 line per run, a short travel between."""
    runs = []
    for i in range(n_lines):
        xa, xb = (x0, x0 + length) if i % 2 == 0 else (x0 + length, x0)
        runs.append(np.array([[xa, y0 + i * pitch, z], [xb, y0 + i * pitch, z]]))
    return runs


@pytest.mark.parametrize("length", [0.005, 0.0003])
def test_one_segment_run_has_a_finite_sensible_duration(length):
    # one G1 line between two rest states: the grid gives it room to ramp up and down
    feed, a = 0.04, LIM.tcp_acc_m_s2
    run = np.array([[0.0, 0.0, 0.0], [length, 0.0, 0.0]])
    out, rep = time_trajectory(make_traj([run], [feed]), LIM)
    if length >= feed ** 2 / a:             # trapezoid: cruise at the feed
        ideal = length / feed + feed / a
    else:                                   # triangle: never reaches it
        ideal = 2.0 * np.sqrt(length / a)
    assert np.all(np.isfinite(out.t_s)) and np.all(np.diff(out.t_s) > 0)
    assert ideal * (1 - 1e-6) <= rep.extrusion_s <= 1.5 * ideal
    assert out.v_m_s.max() <= feed * (1 + 1e-9)


def test_short_travels_are_chained_and_hold_the_feed():
    runs = serpentine(20, 0.02, 0.001)               # 20 lines of 20 mm, 1 mm travels between
    traj = make_traj(runs, [0.04] * 20, layers=[0] * 20)
    out, rep = time_trajectory(traj, LIM, TRAVEL, keep_profile=True)
    assert rep.chained_travels == 19 and rep.chained.all()
    # no travel rows were inserted: the travels are flown as segments of one motion
    mid = between_runs(out)
    assert np.all(out.source_row[mid] >= 0) and mid.sum() == len(traj)
    assert np.all(rep.lift_m == 0.0)
    # the robot does not stop between the lines, and ramps happen only at the two real stops
    starts = np.flatnonzero(~out.extrude & mid)[1:]
    assert np.all(out.v_m_s[starts] > 0.5 * 0.04)
    assert rep.within_tol_fraction >= 0.98
    assert rep.ramp_fraction < 0.01
    assert rep.within_tol_fraction + rep.ramp_fraction + rep.dip_fraction == pytest.approx(1.0, abs=1e-9)
    # the extruder stops on the chained travels
    assert np.all(out.e_rate_mm_s[starts] == 0.0)
    assert rep.chained_s > 0 and rep.cycle_s == pytest.approx(rep.extrusion_s + rep.travel_s, rel=1e-9)
    # limits and consistency: clock, joint speed, joint acceleration on the parameterised path
    assert np.all(np.diff(out.t_s) > 0)
    dq = np.abs(np.diff(out.q_rad, axis=0)) / np.diff(out.t_s)[:, None]
    assert np.all(dq <= VEL * (1 + 1e-9))
    p = rep.profile
    g = np.flatnonzero(p.has_interval)
    delta = p.s_m[g + 1] - p.s_m[g]
    for tau in np.linspace(0.0, 1.0, 5):
        qp = p.dq_ds[g] + p.d2q_ds2[g] * (tau * delta)[:, None]
        x = p.v_m_s[g] ** 2 + 2 * p.u_m_s2[g] * tau * delta
        qdd = qp * p.u_m_s2[g][:, None] + p.d2q_ds2[g] * x[:, None]
        assert np.all(np.abs(qdd) <= LIM.acc_rad_s2 * (1 + 1e-6))
    seg = np.linalg.norm(np.diff(out.xyz_m, axis=0), axis=1)
    v_fd = seg / np.diff(out.t_s)
    assert np.all(v_fd <= np.maximum(out.v_m_s[:-1], out.v_m_s[1:]) * (1 + 1e-9) + 1e-12)
    # unchained, every line starts and ends at rest and the ramps break the bar
    _, sep = time_trajectory(traj, LIM, TravelSpec(ik=ik, fk=fk, chain_travel_m=0.0))
    assert sep.chained_travels == 0 and sep.within_tol_fraction < rep.within_tol_fraction
    assert rep.cycle_s < sep.cycle_s
    # the toppra reference agrees on the chained motion
    _, ref = time_trajectory(traj, LIM, TRAVEL, keep_profile=True, solver="toppra")
    assert np.allclose(rep.profile.v_m_s, ref.profile.v_m_s, rtol=1e-3, atol=1e-5)


def test_short_travels_on_a_sloped_layer_are_chained_too():
    """A layer on a 10 deg slope (a curved-bed print, a non-planar top), rising along the lines:
    the bead just printed beside a 1 mm hop between lines lies on the layer's surface, up to
    tan(10 deg) x 0.5 mm = 0.09 mm higher in world z than the hop but not above the surface; it must
    not count as standing in the way. A real bump on the same slope still stops the chaining."""
    from dataclasses import replace
    slope = np.tan(np.radians(10.0))
    # lines sampled every 0.25 mm, as a slicer writes a curved layer
    runs = [np.stack([np.linspace(r[0, 0], r[1, 0], 81), np.full(81, r[0, 1]), np.zeros(81)], 1)
            for r in serpentine(20, 0.02, 0.001)]
    for r in runs:
        r[:, 2] = slope * (r[:, 0] + 0.01)             # the layer rises along the lines (x)
    normal = np.array([-slope, 0.0, 1.0]) / np.hypot(slope, 1.0)
    traj = make_traj(runs, [0.04] * 20, layers=[0] * 20)
    traj = replace(traj, normal=np.tile(normal, (len(traj), 1)))
    _, rep = time_trajectory(traj, LIM, TRAVEL)
    assert rep.chained_travels == 19 and np.all(rep.lift_m == 0.0)
    # a 0.3 mm bump on the sloped surface 0.25 mm before line 4 ends, beside the hop that
    # follows: that hop lifts
    bumped = [r.copy() for r in runs]
    bumped[4][-2, 2] += 0.0003
    traj_b = make_traj(bumped, [0.04] * 20, layers=[0] * 20)
    traj_b = replace(traj_b, normal=np.tile(normal, (len(traj_b), 1)))
    _, rep_b = time_trajectory(traj_b, LIM, TRAVEL)
    assert rep_b.chained_travels == 18 and not rep_b.chained[4]


def test_long_travels_layer_changes_and_obstacles_still_lift():
    # run 0: a bead standing 0.4 mm high at y = 0.6 mm; run 1 below it at y = 0; the 1.2 mm
    # travel from run 1's end to run 2 (y = 1.2 mm) passes over run 0's start point, lower than it
    high = np.array([[0.0, 0.0006, 0.0004], [0.01, 0.0006, 0.0004]])
    low = np.array([[0.01, 0.0, 0.0], [0.0, 0.0, 0.0]])
    nxt = np.array([[0.0, 0.0012, 0.0], [0.01, 0.0012, 0.0]])
    far = np.array([[0.04, 0.0012, 0.0], [0.05, 0.0012, 0.0]])       # 30 mm away
    up = np.array([[0.05, 0.0022, 0.0003], [0.04, 0.0022, 0.0003]])  # next layer, 1 mm away
    traj = make_traj([high, low, nxt, far, up], [0.03] * 5, layers=[0, 0, 0, 0, 1])
    out, rep = time_trajectory(traj, LIM, TRAVEL)
    assert rep.chained.tolist() == [True, False, False, False]
    assert rep.lift_m[1] > 0.0004 and rep.lift_m[2] > 0 and rep.lift_m[3] > 0
    # the unchained travels are Cartesian motions between rest states
    tr = out.source_row < 0
    assert tr.sum() > 3 and np.all(out.run[tr] == -1)
    assert np.all(np.diff(out.t_s) > 0)


def test_blocks_of_motions_give_the_same_plan(monkeypatch):
    # the solver, statistics and dips run block by block; a small block must change nothing
    import planner.timing as timing
    corner = np.concatenate([np.stack([np.linspace(0, 0.03, 151), np.zeros(151), np.zeros(151)], 1),
                             np.stack([np.full(150, 0.03), np.linspace(0.0002, 0.03, 150), np.zeros(150)], 1)])
    runs = [tight_line(), corner + [0, 0, 0.0003]] + serpentine(6, 0.01, 0.001, z=0.0006)
    traj = make_traj(runs, [0.04, 0.06] + [0.04] * 6, layers=[0, 1] + [2] * 6)
    out, rep = time_trajectory(traj, LIM, TRAVEL, keep_profile=True)
    monkeypatch.setattr(timing, "_BLOCK_KNOTS", 50)
    out2, rep2 = time_trajectory(traj, LIM, TRAVEL, keep_profile=True)
    assert rep.chained_travels == 5 and len(rep.dips) >= 2
    assert np.allclose(out2.t_s, out.t_s, rtol=0, atol=1e-9) and np.array_equal(out2.v_m_s, out.v_m_s)
    for name in ("within_tol_fraction", "ramp_fraction", "dip_fraction", "max_speed_error", "cycle_s"):
        assert getattr(rep2, name) == pytest.approx(getattr(rep, name), rel=1e-12, abs=1e-12)
    assert rep2.dips.records() == rep.dips.records()
    assert np.array_equal(rep2.profile.v_m_s, rep.profile.v_m_s)


# ---- travel safety: the TCP path between the lifted points, not only its ends ------------------
# A stand-in whose tool leans about y by joint 4 with the TCP 100 mm out along the tool axis (like
# an angled nozzle on a turning wrist): the joint-space line between two tool leans swings the
# TCP down by L (1 - cos(half the lean change)) between its ends.

TOOL_L = 0.1


def _lean_quat(beta):
    return np.stack([np.zeros_like(beta), np.cos(beta / 2), np.zeros_like(beta), -np.sin(beta / 2)], 1)


def _tool_z(beta):
    return np.stack([-np.sin(beta), np.zeros_like(beta), -np.cos(beta)], 1)


def ik_lean(xyz, quat, q_near=None):
    xyz, quat = np.atleast_2d(xyz), np.atleast_2d(quat)
    beta = 2.0 * np.arctan2(-quat[:, 3], quat[:, 1])
    q = ik(xyz - TOOL_L * _tool_z(beta), None, q_near)
    q[:, 3] = beta
    return q


def fk_lean(q):
    q = np.atleast_2d(q)
    flange, _ = fk(q)
    return flange + TOOL_L * _tool_z(q[:, 3]), _lean_quat(q[:, 3])


def make_lean_traj(runs, leans_deg, feed=0.03):
    traj = make_traj(runs, [feed] * len(runs), layers=[0] * len(runs))
    beta = np.concatenate([np.full(len(p), np.radians(b)) for p, b in zip(runs, leans_deg)])
    quat = _lean_quat(beta)
    q = ik_lean(traj.xyz_m, quat)
    q[:, 0] = np.unwrap(q[:, 0])
    return Trajectory(**{**traj.__dict__, "quat_wxyz": quat, "q_rad": q})


def _printed_height_under(out, i, radius):
    """Highest point printed before row i within radius (xy) of row i's TCP, -inf if none."""
    done = np.flatnonzero(out.extrude[:i])
    if not done.size:
        return -np.inf
    d = np.hypot(*(out.xyz_m[done, :2] - out.xyz_m[i, :2]).T)
    near = done[d <= radius]
    return out.xyz_m[near, 2].max() if near.size else -np.inf


def test_travel_over_a_tower_stays_above_it_along_the_whole_path():
    # a 20 x 20 mm block printed 10 mm high, then a run on either side with opposite tool leans:
    # the travel between them crosses the block
    tower = raster(-0.01, -0.01, 0.02, 0.02, 0.001, z=0.010)
    left = np.stack([np.full(21, -0.03), np.linspace(-0.01, 0.01, 21), np.full(21, 0.0003)], 1)
    right = np.stack([np.full(21, 0.03), np.linspace(0.01, -0.01, 21), np.full(21, 0.0003)], 1)
    traj = make_lean_traj([tower, left, right], [0.0, 30.0, -30.0])
    spec = TravelSpec(ik=ik_lean, fk=fk_lean)
    out, rep = time_trajectory(traj, LIM, spec)
    assert rep.travel_z_m[1] == pytest.approx(0.010 + spec.clearance_m)
    xyz, _ = fk_lean(out.q_rad)
    assert np.allclose(out.xyz_m, xyz, atol=1e-9)
    # every travel row, and the joint-space line between consecutive rows (what the controller
    # interpolates), stays above the printed block by most of the clearance
    low = np.inf
    under = out.xyz_m[out.extrude & (out.run == 0)]
    crossing = np.flatnonzero(out.source_row < 0)
    crossing = crossing[crossing > np.flatnonzero(out.run == 1).max()]   # left run -> right run
    assert crossing.size >= 10
    for i in crossing:
        for f in np.linspace(0.0, 1.0, 9):
            qf = (1 - f) * out.q_rad[i - 1] + f * out.q_rad[i]
            p, _ = fk_lean(qf)
            near = np.hypot(*(under[:, :2] - p[0, :2]).T) <= 0.002
            if near.any():
                low = min(low, p[0, 2] - under[near, 2].max())
    assert low >= 0.5 * spec.clearance_m
    # the TCP crosses the block level at the travel height and straight in xy (the corner
    # blends of the timed path keep it within tens of microns of the straight line)
    tr = crossing[np.abs(out.xyz_m[crossing, 0]) < 0.02]
    assert tr.size >= 10
    assert np.abs(out.xyz_m[tr, 2] - rep.travel_z_m[1]).max() <= 5e-5
    y_line = np.interp(out.xyz_m[tr, 0], [-0.03, 0.03], [0.01, 0.01])
    assert np.abs(out.xyz_m[tr, 1] - y_line).max() <= 5e-5
    assert np.all(np.diff(out.t_s) > 0)
    dq = np.abs(np.diff(out.q_rad, axis=0)) / np.diff(out.t_s)[:, None]
    assert np.all(dq <= VEL * (1 + 1e-6))


@pytest.mark.parametrize("runs", [
    [np.array([[0.0, 0.0, 0.0], [0.02, 0.0, 0.0]])],                       # the file's only segment
    [np.array([[0.0, 0.0, 0.0], [0.0005, 0.0, 0.0]]), circle(0.03, 0.0, 0.005, 40)],
])
def test_filament_of_every_run_is_the_gcode_amount(runs):
    # e rate x segment time summed over a run is the G-code's filament (e_per_m x length), also
    # on a run of one segment from rest to rest, where the speed at both its rows is 0
    traj = make_traj(runs, [0.03] * len(runs), layers=[0] * len(runs))
    out, _ = time_trajectory(traj, LIM, TRAVEL)
    seg = np.linalg.norm(np.diff(out.xyz_m, axis=0), axis=1)
    ext = out.extrude[1:]
    deposited = (out.e_rate_mm_s[1:] * np.diff(out.t_s))[ext]
    wanted = (out.e_per_m[1:] * seg)[ext]
    assert wanted.sum() > 0
    assert np.allclose(deposited, wanted, rtol=1e-9, atol=1e-12)


# ---- jerk-limited travel: one ruckig profile of the arc length per leg ------------------------

def _fd_joint_acc(out):
    """Finite-difference joint acceleration at every row with both neighbours (CSV-like rows)."""
    dt = np.diff(out.t_s)
    vel = np.diff(out.q_rad, axis=0) / dt[:, None]
    acc = np.zeros_like(out.q_rad)
    acc[1:-1] = np.diff(vel, axis=0) / (0.5 * (dt[1:] + dt[:-1]))[:, None]
    return acc


def _profile_at(tp, leg, t):
    """s, v, a, j of leg `leg` at time t from its start (the seven constant-jerk phases)."""
    edges = np.concatenate(([0.0], np.cumsum(tp.phase_t_s[leg])))
    k = np.clip(np.searchsorted(edges, t, side="right") - 1, 0, 6)
    tau = t - edges[k]
    j, a0, v0, p0 = tp.phase_j[leg, k], tp.a[leg, k], tp.v[leg, k], tp.p[leg, k]
    return (p0 + v0 * tau + a0 * tau ** 2 / 2 + j * tau ** 3 / 6, v0 + a0 * tau + j * tau ** 2 / 2,
            a0 + j * tau, j)


def _tower_plan(jerk=None):
    tower = raster(-0.01, -0.01, 0.02, 0.02, 0.001, z=0.010)
    left = np.stack([np.full(21, -0.03), np.linspace(-0.01, 0.01, 21), np.full(21, 0.0003)], 1)
    right = np.stack([np.full(21, 0.03), np.linspace(0.01, -0.01, 21), np.full(21, 0.0003)], 1)
    traj = make_lean_traj([tower, left, right], [0.0, 30.0, -30.0])
    spec = TravelSpec(ik=ik_lean, fk=fk_lean, travel_jerk_m_s3=jerk)
    return spec, *time_trajectory(traj, LIM, spec, keep_profile=True)


@pytest.mark.parametrize("jerk", [None, 7.5])
def test_travel_legs_are_jerk_limited_profiles_the_rows_lie_on(jerk):
    spec, out, rep = _tower_plan(jerk)
    tp = rep.travel_profile
    j_max = 10.0 * LIM.tcp_acc_m_s2 if jerk is None else jerk
    assert tp is not None and tp.travel.size == 3 * 2 and np.array_equal(tp.piece, [0, 1, 2, 0, 1, 2])
    assert np.allclose(tp.j_max_m_s3, j_max)
    # the TCP jerk along every leg (s-dddot: each leg is a straight line) is within the limit and
    # really is the limit somewhere; acceleration and speed within theirs; rest to rest
    assert np.abs(tp.phase_j).max() <= j_max * (1 + 1e-9)
    assert np.abs(tp.phase_j).max() == pytest.approx(j_max)
    assert np.all(np.abs(tp.a) <= tp.a_max_m_s2[:, None] * (1 + 1e-9))
    assert np.all(tp.a_max_m_s2 <= LIM.tcp_acc_m_s2)
    assert np.all(tp.v <= tp.v_max_m_s[:, None] * (1 + 1e-9)) and np.all(tp.v >= -1e-12)
    assert np.all(tp.v_max_m_s <= spec.travel_speed_m_s)
    assert np.allclose(tp.v[:, [0, 7]], 0) and np.allclose(tp.a[:, [0, 7]], 0)
    assert np.allclose(tp.p[:, 7], tp.length_m, rtol=1e-12, atol=1e-15)
    # the phases chain up: acceleration and speed continuous (jerk-limited, not a jump)
    t, jj = tp.phase_t_s, tp.phase_j
    assert np.allclose(tp.a[:, 1:], tp.a[:, :-1] + jj * t, atol=1e-9)
    assert np.allclose(tp.v[:, 1:], tp.v[:, :-1] + tp.a[:, :-1] * t + jj * t ** 2 / 2, atol=1e-9)
    # legs follow each other without a gap; retract and unretract get at least their time
    ends = tp.t0_s + tp.duration_s
    same = tp.travel[1:] == tp.travel[:-1]
    assert np.allclose(tp.t0_s[1:][same], ends[:-1][same], atol=1e-12)
    assert np.all(tp.duration_s[tp.piece != 1] >= spec.retract_mm / spec.retract_mm_s * (1 - 1e-9))
    # every travel row is where its leg's profile is at the row's time: its distance from the
    # leg's start point along the straight leg is s(t), and its speed is s-dot(t)
    tr = np.flatnonzero((out.source_row < 0) & between_runs(out))
    checked = 0
    for leg in range(tp.travel.size):
        t0, t1 = tp.t0_s[leg], ends[leg]
        i0 = int(np.argmin(np.abs(out.t_s - t0)))
        assert out.t_s[i0] == pytest.approx(t0, abs=1e-9)
        rows = tr[(out.t_s[tr] > t0 + 1e-12) & (out.t_s[tr] <= t1 + 1e-12)]
        s, v, _, _ = _profile_at(tp, leg, out.t_s[rows] - t0)
        dist = np.linalg.norm(out.xyz_m[rows] - out.xyz_m[i0], axis=1)
        assert np.allclose(dist, np.minimum(s, tp.length_m[leg]), atol=1e-7)
        assert np.allclose(out.v_m_s[rows], v, atol=1e-9)
        checked += rows.size
    assert checked == tr.size


def test_travel_rows_keep_joint_acceleration_by_finite_differences():
    # the tower travel (tool leans turning, a 10 mm lift) and a travel passing 20 mm from J1's
    # axis, where J1's speed and curvature bound the leg: the rows' own second differences stay
    # within the joint acceleration limits, and the bound is not slack there
    _, out, _ = _tower_plan()
    tr = np.flatnonzero(out.source_row < 0)
    assert np.all(np.abs(_fd_joint_acc(out)[tr]) <= LIM.acc_rad_s2 * (1 + 1e-6))
    a0 = np.array([[BASE[0] + 0.02, -0.06, 0.0], [BASE[0] + 0.02, -0.05, 0.0]])
    a1 = np.array([[BASE[0] + 0.02, 0.05, 0.0], [BASE[0] + 0.02, 0.06, 0.0]])
    out2, rep2 = time_trajectory(make_traj([a0, a1], [0.2, 0.2], layers=[0, 0]), LIM, TRAVEL,
                                 keep_profile=True)
    tr2 = np.flatnonzero(out2.source_row < 0)
    ratio = np.abs(_fd_joint_acc(out2)[tr2]) / LIM.acc_rad_s2
    assert ratio.max() <= 1 + 1e-6
    assert ratio.max() > 0.3
    dq = np.abs(np.diff(out2.q_rad, axis=0)) / np.diff(out2.t_s)[:, None]
    assert np.all(dq <= VEL * (1 + 1e-9)) and dq[tr2[1:] - 1, 0].max() > 0.5 * VEL[0]
    across = rep2.travel_profile.piece == 1
    assert np.all(rep2.travel_profile.a_max_m_s2[across] < LIM.tcp_acc_m_s2)   # the joints bound it


def test_retract_and_unretract_span_the_lift_and_the_lower(printed):
    _, out, rep = printed
    tp = rep.travel_profile
    dt = np.zeros(len(out))
    dt[1:] = np.diff(out.t_s)
    filament = out.e_rate_mm_s * dt
    for leg in range(tp.travel.size):
        t0, t1 = tp.t0_s[leg], tp.t0_s[leg] + tp.duration_s[leg]
        rows = (out.t_s > t0 + 1e-12) & (out.t_s <= t1 + 1e-12)
        want = {0: -TRAVEL.retract_mm, 1: 0.0, 2: TRAVEL.retract_mm}[int(tp.piece[leg])]
        assert filament[rows].sum() == pytest.approx(want, abs=1e-9)


# ---- travels without a continuous Cartesian joint path: joint-space reconfiguration ------------

def ik_wrist(xyz, quat, q_near=None):
    """ik_lean with a second wrist branch (J5 mirrored, J6 half a turn on, same TCP pose):
    the solution nearer q_near."""
    q = ik_lean(xyz, quat, q_near)
    alt = q.copy()
    alt[:, 4] = -alt[:, 4]
    alt[:, 5] += np.pi
    if q_near is None:
        return q
    far = np.abs(q - q_near).max(axis=1) > np.abs(alt - q_near).max(axis=1)
    return np.where(far[:, None], alt, q)


def _branch_change_plan(min_move_s=0.0, step_m=TravelSpec.travel_step_m):
    # the tower, then a run on either side with opposite leans, the second on the other wrist
    # branch: the travel between them crosses the tower and must reconfigure the wrist
    tower = raster(-0.01, -0.01, 0.02, 0.02, 0.001, z=0.010)
    left = np.stack([np.full(21, -0.03), np.linspace(-0.01, 0.01, 21), np.full(21, 0.0003)], 1)
    right = np.stack([np.full(21, 0.03), np.linspace(0.01, -0.01, 21), np.full(21, 0.0003)], 1)
    traj = make_lean_traj([tower, left, right], [0.0, 30.0, -30.0])
    r2 = np.zeros(len(traj), bool)
    r2[-len(right):] = True
    q = traj.q_rad.copy()
    q[r2, 4] = -q[r2, 4]
    q[r2, 5] += np.pi
    branch = np.where(r2, 1, 0).astype(np.int8)
    traj = Trajectory(**{**traj.__dict__, "q_rad": q, "branch": branch})
    spec = TravelSpec(ik=ik_wrist, fk=fk_lean, min_move_s=min_move_s, travel_step_m=step_m)
    out, rep = time_trajectory(traj, LIM, spec, keep_profile=True)
    return traj, spec, out, rep


def test_reconfiguration_routes_are_searched_once_per_plan():
    """A plan times its rows up to three times with other feeds (planner/pipeline.py); the
    reconfiguration routes, searched in seconds on a hard cell, come from the plan's memo when
    the travels are the same, and the plan is the one it would be without the memo."""
    from dataclasses import replace
    traj, spec, _, _ = _branch_change_plan()
    memo: dict = {}
    with_memo = replace(spec, memo=memo)
    time_trajectory(traj, LIM, with_memo)
    assert len(memo) == 1
    slower = replace(traj, feed_m_s=np.asarray(traj.feed_m_s) * 0.5)
    out, rep = time_trajectory(slower, LIM, with_memo)
    assert len(memo) == 1                                  # the same travels: the memo's route
    ref, ref_rep = time_trajectory(slower, LIM, spec)
    assert rep.reconfigured_travels == ref_rep.reconfigured_travels == 1
    assert np.array_equal(out.t_s, ref.t_s) and np.array_equal(out.q_rad, ref.q_rad)
    assert rep.cycle_s > time_trajectory(traj, LIM, spec)[1].cycle_s
    # another clearance is another route
    time_trajectory(traj, LIM, replace(with_memo, clearance_m=2.0 * spec.clearance_m))
    assert len(memo) == 2


def test_branch_change_travels_by_a_checked_joint_space_move():
    traj, spec, out, rep = _branch_change_plan()
    assert rep.reconfigured_travels == 1 and np.array_equal(rep.reconfigured, [False, True])
    assert rep.summary()["reconfigured_travels"] == 1
    # the joint move swings the 30 deg lean through upright: the TCP of the 100 mm tool dips
    # 13.4 mm below the lifted ends, so the safe height is raised above the plain clearance
    z_safe = rep.travel_z_m[1]
    assert z_safe > 0.010 + spec.clearance_m + 0.01
    assert z_safe <= 0.010 + 0.1 + 1e-9
    assert rep.lift_m[1] == pytest.approx(z_safe - 0.0003)
    i0 = np.flatnonzero(out.run == 1).max()
    i1 = np.flatnonzero(out.run == 2).min() - 1          # the right run's start point
    rows = np.arange(i0 + 1, i1)
    assert rows.size >= 20
    assert np.all(~out.extrude[rows]) and np.all(out.run[rows] == -1)
    assert np.all(out.source_row[rows] == -1)
    xyz, quat = fk_lean(out.q_rad[rows])
    assert np.allclose(out.xyz_m[rows], xyz, atol=1e-12) and np.allclose(out.quat_wxyz[rows], quat)
    # the wrist goes over to the other branch during the travel, not at a jump
    assert out.q_rad[i0, 4] > 1.0 and out.q_rad[i1, 4] < -1.0
    assert np.abs(np.diff(out.q_rad[i0:i1 + 1], axis=0)).max() < np.radians(10)
    # at rest at the lifted ends (the lift's end and the lower's start)
    lifted = rows[np.abs(out.xyz_m[rows, 2] - z_safe) < 1e-9]
    assert lifted.size >= 2 and np.all(out.v_m_s[lifted] == 0.0)
    # every travel row, and the joint-space line between rows, stays above the tower by the
    # clearance (rows) / most of it (between rows) and above the bed
    # (rows off the straight lift and lower: those rise from the run's own end point)
    vertical = ((np.hypot(*(out.xyz_m[rows, :2] - out.xyz_m[i0, :2]).T) < 1e-9)
                | (np.hypot(*(out.xyz_m[rows, :2] - out.xyz_m[i1, :2]).T) < 1e-9))
    assert (~vertical).sum() >= 10
    low_rows, low_between = np.inf, np.inf
    for i, vert in zip(rows, vertical):
        h = _printed_height_under(out, i, 0.002)
        if np.isfinite(h) and not vert:
            low_rows = min(low_rows, out.xyz_m[i, 2] - h)
        for f in np.linspace(0.0, 1.0, 9) if not vert else ():
            p, _ = fk_lean((1 - f) * out.q_rad[i - 1] + f * out.q_rad[i])
            done = out.xyz_m[:i0 + 1][out.extrude[:i0 + 1]]
            near = np.hypot(*(done[:, :2] - p[0, :2]).T) <= 0.002
            if near.any():
                low_between = min(low_between, p[0, 2] - done[near, 2].max())
    assert low_rows >= spec.clearance_m * (1 - 1e-6)
    assert low_between >= 0.5 * spec.clearance_m
    assert out.xyz_m[rows, 2].min() >= 0.0003 - 1e-12
    # rows of the joint move are at most a travel step apart (TCP) and the clock increases
    assert np.linalg.norm(np.diff(out.xyz_m[i0:i1 + 1], axis=0), axis=1).max() <= spec.travel_step_m * (1 + 1e-9)
    assert np.all(np.diff(out.t_s) > 0)
    # joint velocity and acceleration by finite differences of the rows hold on the whole travel
    sl = slice(i0, i1 + 1)
    dq = np.abs(np.diff(out.q_rad[sl], axis=0)) / np.diff(out.t_s[sl])[:, None]
    assert np.all(dq <= VEL * (1 + 1e-6))
    acc = np.abs(_fd_joint_acc(out))[i0 + 1:i1]
    assert np.all(acc <= LIM.acc_rad_s2 * (1 + 1e-6))
    # the joint move is one leg of the travel profile (piece 3) between the lift and the lower
    tp = rep.travel_profile
    assert np.array_equal(tp.piece[tp.travel == 1], [0, 3, 2])
    # the same travel without the branch change goes straight across at the plain clearance
    same = Trajectory(**{**traj.__dict__, "branch": np.zeros(len(traj), np.int8)})
    q = same.q_rad.copy()
    q[traj.branch == 1] = ik_lean(traj.xyz_m[traj.branch == 1], traj.quat_wxyz[traj.branch == 1])
    q[:, 0] = np.unwrap(q[:, 0])
    _, rep0 = time_trajectory(Trajectory(**{**same.__dict__, "q_rad": q}), LIM,
                              TravelSpec(ik=ik_lean, fk=fk_lean))
    assert rep0.reconfigured_travels == 0
    assert rep0.travel_z_m[1] == pytest.approx(0.010 + spec.clearance_m)


def test_joint_move_rows_are_a_shortest_move_apart_and_their_joint_lines_clear_the_tower():
    # with a shortest move the controller is given, the joint-space move's rows are spaced by
    # time, not by 5 mm of TCP path; what MoveAbsJ drives between two rows is the straight joint
    # line, so that line (not only the smooth profile) must clear what is printed
    # (TCP rows 0.5 mm apart: as dense in time as a fast robot's 5 mm)
    _, spec0, out0, rep0 = _branch_change_plan(step_m=0.5e-3)
    traj, spec, out, rep = _branch_change_plan(min_move_s=0.02, step_m=0.5e-3)
    assert rep.reconfigured_travels == 1
    tp = rep.travel_profile
    leg = np.flatnonzero((tp.travel == 1) & (tp.piece == 3))[0]
    t0, t1 = tp.t0_s[leg], tp.t0_s[leg] + tp.duration_s[leg]
    i0 = np.flatnonzero(out.run == 1).max()
    joint = np.flatnonzero((out.t_s > t0 + 1e-9) & (out.t_s <= t1 + 1e-9) & (out.run == -1))
    assert joint.size >= 10
    dt = np.diff(out.t_s[np.r_[joint[0] - 1, joint]])
    assert dt.min() >= 0.02
    assert dt.max() < 0.04
    # the dense rows of the same plan without a shortest move came every few ms
    rows0 = np.flatnonzero(out0.run == -1)
    assert np.median(np.diff(out0.t_s)[rows0[1:] - 1]) < 0.02
    done = out.xyz_m[:i0 + 1][out.extrude[:i0 + 1]]
    low = np.inf
    for i in joint:
        for f in np.linspace(0.0, 1.0, 9):
            p, _ = fk_lean((1 - f) * out.q_rad[i - 1] + f * out.q_rad[i])
            near = np.hypot(*(done[:, :2] - p[0, :2]).T) <= 0.002
            if near.any():
                low = min(low, p[0, 2] - done[near, 2].max())
            assert p[0, 2] >= spec.clearance_m * (1 - 1e-6)
    assert np.isfinite(low) and low >= spec.clearance_m * (1 - 1e-6)
    # joint velocity and acceleration by finite differences of the sparse rows hold
    sl = slice(joint[0] - 1, joint[-1] + 1)
    dq = np.abs(np.diff(out.q_rad[sl], axis=0)) / np.diff(out.t_s[sl])[:, None]
    assert np.all(dq <= VEL * (1 + 1e-6))
    acc = np.abs(_fd_joint_acc(out))[joint[:-1]]
    assert np.all(acc <= LIM.acc_rad_s2 * (1 + 1e-6))


def test_branch_change_under_a_low_cap_searches_an_upright_route(monkeypatch):
    # no straight lift under 12 mm above the part clears the 13.4 mm dip of the swinging lean:
    # the search turns the tool upright on the lift and the lower, and the wrist turns at 12 mm
    import planner.timing as timing
    monkeypatch.setattr(timing, "_SAFE_CAPS_M", (0.012, 0.012))
    traj, spec, out, rep = _branch_change_plan()
    assert rep.reconfigured_travels == 1
    z_safe = rep.travel_z_m[1]
    assert z_safe <= 0.010 + 0.012 + 1e-9
    i0 = np.flatnonzero(out.run == 1).max()
    i1 = np.flatnonzero(out.run == 2).min() - 1
    rows = np.arange(i0 + 1, i1)
    lifted = rows[np.abs(out.xyz_m[rows, 2] - z_safe) < 1e-9]
    _, quat = fk_lean(out.q_rad[lifted])
    w, x, y, z = quat.T
    axis_z = 1 - 2 * (x * x + y * y)                 # z of the tool axis (R[2, 2])
    assert np.all(axis_z < -np.cos(np.radians(0.5)))  # upright within 0.5 deg where the wrist turns
    # the joint path between every pair of travel rows off the straight lift and lower stays
    # above the tower, and every one above the bed
    done = out.xyz_m[:i0 + 1][out.extrude[:i0 + 1]]
    vertical = ((np.hypot(*(out.xyz_m[rows, :2] - out.xyz_m[i0, :2]).T) < 1e-9)
                | (np.hypot(*(out.xyz_m[rows, :2] - out.xyz_m[i1, :2]).T) < 1e-9))
    assert (~vertical).sum() >= 10
    low = np.inf
    for i in rows[~vertical]:
        for f in np.linspace(0.0, 1.0, 9):
            p, _ = fk_lean((1 - f) * out.q_rad[i - 1] + f * out.q_rad[i])
            near = np.hypot(*(done[:, :2] - p[0, :2]).T) <= 0.002
            if near.any():
                low = min(low, p[0, 2] - done[near, 2].max())
            assert p[0, 2] >= 0.0003 - 1e-9
    assert low >= 0.5 * spec.clearance_m


def test_branch_change_without_any_clear_route_is_infeasible(monkeypatch):
    # printed material standing 1 m high everywhere: no lift, turn or via clears it, the plan is
    # refused naming what was searched
    import planner.timing as timing
    monkeypatch.setattr(timing, "_near_max", lambda hm, xy, radius: np.full(len(xy), 1.0))
    with pytest.raises(timing.InfeasiblePlan, match=r"no safe height up to 300 mm .*routes tried"):
        _branch_change_plan()


EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def test_spin_per_run_orientation_plans_with_safe_reconfigurations():
    """The 'clip' orientation picks one spin per run: many travels have no continuous
    Cartesian joint path. They reconfigure in joint space above the part instead of failing."""
    from planner.orient import OrientOptions
    from planner.pipeline import PlanOptions, plan_gcode, timing_setup

    res = plan_gcode(str(EXAMPLES / "dome_square.gcode"), PlanOptions(orient=OrientOptions(method="clip")))
    rep, out = res.timing, res.trajectory
    assert res.feasible and rep.reconfigured_travels > 0
    lim, spec = timing_setup(res.cell, res.options)
    from planner.retract import standing_rows
    # travel rows; the G-code's retract / prime stand at a run's own end / start point
    trav = np.flatnonzero((out.source_row < 0) & ~out.extrude & ~standing_rows(out))
    knot = np.flatnonzero(out.source_row >= 0)
    prev_k = knot[np.searchsorted(knot, trav) - 1]
    next_k = knot[np.minimum(np.searchsorted(knot, trav), knot.size - 1)]
    vertical = ((np.hypot(*(out.xyz_m[trav, :2] - out.xyz_m[prev_k, :2]).T) < 1e-6)
                | (np.hypot(*(out.xyz_m[trav, :2] - out.xyz_m[next_k, :2]).T) < 1e-6))
    ext = np.asarray(out.extrude)
    worst_off, worst_all = np.inf, np.inf
    for i, vert in zip(trav, vertical):
        h = _printed_height_under(out, i, 0.002)
        if np.isfinite(h):
            worst_all = min(worst_all, out.xyz_m[i, 2] - h)
            if not vert:
                worst_off = min(worst_off, out.xyz_m[i, 2] - h)
    # away from the straight lift/lower at the run ends every travel row stands the clearance
    # above what is printed nearby; on them the nozzle is beside its own run's end/start
    assert worst_off >= spec.clearance_m * (1 - 1e-6)
    assert worst_all >= -0.3e-3
    assert out.xyz_m[trav, 2].min() > 0.0
    # joint limits by finite differences on the travel rows
    dt = np.diff(out.t_s)
    assert np.all(dt > 0)
    vel = np.abs(np.diff(out.q_rad, axis=0)) / dt[:, None]
    on_trav = np.zeros(len(out.t_s), bool)
    on_trav[trav] = True
    seg = on_trav[1:] | on_trav[:-1]
    assert np.all(vel[seg] <= lim.vel_rad_s * lim.vel_scale * (1 + 1e-6))
    acc = np.abs(_fd_joint_acc(out))
    assert np.all(acc[on_trav] <= lim.acc_rad_s2 * (1 + 1e-6))


def _approach_plan(spec=TRAVEL):
    runs = [raster(-0.02, -0.01, 0.02, 0.004, 0.001, z=0.0003),
            raster(0.005, -0.01, 0.02, 0.004, 0.001, z=0.0006)]
    traj = make_traj(runs, [0.04, 0.04], layers=[0, 1])
    return traj, *time_trajectory(traj, LIM, spec)


def test_program_approaches_from_above_and_departs_upward():
    traj, out, rep = _approach_plan()
    h = TRAVEL.approach_m
    mid = between_runs(out)
    app, dep = np.flatnonzero(~mid[:np.argmax(mid)]), np.flatnonzero(mid)[-1] + 1
    dep = np.arange(dep, len(out))
    assert app.size > 5 and dep.size > 5
    # row 0 straight above the first run's start point, the last row straight above the last
    # printed point, both in the same tool orientation, at rest
    assert np.allclose(out.xyz_m[0], traj.xyz_m[0] + [0, 0, h], atol=1e-9)
    assert np.allclose(out.xyz_m[-1], traj.xyz_m[-1] + [0, 0, h], atol=1e-9)
    assert np.allclose(np.abs(np.einsum("ij,j->i", out.quat_wxyz[np.r_[app, dep]], DOWN)), 1.0)
    assert out.v_m_s[0] == 0.0 and out.v_m_s[-1] == 0.0
    assert rep.approach_m == pytest.approx(h) and rep.depart_m == pytest.approx(h) and not rep.notes
    # straight vertical legs, sampled every travel_step_m, poses the joints' FK
    for rows, p in ((np.r_[app, app[-1] + 1], traj.xyz_m[0]), (np.r_[dep[0] - 1, dep], traj.xyz_m[-1])):
        assert np.allclose(out.xyz_m[rows, :2], p[:2], atol=1e-9)
        steps = np.linalg.norm(np.diff(out.xyz_m[rows], axis=0), axis=1)
        assert steps.max() <= TRAVEL.travel_step_m + 1e-9
    assert np.all(np.diff(out.xyz_m[np.r_[app, app[-1] + 1], 2]) < 0)   # going down
    assert np.all(np.diff(out.xyz_m[np.r_[dep[0] - 1, dep], 2]) > 0)    # going up
    assert np.allclose(fk(out.q_rad[np.r_[app, dep]])[0], out.xyz_m[np.r_[app, dep]])
    # travel rows of the adjacent runs' layers
    assert not out.extrude[np.r_[app, dep]].any()
    assert np.all(out.run[np.r_[app, dep]] == -1) and np.all(out.source_row[np.r_[app, dep]] == -1)
    assert np.all(out.layer[app] == 0) and np.all(out.layer[dep] == 1)
    # the clock starts at the top, strictly increases; the legs count as travel
    assert out.t_s[0] == 0.0 and np.all(np.diff(out.t_s) > 0)
    assert rep.cycle_s == pytest.approx(out.t_s[-1])
    assert rep.cycle_s == pytest.approx(rep.extrusion_s + rep.travel_s, rel=1e-9)
    assert rep.approach_s == pytest.approx(out.t_s[app[-1] + 1])
    assert rep.depart_s == pytest.approx(out.t_s[-1] - out.t_s[dep[0] - 1])
    # a 50 mm leg at <= 0.25 m/s takes at least 0.2 s
    assert rep.approach_s >= h / TRAVEL.travel_speed_m_s and rep.depart_s >= h / TRAVEL.travel_speed_m_s
    # joint velocity and acceleration by finite differences within limits on the new rows
    dq = np.abs(np.diff(out.q_rad, axis=0)) / np.diff(out.t_s)[:, None]
    new_seg = np.r_[app, dep - 1]                    # segments leaving / arriving at new rows
    assert np.all(dq[new_seg] <= VEL * (1 + 1e-9))
    acc = np.abs(_fd_joint_acc(out))
    inner = np.r_[app[1:], app[-1] + 1, dep[0] - 1, dep[:-1]]
    assert np.all(acc[inner] <= LIM.acc_rad_s2 * (1 + 1e-6))
    assert acc[inner].max() > 0.01      # the joints really move on these legs (J3 is 2 z)
    # no filament on the approach (the nozzle starts primed); the depart retracts retract_mm
    assert np.all(out.e_rate_mm_s[app] == 0.0) and out.e_rate_mm_s[app[-1] + 1] == 0.0
    dt = np.diff(out.t_s)[dep - 1]
    assert np.sum(out.e_rate_mm_s[dep] * dt) == pytest.approx(-TRAVEL.retract_mm, rel=1e-9)
    assert rep.depart_s >= TRAVEL.retract_mm / TRAVEL.retract_mm_s


def test_approach_is_lowered_then_skipped_where_the_ik_has_no_solution():
    def ik_below(top):
        def f(xyz, quat=None, q_near=None):
            q = ik(xyz, quat, q_near)
            q[np.atleast_2d(xyz)[:, 2] > top] = np.nan
            return q
        return f

    traj, out, rep = _approach_plan(TravelSpec(ik=ik_below(0.02), fk=fk))
    assert rep.approach_m == pytest.approx(0.0125) and rep.depart_m == pytest.approx(0.0125)
    assert np.allclose(out.xyz_m[0], traj.xyz_m[0] + [0, 0, 0.0125], atol=1e-9)
    assert np.allclose(out.xyz_m[-1], traj.xyz_m[-1] + [0, 0, 0.0125], atol=1e-9)
    assert any("approach lowered" in n for n in rep.notes)
    # nothing reachable 5 mm up (travel lifts stay below 4 mm here): skipped, the plan stands
    traj, out, rep = _approach_plan(TravelSpec(ik=ik_below(0.004), fk=fk))
    assert rep.approach_m == 0.0 and rep.depart_m == 0.0 and rep.approach_s == 0.0
    assert any("approach skipped" in n for n in rep.notes) and any("depart skipped" in n for n in rep.notes)
    assert np.array_equal(out.xyz_m[0], traj.xyz_m[0]) and np.array_equal(out.xyz_m[-1], traj.xyz_m[-1])
    assert out.t_s[0] == 0.0 and np.all(np.diff(out.t_s) > 0)
    # and approach_m = 0 turns it off
    _, out0, rep0 = _approach_plan(TravelSpec(ik=ik, fk=fk, approach_m=0.0))
    assert between_runs(out0).all() and rep0.approach_s == 0.0 and not rep0.notes


def test_corner_zones_where_the_rounded_path_runs_slow_are_reported():
    """Speed holding is measured on the programmed path; the report also says how much of the
    length lies in corner blends whose rounded path runs more than 2 % slower. An L of two 40 mm
    legs at a gentle feed: one 90 deg corner, blend half-width 1 mm (both legs are long), so by the
    velocity blend |(1-u) ta + u tb| the slow stretch is 2 mm x sqrt(1 - 4 kappa),
    kappa = (1 - 0.98^2) / 2."""
    leg = np.linspace(0.0, 0.04, 21)                    # 2 mm steps: the blend gets its full 1 mm
    p0 = np.stack([-0.02 + leg, np.full_like(leg, -0.02), np.zeros_like(leg)], 1)
    p1 = np.stack([np.full_like(leg, 0.02), -0.02 + leg, np.zeros_like(leg)], 1)[1:]
    corner = np.concatenate([p0[:1], p0, p1])           # start point, then the L
    slow_feed = 0.005                                   # the corner is taken at the feed
    _, rep = time_trajectory(make_traj([corner], [slow_feed]), LIM, TRAVEL)
    kappa = (1 - 0.98 ** 2) / 2
    expected = 2e-3 * np.sqrt(1 - 4 * kappa)
    assert rep.zone_slow_fraction * rep.extrusion_length_m == pytest.approx(expected, rel=1e-6)
    # a straight run has none; the metric is in the report summary
    line = np.concatenate([p0[:1], p0])
    _, rep_line = time_trajectory(make_traj([line], [slow_feed]), LIM, TRAVEL)
    assert rep_line.zone_slow_fraction == 0.0
    assert rep.summary()["zone_slow_fraction"] == rep.zone_slow_fraction


def test_a_wrist_that_starts_turning_at_a_short_move_slows_but_does_not_stop():
    """A long straight move on a flat area, then short moves where the tool starts to follow a
    dome: axis 4 goes from 0.3 to 2.2 deg/mm inside the corner blend of a 0.44 mm move (as in the
    fork's dome_box). The blend's curvature bounds the speed to about sqrt(A / |q''|); the plan
    must come down to about that, not to a standstill in the middle of the bead."""
    from dataclasses import replace
    steps = np.r_[23.56e-3, np.full(60, 0.44e-3)]
    s = np.r_[0.0, np.cumsum(steps)]
    path = np.stack([s - 0.02, np.zeros_like(s), np.zeros_like(s)], 1)
    traj = make_traj([path], [0.06])
    q = traj.q_rad.copy()
    rate = np.radians(np.r_[0.0, 0.3, np.full(60, 2.2)]) * 1e3        # rad/m of each move
    q[:, 3] = np.cumsum(rate * np.r_[0.0, steps])
    traj = replace(traj, q_rad=q)
    w = 0.22e-3                                                        # half the short move
    v_corner = np.sqrt(LIM.acc_rad_s2[3] / ((rate[2] - rate[1]) / (2 * w)))
    knot = 1                                                           # end of the long move
    out, rep = time_trajectory(traj, LIM, TRAVEL)
    at = np.flatnonzero(out.source_row == knot)[0]
    assert 0.8 * v_corner <= out.v_m_s[at] <= 1.05 * v_corner
    assert len(rep.dips) >= 1 and rep.dips.records()[0]["cause"] == "J4 acceleration"
    # one grid interval per blend half (the grid before) could only pass this corner at rest
    out1, _ = time_trajectory(traj, replace(LIM, tight_blend_intervals=1), TRAVEL)
    assert out1.v_m_s[np.flatnonzero(out1.source_row == knot)[0]] < 0.1 * v_corner


def test_corner_path_speed_holds_the_feed_on_the_rounded_corner():
    """With corner_path_speed the feed bounds the TCP's speed on the rounded corner path: at a
    gentle feed the path speed rises inside the blend so that the TCP itself keeps the feed, the
    rows report that speed, and no corner zone is left slow."""
    from dataclasses import replace
    leg = np.linspace(0.0, 0.04, 21)
    p0 = np.stack([-0.02 + leg, np.full_like(leg, -0.02), np.zeros_like(leg)], 1)
    p1 = np.stack([np.full_like(leg, 0.02), -0.02 + leg, np.zeros_like(leg)], 1)[1:]
    corner = np.concatenate([p0[:1], p0, p1])
    feed = 0.005
    traj = make_traj([corner], [feed])
    lim = replace(LIM, corner_path_speed=True)
    out, rep = time_trajectory(traj, lim, TRAVEL, keep_profile=True)
    at = np.flatnonzero(out.source_row == 21)[0]                 # the corner point
    assert out.v_m_s[at] == pytest.approx(feed, rel=1e-6)
    # the path speed there is feed / cos(45 deg): the TCP cuts the corner at the feed
    p = rep.profile
    s_corner = 0.04
    g = np.argmin(np.abs(p.s_m - s_corner))
    assert p.v_m_s[g] == pytest.approx(feed / np.cos(np.radians(45)), rel=1e-3)
    assert rep.zone_slow_fraction == 0.0 and rep.max_overspeed <= 1e-9
    assert rep.within_tol_fraction + rep.ramp_fraction == pytest.approx(1.0, abs=1e-9)
    # the same plan on the polyline definition leaves the rounded corner slow instead
    _, rep0 = time_trajectory(traj, LIM, TRAVEL)
    assert rep0.zone_slow_fraction > 0 and rep.cycle_s < rep0.cycle_s


@pytest.mark.parametrize("below_mm, chained", [(0.0, False), (0.3, True)])
def test_a_hop_over_a_fresh_bead_at_print_height_is_lifted(below_mm, chained):
    """A hop between two lines of a layer that crosses a bead printed earlier in the same layer
    would drag the nozzle through it at print height: it becomes a lifted travel. The same hop
    over a bead one layer (0.3 mm) below, more than a bead height under the nozzle, is flown."""
    z = 0.0003
    bead = np.array([[0.0, -0.01, z - below_mm * 1e-3], [0.0, 0.01, z - below_mm * 1e-3]])
    left = np.array([[-0.006, 0.003, z], [-0.002, 0.003, z]])
    right = np.array([[0.002, 0.003, z], [0.006, 0.003, z]])
    layers = [0, 1, 1] if below_mm else [1, 1, 1]
    traj = make_traj([bead, left, right], [0.04] * 3, layers=layers)
    out, rep = time_trajectory(traj, LIM, TRAVEL)
    assert bool(rep.chained[1]) is chained
    hop = np.flatnonzero(out.source_row == 4)[0]         # the right line's start point
    if chained:
        assert np.all(out.source_row[hop - 1:hop + 1] >= 0)   # no rows inserted: flown through
    else:
        lifted = out.xyz_m[np.flatnonzero(out.source_row == 3)[0]:hop, 2]
        assert lifted.max() > z + 1e-3                   # above the bead by the clearance
