"""Plan report: a JSON record for machines and a self-contained HTML page for people.

`build_report` takes plain values (mappings, sequences, numpy arrays, or any dataclass, which it
flattens with `dataclasses.asdict`) so it does not depend on the other stages' classes. Metrics
that can be measured on the executed path (tilt, margins, speed error, cycle time...) are measured
here from `ReportArrays`; stage-specific figures (normal corrections, solver statistics) come in
through `metrics=` and win over the measured ones.

Determinism: the JSON is written with sorted keys and floats rounded to 6 decimals, NaN/inf as
null, no timestamps. The only values that change from run to run are the per-stage seconds under
"timing_s"; `build_report(..., deterministic=True)` (the `nps plan` default; `--timings` records
them) writes them as null, with the same keys, so that the same input gives byte-identical files.
"""
from __future__ import annotations

import base64
import dataclasses
import hashlib
import html
import json
import math
import os
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from . import __version__
from .atomic import StagedOutputs, atomic_write
from .kinematics import matrix_to_quat
from .toolpath import runs_from_extrude
from .trajectory import REACH_REASONS

SPEED_TOL = 0.02            # TCP speed error tolerance (fraction of the commanded feed)
MAX_LISTED_UNREACHABLE = 10_000
MAX_LISTED_DIPS = 1_000
VIEW3D_POINTS = 50_000      # points drawn in the 3D view (plus every unreachable one, capped)
LAYER_MAP_POINTS = 120_000  # points over all layer maps
LAYER_MAP_PER_LAYER = 6_000
TRACE_BUCKETS = 2_000       # min/max buckets of the time traces (speed, extrusion, joints)
HTML_TABLE_ROWS = 200
_ROUND = 6


# ---- inputs ------------------------------------------------------------------------------------

@dataclass(frozen=True)
class ReportArrays:
    """The executed path, one row per trajectory target (wobj frame, mm / deg / s)."""
    xyz_mm: np.ndarray              # (M, 3)
    tilt_deg: np.ndarray            # (M,)
    normal_dev_deg: np.ndarray      # (M,) angle between tool z and -n (what smoothing / the cone cost)
    layer: np.ndarray               # (M,) int
    extrude: np.ndarray             # (M,) bool: the segment arriving here deposits material
    feed_mm_s: np.ndarray           # (M,) commanded TCP speed of the arriving segment
    q_deg: np.ndarray               # (M, 6)
    joint_limits_deg: np.ndarray    # (6, 2) lower, upper
    unreachable: np.ndarray         # (M,) REACH_* code (a bool mask counts as code 1)
    t_s: np.ndarray | None = None
    v_mm_s: np.ndarray | None = None
    e_rate_mm_s: np.ndarray | None = None
    run: np.ndarray | None = None           # (M,) run id, -1 travel; derived from extrude if None
    branch: np.ndarray | None = None        # (M,) IK branch
    source_line: np.ndarray | None = None   # (M,) G-code line (1-based), -1 for inserted rows

    def __post_init__(self) -> None:
        m = self.xyz_mm.shape[0]
        if self.xyz_mm.shape != (m, 3) or self.q_deg.shape != (m, 6):
            raise ValueError("ReportArrays: xyz_mm must be (M, 3) and q_deg (M, 6)")
        if np.shape(self.joint_limits_deg) != (6, 2):
            raise ValueError("ReportArrays: joint_limits_deg must be (6, 2)")
        for name in ("tilt_deg", "normal_dev_deg", "layer", "extrude", "feed_mm_s", "unreachable",
                     "t_s", "v_mm_s", "e_rate_mm_s", "run", "branch", "source_line"):
            a = getattr(self, name)
            if a is not None and np.shape(a) != (m,):
                raise ValueError(f"ReportArrays: {name} must have shape ({m},), got {np.shape(a)}")

    def __len__(self) -> int:
        return int(self.xyz_mm.shape[0])

    @property
    def timed(self) -> bool:
        return self.t_s is not None

    @property
    def codes(self) -> np.ndarray:
        u = np.asarray(self.unreachable)
        return u.astype(np.int8) if u.dtype != bool else u.astype(np.int8)

    @property
    def runs(self) -> np.ndarray:
        return np.asarray(self.run) if self.run is not None else runs_from_extrude(self.extrude)

    @classmethod
    def from_trajectory(cls, traj: Any, joint_limits_deg: Any,
                        source_line: np.ndarray | None = None) -> "ReportArrays":
        """Convert a planner.trajectory.Trajectory (SI) to report units."""
        qw, qx, qy, qz = (np.asarray(traj.quat_wxyz, float)[:, k] for k in range(4))
        tool_z = np.stack([2 * (qx * qz + qw * qy), 2 * (qy * qz - qw * qx),
                           1 - 2 * (qx * qx + qy * qy)], axis=1)
        cosang = np.clip(-np.einsum("ij,ij->i", tool_z, np.asarray(traj.normal, float)), -1, 1)
        scale = lambda a, k: None if a is None else np.asarray(a, float) * k  # noqa: E731
        return cls(xyz_mm=np.asarray(traj.xyz_m, float) * 1e3,
                   tilt_deg=np.asarray(traj.tilt_deg, float),
                   normal_dev_deg=np.degrees(np.arccos(cosang)),
                   layer=np.asarray(traj.layer), extrude=np.asarray(traj.extrude, bool),
                   feed_mm_s=np.asarray(traj.feed_m_s, float) * 1e3,
                   q_deg=np.degrees(np.asarray(traj.q_rad, float)),
                   joint_limits_deg=np.asarray(joint_limits_deg, float),
                   unreachable=np.asarray(traj.unreachable), t_s=traj.t_s,
                   v_mm_s=scale(traj.v_m_s, 1e3), e_rate_mm_s=traj.e_rate_mm_s,
                   run=np.asarray(traj.run), branch=np.asarray(traj.branch),
                   source_line=source_line)


