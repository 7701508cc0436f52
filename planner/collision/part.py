"""The printed part as it grows: bead samples stamped with the trajectory row that lays them
(grid.py bins them for the clearance queries).

A bead is a stadium (width w from the extruded filament, height h measured on the part per run:
bead_heights_mm) swept along each extruding segment; it is sampled every `spacing` along the path
by balls whose tops touch the tip: a bead much wider than high by two balls of radius h/2 at
+-(w - h)/2 across the path, a roundish one by one ball of radius (w + h)/4, a thread (less
filament than an h x h square) by one ball of its own area; ooze below a tenth of that and the
start code's prime in the air are left out. Between samples the union of balls dips by up to
sqrt(r^2 + (spacing/2)^2) - r: the model is the balls, and the clearance is exact for them.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..trajectory import Trajectory

FILAMENT_AREA_MM2 = np.pi * 0.875 ** 2     # 1.75 mm filament
STRING_FRACTION = 0.1    # beads with less filament than this x h^2 per mm are not modelled
FIRST_LAYER_MAX_MM = 0.6  # a point this close to the bed with nothing beneath lies on it


@dataclass(frozen=True)
class Beads:
    xyz_m: np.ndarray        # (S, 3) ball centres, wobj frame
    radius_m: np.ndarray     # (S,) ball radii
    row: np.ndarray          # (S,) int64 trajectory row whose segment lays the sample (sorted)
    layer: np.ndarray        # (S,) int32
    height_mm: float         # median bead height used (mm)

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


def bead_heights_mm(tip_mm: np.ndarray, normal: np.ndarray, row: np.ndarray, run: np.ndarray,
                    fallback_mm: float, every: int = 32, reach_mm: float = 1.5) -> np.ndarray:
    """The bead height at every sample (S,): per run, the median distance along n from a sample
    down to the nearest bead laid before it beneath it (within 60 deg of -n, up to reach_mm), or
    to the bed (z = 0) for a first layer. Layer labels cannot give it: a 5-axis or CAM file's
    layers inferred from Z mix curved shells (S4_Slicer's file reads as 2 layers 15 mm apart).
    Every `every`-th sample is asked (and each run's first); runs with no answer take the
    median of all, or fallback_mm when fewer than 50 samples answer."""
    S = len(tip_mm)
    if S == 0:
        return np.zeros(0)
    ask = np.zeros(S, bool)
    ask[::max(1, every)] = True
    ask[np.r_[True, run[1:] != run[:-1]]] = True
    q = np.flatnonzero(ask)
    k = int(min(12, S))
    # an unbalanced tree builds in half the time and answers these few queries as fast
    tree = cKDTree(tip_mm, balanced_tree=False, compact_nodes=False)
    dist, idx = tree.query(tip_mm[q], k=k, distance_upper_bound=reach_mm)
    dist, idx = dist.reshape(len(q), k), idx.reshape(len(q), k)
    found = np.isfinite(dist)
    idx = np.where(found, idx, 0)
    axial = np.einsum("qkj,qj->qk", tip_mm[q][:, None, :] - tip_mm[idx], normal[q])
    beneath = found & (row[idx] < row[q][:, None]) & (axial > 0.5 * dist) & (axial > 0.02)
    h = np.where(beneath, axial, np.inf).min(axis=1)
    # nothing printed beneath a point near the bed: the bed is what it lies on
    z = tip_mm[q, 2]
    on_bed = ~np.isfinite(h) & (z > 0.02) & (z <= FIRST_LAYER_MAX_MM)
    h[on_bed] = z[on_bed]
    ok = np.isfinite(h)
    h = np.clip(h[ok], 0.05, 1.0)
    r = run[q][ok]
    overall = float(np.median(h)) if h.size >= 50 else float(fallback_mm)
    out = np.full(S, overall)
    if h.size:
        order = np.lexsort((h, r))
        r, h = r[order], h[order]
        first = np.flatnonzero(np.r_[True, r[1:] != r[:-1]])
        count = np.diff(np.r_[first, len(r)])
        med = (h[first + (count - 1) // 2] + h[first + count // 2]) / 2
        runs_all, inverse = np.unique(run, return_inverse=True)
        pos = np.searchsorted(runs_all, r[first])
        per_run = np.full(len(runs_all), np.nan)
        per_run[pos] = med
        got = np.isfinite(per_run[inverse])
        out[got] = per_run[inverse][got]
    return out


def bead_samples(traj: Trajectory, spacing_mm: float = 1.0, height_mm: float | None = None,
                 filament_area_mm2: float = FILAMENT_AREA_MM2) -> Beads:
    """Balls covering every bead of the trajectory, in row order. The bead height is measured
    per run on the part itself (bead_heights_mm) unless height_mm is given."""
    rows = np.flatnonzero(traj.extrude)
    rows = rows[rows > 0]
    a, b = traj.xyz_m[rows - 1], traj.xyz_m[rows]
    seg = b - a
    length = np.linalg.norm(seg, axis=1)
    keep = length > 1e-9
    rows, a, seg, length = rows[keep], a[keep], seg[keep], length[keep]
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
    n_hat = traj.normal[rows] / np.maximum(np.linalg.norm(traj.normal[rows], axis=1,
                                                          keepdims=True), 1e-12)
    tip = a[seg_of] + seg[seg_of] * frac[:, None]
    if height_mm is None:
        h_s = bead_heights_mm(tip * 1e3, n_hat[seg_of], rows[seg_of], traj.run[rows][seg_of],
                              layer_height_mm(traj))
    else:
        h_s = np.full(len(seg_of), float(height_mm))
    # width from the filament pushed per mm of path: w h = A_f e/mm (a stadium's area is close)
    area = traj.e_per_m[rows][seg_of] * 1e-3 * filament_area_mm2
    w = np.clip(area / h_s, h_s, 4.0 * h_s + 2.0)
    # the tip rides on top of the bead it lays: the bead's centre line is half a bead height
    # below the tip along n (a ball centred on the tip would stand half a bead above it and meet
    # the nozzle's side on the next line)
    wide = (w - h_s) > h_s
    radius = np.where(wide, h_s / 2, (w + h_s) / 4)
    # less filament than fills an h x h square is a string, not a bead: a round thread of that
    # area hanging from the tip (S4_Slicer's turntable sweeps of 100 deg and more lay 0.01 mm of
    # filament along 20-50 mm of arc; an h-tall bead there met the nozzle's side)
    thread = area < h_s * h_s
    radius[thread] = np.sqrt(np.maximum(area[thread], 0.0) / np.pi)
    # every ball's top at the tip (a roundish bead's ball reaches into the bead beneath)
    centre = tip - n_hat[seg_of] * (radius * 1e-3)[:, None]
    off = np.where(wide, (w - h_s) / 2 * 1e-3, 0.0)[:, None] * side[seg_of]
    radius = radius * 1e-3
    # a tenth of that or less (0.03 mm of filament over 20 mm) is ooze the hot nozzle wipes
    # aside, no obstacle: left out
    solid = area >= STRING_FRACTION * h_s * h_s
    # the start code's prime, extruding on the way down to the bed before the first layer
    # (PrusaSlicer's MK4S: 7 mm of filament from Z 15 to 0.2), lands on the bed: no bead in the air
    solid &= ~((traj.layer[rows][seg_of] < 0) & (tip[:, 2] * 1e3 > FIRST_LAYER_MAX_MM))
    xyz = np.concatenate([(centre + off)[solid], (centre - off)[wide & solid]])
    src = np.concatenate([seg_of[solid], seg_of[wide & solid]])
    rad = np.concatenate([radius[solid], radius[wide & solid]])
    order = np.argsort(rows[src], kind="stable")
    src = src[order]
    return Beads(xyz_m=xyz[order], radius_m=rad[order],
                 row=rows[src].astype(np.int64), layer=traj.layer[rows[src]].astype(np.int32),
                 height_mm=float(np.median(h_s)) if len(h_s) else 0.2)
