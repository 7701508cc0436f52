"""A layer comment over several stacked sheets: split it into passes that are each a sheet.

Some writers put a whole non-planar part under one layer comment: a CAM system's curved layers one
after the other (the NX part of `prusaslicer_support_plus_nxcam_nonplanar.gcode`), so the layer's
points stand above each other and the layer looks like a wall. Printed in order, a sheet is a run
of consecutive extrusion runs none of which lies over another of the same pass; a run that does
(a point above or below a point of an earlier run of the pass, steeper than 60 deg between them:
the `walls.standing` rule) starts the next pass. Each pass is then estimated as a layer of its own
and is a sheet or, like a spiral's turns, a wall again.
"""
from __future__ import annotations

import numpy as np

from .walls import _STAND_MM, _STAND_SLOPE

_STEP_MM = 0.25      # tracks sampled this finely: stacked tracks meet in the cells below
_CELL_MM = 0.5       # XY cells whose points are compared (about a line width)
_MAX_SHARE = 64      # compared neighbours in a cell's print order (more stacked sheets: missed)


def _samples(a: np.ndarray, b: np.ndarray, seg_rank: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points every _STEP_MM along segments a -> b (both ends included), with their run rank."""
    n = np.maximum(np.ceil(np.linalg.norm(b[:, :2] - a[:, :2], axis=1) / _STEP_MM), 1).astype(np.int64)
    seg = np.repeat(np.arange(len(a)), n + 1)
    k = np.arange(seg.size) - np.repeat(np.cumsum(n + 1) - (n + 1), n + 1)
    t = (k / n[seg])[:, None]
    return a[seg] + t * (b[seg] - a[seg]), seg_rank[seg]


def split_passes(a: np.ndarray, b: np.ndarray, seg_run: np.ndarray) -> np.ndarray:
    """Pass index (0, 1, ...) of every run of a layer, from its extrusion segments a -> b (mm)
    and their run ids `seg_run` (in print order): (n_runs,) pass of each run id, in the order of
    `np.unique(seg_run)`; passes are numbered in print order."""
    runs, first = np.unique(seg_run, return_index=True)
    order = np.argsort(first)
    rank_of = np.empty(runs.size, np.int64)
    rank_of[order] = np.arange(runs.size)
    seg_rank = rank_of[np.searchsorted(runs, seg_run)]
    pts, rank = _samples(a, b, seg_rank)
    cell = np.floor(pts[:, :2] / _CELL_MM).astype(np.int64)
    cell -= cell.min(axis=0)
    key = cell[:, 0] * (int(cell[:, 1].max()) + 1) + cell[:, 1]
    srt = np.lexsort((rank, key))
    key, rank, pts = key[srt], rank[srt], pts[srt]
    # latest earlier run each run stands over (-1: none), from pairs in one cell
    over = np.full(runs.size, -1, np.int64)
    # sorted by cell, a point meets the one k places before it only while that is in its cell:
    # the points still compared shrink with k
    alive = np.arange(key.size)
    for k in range(1, _MAX_SHARE + 1):
        alive = alive[alive >= k]
        alive = alive[key[alive - k] == key[alive]]
        if alive.size == 0:
            break
        i, j = alive, alive - k
        d = np.hypot(pts[i, 0] - pts[j, 0], pts[i, 1] - pts[j, 1])
        hit = (rank[i] != rank[j]) & (np.abs(pts[i, 2] - pts[j, 2]) > _STAND_SLOPE * d + _STAND_MM)
        if hit.any():
            # rank is ascending within a cell: j's run was printed first
            np.maximum.at(over, rank[i[hit]], rank[j[hit]])
    # greedy in print order: a run over one of the current pass starts the next pass (a scalar
    # loop over runs, not points)
    pass_of_rank = np.empty(runs.size, np.int64)
    start, p = 0, 0
    for r, o in enumerate(over.tolist()):
        if o >= start:
            start, p = r, p + 1
        pass_of_rank[r] = p
    return pass_of_rank[rank_of]