# ---- poses -------------------------------------------------------------------------------------

def pose_dict(position_mm: Sequence[float], quaternion_wxyz: Sequence[float]) -> dict:
    """The report's pose form; the quaternion is normalised with w >= 0 (one sign per rotation)."""
    p = np.asarray(position_mm, float).reshape(3)
    q = np.asarray(quaternion_wxyz, float).reshape(4)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-12:
        raise ValueError(f"pose: quaternion {q.tolist()} is not a rotation")
    q = q / n
    if q[0] < 0:
        q = -q
    return {"position_mm": p.tolist(), "quaternion_wxyz": q.tolist()}


def quat_from_matrix(r: np.ndarray) -> np.ndarray:
    """Rotation matrix -> unit quaternion (w, x, y, z), w >= 0."""
    return matrix_to_quat(np.asarray(r, float))


def as_pose(obj: Any) -> dict:
    """Accept a pose dict, a (position_mm, quaternion_wxyz) pair, a 4x4 matrix in metres (SI, as
    inside the planner) or anything with `.homogeneous` (pinocchio SE3)."""
    if isinstance(obj, Mapping):
        return pose_dict(obj["position_mm"], obj["quaternion_wxyz"])
    if hasattr(obj, "homogeneous"):
        obj = obj.homogeneous
    a = np.asarray(obj, dtype=object if isinstance(obj, (tuple, list)) else float)
    if a.shape == (4, 4):
        t = np.asarray(a, float)
        return pose_dict(t[:3, 3] * 1e3, quat_from_matrix(t[:3, :3]))
    if isinstance(obj, (tuple, list)) and len(obj) == 2:
        return pose_dict(obj[0], obj[1])
    raise ValueError(f"pose: cannot read {type(obj).__name__} as a pose")


# ---- measured metrics --------------------------------------------------------------------------

def _segments(a: ReportArrays) -> tuple[np.ndarray, np.ndarray | None]:
    """Length (mm) and duration (s) of the segment arriving at each row (row 0: zero)."""
    seg = np.zeros(len(a))
    if len(a) > 1:
        seg[1:] = np.linalg.norm(np.diff(a.xyz_mm, axis=0), axis=1)
    dt = None
    if a.timed:
        dt = np.zeros(len(a))
        dt[1:] = np.diff(np.asarray(a.t_s, float))
    return seg, dt


