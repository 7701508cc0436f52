"""Clearance of tool poses: the smallest distance from the tool's shapes to the part printed so far
and to the bed (z = 0 of the wobj), with what is nearest.

Broad phase: every shape is cut into pieces with small bounding spheres; a piece is only looked
at where its sphere, grown by the cap, reaches the bounding box of what is printed so far; the
time forest then returns the bead balls within reach. Narrow phase: the exact signed distance of
the shape at each such ball centre, less the ball radius. Distances to the part above `cap_m` are
reported as `cap_m` (nothing that close); the bed distance is exact (each shape's lowest point).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..kinematics import quat_to_matrix
from .part import Beads, TimeForest
from .shapes import Primitive, lowest_offset, signed_distance

AGAINST_PART, AGAINST_BED = 0, 1


@dataclass(frozen=True)
class ToolShapes:
    """The tool's shapes twice: whole (travels) and less the tip slice (while printing)."""
    whole: tuple[Primitive, ...]
    printing: tuple[Primitive, ...]

    @property
    def names(self) -> list[str]:
        return [p.name for p in self.whole]


@dataclass(frozen=True)
class Clearance:
    distance_m: np.ndarray   # (K,) min over tool to part (capped) and bed; < 0 = penetration
    shape: np.ndarray        # (K,) int index into ToolShapes.whole of the nearest shape, -1 none
    against: np.ndarray      # (K,) AGAINST_PART | AGAINST_BED
    layer: np.ndarray        # (K,) layer of the nearest bead (-1 for the bed)

    def describe(self, i: int, names: list[str]) -> str:
        if self.shape[i] < 0:
            return "nothing near"
        what = names[int(self.shape[i])]
        if self.against[i] == AGAINST_BED:
            return f"{what} vs bed"
        return f"{what} vs part, layer {int(self.layer[i])}"


