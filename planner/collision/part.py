"""The printed part as it grows: bead samples stamped with the trajectory row that lays them, and
a forest of k-d trees over time blocks that answers "which samples printed up to row r lie near
this point" without touching anything printed later.

A bead is a stadium (width w from the extruded filament, height h = the layer height) swept along
each extruding segment; it is sampled every `spacing` along the path by balls: a bead much wider
than high by two balls of radius h/2 at +-(w - h)/2 across the path, a roundish one by one ball of
radius (w + h)/4. Between samples the union of balls dips by up to
sqrt(r^2 + (spacing/2)^2) - r: the model is the balls, and the clearance is exact for them.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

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
    # samples at fractions k / n, k = 0..n of every segment (the start shared with the segment
    # before is repeated: harmless, and a run's first point gets its ball)
    counts = n_per + 1
    seg_of = np.repeat(np.arange(len(rows)), counts)
    first = np.cumsum(counts) - counts
    k = np.arange(seg_of.size) - first[seg_of]
    frac = k / n_per[seg_of]
    centre = a[seg_of] + seg[seg_of] * frac[:, None]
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


@dataclass
class TimeForest:
    """k-d trees over aligned blocks of samples in print order: the samples printed up to a row
    are the union of at most log2(S / block) whole trees plus part of one block, so a query never
    wades through material printed later (the next layers stand right over the tip)."""
    beads: Beads
    block: int = 2048
    _trees: dict = field(default_factory=dict)

    def _tree(self, level: int, index: int) -> cKDTree:
        key = (level, index)
        t = self._trees.get(key)
        if t is None:
            size = self.block << level
            t = self._trees[key] = cKDTree(self.beads.xyz_m[index * size:(index + 1) * size])
        return t

    def pairs(self, centres: np.ndarray, radius: np.ndarray, up_to_row: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
        """(query index, sample index) of every sample within radius (Q,) of centres (Q, 3)
        laid by a row <= up_to_row (Q,)."""
        n_before = np.searchsorted(self.beads.row, up_to_row, side="right")
        full = n_before // self.block
        qs, ss = [], []

        def run(qidx, level, index, base, limit=None):
            if qidx.size == 0:
                return
            lists = self._tree(level, index).query_ball_point(centres[qidx], radius[qidx])
            lens = np.fromiter(map(len, lists), dtype=np.int64, count=len(lists))
            if lens.sum() == 0:
                return
            s = np.concatenate([np.asarray(x, dtype=np.int64) for x in lists if x]) + base
            q = np.repeat(qidx, lens)
            if limit is not None:
                ok = s < limit[np.repeat(np.arange(len(qidx)), lens)]
                q, s = q[ok], s[ok]
            qs.append(q)
            ss.append(s)

        top = int(full.max()).bit_length() if len(full) else 0
        for level in range(top):
            uses = np.flatnonzero((full >> level) & 1)
            if uses.size == 0:
                continue
            index = (full[uses] >> (level + 1)) << 1      # the aligned tree of this level
            order = np.argsort(index, kind="stable")
            uses, index = uses[order], index[order]
            cuts = np.flatnonzero(np.diff(index)) + 1
            for grp in np.split(np.arange(len(uses)), cuts):
                i = int(index[grp[0]])
                run(uses[grp], level, i, i * (self.block << level))
        # the part of the last block printed so far
        tail = np.flatnonzero(n_before > full * self.block)
        if tail.size:
            order = np.argsort(full[tail], kind="stable")
            tail = tail[order]
            cuts = np.flatnonzero(np.diff(full[tail])) + 1
            for grp in np.split(tail, cuts):
                i = int(full[grp[0]])
                run(grp, 0, i, i * self.block, n_before[grp])
        if not qs:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        return np.concatenate(qs), np.concatenate(ss)
