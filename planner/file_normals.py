"""Normals that the G-code itself gives: 5-axis files (rotary words through a machine file) and
I J K tool vectors say where the nozzle points, so nothing is estimated where they speak.

PART.csv's i,j,k is then the file's direction from the tip back up the nozzle, and the planner's
desired tool axis is its negative, as for estimated normals (DESIGN.md, 5-axis input).
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from .normals import Normals
from .toolpath import Toolpath

# a layer is planar when every direction in it is this close to up
_VERTICAL_COS = np.cos(np.radians(1e-3))


def normals_from_file(tp: Toolpath, estimate: Callable[[Toolpath], Normals]) -> Normals:
    """The file's directions at every extrusion point that has one; `estimate(tp)` is called only
    when some point has none, and fills those."""
    rows = tp.extrusion_points().astype(np.int64)
    normal = np.array(tp.tool_dir[rows], dtype=float)
    missing = np.isnan(normal).any(axis=1)
    warnings: tuple[str, ...] = ()
    corrected = 0
    if missing.any():
        est = estimate(tp)
        normal[missing] = est.normal[missing]
        warnings = est.warnings + (f"normals: {int(missing.sum()):,} of {rows.size:,} extrusion "
                                   f"points have no tool direction in the file: estimated",)
        corrected = est.corrected
    nxt = np.minimum(rows + 1, len(tp) - 1)
    lay = np.where(tp.extrude[rows], tp.layer[rows], tp.layer[nxt])
    planar = np.ones(tp.n_layers, dtype=bool)
    tilted = (normal[:, 2] < _VERTICAL_COS) & (lay >= 0)
    planar[lay[tilted]] = False
    return Normals(rows=rows, normal=normal, corrected=corrected, planar_layer=planar,
                   warnings=warnings)