def _segment_speed(a: ReportArrays, seg: np.ndarray, dt: np.ndarray) -> np.ndarray:
    """Mean TCP speed over each arriving segment (length / duration): what the traj CSV implies."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(dt > 0, seg / np.where(dt > 0, dt, 1.0), np.nan)


def _stats(x: np.ndarray) -> dict:
    x = x[np.isfinite(x)]
    if not x.size:
        return {"max": None, "p95": None, "mean": None}
    return {"max": float(x.max()), "p95": float(np.percentile(x, 95)), "mean": float(x.mean())}


def path_metrics(a: ReportArrays, tol: float = SPEED_TOL) -> dict:
    """Metrics measured on the executed path (see DESIGN.md Outputs)."""
    m = len(a)
    codes = a.codes
    ok = codes == 0
    ext = np.asarray(a.extrude, bool)
    starts = np.zeros(m, bool)
    starts[:-1] = ext[1:] & ~ext[:-1]
    ext_pts = (ext | starts) & ok
    layer = np.asarray(a.layer)
    runs = a.runs
    seg, dt = _segments(a)

    q = np.asarray(a.q_deg, float)[ok]
    q = q[np.all(np.isfinite(q), axis=1)]
    lim = np.asarray(a.joint_limits_deg, float)
    if q.shape[0]:
        margin = np.minimum(q.min(axis=0) - lim[:, 0], lim[:, 1] - q.max(axis=0))
        wrist = float(np.abs(q[:, 4]).min())
    else:
        margin, wrist = np.full(6, np.nan), None

    out: dict = {
        "points": m,
        "extrusion_points": int((ext | starts).sum()),
        "layers": int(np.unique(layer[layer >= 0]).size),
        "runs": int(np.unique(runs[runs >= 0]).size),
        "tilt_deg": _stats(np.asarray(a.tilt_deg, float)[ext_pts]),
        "normal_deviation_deg": _stats(np.asarray(a.normal_dev_deg, float)[ext_pts]),
        "joint_margin_deg": [None if not np.isfinite(v) else float(v) for v in margin],
        "joint_margin_min_deg": float(np.nanmin(margin)) if np.isfinite(margin).any() else None,
        "joint_margin_min_joint": int(np.nanargmin(margin)) + 1 if np.isfinite(margin).any() else None,
        "wrist_margin_deg": wrist,
        "extrusion_length_mm": float(seg[ext].sum()),
        "travel_length_mm": float(seg[~ext].sum()),
        "unreachable_points": int((~ok).sum()),
    }
    if a.branch is not None:
        b = np.asarray(a.branch)
        change = np.zeros(m, bool)
        change[1:] = b[1:] != b[:-1]
        out["branch_changes"] = int(change.sum())
        out["branch_changes_in_runs"] = int((change & (runs >= 0)).sum())
    else:
        out["branch_changes"] = out["branch_changes_in_runs"] = None
    if dt is not None:
        t = np.asarray(a.t_s, float)
        out["cycle_time_s"] = float(t[-1] - t[0]) if m else 0.0
        out["extrusion_time_s"] = float(dt[ext].sum())
        out["travel_time_s"] = float(dt[~ext].sum())
        vseg = _segment_speed(a, seg, dt)
        feed = np.asarray(a.feed_mm_s, float)
        use = ext & (seg > 0) & (feed > 0) & np.isfinite(vseg)
        err = np.abs(vseg[use] - feed[use]) / feed[use]
        length = seg[use]
        out["tcp_speed_error"] = {
            "tolerance": tol,
            "within_tolerance_fraction": float(length[err <= tol].sum() / length.sum()) if length.sum() > 0 else None,
            "max_fraction": float(err.max()) if err.size else None,
            "definition": "segment mean TCP speed (length / duration) vs commanded feed, "
                          "fraction of extrusion length",
        }
    else:
        out["cycle_time_s"] = out["extrusion_time_s"] = out["travel_time_s"] = None
        out["tcp_speed_error"] = None
    return out


def unreachable_points(a: ReportArrays, max_listed: int = MAX_LISTED_UNREACHABLE) -> dict:
    """Every unreachable target with its reason (the first `max_listed` in path order)."""
    codes = a.codes
    idx = np.flatnonzero(codes != 0)
    by_reason: dict[str, int] = {}
    if idx.size:
        vals, counts = np.unique(codes[idx], return_counts=True)
        by_reason = {_reason(int(v)): int(c) for v, c in zip(vals, counts)}
    shown = idx[:max_listed]
    pts = []
    xyz = np.asarray(a.xyz_mm, float)
    for i in shown.tolist():  # bounded by max_listed
        p = {"index": i, "layer": int(a.layer[i]), "xyz_mm": xyz[i].tolist(),
             "reason": _reason(int(codes[i]))}
        if a.source_line is not None:
            p["line"] = int(a.source_line[i])
        pts.append(p)
    return {"count": int(idx.size), "by_reason": by_reason, "listed": len(pts), "points": pts}


def _reason(code: int) -> str:
    return REACH_REASONS[code] if 0 <= code < len(REACH_REASONS) else f"code {code}"


def speed_dips(a: ReportArrays, tol: float = SPEED_TOL, joint_speed_deg_s: Sequence[float] | None = None,
               max_listed: int = MAX_LISTED_DIPS) -> dict:
    """Stretches of extrusion where the TCP runs slower than (1 - tol) x feed.

    The limiting constraint is estimated at the slowest segment: a joint whose speed is within 5 %
    of its maximum is named; otherwise the dip is acceleration-bound. The longest dips are listed.
    """
    empty = {"count": 0, "total_length_mm": 0.0, "listed": 0, "tolerance": tol, "dips": []}
    if not a.timed or len(a) < 2:
        return empty
    seg, dt = _segments(a)
    vseg = _segment_speed(a, seg, dt)
    feed = np.asarray(a.feed_mm_s, float)
    ext = np.asarray(a.extrude, bool)
    runs = a.runs
    slow = ext & (seg > 0) & (feed > 0) & np.isfinite(vseg) & (vseg < feed * (1 - tol))
    idx = np.flatnonzero(slow)
    if not idx.size:
        return empty
    new = np.ones(idx.size, bool)
    new[1:] = (np.diff(idx) != 1) | (runs[idx[1:]] != runs[idx[:-1]])
    pos = np.flatnonzero(new)
    gid = np.cumsum(new) - 1
    lengths = np.add.reduceat(seg[idx], pos)
    first, last = idx[pos], idx[np.r_[pos[1:] - 1, idx.size - 1]]
    # slowest row of each dip: sort by (dip, speed ratio) and take each dip's first
    ratio = vseg[idx] / feed[idx]
    order = np.lexsort((ratio, gid))
    slowest = idx[order[np.r_[0, np.flatnonzero(np.diff(gid[order])) + 1]]]
    run_start = runs[first - 1] != runs[first]
    run_end = np.ones(first.size, bool)
    inside = last + 1 < len(a)
    run_end[inside] = runs[last[inside] + 1] != runs[last[inside]]

    pick = np.lexsort((first, -lengths))[:max_listed]  # longest first, then path order
    limit = _dip_limits(a, dt, slowest[pick], joint_speed_deg_s)
    xyz = np.asarray(a.xyz_mm, float)
    dips = []
    for k, lim_name in zip(pick.tolist(), limit):  # bounded by max_listed
        i0, i1, s = int(first[k]), int(last[k]), int(slowest[k])
        where = ("whole run" if run_start[k] and run_end[k] else "run start" if run_start[k]
                 else "run end" if run_end[k] else "inside run")
        dips.append({"layer": int(a.layer[i0]), "run": int(runs[i0]), "where": where,
                     "first_index": i0, "last_index": i1, "xyz_mm": xyz[i0 - 1].tolist(),
                     "length_mm": float(lengths[k]), "min_speed_mm_s": float(vseg[s]),
                     "feed_mm_s": float(feed[s]), "limit": lim_name})
    return {"count": int(pos.size), "total_length_mm": float(lengths.sum()), "listed": len(dips),
            "tolerance": tol, "dips": dips}


def _dip_limits(a: ReportArrays, dt: np.ndarray, rows: np.ndarray,
                joint_speed_deg_s: Sequence[float] | None) -> list[str]:
    if joint_speed_deg_s is None or not rows.size:
        return ["unknown"] * int(rows.size)
    q = np.asarray(a.q_deg, float)
    qd = np.abs(q[rows] - q[rows - 1]) / dt[rows][:, None]
    use = qd / np.asarray(joint_speed_deg_s, float)[None, :]
    j = np.argmax(use, axis=1)
    return [f"J{jj + 1} speed" if u >= 0.95 else "acceleration"
            for jj, u in zip(j.tolist(), use[np.arange(rows.size), j].tolist())]


# ---- the report --------------------------------------------------------------------------------

def file_facts(path: str | os.PathLike) -> dict:
    """sha256 and size of an input, read in chunks so a large G-code does not fill memory."""
    h = hashlib.sha256()
    size = 0
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
            size += len(chunk)
    return {"sha256": h.hexdigest(), "size_bytes": size}


def build_report(*, gcode_path: str | os.PathLike | None, dialect: str = "",
                 options: Any = None, cell: Any = None, placement_offset_mm: Sequence[float] = (0, 0, 0),
                 limits: Any = None, timing_s: Mapping[str, float] | None = None,
                 metrics: Any = None, arrays: ReportArrays | None = None,
                 unreachable: Any = None, dips: Any = None,
                 warnings: Iterable[str] = (), feasible: bool | None = None,
                 deterministic: bool = False) -> dict:
    """Assemble the report dict (already rounded and JSON-ready).

    cell: {"robot": NAME, "wobj": pose, "tool": pose}, poses in any form `as_pose` reads.
    limits: e.g. max_tilt_deg, joint_margin_deg, wrist_margin_deg, joint_limits_deg (6x2),
    joint_speed_deg_s (6), feed/acceleration limits; passed through.
    metrics: stage figures (e.g. normal_corrections); they override measured ones of the same key.
    unreachable / dips: as returned by `unreachable_points` / `speed_dips` (or the timing stage's
    own list of dips); measured from `arrays` when None.
    feasible: defaults to "no unreachable point".
    """
    limits_d = _plain(limits) or {}
    inputs: dict = {"gcode": None if gcode_path is None else str(gcode_path), "sha256": None,
                    "size_bytes": None, "dialect": dialect}
    if gcode_path is not None and Path(gcode_path).is_file():
        inputs.update(file_facts(gcode_path))

    measured = path_metrics(arrays) if arrays is not None else {}
    measured.setdefault("normal_corrections", None)
    measured.update(_plain(metrics) or {})

    if unreachable is None:
        unreachable = unreachable_points(arrays) if arrays is not None else \
            {"count": 0, "by_reason": {}, "listed": 0, "points": []}
    unreachable = _plain(unreachable)
    if isinstance(unreachable, list):  # a bare list of points
        unreachable = {"count": len(unreachable), "listed": len(unreachable), "points": unreachable,
                       "by_reason": _count_reasons(unreachable)}
    measured["unreachable_points"] = int(unreachable["count"])

    if dips is None:
        dips = speed_dips(arrays, joint_speed_deg_s=limits_d.get("joint_speed_deg_s")) \
            if arrays is not None else {"count": 0, "total_length_mm": 0.0, "listed": 0, "dips": []}
    dips = _plain(dips)
    if isinstance(dips, list):
        dips = {"count": len(dips), "listed": len(dips), "dips": dips,
                "total_length_mm": float(sum(d.get("length_mm", 0.0) or 0.0 for d in dips))}
    measured["speed_dips"] = int(dips["count"])

    timings = {str(k): (None if deterministic else float(v)) for k, v in (timing_s or {}).items()}
    if timings:
        timings["total"] = None if deterministic else float(sum(v for k, v in timings.items() if k != "total"))

    cell_d = None
    if cell is not None:
        c = _plain(cell) if not isinstance(cell, Mapping) else dict(cell)
        cell_d = {"robot": str(c.get("robot", "")), "wobj": as_pose(c["wobj"]), "tool": as_pose(c["tool"])}
        cell_d.update({k: v for k, v in c.items() if k not in cell_d})

    report = {
        "nps_version": __version__,
        "feasible": bool(unreachable["count"] == 0) if feasible is None else bool(feasible),
        "inputs": inputs,
        "options": _plain(options) or {},
        "cell": cell_d,
        "placement_offset_mm": [float(v) for v in placement_offset_mm],
        "limits": limits_d,
        "timing_s": timings,
        "deterministic": bool(deterministic),
        "metrics": measured,
        "unreachable": unreachable,
        "speed_dips": dips,
        "warnings": [str(w) for w in warnings],
    }
    return _jsonable(report)


def _count_reasons(points: list) -> dict:
    out: dict[str, int] = {}
    for p in points:
        r = str(p.get("reason", ""))
        out[r] = out.get(r, 0) + 1
    return out


def _plain(obj: Any) -> Any:
    """Dataclasses and argparse namespaces to dicts; other values unchanged."""
    if obj is None:
        return None
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return dataclasses.asdict(obj)
    if hasattr(obj, "__dict__") and type(obj).__name__ == "Namespace":
        return {k: v for k, v in vars(obj).items() if not callable(v)}
    if isinstance(obj, Mapping):
        return dict(obj)
    return obj


def _jsonable(obj: Any) -> Any:
    """JSON-ready copy: numpy to Python, floats rounded (-0.0 -> 0.0), NaN/inf -> None."""
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        x = float(obj)
        return round(x, _ROUND) + 0.0 if math.isfinite(x) else None
    if obj is None or isinstance(obj, str):
        return obj
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return _jsonable(dataclasses.asdict(obj))
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    raise TypeError(f"report: cannot write {type(obj).__name__} to JSON")


def report_json_text(report: Mapping) -> str:
    return json.dumps(_jsonable(report), sort_keys=True, indent=2, allow_nan=False,
                      ensure_ascii=False) + "\n"


def write_report_json(path: str | os.PathLike, report: Mapping, staged: StagedOutputs | None = None) -> Path:
    """Write atomically, or into `staged` so that the CLI publishes all outputs together."""
    return _write_text(path, report_json_text(report), staged)


def _write_text(path: str | os.PathLike, text: str, staged: StagedOutputs | None) -> Path:
    if staged is not None:
        with staged.open(path) as f:
            f.write(text)
    else:
        with atomic_write(path) as f:
            f.write(text)
    return Path(path)


# ---- HTML --------------------------------------------------------------------------------------

def _b64(a: np.ndarray, dtype: str) -> str:
    return base64.b64encode(np.ascontiguousarray(a, dtype=dtype).tobytes()).decode("ascii")


def _f32(a: np.ndarray) -> str:
    return _b64(np.asarray(a, float), "<f4")


def _view3d_data(a: ReportArrays, max_points: int) -> dict:
    m = len(a)
    codes = a.codes
    stride = max(1, -(-m // max_points))
    bad = np.flatnonzero(codes != 0)[:max_points // 5]
    keep = np.unique(np.concatenate([np.arange(0, m, stride), bad, [m - 1] if m else []]).astype(np.int64))
    runs = a.runs
    ext = np.asarray(a.extrude, bool)
    # how to join shown point k-1 to k: 1 extrusion (same run), 2 travel (no extrusion between), 0 gap
    link = np.zeros(keep.size, np.uint8)
    if keep.size > 1:
        n_ext = np.cumsum(ext)
        same_run = (runs[keep[1:]] == runs[keep[:-1]]) & (runs[keep[1:]] >= 0)
        no_ext = n_ext[keep[1:]] - n_ext[keep[:-1]] == 0
        link[1:] = np.where(same_run, 1, np.where(no_ext, 2, 0))
    return {"n_total": m, "n_shown": int(keep.size), "stride": stride, "n_bad_total": int(bad.size),
            "xyz": _f32(np.asarray(a.xyz_mm, float)[keep].ravel()),
            "tilt": _f32(np.asarray(a.tilt_deg, float)[keep]),
            "link": _b64(link, "u1"), "bad": _b64(codes[keep], "u1")}


def _layer_data(a: ReportArrays, total: int, per_layer: int) -> dict:
    layer = np.asarray(a.layer)
    ext = np.asarray(a.extrude, bool)
    rows = np.flatnonzero(ext & (layer >= 0))
    ids, counts = np.unique(layer[rows], return_counts=True)
    cap = max(200, min(per_layer, total // max(1, ids.size)))
    order = rows[np.argsort(layer[rows], kind="stable")]
    lay = layer[order]
    starts = np.r_[0, np.cumsum(counts)[:-1]]
    rank = np.arange(order.size) - np.repeat(starts, counts)   # position inside its layer
    stride = np.repeat(np.maximum(1, -(-counts // cap)), counts)
    codes = a.codes
    keep = (rank % stride == 0) | (codes[order] != 0)
    sel = order[keep]
    shown_counts = np.bincount(np.searchsorted(ids, lay[keep]), minlength=ids.size)
    tilt = np.asarray(a.tilt_deg, float)
    dev = np.asarray(a.normal_dev_deg, float)
    # per-layer figures over all points, not the shown subset
    ok = codes[order] == 0
    lmax_t, lp95_t, lmax_d = (np.full(ids.size, np.nan) for _ in range(3))
    bounds = np.r_[starts, order.size]
    for k in range(ids.size):  # per layer, not per point
        s = slice(bounds[k], bounds[k + 1])
        t_ok = tilt[order[s]][ok[s]]
        d_ok = dev[order[s]][ok[s]]
        t_ok, d_ok = t_ok[np.isfinite(t_ok)], d_ok[np.isfinite(d_ok)]
        if t_ok.size:
            lmax_t[k], lp95_t[k] = t_ok.max(), np.percentile(t_ok, 95)
        if d_ok.size:
            lmax_d[k] = d_ok.max()
    xyz = np.asarray(a.xyz_mm, float)
    return {"ids": ids.tolist(), "counts": counts.tolist(), "shown": shown_counts.tolist(),
            "n_total": int(rows.size), "n_shown": int(sel.size),
            "xy": _f32(xyz[sel, :2].ravel()), "tilt": _f32(tilt[sel]), "dev": _f32(dev[sel]),
            "bad": _b64(codes[sel], "u1"),
            "tilt_max": _f32(lmax_t), "tilt_p95": _f32(lp95_t), "dev_max": _f32(lmax_d),
            "bad_count": np.bincount(np.searchsorted(ids, layer[rows][codes[rows] != 0]),
                                     minlength=ids.size).tolist() if ids.size else []}


def _bucket_minmax(x: np.ndarray, edges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    x = np.where(np.isfinite(x), x, np.nan)
    with np.errstate(invalid="ignore"):
        lo = np.fmin.reduceat(x, edges, axis=0)
        hi = np.fmax.reduceat(x, edges, axis=0)
    return lo, hi


def _trace_data(a: ReportArrays, buckets: int) -> dict:
    m = len(a)
    if m == 0:
        return {"n": 0}
    if a.timed:
        x, xlabel = np.asarray(a.t_s, float), "time (s)"
    else:
        seg, _ = _segments(a)
        x, xlabel = np.cumsum(seg), "path length (mm)"
    nb = min(m, buckets)
    edges = np.unique((np.arange(nb) * m) // nb)
    ends = np.r_[edges[1:], m - 1]   # to the next bucket's first row: no gaps across long travels
    out: dict = {"n": int(edges.size), "n_total": m, "x_label": xlabel,
                 "x0": _f32(x[edges]), "x1": _f32(x[ends])}
    if a.v_mm_s is not None:
        v = np.asarray(a.v_mm_s, float)
        ext = np.asarray(a.extrude, bool)
        lo, hi = _bucket_minmax(np.where(ext, v, np.nan), edges)
        out["v_lo"], out["v_hi"] = _f32(lo), _f32(hi)
        lo, hi = _bucket_minmax(np.where(ext, np.nan, v), edges)
        out["tv_lo"], out["tv_hi"] = _f32(lo), _f32(hi)
    lo, hi = _bucket_minmax(np.where(a.extrude, np.asarray(a.feed_mm_s, float), np.nan), edges)
    out["feed_hi"] = _f32(hi)
    if a.e_rate_mm_s is not None:
        lo, hi = _bucket_minmax(np.asarray(a.e_rate_mm_s, float), edges)
        out["e_lo"], out["e_hi"] = _f32(lo), _f32(hi)
    q = np.asarray(a.q_deg, float).copy()
    q[a.codes != 0] = np.nan  # unreachable rows carry no meaningful joints
    lo, hi = _bucket_minmax(q, edges)
    out["q_lo"], out["q_hi"] = _f32(lo.ravel()), _f32(hi.ravel())
    return out


def _fmt(v: Any, nd: int = 2, unit: str = "") -> str:
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return f"{v:,}{unit}"
    if isinstance(v, float):
        return f"{v:,.{nd}f}{unit}"
    return f"{v}{unit}"


def _hms(s: float | None) -> str:
    if s is None:
        return "–"
    s = float(s)
    h, rem = divmod(int(round(s)), 3600)
    mnt, sec = divmod(rem, 60)
    return f"{h}:{mnt:02d}:{sec:02d} ({s:,.1f} s)"


def _pose_text(p: Mapping | None) -> str:
    if not p:
        return "–"
    pos = ", ".join(f"{v:.3f}" for v in p["position_mm"])
    q = ", ".join(f"{v:.6f}" for v in p["quaternion_wxyz"])
    return f"[{pos}] mm, q = [{q}]"


def _summary_rows(r: Mapping) -> list[tuple[str, str, str]]:
    """(label, value, state) rows; state is ok / warn / bad / '' for the colour."""
    m, lim = r.get("metrics", {}), r.get("limits", {})
    rows: list[tuple[str, str, str]] = []
    add = lambda label, value, state="": rows.append((label, value, state))  # noqa: E731
    add("Plan", "feasible" if r.get("feasible") else "INFEASIBLE", "ok" if r.get("feasible") else "bad")
    inp = r.get("inputs", {})
    add("G-code", f"{inp.get('gcode') or '–'} ({_fmt(inp.get('size_bytes'), unit=' bytes')}, "
                  f"dialect {inp.get('dialect') or '–'})")
    add("sha256", str(inp.get("sha256") or "–"))
    cell = r.get("cell") or {}
    add("Robot", str(cell.get("robot") or "–"))
    add("wobj in base", _pose_text(cell.get("wobj")))
    add("Tool (TCP in tool0)", _pose_text(cell.get("tool")))
    off = r.get("placement_offset_mm") or []
    add("Placement offset", "[" + ", ".join(f"{v:.3f}" for v in off) + "] mm")
    add("Points / extrusion points", f"{_fmt(m.get('points'))} / {_fmt(m.get('extrusion_points'))}")
    add("Layers / runs", f"{_fmt(m.get('layers'))} / {_fmt(m.get('runs'))}")
    t, max_tilt = m.get("tilt_deg") or {}, lim.get("max_tilt_deg")
    state = "" if max_tilt is None or t.get("max") is None else ("ok" if t["max"] <= max_tilt + 1e-6 else "bad")
    add("Tilt max / p95", f"{_fmt(t.get('max'))}° / {_fmt(t.get('p95'))}°"
        + (f" (limit {_fmt(max_tilt)}°)" if max_tilt is not None else ""), state)
    d = m.get("normal_deviation_deg") or {}
    add("Deviation from normal max / p95", f"{_fmt(d.get('max'))}° / {_fmt(d.get('p95'))}°")
    add("Normal corrections", _fmt(m.get("normal_corrections")))
    c = m.get("collision")
    if c is not None:
        if not c.get("enabled"):
            add("Collision", "not checked (--no-collision)", "warn")
        elif not c.get("checked"):
            add("Collision", "not checked (the tool has no [[collision]] shapes)", "warn")
        else:
            under = int(c.get("rows_under_clearance") or 0)
            add("Clearance min / p1",
                f"{_fmt(c.get('min_clearance_mm'), 3)} / {_fmt(c.get('p1_clearance_mm'), 3)} mm "
                f"(limit {_fmt(c.get('clearance_mm'))} mm; {_fmt(under)} rows under; "
                f"{_fmt(c.get('points_moved'))} points moved by avoidance)",
                "ok" if under == 0 else "bad")
            if c.get("robot_bed_min_mm") is not None:
                low = int(c.get("robot_rows_under") or 0)
                add("Robot links to bed min", f"{_fmt(c.get('robot_bed_min_mm'))} mm "
                    f"({_fmt(low)} rows under)", "ok" if low == 0 else "bad")
    jm, need = m.get("joint_margin_min_deg"), lim.get("joint_margin_deg")
    state = "" if jm is None or need is None else ("ok" if jm >= need - 1e-6 else "bad")
    per = ", ".join(f"J{k + 1} {_fmt(v, 1)}" for k, v in enumerate(m.get("joint_margin_deg") or []))
    add("Joint-limit margin (min)", f"{_fmt(jm)}° at J{m.get('joint_margin_min_joint') or '–'}"
        + (f" (required {_fmt(need)}°)" if need is not None else "") + (f"; {per}°" if per else ""), state)
    wm, need = m.get("wrist_margin_deg"), lim.get("wrist_margin_deg")
    state = "" if wm is None or need is None else ("ok" if wm >= need - 1e-6 else "bad")
    add("Wrist margin (min |q5|)", f"{_fmt(wm)}°" + (f" (required {_fmt(need)}°)" if need is not None else ""),
        state)
    bc, bci = m.get("branch_changes"), m.get("branch_changes_in_runs")
    add("IK branch changes (inside runs)", f"{_fmt(bc)} ({_fmt(bci)})",
        "" if bci is None else ("ok" if bci == 0 else "bad"))
    se = m.get("tcp_speed_error") or {}
    if se:
        frac = se.get("within_tolerance_fraction")
        add(f"TCP speed within {100 * se.get('tolerance', SPEED_TOL):.0f} % of feed",
            f"{_fmt(None if frac is None else 100 * frac)} % of extrusion length; max error "
            f"{_fmt(None if se.get('max_fraction') is None else 100 * se['max_fraction'])} %"
            + ("" if se.get("zone_slow_fraction") is None else
               f"; rounded corner zones slower: {_fmt(100 * se['zone_slow_fraction'])} %"),
            "" if frac is None else ("ok" if frac >= 0.95 else "warn"))
    add("Cycle time", _hms(m.get("cycle_time_s")))
    add("Extrusion / travel time", f"{_hms(m.get('extrusion_time_s'))} / {_hms(m.get('travel_time_s'))}")
    add("Extrusion / travel length", f"{_fmt(m.get('extrusion_length_mm'), 1)} mm / "
                                     f"{_fmt(m.get('travel_length_mm'), 1)} mm")
    un = r.get("unreachable", {})
    add("Unreachable points", _fmt(un.get("count", 0)) + "".join(
        f"; {k}: {v:,}" for k, v in sorted((un.get("by_reason") or {}).items())),
        "ok" if not un.get("count") else "bad")
    sd = r.get("speed_dips", {})
    add("Speed dips", f"{_fmt(sd.get('count', 0))}, {_fmt(sd.get('total_length_mm', 0.0), 1)} mm total",
        "" if not sd.get("count") else "warn")
    ts = r.get("timing_s") or {}
    if ts and r.get("deterministic"):
        add("Planner seconds", "not recorded (deterministic report; nps plan --timings records them)")
    elif ts:
        txt = ", ".join(f"{k} {v:.2f}" for k, v in ts.items() if k != "total")
        add("Planner seconds", f"{txt}; total {ts.get('total', 0.0):.2f} s")
    return rows


def _table(head: Sequence[str], rows: Iterable[Sequence[Any]], cls: str = "") -> str:
    e = html.escape
    out = [f'<table class="{e(cls)}"><thead><tr>' + "".join(f"<th>{e(h)}</th>" for h in head)
           + "</tr></thead><tbody>"]
    for row in rows:
        out.append("<tr>" + "".join(f"<td>{e(str(c))}</td>" for c in row) + "</tr>")
    out.append("</tbody></table>")
    return "".join(out)


def _asset(name: str) -> str:
    return resources.files("planner").joinpath("report_assets", name).read_text(encoding="utf-8")


def render_html(report: Mapping, arrays: ReportArrays | None = None, *,
                view3d_points: int = VIEW3D_POINTS, layer_points: int = LAYER_MAP_POINTS) -> str:
    """One self-contained page (inline CSS/JS/data, nothing fetched), deterministic bytes."""
    e = html.escape
    r = _jsonable(report)
    lim = r.get("limits") or {}
    data: dict = {"limits": {"max_tilt_deg": lim.get("max_tilt_deg"),
                             "joint_margin_deg": lim.get("joint_margin_deg"),
                             "wrist_margin_deg": lim.get("wrist_margin_deg")},
                  "reasons": list(REACH_REASONS)}
    if arrays is not None and len(arrays):
        data["view3d"] = _view3d_data(arrays, view3d_points)
        data["layers"] = _layer_data(arrays, layer_points, LAYER_MAP_PER_LAYER)
        data["trace"] = _trace_data(arrays, TRACE_BUCKETS)
        data["joint_limits_deg"] = np.asarray(arrays.joint_limits_deg, float).tolist()
        data["joint_margin_deg"] = (r.get("metrics") or {}).get("joint_margin_deg")
    # "</" inside a script element would end it; "<\/" is the same JSON string
    blob = json.dumps(_jsonable(data), sort_keys=True, separators=(",", ":")).replace("</", "<\\/")
    js = _asset("report.js")
    if "</script" in js.lower():
        raise RuntimeError("report.js must not contain a closing script tag")

    summary = "".join(
        f'<tr class="{e(state)}"><th>{e(label)}</th><td>{e(value)}</td></tr>'
        for label, value, state in _summary_rows(r))
    un = r.get("unreachable") or {}
    un_rows = [(p.get("index"), p.get("line", "–"), p.get("layer"),
                *(f"{v:.3f}" for v in (p.get("xyz_mm") or [0, 0, 0])), p.get("reason"))
               for p in (un.get("points") or [])[:HTML_TABLE_ROWS]]
    sd = r.get("speed_dips") or {}
    dip_rows = [(d.get("layer"), d.get("run"), d.get("where"), d.get("first_index"),
                 _fmt(d.get("length_mm"), 2), _fmt(d.get("min_speed_mm_s"), 2), _fmt(d.get("feed_mm_s"), 2),
                 d.get("limit")) for d in (sd.get("dips") or [])[:HTML_TABLE_ROWS]]
    warnings = r.get("warnings") or []
    feasible = bool(r.get("feasible"))
    name = Path(str((r.get("inputs") or {}).get("gcode") or "plan")).name

    parts = [
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">",
        "<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">",
        f"<title>nps plan report: {e(name)}</title>",
        f"<style>{_asset('report.css')}</style></head><body>",
        '<div id="nps-status" data-status="pending" data-plots="0" hidden></div>',
        '<div id="nps-error" class="error" hidden></div>',
        f'<header><h1>Plan report <span class="file">{e(name)}</span></h1>'
        f'<span class="badge {"ok" if feasible else "bad"}">{"FEASIBLE" if feasible else "INFEASIBLE"}</span>'
        f'<span class="meta">nps {e(str(r.get("nps_version", "")))}</span></header>',
        '<section><h2>Summary</h2><table class="summary">', summary, "</table>",
    ]
    if warnings:
        parts.append("<h3>Warnings</h3><ul class=\"warnings\">"
                     + "".join(f"<li>{e(str(w))}</li>" for w in warnings) + "</ul>")
    parts.append("</section>")
    if arrays is not None and len(arrays):
        parts += [
            '<section><h2>Toolpath (wobj frame), coloured by tilt</h2>',
            '<p class="note" id="v3d-note"></p>',
            '<div class="row"><canvas id="v3d" class="plot" width="900" height="620" '
            'title="drag to rotate, wheel to zoom, double-click to reset"></canvas>'
            '<canvas id="v3d-bar" class="plot bar" width="90" height="620"></canvas></div>',
            '<p class="note">Drag to rotate, wheel to zoom, double-click to reset. Grey: travel. '
            'Red: unreachable targets.</p></section>',
            '<section><h2>Per layer</h2><div class="controls">'
            '<button id="layer-prev" type="button">&#9664;</button>'
            '<label>Layer <select id="layer-select"></select></label>'
            '<button id="layer-next" type="button">&#9654;</button>'
            '<span id="layer-note" class="note"></span></div>',
            '<div class="row"><div><h3>Tilt (deg)</h3><canvas id="lay-tilt" class="plot" width="520" height="520">'
            '</canvas></div><canvas id="lay-tilt-bar" class="plot bar" width="90" height="520"></canvas>'
            '<div><h3>Deviation from -normal (deg)</h3><canvas id="lay-dev" class="plot" width="520" '
            'height="520"></canvas></div><canvas id="lay-dev-bar" class="plot bar" width="90" height="520">'
            '</canvas></div>',
            '<h3>Tilt and deviation per layer (click to select a layer)</h3>'
            '<canvas id="lay-summary" class="plot wide" width="1240" height="240"></canvas></section>',
            '<section><h2>TCP speed and extrusion rate</h2><p class="note" id="trace-note"></p>'
            '<canvas id="speed" class="plot wide" width="1240" height="260"></canvas>'
            '<canvas id="erate" class="plot wide" width="1240" height="200"></canvas></section>',
            '<section><h2>Joints, limits and margins</h2><div class="grid" id="joints">'
            + "".join(f'<canvas id="j{k}" class="plot" width="400" height="220"></canvas>' for k in range(1, 7))
            + "</div></section>",
        ]
    parts.append(_clearance_section((r.get("metrics") or {}).get("collision")))
    parts.append(f'<section><h2>Unreachable points</h2><p class="note">{_fmt(un.get("count", 0))} '
                 f'unreachable; {_fmt(len(un_rows))} listed here, {_fmt(un.get("listed", 0))} in the '
                 'JSON report.</p>')
    if un_rows:
        parts.append(_table(("row", "G-code line", "layer", "x mm", "y mm", "z mm", "reason"), un_rows, "list"))
    parts.append("</section>")
    parts.append(f'<section><h2>Speed dips</h2><p class="note">{_fmt(sd.get("count", 0))} stretches of '
                 f'extrusion slower than {100 * (1 - float(sd.get("tolerance", SPEED_TOL))):.0f} % of the feed, '
                 f'longest first; {_fmt(len(dip_rows))} listed.</p>')
    if dip_rows:
        parts.append(_table(("layer", "run", "where", "first row", "length mm", "min mm/s", "feed mm/s",
                             "limiting"), dip_rows, "list"))
    parts.append("</section>")
    parts += [f'<script type="application/json" id="nps-data">{blob}</script>',
              f"<script>{js}</script></body></html>\n"]
    return "".join(parts)


def _clearance_section(c: Mapping | None) -> str:
    """Per-layer minimum clearance as an inline SVG bar chart, the limit as a red line."""
    if not c or not c.get("enabled") or not c.get("per_layer_min_mm"):
        return ""
    vals = [v for v in c["per_layer_min_mm"]]
    cap = float(c.get("cap_mm") or 1.0)
    limit = float(c.get("clearance_mm") or 0.0)
    finite = [v for v in vals if v is not None]
    lo = min(0.0, min(finite)) if finite else 0.0
    w, h, pad = 1240, 220, 30
    bw = (w - 2 * pad) / max(1, len(vals))
    y = lambda v: pad + (h - 2 * pad) * (cap - v) / max(cap - lo, 1e-9)  # noqa: E731
    bars = []
    for i, v in enumerate(vals):
        if v is None:
            continue
        top, base = (y(v), y(lo)) if v >= lo else (y(lo), y(lo))
        colour = "#c0392b" if v < limit else "#2e86c1"
        bars.append(f'<rect x="{pad + i * bw:.1f}" y="{top:.1f}" width="{max(bw - 1, 1):.1f}" '
                    f'height="{max(base - top, 0.5):.1f}" fill="{colour}">'
                    f'<title>layer {i}: {v:.3f} mm</title></rect>')
    line = (f'<line x1="{pad}" x2="{w - pad}" y1="{y(limit):.1f}" y2="{y(limit):.1f}" '
            f'stroke="#c0392b" stroke-dasharray="6 4"/>')
    labels = (f'<text x="{pad}" y="{pad - 8}" font-size="12">{cap:g} mm (cap)</text>'
              f'<text x="{pad}" y="{h - 8}" font-size="12">{lo:g} mm; layer 0 left, '
              f'{len(vals) - 1} right</text>')
    return ('<section><h2>Clearance per layer</h2><p class="note">Smallest distance from the tool '
            'to the printed part or the bed in each layer (mm); red: under the clearance '
            f'({limit:g} mm, dashed).</p><svg width="{w}" height="{h}" class="plot wide" '
            f'xmlns="http://www.w3.org/2000/svg">{"".join(bars)}{line}{labels}</svg></section>')


def write_report_html(path: str | os.PathLike, report: Mapping, arrays: ReportArrays | None = None,
                      staged: StagedOutputs | None = None, **kw: Any) -> Path:
    return _write_text(path, render_html(report, arrays, **kw), staged)
