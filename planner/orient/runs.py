"""Runs as the orientation stage sees them: contiguous groups of points planned as one motion.

A group is an extrusion run with its start point (the travel end before it). Every stage of the
orientation planner works group by group, so these helpers only cut, measure and interpolate
along groups; they know nothing about robots.
"""
from __future__ import annotations

import numpy as np

from ..toolpath import Toolpath


def group_bounds(group: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Start index and length of each run of equal consecutive values."""
    n = len(group)
    if n == 0:
        return np.zeros(0, int), np.zeros(0, int)
    starts = np.flatnonzero(np.concatenate(([True], group[1:] != group[:-1])))
    lengths = np.diff(np.concatenate((starts, [n])))
    return starts, lengths


def groups_of(tp: Toolpath, rows: np.ndarray) -> np.ndarray:
    """Run a point belongs to for branch purposes: its own run, or for a run's start point (a
    travel end) the run that follows. Points of neither get unique negative ids."""
    run = tp.run[rows].astype(np.int64)
    nxt = np.where(rows + 1 < len(tp), tp.run[np.minimum(rows + 1, len(tp) - 1)], -1)
    g = np.where(run >= 0, run, nxt)
    lonely = g < 0
    g[lonely] = -1 - np.arange(int(lonely.sum()))
    return g


def arc_steps_mm(xyz_mm: np.ndarray, group: np.ndarray) -> np.ndarray:
    """Length of the step from point i-1 to i inside the same group (0 at a group's first point)."""
    ds = np.zeros(len(xyz_mm))
    if len(xyz_mm) > 1:
        ds[1:] = np.linalg.norm(np.diff(xyz_mm, axis=0), axis=1)
        ds[1:][group[1:] != group[:-1]] = 0.0
    return ds


def cumulative_s(ds: np.ndarray, group: np.ndarray) -> np.ndarray:
    """Arc length from each group's first point."""
    c = np.cumsum(ds)
    starts, lengths = group_bounds(group)
    return c - np.repeat(c[starts], lengths)


def interp_by_group(s_all: np.ndarray, group: np.ndarray, idx: np.ndarray,
                    values: np.ndarray) -> np.ndarray:
    """Piecewise-linear interpolation of station values along each group's arc length."""
    starts, lengths = group_bounds(group)
    rank = np.repeat(np.arange(len(starts)), lengths).astype(float)
    span = (s_all.max() if len(s_all) else 0.0) + 1.0
    key = rank * span + s_all
    return np.interp(key, key[idx], values)


def blocks(group: np.ndarray, size: int) -> list[tuple[int, int]]:
    """Cut the points into blocks of whole runs of about `size` points (runs are independent)."""
    starts, _ = group_bounds(group)
    n = len(group)
    if n == 0:
        return []
    cuts = [0]
    for target in range(size, n, size):
        k = int(np.searchsorted(starts, target))
        if k < len(starts) and starts[k] > cuts[-1]:
            cuts.append(int(starts[k]))
    cuts.append(n)
    return list(zip(cuts[:-1], cuts[1:]))


def rows_of_groups(group: np.ndarray, wanted: np.ndarray) -> np.ndarray:
    """Indices of the points whose group is in `wanted` (contiguous groups stay contiguous)."""
    return np.flatnonzero(np.isin(group, wanted))
