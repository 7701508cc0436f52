"""Point reduction (planner/reduce.py): fewer targets within the tolerances, exact filament,
no move shorter than the minimum."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from planner.errors import InputError
from planner.reduce import ReduceOptions, move_rate_stats, reduce_points
from planner.trajectory import Trajectory

DOWN = np.array([0.0, 1.0, 0.0, 0.0])   # tool z = -wobj z


def _traj(runs, feed=0.03, e_per_m=33.0, quats=None, e_rates=None):
    """Runs of points (each: its start point, then extruding rows)."""
    xyz, ext, run, e = [], [], [], []
    for r, p in enumerate(runs):
        xyz.append(p)
        x = np.ones(len(p), bool)
        x[0] = False
        ext.append(x)
        rr = np.full(len(p), r, np.int32)
        rr[0] = -1
        run.append(rr)
        e.append(np.full(len(p), e_per_m) if e_rates is None else e_rates[r])
    xyz = np.concatenate(xyz)
    M = len(xyz)
    q = np.tile(DOWN, (M, 1)) if quats is None else quats
    return Trajectory(xyz_m=xyz, quat_wxyz=q, normal=np.tile([0, 0, 1.0], (M, 1)),
                      tilt_deg=np.zeros(M), q_rad=np.zeros((M, 6)) + np.arange(M)[:, None] * 1e-4,
                      extrude=np.concatenate(ext), layer=np.zeros(M, np.int32),
                      run=np.concatenate(run), feed_m_s=np.full(M, feed),
                      e_per_m=np.concatenate(e), source_row=np.arange(M),
                      branch=np.zeros(M, np.int8), unreachable=np.zeros(M, np.int8))


def _dist_to_polyline(p, poly):
    """Distance of each point of p to the polyline poly (brute force)."""
    a, b = poly[:-1], poly[1:]
    d = b - a
    t = np.clip(np.einsum("pkj,kj->pk", p[:, None, :] - a[None], d) / np.einsum("kj,kj->k", d, d),
                0, 1)
    c = a[None] + t[..., None] * d[None]
    return np.linalg.norm(p[:, None, :] - c, axis=2).min(axis=1)


def _filament(tr):
    seg = np.r_[0, np.linalg.norm(np.diff(tr.xyz_m, axis=0), axis=1)]
    return np.bincount(np.maximum(tr.run, 0), weights=np.where(tr.extrude, tr.e_per_m * seg, 0))


def test_an_arc_keeps_its_shape_within_the_path_tolerance():
    R = 0.02
    ang = np.arange(0, np.pi, 0.1e-3 / R)             # 0.1 mm steps on a 20 mm radius
    arc = np.stack([R * np.cos(ang), R * np.sin(ang), np.zeros_like(ang)], 1)
    tr = _traj([arc])
    out, rep = reduce_points(tr, ReduceOptions(min_move_ms=0))
    # a chord with sagitta 0.02 mm on R = 20 mm is sqrt(8 R tol) = 1.79 mm: 0.1 mm steps merge
    # by up to ~17; the alternating passes reach a good part of that
    assert rep.targets_before == len(arc) and rep.targets_after == len(out)
    assert len(arc) / len(out) > 6
    dev = _dist_to_polyline(arc, out.xyz_m)
    assert dev.max() <= 0.02e-3 + 1e-12
    assert rep.max_path_dev_mm == pytest.approx(dev.max() * 1e3, rel=1e-6)
    assert np.array_equal(out.xyz_m[[0, -1]], arc[[0, -1]])       # run ends stay
    assert np.allclose(_filament(out), _filament(tr), rtol=1e-12)  # the filament is exact
    # a tighter tolerance keeps more targets
    out2, _ = reduce_points(tr, ReduceOptions(path_tol_mm=0.005, min_move_ms=0))
    assert len(out2) > len(out) and _dist_to_polyline(arc, out2.xyz_m).max() <= 0.005e-3 + 1e-12


def test_orientation_and_rate_changes_stop_the_merge():
    x = np.linspace(0, 0.02, 201)                     # a straight 20 mm line, 0.1 mm steps
    line = np.stack([x, np.zeros_like(x), np.zeros_like(x)], 1)
    # the tool axis leans along the line, quadratically (slerp cannot follow it exactly)
    lean = np.radians(10.0) * (x / 0.02) ** 2
    quats = np.stack([np.zeros_like(x), np.cos(lean / 2), np.zeros_like(x), np.sin(lean / 2)], 1)
    e = np.where(x > 0.01, 33.0 * 1.05, 33.0)        # 5 % more filament on the second half
    tr = _traj([line], quats=quats, e_rates=[e])
    out, rep = reduce_points(tr, ReduceOptions(min_move_ms=0))
    assert len(out) < len(tr) / 3
    # the tool axis the controller interpolates stays within 0.2 deg of every dropped point
    kept = out.source_row
    for a, b in zip(kept[:-1], kept[1:]):
        for j in range(a + 1, b):
            f = (x[j] - x[a]) / (x[b] - x[a])
            want = lean[a] + f * (lean[b] - lean[a])  # slerp about one axis is linear in angle
            assert abs(np.degrees(lean[j] - want)) <= 0.2 + 1e-9
    assert 0 < rep.max_orient_dev_deg <= 0.2
    # no merged move spans the rate step: where the richer half starts is a target
    assert np.flatnonzero(x > 0.01)[0] - 1 in set(kept.tolist())
    assert np.allclose(_filament(out), _filament(tr), rtol=1e-12)
    # without the lean and the step the whole line is one move
    flat, _ = reduce_points(_traj([line]), ReduceOptions(min_move_ms=0))
    assert len(flat) == 2


def test_no_move_shorter_than_the_minimum():
    """Zigzag infill: 10 mm lines joined by 0.45 mm connectors inside one run, and a run of
    collinear 0.1 mm steps. At 30 mm/s, 20 ms is 0.6 mm."""
    pts = []
    for i in range(6):
        xs = (0.0, 0.01) if i % 2 == 0 else (0.01, 0.0)
        pts += [[xs[0], i * 0.45e-3, 0], [xs[1], i * 0.45e-3, 0]]
    zig = np.array(pts)
    steps = np.stack([np.linspace(0, 0.005, 51), np.full(51, 0.01), np.zeros(51)], 1)
    tr = _traj([zig, steps])
    out, rep = reduce_points(tr, ReduceOptions())
    seg = np.r_[0, np.linalg.norm(np.diff(out.xyz_m, axis=0), axis=1)]
    ext = out.extrude
    # every extruding move lasts at least 20 ms at its (possibly lowered) feed
    assert np.all(seg[ext] / out.feed_m_s[ext] >= 0.02 - 1e-12)
    # the connectors keep their corners (no merge could stay within 0.02 mm) and are slowed
    assert rep.short_moves_slowed == 5
    assert np.allclose(out.feed_m_s[ext & (seg < 0.5e-3)], 0.45e-3 / 0.02)
    assert _dist_to_polyline(zig, out.xyz_m[out.run <= 0][:len(zig)]).max() <= 1e-12
    # the collinear steps merge into one move
    assert (out.run == 1).sum() == 1
    assert rep.max_path_dev_mm <= 0.02


def test_tiny_steps_and_points_on_the_spot_last_the_minimum_too():
    """A 0.03 mm connector between two lines (a corner no merge may cut) and a run whose only
    target is its start point (a dot of filament): at 30 mm/s and 20 ms they need 1.5 mm/s and
    the 1 um path the timing gives a zero-length move, below any fixed speed floor."""
    zig = np.array([[0.0, 0.0, 0], [0.01, 0.0, 0], [0.01, 0.03e-3, 0], [0.0, 0.03e-3, 0]])
    dot = np.array([[0.02, 0.0, 0], [0.02, 0.0, 0]])
    # a bead that starts with a zero-length move (the robot stands at its start point anyway)
    late = np.array([[0.03, 0.0, 0], [0.03, 0.0, 0], [0.04, 0.0, 0]])
    tr = _traj([zig, dot, late])
    feed = tr.feed_m_s.copy()
    feed[7] = 0.02                                 # at its own feed: it merges with nothing
    tr = Trajectory(**{**tr.__dict__, "feed_m_s": feed})
    out, rep = reduce_points(tr, ReduceOptions())
    seg = np.r_[0, np.linalg.norm(np.diff(out.xyz_m, axis=0), axis=1)]
    ext = out.extrude
    assert len(out) == len(tr)                     # nothing merges
    assert np.all(np.maximum(seg[ext], 1e-6) / out.feed_m_s[ext] >= 0.02 * (1 - 1e-12))
    assert out.feed_m_s[2] == pytest.approx(0.03e-3 / 0.02)
    assert out.feed_m_s[5] == pytest.approx(1e-6 / 0.02)
    assert out.feed_m_s[7] == pytest.approx(1e-6 / 0.02)
    assert rep.short_moves_slowed == 3 and rep.short_moves_under_minimum == 0


def test_a_step_shorter_than_the_tolerance_inside_a_bead_keeps_1_mm_s():
    """A 5 um step at another feed (so it merges with neither neighbour) between two lines of
    one bead: 20 ms would crawl at 0.25 mm/s, a standstill in the bead; it keeps
    path_tol / min_move = 1 mm/s, lasts 5 ms and is counted as under the minimum."""
    line = np.array([[0.0, 0, 0], [0.01, 0, 0], [0.010005, 0, 0], [0.01, 0.01, 0]])
    tr = _traj([line])
    feed = tr.feed_m_s.copy()
    feed[2] = 0.02
    tr = Trajectory(**{**tr.__dict__, "feed_m_s": feed})
    out, rep = reduce_points(tr, ReduceOptions())
    assert len(out) == len(tr)
    assert out.feed_m_s[2] == pytest.approx(0.02e-3 / 0.02)
    assert rep.short_moves_under_minimum == 1 and rep.short_moves_slowed == 1


def _gantry_fk(q):
    """A gantry robot for the refit: joints 1-3 are the TCP's x, y, z, the tool points down."""
    return q[:, :3].copy(), np.tile(DOWN, (q.shape[0], 1))


