"""Where the part sits on the bed: turning it about the bed normal, and `--place auto`, a search
of position and rotation inside the cell's bed area for the plan with the best objective.

Candidates are scored with the fast orientation path (no local NLP refinement) on a coarse grid of
positions x rotations, then refined locally around the best few with a halving step; the best few
are timed to rank them by cycle time or speed holding; the caller plans the winner in full.
"""
from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass

import numpy as np

from .cell import Cell, load_cell
from .errors import InputError
from .normals import Normals
from .toolpath import Toolpath

OBJECTIVES = ("margin", "cycle", "speed")
COARSE_ROTATIONS_DEG = (0.0, 90.0, 180.0, 270.0)
COARSE_GRID = 5             # positions per bed axis on the coarse grid
KEEP = 2                    # best candidates refined locally, and timed at the end
REFINE_ROUNDS = 2
SCREEN_POINTS = 256         # points of the reach screen
MARGIN_TIE_DEG = 1.0        # margins this close count as equal: then cycle time decides


def rotate_toolpath(tp: Toolpath, nr: Normals, rotation_deg: float) -> tuple[Toolpath, Normals]:
    """The part turned by rotation_deg about the bed normal (z) through the centre of its
    extrusion box; normals turn with it."""
    if rotation_deg == 0.0:
        return tp, nr
    rows = tp.extrusion_points()
    pts = tp.xyz_mm[rows] if len(rows) else tp.xyz_mm
    centre = 0.5 * (pts[:, :2].min(axis=0) + pts[:, :2].max(axis=0)) if len(pts) else np.zeros(2)
    a = math.radians(rotation_deg)
    R = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    xyz = tp.xyz_mm.copy()
    xyz[:, :2] = (xyz[:, :2] - centre) @ R.T + centre
    normal = nr.normal.copy()
    normal[:, :2] = normal[:, :2] @ R.T
    return dataclasses.replace(tp, xyz_mm=xyz), dataclasses.replace(nr, normal=normal)


def part_extent_mm(tp: Toolpath, rotation_deg: float) -> np.ndarray:
    """XY size (2,) of the extrusion box of the part turned by rotation_deg."""
    rows = tp.extrusion_points()
    pts = tp.xyz_mm[rows, :2] if len(rows) else tp.xyz_mm[:, :2]
    a = math.radians(rotation_deg)
    R = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    p = pts @ R.T
    return p.max(axis=0) - p.min(axis=0)


@dataclass(frozen=True)
class Score:
    x_mm: float
    y_mm: float
    rotation_deg: float
    unreachable: int
    joint_margin_deg: float          # smallest joint-limit margin over the joints
    wrist_deg: float                 # smallest |J5|
    margin_deg: float                # min(joint margin - required, |J5| - required)
    cycle_s: float | None = None     # finalists only
    within_tol_fraction: float | None = None

    def record(self) -> dict:
        return {k: v if isinstance(v, int) else
                (None if v is None or not math.isfinite(v) else round(float(v), 4))
                for k, v in dataclasses.asdict(self).items()}


def _key(s: Score, objective: str) -> tuple:
    """Sort key, smaller is better; position and rotation last so ties break the same way on
    every run."""
    tail = (s.rotation_deg, s.x_mm, s.y_mm)
    cycle = math.inf if s.cycle_s is None else s.cycle_s
    if objective == "margin":
        bucket = math.floor(s.margin_deg / MARGIN_TIE_DEG) if math.isfinite(s.margin_deg) \
            else -math.inf
        return (s.unreachable, -bucket, cycle, -s.margin_deg) + tail
    if objective == "cycle":
        return (s.unreachable, cycle, -s.margin_deg) + tail
    speed = -1.0 if s.within_tol_fraction is None else s.within_tol_fraction
    return (s.unreachable, -speed, cycle, -s.margin_deg) + tail


@functools.lru_cache(maxsize=8)
def _cell(cell: str | None, robot: str | None, tool: str | None) -> Cell:
    # Dask workers load the cell once each rather than receive the robot model per task
    return load_cell(cell, robot=robot, tool=tool)


def _orient_options(opts, x_mm: float, y_mm: float):
    return dataclasses.replace(opts.orient, refine=False, place=f"{x_mm!r},{y_mm!r}")


