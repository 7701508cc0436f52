"""Orientation planner: tilt cone, reachability with margins, one branch per run, poses that the
joints really realise, closeness to the wanted axis, and the baselines' distinguishing traits."""
from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import orient_parts  # noqa: E402

from planner import kinematics as kin  # noqa: E402
from planner.casadi_kin import fk_function, fk_numeric  # noqa: E402
from planner.errors import InputError  # noqa: E402
from planner.orient import OrientOptions, place, plan_orientation  # noqa: E402
from planner.orient.axis import (arc_steps_mm, clip_tilt_vector, plan_axes,  # noqa: E402
                                 seed_axes_rotation, smooth_along_runs, spin_of, tilt_vector,
                                 tool_rotation)
from planner.orient.spin import center_joints_in_limits, unwrap_groups, viterbi_spin  # noqa: E402
from planner.trajectory import REACH_POSITION  # noqa: E402

MAX_TILT = 40.0


def _pose(pos_m, quat_wxyz) -> np.ndarray:
    return kin.pose_matrix(pos_m, quat_wxyz)


def _cell(tool: str | None = None):
    from planner.cell import load_cell
    cell = load_cell()
    if tool is None:
        return cell
    from planner.cell import load_tool
    return dataclasses.replace(cell, tool=load_tool(tool))


@pytest.fixture(scope="module")
def cell():
    return _cell()


@pytest.fixture(scope="module")
def straight_cell():
    return _cell("nozzle_straight")


# ---- pieces ------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", kin.list_robots())
def test_casadi_fk_matches_pinocchio(name):
    robot = kin.load_robot(name)
    rng = np.random.default_rng(1)
    q = rng.uniform(robot.lower_rad, robot.upper_rad, size=(200, 6))
    f = fk_function(kin.chain(robot), kin.tool0_placement(robot))
    ref = kin.fk_pin(robot, q)
    assert np.abs(fk_numeric(f, q) - ref).max() < 1e-9
    # with the angled nozzle's TCP as the tail, as the refinement uses it
    from planner.cell import load_tool
    tcp = load_tool("nozzle_angled30").tcp
    f = fk_function(kin.chain(robot), kin.tool0_placement(robot) @ tcp)
    assert np.abs(fk_numeric(f, q) - ref @ tcp).max() < 1e-9


def test_tool_frame_has_axis_and_spin():
    rng = np.random.default_rng(2)
    a = rng.normal(size=(500, 3))
    a[:, 2] = -np.abs(a[:, 2]) - 0.2
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    spin = rng.uniform(-np.pi, np.pi, 500)
    R = tool_rotation(a, spin)
    assert np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max() < 1e-12
    assert np.abs(np.linalg.det(R) - 1).max() < 1e-12
    assert np.abs(R[:, :, 2] - a).max() < 1e-12
    assert np.abs(np.angle(np.exp(1j * (spin_of(R) - spin)))).max() < 1e-12
    # spin 0 on a vertical axis: tool pointing down, x along wobj x
    R0 = tool_rotation(np.array([[0.0, 0.0, -1.0]]), np.zeros(1))[0]
    assert np.allclose(R0, np.diag([1.0, -1.0, -1.0]))


def test_axis_stage_stays_in_cone_and_clipped_points_on_boundary():
    rng = np.random.default_rng(3)
    n = rng.normal(size=(3000, 3)) * [0.6, 0.6, 1.0]
    n[:, 2] = np.abs(n[:, 2])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    xyz = np.cumsum(rng.uniform(0.1, 1.0, size=(3000, 3)), axis=0)
    group = np.repeat(np.arange(30), 100)
    for curve in (0.0, 2.0):
        axis, clipped = plan_axes(n, xyz, group, MAX_TILT, smooth_mm=2.0, curve_mm=curve)
        tilt = np.degrees(np.arccos(-axis[:, 2]))
        assert tilt.max() <= MAX_TILT + 1e-9
        assert clipped.sum() > 100
        assert np.abs(tilt[clipped] - MAX_TILT).max() < 1e-9
        assert np.abs(np.linalg.norm(axis, axis=1) - 1).max() < 1e-12