def test_a_curve_of_short_chords_is_refit_with_new_targets_that_hold_the_feed():
    """A 16 mm radius arc sliced into 1.05 mm chords at 60 mm/s: 17.5 ms a move. Dropping every
    other point would be 0.034 mm off the curve, so a subset of the points must slow every move
    to 20 ms; 1.2 mm chords through new points on the path stay 0.011 mm off and hold 60 mm/s."""
    R, step = 0.016, 1.05e-3
    ang = np.arange(0, 1.5 * np.pi, step / R)
    arc = np.stack([R * np.cos(ang), R * np.sin(ang), np.zeros_like(ang)], 1)
    tr = _traj([arc], feed=0.06)
    tr = Trajectory(**{**tr.__dict__, "q_rad": np.hstack((arc, np.zeros((len(arc), 3))))})
    plain, rep0 = reduce_points(tr)
    out, rep = reduce_points(tr, fk=_gantry_fk)
    assert len(plain) == len(tr) and rep0.short_moves_slowed == len(tr) - 1
    assert rep.refit_stretches >= 1 and len(out) < 0.9 * len(tr)
    # the new polyline and the arc's polyline stay within the tolerance of each other
    assert _dist_to_polyline(arc, out.xyz_m).max() <= 0.02e-3 + 1e-12
    assert _dist_to_polyline(out.xyz_m, arc).max() <= 0.02e-3 + 1e-12
    assert rep.max_path_dev_mm <= 0.02
    # joints and poses agree, run ends stay, the filament is exact, source rows stay distinct
    assert np.allclose(_gantry_fk(out.q_rad)[0], out.xyz_m, atol=1e-15)
    assert np.array_equal(out.xyz_m[[0, -1]], arc[[0, -1]])
    assert np.allclose(_filament(out), _filament(tr), rtol=1e-12)
    assert np.all(np.diff(out.source_row) > 0)
    # every move still lasts 20 ms at its feed; the run takes less time than slowed
    seg = np.r_[0, np.linalg.norm(np.diff(out.xyz_m, axis=0), axis=1)]
    seg0 = np.r_[0, np.linalg.norm(np.diff(plain.xyz_m, axis=0), axis=1)]
    assert np.all(seg[1:] / out.feed_m_s[1:] >= 0.02 * (1 - 1e-9))
    t, t0 = np.sum(seg[1:] / out.feed_m_s[1:]), np.sum(seg0[1:] / plain.feed_m_s[1:])
    assert t < 0.95 * t0
    assert t == pytest.approx(np.sum(seg0) / 0.06, rel=2e-3)      # the feed, no slowing
    assert np.all(out.feed_m_s[1:] >= 0.06 * 0.999)
    a, _ = reduce_points(tr, fk=_gantry_fk)
    assert np.array_equal(a.xyz_m, out.xyz_m) and np.array_equal(a.e_per_m, out.e_per_m)