def _screen_axes(normal: np.ndarray, max_tilt_deg: float) -> np.ndarray:
    """-n pulled into the tilt cone about -z: the axis the planner would aim at, near enough to
    tell reachable placements from unreachable ones."""
    d = -normal / np.linalg.norm(normal, axis=1, keepdims=True)
    h = np.linalg.norm(d[:, :2], axis=1)
    t = math.radians(max_tilt_deg)
    over = np.arctan2(h, -d[:, 2]) > t
    scale = np.where(h > 0, math.sin(t) / np.maximum(h, 1e-12), 0.0)
    d[over, :2] *= scale[over, None]
    d[over, 2] = -math.cos(t)
    return d


def _screen(tp: Toolpath, nr: Normals, cell: Cell, opts, x_mm: float, y_mm: float) -> float:
    """Fraction of SCREEN_POINTS points spread along the path that no spin, branch or 360 deg
    equivalent reaches within the margins: a few milliseconds where the orientation stage would
    spend its longest time explaining why thousands of points fail."""
    from .cell import reach
    from .orient import place
    pick = np.unique(np.linspace(0, len(nr.rows) - 1, SCREEN_POINTS).astype(np.int64))
    rows = nr.rows[pick]
    xyz_m = (tp.xyz_mm[rows] + place(tp, f"{x_mm!r},{y_mm!r}")) * 1e-3
    axes = _screen_axes(nr.normal[pick], opts.orient.max_tilt_deg)
    spins = np.radians(np.arange(0.0, 360.0, 30.0))
    r = reach(cell, xyz_m, axes, spins, math.radians(opts.orient.joint_margin_deg),
              math.radians(opts.orient.wrist_margin_deg))
    return float(np.mean(r.score_rad < 0))


def score_candidate(tp: Toolpath, nr: Normals, opts, x_mm: float, y_mm: float,
                    rotation_deg: float, timed: bool = False) -> Score:
    """One placement scored with the fast orientation path (and timed when `timed`); one that
    fails the reach screen gets its estimated unreachable count without orientation planning."""
    from .orient import plan_orientation
    cell = _cell(opts.cell, opts.robot, opts.tool)
    tpr, nrr = rotate_toolpath(tp, nr, rotation_deg)
    if len(nrr.rows) == 0:
        raise InputError("--place auto: the G-code has no extrusion to place", tp.source)
    missed = _screen(tpr, nrr, cell, opts, x_mm, y_mm)
    if missed > 0:
        return Score(x_mm=float(x_mm), y_mm=float(y_mm), rotation_deg=float(rotation_deg),
                     unreachable=max(1, int(round(missed * len(nrr.rows)))),
                     joint_margin_deg=math.nan, wrist_deg=math.nan, margin_deg=-math.inf)
    traj, rep = plan_orientation(tpr, nrr, cell, _orient_options(opts, x_mm, y_mm))
    jm = float(min(rep.joint_margin_min_deg))
    q5 = float(rep.q5_min_abs_deg)
    margin = min(jm - opts.orient.joint_margin_deg, q5 - opts.orient.wrist_margin_deg)
    cycle = tol = None
    unreachable = int(rep.unreachable_count)
    if timed and unreachable == 0:
        from .errors import InfeasiblePlan
        from .pipeline import timing_setup
        from .timing import time_trajectory
        limits, travel = timing_setup(cell, opts)
        try:
            _, tr = time_trajectory(traj, limits, travel, solver=opts.timing_solver)
            cycle, tol = float(tr.cycle_s), float(tr.within_tol_fraction)
        except InfeasiblePlan:
            unreachable = 1      # a travel that cannot be flown ranks as unreachable
    return Score(x_mm=float(x_mm), y_mm=float(y_mm), rotation_deg=float(rotation_deg),
                 unreachable=unreachable, joint_margin_deg=jm, wrist_deg=q5,
                 margin_deg=float(margin) if np.isfinite(margin) else -math.inf,
                 cycle_s=cycle, within_tol_fraction=tol)


def _free_range(area_mm: np.ndarray, extent_mm: np.ndarray) -> np.ndarray:
    """Half-range (2,) the part's centre can move while the part stays on the bed."""
    return np.maximum(0.5 * (np.asarray(area_mm) - extent_mm), 0.0)