def test_smoothing_is_per_mm_not_per_point():
    # the same curve sampled 4x denser gives the same smoothed values at the common points
    def curve(step):
        s = np.arange(0, 60 + 1e-9, step)
        v = (0.5 + 0.5 * np.tanh((s - 30) / 1.5))[:, None] * [1.0, -0.5]
        xyz = np.stack([s, np.zeros_like(s), np.zeros_like(s)], axis=1)
        return s, xyz, v
    s1, x1, v1 = curve(1.0)
    s4, x4, v4 = curve(0.25)
    g1, g4 = np.zeros(len(s1), int), np.zeros(len(s4), int)
    r1 = smooth_along_runs(v1, arc_steps_mm(x1, g1), g1, 3.0)
    r4 = smooth_along_runs(v4, arc_steps_mm(x4, g4), g4, 3.0)
    assert np.abs(r4[::4] - r1).max() < 0.01
    # the ramp is spread over a few smoothing lengths, and runs do not leak into each other
    assert r1[27, 0] > 1.5 * v1[27, 0]
    step = np.where(s1 < 30, 0.0, 1.0)[:, None] * [1.0, -0.5]
    g = (s1 >= 30).astype(int)
    assert np.allclose(smooth_along_runs(step, arc_steps_mm(x1, g), g, 3.0), step)
    assert not np.allclose(smooth_along_runs(step, arc_steps_mm(x1, g1), g1, 3.0), step)


def test_viterbi_matches_brute_force():
    rng = np.random.default_rng(4)
    spins = np.linspace(-np.pi, np.pi, 4, endpoint=False)
    cost = rng.uniform(0, 5, size=(11, 4))
    ds = rng.uniform(0.5, 3, size=11)
    group = np.array([0] * 5 + [1] * 2 + [2] * 4)
    ds[[0, 5, 7]] = 0
    k = viterbi_spin(cost, ds, group, spins, spin_weight=2.0)
    for g in range(3):
        idx = np.flatnonzero(group == g)
        best, arg = np.inf, None
        for combo in np.ndindex(*(4,) * len(idx)):
            c = sum(cost[i, j] for i, j in zip(idx, combo))
            for t in range(1, len(idx)):
                d = np.angle(np.exp(1j * (spins[combo[t]] - spins[combo[t - 1]])))
                c += 2.0 * d * d / max(ds[idx[t]], 0.5)
            if c < best:
                best, arg = c, combo
        assert tuple(k[idx]) == arg


def test_unwrap_and_centre_joints():
    t = np.linspace(0, 6 * np.pi, 300)
    q = np.angle(np.exp(1j * t))
    group = np.zeros(300, int)
    u = unwrap_groups(q, group)
    assert np.abs(np.diff(u)).max() < 0.1 and u[-1] - u[0] == pytest.approx(6 * np.pi)
    c = center_joints_in_limits(u[:, None], group, np.array([-7.0]), np.array([20.0]))
    assert c.min() >= -7.0 and c.max() <= 20.0
    two = unwrap_groups(np.concatenate([q[:10], q[:10] + 0.5]), np.repeat([0, 1], 10))
    assert two[10] == pytest.approx(q[0] + 0.5)


def test_seed_rotation_is_about_bed_x():
    ang = np.radians([0.0, 20.0, -35.0])
    n = np.stack([np.zeros(3), -np.sin(ang), np.cos(ang)], axis=1)
    R = seed_axes_rotation(n)
    assert np.allclose(R[:, :, 2], -n)                 # normals in the y-z plane: exact
    assert np.allclose(R[:, :, 0], [1, 0, 0])          # x stays on bed x
    # a normal tilted about y is not followed (the seed's blind spot)
    Rx = seed_axes_rotation(np.array([[np.sin(0.5), 0, np.cos(0.5)]]))
    assert abs(Rx[0, 0, 2]) < 1e-12