def test_reduction_is_off_on_request_and_deterministic():
    R = 0.02
    ang = np.arange(0, np.pi / 2, 0.1e-3 / R)
    arc = np.stack([R * np.cos(ang), R * np.sin(ang), np.zeros_like(ang)], 1)
    tr = _traj([arc, arc + [0, 0, 0.0003]])
    same, rep = reduce_points(tr, ReduceOptions(enabled=False))
    assert len(same) == len(tr) and rep.targets_after == rep.targets_before
    assert np.array_equal(same.feed_m_s, tr.feed_m_s)
    a, _ = reduce_points(tr)
    b, _ = reduce_points(tr)
    assert np.array_equal(a.xyz_m, b.xyz_m) and np.array_equal(a.e_per_m, b.e_per_m)


def test_move_rate_statistics():
    t = np.array([0.0, 0.02, 0.04, 0.05, 0.15])
    tr = _traj([np.zeros((5, 3)) + np.arange(5)[:, None] * [1e-3, 0, 0]])
    stats = move_rate_stats(tr.with_timing(t_s=t))
    assert stats["all"]["moves"] == 4
    assert stats["all"]["moves_per_s_max"] == pytest.approx(100.0)
    assert stats["all"]["shortest_move_ms"] == pytest.approx(10.0)
    assert stats["all"]["moves_per_s_p50"] == pytest.approx(50.0)


