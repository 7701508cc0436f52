"""Toolpath: the G-code as a struct of numpy arrays, one row per move end point.

Row i is the move that ends at xyz_mm[i]; it starts at xyz_mm[i-1] (row 0 is the machine's start
position, a travel). A run is a maximal sequence of consecutive extruding rows; its first point is
the row just before it (the travel end where the nozzle starts to extrude).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# Roles in the user's words; `role` stores an index into this tuple.
ROLES: tuple[str, ...] = (
    "unknown",
    "travel",
    "skirt",
    "brim",
    "perimeter",
    "external perimeter",
    "infill",
    "solid infill",
    "top solid infill",
    "bridge infill",
    "gap fill",
    "support material",
    "support material interface",
    "wipe",
    "purge",
)
ROLE_INDEX = {name: i for i, name in enumerate(ROLES)}


@dataclass(frozen=True)
class Toolpath:
    xyz_mm: np.ndarray        # (N, 3) float64, G-code frame, end point of each move
    e_mm: np.ndarray          # (N,) float64, filament pushed by the move (relative; < 0 retract)
    feed_mm_s: np.ndarray     # (N,) float64, commanded feed of the move
    layer: np.ndarray         # (N,) int32, layer index (0 based), -1 before the first layer
    role: np.ndarray          # (N,) int16, index into ROLES
    extrude: np.ndarray       # (N,) bool, the move deposits material
    run: np.ndarray           # (N,) int32, extrusion run id for extruding rows, -1 otherwise
    line: np.ndarray          # (N,) int64, 1-based source line of the move
    source: str = ""          # file the path was read from
    dialect: str = ""         # detected slicer dialect
    warnings: tuple[str, ...] = field(default_factory=tuple)
    # (N, 3) unit direction from the tip back up the nozzle, part frame, as the file gives it
    # (5-axis words with a machine file, or I J K); NaN rows: not given; None: a 3-axis file
    tool_dir: np.ndarray | None = None
    dwell_s: np.ndarray | None = None   # (N,) seconds waited (G4) after the move ends; None: none
    # (N,) int: firmware retractions (G10: +1) minus primes (G11) after the move; None: none
    firmware_retract: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.xyz_mm.shape[0])

    @property
    def n_layers(self) -> int:
        return int(self.layer.max()) + 1 if len(self) and self.layer.max() >= 0 else 0

    @property
    def n_runs(self) -> int:
        return int(self.run.max()) + 1 if len(self) and self.run.max() >= 0 else 0

    def extrusion_points(self) -> np.ndarray:
        """Indices of the rows that start or continue an extrusion (run start points included)."""
        ext = self.extrude
        starts = np.zeros_like(ext)
        starts[:-1] = ext[1:] & ~ext[:-1]
        return np.flatnonzero(ext | starts)


def runs_from_extrude(extrude: np.ndarray) -> np.ndarray:
    """Run id per row: consecutive extruding rows share an id, others get -1."""
    ext = np.asarray(extrude, dtype=bool)
    starts = ext & ~np.concatenate(([False], ext[:-1]))
    ids = np.cumsum(starts) - 1
    return np.where(ext, ids, -1).astype(np.int32)