def test_place_modes():
    tp, _ = orient_parts.saddle(layers=1)
    rows = tp.extrusion_points()
    pts = tp.xyz_mm[rows]
    off = place(tp, "center")
    moved = pts + off
    mid = 0.5 * (moved.min(axis=0) + moved.max(axis=0))
    # a single raised layer: its thickness is unknown, so it is taken as 0.2 mm above the bed
    assert abs(mid[0]) < 1e-9 and abs(mid[1]) < 1e-9 and abs(moved[:, 2].min() - 0.2) < 1e-9
    assert np.allclose(place(tp, "gcode"), 0)
    off = place(tp, "50,-20")
    moved = pts + off
    mid = 0.5 * (moved.min(axis=0) + moved.max(axis=0))
    assert np.allclose(mid[:2], [50, -20]) and abs(moved[:, 2].min() - 0.2) < 1e-9
    with pytest.raises(InputError):
        place(tp, "left")


def test_place_keeps_the_first_layer_above_the_bed():
    """The nozzle prints the first layer one layer height above the bed; placing must not put
    the nozzle on the bed (a flat-bed G-code keeps its z; a raised one drops onto the bed)."""
    import dataclasses
    tp, _ = orient_parts.saddle(layers=3)
    rows = tp.extrusion_points()
    lift = 0.3 - tp.xyz_mm[rows, 2].min()       # first layer at z = 0.3, as a slicer writes it
    flat = dataclasses.replace(tp, xyz_mm=tp.xyz_mm + [0, 0, lift])
    assert place(flat, "center")[2] == 0.0
    raised = dataclasses.replace(tp, xyz_mm=tp.xyz_mm + [0, 0, lift + 20.0])
    z0 = (raised.xyz_mm[rows, 2] + place(raised, "center")[2]).min()
    layer_gap = np.diff(np.unique(np.round([raised.xyz_mm[raised.layer == k, 2].min()
                                             for k in range(raised.n_layers)], 3)))[0]
    assert z0 == pytest.approx(min(layer_gap, 1.0), abs=1e-6) and z0 > 0


# ---- the whole stage on analytic parts ---------------------------------------------------------

def _check_plan(tp, nr, cell, traj, rep, opts):
    """What a user would check on any plan, measured here from the trajectory itself."""
    robot = cell.robot
    q = traj.q_rad
    assert len(traj) == len(nr.rows)
    # tilt from the quaternions, independent of the planner's own figure
    Rw = kin.quat_to_matrix(traj.quat_wxyz)
    tilt = np.degrees(np.arccos(np.clip(-Rw[:, 2, 2], -1, 1)))
    assert tilt.max() <= opts.max_tilt_deg + 0.005
    assert rep.tilt_max_deg == pytest.approx(tilt.max(), abs=0.01)
    # every point reachable, with the margins
    assert rep.unreachable_count == 0 and not traj.unreachable.any()
    m = kin.margins(robot, q)
    assert np.degrees(m.min_limit_rad).min() >= opts.joint_margin_deg - 1e-6
    assert np.degrees(np.abs(q[:, 4])).min() >= opts.wrist_margin_deg - 1e-6
    # one branch per run (run start point included), from the joints themselves
    br = kin.branch_of(robot, q)
    assert np.array_equal(br, traj.branch)
    grp = np.where(traj.run >= 0, traj.run, np.roll(traj.run, -1))
    same = grp[1:] == grp[:-1]
    assert not np.any(same & (br[1:] != br[:-1]))
    assert rep.branch_changes_in_runs == 0
    # J4 / J6 continuous along runs (no +-360 jumps)
    dq = np.degrees(np.abs(np.diff(q, axis=0)))[same]
    assert dq[:, [3, 5]].max() < 45.0
    # FK(q) * tool == wobj * pose for every row
    lhs = kin.fk(robot, q) @ np.asarray(cell.tool.tcp)
    rhs = np.asarray(cell.wobj) @ _pose(traj.xyz_m, traj.quat_wxyz)
    assert np.abs(lhs[:, :3, 3] - rhs[:, :3, 3]).max() < 1e-6
    dR = np.einsum("nji,njk->nik", lhs[:, :3, :3], rhs[:, :3, :3])
    ang = np.arccos(np.clip((np.trace(dR, axis1=1, axis2=2) - 1) / 2, -1, 1))
    assert ang.max() < 1e-6
    # the path is kept: positions are the placed G-code points
    off = place(tp, opts.place)
    assert np.abs(traj.xyz_m * 1e3 - (tp.xyz_mm[nr.rows] + off)).max() < 1e-9
    return tilt


