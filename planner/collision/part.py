"""The printed part as it grows: bead samples stamped with the trajectory row that lays them
(grid.py bins them for the clearance queries).

A bead is a stadium (width w from the extruded filament, height h = the layer height) swept along
each extruding segment; it is sampled every `spacing` along the path by balls: a bead much wider
than high by two balls of radius h/2 at +-(w - h)/2 across the path, a roundish one by one ball of
radius (w + h)/4. Between samples the union of balls dips by up to
sqrt(r^2 + (spacing/2)^2) - r: the model is the balls, and the clearance is exact for them.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..trajectory import Trajectory

FILAMENT_AREA_MM2 = np.pi * 0.875 ** 2     # 1.75 mm filament


@dataclass(frozen=True)
class Beads:
    xyz_m: np.ndarray        # (S, 3) ball centres, wobj frame
    radius_m: np.ndarray     # (S,) ball radii
    row: np.ndarray          # (S,) int64 trajectory row whose segment lays the sample (sorted)
    layer: np.ndarray        # (S,) int32
    height_mm: float         # bead height used (the layer height)

    def __len__(self) -> int:
        return int(self.row.shape[0])


def layer_height_mm(traj: Trajectory) -> float:
    """The part's layer height: the median rise between the median heights of successive layers
    (along z: the normal of a non-planar shell is close to it where beads stack)."""
    ext = traj.extrude & (traj.layer >= 0)
    if not ext.any():
        return 0.2
    layers = np.unique(traj.layer[ext])
    if len(layers) < 2:
        return 0.2
    z = np.array([np.median(traj.xyz_m[ext & (traj.layer == L), 2]) for L in layers]) * 1e3
    rise = np.diff(z) / np.maximum(np.diff(layers), 1)
    rise = rise[rise > 0.01]
    return float(np.clip(np.median(rise), 0.05, 1.0)) if rise.size else 0.2


def bead_samples(traj: Trajectory, spacing_mm: float = 1.0, height_mm: float | None = None,
                 filament_area_mm2: float = FILAMENT_AREA_MM2) -> Beads:
    """Balls covering every bead of the trajectory, in row order."""
    h = layer_height_mm(traj) if height_mm is None else float(height_mm)
    rows = np.flatnonzero(traj.extrude)
    rows = rows[rows > 0]
    a, b = traj.xyz_m[rows - 1], traj.xyz_m[rows]
    seg = b - a
    length = np.linalg.norm(seg, axis=1)
    keep = length > 1e-9
    rows, a, seg, length = rows[keep], a[keep], seg[keep], length[keep]
    # width from the filament pushed per mm of path: w h = A_f e/mm (a stadium's area is close)
    e_per_mm = traj.e_per_m[rows] * 1e-3
    w = np.clip(e_per_mm * filament_area_mm2 / h, h, 4.0 * h + 2.0)
    tangent = seg / length[:, None]
    side = np.cross(tangent, traj.normal[rows])
    side_n = np.linalg.norm(side, axis=1, keepdims=True)
    side = np.where(side_n > 1e-9, side / np.maximum(side_n, 1e-12), [0.0, 0.0, 0.0])
    n_per = np.maximum(1, np.ceil(length * 1e3 / spacing_mm).astype(np.int64))
    # samples at fractions k / n of every segment, k = 1..n, and k = 0 too where the segment
    # does not continue the one before (a run's first point gets its ball; elsewhere the start
    # is the end of the segment before, sampled there)
    cont = np.zeros(len(rows), bool)
    cont[1:] = rows[1:] == rows[:-1] + 1
    counts = n_per + ~cont
    seg_of = np.repeat(np.arange(len(rows)), counts)
    first = np.cumsum(counts) - counts
    k = np.arange(seg_of.size) - first[seg_of] + cont[seg_of]
    frac = k / n_per[seg_of]
    # the tip rides on top of the bead it lays: the bead's centre line is half a bead height
    # below the tip along n (a ball centred on the tip would stand half a bead above it and meet
    # the nozzle's side on the next line)
    n_hat = traj.normal[rows] / np.maximum(np.linalg.norm(traj.normal[rows], axis=1,
                                                          keepdims=True), 1e-12)
    centre = a[seg_of] + seg[seg_of] * frac[:, None] - n_hat[seg_of] * (h / 2 * 1e-3)
    wide = (w[seg_of] - h) > h
    off = np.where(wide, (w[seg_of] - h) / 2 * 1e-3, 0.0)[:, None] * side[seg_of]
    radius = np.where(wide, h / 2, (w[seg_of] + h) / 4) * 1e-3
    xyz = np.concatenate([centre + off, (centre - off)[wide]])
    src = np.concatenate([seg_of, seg_of[wide]])
    rad = np.concatenate([radius, radius[wide]])
    order = np.argsort(rows[src], kind="stable")
    src = src[order]
    return Beads(xyz_m=xyz[order], radius_m=rad[order],
                 row=rows[src].astype(np.int64), layer=traj.layer[rows[src]].astype(np.int32),
                 height_mm=h)
