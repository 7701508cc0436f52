"""The printed part as a time-stamped grid: bead balls binned into box cells, and cells into
blocks of BLOCK^3 cells. Inside a cell the balls are sorted by the row that lays them, so "what is
printed up to row r" is a prefix of every cell (exact in time, nothing printed later is looked
at); every cell and block keeps the earliest row of its balls (empty before that) and the box
around its balls' centres with their largest radius (lower bounds on the distance to any of
them).

Cells are 3 x 3 mm across and 0.5 mm high (about two layers) in blocks of 2^3: flat cells
let the nozzle's walk skip the layers under the one it lays on. On a 100k-point part this was
the fastest of the sizes tried (1 mm cubes in blocks of 4^3 took 1.5 x as long). The cell grows
on very large parts so the dense cell arrays stay under MAX_CELLS.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .part import Beads

BLOCK = 2                 # cells per block side
MAX_CELLS = 4_000_000
NEVER = np.iinfo(np.int64).max


@dataclass(frozen=True)
class BeadGrid:
    origin_m: np.ndarray       # (3,) corner of cell (0, 0, 0)
    cell_m: np.ndarray         # (3,) cell size per axis
    dims: np.ndarray           # (3,) int64 cells per axis (a multiple of BLOCK)
    start: np.ndarray          # (C + 1,) int64: balls of cell c are [start[c], start[c + 1])
    xyz_m: np.ndarray          # (S, 3) ball centres in cell order, then row order
    radius_m: np.ndarray       # (S,)
    row: np.ndarray            # (S,) int64
    layer: np.ndarray          # (S,) int32
    cell_first: np.ndarray     # (C,) earliest row of the cell's balls (NEVER if none)
    cell_centre: np.ndarray    # (C, 3) centre of the box around the cell's ball centres
    cell_half: np.ndarray      # (C, 3) half extents of that box
    cell_radius: np.ndarray    # (C,) largest ball radius in the cell
    cell_reach: np.ndarray     # (C,) half diagonal of that box + largest ball radius in it
    block_first: np.ndarray    # (B,) the same per block
    block_centre: np.ndarray   # (B, 3)
    block_half: np.ndarray     # (B, 3)
    block_radius: np.ndarray   # (B,)
    block_reach: np.ndarray    # (B,)

    def __len__(self) -> int:
        return int(self.row.shape[0])


def _boxes(key: np.ndarray, n: int, xyz: np.ndarray, rad: np.ndarray, row: np.ndarray):
    """Per group 0..n-1 (key sorted): earliest row, centre and half extents of the box around
    the members' centres, the largest radius, and the half diagonal plus that radius."""
    first = np.full(n, NEVER, np.int64)
    lo = np.zeros((n, 3))
    hi = np.zeros((n, 3))
    rmax = np.zeros(n)
    if len(key):
        starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
        k = key[starts]
        first[k] = np.minimum.reduceat(row, starts)
        lo[k] = np.minimum.reduceat(xyz, starts, axis=0)
        hi[k] = np.maximum.reduceat(xyz, starts, axis=0)
        rmax[k] = np.maximum.reduceat(rad, starts)
    centre = (lo + hi) / 2
    half = (hi - lo) / 2
    return first, centre, half, rmax, np.linalg.norm(half, axis=1) + rmax


def build_grid(beads: Beads, cell_mm: tuple = (3.0, 3.0, 0.5)) -> BeadGrid:
    """Bin the bead balls; cost O(S log S)."""
    S = len(beads)
    g = np.broadcast_to(np.asarray(cell_mm, float), (3,)) * 1e-3
    if S == 0:
        z3 = np.zeros((0, 3))
        return BeadGrid(np.zeros(3), g.copy(), np.zeros(3, np.int64),
                        np.zeros(1, np.int64), z3, np.zeros(0), np.zeros(0, np.int64),
                        np.zeros(0, np.int32), np.zeros(0, np.int64), z3, z3, np.zeros(0),
                        np.zeros(0), np.zeros(0, np.int64), z3, z3, np.zeros(0), np.zeros(0))
    lo = beads.xyz_m.min(axis=0)
    hi = beads.xyz_m.max(axis=0)
    span = hi - lo
    while np.prod(np.ceil(span / g + 1) + BLOCK) > MAX_CELLS:
        g = g * 1.25
    dims = ((np.floor(span / g).astype(np.int64) + 1 + BLOCK - 1) // BLOCK) * BLOCK
    ijk = np.minimum(np.floor((beads.xyz_m - lo) / g).astype(np.int64), dims - 1)
    cell = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
    C = int(np.prod(dims))
    # balls come in row order (bead_samples): a stable sort by cell keeps it inside each cell
    order = (np.argsort(cell, kind="stable") if np.all(np.diff(beads.row) >= 0)
             else np.lexsort((beads.row, cell)))
    cell = cell[order]
    xyz, rad, row = beads.xyz_m[order], beads.radius_m[order], beads.row[order]
    start = np.zeros(C + 1, np.int64)
    start[1:] = np.cumsum(np.bincount(cell, minlength=C))
    c_first, c_centre, c_half, c_rad, c_reach = _boxes(cell, C, xyz, rad, row)
    bd = dims // BLOCK
    bijk = ijk[order] // BLOCK
    block = (bijk[:, 0] * bd[1] + bijk[:, 1]) * bd[2] + bijk[:, 2]
    by_block = np.argsort(block, kind="stable")
    b_first, b_centre, b_half, b_rad, b_reach = _boxes(block[by_block], int(np.prod(bd)),
                                                       xyz[by_block], rad[by_block],
                                                       row[by_block])
    return BeadGrid(origin_m=lo, cell_m=g, dims=dims, start=start, xyz_m=np.ascontiguousarray(xyz),
                    radius_m=rad, row=row, layer=beads.layer[order], cell_first=c_first,
                    cell_centre=c_centre, cell_half=c_half, cell_radius=c_rad,
                    cell_reach=c_reach, block_first=b_first, block_centre=b_centre,
                    block_half=b_half, block_radius=b_rad, block_reach=b_reach)