@pytest.mark.parametrize("make", [orient_parts.dome, orient_parts.saddle, orient_parts.wing])
def test_optimizer_meets_the_bar(make, cell):
    tp, nr = make()
    opts = OrientOptions()
    traj, rep = plan_orientation(tp, nr, cell, opts)
    tilt = _check_plan(tp, nr, cell, traj, rep, opts)
    # closeness to d* = -n where it is inside the cone; on the boundary where it is not
    Rw = kin.quat_to_matrix(traj.quat_wxyz)
    dstar = -nr.normal
    dev = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", Rw[:, :, 2], dstar), -1, 1)))
    _, outside = clip_tilt_vector(tilt_vector(dstar), np.radians(MAX_TILT))
    assert dev[~outside].mean() <= 1.0
    assert np.percentile(dev[~outside], 95) <= 3.0
    if outside.any():
        assert np.abs(tilt[outside] - MAX_TILT).max() <= 0.01
    assert rep.deviation_mean_deg == pytest.approx(dev[~outside].mean(), abs=1e-6)
    assert rep.axis_rate_max_deg_mm < 20.0


def test_dome_clips_the_rim(cell):
    tp, nr = orient_parts.dome()
    _, rep = plan_orientation(tp, nr, cell, OrientOptions())
    assert rep.clipped_points > 500           # the rim slope is 48.6 deg
    assert rep.clipped_boundary_error_deg <= 0.01


def test_straight_nozzle_needs_refinement_and_still_meets_the_bar(straight_cell):
    tp, nr = orient_parts.dome(layers=1)
    opts = OrientOptions()
    traj, rep = plan_orientation(tp, nr, straight_cell, opts)
    assert rep.refined_points > 0
    _check_plan(tp, nr, straight_cell, traj, rep, opts)


def test_far_placement_is_reported_not_raised(cell):
    tp, nr = orient_parts.saddle(layers=1)
    traj, rep = plan_orientation(tp, nr, cell, OrientOptions(place="3000,0"))
    assert (traj.unreachable == REACH_POSITION).all()
    assert rep.unreachable_count == len(traj)
    first = rep.unreachable[0]
    assert first["reason"] == "out of reach" and len(first["xyz_mm"]) == 3


def test_clip_and_seed_baselines(cell):
    tp, nr = orient_parts.wing(layers=1)
    traj, rep = plan_orientation(tp, nr, cell, OrientOptions(method="clip"))
    Rw = kin.quat_to_matrix(traj.quat_wxyz)
    p0, _ = clip_tilt_vector(tilt_vector(-nr.normal), np.radians(MAX_TILT))
    assert np.abs(tilt_vector(Rw[:, :, 2]) - p0).max() < 1e-6     # clip: exactly d* clipped
    spin = spin_of(Rw)
    grp = np.where(traj.run >= 0, traj.run, np.roll(traj.run, -1))
    same = grp[1:] == grp[:-1]
    assert np.abs(np.angle(np.exp(1j * np.diff(spin))))[same].max() < 1e-6   # spin fixed
    traj, rep = plan_orientation(tp, nr, cell, OrientOptions(method="seed"))
    Rw = kin.quat_to_matrix(traj.quat_wxyz)
    assert np.allclose(Rw[:, :, 0], [1, 0, 0], atol=1e-9)          # seed: rotation about x
    assert rep.tilt_max_deg > MAX_TILT                                # and it ignores the cone