def test_slerp_is_the_public_interpolation_both_stages_use():
    from planner import kinematics, reduce as red, timing
    from planner.kinematics import quat_to_matrix
    assert red.slerp is timing.slerp is kinematics.slerp
    ident = np.array([[1.0, 0, 0, 0]])
    quarter = np.array([[np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)]])      # 90 deg about z
    for q1 in (quarter, -quarter):                  # -q is the same rotation: the short arc
        q = timing.slerp(ident, q1, np.array([0.5]))
        x = quat_to_matrix(q[0])[:, 0]
        assert np.isclose(np.degrees(np.arctan2(x[1], x[0])), 45.0)
        assert np.isclose(np.linalg.norm(q), 1.0)
    # the ends are the ends, also for nearly equal orientations (no division by sin 0)
    near = np.array([[1.0, 1e-9, 0, 0]]) / np.linalg.norm([1.0, 1e-9])
    for f, want in ((0.0, ident), (1.0, near)):
        assert np.allclose(timing.slerp(ident, near, np.array([f])), want)


def test_a_step_shorter_than_the_tolerance_merges_whatever_its_filament_per_mm():
    """Slicers write 0.003-0.006 mm steps whose E (5 decimals) gives 8 % more per mm than the
    line they belong to: merged, their filament lands less than their own length away."""
    x = np.array([0.0, 0.004, 0.004006, 0.004009, 0.007])
    line = np.stack([x, np.zeros_like(x), np.zeros_like(x)], 1)
    e = np.array([33.0, 33.0, 33.0 * 1.08, 33.0 * 1.08, 33.0])
    tr = _traj([line], e_rates=[e])
    out, rep = reduce_points(tr, ReduceOptions(min_move_ms=0))
    assert len(out) == 2 and np.allclose(_filament(out), _filament(tr), rtol=1e-12)
    # a step as long as the tolerance with that difference still stops the merge
    x2 = np.array([0.0, 0.004, 0.00403, 0.00406, 0.007])
    line2 = np.stack([x2, np.zeros_like(x2), np.zeros_like(x2)], 1)
    out2, _ = reduce_points(_traj([line2], e_rates=[e]), ReduceOptions(min_move_ms=0))
    assert len(out2) > 2


def _travel_leg(q_of_t, dt=0.009, n=60):
    """A timed run of 3 rows, a travel leg of n rows dt apart (joints q_of_t(t)), a run."""
    from planner.trajectory import Trajectory
    t = np.arange(n + 6) * dt
    M = t.size
    q = np.array([q_of_t(ti) for ti in t])
    ext = np.zeros(M, bool)
    ext[1:3] = ext[-2:] = True
    src = np.where(ext, np.arange(M), -1)
    src[0], src[-3] = 0, M - 3
    v = np.full(M, 0.3)
    v[[0, 2, M - 3, M - 1]] = 0.0      # the robot stands at the run ends and the start point
    xyz = np.stack([t * 0.3, np.zeros(M), np.zeros(M)], 1)
    return Trajectory(xyz_m=xyz, quat_wxyz=np.tile(DOWN, (M, 1)), normal=np.tile([0, 0, 1.0], (M, 1)),
                      tilt_deg=np.zeros(M), q_rad=q, extrude=ext, layer=np.zeros(M, np.int32),
                      run=np.where(ext, 0, -1).astype(np.int32), feed_m_s=np.full(M, 0.3),
                      e_per_m=np.where(ext, 33.0, 0.0), source_row=src, branch=np.zeros(M, np.int8),
                      unreachable=np.zeros(M, np.int8), t_s=t, v_m_s=v,
                      e_rate_mm_s=np.where(ext, 10.0, 0.0))


def test_travel_samples_are_thinned_to_the_shortest_move_where_the_joints_allow():
    from planner.reduce import TRAVEL_JOINT_TOL_RAD, thin_travel
    straight = _travel_leg(lambda t: np.full(6, 0.1) + 2.0 * t)        # a line in joint space
    out, kept = thin_travel(straight, 0.02)
    dt = np.diff(out.t_s)
    travel = (out.source_row[1:] < 0) | (out.source_row[:-1] < 0)
    assert len(out) < len(straight) / 2
    assert dt[travel].min() >= 0.02 - 1e-12
    # kept rows keep their times; run rows and the rows where the robot stands all stay
    assert np.array_equal(out.t_s, straight.t_s[kept])
    stays = (straight.source_row >= 0) | (straight.v_m_s == 0)
    assert np.all(np.isin(np.flatnonzero(stays), kept))
    # a curved joint path: every dropped row stays within the tolerance of the straight joint
    # interpolation between its kept neighbours (by time), so some short moves remain
    curved = _travel_leg(lambda t: np.full(6, 0.1) + 40.0 * t ** 2)
    out2, kept2 = thin_travel(curved, 0.02)
    t, q = curved.t_s, curved.q_rad
    for j in np.setdiff1d(np.arange(len(curved)), kept2):
        a, b = kept2[kept2 < j].max(), kept2[kept2 > j].min()
        f = (t[j] - t[a]) / (t[b] - t[a])
        assert np.abs(q[j] - q[a] - f * (q[b] - q[a])).max() <= TRAVEL_JOINT_TOL_RAD + 1e-15
    assert len(kept2) > len(kept)
    assert thin_travel(straight, 0.0)[0] is straight
    # a G4's waits (`dwell_s`) go with their rows
    waits = replace(straight, dwell_s=np.where(np.arange(len(straight)) == 2, 0.5, 0.0))
    out3, kept3 = thin_travel(waits, 0.02)
    assert len(out3.dwell_s) == len(out3) and np.array_equal(out3.dwell_s, waits.dwell_s[kept3])


