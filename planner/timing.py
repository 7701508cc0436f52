"""Timing: constant TCP speed on the extrusion runs (TOPP-RA), jerk-limited Cartesian travel between.

Extrusion runs. The path parameter s is the TCP arc length (m), so the TCP speed is s-dot and the
G-code feed is a plain bound on it. The joint path q(s) is the orient stage's joints joined by
straight pieces (what MoveL does between targets) with each corner rounded by a parabolic blend
of half-width min(blend_radius, half of either neighbouring segment): q' is continuous and q'' is
constant on every piece, so joint velocity and acceleration are defined everywhere and at dense
points the blend reproduces the curve's own q''. The grid holds the knots, the blend edges and
subdivisions of long pieces (<= grid_step).

The parameterisation is TOPP-RA (reachability analysis: a backward pass of controllable sets,
then a greedy forward pass) with the state x = s-dot^2 and control u = s-ddot constant on each grid
interval. The constraints are joint velocity (x bound), TCP speed = feed (x bound), TCP tangential
acceleration |u| <= a, and joint acceleration |q'(s) u + q''(s) x| <= A imposed at both ends of
every interval; on this path model the joint acceleration is affine in s inside an interval, so the
limits hold on the whole parameterised path, not only at the grid points. For this constraint
family each stage's 2-D LP has a closed form (Fourier-Motzkin on u), which lets the default solver
run all runs at once in numpy, cut into chunks whose boundary values are iterated to the exact
sequential fixed point. `solver="toppra"` runs the same constraints through toppra's seidel
solver run by run (the reference the tests compare against; its per-stage Python loop costs about
25 us per grid point, which is why it is not the default).

Chaining. A real controller flies through the short hop between two infill lines with a zone
instead of stopping, and with thousands of one-line runs the start/stop ramps alone would keep
the TCP off its feed. So a travel that is short (xy <= `chain_travel_m`), inside one layer, of
small height change, with no printed point near its straight segment standing above it (a fine
height map of what is printed so far), on one IK branch with a small joint change whose joint
straight line stays on the Cartesian one (FK of the midpoint), and that the joints can fly at the
next run's feed, is timed as a non-extruding segment of ONE motion with the runs on either side
(speed bound: the row's travel feed, capped by `chain_speed_m_s`). No rows are inserted: the next
run's start row is the segment's end. Its corners are blended like any other; only motion ends
start and end at rest. The extruder simply stops on a chained travel (e rate 0, no retract).

Travel. Between motions: retract while lifting straight up to a clearance above the highest
printed point near the travel, straight across at that height (tool orientation slerped), lower
straight down onto the next run's start while unretracting; a short (direct) travel is one
straight line. The path is sampled every `travel_step_m` / `travel_step_deg` and solved by IK on
the runs' branch. Each leg (lift, across, lower) is timed rest to rest by ruckig as a 1-DOF
jerk-limited profile s(t) of its arc length (the TCP moves on a straight line, so s-dot, s-ddot and
s-dddot are the TCP's speed, acceleration and jerk); the rows are placed at the times where s(t)
reaches them (the profile's cubic pieces inverted exactly). The profile's limits keep the rows'
finite-difference joint velocity and acceleration within the robot's: with d_i = dq/ds of the
segment arriving at row i, the mean speed over a segment is at most v and two neighbouring means
differ by at most a times the mean of the two durations, so
    |dq/dt| <= |d_i| v,   |d2q/dt2| <= |d_i + d_i+1| / 2 a + |kappa_i| v^2 (interior rows),
    |d2q/dt2| <= max(|d_i| a_prev, |d_i+1| a_next) (rows between legs, where the TCP stands),
kappa_i = (d_i+1 - d_i) / the mean of the two segment lengths. v is the travel feed (capped by
`travel_speed_m_s`), the joint velocity limit over |d| and sqrt(A / 2 |kappa|) (curvature takes at
most half of the acceleration budget); a is the TCP acceleration capped by the bounds above; the
jerk is `travel_jerk_m_s3` (default 10 per second times the TCP acceleration). The lift and the
lower take at least the retract time (ruckig's minimum duration). Not a joint-space move
between the lifted points: with an angled nozzle on a turning wrist its TCP swings centimetres
off the straight line, through the part and the bed. Travel rows (extrude False, run -1,
source_row -1) are the timed path at the sample times (poses from the caller's FK).

Reconfiguration. A travel without a continuous straight joint path (the two runs on different IK
branches, or tool spins so far apart that the slerped path needs a joint jump) is flown as a
robot does it: straight lift on the ending run's branch to a safe height, a jerk-limited
joint-space move (ruckig, 6 DOF synchronised, the joint velocity/acceleration limits and
`TimingLimits.jerk_rad_s3`, default 10 per second x the acceleration) to the next run's start
lifted to that height on ITS branch, straight lower. The move's rows are the profile at equal
times, so their finite differences are mean velocities and weighted mean accelerations: within
the limits. With a shortest move (`TravelSpec.min_move_s` > 0) the rows are just over that far
apart in time (at 500 mm/s of TCP speed, 5 mm apart would be a move every 10 ms), and what the
program drives between two rows (`MoveAbsJ`: the straight joint line) is checked along with the
profile, 40 points a row interval; without one, rows are <= 0.05 s and <= `travel_step_m` of TCP
path apart and the profile is checked at ten times the rows. The TCP follows no straight line, so
those points are checked against what is printed so far (within `radius_m`) + clearance and the
bed; where it dips the safe height goes up by the deficit + clearance and the
move is replanned, up to 100 mm above the part's top. Then other routes are searched: the tool
turned upright on the lift and lower (it swings least), a via configuration at the safe height
(above either end or their midpoint, several orientations and joint seeds), straight lifts up to
300 mm; only when none clears is the plan an InfeasiblePlan.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from .errors import InfeasiblePlan, InputError
# the controller's orientation interpolation, one for the travel legs, the reduction and the repair
from .kinematics import slerp
from .progress import Progress
from .trajectory import Trajectory

IkFn = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]
FkFn = Callable[[np.ndarray], "tuple[np.ndarray, np.ndarray]"]

DIP_CAUSES: tuple[str, ...] = (
    ("feed change",)
    + tuple(f"J{k + 1} velocity" for k in range(6))
    + tuple(f"J{k + 1} acceleration" for k in range(6))
    + ("TCP acceleration",)
)
CAUSE_FEED = 0
CAUSE_JOINT_VEL = 1      # + joint index
CAUSE_JOINT_ACC = 7      # + joint index
CAUSE_TCP_ACC = 13

SPEED_TOL = 0.02          # |v - feed| <= 2 % counts as holding the feed
_BIG = 1e30               # stands in for "no bound" (finite so that 0 * _BIG = 0)
_EPS_A = 1e-9             # |q'| below this is treated as zero in a joint acceleration slab
_MIN_SEG_M = 1e-6         # zero-length moves get this path length (a reorientation in place)
_MIN_MOVE_S = 1e-3        # shortest travel move
_MIN_RUN_INTERVALS = 4    # least grid intervals on a segment with an unblended end
_BLOCK_KNOTS = 25_000     # motions are timed in blocks of about this many knots (cache-sized)


@dataclass(frozen=True)
class TimingLimits:
    vel_rad_s: np.ndarray              # (6,) joint velocity limits
    acc_rad_s2: np.ndarray             # (6,) joint acceleration limits
    tcp_acc_m_s2: float = 2.0          # tangential TCP acceleration on extrusion runs
    jerk_rad_s3: np.ndarray | None = None  # (6,) joint jerk of reconfiguration moves; None: 10/s x acc
    speed_scale: float = 1.0           # multiplies every G-code feed
    vel_scale: float = 1.0             # multiplies the joint velocity limits (runs and travel)
    blend_speed_m_s: float = 0.0       # TCP speed at the start and end of every run
    feed_override_m_s: float | None = None  # one feed for all extrusion, instead of the G-code's
    grid_step_m: float = 0.5e-3        # longest TOPP-RA grid interval
    blend_radius_m: float = 1.0e-3     # largest half-width of a corner blend (like a zone)
    tight_blend_intervals: int = 4     # grid intervals per half of a blend that binds a joint
    # False: the feed bounds the speed along the programmed polyline (PART_traj.csv's points);
    # True: it bounds the TCP's speed on the rounded corner path, which the polyline speed then
    # exceeds inside corner blends (see _zone_factor)
    corner_path_speed: bool = False


@dataclass(frozen=True)
class TravelSpec:
    """What travel planning needs from the robot model, as callables (no dependency on kinematics.py).

    ik(xyz_m (K,3), quat_wxyz (K,4), q_near (K,6)) -> q (K,6): joints of TCP poses in the wobj
    frame, on the branch/turn nearest q_near; rows without a solution are NaN.
    fk(q (K,6)) -> (xyz_m (K,3), quat_wxyz (K,4)): TCP pose in the wobj frame.
    """
    ik: IkFn
    fk: FkFn
    clearance_m: float = 2.0e-3        # lift to this much above the highest printed point nearby
    radius_m: float = 10.0e-3          # "nearby": within this distance (xy) of the travel segment
    min_lift_travel_m: float = 1.0e-3  # shorter travels move directly, without lift or retract
    travel_step_m: float = 2.0e-3      # travel path points at most this far apart ...
    travel_step_deg: float = 3.0       # ... and this much tool turn apart
    travel_speed_m_s: float = 0.25     # cap on the G-code travel feed
    # TCP jerk along each travel leg (ruckig); None: 10 per second x TimingLimits.tcp_acc_m_s2
    travel_jerk_m_s3: float | None = None
    travel_max_dq_rad: float = np.radians(10.0)  # joint jump between travel points: no straight path
    retract_mm: float = 1.0            # filament pulled back during the lift, pushed during the lower
    retract_mm_s: float = 40.0
    # chaining: a short travel inside a layer that needs no lift is flown through as a
    # non-extruding segment of one motion with its neighbouring runs (no stop, no stop-and-go travel);
    # the extruder just stops on it (no retract). 0 turns chaining off.
    chain_travel_m: float = 5.0e-3     # longest chained travel (xy)
    chain_dz_m: float = 0.5e-3         # largest height change of a chained travel
    chain_radius_m: float = 0.5e-3     # printed points this close (xy) must not stand above it
    chain_z_tol_m: float = 0.05e-3     # ... by more than this (a flat nozzle tip on a slope does too)
    # a chained hop flies at print height: printed material it passes over (within this xy
    # distance of the hop, away from the hop's own ends) less than a bead height below it
    # would be smeared, so such a hop is lifted instead. 0 turns the test off
    chain_cross_m: float = 0.25e-3
    chain_bead_m: float = 0.1e-3       # half a typical layer: same-layer beads, not the layer below
    chain_max_dq_rad: float = np.radians(5.0)  # largest joint change across a chained travel
    chain_path_tol_m: float = 0.1e-3   # joint-interpolated midpoint this close to the straight line
    chain_speed_m_s: float = 0.2       # cap on the G-code travel feed on a chained travel
    # shortest move the controller is given: a chained travel's feed is capped so that it lasts
    # at least this long (a 0.5 mm hop at 200 mm/s would be a 2.5 ms instruction); 0: no cap
    min_move_s: float = 0.0
    # the program starts straight above its first point and ends straight above its last, this
    # high (halved where the IK has no path, down to 5 mm, else skipped); 0 turns it off
    approach_m: float = 50.0e-3
    # Toolpath rows (sorted) where the robot must stand: a run end the G-code retracts at, a
    # start point it primes at (planner/retract.py); travels from / to them are not chained
    stand_rows: np.ndarray | None = None
    # reconfiguration routes already searched in this plan, by their inputs: the second and third
    # timing passes (planner/pipeline.py) change feeds, not where a travel must go, and a hard
    # cell's routes cost seconds each pass. None: no memo
    memo: dict | None = field(default=None, compare=False, repr=False)


@dataclass(frozen=True)
class Dips:
    """Places inside a run where the TCP cannot hold its feed (struct of arrays, one entry a dip).

    Rows are rows of the returned Trajectory; s_m is the path position of the slowest point
    from the run's start; cause indexes DIP_CAUSES (the constraint active at the slowest point).
    """
    layer: np.ndarray
    run: np.ndarray
    start_row: np.ndarray
    end_row: np.ndarray
    s_m: np.ndarray
    length_m: np.ndarray
    min_speed_m_s: np.ndarray
    feed_m_s: np.ndarray
    cause: np.ndarray

    def __len__(self) -> int:
        return int(self.run.shape[0])

    def records(self, limit: int | None = None) -> list[dict]:
        n = len(self) if limit is None else min(limit, len(self))
        return [dict(layer=int(self.layer[i]), run=int(self.run[i]), start_row=int(self.start_row[i]),
                     end_row=int(self.end_row[i]), s_mm=float(self.s_m[i] * 1e3),
                     length_mm=float(self.length_m[i] * 1e3),
                     min_speed_mm_s=float(self.min_speed_m_s[i] * 1e3),
                     feed_mm_s=float(self.feed_m_s[i] * 1e3), cause=DIP_CAUSES[int(self.cause[i])])
                for i in range(n)]


@dataclass(frozen=True)
class SpeedProfile:
    """The TOPP-RA grid and its solution, for inspection and tests (all runs concatenated)."""
    s_m: np.ndarray            # (G,) path position from the run's start
    run: np.ndarray            # (G,) run index (0..R-1, order of appearance)
    t_s: np.ndarray            # (G,) time (trajectory clock)
    v_m_s: np.ndarray          # (G,) path speed s-dot (the TCP's on straight pieces)
    feed_m_s: np.ndarray       # (G,) commanded feed of the interval starting here
    dq_ds: np.ndarray          # (G, 6) q'(s)
    d2q_ds2: np.ndarray        # (G, 6) q'' on the interval starting here (constant on it)
    u_m_s2: np.ndarray         # (G,) s-ddot on the interval starting here (0 at a run's end)
    has_interval: np.ndarray   # (G,) bool: an interval of the same run starts here


@dataclass(frozen=True)
class TravelProfile:
    """The ruckig profiles of the travel legs (one entry a leg, rest to rest), for inspection and
    tests. Leg l runs from t0_s[l] (trajectory clock) over seven phases of durations phase_t_s[l]
    and constant jerk phase_j[l], starting at path position p[l, k], speed v[l, k] and
    acceleration a[l, k] (k = 0..6; k = 7 is the leg's end)."""
    travel: np.ndarray       # (L,) index of the (unchained) travel
    piece: np.ndarray        # (L,) 0 lift, 1 across, 2 lower, 3 joint-space reconfiguration
                             # (its own 6-DOF profile: here one standing phase of its duration)
    t0_s: np.ndarray         # (L,)
    length_m: np.ndarray     # (L,) arc length of the leg (zero-length moves: the 1 um floor)
    v_max_m_s: np.ndarray    # (L,) limits given to ruckig
    a_max_m_s2: np.ndarray
    j_max_m_s3: np.ndarray
    phase_t_s: np.ndarray    # (L, 7)
    phase_j: np.ndarray      # (L, 7)
    p: np.ndarray            # (L, 8)
    v: np.ndarray            # (L, 8)
    a: np.ndarray            # (L, 8)

    @property
    def duration_s(self) -> np.ndarray:
        return self.phase_t_s.sum(axis=1)


@dataclass(frozen=True)
class TimingReport:
    cycle_s: float
    extrusion_s: float
    travel_s: float
    extrusion_length_m: float
    within_tol_fraction: float     # of extrusion length with |v - feed| <= 2 % feed
    ramp_fraction: float           # of extrusion length in the start/end ramps of runs
    dip_fraction: float            # of extrusion length in dips
    max_speed_error: float         # max |v - feed| / feed outside ramps
    max_overspeed: float           # max (v - feed) / feed anywhere (should be ~0)
    dips: Dips
    lift_m: np.ndarray             # (R-1,) lift above the run's end point for each travel between
                                   # runs (0: direct or chained)
    travel_z_m: np.ndarray         # (R-1,) TCP height during each travel (chained: the higher end)
    grid_points: int
    dropped_rows: int              # input rows neither in a run nor a run's start point
    solver: str
    profile: SpeedProfile | None = field(default=None, repr=False)
    chained: np.ndarray | None = None  # (R-1,) bool: travel flown through inside one motion
    chained_s: float = 0.0             # time spent on chained travels (part of travel_s)
    travel_profile: TravelProfile | None = field(default=None, repr=False)  # with keep_profile
    # (R-1,) bool: travel reconfigured in joint space above a checked safe height (travel_z_m)
    reconfigured: np.ndarray | None = None
    approach_m: float = 0.0            # height of the approach from above onto the first point
    depart_m: float = 0.0              # ... and of the lift off the last (0: skipped or off)
    approach_s: float = 0.0            # their durations (part of travel_s)
    depart_s: float = 0.0
    notes: tuple[str, ...] = ()        # e.g. an approach lowered or skipped for want of IK
    # of extrusion length: corner zones where the TCP, on the rounded corner path, runs more than
    # 2 % slower than the planned speed although the plan holds the feed at that corner (see
    # _zone_slow_length); not part of within_tol_fraction, which is measured on the programmed path
    zone_slow_fraction: float = 0.0
    dwell_s: float = 0.0               # G4 waits standing still (in cycle_s; planner.dwell)

    @property
    def chained_travels(self) -> int:
        return int(self.chained.sum()) if self.chained is not None else 0

    @property
    def reconfigured_travels(self) -> int:
        return int(self.reconfigured.sum()) if self.reconfigured is not None else 0

    def summary(self) -> dict:
        return dict(cycle_s=self.cycle_s, extrusion_s=self.extrusion_s, travel_s=self.travel_s,
                    extrusion_length_mm=self.extrusion_length_m * 1e3,
                    speed_within_2pct_fraction=self.within_tol_fraction,
                    ramp_fraction=self.ramp_fraction, dip_fraction=self.dip_fraction,
                    max_speed_error=self.max_speed_error, dips=len(self.dips),
                    lift_max_mm=float(self.lift_m.max() * 1e3) if self.lift_m.size else 0.0,
                    travels=int(self.lift_m.size), chained_travels=self.chained_travels,
                    chained_s=self.chained_s, reconfigured_travels=self.reconfigured_travels,
                    reconfigure_z_max_mm=(float(self.travel_z_m[self.reconfigured].max() * 1e3)
                                          if self.reconfigured_travels else 0.0),
                    zone_slow_fraction=self.zone_slow_fraction,
                    grid_points=self.grid_points, dropped_rows=self.dropped_rows, solver=self.solver)


# ----------------------------------------------------------------------------------------------
# runs and the joint path model

@dataclass
class _Knots:
    rows: np.ndarray       # (K,) input rows: each run's start point then its extruding rows
    run: np.ndarray        # (K,) motion index 0..R-1 (runs chained across short travels share one)
    first: np.ndarray      # (K,) bool
    last: np.ndarray       # (K,) bool
    s: np.ndarray          # (K,) path position from the run start (with the zero-length floor)
    seg_len: np.ndarray    # (K,) real length of the arriving segment (0 on first knots)
    d: np.ndarray          # (K, 6) joint slope of the arriving segment
    w: np.ndarray          # (K,) blend half-width
    c: np.ndarray          # (K, 6) q'' inside the blend
    feed: np.ndarray       # (K,) feed of the arriving segment (m/s)
    ext: np.ndarray        # (K,) bool: the arriving segment extrudes (False: first or chained travel)
    cz: np.ndarray         # (K,) 1 - cos(turn of the TCP path) at a blended knot, else 0
    feed_end: np.ndarray   # (K,) speed the arriving segment may have at its ends (>= feed: a
    #                        slowed move whose feed is its mean speed, see _feed2_grid)


_KNOT_FIELDS = ("rows", "run", "first", "last", "s", "seg_len", "d", "w", "c", "feed", "ext", "cz",
                "feed_end")


def _find_runs(traj: Trajectory) -> tuple[np.ndarray, np.ndarray]:
    """First and last extruding row of each run, in row order."""
    ext = np.asarray(traj.extrude, dtype=bool)
    run = np.asarray(traj.run)
    idx = np.flatnonzero(ext)
    if idx.size == 0:
        return idx, idx
    brk = np.flatnonzero((np.diff(idx) != 1) | (run[idx[1:]] != run[idx[:-1]])) + 1
    firsts = idx[np.concatenate(([0], brk))]
    lasts = idx[np.concatenate((brk - 1, [idx.size - 1]))]
    if firsts[0] == 0:
        raise InputError("the first row extrudes: an extrusion run needs its start point before it")
    if np.any(ext[firsts - 1]):
        bad = int(firsts[np.flatnonzero(ext[firsts - 1])[0]])
        raise InputError(f"row {bad} starts a run right after another run's row: no start point")
    return firsts, lasts


def _run_rows(firsts: np.ndarray, lasts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Input rows of every run's knots (start point, then extruding rows), their run, run starts."""
    n_r = lasts - firsts + 2                       # knots per run (start point included)
    run = np.repeat(np.arange(firsts.size, dtype=np.int64), n_r)
    starts = np.concatenate(([0], np.cumsum(n_r)[:-1]))
    rows = np.arange(run.size) - starts[run] + firsts[run] - 1
    return rows, run, starts


def _knots(traj: Trajectory, firsts: np.ndarray, lasts: np.ndarray, lim: TimingLimits,
           chain: np.ndarray | None = None, chain_feed: np.ndarray | None = None) -> _Knots:
    """Knots of the motions: runs joined across the chained travels (chain (R-1,) bool), whose
    start point is reached by a non-extruding segment at speed bound chain_feed (R-1,)."""
    rows, run_of, starts = _run_rows(firsts, lasts)
    R = firsts.size
    chain = np.zeros(max(R - 1, 0), bool) if chain is None else np.asarray(chain, bool)
    new_motion = np.concatenate(([True], ~chain))
    motion = np.cumsum(new_motion) - 1
    run = motion[run_of]
    ends = np.concatenate((starts[1:], [run.size])) - 1
    first = np.zeros(run.size, bool)
    first[starts[new_motion]] = True
    last = np.zeros(run.size, bool)
    last[ends[np.concatenate((~chain, [True]))]] = True
    ext = np.ones(run.size, bool)
    ext[starts] = False
    starts = np.flatnonzero(first)                 # motion starts from here on

    xyz = traj.xyz_m[rows]
    q = np.asarray(traj.q_rad, float)[rows]
    if not np.all(np.isfinite(q)):
        bad = int(rows[np.flatnonzero(~np.all(np.isfinite(q), axis=1))[0]])
        raise InfeasiblePlan(f"row {bad}: no joint solution, cannot time the path", payload=[bad])
    seg = np.zeros(run.size)
    seg[1:] = np.linalg.norm(np.diff(xyz, axis=0), axis=1)
    seg[first] = 0.0
    plen = np.where(first, 0.0, np.maximum(seg, _MIN_SEG_M))
    cs = np.cumsum(plen)
    s = cs - cs[starts][run]
    d = np.zeros_like(q)
    d[1:] = np.diff(q, axis=0) / np.where(first[1:], 1.0, plen[1:])[:, None]
    d[first] = 0.0

    nxt_len = np.zeros(run.size)
    nxt_len[:-1] = plen[1:]
    interior = ~first & ~last
    w = np.where(interior, np.minimum(lim.blend_radius_m, 0.5 * np.minimum(plen, nxt_len)), 0.0)
    d_next = np.zeros_like(d)
    d_next[:-1] = d[1:]
    c = np.where(interior[:, None], (d_next - d) / np.where(w > 0, 2.0 * w, 1.0)[:, None], 0.0)

    if lim.feed_override_m_s is not None:
        feed = np.full(run.size, float(lim.feed_override_m_s))
    else:
        feed = np.asarray(traj.feed_m_s, float)[rows] * lim.speed_scale
    if chain.any():
        feed[~ext & ~first] = chain_feed[chain]   # the start knots of chained runs, in order
    feed = np.where(first, 0.0, feed)
    if np.any(~first & ~(feed > 0)):
        bad = int(rows[np.flatnonzero(~first & ~(feed > 0))[0]])
        err = InputError(f"extrusion feed is {feed[np.flatnonzero(~first & ~(feed > 0))[0]] * 6e4:g} "
                         f"mm/min (F0, or no F before the first extrusion): give the move a feed "
                         f"or plan with --speed (trajectory row {bad})")
        err.row = bad           # the caller maps it to its G-code line
        raise err
    # the TCP path's turn at each blended knot (the corner model's speed factor, _zone_factor)
    cz = np.zeros(run.size)
    blended = np.flatnonzero(w > 0)
    if blended.size:
        a = xyz[blended] - xyz[blended - 1]
        b = xyz[blended + 1] - xyz[blended]
        la, lb = np.linalg.norm(a, axis=1), np.linalg.norm(b, axis=1)
        ok = (la > _MIN_SEG_M) & (lb > _MIN_SEG_M)
        cos = np.einsum("ij,ij->i", a, b) / np.where(ok, la * lb, 1.0)
        cz[blended] = np.where(ok, 1.0 - np.clip(cos, -1.0, 1.0), 0.0)
    feed_end = feed
    if traj.feed_end_m_s is not None and lim.feed_override_m_s is None:
        fe = np.asarray(traj.feed_end_m_s, float)[rows] * lim.speed_scale
        feed_end = np.where(ext & (fe > feed) & (fe < 2.0 * feed), fe, feed)
    return _Knots(rows, run, first, last, s, seg, d, w, c, feed, ext, cz, feed_end)


@dataclass
class _Grid:
    s: np.ndarray          # (G,)
    run: np.ndarray        # (G,)
    seg: np.ndarray        # (G,) knot index of the segment the interval starting here belongs to
    qp: np.ndarray         # (G, 6) q'
    c: np.ndarray          # (G, 6) q'' of the interval starting here
    delta: np.ndarray      # (G,) length of the interval starting here (0 at run ends)
    has_iv: np.ndarray     # (G,) bool
    knot_g: np.ndarray     # (K,) grid index of every knot
    run_g0: np.ndarray     # (R,) first grid point of each run
    run_g1: np.ndarray     # (R,) last grid point of each run
    part: np.ndarray       # (G,) 0 blend from the previous knot, 1 straight, 2 blend to the next, 3 end


def _grid(k: _Knots, step: float, blend_iv: np.ndarray | None = None) -> _Grid:
    """blend_iv (K,): least intervals on each half of a knot's blend (default 1)."""
    segs = np.flatnonzero(~k.first)                 # knot index of each segment's end
    prev = segs - 1
    plen = k.s[segs] - k.s[prev]
    wa, wc = k.w[prev], k.w[segs]
    lens = np.stack([wa, plen - wa - wc, wc, np.zeros_like(wa)], axis=1)
    lens[:, 1] = np.maximum(lens[:, 1], 0.0)
    cnt = np.where(lens > 1e-9, np.ceil(lens / step - 1e-9), 0).astype(np.int64)
    if blend_iv is not None:
        cnt[:, 0] = np.where(lens[:, 0] > 1e-9, np.maximum(cnt[:, 0], blend_iv[prev]), 0)
        cnt[:, 2] = np.where(lens[:, 2] > 1e-9, np.maximum(cnt[:, 2], blend_iv[segs]), 0)
    cnt[:, 3] = k.last[segs].astype(np.int64)      # the run's final knot
    # a segment with an unblended end (a motion end, or next to a zero-length move where the
    # robot nearly stops) shorter than the grid step would be a single interval between two
    # (near) rest states, where the speed can never leave zero (dt ~ 1e8 s): give it a few
    # intervals to ramp up and down on
    mid = ((wa <= 0) | (wc <= 0)) & (lens[:, 1] > 1e-9)
    cnt[mid, 1] = np.maximum(cnt[mid, 1], _MIN_RUN_INTERVALS)
    pstart = np.stack([k.s[prev], k.s[prev] + wa, k.s[segs] - wc, k.s[segs]], axis=1)
    da, db = k.d[prev], k.d[segs]
    qp0 = np.stack([np.where((wa > 0)[:, None], 0.5 * (da + db), db), db, db, db], axis=1)
    slope = np.stack([k.c[prev], np.zeros_like(db), k.c[segs], np.zeros_like(db)], axis=1)

    cnt_f = cnt.ravel()
    P = cnt_f.size
    pid = np.repeat(np.arange(P), cnt_f)
    off = np.concatenate(([0], np.cumsum(cnt_f)[:-1]))
    kk = np.arange(pid.size) - off[pid]
    L = lens.ravel()[pid]
    tau = L * kk / np.maximum(cnt_f[pid], 1)
    s = pstart.reshape(P)[pid] + tau
    qp = qp0.reshape(P, 6)[pid] + slope.reshape(P, 6)[pid] * tau[:, None]
    cg = slope.reshape(P, 6)[pid].copy()
    seg_of_part = np.repeat(segs, 4)
    seg = seg_of_part[pid]
    run = k.run[seg]
    G = s.size
    has_iv = np.ones(G, bool)
    has_iv[-1] = False
    has_iv[:-1] = run[1:] == run[:-1]
    cg[~has_iv] = 0.0
    delta = np.zeros(G)
    delta[:-1] = np.where(has_iv[:-1], s[1:] - s[:-1], 0.0)

    # part A may be empty: the segment's first point is then part B's first
    first_nonempty = np.argmax(cnt > 0, axis=1)
    seg_first_g = off.reshape(-1, 4)[np.arange(segs.size), first_nonempty]
    knot_g = np.empty(k.rows.size, np.int64)
    knot_g[prev] = seg_first_g
    lastk = np.flatnonzero(k.last)
    knot_g[lastk] = off.reshape(-1, 4)[np.searchsorted(segs, lastk), 3]
    run_g0 = knot_g[k.first]
    run_g1 = knot_g[k.last]
    return _Grid(s, run, seg, qp, cg, delta, has_iv, knot_g, run_g0, run_g1, pid % 4)


def _zone_slow_length(k: _Knots, knot_v: np.ndarray) -> float:
    """Length of the corner blends where the rounded path runs more than SPEED_TOL slower than
    the path speed, at corners where the plan holds the feed (path speed statistics only).

    By the corner model of _zone_factor the TCP's speed is s-dot |dx/ds| with
    |dx/ds|^2 = 1 - 2 u (1 - u) (1 - cos turn): it stays above (1 - tol) except on a middle stretch
    of the blend of relative width sqrt(1 - 4 kappa), kappa = (1 - (1 - tol)^2) / (2 (1 - cos))."""
    inner = np.flatnonzero((k.w > 0) & k.ext & (k.cz > 0))
    inner = inner[k.ext[inner + 1]]                # blended knots are interior: inner + 1 exists
    if inner.size == 0:
        return 0.0
    kappa = (1.0 - (1.0 - SPEED_TOL) ** 2) / (2.0 * k.cz[inner])
    frac = np.where(kappa < 0.25, np.sqrt(np.clip(1.0 - 4.0 * kappa, 0.0, None)), 0.0)
    feed = np.minimum(k.feed[inner], k.feed[inner + 1])
    held = np.abs(knot_v[inner] - feed) <= SPEED_TOL * feed
    return float((2.0 * k.w[inner] * frac)[held].sum())


# ----------------------------------------------------------------------------------------------
# constraints of one stage: slabs |a u + b x| <= A  ->  u in [-r + m x, r + m x]

def _slabs(qpL, qpR, c, delta, acc, tcp_acc):
    """Slab coefficients (a, b, A) for TCP, joint accel at the interval's left and right end."""
    n = qpL.shape[0]
    a = np.empty((n, 13))
    b = np.empty((n, 13))
    a[:, 0] = 1.0
    b[:, 0] = 0.0
    a[:, 1:7] = qpL
    a[:, 7:13] = qpR + 2.0 * delta[:, None] * c
    b[:, 1:7] = c
    b[:, 7:13] = c
    A = np.concatenate(([tcp_acc], acc, acc))
    return a, b, A


def _pieces(qpL, qpR, c, delta, acc, tcp_acc):
    """r, m of every slab (disabled slabs: r = BIG, m = 0) and the x bound of the disabled ones."""
    a, b, A = _slabs(qpL, qpR, c, delta, acc, tcp_acc)
    absa = np.abs(a)
    ok = absa > _EPS_A
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(ok, A / absa, _BIG)
        m = np.where(ok, -b / np.where(ok, a, 1.0), 0.0)
        absb = np.abs(b)
        pure = np.where(~ok & (absb > 0), A / np.where(absb > 0, absb, 1.0), _BIG).min(axis=1)
    return r, m, pure


_PAIR_I, _PAIR_K = np.triu_indices(13, 1)


def _stage_caps(qpL, qpR, c, delta, acc, tcp_acc, xcap, want_arg=False):
    """Largest x for which the stage has a feasible u (u_min <= u_max, and x + 2 delta u_max >= 0)."""
    r, m, pure = _pieces(qpL, qpR, c, delta, acc, tcp_acc)
    cap = np.minimum(xcap, pure)
    n = r.shape[0]
    arg = np.full(n, -1, np.int64)
    # x + 2 delta u_max(x) >= 0 for the pieces with 1 + 2 delta m < 0
    alpha = 1.0 + 2.0 * delta[:, None] * m
    with np.errstate(divide="ignore", invalid="ignore"):
        y = np.where(alpha < 0, 2.0 * delta[:, None] * r / np.where(alpha < 0, -alpha, 1.0), _BIG)
    yarg = y.argmin(axis=1)
    ymin = y[np.arange(n), yarg]
    better = ymin < cap
    arg[better] = yarg[better]
    cap = np.minimum(cap, ymin)
    # pairs of slabs (Fourier-Motzkin): x <= (r_i + r_k) / |m_i - m_k|; only where the stage
    # is infeasible at the cap already found (all slab intervals must overlap at x = cap)
    xc = np.minimum(cap, _BIG * 1e-6)[:, None]
    need = np.flatnonzero((m * xc + r).min(axis=1) < (m * xc - r).max(axis=1))
    for lo in range(0, need.size, 50_000):
        sel = need[lo:lo + 50_000]
        rs, ms = r[sel], m[sel]
        dm = np.abs(ms[:, _PAIR_I] - ms[:, _PAIR_K])
        with np.errstate(divide="ignore", invalid="ignore"):
            pb = np.where(dm > 0, (rs[:, _PAIR_I] + rs[:, _PAIR_K]) / np.where(dm > 0, dm, 1.0), _BIG)
        parg = pb.argmin(axis=1)
        pmin = pb[np.arange(sel.size), parg]
        better = pmin < cap[sel]
        # attribute a pair to its joint slab with the steeper slope (the curvature-driven one)
        pi, pk = _PAIR_I[parg], _PAIR_K[parg]
        steeper = np.where(np.abs(ms[np.arange(sel.size), pi]) >= np.abs(ms[np.arange(sel.size), pk]),
                           pi, pk)
        steeper = np.where(pi == 0, pk, steeper)
        arg[sel[better]] = steeper[better]
        cap[sel] = np.minimum(cap[sel], pmin)
    return (cap, arg) if want_arg else cap


def _piece_cause(piece: np.ndarray) -> np.ndarray:
    """Slab index (0 TCP, 1..6 left joint, 7..12 right joint) -> DIP_CAUSES index."""
    j = np.where(piece >= 7, piece - 7, piece - 1)
    return np.where(piece == 0, CAUSE_TCP_ACC, CAUSE_JOINT_ACC + j).astype(np.int8)


# ----------------------------------------------------------------------------------------------
# the reachability solver, all runs at once

_AB_BLOCK = 1 << 17      # stages per block of _ab's temporaries (a dozen (n, 12) arrays)


def _ab(gr: _Grid, gl: np.ndarray, grr: np.ndarray, acc, tcp_acc,
        rows: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """alpha = 1 + 2 delta m and rho = 2 delta r of the 13 slabs of stages (left gl, right grr).

    A joint slab with |a| below _EPS_A is taken with a = _EPS_A: its pieces then reproduce the
    pure x bound A/|b| (already in the cap) instead of needing a mask. `rows` > len(gl) appends
    identity stages (alpha 1, rho 0). Computed in blocks: on a million-point path the
    temporaries of one pass over every stage were the plan's peak memory.
    """
    n = len(gl)
    rows = n if rows is None else rows
    alpha = np.empty((rows, 13))
    rho = np.empty((rows, 13))
    alpha[n:] = 1.0
    rho[n:] = 0.0
    acc2 = np.concatenate((acc, acc))
    for i0 in range(0, n, _AB_BLOCK):
        l, r = gl[i0:i0 + _AB_BLOCK], grr[i0:i0 + _AB_BLOCK]
        out = slice(i0, i0 + len(l))
        d2 = 2.0 * gr.delta[l][:, None]
        c = gr.c[l]
        a = np.concatenate((gr.qp[l], gr.qp[r] + d2 * c), axis=1)
        a = np.where(np.abs(a) < _EPS_A, _EPS_A, a)
        inv = 1.0 / a
        cc = np.concatenate((c, c), axis=1)
        alpha[out, 0] = 1.0
        rho[out, 0] = d2[:, 0] * tcp_acc
        alpha[out, 1:] = 1.0 - d2 * cc * inv
        rho[out, 1:] = d2 * acc2 * np.abs(inv)
    return alpha, rho


def _solve_batched(gr: _Grid, cap: np.ndarray, x_start: float, acc, tcp_acc,
                   chunk: int = 256, group_chunks: int = 1024) -> tuple[np.ndarray, np.ndarray]:
    """Backward (controllable upper bounds) and forward (greedy) passes; returns (hi, x).

    Runs are independent: they are solved in groups of about `group_chunks` chunks so the
    per-step arrays stay cache-sized and the cost per point does not grow with the path.
    """
    G = gr.s.size
    n_iv = gr.run_g1 - gr.run_g0
    L = int(min(chunk, max(1, n_iv.max())))
    n_ch = -(-n_iv // L)
    capd = np.append(cap, _BIG)
    # alpha, rho of every stage once (stage g: interval from point g to g + 1; identity rows at
    # run ends and for the dummy point)
    nxt = np.where(gr.has_iv, np.minimum(np.arange(G) + 1, G - 1), np.arange(G))
    alpha, rho = _ab(gr, np.arange(G), nxt, acc, tcp_acc, rows=G + 1)
    hi = np.empty(G)
    xs = np.empty(G)
    grp = np.cumsum(n_ch) // group_chunks
    cuts = np.concatenate(([0], np.flatnonzero(np.diff(grp)) + 1, [n_iv.size]))
    for r0, r1 in zip(cuts[:-1], cuts[1:]):
        _solve_group(alpha, rho, capd, gr.run_g0[r0:r1], gr.run_g1[r0:r1], n_ch[r0:r1], L,
                     x_start, hi, xs)
    return hi, xs


def _solve_group(alpha, rho, capd, run_g0, run_g1, n_ch, L, x_start, hi, xs):
    C = int(n_ch.sum())
    ch_run = np.repeat(np.arange(n_ch.size), n_ch)
    ch_k = np.arange(C) - np.repeat(np.concatenate(([0], np.cumsum(n_ch)[:-1])), n_ch)
    a = run_g0[ch_run] + ch_k * L
    b = np.minimum(a + L, run_g1[ch_run])
    n = b - a
    D = capd.size - 1                                 # dummy point: identity stage
    col = np.arange(L + 1)
    Pm = a[:, None] + col[None, :] - (L - n)[:, None]
    Pm = np.where(col[None, :] >= (L - n)[:, None], Pm, D)
    last_of_run = np.zeros(C, bool)
    last_of_run[np.cumsum(n_ch) - 1] = True
    first_of_run = np.zeros(C, bool)
    first_of_run[np.concatenate(([0], np.cumsum(n_ch)[:-1]))] = True
    start_col = L - n

    # backward
    hi_m = np.empty((C, L + 1))
    term = capd[b].copy()
    active = np.arange(C)
    while active.size:
        h = np.minimum(capd[b[active]], term[active])
        hi_m[active, L] = h
        for j in range(L - 1, -1, -1):
            pj = Pm[active, j]
            al, rh = alpha[pj], rho[pj]
            with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
                cand = np.where(al > 0, (h[:, None] + rh) / np.where(al > 0, al, 1.0), _BIG)
            h = np.minimum(capd[Pm[active, j]], cand.min(axis=1))
            hi_m[active, j] = h
        first_val = hi_m[np.arange(C), start_col]
        new_term = term.copy()
        new_term[~last_of_run] = first_val[1:][~last_of_run[:-1]]
        active = np.flatnonzero(new_term != term)
        term = new_term
    mask = Pm != D
    hi[Pm[mask]] = hi_m[mask]

    # forward
    x_m = np.empty((C, L + 1))
    init = hi[a].copy()
    init[first_of_run] = np.minimum(x_start, hi[a[first_of_run]])
    active = np.arange(C)
    while active.size:
        x = init[active].copy()
        x_m[active, 0] = x
        for j in range(L):
            pj = Pm[active, j]
            x = np.minimum(hi_m[active, j + 1], (alpha[pj] * x[:, None] + rho[pj]).min(axis=1))
            x = np.maximum(x, 0.0)
            x_m[active, j + 1] = x
        new_init = init.copy()
        new_init[~first_of_run] = x_m[:-1, L][~first_of_run[1:]]
        active = np.flatnonzero(new_init != init)
        init = new_init
    xs[Pm[mask]] = x_m[mask]


def _solve_toppra(gr: _Grid, cap: np.ndarray, x_start: float, x_end: float, acc, tcp_acc):
    """The same problem through toppra's seidel solver, one run at a time (reference, slow)."""
    import toppra.algorithm as talgo
    from toppra.constraint import LinearConstraint
    from toppra.interpolator import AbstractGeometricPath

    class _Path(AbstractGeometricPath):
        def __init__(self, s0, s1):
            self._iv = np.array([s0, s1])

        @property
        def dof(self):
            return 6

        @property
        def path_interval(self):
            return self._iv

        def __call__(self, s, order=0):
            raise NotImplementedError("timing constraints are precomputed")

    class _Stages(LinearConstraint):
        def __init__(self, a, b, A, xb, ub):
            super().__init__()
            self.dof = 6
            self._p = (a, b, np.zeros_like(a), np.vstack((np.eye(a.shape[1]), -np.eye(a.shape[1]))),
                       np.concatenate((A, A)), ub, xb)
            self.identical = True

        def compute_constraint_params(self, path, gridpoints, *args, **kwargs):
            return self._p

    G = gr.s.size
    xs = np.empty(G)
    for g0, g1 in zip(gr.run_g0, gr.run_g1):
        idx = np.arange(g0, g1 + 1)
        nxt = np.minimum(idx + 1, g1)
        a, b, A = _slabs(gr.qp[idx], gr.qp[nxt], gr.c[idx], gr.delta[idx], acc, tcp_acc)
        a, b, A = a[:, 1:], b[:, 1:], A[1:]        # TCP slab goes in as the u bound
        xb = np.stack([np.zeros(idx.size), np.minimum(cap[idx], 1e6)], axis=1)
        ub = np.tile([-tcp_acc, tcp_acc], (idx.size, 1))
        inst = talgo.TOPPRA([_Stages(a, b, A, xb, ub)], _Path(gr.s[g0], gr.s[g1]),
                            gridpoints=gr.s[idx], solver_wrapper="seidel")
        _, sd, _ = inst.compute_parameterization(np.sqrt(x_start), np.sqrt(x_end))
        if sd is None or np.any(~np.isfinite(sd)):
            raise InfeasiblePlan(f"toppra could not parameterise the run starting at grid point {g0}")
        xs[idx] = sd ** 2
    return xs


# ----------------------------------------------------------------------------------------------
# extrusion runs

def _zone_factor(k: _Knots, gr: _Grid) -> np.ndarray:
    """TCP speed over path speed (|dx/ds|) at every grid point: 1 on straight pieces; inside a
    corner blend the joint slope, and with it the TCP's tangent, moves linearly from one segment's
    to the next's, so |dx/ds|^2 = 1 - 2 u (1 - u) (1 - cos turn), u = 0..1 across the blend
    (cos(turn / 2) at the middle, where the polyline has its corner point)."""
    vz = np.ones(gr.s.size)
    part = gr.part
    g = np.flatnonzero((part == 0) | (part == 2))
    # the blend's knot: the segment's start for the half after it, its end for the half before;
    # s - s_knot runs over [-w, w] across the blend either way
    kn = np.where(part[g] == 0, gr.seg[g] - 1, gr.seg[g])
    w = k.w[kn]
    u = 0.5 + (gr.s[g] - k.s[kn]) / np.where(w > 0, 2.0 * w, 1.0)
    vz[g] = np.where(w > 0, np.sqrt(np.maximum(1.0 - 2.0 * u * (1.0 - u) * k.cz[kn], 0.0)), 1.0)
    return np.maximum(vz, 1e-3)


def _feed2_at(k: _Knots, s: np.ndarray, seg: np.ndarray) -> np.ndarray:
    """Squared feed bound of segment seg at path positions s (the V of `_feed2_grid`)."""
    f2 = k.feed[seg] ** 2
    fe = k.feed_end[seg]
    v = np.flatnonzero(fe > k.feed[seg])
    if v.size:
        sv = seg[v]
        s0, s1 = k.s[sv - 1], k.s[sv]
        u = np.clip(np.abs(s[v] - 0.5 * (s0 + s1)) / (0.5 * np.maximum(s1 - s0, 1e-12)), 0.0, 1.0)
        vm = 2.0 * k.feed[sv] - fe[v]
        f2[v] = vm * vm + (fe[v] * fe[v] - vm * vm) * u
    return f2


def _feed2_grid(k: _Knots, gr: _Grid) -> np.ndarray:
    """Squared feed bound at every grid point: the segment's feed, or on a segment with a
    higher end speed v_e (feed_end) a V in v^2 from v_e at both ends to v_m = 2 feed - v_e in
    its middle: constant deceleration, then acceleration, over halves that take L / 2 over the
    mean of v_e and v_m each, so the whole move at the bound takes L / feed, the time the
    reduction gave it, while its neighbours slow down only to v_e."""
    seg = gr.seg
    f2 = _feed2_at(k, gr.s, seg)
    fe = k.feed_end[seg]
    v = np.flatnonzero(fe > k.feed[seg])
    if v.size:
        sv = seg[v]
        s0, s1 = k.s[sv - 1], k.s[sv]
        half = 0.5 * np.maximum(s1 - s0, 1e-12)
        vm = 2.0 * k.feed[sv] - fe[v]
        # x is linear between grid points: across an interval that holds the middle without
        # a grid point there it would cut above the V (the move faster than its time); both
        # ends of that interval take the V's bottom instead
        mid = 0.5 * (s0 + s1)
        nxt = np.minimum(v + 1, seg.size - 1)
        eps = 1e-9 * half
        straddle = (gr.s[v] < mid - eps) & (gr.s[nxt] > mid + eps) & gr.has_iv[v]
        f2[v[straddle]] = (vm * vm)[straddle]
        f2[nxt[straddle]] = np.minimum(f2[nxt[straddle]], (vm * vm)[straddle])
    return f2


def _velocity_caps(k: _Knots, gr: _Grid, vel: np.ndarray, feed_end: float,
                   vz: np.ndarray | None = None) -> np.ndarray:
    """x bounds at grid points: feed (on the TCP's speed s-dot vz where vz is given),
    joint velocity (model slope and data slope), run-end speed."""
    G = gr.s.size
    feed2 = _feed2_grid(k, gr)
    dq_seg = np.abs(k.d[gr.seg])
    # the knot between two segments takes the lower feed and both data slopes
    inner = np.flatnonzero(~k.first & ~k.last)
    kg = gr.knot_g[inner]
    feed2[kg] = np.minimum(feed2[kg], k.feed_end[inner + 1] ** 2)
    # a corner blend is shared by both segments: where their feeds differ (an extrusion run
    # flown into a chained travel, a feed change) the whole blend keeps the lower one, or the
    # extruding segment would speed up before its end point
    seg = gr.seg
    from_prev = (gr.part == 0) & ~k.first[np.maximum(seg - 1, 0)] & (seg > 0)
    feed2[from_prev] = np.minimum(feed2[from_prev], k.feed_end[seg[from_prev] - 1] ** 2)
    to_next = (gr.part == 2) & ~k.last[seg]
    nk = np.minimum(seg[to_next] + 1, k.feed.size - 1)
    feed2[to_next] = np.minimum(feed2[to_next], k.feed_end[nk] ** 2)
    if vz is not None:
        feed2 = feed2 / vz ** 2
    dq_seg[kg] = np.maximum(dq_seg[kg], np.abs(k.d[inner + 1]))
    # model slope at both ends of the neighbouring intervals (q' is affine on an interval)
    qa = np.abs(gr.qp)
    mx = qa.copy()
    mx[:-1] = np.where(gr.has_iv[:-1, None], np.maximum(mx[:-1], qa[1:]), mx[:-1])
    mx[1:] = np.where(gr.has_iv[:-1, None], np.maximum(mx[1:], qa[:-1]), mx[1:])
    mx = np.maximum(mx, dq_seg)
    with np.errstate(divide="ignore"):
        jv = np.where(mx > 0, (vel[None, :] / np.where(mx > 0, mx, 1.0)) ** 2, _BIG).min(axis=1)
    cap = np.minimum(feed2, jv)
    cap[gr.run_g0] = np.minimum(cap[gr.run_g0], feed_end ** 2)
    cap[gr.run_g1] = np.minimum(cap[gr.run_g1], feed_end ** 2)
    return cap, feed2, jv


def _time_runs(k: _Knots, lim: TimingLimits, solver: str):
    vel = np.asarray(lim.vel_rad_s, float) * lim.vel_scale
    acc = np.asarray(lim.acc_rad_s2, float)
    # a blend whose curvature alone would take a joint past its acceleration at the feed is
    # where the speed has to come down and up again within the blend: one interval per half
    # (constant s-ddot, limits imposed at its ends) can then only take it through zero, so such
    # blends get a few intervals more
    tight = (np.abs(k.c) * (k.feed ** 2)[:, None] > acc[None, :]).any(axis=1)
    gr = _grid(k, lim.grid_step_m, np.where(tight, lim.tight_blend_intervals, 1))
    vz = _zone_factor(k, gr) if lim.corner_path_speed else None
    vcap, feed2, jv = _velocity_caps(k, gr, vel, lim.blend_speed_m_s, vz)
    nxt = np.minimum(np.arange(gr.s.size) + 1, gr.s.size - 1)
    nxt = np.where(gr.has_iv, nxt, np.arange(gr.s.size))
    cap = np.empty_like(vcap)
    cap_arg = np.empty(vcap.size, np.int64)
    for lo in range(0, vcap.size, 65_536):      # blocks: cache-sized temporaries
        sl = slice(lo, lo + 65_536)
        cap[sl], cap_arg[sl] = _stage_caps(gr.qp[sl], gr.qp[nxt[sl]], gr.c[sl], gr.delta[sl], acc,
                                           lim.tcp_acc_m_s2, vcap[sl], want_arg=True)
    # the last point of a run has no stage of its own; its x bound is the velocity cap
    cap[~gr.has_iv] = vcap[~gr.has_iv]
    cap_arg[~gr.has_iv] = -1
    x0 = lim.blend_speed_m_s ** 2
    if solver == "reachability":
        hi, x = _solve_batched(gr, cap, x0, acc, lim.tcp_acc_m_s2)
    elif solver == "toppra":
        x = _solve_toppra(gr, vcap, x0, x0, acc, lim.tcp_acc_m_s2)
        hi = cap
    else:
        raise ValueError(f"unknown solver {solver!r}")
    sd = np.sqrt(np.maximum(x, 0.0))
    u = np.zeros_like(sd)
    iv = np.flatnonzero(gr.has_iv)
    u[iv] = (x[iv + 1] - x[iv]) / (2.0 * gr.delta[iv])
    dt = np.zeros_like(sd)
    dt[iv] = 2.0 * gr.delta[iv] / np.maximum(sd[iv] + sd[iv + 1], 1e-12)
    # v: the speed the statistics and the rows report: the path speed, or with corner_path_speed
    # the TCP's speed on the rounded corners
    v = sd * vz if vz is not None else sd
    return gr, dict(sd=sd, v=v, vz=vz, x=x, hi=hi, u=u, dt=dt, vcap=vcap, feed2=feed2, jv=jv,
                    cap=cap, cap_arg=cap_arg, acc=acc)


def _block_stats(k: _Knots, gr: _Grid, sol: dict, tcp_acc: float) -> dict:
    """Speed statistics (lengths, worst errors) and the dips of one block of motions; dips are
    given by knot index (the knot ending the segment) and motion index, local to the block."""
    dd = _dips(k, gr, sol, tcp_acc)
    iv, feed_iv, v = dd["iv"], dd["feed_iv"], sol["v"]
    # real length of each interval: the zero-length floor does not count as extrusion
    real = gr.delta[iv] * (k.seg_len[gr.seg[iv]] > 0)
    err = np.maximum(np.abs(v[iv] - feed_iv), np.abs(v[iv + 1] - feed_iv)) / feed_iv
    ok = err <= SPEED_TOL + 1e-12
    flags = []
    for sel in (dd["ramp"], ~dd["ramp"]):
        mark = np.zeros(iv.size + 1, np.int64)
        np.add.at(mark, dd["start"][sel], 1)
        np.add.at(mark, dd["end"][sel] + 1, -1)
        flags.append(np.cumsum(mark)[:-1] > 0)
    in_ramp, in_dip = flags
    outside = ~in_ramp
    out = dict(total=float(real.sum()), ok=float(real[ok].sum()), ramp=float(real[in_ramp].sum()),
               dip=float(real[in_dip].sum()),
               max_err=float(err[outside].max()) if outside.any() else 0.0,
               over=float(np.max((np.maximum(v[iv], v[iv + 1]) - feed_iv) / feed_iv)) if iv.size else 0.0)
    dsel = ~dd["ramp"]
    st, en = dd["start"][dsel], dd["end"][dsel]
    if st.size:
        # slowest grid point of each dip (over both ends of its intervals)
        lo_pt = np.minimum(v[iv], v[iv + 1])
        which = np.where(v[iv] <= v[iv + 1], iv, iv + 1)
        cnt = en - st + 1
        rid = np.repeat(np.arange(st.size), cnt)
        firstm = np.concatenate(([0], np.cumsum(cnt)[:-1]))
        members = np.arange(cnt.sum()) - np.repeat(firstm, cnt) + st[rid]
        order = np.lexsort((lo_pt[members], rid))
        gmin = which[members[order[firstm]]]
        own = k.feed[gr.seg[gmin]] ** 2
        if sol["vz"] is not None:                  # the caps are on s-dot: compare like with like
            own = own / sol["vz"][gmin] ** 2
        causes = _dip_causes(gr, sol, gmin, own, tcp_acc)
        out["dips"] = dict(run=gr.run[iv[st]], k_start=gr.seg[iv[st]], k_end=gr.seg[iv[en]],
                           s=gr.s[gmin], length=dd["length"][dsel], vmin=v[gmin], feed=feed_iv[st],
                           cause=causes)
    else:
        e = np.zeros(0)
        ei = np.zeros(0, np.int64)
        out["dips"] = dict(run=ei, k_start=ei, k_end=ei, s=e, length=e, vmin=e, feed=e,
                           cause=np.zeros(0, np.int8))
    out["feed_iv"], out["iv"] = feed_iv, iv
    return out


def _time_blocks(k: _Knots, lim: TimingLimits, solver: str, keep_profile: bool = False,
                 block: int | None = None) -> dict:
    """Time the motions in blocks of whole motions of about `block` knots (motions are
    independent): grid, solve, statistics and dips per block, so every temporary stays
    block-sized and only knot-level results (one value per row) are joined. The cost per point
    is then the same from 10k to millions of points.

    Returns run_time (R,) per motion, knot_tl (K,) time of each knot from its motion's start,
    knot_v (K,), chained_s, grid_points, the summed statistics, the dips (global knot and motion
    indices) and, with keep_profile, the per-block grids and solutions."""
    block = _BLOCK_KNOTS if block is None else block
    kb = np.flatnonzero(k.first)
    # block cuts at motion starts, every `block` knots or more (a motion is never split)
    cuts = [0]
    nxt = block
    while True:
        i = int(np.searchsorted(kb, nxt))
        if i >= kb.size:
            break
        cuts.append(i)
        nxt = int(kb[i]) + block
    cuts.append(kb.size)
    K = k.rows.size
    R = kb.size
    run_time = np.zeros(R)
    knot_tl = np.zeros(K)
    knot_v = np.zeros(K)
    sums = dict(total=0.0, ok=0.0, ramp=0.0, dip=0.0, max_err=0.0, over=-np.inf)
    dips, prof = [], []
    chained_s = 0.0
    grid_points = 0
    for r0, r1 in zip(cuts[:-1], cuts[1:]):
        k0 = int(kb[r0])
        k1 = int(kb[r1]) if r1 < R else K
        sub = _Knots(*(getattr(k, f)[k0:k1] for f in _KNOT_FIELDS))
        sub.run = sub.run - r0
        gr, sol = _time_runs(sub, lim, solver)
        dt = sol["dt"]
        run_time[r0:r1] = np.add.reduceat(dt, gr.run_g0)
        # the last point of each motion carries dt = 0, so reduceat over [g0_r, g0_{r+1}) is it
        t_local = np.zeros_like(dt)
        t_local[1:] = np.cumsum(dt)[:-1]
        t_local -= t_local[gr.run_g0][gr.run]
        knot_tl[k0:k1] = t_local[gr.knot_g]
        knot_v[k0:k1] = sol["v"][gr.knot_g]
        chained_s += float(dt[~sub.ext[gr.seg]].sum())
        grid_points += gr.s.size
        st = _block_stats(sub, gr, sol, lim.tcp_acc_m_s2)
        for key in ("total", "ok", "ramp", "dip"):
            sums[key] += st[key]
        sums["max_err"] = max(sums["max_err"], st["max_err"])
        sums["over"] = max(sums["over"], st["over"])
        d = st["dips"]
        d["run"] = d["run"] + r0
        d["k_start"] = d["k_start"] + k0
        d["k_end"] = d["k_end"] + k0
        dips.append(d)
        if keep_profile:
            prof.append((r0, gr, sol, t_local, st["iv"], st["feed_iv"]))
    sums["over"] = sums["over"] if np.isfinite(sums["over"]) else 0.0
    dips = {key: np.concatenate([d[key] for d in dips]) for key in dips[0]}
    return dict(run_time=run_time, knot_tl=knot_tl, knot_v=knot_v, chained_s=chained_s,
                grid_points=grid_points, stats=sums, dips=dips, profile=prof)


def _dips(k: _Knots, gr: _Grid, sol: dict, tcp_acc: float):
    """Slow regions (v < 98 % feed) on the extruding intervals of each motion: ramps touch a
    motion end (where the robot stands), dips are the rest (chained travels only split them)."""
    v = sol["v"]
    iv = np.flatnonzero(gr.has_iv & k.ext[gr.seg])
    # the interval's feed: its segment's, or on a slowed move's V the higher of its ends' bounds
    sg = gr.seg[iv]
    feed = np.sqrt(np.maximum(_feed2_at(k, gr.s[iv], sg), _feed2_at(k, gr.s[iv + 1], sg)))
    lo = np.minimum(v[iv], v[iv + 1])
    slow = lo < (1.0 - SPEED_TOL) * feed
    # regions of consecutive slow extruding intervals inside one motion
    cut = (gr.run[iv[1:]] != gr.run[iv[:-1]]) | (iv[1:] != iv[:-1] + 1)
    brk = np.ones(iv.size, bool)
    brk[1:] = cut | ~slow[:-1]
    start = np.flatnonzero(slow & brk)
    endm = np.ones(iv.size, bool)
    endm[:-1] = cut | ~slow[1:]
    end = np.flatnonzero(slow & endm)
    ramp = (iv[start] == gr.run_g0[gr.run[iv[start]]]) | (iv[end] + 1 == gr.run_g1[gr.run[iv[end]]])
    # path positions are per motion, so a dip's length does not depend on where a block starts
    length = gr.s[iv[end] + 1] - gr.s[iv[start]]
    return dict(iv=iv, slow=slow, start=start, end=end, ramp=ramp, length=length, feed_iv=feed)


def _dip_causes(gr: _Grid, sol: dict, gmin: np.ndarray, own_feed2: np.ndarray, tcp_acc: float):
    x = sol["x"][gmin]
    tol = 0.999
    cause = np.full(gmin.size, CAUSE_TCP_ACC, np.int8)
    decided = np.zeros(gmin.size, bool)
    # feed of a slower neighbouring segment
    f = (x >= tol * sol["feed2"][gmin]) & (sol["feed2"][gmin] < own_feed2 * (1 - SPEED_TOL) ** 2)
    cause[f] = CAUSE_FEED
    decided |= f
    # joint velocity
    vel_hit = ~decided & (x >= tol * sol["jv"][gmin])
    if vel_hit.any():
        g = gmin[vel_hit]
        qa = np.abs(gr.qp[g])
        for nb in (g - 1, g + 1):
            nb = np.clip(nb, 0, gr.s.size - 1)
            qa = np.maximum(qa, np.where((gr.run[nb] == gr.run[g])[:, None], np.abs(gr.qp[nb]), 0))
        cause[vel_hit] = CAUSE_JOINT_VEL + np.argmax(qa, axis=1)
    decided |= vel_hit
    # stage feasibility (joint acceleration at a corner)
    sc = ~decided & (sol["cap_arg"][gmin] >= 0) & (x >= tol * sol["cap"][gmin])
    cause[sc] = _piece_cause(sol["cap_arg"][gmin[sc]])
    decided |= sc
    rest = np.flatnonzero(~decided)
    if rest.size:
        g = gmin[rest]
        acc = sol["acc"]
        back = (x[rest] >= tol * sol["hi"][g]) & gr.has_iv[g]
        # backward-limited: the slab that bounds the deceleration towards the next point
        gb = g[back]
        if gb.size:
            r, m, _ = _pieces(gr.qp[gb], gr.qp[gb + 1], gr.c[gb], gr.delta[gb], acc, tcp_acc)
            d2 = 2.0 * gr.delta[gb][:, None]
            al, rho = 1.0 + d2 * m, d2 * r
            with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
                cand = np.where(al > 0, (sol["hi"][gb + 1][:, None] + rho) / np.where(al > 0, al, 1), _BIG)
            cause[rest[back]] = _piece_cause(cand.argmin(axis=1))
        # forward-limited: the slab that bounds the acceleration from the previous point
        gf = g[~back] - 1
        gf = np.maximum(gf, 0)
        if gf.size:
            r, m, _ = _pieces(gr.qp[gf], gr.qp[gf + 1], gr.c[gf], gr.delta[gf], acc, tcp_acc)
            d2 = 2.0 * gr.delta[gf][:, None]
            cand = (1.0 + d2 * m) * sol["x"][gf][:, None] + d2 * r
            cause[rest[~back]] = _piece_cause(cand.argmin(axis=1))
    return cause


# ----------------------------------------------------------------------------------------------
# travel

class _HeightMap:
    """Highest printed point per xy cell, filled run by run (what stands on the bed so far)."""

    def __init__(self, pts: np.ndarray, cell: float, max_cells: int = 4_000_000):
        self.lo = pts[:, :2].min(axis=0)
        span = pts[:, :2].max(axis=0) - self.lo
        # a coarser cell where a fine one would need more memory than the job is worth
        self.cell = max(cell, float(np.sqrt((span[0] + cell) * (span[1] + cell) / max_cells)), 1e-5)
        self.ij = np.floor((pts[:, :2] - self.lo) / self.cell).astype(np.int64)
        self.shape = self.ij.max(axis=0) + 1
        self.z = np.full(tuple(self.shape), -np.inf)
        self.pts = pts

    def add(self, sl: slice) -> None:
        np.maximum.at(self.z, (self.ij[sl, 0], self.ij[sl, 1]), self.pts[sl, 2])

    def near(self, p0: np.ndarray, p1: np.ndarray, radius: float, offsets: bool = False):
        """Heights of the filled cells within radius (+ the cell's half diagonal) of the xy
        segment p0-p1, and the segment parameter (0..1) of the closest point to each; with
        offsets, also the xy vectors from those closest points to the cell centres."""
        reach = radius + self.cell * 0.7072
        a0 = np.floor((np.minimum(p0[:2], p1[:2]) - reach - self.lo) / self.cell).astype(int)
        a1 = np.floor((np.maximum(p0[:2], p1[:2]) + reach - self.lo) / self.cell).astype(int) + 1
        a0 = np.clip(a0, 0, self.shape)
        a1 = np.clip(a1, 0, self.shape)
        sub = self.z[a0[0]:a1[0], a0[1]:a1[1]]
        if not sub.size:
            return (np.zeros(0), np.zeros(0)) + ((np.zeros((0, 2)),) if offsets else ())
        cx = (self.lo[0] + (np.arange(a0[0], a1[0]) + 0.5) * self.cell - p0[0])[:, None]
        cy = (self.lo[1] + (np.arange(a0[1], a1[1]) + 0.5) * self.cell - p0[1])[None, :]
        seg = p1[:2] - p0[:2]
        L2 = float(seg @ seg)
        tt = (np.clip((cx * seg[0] + cy * seg[1]) / L2, 0, 1) if L2 > 0
              else np.zeros(sub.shape))
        ox, oy = cx - tt * seg[0], cy - tt * seg[1]
        dist = np.hypot(ox, oy)
        m = (dist <= reach) & np.isfinite(sub)
        if offsets:
            off = np.stack([np.broadcast_to(ox, sub.shape)[m], np.broadcast_to(oy, sub.shape)[m]], 1)
            return sub[m], np.broadcast_to(tt, sub.shape)[m], off
        return sub[m], tt[m]


def _chain_candidates(traj: Trajectory, e_rows: np.ndarray, b_rows: np.ndarray,
                      spec: TravelSpec) -> np.ndarray:
    """Travels (run end e_rows -> next run start b_rows) short in xy, inside one layer and of
    small height change: the geometric part of the chaining rule."""
    if spec.chain_travel_m <= 0:
        return np.zeros(e_rows.size, bool)
    pe, pb = traj.xyz_m[e_rows], traj.xyz_m[b_rows]
    lay = np.asarray(traj.layer)
    return ((np.linalg.norm(pb[:, :2] - pe[:, :2], axis=1) <= spec.chain_travel_m)
            & (lay[e_rows] == lay[b_rows]) & (np.abs(pb[:, 2] - pe[:, 2]) <= spec.chain_dz_m))


def _travel_heights(xyz: np.ndarray, rows: np.ndarray, run: np.ndarray, cand: np.ndarray,
                    spec: TravelSpec, normal: np.ndarray | None = None
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per travel between runs r and r+1 (rows/run: the runs' knots, start points included):
    TCP height (clearance above the highest printed point near its xy segment), whether it is
    direct (too short to lift), and whether it is chained: a candidate (cand) with no printed
    point near its straight segment standing above it (chained travels need no height).

    "Above" is measured from the layer's surface through the segment: the plane normal to the
    surface normal at the travel's ends (normal: (N, 3) per row of xyz, else vertical). On a
    sloped layer the bead beside the hop lies on that plane, as it does beside a line being
    printed, where a world-z test would see it standing up to tan(slope) x the distance above."""
    R = int(run.max()) + 1
    if R < 2:
        return np.zeros(0), np.zeros(0, bool), np.zeros(0, bool)
    pts = xyz[rows]
    coarse = _HeightMap(pts, max(spec.radius_m * 0.5, 1e-4))
    bounds = np.flatnonzero(np.diff(run)) + 1
    run_lo = np.concatenate(([0], bounds))
    run_hi = np.concatenate((bounds, [run.size]))
    fine = None
    if cand.any():
        # the fine map holds the beads, not only their end points: a hop may cross the middle
        # of a 20 mm infill line
        cell = max(min(spec.chain_radius_m * 0.5, spec.chain_cross_m * 0.4 or np.inf), 2.5e-5)
        dense, dense_run = _along_beads(pts, run, cell)
        fine = _HeightMap(dense, cell)
        db = np.flatnonzero(np.diff(dense_run)) + 1
        dense_lo = np.concatenate(([0], db))
        dense_hi = np.concatenate((db, [dense_run.size]))
    p_end, p_beg = pts[run_hi[:-1] - 1], pts[run_lo[1:]]
    gap = np.linalg.norm(p_beg - p_end, axis=1)
    z_travel = np.zeros(R - 1)
    direct = gap < spec.min_lift_travel_m
    chain = np.zeros(R - 1, bool)
    for r in range(R - 1):
        sl = slice(run_lo[r], run_hi[r])
        coarse.add(sl)
        p0, p1 = p_end[r], p_beg[r]
        top = max(p0[2], p1[2])
        if fine is not None:
            fine.add(slice(dense_lo[r], dense_hi[r]))
        if cand[r]:
            zc, tc, off = fine.near(p0, p1, spec.chain_radius_m, offsets=True)
            z_ref = p0[2] + tc * (p1[2] - p0[2])
            if normal is not None:
                n = normal[run_hi[r] - 1] + normal[run_lo[r + 1]]
                nn = np.linalg.norm(n)
                if nn > 0 and n[2] > 0.5 * nn:      # a plane of the layer, not a wall
                    z_ref = z_ref - (off @ n[:2]) / n[2]
            chain[r] = not np.any(zc > z_ref + spec.chain_z_tol_m)
            if chain[r] and spec.chain_cross_m > 0:
                chain[r] = not _crosses_bead(zc, tc, off, z_ref, p0, p1, spec, fine.cell)
            if chain[r]:
                z_travel[r] = top
                continue
        if direct[r]:
            z_travel[r] = top
            continue
        zn, _ = coarse.near(p0, p1, spec.radius_m)
        if zn.size:
            top = max(top, float(zn.max()))
        z_travel[r] = top + spec.clearance_m
    return z_travel, direct, chain


def _along_beads(pts: np.ndarray, run: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    """The runs' knots with points added along each bead (segments inside a run) at most `step`
    apart in xy, in order, and the run of each."""
    n = pts.shape[0]
    inner = np.zeros(n, np.int64)
    if n > 1:
        same = run[1:] == run[:-1]
        length = np.linalg.norm(np.diff(pts[:, :2], axis=0), axis=1)
        inner[:-1] = np.where(same, np.maximum(np.ceil(length / step) - 1, 0), 0)
    cnt = 1 + inner
    src = np.repeat(np.arange(n), cnt)
    k = np.arange(src.size) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    frac = k / cnt[src]
    nxt = np.minimum(src + 1, n - 1)
    return pts[src] + frac[:, None] * (pts[nxt] - pts[src]), run[src]


def _crosses_bead(zc, tc, off, z_ref, p0, p1, spec: TravelSpec, cell: float) -> bool:
    """Whether a hop at print height passes over printed material (cells of the fine height map
    near the hop, tc their parameter along it, off their xy offset from it) that stands less
    than a bead height below the hop. Cells around the hop's ends are left out: the bead it
    leaves ends there (and the next starts there)."""
    length = float(np.linalg.norm(p1[:2] - p0[:2]))
    # cells are compared by their centres: widen by the half diagonal so that no point within
    # chain_cross_m escapes (the bead's own end cell stays within the end zones)
    end = max(spec.chain_cross_m, 0.7072 * cell)
    along = tc * length
    over = ((np.hypot(off[:, 0], off[:, 1]) <= spec.chain_cross_m + 0.7072 * cell)
            & (along > end) & (along < length - end))
    return bool(np.any(over & (zc > z_ref - spec.chain_bead_m)))


def _chain_joints(traj: Trajectory, e_rows: np.ndarray, b_rows: np.ndarray, chain: np.ndarray,
                  spec: TravelSpec, lim: TimingLimits) -> tuple[np.ndarray, np.ndarray]:
    """Keep the chain candidates whose joint-space straight line is the Cartesian one (same IK
    branch, small joint change, midpoint by FK on the straight segment) and which the joints can
    fly at the next run's feed (a reorientation in place or a wrist turn over a fraction of a mm
    is a stop: a stopped travel does it better). Also the speed bound of each chained travel: its G-code
    travel feed, capped."""
    chain = chain.copy()
    c = np.flatnonzero(chain)
    vel = np.asarray(lim.vel_rad_s, float) * lim.vel_scale
    if c.size:
        qe = np.asarray(traj.q_rad, float)[e_rows[c]]
        qb = np.asarray(traj.q_rad, float)[b_rows[c]]
        ok = (np.asarray(traj.branch)[e_rows[c]] == np.asarray(traj.branch)[b_rows[c]])
        ok &= np.abs(qb - qe).max(axis=1) <= spec.chain_max_dq_rad
        L = np.linalg.norm(traj.xyz_m[b_rows[c]] - traj.xyz_m[e_rows[c]], axis=1)
        v_next = (np.asarray(traj.feed_m_s, float)[b_rows[c] + 1] * lim.speed_scale
                  if lim.feed_override_m_s is None else np.full(c.size, lim.feed_override_m_s))
        ok &= np.all(np.abs(qb - qe) * v_next[:, None] <= vel * np.maximum(L, _MIN_SEG_M)[:, None], axis=1)
        xm, _ = spec.fk(0.5 * (qe + qb))
        mid = 0.5 * (traj.xyz_m[e_rows[c]] + traj.xyz_m[b_rows[c]])
        ok &= np.linalg.norm(np.asarray(xm, float) - mid, axis=1) <= spec.chain_path_tol_m
        chain[c] = ok
    f = np.asarray(traj.feed_m_s, float)[b_rows]
    f = np.where(np.isfinite(f) & (f > 0), np.minimum(f, spec.chain_speed_m_s), spec.chain_speed_m_s)
    return chain, np.where(chain, f, 0.0)


def _travel_paths(traj: Trajectory, e_rows: np.ndarray, b_rows: np.ndarray, z_tr: np.ndarray,
                  direct: np.ndarray, spec: TravelSpec, ret_t: float) -> dict:
    """Cartesian travel paths: straight up from the run end to z_tr, straight across at z_tr
    (tool orientation slerped), straight down onto the next run's start; direct travels are one
    straight line. Points every `travel_step_m` (and `travel_step_deg` of tool turn), joints by
    IK on the run's branch. Per point (the next run's start point last in each travel): xyz,
    quat, q, travel index, piece (0 lift, 1 across, 2 lower); last (T,): each travel's final point.
    ok (T,): the joint path is continuous (same branch at both ends, every point solved, no joint
    jumping more than `travel_max_dq_rad` between neighbours)."""
    T = e_rows.size
    pe, pb = traj.xyz_m[e_rows], traj.xyz_m[b_rows]
    qte, qtb = np.asarray(traj.quat_wxyz, float)[e_rows], np.asarray(traj.quat_wxyz, float)[b_rows]
    qe, qb = np.asarray(traj.q_rad, float)[e_rows], np.asarray(traj.q_rad, float)[b_rows]
    c1, c2 = pe.copy(), pb.copy()
    c1[:, 2] = np.where(direct, pe[:, 2], z_tr)
    c2[:, 2] = np.where(direct, pb[:, 2], z_tr)
    up, down = c1[:, 2] - pe[:, 2], c2[:, 2] - pb[:, 2]
    # a retract needs its lift piece even where there is nothing to lift over (it then happens
    # in place, over the retract time)
    has_up = ~direct & ((up > 1e-5) | (ret_t > 0))
    has_down = ~direct & ((down > 1e-5) | (ret_t > 0))
    step = spec.travel_step_m
    turn = 2.0 * np.arccos(np.clip(np.abs(np.einsum("ij,ij->i", qte, qtb)), 0.0, 1.0))
    across = np.linalg.norm(c2 - c1, axis=1)
    cnt = np.stack([np.where(has_up, np.maximum(1, np.ceil(up / step - 1e-9)), 0),
                    np.maximum.reduce([np.ones(T), np.ceil(across / step - 1e-9),
                                       np.ceil(turn / np.radians(spec.travel_step_deg) - 1e-9)]),
                    np.where(has_down, np.maximum(1, np.ceil(down / step - 1e-9)), 0)],
                   axis=1).astype(np.int64)
    A = np.stack([pe, c1, c2], axis=1)              # (T, 3 pieces, 3) piece starts
    B = np.stack([c1, c2, pb], axis=1)
    QA = np.stack([qte, qte, qtb], axis=1)
    QB = np.stack([qte, qtb, qtb], axis=1)
    pid = np.repeat(np.arange(3 * T), cnt.ravel())
    off = np.concatenate(([0], np.cumsum(cnt.ravel())[:-1]))
    f = (np.arange(pid.size) - off[pid] + 1) / cnt.ravel()[pid]
    tid, piece = pid // 3, pid % 3
    xyz = A.reshape(-1, 3)[pid] + f[:, None] * (B - A).reshape(-1, 3)[pid]
    quat = slerp(QA.reshape(-1, 4)[pid], QB.reshape(-1, 4)[pid], f)
    last = np.cumsum(cnt.sum(axis=1)) - 1            # each travel's final point: the next start
    xyz[last], quat[last] = pb, qtb
    # joints near the joint-space line between the ends (keeps J4/J6 on the same turn)
    frac = np.where(piece == 0, 0.0, np.where(piece == 2, 1.0, f))
    q_near = qe[tid] + frac[:, None] * (qb - qe)[tid]
    inner = np.ones(pid.size, bool)
    inner[last] = False
    q = np.empty((pid.size, 6))
    q[last] = qb
    if inner.any():
        q[inner] = np.asarray(spec.ik(xyz[inner], quat[inner], q_near[inner]), float)
    seq_prev = np.empty_like(q)
    seq_prev[1:] = q[:-1]
    first = np.concatenate(([0], last[:-1] + 1))
    seq_prev[first] = qe
    jump = np.abs(q - seq_prev).max(axis=1)
    bad_pt = ~np.all(np.isfinite(q), axis=1) | ~(jump <= spec.travel_max_dq_rad)
    ok = ~np.bincount(tid[bad_pt], minlength=T).astype(bool)
    br = np.asarray(traj.branch)
    ok &= br[e_rows] == br[b_rows]
    return dict(xyz=xyz, quat=quat, q=q, travel=tid, piece=piece, last=last, ok=ok)


def _leg_limits(d: np.ndarray, ds: np.ndarray, leg_start: np.ndarray, leg_last: np.ndarray,
                v_cap: np.ndarray, vel: np.ndarray, acc: np.ndarray,
                tcp_acc: float) -> tuple[np.ndarray, np.ndarray]:
    """Speed and acceleration limits of every leg that keep the rows' finite-difference joint
    velocity and acceleration within vel / acc (the bounds in the module notes). d (P, 6): joint
    slope of the segment arriving at each point, ds (P,) its length; v_cap (L,) the feed cap."""
    starts = np.flatnonzero(leg_start)
    ad = np.abs(d)
    with np.errstate(divide="ignore"):
        v_joint = np.minimum.reduceat((vel / ad).min(axis=1), starts)
        a_seg = np.minimum.reduceat((acc / ad).min(axis=1), starts)
    # interior rows: the point between segment i (arriving) and i + 1 of the same leg
    inner = np.flatnonzero(~leg_last)
    leg = np.cumsum(leg_start) - 1
    kap = np.abs(d[inner + 1] - d[inner]) / (0.5 * (ds[inner] + ds[inner + 1]))[:, None]
    dm = np.abs(0.5 * (d[inner] + d[inner + 1]))
    L = starts.size
    v_curv = np.full(L, np.inf)
    with np.errstate(divide="ignore"):
        np.minimum.at(v_curv, leg[inner], np.sqrt(acc / (2.0 * kap)).min(axis=1))
    v_max = np.minimum.reduce([v_cap, v_joint, v_curv])
    a_max = np.minimum(a_seg, tcp_acc)
    with np.errstate(divide="ignore", invalid="ignore"):
        a_in = np.where(dm > 0, (acc - kap * v_max[leg[inner]][:, None] ** 2) / dm, np.inf).min(axis=1)
    np.minimum.at(a_max, leg[inner], a_in)
    # a hair inside, so that ruckig's rounding cannot step over the limits
    return v_max * (1.0 - 1e-9), a_max * (1.0 - 1e-9)


def _ruckig_legs(length: np.ndarray, v_max: np.ndarray, a_max: np.ndarray, j_max: np.ndarray,
                 min_dur: np.ndarray) -> dict:
    """One rest-to-rest ruckig profile per leg (1 DOF: the arc length); its seven phases."""
    from ruckig import InputParameter, Result, Ruckig, Trajectory as RuckigTrajectory

    L = length.size
    out = dict(t=np.zeros((L, 7)), j=np.zeros((L, 7)), p=np.zeros((L, 8)), v=np.zeros((L, 8)),
               a=np.zeros((L, 8)))
    otg, traj, inp = Ruckig(1), RuckigTrajectory(1), InputParameter(1)
    inp.current_position, inp.current_velocity, inp.current_acceleration = [0.0], [0.0], [0.0]
    inp.target_velocity, inp.target_acceleration = [0.0], [0.0]
    ok_res = (Result.Working, Result.Finished)
    for i in range(L):
        inp.target_position = [float(length[i])]
        inp.max_velocity = [float(v_max[i])]
        inp.max_acceleration = [float(a_max[i])]
        inp.max_jerk = [float(j_max[i])]
        inp.minimum_duration = float(min_dur[i]) if min_dur[i] > 0 else None
        res = otg.calculate(inp, traj)
        pr = traj.profiles[0][0]
        if res not in ok_res or pr.brake.duration > 0:
            raise InfeasiblePlan(f"ruckig could not time a travel leg of {length[i] * 1e3:.3f} mm "
                                 f"(v {v_max[i]:.3g} m/s, a {a_max[i]:.3g} m/s2): {res}")
        out["t"][i], out["j"][i] = pr.t, pr.j
        out["p"][i], out["v"][i], out["a"][i] = pr.p, pr.v, pr.a
    return out


def _invert_profile(prof: dict, leg: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Time from the leg's start (and speed) where the leg's profile s(t) reaches s: the phase
    holding s, then bisection on its cubic (monotone: the speed is >= 0 rest to rest)."""
    p = prof["p"][leg]
    k = np.minimum((p[:, 1:7] < s[:, None]).sum(axis=1), 6)
    rows = np.arange(s.size)
    p0, v0, a0 = p[rows, k], prof["v"][leg, k], prof["a"][leg, k]
    j, dur = prof["j"][leg, k], prof["t"][leg, k]
    target = np.minimum(s, p[:, 7]) - p0
    lo, hi = np.zeros(s.size), dur.copy()
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        below = mid * (v0 + mid * (a0 / 2.0 + mid * j / 6.0)) < target
        lo, hi = np.where(below, mid, lo), np.where(below, hi, mid)
    tau = 0.5 * (lo + hi)
    t_start = np.concatenate((np.zeros((prof["t"].shape[0], 1)), np.cumsum(prof["t"], axis=1)), axis=1)
    return t_start[leg, k] + tau, np.maximum(v0 + tau * (a0 + tau * j / 2.0), 0.0)


_JOINT_ROW_S = 0.05       # reconfiguration moves: rows at most this far apart in time ...
_CHECK_SUB = 10           # ... with the TCP checked at this many points per row interval
_SPARSE_CHECK_SUB = 40    # rows spaced by the shortest move: the checked points per interval


def _near_max(hm: _HeightMap, xy: np.ndarray, radius: float) -> np.ndarray:
    """Per point (xy (n,2)): the highest filled cell whose centre is within radius + the cell's
    half diagonal of the point (as _HeightMap.near; taken conservatively from the point's cell
    centre, so that dense samples sharing a cell look it up once)."""
    reach = radius + 2.0 * hm.cell * 0.7072
    w = int(np.ceil(reach / hm.cell))
    ij_all = np.floor((xy - hm.lo) / hm.cell).astype(np.int64)
    # the cells as one integer each: np.unique on rows sorts lexically, several times slower
    lo = ij_all.min(axis=0)
    span = int(ij_all[:, 1].max() - lo[1]) + 1
    key, inv = np.unique((ij_all[:, 0] - lo[0]) * span + (ij_all[:, 1] - lo[1]),
                         return_inverse=True)
    ij = np.column_stack((key // span + lo[0], key % span + lo[1]))
    out = np.full(ij.shape[0], -np.inf)
    for di in range(-w, w + 1):
        for dj in range(-w, w + 1):
            if np.hypot(di, dj) * hm.cell > reach:     # no point of the cell within radius
                continue
            c = ij + (di, dj)
            ok = np.all((c >= 0) & (c < hm.shape), axis=1)
            z = np.full(ij.shape[0], -np.inf)
            z[ok] = hm.z[c[ok, 0], c[ok, 1]]
            out = np.maximum(out, z)
    return out[inv.ravel()]


def _profile_at(profiles, t: np.ndarray) -> np.ndarray:
    """Positions (len(t), dof) of a ruckig trajectory's per-joint profiles (rest to rest: seven
    constant-jerk phases each) at times t."""
    q = np.empty((t.size, len(profiles)))
    for k, pr in enumerate(profiles):
        dur = np.asarray(pr.t, float)
        edges = np.concatenate(([0.0], np.cumsum(dur)))
        ph = np.clip(np.searchsorted(edges, t, side="right") - 1, 0, 6)
        tau = np.clip(t - edges[ph], 0.0, dur[ph])
        p0, v0 = np.asarray(pr.p, float)[ph], np.asarray(pr.v, float)[ph]
        a0, j = np.asarray(pr.a, float)[ph], np.asarray(pr.j, float)[ph]
        q[:, k] = p0 + tau * (v0 + tau * (a0 / 2.0 + tau * j / 6.0))
    return q


def _joint_move(q0: np.ndarray, q1: np.ndarray, vel: np.ndarray, acc: np.ndarray, jerk: np.ndarray,
                fk: FkFn, step_m: float, min_move_s: float = 0.0) -> dict:
    """Jerk-limited joint-space move rest to rest (ruckig, all joints synchronised), sampled at
    equal times. Equal sampling of the profile keeps finite differences in limits: a first
    difference is a mean velocity, a second one a weighted mean acceleration.

    min_move_s = 0: rows <= _JOINT_ROW_S and <= step_m of TCP path apart, the TCP checked on the
    profile _CHECK_SUB times as densely. min_move_s > 0: rows as close as the shortest move
    allows (>= min_move_s apart; a fast wrist turn at 500 mm/s of TCP speed sampled every 5 mm
    would be a move every 10 ms), and the TCP checked on both the profile and the joint-linear
    path between the rows, which is what `MoveAbsJ` between them drives (xyz_dense holds both)."""
    from ruckig import InputParameter, Result, Ruckig, Trajectory as RuckigTrajectory

    otg, traj, inp = Ruckig(6), RuckigTrajectory(6), InputParameter(6)
    inp.current_position, inp.target_position = q0.tolist(), q1.tolist()
    inp.current_velocity = inp.current_acceleration = [0.0] * 6
    inp.target_velocity = inp.target_acceleration = [0.0] * 6
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = vel.tolist(), acc.tolist(), jerk.tolist()
    res = otg.calculate(inp, traj)
    prs = traj.profiles[0]
    if res not in (Result.Working, Result.Finished) or any(p.brake.duration > 0 for p in prs):
        raise InfeasiblePlan(f"ruckig could not time a joint-space reconfiguration move: {res}")
    dur = max(float(traj.duration), _MIN_MOVE_S)
    if min_move_s > 0:
        # a hair over the minimum, so that the rows' rounded times keep every move above it
        n = max(1, int(np.floor(dur / (min_move_s * (1.0 + 1e-6)))))
        sub = _SPARSE_CHECK_SUB
        t = np.linspace(0.0, dur, n * sub + 1)
        qd = _profile_at(prs, np.minimum(t, float(traj.duration)))
        qd[0], qd[-1] = q0, q1
        knots = qd[::sub]
        f = (np.arange(n * sub) % sub / sub)[:, None]
        seg = np.arange(n * sub) // sub
        q_lin = knots[seg] + f * (knots[seg + 1] - knots[seg])
        xd = np.asarray(fk(qd)[0], float)
        x_check = np.vstack((xd, np.asarray(fk(q_lin)[0], float)))
    else:
        n = max(1, int(np.ceil(dur / _JOINT_ROW_S - 1e-9)))
        sub = _CHECK_SUB
        for _ in range(4):
            t = np.linspace(0.0, dur, n * sub + 1)
            qd = _profile_at(prs, np.minimum(t, float(traj.duration)))
            qd[0], qd[-1] = q0, q1
            xd = np.asarray(fk(qd)[0], float)
            # the TCP path length over each row interval (its dense polyline) bounds the chord
            arc = np.add.reduceat(np.linalg.norm(np.diff(xd, axis=0), axis=1),
                                  np.arange(0, n * sub, sub))
            if arc.max() <= step_m:
                break
            n = int(np.ceil(n * arc.max() / step_m * 1.05))
        x_check = xd
    h = t[1] - t[0]
    v = np.zeros(t.size)
    v[1:-1] = np.linalg.norm(xd[2:] - xd[:-2], axis=1) / (2.0 * h)
    rows = slice(sub, None, sub)          # the rows after the start
    return dict(t=t[rows], q=qd[rows], v=v[rows], xyz_dense=x_check)


def _turn_to_vertical(quat: np.ndarray) -> np.ndarray:
    """The tool orientation turned by the smallest rotation that points its axis (z) straight
    down, spin kept: an upright tool swings least when the wrist turns."""
    from .kinematics import matrix_to_quat, quat_to_matrix
    R = quat_to_matrix(quat)
    axis = np.cross(R[:, 2], [0.0, 0.0, -1.0])          # sin(angle) * the turn's axis
    s, c = np.linalg.norm(axis), -R[2, 2]
    if s < 1e-9:
        return quat.copy()
    K = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    turn = np.eye(3) + K + K @ K * ((1.0 - c) / (s * s))    # Rodrigues, K = sin * [axis]x
    return matrix_to_quat(turn @ R)


def _lift_leg(p: np.ndarray, quat: np.ndarray, qn: np.ndarray, zs: float, up: bool,
              quat_top: np.ndarray | None, spec: TravelSpec):
    """Straight vertical leg between p and p at height zs on qn's branch (up: p excluded, top
    included; down: top included, p excluded), the tool turning from quat at p to quat_top at the
    top (None: no turn). (xyz, quat, q) or None where the IK has no continuous path."""
    n = max(1, int(np.ceil((zs - p[2]) / spec.travel_step_m - 1e-9)))
    if quat_top is not None:
        turn = np.degrees(2.0 * np.arccos(min(1.0, abs(float(quat @ quat_top)))))
        n = max(n, int(np.ceil(turn / spec.travel_step_deg - 1e-9)))
    f = np.arange(1, n + 1) / n if up else np.arange(0, n) / n
    h = f if up else 1.0 - f                      # height fraction: 0 at p, 1 at the top
    xyz = np.tile(p, (n, 1))
    xyz[:, 2] = p[2] + (zs - p[2]) * h
    quats = (np.tile(quat, (n, 1)) if quat_top is None
             else slerp(np.tile(quat, (n, 1)), np.tile(quat_top, (n, 1)), h))
    q = np.asarray(spec.ik(xyz, quats, np.tile(qn, (n, 1))), float)
    seq = np.vstack((qn, q)) if up else np.vstack((q, qn))
    if not np.all(np.isfinite(q)) or np.abs(np.diff(seq, axis=0)).max() > spec.travel_max_dq_rad:
        return None
    return xyz, quats, q


def _joint_route(knots: list, vel, acc, jerk, fk: FkFn, step: float, hm: "_HeightMap",
                 radius: float, clr: float, min_move_s: float = 0.0) -> tuple[dict, float]:
    """Rest-to-rest joint moves through the knots (joint vectors), as one piece: rows with the
    time from the first knot (at rest at every via) and the TCP's worst dip below what is
    printed nearby + clearance and below the bed + clearance (deficit, m; <= 0: clear)."""
    ts, qs, vs, deficit, t0 = [], [], [], -np.inf, 0.0
    for qa, qb in zip(knots[:-1], knots[1:]):
        mv = _joint_move(qa, qb, vel, acc, jerk, fk, step, min_move_s)
        xd = mv["xyz_dense"]
        need = np.maximum(_near_max(hm, xd[:, :2], radius) + clr, clr)
        deficit = max(deficit, float((need - xd[:, 2]).max()))
        v = mv["v"].copy()
        v[-1] = 0.0
        ts.append(mv["t"] + t0)
        qs.append(mv["q"])
        vs.append(v)
        t0 += float(mv["t"][-1])
    return dict(t=np.concatenate(ts), q=np.vstack(qs), v=np.concatenate(vs)), deficit


_SAFE_CAPS_M = (0.1, 0.3)   # highest safe heights of a reconfiguration above the part's top:
#                             every route under the first, then straight lifts under the second


def _reconfigure_one(pe, pb, qte, qtb, qe, qb, z_start: float, top: float, hm, spec,
                     vel, acc, jerk):
    """The first route that clears for one reconfiguring travel, searched in this order:
    1. lift straight (tool as at the run end), one joint move, lower straight; the safe height
       rises by the dip + clearance while under the first cap;
    2. the same with the tool turned upright on the way up and down (an upright tool swings
       least while the wrist turns);
    3. through a via configuration: at the safe height above either end or their midpoint, tool
       upright or as at either end, joints nearest either end or their mean;
    4. straight lifts up to the second cap.
    Returns (route dict, tried) or (None, tried)."""
    clr, step = spec.clearance_m, spec.travel_step_m
    upright_e, upright_b = _turn_to_vertical(qte), _turn_to_vertical(qtb)
    tried = 0

    def attempt(zs: float, cap: float, top_e, top_b, vias):
        nonlocal tried
        while True:
            tried += 1
            up = _lift_leg(pe, qte, qe, zs, True, top_e, spec)
            dn = _lift_leg(pb, qtb, qb, zs, False, top_b, spec)
            if up is None or dn is None:
                return None
            knots = [up[2][-1], *vias(zs, up[2][-1], dn[2][0]), dn[2][0]]
            if any(k is None for k in knots):
                return None
            mv, deficit = _joint_route(knots, vel, acc, jerk, spec.fk, step, hm,
                                       spec.radius_m, clr, spec.min_move_s)
            if deficit <= 1e-9:
                return dict(up=up, dn=dn, mv=mv, zs=zs)
            zs += deficit + clr
            if zs > cap:
                return None

    def no_via(zs, qa, qb_):
        return []

    def via(xy, quat, seed):
        def make(zs, qa, qb_):
            qn = {"e": qa, "b": qb_, "mid": 0.5 * (qa + qb_)}[seed]
            q = np.asarray(spec.ik(np.array([[xy[0], xy[1], zs]]), quat[None], qn[None]), float)[0]
            return [q if np.all(np.isfinite(q)) else None]
        return make

    cap1, cap2 = top + _SAFE_CAPS_M[0], top + _SAFE_CAPS_M[1]
    mid = 0.5 * (pe[:2] + pb[:2])
    routes = [(z_start, cap1, None, None, no_via), (z_start, cap1, upright_e, upright_b, no_via)]
    routes += [(z_start, cap1, te, tb, via(xy, quat, seed))
               for xy in (mid, pe[:2], pb[:2]) for quat in (upright_e, upright_b, qte, qtb)
               for seed in ("mid", "e", "b") for te, tb in ((None, None), (upright_e, upright_b))]
    high = max(z_start, cap1)
    routes += [(high, cap2, None, None, no_via), (high, cap2, upright_e, upright_b, no_via)]
    for args in routes:
        r = attempt(*args)
        if r is not None:
            return r, tried
    return None, tried


def _reconfigure_travels(traj: Trajectory, travels: np.ndarray, e_rows: np.ndarray,
                         b_rows: np.ndarray, z0: np.ndarray, pts: np.ndarray, pts_run: np.ndarray,
                         spec: TravelSpec, lim: TimingLimits) -> dict:
    """Travels with no continuous Cartesian joint path (branch change, spin jump): lifted on the
    ending run's branch to a safe height, a jerk-limited joint-space move to the next run's
    start lifted to that height on ITS branch, lowered. The joint move's TCP is no straight line,
    so it is checked densely against what is printed so far (pts up to motion `travels[i]`,
    cells within radius_m) + clearance and the bed; where it dips, the safe height goes up, and
    other routes are searched (_reconfigure_one) before the plan is declared infeasible.
    Points as _travel_paths (piece 3: the joint move, with t_j / v_j from its start)."""
    vel = np.asarray(lim.vel_rad_s, float) * lim.vel_scale * (1.0 - 1e-6)
    acc = np.asarray(lim.acc_rad_s2, float) * (1.0 - 1e-6)
    jerk = (np.asarray(lim.jerk_rad_s3, float) if lim.jerk_rad_s3 is not None else 10.0 * acc)
    key = None
    if spec.memo is not None:
        ends = np.concatenate((e_rows, b_rows))
        key = _digest(travels, traj.xyz_m[ends], np.asarray(traj.quat_wxyz)[ends],
                      np.asarray(traj.q_rad)[ends], z0, pts, pts_run, vel, acc, jerk,
                      [spec.clearance_m, spec.radius_m, spec.travel_step_m, spec.travel_step_deg,
                       spec.travel_max_dq_rad, spec.min_move_s], [id(spec.ik), id(spec.fk)])
        if key in spec.memo:
            return spec.memo[key]
    out = _reconfigure_all(traj, travels, e_rows, b_rows, z0, pts, pts_run, spec, vel, acc, jerk)
    if key is not None:
        spec.memo[key] = out
    return out


def _digest(*arrays) -> bytes:
    import hashlib
    h = hashlib.blake2b(digest_size=20)
    for a in arrays:
        a = np.ascontiguousarray(np.asarray(a, np.float64))
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.digest()


def _reconfigure_all(traj: Trajectory, travels: np.ndarray, e_rows: np.ndarray, b_rows: np.ndarray,
                     z0: np.ndarray, pts: np.ndarray, pts_run: np.ndarray, spec: TravelSpec,
                     vel: np.ndarray, acc: np.ndarray, jerk: np.ndarray) -> dict:
    hm = _HeightMap(pts, max(spec.radius_m * 0.5, 1e-4))
    filled = 0
    top = float(pts[:, 2].max())
    clr = spec.clearance_m
    parts = []
    z_safe = np.zeros(travels.size)
    for i, r in enumerate(travels):
        hi = int(np.searchsorted(pts_run, r, side="right"))
        hm.add(slice(filled, hi))
        filled = max(filled, hi)
        e, b = e_rows[i], b_rows[i]
        pe, pb = traj.xyz_m[e], traj.xyz_m[b]
        qte, qtb = np.asarray(traj.quat_wxyz[e], float), np.asarray(traj.quat_wxyz[b], float)
        qe, qb = np.asarray(traj.q_rad[e], float), np.asarray(traj.q_rad[b], float)
        zs = max(float(z0[i]), max(pe[2], pb[2]) + clr)
        route, tried = _reconfigure_one(pe, pb, qte, qtb, qe, qb, zs, top, hm, spec,
                                        vel, acc, jerk)
        if route is None:
            raise InfeasiblePlan(
                f"a travel needing a joint-space reconfiguration (IK branch or spin change) "
                f"finds no safe height up to {_SAFE_CAPS_M[-1] * 1e3:.0f} mm above the part "
                f"({tried} routes tried: straight and upright lifts, via configurations; from "
                f"({pe[0] * 1e3:.1f}, {pe[1] * 1e3:.1f}, {pe[2] * 1e3:.1f}) mm, layer "
                f"{int(traj.layer[b])})", payload=[int(r)])
        (x_up, qt_up, q_up), (x_dn, qt_dn, q_dn), mv = route["up"], route["dn"], route["mv"]
        z_safe[i] = route["zs"]
        nj = mv["t"].size
        # the lower's first point is the joint move's end; the last is the next start itself
        x_dn_pts = np.vstack((x_dn[1:], pb[None]))
        q_dn_pts = np.vstack((q_dn[1:], qb[None]))
        qt_dn_pts = np.vstack((qt_dn[1:], qtb[None]))
        xj, qtj = (np.asarray(v, float) for v in spec.fk(mv["q"]))
        nu, nd = x_up.shape[0], x_dn_pts.shape[0]
        nan = np.full(nu + nj + nd, np.nan)
        tj, vj = nan.copy(), nan.copy()
        tj[nu:nu + nj], vj[nu:nu + nj] = mv["t"], mv["v"]
        parts.append(dict(xyz=np.vstack((x_up, xj, x_dn_pts)), quat=np.vstack((qt_up, qtj, qt_dn_pts)),
                          q=np.vstack((q_up, mv["q"], q_dn_pts)), travel=np.full(nu + nj + nd, r),
                          piece=np.repeat([0, 3, 2], [nu, nj, nd]), t_j=tj, v_j=vj))
    cat = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    cat["z_safe"] = z_safe
    return cat


def _merge_paths(tp: dict, fb: dict, bad: np.ndarray) -> dict:
    """The Cartesian paths with the failed travels' points replaced by their reconfigurations."""
    keep = ~bad[tp["travel"]]
    P = int(keep.sum())
    out = {}
    for k in ("xyz", "quat", "q", "travel", "piece"):
        out[k] = np.concatenate((tp[k][keep], fb[k]))
    out["t_j"] = np.concatenate((np.full(P, np.nan), fb["t_j"]))
    out["v_j"] = np.concatenate((np.full(P, np.nan), fb["v_j"]))
    order = np.lexsort((np.arange(out["travel"].size), out["travel"]))
    out = {k: v[order] for k, v in out.items()}
    tid = out["travel"]
    out["last"] = np.flatnonzero(np.concatenate((tid[1:] != tid[:-1], [True])))
    return out


def _time_travels(traj: Trajectory, e_rows: np.ndarray, b_rows: np.ndarray, z_tr: np.ndarray,
                  direct: np.ndarray, spec: TravelSpec, lim: TimingLimits,
                  printed: tuple[np.ndarray, np.ndarray] | None = None) -> dict:
    """Travel motions between runs (run end e_rows -> next run start b_rows): Cartesian paths
    (_travel_paths), each leg (lift, across, lower) timed rest to rest by a jerk-limited ruckig
    profile of its arc length, within limits that keep the rows' joint velocity and acceleration
    (module notes). A joint-space move between the lifted points would not do: the TCP of a
    turning wrist with an angled nozzle swings centimetres off the straight line, into the part.
    Only a travel without a continuous Cartesian joint path is reconfigured in joint space, above
    a checked safe height (_reconfigure_travels; printed: the knots' xyz and motion index)."""
    T = e_rows.size
    ret_t = spec.retract_mm / spec.retract_mm_s if spec.retract_mm > 0 else 0.0
    f_tr = np.asarray(traj.feed_m_s, float)[b_rows]
    v_travel = np.where(np.isfinite(f_tr) & (f_tr > 0), np.minimum(f_tr, spec.travel_speed_m_s),
                        spec.travel_speed_m_s)
    tp = _travel_paths(traj, e_rows, b_rows, z_tr, direct, spec, ret_t)
    bad = ~tp["ok"]
    z_safe = np.full(T, np.nan)
    if bad.any():
        if printed is None:
            printed = (traj.xyz_m, np.zeros(len(traj), np.int64))
        fb_t = np.flatnonzero(bad)
        fb = _reconfigure_travels(traj, fb_t, e_rows[fb_t], b_rows[fb_t], z_tr[fb_t], printed[0],
                                  printed[1], spec, lim)
        z_safe[fb_t] = fb["z_safe"]
        tp = _merge_paths(tp, fb, bad)
    else:
        tp["t_j"] = tp["v_j"] = np.full(tp["travel"].size, np.nan)
    tid, piece, q, xyz = tp["travel"], tp["piece"], tp["q"], tp["xyz"]
    P = tid.size
    # the segment arriving at every path point (a travel's first from the run end)
    first = np.concatenate(([0], tp["last"][:-1] + 1))
    q_prev = np.empty_like(q)
    x_prev = np.empty_like(xyz)
    q_prev[1:], x_prev[1:] = q[:-1], xyz[:-1]
    q_prev[first] = np.asarray(traj.q_rad, float)[e_rows]
    x_prev[first] = traj.xyz_m[e_rows]
    ds = np.maximum(np.linalg.norm(xyz - x_prev, axis=1), _MIN_SEG_M)
    d = (q - q_prev) / ds[:, None]
    # legs: the runs of points of one travel and piece
    leg_start = np.ones(P, bool)
    leg_start[1:] = (tid[1:] != tid[:-1]) | (piece[1:] != piece[:-1])
    leg_last = np.ones(P, bool)
    leg_last[:-1] = leg_start[1:]
    leg = np.cumsum(leg_start) - 1
    starts = np.flatnonzero(leg_start)
    cs = np.cumsum(ds)
    s = cs - (cs - ds)[starts][leg]
    length = s[leg_last]
    l_tid, l_piece = tid[starts], piece[starts]
    vel = np.asarray(lim.vel_rad_s, float) * lim.vel_scale
    acc = np.asarray(lim.acc_rad_s2, float)
    v_max, a_max = _leg_limits(d, ds, leg_start, leg_last, v_travel[l_tid], vel, acc,
                               lim.tcp_acc_m_s2)
    jerk = spec.travel_jerk_m_s3 if spec.travel_jerk_m_s3 is not None else 10.0 * lim.tcp_acc_m_s2
    j_max = np.full(starts.size, float(jerk))
    # the lift and the lower take at least the retract time
    min_dur = np.where(l_piece != 1, ret_t, 0.0)
    # joint-space legs (piece 3) keep their own 6-DOF profile; in the 1-DOF table they stand still
    cart = l_piece != 3
    nl = starts.size
    prof = dict(t=np.zeros((nl, 7)), j=np.zeros((nl, 7)), p=np.zeros((nl, 8)), v=np.zeros((nl, 8)),
                a=np.zeros((nl, 8)))
    pc = _ruckig_legs(length[cart], v_max[cart], a_max[cart], j_max[cart], min_dur[cart])
    for key in prof:
        prof[key][cart] = pc[key]
    jl = piece == 3
    if jl.any():
        prof["t"][~cart, 0] = tp["t_j"][jl & leg_last]
    leg_dur = prof["t"].sum(axis=1)
    t_leg, v_pt = _invert_profile(prof, leg, s)
    t_leg[jl], v_pt[jl] = tp["t_j"][jl], tp["v_j"][jl]
    t_leg[leg_last], v_pt[leg_last] = leg_dur, 0.0      # exactly at rest at every leg's end
    # legs follow each other inside a travel
    cdur = np.cumsum(leg_dur)
    t_first_leg = np.concatenate(([0.0], cdur[:-1]))
    leg_off = t_first_leg - t_first_leg[np.searchsorted(l_tid, l_tid)]
    dur = np.bincount(l_tid, weights=leg_dur, minlength=T)
    t_pt = leg_off[leg] + t_leg
    lift_end = np.bincount(l_tid, weights=np.where(l_piece == 0, leg_dur, 0.0), minlength=T)
    lower_s = np.bincount(l_tid, weights=np.where(l_piece == 2, leg_dur, 0.0), minlength=T)
    low = piece == 2
    e = np.zeros(P)
    if spec.retract_mm > 0:
        e = np.where(piece == 0, -spec.retract_mm / np.maximum(lift_end[tid], 1e-9), e)
        e = np.where(low, spec.retract_mm / np.maximum(lower_s[tid], 1e-9), e)
    keep = np.ones(P, bool)
    keep[tp["last"]] = False                          # the next start is a row of its own
    q_row = q[keep]
    xyz_r, quat_r = spec.fk(q_row) if keep.any() else (np.zeros((0, 3)), np.zeros((0, 4)))
    rows_out = dict(q=q_row, xyz=np.asarray(xyz_r, float), quat=np.asarray(quat_r, float),
                    t=t_pt[keep], v=v_pt[keep], e=e[keep], travel=tid[keep])
    legs = dict(travel=l_tid, piece=l_piece, t0=leg_off, length=length, v_max=v_max, a_max=a_max,
                j_max=j_max, prof=prof)
    return dict(duration=dur, lower_s=lower_s, rows=rows_out, legs=legs, z_safe=z_safe,
                reconfigured=bad)


_APPROACH_MIN_M = 5.0e-3   # lowest approach/depart height tried before giving up on it


def _vertical_leg(p0: np.ndarray, quat: np.ndarray, q0: np.ndarray, h: float, up: bool,
                  spec: TravelSpec, lim: TimingLimits, v_cap: float, min_dur: float):
    """One straight vertical leg between p0 (joints q0) and p0 + h z, rest to rest, sampled
    every travel_step_m with joints by IK near q0 (the run's branch), timed by the same ruckig
    1-DOF profile and joint-limit-derived bounds as every travel leg. up: from p0 to the top
    (a depart); else from the top down to p0 (an approach). Returns the rows that are not p0
    (approach: the top and the samples above p0; depart: the samples and the top), each with
    its time from the leg's start and speed, and the leg's duration; None without a continuous
    joint path."""
    n = max(1, int(np.ceil(h / spec.travel_step_m - 1e-9)))
    f = np.arange(n + 1) / n                       # 0: p0 ... 1: the top
    xyz = np.repeat(p0[None], n + 1, axis=0)
    xyz[:, 2] += f * h
    if not up:
        xyz, f = xyz[::-1], f[::-1]
    q = np.empty((n + 1, 6))
    at_p0 = f == 0.0
    q[at_p0] = q0
    q[~at_p0] = np.asarray(spec.ik(xyz[~at_p0], np.repeat(quat[None], n, axis=0),
                                   np.repeat(q0[None], n, axis=0)), float)
    if not np.all(np.isfinite(q)) or np.abs(np.diff(q, axis=0)).max() > spec.travel_max_dq_rad:
        return None
    # points after the leg's start, with their arriving segments (as in _time_travels)
    ds = np.maximum(np.linalg.norm(np.diff(xyz, axis=0), axis=1), _MIN_SEG_M)
    d = np.diff(q, axis=0) / ds[:, None]
    P = n
    leg_start = np.zeros(P, bool)
    leg_start[0] = True
    leg_last = np.zeros(P, bool)
    leg_last[-1] = True
    vel = np.asarray(lim.vel_rad_s, float) * lim.vel_scale
    acc = np.asarray(lim.acc_rad_s2, float)
    v_max, a_max = _leg_limits(d, ds, leg_start, leg_last, np.array([v_cap]), vel, acc,
                               lim.tcp_acc_m_s2)
    jerk = spec.travel_jerk_m_s3 if spec.travel_jerk_m_s3 is not None else 10.0 * lim.tcp_acc_m_s2
    s = np.cumsum(ds)
    prof = _ruckig_legs(s[-1:], v_max, a_max, np.array([float(jerk)]), np.array([min_dur]))
    t, v = _invert_profile(prof, np.zeros(P, np.int64), s)
    dur = float(prof["t"].sum())
    t[-1], v[-1] = dur, 0.0
    t = np.concatenate(([0.0], t))
    v = np.concatenate(([0.0], v))
    keep = ~at_p0
    return dict(q=q[keep], t=t[keep], v=v[keep], dur=dur)


def _approach_depart(first: dict, last: dict, spec: TravelSpec | None, lim: TimingLimits,
                     ret_t: float) -> tuple[dict | None, dict | None, list[str]]:
    """The approach from above onto the program's first point and the depart upward from its
    last (both straight vertical legs of `approach_m`, same tool orientation). first/last:
    xyz, quat, q, feed of the row. Where the IK has no continuous path the height is halved,
    down to 5 mm; below that the leg is skipped with a note. The approach moves no filament
    (the program starts with the filament as the operator primed it); the depart retracts
    `retract_mm` over the lift, as every travel lift does."""
    notes: list[str] = []
    if spec is None or spec.approach_m <= 0:
        return None, None, notes
    legs = []
    for name, row, up in (("approach", first, False), ("depart", last, True)):
        f = row["feed"]
        v_cap = min(f, spec.travel_speed_m_s) if np.isfinite(f) and f > 0 else spec.travel_speed_m_s
        h, leg = float(spec.approach_m), None
        while h >= _APPROACH_MIN_M - 1e-12:
            leg = _vertical_leg(row["xyz"], row["quat"], row["q"], h, up, spec, lim, v_cap,
                                ret_t if up else 0.0)
            if leg is not None:
                break
            h *= 0.5
        if leg is None:
            notes.append(f"{name} skipped: no continuous IK path {_APPROACH_MIN_M * 1e3:g} mm or "
                         f"more above the {'last' if up else 'first'} point")
        else:
            if h < spec.approach_m:
                notes.append(f"{name} lowered to {h * 1e3:.3g} mm (no IK path higher)")
            leg["h"] = h
            xyz, quat = spec.fk(leg["q"])
            leg["xyz"], leg["quat"] = np.asarray(xyz, float), np.asarray(quat, float)
            leg["e"] = np.full(leg["t"].size, -spec.retract_mm / max(leg["dur"], 1e-9)
                               if up and spec.retract_mm > 0 else 0.0)
        legs.append(leg)
    return legs[0], legs[1], notes


def _tilt_deg(quat: np.ndarray) -> np.ndarray:
    w, x, y, z = quat.T
    zz = 1.0 - 2.0 * (x * x + y * y)       # z component of the tool z axis
    return np.degrees(np.arccos(np.clip(-zz, -1.0, 1.0)))


# ----------------------------------------------------------------------------------------------
# the stage

def time_trajectory(traj: Trajectory, limits: TimingLimits, travel: TravelSpec | None = None, *,
                    solver: str = "reachability", keep_profile: bool = False,
                    progress: Progress = None,
                    stand_s: np.ndarray | None = None) -> tuple[Trajectory, TimingReport]:
    """Time the orient stage's trajectory: TOPP-RA on every extrusion run, Cartesian travel between.

    Input rows: each run's start point (the non-extruding row before its first extruding row)
    and its extruding rows (same run id), with continuous joints. Rows that are neither are
    dropped: the travel between runs is planned here. Returns the timed trajectory (t_s, v_m_s,
    e_rate_mm_s filled; travel rows inserted) and the report. `travel` is required when there is
    more than one run. Short travels that need no lift are chained (see the module notes): no
    rows are inserted for them, and the robot does not stop there. `stand_s` (M,) marks rows
    where the robot must stand (G4 dwells, `planner.dwell`): no travel touching one is chained.
    """
    M = len(traj)
    firsts, lasts = _find_runs(traj)
    if firsts.size == 0:
        raise InputError("nothing to time: the trajectory has no extrusion run")
    n_runs = firsts.size
    if n_runs > 1 and travel is None:
        raise ValueError("more than one run: travel planning needs a TravelSpec (ik, fk)")
    if progress:
        progress(0, M)
    chain = np.zeros(max(n_runs - 1, 0), bool)
    chain_feed = np.zeros(chain.size)
    if n_runs > 1:
        rows0, run0, _ = _run_rows(firsts, lasts)
        cand = _chain_candidates(traj, lasts[:-1], firsts[1:] - 1, travel)
        if travel.stand_rows is not None and travel.stand_rows.size:
            src = np.asarray(traj.source_row)
            cand &= ~(np.isin(src[lasts[:-1]], travel.stand_rows)
                      | np.isin(src[firsts[1:] - 1], travel.stand_rows))
        if stand_s is not None:         # a dwell: the robot stands at that run end or start point
            cand = cand & (stand_s[lasts[:-1]] <= 0) & (stand_s[firsts[1:] - 1] <= 0)
        cand, chain_feed = _chain_joints(traj, lasts[:-1], firsts[1:] - 1, cand, travel, limits)
        if travel.min_move_s > 0:
            hop = np.linalg.norm(traj.xyz_m[firsts[1:] - 1] - traj.xyz_m[lasts[:-1]], axis=1)
            chain_feed = np.where(hop > 0, np.minimum(chain_feed, hop / travel.min_move_s),
                                  chain_feed)
        z_all, direct_all, chain = _travel_heights(traj.xyz_m, rows0, run0, cand, travel,
                                                   normal=np.asarray(traj.normal, float)[rows0])
        chain_feed = np.where(chain, chain_feed, 0.0)
    k = _knots(traj, firsts, lasts, limits, chain, chain_feed)
    R = int(k.run[-1]) + 1                          # motions: runs joined by chained travels
    unchained = np.flatnonzero(~chain)
    tb = _time_blocks(k, limits, solver, keep_profile)
    if progress:
        progress(M // 2, M)

    run_time = tb["run_time"]

    # travel
    kfirst = np.flatnonzero(k.first)
    klast = np.flatnonzero(k.last)
    trav_dur = np.zeros(max(R - 1, 0))
    lift_m = np.zeros(max(R - 1, 0))
    z_tr = np.zeros(max(R - 1, 0))
    travel_rows = None
    travel_profile = None
    if R > 1:
        z_tr, direct = z_all[unchained], direct_all[unchained]
        e_rows, b_rows = k.rows[klast[:-1]], k.rows[kfirst[1:]]
        trv = _time_travels(traj, e_rows, b_rows, z_tr, direct, travel, limits,
                            printed=(traj.xyz_m[k.rows], k.run))
        reconf = trv["reconfigured"]
        z_tr = np.where(reconf, trv["z_safe"], z_tr)
        lift_m = np.where(direct & ~reconf, 0.0, z_tr - traj.xyz_m[e_rows, 2])
        trav_dur, lower_dur = trv["duration"], trv["lower_s"]
        travel_rows = trv["rows"]
    # global clock: run r starts after all earlier runs and travels
    run_start = np.zeros(R)
    if R > 1:
        run_start[1:] = np.cumsum(run_time[:-1] + trav_dur)
    if progress:
        progress(int(M * 0.9), M)
    if keep_profile and R > 1:
        lg = trv["legs"]
        pr = lg["prof"]
        travel_profile = TravelProfile(
            travel=lg["travel"], piece=lg["piece"],
            t0_s=run_start[1:][lg["travel"]] - trav_dur[lg["travel"]] + lg["t0"],
            length_m=lg["length"], v_max_m_s=lg["v_max"], a_max_m_s2=lg["a_max"],
            j_max_m_s3=lg["j_max"], phase_t_s=pr["t"], phase_j=pr["j"], p=pr["p"], v=pr["v"],
            a=pr["a"])

    # rows: run knots and travel samples interleaved
    knot_t = tb["knot_tl"] + run_start[k.run]
    knot_v = tb["knot_v"]
    e_per_m = np.asarray(traj.e_per_m, float)[k.rows]
    # the rate on a segment is its filament over its time (e per m x mean TCP speed), so each
    # segment deposits exactly the G-code's amount, also one that starts and ends at rest
    seg_dt = np.zeros(k.rows.size)
    seg_dt[1:] = np.diff(knot_t)
    seg_dt[k.first] = 1.0
    knot_e = np.where(k.ext, e_per_m * k.seg_len / np.maximum(seg_dt, 1e-12), 0.0)  # chained: off
    if R > 1 and travel.retract_mm > 0:
        un = np.where(lower_dur > 0, travel.retract_mm / np.maximum(lower_dur, 1e-9), 0.0)
        knot_e[kfirst[1:]] = un
    n_knots = np.bincount(k.run, minlength=R)
    n_trav = np.bincount(travel_rows["travel"], minlength=R - 1) if R > 1 else np.zeros(0, int)
    block = np.empty(2 * R - 1, np.int64)
    block[0::2] = n_knots
    block[1::2] = n_trav
    bstart = np.concatenate(([0], np.cumsum(block)[:-1]))
    N = int(block.sum())
    knot_pos = bstart[0::2][k.run] + (np.arange(k.run.size) - np.concatenate(([0], np.cumsum(n_knots)[:-1]))[k.run])
    is_knot = np.zeros(N, bool)
    is_knot[knot_pos] = True
    src = np.full(N, -1, np.int64)
    src[knot_pos] = k.rows
    out = {}
    for name in ("xyz_m", "quat_wxyz", "normal", "tilt_deg", "q_rad", "extrude", "layer", "run",
                 "feed_m_s", "e_per_m", "source_row", "branch", "unreachable", "feed_end_m_s"):
        if getattr(traj, name) is None:     # feed_end_m_s is optional; travel rows get 0
            continue
        arr = np.asarray(getattr(traj, name))
        o = np.zeros((N,) + arr.shape[1:], dtype=arr.dtype)
        o[knot_pos] = arr[k.rows]
        out[name] = o
    t_out = np.zeros(N)
    v_out = np.zeros(N)
    e_out = np.zeros(N)
    t_out[knot_pos] = knot_t
    v_out[knot_pos] = knot_v
    e_out[knot_pos] = knot_e
    if R > 1 and travel_rows["q"].shape[0]:
        tr = travel_rows
        within = np.arange(tr["travel"].size) - np.concatenate(([0], np.cumsum(n_trav)[:-1]))[tr["travel"]]
        pos = bstart[1::2][tr["travel"]] + within
        end_row = k.rows[klast[:-1]][tr["travel"]]
        next_row = k.rows[kfirst[1:]][tr["travel"]]
        out["xyz_m"][pos] = tr["xyz"]
        out["quat_wxyz"][pos] = tr["quat"]
        out["normal"][pos] = np.asarray(traj.normal)[end_row]
        out["tilt_deg"][pos] = _tilt_deg(tr["quat"])
        out["q_rad"][pos] = tr["q"]
        out["extrude"][pos] = False
        out["layer"][pos] = np.asarray(traj.layer)[next_row]
        out["run"][pos] = -1
        out["feed_m_s"][pos] = tr["v"]
        out["e_per_m"][pos] = 0.0
        out["source_row"][pos] = -1
        out["branch"][pos] = np.asarray(traj.branch)[next_row]
        out["unreachable"][pos] = 0
        t_out[pos] = run_start[1:][tr["travel"]] - trav_dur[tr["travel"]] + tr["t"]
        v_out[pos] = tr["v"]
        e_out[pos] = tr["e"]
    ret_t = travel.retract_mm / travel.retract_mm_s if travel is not None and travel.retract_mm > 0 else 0.0
    f0 = float(np.asarray(traj.feed_m_s, float)[k.rows[0]])
    ends = [dict(xyz=out["xyz_m"][i].astype(float), quat=np.asarray(out["quat_wxyz"][i], float),
                 q=np.asarray(out["q_rad"][i], float), feed=f0) for i in (0, N - 1)]
    app, dep, notes = _approach_depart(ends[0], ends[1], travel, limits, ret_t)
    n_app = app["t"].size if app is not None else 0
    app_s = app["dur"] if app is not None else 0.0
    dep_s = dep["dur"] if dep is not None else 0.0
    if app is not None or dep is not None:
        t_out = t_out + app_s                       # the clock starts at the approach's top
        pieces = [(leg, i, t0) for leg, i, t0 in ((app, 0, 0.0), (dep, N - 1, float(t_out[-1])))
                  if leg is not None]
        extra = {}
        for leg, i, t0 in pieces:
            m = leg["t"].size
            ex = dict(xyz_m=leg["xyz"], quat_wxyz=leg["quat"],
                      normal=np.repeat(out["normal"][i:i + 1], m, axis=0), tilt_deg=_tilt_deg(leg["quat"]),
                      q_rad=leg["q"], extrude=np.zeros(m, bool), layer=np.full(m, out["layer"][i]),
                      run=np.full(m, -1), feed_m_s=leg["v"], e_per_m=np.zeros(m),
                      source_row=np.full(m, -1), branch=np.full(m, out["branch"][i]),
                      unreachable=np.zeros(m), t_s=t0 + leg["t"], v_m_s=leg["v"], e_rate_mm_s=leg["e"])
            if "feed_end_m_s" in out:
                ex["feed_end_m_s"] = np.zeros(m)
            extra[i] = {key: np.asarray(val).astype(out[key].dtype if key in out else float)
                        for key, val in ex.items()}
        cols = dict(out, t_s=t_out, v_m_s=v_out, e_rate_mm_s=e_out)
        for key in cols:
            parts = [extra[0][key]] if 0 in extra and app is not None else []
            parts.append(cols[key])
            if dep is not None:
                parts.append(extra[N - 1][key])
            cols[key] = np.concatenate(parts)
        out = {key: cols[key] for key in out}
        t_out, v_out, e_out = cols["t_s"], cols["v_m_s"], cols["e_rate_mm_s"]
        knot_pos = knot_pos + n_app
        run_start = run_start + app_s
        if travel_profile is not None:
            travel_profile = replace(travel_profile, t0_s=travel_profile.t0_s + app_s)
    timed = Trajectory(**out, t_s=t_out, v_m_s=v_out, e_rate_mm_s=e_out)
    if np.any(np.diff(t_out) <= 0):
        bad = int(np.flatnonzero(np.diff(t_out) <= 0)[0])
        raise InfeasiblePlan(f"timing produced a non-increasing clock at row {bad + 1}")

    # speed statistics and dips (computed per block)
    st = tb["stats"]
    total_len = st["total"]
    frac = lambda key: float(st[key] / total_len) if total_len > 0 else 1.0
    d = tb["dips"]
    r_start, r_end = knot_pos[d["k_start"]], knot_pos[d["k_end"]]
    dips = Dips(layer=out["layer"][r_end].astype(np.int32), run=d["run"].astype(np.int32),
                start_row=r_start, end_row=r_end, s_m=d["s"], length_m=d["length"],
                min_speed_m_s=d["vmin"], feed_m_s=d["feed"], cause=d["cause"].astype(np.int8))
    profile = None
    if keep_profile:
        parts = []
        for r0, gr, sol, t_local, iv, feed_iv in tb["profile"]:
            feed_g = np.zeros(gr.s.size)
            feed_g[iv] = feed_iv
            parts.append((gr.s, gr.run + r0, t_local + run_start[gr.run + r0], sol["sd"], feed_g,
                          gr.qp, gr.c, sol["u"], gr.has_iv))
        cat = [np.concatenate(x) for x in zip(*parts)]
        profile = SpeedProfile(*cat)
    chained_s = tb["chained_s"]
    lift_all = np.zeros(chain.size)
    z_all_out = np.zeros(chain.size)
    reconf_all = np.zeros(chain.size, bool)
    if R > 1:
        reconf_all[unchained] = reconf
    if chain.size:
        ends = traj.xyz_m[lasts[:-1], 2]
        begs = traj.xyz_m[firsts[1:] - 1, 2]
        z_all_out = np.maximum(ends, begs)
        lift_all[unchained] = lift_m
        z_all_out[unchained] = z_tr
    # with corner_path_speed the statistics already measure the rounded corners
    zone_slow = 0.0 if limits.corner_path_speed else _zone_slow_length(k, tb["knot_v"])
    rep = TimingReport(cycle_s=float(t_out[-1] - t_out[0]), extrusion_s=float(run_time.sum()) - chained_s,
                       travel_s=float(trav_dur.sum()) + chained_s + app_s + dep_s,
                       extrusion_length_m=total_len,
                       within_tol_fraction=frac("ok"), ramp_fraction=frac("ramp"),
                       dip_fraction=frac("dip"), max_speed_error=st["max_err"], max_overspeed=st["over"],
                       dips=dips, lift_m=lift_all, travel_z_m=z_all_out, grid_points=tb["grid_points"],
                       dropped_rows=int(M - k.rows.size), solver=solver, profile=profile,
                       chained=chain, chained_s=chained_s, travel_profile=travel_profile,
                       reconfigured=reconf_all,
                       approach_m=app["h"] if app is not None else 0.0,
                       depart_m=dep["h"] if dep is not None else 0.0,
                       approach_s=app_s, depart_s=dep_s, notes=tuple(notes),
                       zone_slow_fraction=zone_slow / total_len if total_len > 0 else 0.0)
    if progress:
        progress(M, M)
    return timed, rep