def _coarse(tp: Toolpath, area_mm: np.ndarray) -> list[tuple[float, float, float]]:
    out = []
    for rot in COARSE_ROTATIONS_DEG:
        half = _free_range(area_mm, part_extent_mm(tp, rot))
        xs = np.linspace(-half[0], half[0], COARSE_GRID) if half[0] > 0 else np.zeros(1)
        ys = np.linspace(-half[1], half[1], COARSE_GRID) if half[1] > 0 else np.zeros(1)
        out += [(round(float(x), 3), round(float(y), 3), rot) for x in xs for y in ys]
    return out


def _neighbours(s: Score, step_mm: np.ndarray, step_deg: float, tp: Toolpath,
                area_mm: np.ndarray) -> list[tuple[float, float, float]]:
    out = []
    for dx, dy, dr in ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)):
        rot = (s.rotation_deg + dr * step_deg) % 360.0
        half = _free_range(area_mm, part_extent_mm(tp, rot))
        x = float(np.clip(s.x_mm + dx * step_mm[0], -half[0], half[0]))
        y = float(np.clip(s.y_mm + dy * step_mm[1], -half[1], half[1]))
        out.append((round(x, 3), round(y, 3), round(rot, 3)))
    return out


def _score_all(part, opts, cands, client, timed=False) -> list[Score]:
    """Scores of candidates, in their order; part = (toolpath, normals), on the cluster as
    futures when a client is given."""
    if client is None:
        return [score_candidate(*part, opts, x, y, r, timed) for x, y, r in cands]
    futs = [client.submit(score_candidate, *part, opts, x, y, r, timed, pure=False)
            for x, y, r in cands]
    return client.gather(futs)


@dataclass(frozen=True)
class Placement:
    x_mm: float
    y_mm: float
    rotation_deg: float
    objective: str
    candidates: int
    best: Score
    runners_up: tuple[Score, ...]

    def record(self) -> dict:
        return {"mode": "auto", "objective": self.objective, "x_mm": self.x_mm,
                "y_mm": self.y_mm, "rotation_deg": self.rotation_deg,
                "candidates": self.candidates, "score": self.best.record(),
                "runners_up": [s.record() for s in self.runners_up]}


def search_placement(tp: Toolpath, nr: Normals, cell: Cell, opts, client=None) -> Placement:
    """The best placement of the part inside cell.area_mm for opts.place_objective: a coarse grid
    of positions x 4 rotations, local refinement of the best few with a halving step, and the
    finalists timed. Deterministic: candidates are generated and ranked in a fixed order, so a
    Dask client changes only where they are scored."""
    objective = opts.place_objective
    if objective not in OBJECTIVES:
        raise InputError(f"--place-objective must be one of {', '.join(OBJECTIVES)}")
    if cell.area_mm is None:
        raise InputError(f"--place auto needs the bed area: cell '{cell.name}' has no "
                         f"[wobj] area_mm = [X, Y]", cell.path)
    area = np.asarray(cell.area_mm, dtype=float)
    seen: dict[tuple, Score] = {}
    # the part goes to the workers once, held for the whole search (hash=False: a released
    # copy of an earlier search must not take this one's data with it)
    part = (tp, nr) if client is None else \
        tuple(client.scatter([tp, nr], broadcast=True, hash=False))

    def run(cands):
        new = [c for c in dict.fromkeys(cands) if c not in seen]
        for c, s in zip(new, _score_all(part, opts, new, client)):
            seen[c] = s

    def ranked():
        return sorted(seen.values(), key=lambda s: _key(s, "margin"))

    run(_coarse(tp, area))
    step = area / (COARSE_GRID - 1) / 2.0
    step_deg = 45.0
    for _ in range(REFINE_ROUNDS):
        best = ranked()[:KEEP]
        run([c for s in best for c in _neighbours(s, step, step_deg, tp, area)])
        step, step_deg = step / 2.0, step_deg / 2.0
    finalists = ranked()[:KEEP]
    timed = _score_all(part, opts, [(s.x_mm, s.y_mm, s.rotation_deg) for s in finalists],
                       client, timed=True)
    order = sorted(timed, key=lambda s: _key(s, objective))
    win = order[0]
    return Placement(x_mm=win.x_mm, y_mm=win.y_mm, rotation_deg=win.rotation_deg,
                     objective=objective, candidates=len(seen), best=win,
                     runners_up=tuple(order[1:]))
