"""Clearance of tool poses: the smallest distance from the tool's shapes to the part printed so far
and to the bed (z = 0 of the wobj), with what is nearest.

The bed distance is exact and vectorised (each shape's lowest point). The part distance is the
compiled walk over the time-stamped bead grid (kernel.py, grid.py): exact for the bead balls,
nothing printed after the pose's row is seen, and distances to the part above `cap_m` are
reported as `cap_m` (nothing that close was searched for).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..kinematics import quat_to_matrix
from .grid import BLOCK, BeadGrid
from .kernel import SHAPE_KIND, part_clearance
from .shapes import Primitive, lowest_offset, signed_distance

AGAINST_PART, AGAINST_BED = 0, 1
TOL_M = 10e-6       # distances to the part are within 0.01 mm of exact (kernel.part_clearance)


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


def _pieces(p: Primitive) -> list[Primitive]:
    """A long cone, cylinder or capsule as slices no longer than its thinner radius (>= 1 mm):
    each slice's own box is tight, so the walk visits less of the part around the nozzle. The
    union is the shape; only depths inside it come out shallower (still < 0)."""
    if p.shape not in ("cone", "cylinder", "capsule"):
        return [p]
    thin = float(min(p.size_m[:-1])) if p.shape == "cone" else float(p.size_m[0])
    return p.pieces(max(thin, 1e-3))


def _arrays(prims: tuple[Primitive, ...], names: list[str]):
    """Shapes as the kernel takes them, nearest the tip first (the best distance found on them
    bounds the search on the others)."""
    prims = tuple(q for p in prims for q in _pieces(p))
    order = sorted(range(len(prims)), key=lambda k: _gap(prims[k]))
    kind = np.array([SHAPE_KIND[prims[k].shape] for k in order], np.int64)
    size = np.zeros((len(order), 3))
    for i, k in enumerate(order):
        size[i, :len(prims[k].size_m)] = prims[k].size_m
    pos = np.array([prims[k].position_m for k in order]).reshape(-1, 3)
    rot = np.array([prims[k].rotation for k in order]).reshape(-1, 3, 3)
    name = np.array([names.index(prims[k].name) for k in order], np.int64)
    return kind, size, pos, rot, name


def _gap(p: Primitive) -> float:
    """Distance from the tip to the shape."""
    return float(signed_distance(p, (-p.position_m) @ p.rotation))


def clearance(xyz_m: np.ndarray, quat_wxyz: np.ndarray, up_to_row: np.ndarray,
              printing: np.ndarray, shapes: ToolShapes, grid: BeadGrid,
              cap_m: float) -> Clearance:
    """Clearance of K tool poses (TCP xyz (K, 3) and orientation (K, 4) in the wobj frame): the
    part is what rows <= up_to_row (K,) have laid; `printing` (K,) selects the shapes less the tip
    slice (the nozzle touches the bead it lays)."""
    K = len(xyz_m)
    R = np.ascontiguousarray(quat_to_matrix(np.asarray(quat_wxyz, float).reshape(-1, 4))
                             .reshape(K, 3, 3))
    t = np.ascontiguousarray(np.asarray(xyz_m, float).reshape(-1, 3))
    printing = np.asarray(printing, bool).reshape(-1)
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

    # ---- part: the compiled grid walk, nearest shapes first so the bound tightens early
    if len(grid):
        lowered = best.copy()
        layer_hit = np.full(K, -1, np.int32)
        shape_hit = np.full(K, -1, np.int64)
        part_clearance(t, R, np.asarray(up_to_row, np.int64), printing,
                       np.minimum(best, cap_m), *_arrays(shapes.printing, shapes.names),
                       *_arrays(shapes.whole, shapes.names), grid.origin_m, grid.cell_m,
                       grid.dims, BLOCK, grid.start, grid.xyz_m, grid.radius_m, grid.row,
                       grid.layer, grid.cell_first, grid.cell_centre, grid.cell_half,
                       grid.cell_radius, grid.cell_reach, grid.block_first, grid.block_centre,
                       grid.block_half, grid.block_radius, grid.block_reach,
                       float(grid.radius_m.max()), TOL_M, lowered, shape_hit, layer_hit)
        r = np.flatnonzero(shape_hit >= 0)
        best[r], shape[r], against[r], layer[r] = lowered[r], shape_hit[r], AGAINST_PART, \
            layer_hit[r]
    # beyond the cap the part was not searched: nothing is known closer than the cap
    far = best > cap_m
    best[far] = cap_m
    return Clearance(distance_m=best, shape=np.where(far, -1, shape), against=against,
                     layer=np.where(far, -1, layer))