def _cover(p: Primitive, cell_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Spheres (centres in the TCP frame, radii) covering the shape: a thin shape along its axis
    is cut into short slices, anything else into grid cells that the shape reaches (a cell whose
    centre is nearer the shape than its half diagonal)."""
    thin = p.shape in ("cone", "cylinder", "capsule") and max(p.size_m[:-1]) <= 0.005
    if thin or p.shape in ("sphere", "box"):
        cs, rs = zip(*(q.bounding_sphere() for q in p.pieces(cell_m)))
        return np.array(cs), np.array(rs)
    r = float(max(p.size_m[:-1]))
    lo = np.array([-r, -r, -p.size_m[-1] - (r if p.shape == "capsule" else 0.0)])
    hi = np.array([r, r, r if p.shape == "capsule" else 0.0])
    n = np.maximum(1, np.ceil((hi - lo) / cell_m).astype(int))
    step = (hi - lo) / n
    axes = [lo[k] + (np.arange(n[k]) + 0.5) * step[k] for k in range(3)]
    local = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    half = float(np.linalg.norm(step)) / 2
    keep = signed_distance(p, local) <= half
    return local[keep] @ p.rotation.T + p.position_m, np.full(int(keep.sum()), half)


def _pieces(prims: tuple[Primitive, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(P, 3) cover-sphere centres in the TCP frame, (P,) radii, (P,) owning shape."""
    cs, rs, owner = [], [], []
    for k, p in enumerate(prims):
        c, r = p.bounding_sphere()
        # near the tip the part is everywhere: small pieces there keep the candidate sets small;
        # far up the tool the part is rarely near, and few big pieces make few queries
        gap = float(np.linalg.norm(c)) - r
        cell = 0.0005 if p.shape == "cone" and gap < 0.01 else \
            0.005 if gap < 0.01 else 0.015 if gap < 0.04 else 0.04
        cc, rr = _cover(p, cell)
        cs.append(cc)
        rs.append(rr)
        owner.append(np.full(len(rr), k))
    return np.concatenate(cs).reshape(-1, 3), np.concatenate(rs), np.concatenate(owner)


def _running_box(beads: Beads, up_to_row: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bounding box of the samples laid up to each row (lo (K, 3), hi (K, 3)), and whether any."""
    n = np.searchsorted(beads.row, up_to_row, side="right")
    if len(beads) == 0:
        z = np.zeros((len(up_to_row), 3))
        return z, z, np.zeros(len(up_to_row), bool)
    lo = np.minimum.accumulate(beads.xyz_m - beads.radius_m[:, None], axis=0)
    hi = np.maximum.accumulate(beads.xyz_m + beads.radius_m[:, None], axis=0)
    idx = np.maximum(n - 1, 0)
    return lo[idx], hi[idx], n > 0


CHUNK = 2048   # poses at once: bounds the candidate pairs held in memory


def clearance(xyz_m: np.ndarray, quat_wxyz: np.ndarray, up_to_row: np.ndarray,
              printing: np.ndarray, shapes: ToolShapes, beads: Beads, forest: TimeForest,
              cap_m: float) -> Clearance:
    """Clearance of K tool poses (TCP xyz (K, 3) and orientation (K, 4) in the wobj frame): the
    part is what rows <= up_to_row (K,) have laid; `printing` (K,) selects the shapes less the tip
    slice (the nozzle touches the bead it lays)."""
    parts = [_clearance(xyz_m[a:a + CHUNK], quat_wxyz[a:a + CHUNK], up_to_row[a:a + CHUNK],
                        printing[a:a + CHUNK], shapes, beads, forest, cap_m)
             for a in range(0, len(xyz_m), CHUNK)]
    if not parts:
        return Clearance(np.zeros(0), np.zeros(0, np.int64), np.zeros(0, np.int8),
                         np.zeros(0, np.int32))
    return Clearance(*(np.concatenate([getattr(p, f) for p in parts])
                       for f in ("distance_m", "shape", "against", "layer")))


def _clearance(xyz_m, quat_wxyz, up_to_row, printing, shapes, beads, forest, cap_m):
    K = len(xyz_m)
    R = quat_to_matrix(np.asarray(quat_wxyz, float).reshape(-1, 4)).reshape(K, 3, 3)
    t = np.asarray(xyz_m, float).reshape(-1, 3)
    printing = np.asarray(printing, bool)
    best = np.full(K, np.inf)
    shape = np.full(K, -1, np.int64)
    against = np.zeros(K, np.int8)
    layer = np.full(K, -1, np.int32)

    # ---- bed: the lowest point of every shape, exact
    down = R[:, 2, :]                         # world z in the TCP frame (row 2 of R)
    for sel_print, prims in ((True, shapes.printing), (False, shapes.whole)):
        rows = np.flatnonzero(printing == sel_print)
        if rows.size == 0:
            continue
        for p in prims:
            k = shapes.names.index(p.name)
            z = t[rows, 2] + lowest_offset(p, down[rows])
            better = z < best[rows]
            r = rows[better]
            best[r], shape[r], against[r] = z[better], k, AGAINST_BED

    # ---- part
    if len(beads):
        lo, hi, any_part = _running_box(beads, up_to_row)
        rho_max = float(beads.radius_m.max())
        for sel_print, prims in ((True, shapes.printing), (False, shapes.whole)):
            rows = np.flatnonzero((printing == sel_print) & any_part)
            if rows.size == 0 or not prims:
                continue
            pc, pr, owner = _pieces(prims)
            # piece centres of every pose (rows, P, 3) and the reach of their spheres
            cw = t[rows, None, :] + np.einsum("kij,pj->kpi", R[rows], pc)
            reach = pr[None, :] + cap_m + rho_max
            gap = np.maximum(np.maximum(lo[rows, None, :] - cw, cw - hi[rows, None, :]), 0.0)
            near = np.linalg.norm(gap, axis=2) < reach
            ki, pi = np.nonzero(near)
            if ki.size == 0:
                continue
            q, s = forest.pairs(cw[ki, pi], reach[0, pi], up_to_row[rows[ki]])
            if q.size == 0:
                continue
            pose = rows[ki[q]]
            own = owner[pi[q]]
            # pieces of a shape overlap: a sample may come twice, which only costs time
            d = np.empty(len(s))
            local_tcp = np.einsum("kji,kj->ki", R[pose], beads.xyz_m[s] - t[pose])
            for k, p in enumerate(prims):
                m = own == k
                if m.any():
                    d[m] = signed_distance(p, (local_tcp[m] - p.position_m) @ p.rotation) \
                        - beads.radius_m[s[m]]
            low = np.full(K, np.inf)
            np.minimum.at(low, pose, d)
            hit = np.flatnonzero(d == low[pose])
            hit = hit[np.unique(pose[hit], return_index=True)[1]]   # one nearest pair per pose
            r = pose[hit]
            better = low[r] < np.minimum(best[r], cap_m)
            r, hit = r[better], hit[better]
            best[r] = low[r]
            shape[r] = np.array([shapes.names.index(p.name) for p in prims])[own[hit]]
            against[r] = AGAINST_PART
            layer[r] = beads.layer[s[hit]]
    # beyond the cap the part was not searched: nothing is known closer than the cap
    far = best > cap_m
    best[far] = cap_m
    return Clearance(distance_m=best, shape=np.where(far, -1, shape), against=against,
                     layer=np.where(far, -1, layer))