def test_trajectory_carries_the_toolpath(cell):
    tp, nr = orient_parts.saddle(layers=1)
    traj, _ = plan_orientation(tp, nr, cell, OrientOptions())
    assert np.array_equal(traj.source_row, nr.rows)
    assert np.array_equal(traj.extrude, tp.extrude[nr.rows])
    assert np.array_equal(traj.run, tp.run[nr.rows])
    assert np.allclose(traj.feed_m_s, tp.feed_mm_s[nr.rows] / 1e3)
    seg = np.linalg.norm(tp.xyz_mm[nr.rows] - tp.xyz_mm[nr.rows - 1], axis=1) / 1e3
    ext = traj.extrude
    assert np.allclose(traj.e_per_m[ext], tp.e_mm[nr.rows][ext] / seg[ext])
    assert np.allclose(traj.normal, nr.normal)


def test_deterministic(cell):
    tp, nr = orient_parts.saddle(layers=1)
    a, _ = plan_orientation(tp, nr, cell, OrientOptions())
    b, _ = plan_orientation(tp, nr, cell, OrientOptions())
    for f in ("q_rad", "quat_wxyz", "branch", "unreachable"):
        assert np.array_equal(getattr(a, f), getattr(b, f))


def test_bad_options_are_input_errors(cell):
    tp, nr = orient_parts.saddle(layers=1)
    with pytest.raises(InputError):
        plan_orientation(tp, nr, cell, OrientOptions(method="magic"))
    with pytest.raises(InputError):
        plan_orientation(tp, nr, cell, OrientOptions(max_tilt_deg=95))


@pytest.mark.parametrize("kw, reason", [
    (dict(joint_margin_deg=100.0), "joint limit J"),     # J3 and J5 keep too little range
    (dict(wrist_margin_deg=125.0), "wrist singularity"),  # beyond the J5 range itself
])
def test_reasons_for_unreachable_points(cell, kw, reason):
    tp, nr = orient_parts.saddle(layers=1, half=10.0)
    traj, rep = plan_orientation(tp, nr, cell, OrientOptions(**kw))
    assert rep.unreachable_count == len(traj)
    assert {u["reason"][:len(reason)] for u in rep.unreachable} == {reason}
    assert not any(u["alone_reachable"] for u in rep.unreachable)


def test_deviation_bound_holds_the_axis_near_a_sharply_turning_wanted_axis():
    """A 5-axis file's tool direction that steps by 30 deg: free smoothing spreads the step over
    its smoothing length; with --max-dev 3 the axis follows it within 3 deg, and the bound changes
    nothing where the smoothing already stays within it."""
    from planner.orient.axis import plan_axes
    s = np.arange(0.0, 40.0, 0.25)
    xyz = np.column_stack((s, np.zeros_like(s), np.full_like(s, 5.0)))
    tilt = np.radians(np.where(s < 20.0, 5.0, 35.0))
    normal = np.column_stack((np.sin(tilt), np.zeros_like(s), np.cos(tilt)))   # n = -d*
    group = np.zeros(len(s), np.int64)
    want = -normal

    def dev(axis):
        return np.degrees(np.arccos(np.clip(np.sum(axis * want, axis=1), -1, 1)))

    free, _ = plan_axes(normal, xyz, group, 40.0, 1.5, 2.0)
    held, _ = plan_axes(normal, xyz, group, 40.0, 1.5, 2.0, max_dev_deg=3.0)
    assert dev(free).max() > 10.0
    assert dev(held).max() <= 3.0 + 0.05, dev(held).max()
    calm = np.column_stack((np.sin(np.radians(10.0 + 0.1 * s)), np.zeros_like(s),
                            np.cos(np.radians(10.0 + 0.1 * s))))
    a, _ = plan_axes(calm, xyz, group, 40.0, 1.5, 2.0)
    b, _ = plan_axes(calm, xyz, group, 40.0, 1.5, 2.0, max_dev_deg=3.0)
    assert np.array_equal(a, b)
