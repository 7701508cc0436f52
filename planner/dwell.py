"""G4 dwells as waits of the robot: where it stands, how the motion is cut there, the timed rows.

A G-code dwell waits after the move before it, with nothing moving (the extruder neither). The
robot does the same: it comes to rest at that point, stands for the dwell with the extruder off,
and goes on; the wait is part of the cycle time. Data flows one way through the stages:

1. `standing_seconds` (after orientation): every dwell goes to the trajectory row where the robot
   stands when the printer waits. The move before the dwell is an extrusion point or a run's start
   point: that row. It is a travel the planner replaces by its own (lift, across, lower): the next
   run's start point, where that travel ends at rest. After the last row: the last row.
2. `split_runs`: a dwell inside a run (more of the run follows) ends the run there: a copy of the
   row, not extruding, is the start point of the rest. Runs start and end at rest.
3. `stand_rows` tells the timing stage which rows the robot stands at (the travel next to one is
   not flown through; see `timing.time_trajectory(stand_s=...)`).
4. `insert_waits` (after timing): a copy of each standing row, `dwell_s` seconds later, and every
   later row that much later. The copy is a travel row (run -1, source_row -1, speed 0, extruder
   off) carrying `Trajectory.dwell_s`; the RAPID export writes it as `WaitTime \\InPos`.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from .timing import TimingReport
from .toolpath import Toolpath
from .trajectory import Trajectory


def standing_seconds(tp: Toolpath, traj: Trajectory) -> np.ndarray | None:
    """(N,) seconds the robot stands at Toolpath row r (r a source row of `traj`, the untimed
    orient-stage trajectory), or None when the file has no dwell."""
    if tp.dwell_s is None or not np.any(tp.dwell_s > 0):
        return None
    src = np.asarray(traj.source_row, np.int64)
    kept = np.unique(src[src >= 0])
    at = np.flatnonzero(tp.dwell_s > 0)
    # the first kept row at or after the dwell's row: the row itself, or where the travel ends
    j = np.minimum(np.searchsorted(kept, at), kept.size - 1)
    out = np.zeros(len(tp))
    np.add.at(out, kept[j], tp.dwell_s[at])
    return out


def stand_rows(traj: Trajectory, stand: np.ndarray | None) -> np.ndarray | None:
    """(M,) seconds the robot stands at each row of `traj`: at the first row of each source row
    (the run end, not the start point copied from it by `split_runs`)."""
    if stand is None:
        return None
    src = np.asarray(traj.source_row, np.int64)
    out = np.zeros(len(traj))
    ok = np.flatnonzero(src >= 0)
    _, first = np.unique(src[ok], return_index=True)
    rows = ok[first]
    out[rows] = stand[src[rows]]
    return out


def split_runs(traj: Trajectory, stand: np.ndarray | None) -> Trajectory:
    """`traj` with every run cut where the robot stands inside it (see the module text)."""
    secs = stand_rows(traj, stand)
    if secs is None:
        return traj
    ext = np.asarray(traj.extrude, bool)
    run = np.asarray(traj.run)
    M = len(traj)
    nxt = np.minimum(np.arange(M) + 1, M - 1)
    inside = (secs > 0) & ext & ext[nxt] & (run[nxt] == run) & (np.arange(M) < M - 1)
    if not inside.any():
        return traj
    idx = np.repeat(np.arange(M), 1 + inside)
    copy = np.zeros(idx.size, bool)
    copy[np.flatnonzero(np.diff(idx) == 0) + 1] = True      # the second of each repeated row
    out = traj.take(idx)
    out.extrude[copy] = False
    out.e_per_m[copy] = 0.0
    # the rest of each cut run gets a run id of its own (the copy, a start point, has -1)
    new_run = out.run.astype(np.int64)
    base = int(run.max()) + 1
    cut = np.flatnonzero(copy)
    tail_id = np.full(idx.size, -1, np.int64)
    for i, c in enumerate(cut.tolist()):
        r0, j = new_run[c], c + 1
        stop = j + int(np.argmax(np.concatenate((new_run[j:] != r0, [True]))))
        tail_id[j:stop] = base + i
    new_run = np.where(tail_id >= 0, tail_id, new_run)
    new_run[copy] = -1
    return replace(out, run=new_run.astype(np.asarray(traj.run).dtype))


def insert_waits(traj: Trajectory, timing: TimingReport,
                 stand: np.ndarray | None) -> tuple[Trajectory, TimingReport]:
    """The timed trajectory with a standstill row after each standing row, the clock shifted by
    the waits, and the timing report's cycle time holding them (`TimingReport.dwell_s`)."""
    secs = stand_rows(traj, stand)
    if secs is None or not np.any(secs > 0):
        return traj, timing
    M = len(traj)
    wait = secs > 0
    idx = np.repeat(np.arange(M), 1 + wait)
    copy = np.zeros(idx.size, bool)
    copy[np.flatnonzero(np.diff(idx) == 0) + 1] = True
    rows = traj.take(idx)
    for name, value in (("extrude", False), ("run", -1), ("source_row", -1), ("e_per_m", 0.0),
                        ("feed_m_s", 0.0), ("v_m_s", 0.0), ("e_rate_mm_s", 0.0)):
        getattr(rows, name)[copy] = value
    if rows.feed_end_m_s is not None:
        rows.feed_end_m_s[copy] = 0.0
    d = np.where(copy, secs[idx], 0.0)
    out = replace(rows, t_s=rows.t_s + np.cumsum(d), dwell_s=d)
    total = float(d.sum())
    rep = replace(timing, cycle_s=timing.cycle_s + total, dwell_s=timing.dwell_s + total)
    return out, rep
