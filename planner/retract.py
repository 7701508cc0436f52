"""Retract and prime from the G-code as extruder actions where the robot stands.

A slicer pulls the filament back before a travel (E going back on a move without XY, a wipe
that retracts while it moves, firmware retraction G10: `firmware_mm`, the planner's retract
length, as the file does not say the firmware's) and pushes it forward before the next bead
(E forward without moving, G11). The planner replaces the G-code's travel moves with its
own (lift, across, lower), so the amounts are collected per gap between two extrusion runs: what
the G-code pulls back between the end of one run and the start of the next is one retract at the
run's last target, where the robot stands before the travel; what it pushes forward there is one
prime at the next run's start point, where the robot stands again after lowering onto it.

Each action is a row of its own in the timed trajectory (`add_standstill_actions`): the pose and
joints of the row before it, standing (v = 0), not extruding, run -1, source row -1, lasting the
filament over the G-code's filament speed for it (the F of its E-only moves; `default_mm_s`
where it gives none, as for a wipe), rounded up to whole milliseconds (a controller's WaitTime
resolution), with `e_rate_mm_s` the filament rate (< 0 retract). Its time is in `t_s` and so in
the cycle time. A row that does not move (`standing_rows`) is what the RAPID writer turns into
a wait at standstill with the extruder action, not a move.

Some files write a prime as an extruding move of a few nanometres from the run's start point
(the S4 sample: 1.8 mm of filament over 7 nm, its machine axes turning about the standing tip).
`prime_moves` finds them: an extruding move at a run's start shorter than `PRIME_MOVE_MM` with
more than `PRIME_E_PER_MM` of filament per mm of its length (no bead is that: 100 mm of
filament over 1 mm of path is a blob). Their filament counts as the gap's prime (at
`default_mm_s`: their F is the axes' speed, not the filament's), and `primes_as_standstill`
makes their rows start points, before any later stage sees them as a bead.

A standstill needs the robot to stop: travels the G-code retracts or primes on are never
chained (flown through without a stop) by the timing stage (`stand_rows`, given to it as
`TravelSpec.stand_rows`). An action that still finds the robot moving is counted as skipped.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .toolpath import Toolpath
from .trajectory import Trajectory

DEFAULT_RETRACT_MM_S = 40.0    # filament speed of a retract / prime whose G-code gives none
FIRMWARE_RETRACT_MM = 1.0      # a G10's length (the firmware's setting, not in the file)
_MOVE_EPS_MM = 1e-6            # a G-code row shorter than this does not move (as the reader)
_REST_M_S = 1e-6               # planned TCP speed below this: the robot stands
PRIME_MOVE_MM = 1e-3           # an extruding move at a run's start shorter than this ...
PRIME_E_PER_MM = 100.0         # ... with more filament per mm of its length is a prime


@dataclass(frozen=True)
class ActionReport:
    retracts: int              # retract actions in the plan
    primes: int
    retract_mm: float          # filament pulled back by them in all
    prime_mm: float
    standstill_s: float        # time they take (part of the cycle time)
    skipped: int               # G-code actions where the robot does not stand (chained hops)
    gcode_retract_mm: float    # what the G-code retracts between runs in all (the check)
    gcode_prime_mm: float

    def summary(self) -> dict:
        return {k: (round(v, 6) if isinstance(v, float) else v) for k, v in self.__dict__.items()}


def _move_lengths(tp: Toolpath) -> np.ndarray:
    d = np.zeros(len(tp))
    d[1:] = np.linalg.norm(np.diff(np.asarray(tp.xyz_mm, float), axis=0), axis=1)
    return d


def prime_moves(tp: Toolpath) -> np.ndarray:
    """(N,) Toolpath rows that are primes written as extruding moves: the leading rows of an
    extruding stretch (every row before them in it one too) shorter than PRIME_MOVE_MM, with
    more than PRIME_E_PER_MM filament per mm of their length."""
    ext = np.asarray(tp.extrude, bool)
    e = np.asarray(tp.e_mm, float)
    d = _move_lengths(tp)
    cand = ext & (d < PRIME_MOVE_MM) & (e > PRIME_E_PER_MM * d) & (e > 0)
    # leading: no extruding row that is not a candidate between the stretch's start and it
    bad = np.cumsum(ext & ~cand)
    bad_before = np.concatenate(([0], bad[:-1]))          # such rows before row i
    stretch_start = ext & ~np.concatenate(([False], ext[:-1]))
    start = np.maximum.accumulate(np.where(stretch_start, np.arange(len(tp)), 0))
    return cand & (bad == bad_before[start])


def _gap_sums(tp: Toolpath, default_mm_s: float, firmware_mm: float):
    """A function of Toolpath rows a < b (arrays; a may be -1) that gives the filament pulled
    back, its time, the filament pushed forward and its time, between the end of row a and the
    end of row b: the non-extruding moves a+1..b (primes written as moves among them) and the
    firmware retractions after rows a..b."""
    e = np.asarray(tp.e_mm, float)
    primes = prime_moves(tp)
    ext = np.asarray(tp.extrude, bool) & ~primes
    d = _move_lengths(tp)
    feed = np.asarray(tp.feed_mm_s, float)
    # an E-only move's F is the filament speed; a wipe's F is its XY speed, and so is a prime
    # move's (its machine axes move)
    speed = np.where((d < _MOVE_EPS_MM) & (feed > 0) & ~primes, feed, default_mm_s)
    back = np.where(~ext & (e < 0), -e, 0.0)
    fwd = np.where(~ext & (e > 0), e, 0.0)
    rows = [np.cumsum(x) for x in (back, back / speed, fwd, fwd / speed)]
    fw = tp.firmware_retract
    if fw is not None:
        # G10 / G11 after row i (the file does not say the firmware's length)
        f = np.asarray(fw, float) * firmware_mm
        pos = [np.cumsum(x) for x in (np.maximum(f, 0.0), np.maximum(f, 0.0) / default_mm_s,
                                      np.maximum(-f, 0.0), np.maximum(-f, 0.0) / default_mm_s)]
    else:
        pos = [np.zeros(len(tp))] * 4

    def window(a: np.ndarray, b: np.ndarray) -> list[np.ndarray]:
        at = lambda c, i: np.where(i >= 0, c[np.maximum(i, 0)], 0.0)  # noqa: E731
        return [at(r, b) - at(r, a) + at(p, b) - at(p, a - 1) for r, p in zip(rows, pos)]
    return window


def _run_ends(traj: Trajectory) -> tuple[np.ndarray, np.ndarray]:
    """Rows where a run ends (its last extruding row) and rows that are a run's start point
    (the row before its first extruding row)."""
    ext = np.asarray(traj.extrude, bool).copy()
    ext[0] = False
    run = np.asarray(traj.run)
    same = np.zeros(len(traj), bool)
    same[:-1] = ext[1:] & ext[:-1] & (run[1:] == run[:-1])
    ends = np.flatnonzero(ext & ~same)
    first = ext & ~np.concatenate(([False], same[:-1]))
    starts = np.flatnonzero(first) - 1
    return ends, starts


def gcode_actions(traj: Trajectory, tp: Toolpath, default_mm_s: float = DEFAULT_RETRACT_MM_S,
                  firmware_mm: float = FIRMWARE_RETRACT_MM):
    """Per trajectory row: filament the G-code pulls back after it (at a run's last row) and
    pushes forward before the next segment (at a run's start point), with their durations (s).
    Rows are matched to the Toolpath by `source_row`; a gap is the Toolpath rows between a run's
    last extruding row and the next extruding row. A firmware retraction (G10 / G11) moves
    `firmware_mm` at `default_mm_s`."""
    M = len(traj)
    window = _gap_sums(tp, default_mm_s, firmware_mm)
    src = np.asarray(traj.source_row, np.int64)
    ext_rows = np.flatnonzero(np.asarray(tp.extrude, bool) & ~prime_moves(tp))
    n = len(tp)
    retract = np.zeros(M)
    retract_s = np.zeros(M)
    prime = np.zeros(M)
    prime_s = np.zeros(M)
    ends, starts = _run_ends(traj)
    ends = ends[src[ends] >= 0]
    starts = starts[src[starts] >= 0]
    if ends.size and ext_rows.size:
        a = src[ends]
        k = np.searchsorted(ext_rows, a, side="right")
        b = np.where(k < ext_rows.size, ext_rows[np.minimum(k, ext_rows.size - 1)] - 1, n - 1)
        retract[ends], retract_s[ends] = window(a, b)[:2]
    if starts.size and ext_rows.size:
        b = src[starts]
        k = np.searchsorted(ext_rows, b, side="left") - 1
        a = np.where(k >= 0, ext_rows[np.maximum(k, 0)], -1)
        prime[starts], prime_s[starts] = window(a, b)[2:]
    tiny = 1e-9
    retract = np.where(retract > tiny, retract, 0.0)
    prime = np.where(prime > tiny, prime, 0.0)
    return retract, np.where(retract > 0, retract_s, 0.0), prime, np.where(prime > 0, prime_s, 0.0)


def primes_as_standstill(traj: Trajectory, tp: Toolpath) -> tuple[Trajectory, int]:
    """The orient stage's trajectory with the rows of primes written as moves (`prime_moves`)
    made start points: not extruding, run -1; of a start point and such a row next to each
    other (under PRIME_MOVE_MM apart) only the later stays, so each run keeps one start point,
    the last before its bead. Their filament is the gap's prime (`gcode_actions`). Returns it
    and the number of rows made start points."""
    src = np.asarray(traj.source_row, np.int64)
    primes = prime_moves(tp)
    conv = np.asarray(traj.extrude, bool) & (src >= 0) & primes[np.maximum(src, 0)]
    n = int(conv.sum())
    if n == 0:
        return traj, 0
    ext = np.asarray(traj.extrude, bool) & ~conv
    run = np.where(conv, -1, np.asarray(traj.run)).astype(np.asarray(traj.run).dtype)
    xyz = np.asarray(traj.xyz_m, float)
    gap = np.linalg.norm(np.diff(xyz, axis=0), axis=1) < PRIME_MOVE_MM * 1e-3
    drop = np.zeros(len(traj), bool)
    drop[:-1] = ~ext[:-1] & ~ext[1:] & (conv[:-1] | conv[1:]) & gap
    keep = ~drop
    e_per_m = np.where(conv, 0.0, np.asarray(traj.e_per_m, float))
    return replace(traj.take(keep), extrude=ext[keep], run=run[keep], e_per_m=e_per_m[keep]), n


def stand_rows(traj: Trajectory, tp: Toolpath) -> np.ndarray:
    """Toolpath rows (sorted) of the run ends and start points where the G-code retracts or
    primes: the robot must stand there, so the travel from / to them is not chained."""
    retract, _, prime, _ = gcode_actions(traj, tp)      # any length > 0 marks a G10
    src = np.asarray(traj.source_row, np.int64)
    return np.unique(src[(retract > 0) | (prime > 0)])


def standing_rows(traj: Trajectory) -> np.ndarray:
    """Rows that do not move: the same position and joints as the row before, not extruding,
    the robot standing at both. Their time is a wait at standstill (an extruder action), which
    the RAPID program runs as a wait, not as a move."""
    M = len(traj)
    out = np.zeros(M, bool)
    if M < 2:
        return out
    xyz = np.asarray(traj.xyz_m)
    q = np.asarray(traj.q_rad)
    same = np.all(xyz[1:] == xyz[:-1], axis=1) & np.all(q[1:] == q[:-1], axis=1)
    out[1:] = same & ~np.asarray(traj.extrude, bool)[1:]
    if traj.v_m_s is not None:
        v = np.asarray(traj.v_m_s, float)
        out[1:] &= (v[1:] <= _REST_M_S) & (v[:-1] <= _REST_M_S)
    return out


def add_standstill_actions(traj: Trajectory, tp: Toolpath,
                           default_mm_s: float = DEFAULT_RETRACT_MM_S,
                           firmware_mm: float = FIRMWARE_RETRACT_MM
                           ) -> tuple[Trajectory, ActionReport, np.ndarray]:
    """The timed trajectory with a standstill row after every run end the G-code retracts at
    and after every start point it primes at (see the module notes). Returns it, the report and
    the new index of every old row (for row references such as the timing's dips)."""
    retract, retract_s, prime, prime_s = gcode_actions(traj, tp, default_mm_s, firmware_mm)
    v = np.asarray(traj.v_m_s, float)
    want = (retract > 0) | (prime > 0)
    standing = v <= _REST_M_S
    do = want & standing
    skipped = int((want & ~standing).sum())
    # a row may both end a run and start the next (orient split runs): one action, the net
    amount = np.where(do, prime - retract, 0.0)
    dur = np.where(do, retract_s + prime_s, 0.0)
    dur = np.ceil(np.round(dur * 1e3, 6)) * 1e-3       # whole ms, at least 1 ms
    dur = np.where(do, np.maximum(dur, 1e-3), 0.0)
    at = np.flatnonzero(do)
    M = len(traj)
    new_index = np.arange(M) + np.concatenate(([0], np.cumsum(do)[:-1]))
    if at.size == 0:
        rep = ActionReport(0, 0, 0.0, 0.0, 0.0, skipped, float(retract.sum()), float(prime.sum()))
        return traj, rep, new_index
    shift = np.cumsum(dur)                               # rows after row i start that much later
    t_old = np.asarray(traj.t_s, float)
    t_shifted = t_old + np.concatenate(([0.0], shift[:-1]))
    pos = at + 1                                         # np.insert positions (after row at)
    fields = {}
    for name in ("xyz_m", "quat_wxyz", "normal", "tilt_deg", "q_rad", "layer", "branch",
                 "unreachable"):
        arr = np.asarray(getattr(traj, name))
        fields[name] = np.insert(arr, pos, arr[at], axis=0)
    for name, val in (("extrude", False), ("run", -1), ("feed_m_s", 0.0), ("e_per_m", 0.0),
                      ("source_row", -1), ("v_m_s", 0.0)):
        arr = np.asarray(getattr(traj, name))
        fields[name] = np.insert(arr, pos, np.full(at.size, val, dtype=arr.dtype))
    fields["t_s"] = np.insert(t_shifted, pos, t_shifted[at] + dur[at])
    fields["e_rate_mm_s"] = np.insert(np.asarray(traj.e_rate_mm_s, float), pos,
                                      amount[at] / dur[at])
    if traj.dwell_s is not None:        # a G4's wait stays on its own standstill row
        fields["dwell_s"] = np.insert(np.asarray(traj.dwell_s, float), pos, 0.0)
    if traj.feed_end_m_s is not None:
        fields["feed_end_m_s"] = np.insert(np.asarray(traj.feed_end_m_s, float), pos, 0.0)
    out = replace(traj, **fields)
    back = amount[at] < 0
    rep = ActionReport(retracts=int(back.sum()), primes=int((~back & (amount[at] > 0)).sum()),
                       retract_mm=float(-amount[at][back].sum()),
                       prime_mm=float(amount[at][~back].sum()), standstill_s=float(dur.sum()),
                       skipped=skipped, gcode_retract_mm=float(retract.sum()),
                       gcode_prime_mm=float(prime.sum()))
    return out, rep, new_index
