"""Orientation that the robot can follow at speed: the tool axis turns at an even rate along the
path, the wrist stays bent where the axis turns, and consecutive runs keep their wrist turn."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from planner.cell import load_cell
from planner.gcode import read_gcode
from planner.normals import NormalOptions, estimate_normals
from planner.orient import OrientOptions, plan_orientation
from planner.orient.axis import arc_steps_mm, smooth_along_runs
from planner.orient.spin import continue_runs
from planner.pipeline import PlanOptions, timing_setup
from planner.timing import time_trajectory

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "gcode"


def _dense_minimiser(v, ds, group, L, C, min_step=1e-3):
    """The same energy as smooth_along_runs, assembled as a dense matrix (reference)."""
    n = len(v)
    same = np.r_[False, group[1:] == group[:-1]]
    step = np.maximum(ds, min_step)
    half = 0.5 * np.where(same, step, 0.0)
    w = half.copy()
    w[:-1] += half[1:]
    w = np.maximum(w, min_step)
    M = np.diag(w)
    for i in range(1, n):
        if same[i]:
            g = np.zeros(n)
            g[i], g[i - 1] = 1.0, -1.0
            M += L ** 2 / step[i] * np.outer(g, g)
    h = np.maximum(ds, min_step)
    for i in range(1, n - 1):
        if same[i] and same[i + 1]:
            hm = 0.5 * (h[i] + h[i + 1])
            g = np.zeros(n)
            g[i - 1], g[i + 1] = 1 / (h[i] * hm), 1 / (h[i + 1] * hm)
            g[i] = -g[i - 1] - g[i + 1]
            M += C ** 4 * hm * np.outer(g, g)
    return np.linalg.solve(M, w[:, None] * v)


def test_turn_rate_smoothing_solves_its_energy_and_keeps_a_steady_turn():
    rng = np.random.default_rng(7)
    n = 60
    ds = rng.uniform(0.1, 1.5, n)
    group = np.repeat([0, 1, 2], [25, 2, 33])
    ds[[0, 25, 27]] = 0.0
    v = rng.normal(size=(n, 2))
    got = smooth_along_runs(v, ds, group, 1.3, curve_mm=2.0)
    assert np.abs(got - _dense_minimiser(v, ds, group, 1.3, 2.0)).max() < 1e-9
    # a steady turn (tilt vector linear in arc length) is left exactly as it is, even unevenly
    # sampled; first-order smoothing alone also keeps it, the point is the wobble below
    steps = rng.uniform(0.2, 1.0, 199)
    steps[[50, 120]] = 0.006                            # the fork writes micro-moves like these
    s = np.cumsum(np.r_[0.0, steps])
    xyz = np.stack([s, np.zeros_like(s), np.zeros_like(s)], 1)
    g0 = np.zeros(len(s), int)
    steady = np.stack([0.01 * s, -0.004 * s], 1)
    assert np.abs(smooth_along_runs(steady, arc_steps_mm(xyz, g0), g0, 0.0, curve_mm=3.0)
                  - steady).max() < 1e-9
    # a wobble on top of the turn: the turn-rate term takes out far more of the rate changes than
    # the same deviation budget spent on first-order smoothing
    wob = steady + 0.002 * np.sin(s / 0.7)[:, None]
    ds0 = arc_steps_mm(xyz, g0)

    def rate_change(p):
        r = np.diff(p[20:-20, 0]) / np.diff(s[20:-20])
        return np.abs(np.diff(r)).max()

    curved = smooth_along_runs(wob, ds0, g0, 0.0, curve_mm=2.0)
    first = smooth_along_runs(wob, ds0, g0, 1.0)
    dev_c = np.abs(curved - steady)[20:-20].max()
    dev_f = np.abs(first - steady)[20:-20].max()
    assert dev_c <= dev_f * 1.05           # not further from the steady turn than first-order
    assert rate_change(curved) < 0.25 * rate_change(first)


def test_runs_keep_their_wrist_turn_unless_a_limit_is_near():
    lower = np.radians([-180, -90, -180, -400, -125, -400.0])
    upper = -lower
    upper[1], upper[2], upper[4] = np.radians([150, 75, 120])
    # three runs of two points; axis 4 sits near +-180 deg, centred separately it flips sign
    q = np.zeros((6, 6))
    q[:, 3] = np.radians([178, 179, -179, -178, 179, 178])
    group = np.repeat([0, 1, 2], 2)
    out = continue_runs(q, group, lower, upper, np.radians(15.0))
    assert np.degrees(np.abs(np.diff(out[:, 3]))).max() < 3.0
    assert np.allclose(out[:, [0, 1, 2, 4, 5]], 0.0)
    # where the continued turn would run within 15 deg of the limit, the run keeps its own
    q2 = q.copy()
    q2[:, 3] = np.radians([390, 391, 32, 33, 34, 35])
    out2 = continue_runs(q2, group, lower, upper, np.radians(15.0))
    assert np.allclose(out2[2:, 3], q2[2:, 3])     # 392 + ... would exceed 385 (400 - 15)
    # a run that keeps its own turn is where the next one continues from, not where it would
    # have been (a reviewer's case: run 1 cannot take +360, run 2 could, but must not)
    q3 = np.zeros((6, 6))
    q3[:, 3] = np.radians([170, 170, -175, 30, -5, -5])
    lim3 = lower.copy(), upper.copy()
    lim3[0][3], lim3[1][3] = np.radians(-400), np.radians(400)
    out3 = continue_runs(q3, group, lim3[0], lim3[1], np.radians(15.0))
    assert np.allclose(out3[:, 3], q3[:, 3])
    assert abs(np.degrees(out3[4, 3] - out3[3, 3])) < 40


@pytest.fixture(scope="module")
def willow():
    path = DATA / "public" / "CE3V3SE_willow_CURVED.gcode"
    if not path.exists():
        pytest.skip(f"{path} not present")
    tp = read_gcode(path)
    return tp, estimate_normals(tp, NormalOptions())


def _timed(tp, nr, opts: OrientOptions):
    cell = load_cell()
    traj, orep = plan_orientation(tp, nr, cell, opts)
    lim, travel = timing_setup(cell, PlanOptions())
    timed, trep = time_trajectory(traj, lim, travel)
    return traj, orep, trep


def test_curved_print_holds_its_feed_because_the_wrist_need_not_whip(willow):
    """The Cura print on a curved bed: every layer tilts the tool, so the wrist follows the
    axis turning along the whole path. Measured with the default limits."""
    tp, nr = willow
    old = OrientOptions(curve_mm=0.0, wrist_weight=0.0)
    traj0, o0, t0 = _timed(tp, nr, old)
    traj1, o1, t1 = _timed(tp, nr, OrientOptions())
    # the defaults bend the wrist more where the axis turns ...
    q5_0 = np.degrees(np.abs(traj0.q_rad[traj0.extrude, 4]))
    q5_1 = np.degrees(np.abs(traj1.q_rad[traj1.extrude, 4]))
    assert np.median(q5_1) > np.median(q5_0) + 5.0
    # ... and the speed holds over much more of the path, sooner
    assert t1.within_tol_fraction >= t0.within_tol_fraction + 0.2
    assert t1.within_tol_fraction >= 0.8
    assert t1.cycle_s < t0.cycle_s
    # without giving up the orientation bars (issue 4) or adding wrist turns between runs
    assert o1.deviation_mean_deg <= 1.0 and o1.deviation_p95_deg <= 3.0
    assert o1.tilt_max_deg <= 40.0 + 1e-9 and o1.unreachable_count == 0
    assert t1.reconfigured_travels <= t0.reconfigured_travels


def test_planar_runs_keep_the_margin_only_spin(willow):
    """Where the tool axis does not turn (planar layers) the wrist term has no weight: the planner
    picks the same spins as without it."""
    path = DATA / "stock-slic3r" / "wing.gcode"
    if not path.exists():
        pytest.skip(f"{path} not present")
    tp = read_gcode(path)
    nr = estimate_normals(tp, NormalOptions())
    cell = load_cell()
    a, _ = plan_orientation(tp, nr, cell, OrientOptions(wrist_weight=0.0))
    b, _ = plan_orientation(tp, nr, cell, OrientOptions())
    assert np.array_equal(a.quat_wxyz, b.quat_wxyz)