def test_travel_samples_turn_no_more_than_the_wrist_in_the_shortest_move():
    from planner.cell import load_cell
    from planner.pipeline import PlanOptions, timing_setup
    cell = load_cell(None)
    _, travel = timing_setup(cell, PlanOptions())
    wrist = np.degrees(cell.robot.vel_rad_s[3:5]).max() * cell.vel_scale
    assert travel.travel_step_deg == pytest.approx(max(3.0, wrist * 0.02))
    _, off = timing_setup(cell, PlanOptions(reduce=ReduceOptions(enabled=False)))
    assert off.travel_step_deg == 3.0 and off.min_move_s == 0.0


def test_a_looser_rate_tolerance_merges_across_rate_changes_it_allows():
    """Filament per mm alternating by 3 % every 1 mm (an S4 / Open5x bead): at the default 1 %
    every change is a target; `--rate-tol 0.05` merges the line into one move, with the
    filament exact and every segment within 5 % of its move's rate."""
    from planner.cli import build_parser, plan_options
    x = np.linspace(0, 0.02, 201)
    line = np.stack([x, np.zeros_like(x), np.zeros_like(x)], 1)
    e = np.where((np.arange(x.size) // 10) % 2 == 1, 33.0 * 1.03, 33.0)
    tr = _traj([line], e_rates=[e])
    tight, rep_t = reduce_points(tr, ReduceOptions(min_move_ms=0))
    assert len(tight) >= 20
    args = build_parser().parse_args(["plan", "x.gcode", "--rate-tol", "0.05"])
    opts = plan_options(args).reduce
    assert opts.rate_tol == 0.05
    loose, rep = reduce_points(tr, replace(opts, min_move_ms=0))
    assert len(loose) == 2 and 0.01 < rep.max_rate_dev <= 0.05
    assert np.allclose(_filament(loose), _filament(tr), rtol=1e-12)
    with pytest.raises(InputError, match="--rate-tol"):
        ReduceOptions(rate_tol=-0.1).validate()


def _covering_rates(orig, e_orig, out):
    """Filament per mm of every original segment against each written move it overlaps, by
    arc position along the original path (the written vertices' arc positions come from their
    nearest point on the original path)."""
    seg = np.linalg.norm(np.diff(orig, axis=0), axis=1)
    cs = np.r_[0, np.cumsum(seg)]
    # arc position of each written vertex: its projection on the nearest original segment
    a, d = orig[:-1], np.diff(orig, axis=0)
    v = out.xyz_m
    t = np.clip(np.einsum("pkj,kj->pk", v[:, None] - a[None], d) / np.einsum("kj,kj->k", d, d),
                0, 1)
    dist = np.linalg.norm(v[:, None] - (a[None] + t[..., None] * d[None]), axis=2)
    k = dist.argmin(axis=1)
    s = cs[k] + t[np.arange(len(v)), k] * seg[k]
    rel = []
    for i in range(1, len(v)):
        for j in np.flatnonzero((cs[1:] > s[i - 1] + 1e-12) & (cs[:-1] < s[i] - 1e-12)):
            if seg[j] >= 0.02e-3:
                rel.append(abs(e_orig[j + 1] - out.e_per_m[i]) / abs(out.e_per_m[i]))
    return np.array(rel)


def test_a_curve_too_tight_for_targets_on_it_is_fit_with_vertices_off_the_path():
    """A 2.7 mm radius curve sliced into 0.43 mm chords at 40 mm/s (10.75 ms a move), its points
    wandering 4 um: a 20 ms move is 0.8 mm, and a chord with both ends on the curve stays within
    0.02 mm only up to sqrt(8 r tol) = 0.66 mm, so targets on the path must slow the curve. A
    polyline through the middle of the points' band (vertices outside the curve, chords'
    middles inside) may be 4 sqrt(r tol) = 0.93 mm: the fit's moves hold the feed. Checked
    independently: every original point within the tolerance of the written polyline, every
    written vertex within it of the original one, filament exact and per mm within 1 %."""
    R, step = 2.7e-3, 0.43e-3
    ang = np.arange(0, 1.2 * np.pi, step / R)
    arc = np.stack([R * np.cos(ang), R * np.sin(ang), np.zeros_like(ang)], 1)
    rng = np.random.default_rng(7)
    arc[1:-1, :2] += rng.uniform(-4e-6, 4e-6, (len(arc) - 2, 2))
    tr = _traj([arc], feed=0.04)
    tr = Trajectory(**{**tr.__dict__, "q_rad": np.hstack((arc, np.zeros((len(arc), 3))))})
    plain, rep0 = reduce_points(tr)
    out, rep = reduce_points(tr, fk=_gantry_fk)
    seg = np.r_[0, np.linalg.norm(np.diff(out.xyz_m, axis=0), axis=1)]
    seg0 = np.r_[0, np.linalg.norm(np.diff(plain.xyz_m, axis=0), axis=1)]
    # on the path the curve stays slowed; off it, every move but near the ends lasts 20 ms
    assert rep0.short_moves_slowed > 0.8 * (len(plain) - 1)
    assert rep.refit_stretches >= 1
    # slowed: at most the moves next to the run's ends, which stay on the path
    assert rep.short_moves_slowed <= 3
    t, t0 = np.sum(seg[1:] / out.feed_m_s[1:]), np.sum(seg0[1:] / plain.feed_m_s[1:])
    t_feed = np.sum(np.linalg.norm(np.diff(arc, axis=0), axis=1)) / 0.04
    assert t - t_feed < 0.2 * (t0 - t_feed)
    # the vertices are off the path: farther than the on-path refit would put them
    assert _dist_to_polyline(out.xyz_m, arc).max() > 0.005e-3
    # the written path: every original point within the tolerance of it and every vertex
    # within it of the original path; the report's deviation is the larger of the two
    d_pts = _dist_to_polyline(arc, out.xyz_m).max()
    d_vtx = _dist_to_polyline(out.xyz_m, arc).max()
    assert d_pts <= 0.02e-3 + 1e-12 and d_vtx <= 0.02e-3 + 1e-12
    assert rep.max_path_dev_mm == pytest.approx(max(d_pts, d_vtx) * 1e3, abs=1e-6)
    # joints and poses agree, run ends stay, the filament is exact and per mm within 1 %
    assert np.allclose(_gantry_fk(out.q_rad)[0], out.xyz_m, atol=1e-12)
    assert np.array_equal(out.xyz_m[[0, -1]], arc[[0, -1]])
    assert np.allclose(_filament(out), _filament(tr), rtol=1e-12)
    assert _covering_rates(arc, tr.e_per_m, out).max() <= 0.01 + 1e-9
    assert np.all(np.diff(out.source_row) > 0)


def test_off_path_vertices_get_the_joints_of_their_pose_on_a_six_axis_robot():
    """The joints of a vertex off the path: Newton on the forward kinematics from the joints
    interpolated on the path; the pose they give is the vertex to nanometres."""
    from planner.pipeline import load_cell, tcp_fk
    from planner.refit import _pose_ik, _rot_err
    cell = load_cell(None)
    fk = lambda q: tcp_fk(cell, q)  # noqa: E731
    rng = np.random.default_rng(3)
    q0 = np.array([0.1, 0.3, 0.2, 0.05, 0.9, -0.2]) + rng.uniform(-0.05, 0.05, (50, 6))
    x0, r0 = fk(q0)
    want = x0 + rng.uniform(-2e-5, 2e-5, x0.shape)          # 0.02 mm off
    q = _pose_ik(fk, q0, want, r0)
    x, r = fk(q)
    assert np.abs(x - want).max() < 1e-9
    assert np.abs(_rot_err(r, r0)).max() < 1e-9
    assert np.abs(q - q0).max() < 1e-3


def test_a_slowed_move_that_takes_longer_than_the_minimum_gets_a_higher_cap():
    """The second timing pass: a move the reduction capped to last 20 ms that the timed plan
    takes 30 ms over (it accelerates into it below the cap) gets its cap raised by 30 / 20,
    never above the G-code's feed for it; a move it then makes too fast gets its cap back."""
    from planner.reduce import slowed_move_caps, undo_too_fast
    x = np.array([0.0, 10.0, 10.4, 10.8, 20.0]) * 1e-3       # 0.4 mm moves between lines
    pts = np.stack([x, np.zeros_like(x), np.zeros_like(x)], 1)
    full = _traj([pts], feed=0.05)
    feed = np.array([0.05, 0.05, 0.02, 0.02, 0.05])            # 0.4 mm / 20 ms = 20 mm/s
    untimed = Trajectory(**{**full.__dict__, "feed_m_s": feed})
    full = Trajectory(**{**full.__dict__, "feed_m_s": np.array([0.05, 0.05, 0.05, 0.025, 0.05])})
    t = np.cumsum([0.0, 0.2, 0.030, 0.0203, 0.184])
    timed = Trajectory(**{**untimed.__dict__, "t_s": t, "v_m_s": np.zeros(5),
                          "e_rate_mm_s": np.zeros(5)})
    raised = slowed_move_caps(untimed, timed, full, 0.02)
    # the 30 ms move: 20 mm/s x 1.5; the 20.3 ms one is within the 2 % slack and stays; lines
    # (not capped) stay
    assert raised[2] == pytest.approx(0.03) and raised[3] == 0.02
    assert np.array_equal(raised[[0, 1, 4]], feed[[0, 1, 4]])
    # the G-code's feed bounds the raise
    slow_full = Trajectory(**{**full.__dict__, "feed_m_s": np.array([0.05, 0.05, 0.024, 0.05,
                                                                      0.05])})
    assert slowed_move_caps(untimed, timed, slow_full, 0.02)[2] == pytest.approx(0.024)
    # after the pass the raised move lasts 18 ms: its cap goes back
    t2 = np.cumsum([0.0, 0.2, 0.018, 0.0203, 0.184])
    timed2 = Trajectory(**{**timed.__dict__, "t_s": t2})
    back = undo_too_fast(untimed, timed2, raised, feed, 0.02)
    assert np.array_equal(back, feed)
    # nothing to gain: None
    t3 = np.cumsum([0.0, 0.2, 0.020, 0.020, 0.184])
    assert slowed_move_caps(untimed, Trajectory(**{**timed.__dict__, "t_s": t3}), full,
                            0.02) is None


def test_the_chord_fit_read_from_the_end_gives_its_vertices_in_path_order():
    """The fit runs from a chain's start and from its end (the chain's ends sit on the path and
    cost the moves next to them length: which end starts matters); read backwards, its
    vertices come back in path order at their own arc positions."""
    from planner.reduce import _Path
    from planner.refit import _chord_fit
    R, step = 2.7e-3, 0.43e-3
    ang = np.arange(0, 1.2 * np.pi, step / R)
    arc = np.stack([R * np.cos(ang), R * np.sin(ang), np.zeros_like(ang)], 1)
    p = _Path(_traj([arc], feed=0.04), short_m=0.02e-3)
    cs = np.cumsum(p.seg)
    ia, ib = np.array([0]), np.array([len(arc) - 1])
    for backwards in (False, True):
        n, g, xyz = _chord_fit(p, cs, ia, ib, 0.02e-3, np.radians(0.2), 0.01, 1e-5, 0,
                               backwards)
        assert n[0] >= 2 and g.size == n[0] - 1
        assert np.all(np.diff(g) > 0) and g[0] > 0 and g[-1] < cs[-1]
        # each vertex within the tolerance of the path at its own arc position
        on = np.stack([np.interp(g, cs, arc[:, k]) for k in range(3)], 1)
        assert np.linalg.norm(xyz - on, axis=1).max() <= 0.02e-3
        # and off it: the curve is fit through the middle of its band
        assert np.linalg.norm(xyz - on, axis=1).max() > 0.005e-3


def test_the_refit_time_estimate_sees_the_joints_corner_as_the_timing_stage_does():
    """The refit chooses between polylines by their estimated time (`polyline_time`): at a
    vertex where the joints turn the blend's joint acceleration bounds the speed, which the
    length over the feed does not show. On a gantry (joints = TCP x, y, z) an L of two 10 mm
    moves at 100 mm/s: the estimate comes within 10 % of the timing stage's plan and below it,
    and well above the 0.2 s at the feed."""
    from planner.refit import MoveLimits, polyline_time
    from planner.timing import TimingLimits, time_trajectory
    pts = np.array([[0.0, 0, 0], [10e-3, 0, 0], [10e-3, 10e-3, 0]])
    tr = _traj([pts], feed=0.1)
    q = np.hstack((pts, np.zeros((3, 3))))
    tr = Trajectory(**{**tr.__dict__, "q_rad": q})
    vel, acc = np.full(6, 1.0), np.full(6, 1.0)
    timed, rep = time_trajectory(tr, TimingLimits(vel_rad_s=vel, acc_rad_s2=acc,
                                                  tcp_acc_m_s2=2.0))
    lim = MoveLimits(vel, acc, 2.0, 1e-3)
    nan = (np.full((1, 6), np.nan), np.full((1, 3), np.nan))      # stands at both ends
    est = polyline_time(q, pts, np.array([0]), np.array([2]), np.full(2, 0.1), nan, nan, lim,
                        0.02)[0]
    assert est == pytest.approx(rep.cycle_s, rel=0.1) and est <= rep.cycle_s
    assert est > 0.2 * 1.2
    # straight on, the same two moves take the trapezoid's time at the joints' 1 m/s^2 (below
    # the TCP's 2): 0.1 s up, 0.1 s down, the rest at 100 mm/s
    line = np.array([[0.0, 0, 0], [10e-3, 0, 0], [20e-3, 0, 0]])
    ql = np.hstack((line, np.zeros((3, 3))))
    t_line = polyline_time(ql, line, np.array([0]), np.array([2]), np.full(2, 0.1), nan, nan,
                           MoveLimits(vel, acc, 2.0, 1e-3), 0.02)[0]
    assert t_line == pytest.approx(0.2 + (20e-3 - 2 * 0.1 ** 2 / 2) / 0.1)


def test_a_slowed_move_dips_in_its_middle_and_its_neighbours_keep_their_speed():
    """A 0.4 mm move between two 10 mm lines at 50 mm/s that cannot merge (its filament per mm
    differs) is slowed to last 20 ms: its mean speed 20 mm/s. Entering and leaving it at
    20 + a 20 ms / 4 = 30 mm/s (a = 2 m/s^2) and dipping to 10 mm/s in its middle it still
    takes 20 ms in the timed plan, the lines brake to 30 mm/s instead of 20 and the run takes
    less time than with the cap on the whole move."""
    from planner.refit import MoveLimits
    from planner.timing import TimingLimits, time_trajectory
    x = np.array([0.0, 10.0, 10.4, 20.4]) * 1e-3
    pts = np.stack([x, np.zeros(4), np.zeros(4)], 1)
    tr = _traj([pts], feed=0.05, e_rates=[np.array([33.0, 33.0, 40.0, 33.0])])
    tr = Trajectory(**{**tr.__dict__, "q_rad": np.hstack((pts, np.zeros((4, 3))))})
    vel, acc = np.full(6, 1.0), np.full(6, 10.0)
    out, rep = reduce_points(tr, fk=_gantry_fk, motion=MoveLimits(vel, acc, 2.0, 1e-3))
    assert len(out) == 4 and rep.short_moves_slowed == 1
    assert out.feed_m_s[2] == pytest.approx(0.02)
    assert out.feed_end_m_s[2] == pytest.approx(0.03)
    assert out.feed_end_m_s[[1, 3]].max() == 0.0
    lim = TimingLimits(vel_rad_s=vel, acc_rad_s2=acc, tcp_acc_m_s2=2.0)
    dip, r_dip = time_trajectory(out, lim)
    flat, r_flat = time_trajectory(replace(out, feed_end_m_s=None), lim)
    assert dip.t_s[2] - dip.t_s[1] >= 0.02 * (1 - 1e-6)
    assert flat.t_s[2] - flat.t_s[1] >= 0.02 * (1 - 1e-6)
    assert dip.v_m_s[1] == pytest.approx(0.03, rel=1e-3)
    assert flat.v_m_s[1] == pytest.approx(0.02, rel=1e-3)
    # braking from 50 to 30 mm/s and back instead of to 20: (30^2 - 20^2) / 50 / a less path
    # under the feed on each side, about 4 ms saved
    assert r_flat.cycle_s - r_dip.cycle_s > 0.003


def test_the_search_over_vertex_places_fits_a_noisy_curve_with_fewer_short_moves():
    """A curve like the Cura print's: radius 3.2 mm, 0.55 mm chords, points wandering 4 um off
    it; at 50 mm/s a 20 ms move needs 1.0 mm, more than any polyline within 0.02 mm allows
    there (1.0 mm with vertices 0.019 mm outside), so the fewest moves win. The shortest-path
    fit over vertex places (`fit_chains_dp`) takes fewer moves than the greedy fit from the
    start (17 against 18: the greedy's 0.83 mm chords against 0.9 mm) and loses less time to
    the minimum, every original point within the tolerance of its polyline and every vertex
    within it of the original path."""
    from planner.reduce import _Path
    from planner.refit import _chord_fit
    R, step, tol, need = 3.2e-3, 0.55e-3, 0.02e-3, 1.0e-3
    ang = np.arange(0, 1.5 * np.pi, step / R)
    rng = np.random.default_rng(7)
    rad = R + rng.uniform(-4e-6, 4e-6, ang.size)
    arc = np.stack([rad * np.cos(ang), rad * np.sin(ang), np.zeros_like(ang)], 1)
    p = _Path(_traj([arc], feed=0.05), short_m=tol)
    cs = np.cumsum(p.seg)
    ia, ib = np.array([0]), np.array([len(arc) - 1])

    def lost(n, xyz):
        v = np.vstack((arc[0], xyz, arc[-1]))
        chord = np.linalg.norm(np.diff(v, axis=0), axis=1)
        assert chord.size == n[0]
        assert _dist_to_polyline(arc, v).max() <= tol * (1 + 1e-9)
        assert _dist_to_polyline(v, arc).max() <= tol * (1 + 1e-9)
        return np.maximum(0.0, 0.02 - chord / 0.05).sum()
    n_g, _, x_g = _chord_fit(p, cs, ia, ib, tol, np.radians(0.2), 0.01, 1e-5, 0)
    n_d, g_d, x_d = _chord_fit(p, cs, ia, ib, tol, np.radians(0.2), 0.01, 1e-5, -1,
                               need_m=np.array([need]))
    assert n_d[0] > 0 and np.all(np.diff(g_d) > 0)
    assert n_d[0] < n_g[0]
    assert lost(n_d, x_d) < 0.8 * lost(n_g, x_g)
