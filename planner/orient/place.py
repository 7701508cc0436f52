"""Placement: where the part sits on the bed (wobj frame) for planning."""
from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..toolpath import Toolpath


def part_bottom_z_mm(tp: Toolpath, pts: np.ndarray) -> float:
    """Z of the part's underside in the G-code frame: the lowest extrusion less one first-layer
    height, because the nozzle prints the first layer that far above the bed. A flat-bed slicer's
    first layer sits within a millimetre of z = 0, and then the G-code's own bed (z = 0) is kept;
    otherwise (a part sliced onto a raised or curved bed) the first-layer height is the gap between
    the two lowest layers."""
    zmin = float(pts[:, 2].min())
    if zmin <= 1.0:
        return 0.0
    ext = tp.extrude & (tp.layer >= 0)
    layer_low = np.full(tp.n_layers, np.inf)
    np.minimum.at(layer_low, tp.layer[ext], tp.xyz_mm[ext, 2])
    levels = np.unique(np.round(layer_low[np.isfinite(layer_low)], 3))
    first_h = float(np.clip(levels[1] - levels[0], 0.05, 1.0)) if levels.size > 1 else 0.2
    return zmin - first_h


def place(tp: Toolpath, mode: str = "center") -> np.ndarray:
    """G-code -> wobj offset (mm, (3,)): center | gcode | "X,Y" (centre of the extrusion box there,
    the part's underside on z = 0, see part_bottom_z_mm)."""
    rows = tp.extrusion_points()
    pts = tp.xyz_mm[rows] if len(rows) else tp.xyz_mm
    if len(pts) == 0 or mode == "gcode":
        return np.zeros(3)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    lo[2] = part_bottom_z_mm(tp, pts)
    centre = 0.5 * (lo[:2] + hi[:2])
    if mode == "center":
        target = np.zeros(2)
    else:
        try:
            parts = [float(v) for v in mode.split(",")]
        except ValueError:
            parts = []
        if len(parts) != 2 or not np.all(np.isfinite(parts)):
            raise InputError(f"--place must be center, gcode or X,Y in mm, not '{mode}'")
        target = np.array(parts)
    return np.array([target[0] - centre[0], target[1] - centre[1], -lo[2]])
