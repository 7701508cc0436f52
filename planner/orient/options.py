"""Options and report of the orientation stage."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError

METHODS = ("optimize", "clip", "seed")


# a 5-axis or I J K file's tool directions are what its printer did: the smoothing may bend
# them by this much at most (estimated normals are smoothed freely: their turns are estimates)
FILE_DIRECTION_DEV_DEG = 3.0


@dataclass(frozen=True)
class OrientOptions:
    max_tilt_deg: float = 40.0
    joint_margin_deg: float = 5.0       # keep this far from every joint limit
    wrist_margin_deg: float = 10.0      # keep |q5| at least this
    smooth_mm: float = 1.5              # axis smoothing length along the path (0 = none)
    curve_mm: float = 2.0               # axis turn-rate smoothing length (0 = none): evens out
                                        # the turn rate, which the wrist must accelerate through
    max_dev_deg: float | None = None    # the smoothing keeps the axis this close to d* (0 = free;
                                        # None: FILE_DIRECTION_DEV_DEG where the G-code gives the
                                        # tool directions, free where they are estimated)
    method: str = "optimize"            # optimize | clip | seed
    place: str = "center"               # center | gcode | X,Y (mm)
    n_spins: int = 12                   # candidate spins of the sweep (evenly over 360 deg)
    station_mm: float = 5.0             # arc length between sweep stations
    max_stations_per_run: int = 2000
    comfort_deg: float = 15.0           # margins below this (beyond the required) cost in the DP
    wrist_comfort_deg: float = 45.0     # |q5| below this costs in the DP (a bent wrist moves less)
    wrist_weight: float = 0.05          # ... this much per deg^2 of shortfall and (deg/mm)^2 of
                                        # the run's mean tool turn rate (planar runs: no cost)
    spin_weight: float = 20.0           # DP cost of a spin change: weight * dspin^2 / ds_mm
    spin_smooth_mm: float = 3.0         # spin smoothing length after the DP
    refine: bool = True                 # the joint-space repair (CasADi/IPOPT)
    refine_below_deg: float = 0.5       # repair every point whose slack is below this
    window: int = 200                   # repair window (points) at the first try
    overlap: int = 50
    search: bool = True                 # other branches, stricter axes, baselines, run splits
    max_splits: int = 8                 # run splits per run before a run is declared infeasible
    block_points: int = 50_000          # points per block of whole runs (bounded memory; the
                                        # unit of work of a Dask client's workers; the runs
                                        # of a block choose their branches together)

    def validate(self) -> None:
        if self.method not in METHODS:
            raise InputError(f"unknown orientation method '{self.method}' "
                             f"(choose {', '.join(METHODS)})")
        if not 0.0 < self.max_tilt_deg < 90.0:
            raise InputError(f"--max-tilt must be more than 0 and less than 90 deg, not "
                             f"{self.max_tilt_deg:g} (for a nozzle held vertical give a small cone, "
                             f"e.g. 0.5)")
        if self.joint_margin_deg < 0 or self.wrist_margin_deg < 0:
            raise InputError("joint and wrist margins must not be negative")
        for name, flag in (("smooth_mm", "--smooth"), ("curve_mm", "--smooth-turn")):
            if not 0 <= getattr(self, name) < np.inf:
                raise InputError(f"{flag} must be a number of mm >= 0, not {getattr(self, name)}")
        if self.max_dev_deg is not None and not 0 <= self.max_dev_deg < 180:
            raise InputError(f"--max-dev must be a number of deg >= 0, not {self.max_dev_deg}")
        if (self.n_spins < 1 or not 3 <= self.window <= 512
                or not 0 <= self.overlap < self.window - 1):
            raise InputError("orientation sweep/window settings out of range")


@dataclass(frozen=True)
class OrientReport:
    points: int
    method: str
    offset_mm: tuple[float, float, float]
    tilt_max_deg: float
    tilt_p95_deg: float
    clipped_points: int                  # d* outside the cone
    deviation_mean_deg: float            # angle(tool z, d*) where d* is inside the cone
    deviation_p95_deg: float
    deviation_max_deg: float
    clipped_boundary_error_deg: float    # max |tilt - max_tilt| where d* is outside the cone
    axis_rate_max_deg_mm: float
    axis_rate_p99_deg_mm: float
    joint_margin_min_deg: tuple[float, ...]   # per joint, distance to the datasheet limit
    q5_min_abs_deg: float
    branch_changes_in_runs: int
    j6_travel_deg: float                 # summed |dq6| inside runs
    joint_rate_max_deg_mm: float         # largest joint step per mm of path inside runs
    stations: int
    refined_points: int                  # points whose joints the repair changed
    refine_windows: int                  # repair NLP solves (retries included)
    refine_failures: int                 # ... of which failed (a larger retry may follow)
    repair_points_tried: int             # points inside some repair window
    repair_points_fixed: int             # infeasible before the repair, inside every limit after
    rescued_runs: dict                   # strategy -> runs it made feasible after the fast path
    run_splits: int                      # stops inside a bead with a reconfiguration (listed)
    unreachable_count: int
    unreachable: list = field(default_factory=list)   # dicts: index, layer, xyz_mm, reason,
                                                      # alone_reachable
    splits: list = field(default_factory=list)        # dicts: index, layer, xyz_mm
    solve_s: float = 0.0
    stage_s: dict = field(default_factory=dict)
