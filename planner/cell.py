"""The cell: robot, its base, the bed (wobj) frame, the tool, motion limits and I/O names.

Cell and tool files are TOML (models/cells/*.toml, models/tools/*.toml). Poses in them are
`position_mm = [x, y, z]` plus either `quaternion_wxyz = [w, x, y, z]` (ABB order, unit) or
`rpy_deg = [roll, pitch, yaw]` (fixed axes x, y, z: R = Rz(yaw) Ry(pitch) Rx(roll), as URDF).
Inside, everything is SI: 4x4 matrices in metres.
"""
from __future__ import annotations

import importlib.resources
import math
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import InputError
from .kinematics import Robot, ik, load_robot, nearest_in_limits, pose_matrix, inv_pose

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

DEFAULT_CELL = "irb4600_angled"
_CELLS_PACKAGE = "planner.models.cells"
_TOOLS_PACKAGE = "planner.models.tools"
_QUAT_TOL = 1e-3


@dataclass(frozen=True, eq=False)
class Tool:
    name: str
    tcp: np.ndarray          # (4, 4) TCP (nozzle tip, z out of the tip) in tool0, m
    mass_kg: float
    cog_m: np.ndarray        # (3,) centre of mass in tool0, m
    description: str = ""
    path: str | None = None
    collision: tuple = ()    # planner.collision.shapes.Primitive in the TCP frame ([[collision]])


@dataclass(frozen=True, eq=False)
class Cell:
    name: str
    robot: Robot             # accelerations are the cell's (acc_rad_s2 below)
    base: np.ndarray         # (4, 4) robot base in the cell (world) frame, m
    wobj: np.ndarray         # (4, 4) bed frame in the robot base frame, m
    tool: Tool
    vel_scale: float         # fraction of the datasheet axis speeds the planner may use
    acc_rad_s2: np.ndarray   # (6,) joint accelerations
    extruder_ao: str         # analog output proportional to the extrusion rate (RAPID)
    extruder_do: str         # digital output: extruder on
    description: str = ""
    path: str | None = None
    signals: dict = field(default_factory=dict)   # every name of the [signals] table
    rapid: dict = field(default_factory=dict)     # [rapid]: ao_scale, lags, load folder

    @property
    def vel_rad_s(self) -> np.ndarray:
        """(6,) joint speed limits the planner uses: datasheet speeds x vel_scale."""
        return self.robot.vel_rad_s * self.vel_scale


# ---- listing -----------------------------------------------------------------------------------

def _names(package: str, suffix: str) -> list[str]:
    root = importlib.resources.files(package)
    return sorted(p.name[: -len(suffix)] for p in root.iterdir() if p.name.endswith(suffix))


def list_cells() -> list[str]:
    return _names(_CELLS_PACKAGE, ".toml")


def list_tools() -> list[str]:
    return _names(_TOOLS_PACKAGE, ".toml")


def list_robots() -> list[str]:
    from .kinematics import list_robots as _lr
    return _lr()


# ---- TOML reading with line numbers ------------------------------------------------------------

class _Doc:
    """A parsed TOML file that can say on which line a key is, for error messages."""

    def __init__(self, path: str, text: str):
        self.path, self.text = path, text
        try:
            self.data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            m = re.search(r"\(at line (\d+), column \d+\)", str(e))
            msg = re.sub(r"\s*\(at line \d+, column \d+\)", "", str(e))
            raise InputError(f"bad TOML: {msg}", path, int(m.group(1)) if m else None) from None

    def line(self, table: str | None, key: str | None = None) -> int | None:
        current = None
        for i, raw in enumerate(self.text.splitlines(), start=1):
            s = raw.strip()
            head = re.match(r"\[\s*([^\]]+?)\s*\]", s)
            if head:
                current = head.group(1)
                if key is None and current == table:
                    return i
                continue
            if key is not None and current == table and re.match(rf"{re.escape(key)}\s*=", s):
                return i
        return None

    def error(self, message: str, table: str | None = None, key: str | None = None):
        return InputError(message, self.path, self.line(table, key))

    def table(self, name: str | None, required: bool = True) -> dict:
        if name is None:
            return self.data
        t = self.data.get(name)
        if t is None and not required:
            return {}
        if not isinstance(t, dict):
            raise self.error(f"missing table [{name}]")
        return t

    def check_keys(self, table: str | None, allowed: set[str]) -> None:
        for k in self.table(table, required=False):
            if k not in allowed:
                where = f"[{table}]" if table else "top level"
                raise self.error(f"unknown key '{k}' in {where} (expected one of: "
                                 f"{', '.join(sorted(allowed))})", table, k)

    def get(self, table: str | None, key: str, kind, default=None, required: bool = False):
        t = self.table(table, required=False)
        if key not in t:
            if required:
                where = f"[{table}]" if table else "the top level"
                raise self.error(f"missing key '{key}' in {where}", table)
            return default
        v = t[key]
        ok = isinstance(v, kind) and not isinstance(v, bool)
        if not ok:
            raise self.error(f"'{key}' must be {_kind_name(kind)}, not {v!r}", table, key)
        return v

    def vector(self, table: str | None, key: str, n: int, default=None, required=False):
        v = self.get(table, key, list, default=default, required=required)
        if v is None:
            return None
        if len(v) != n or not all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                  for x in v):
            raise self.error(f"'{key}' must be a list of {n} numbers", table, key)
        a = np.array(v, dtype=float)
        if not np.all(np.isfinite(a)):
            raise self.error(f"'{key}' must be finite", table, key)
        return a

    def pose(self, table: str) -> np.ndarray:
        self.check_keys(table, {"position_mm", "quaternion_wxyz", "rpy_deg"})
        p = self.vector(table, "position_mm", 3, required=True) / 1000.0
        quat = self.vector(table, "quaternion_wxyz", 4)
        rpy = self.vector(table, "rpy_deg", 3)
        if quat is not None and rpy is not None:
            raise self.error("give quaternion_wxyz or rpy_deg, not both", table, "rpy_deg")
        if quat is not None:
            norm = float(np.linalg.norm(quat))
            if abs(norm - 1.0) > _QUAT_TOL:
                raise self.error(f"quaternion_wxyz is not unit (norm {norm:.6g})", table,
                                 "quaternion_wxyz")
        else:
            quat = rpy_to_quat(np.radians(rpy if rpy is not None else np.zeros(3)))
        return pose_matrix(p, quat)


def _kind_name(kind) -> str:
    names = {str: "a string", list: "a list", dict: "a table", (int, float): "a number"}
    return names.get(kind, str(kind))


def rpy_to_quat(rpy_rad) -> np.ndarray:
    """Fixed-axis roll, pitch, yaw (R = Rz(yaw) Ry(pitch) Rx(roll)) -> quaternion w, x, y, z."""
    r, p, y = (0.5 * float(a) for a in rpy_rad)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), \
        math.sin(y)
    return np.array([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy])


def _read(package: str, kind: str, name_or_path: str, base_dir: Path | None = None) -> _Doc:
    """A packaged file by name, else a path (relative to base_dir when given)."""
    looks_like_path = name_or_path.endswith(".toml") or "/" in name_or_path or "\\" in name_or_path
    if not looks_like_path:
        res = importlib.resources.files(package) / f"{name_or_path}.toml"
        if res.is_file():
            return _Doc(str(res), res.read_text(encoding="utf-8"))
        known = _names(package, ".toml")
        raise InputError(f"unknown {kind} '{name_or_path}' (known: {', '.join(known)}; "
                         f"or give a .toml path)")
    path = Path(name_or_path)
    if base_dir is not None and not path.is_absolute():
        path = base_dir / path
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"cannot read {kind} file: {e.strerror if isinstance(e, OSError) else e}",
                         str(path)) from None
    return _Doc(str(path), text)


# ---- tools -------------------------------------------------------------------------------------

def load_tool(name_or_path: str, base_dir: Path | None = None) -> Tool:
    """A packaged tool by name (models/tools) or a tool TOML file."""
    doc = _read(_TOOLS_PACKAGE, "tool", name_or_path, base_dir)
    doc.check_keys(None, {"name", "description", "mass_kg", "cog_mm", "tcp", "collision"})
    name = doc.get(None, "name", str, default=Path(doc.path).stem)
    mass = float(doc.get(None, "mass_kg", (int, float), required=True))
    if mass < 0:
        raise doc.error("mass_kg must be >= 0", None, "mass_kg")
    cog = doc.vector(None, "cog_mm", 3, required=True) / 1000.0
    tcp = doc.pose("tcp")
    for a in (tcp, cog):
        a.setflags(write=False)
    from .collision.shapes import parse_collision
    shapes = parse_collision(doc.data.get("collision"), doc.path, doc.text)
    return Tool(name=name, tcp=tcp, mass_kg=mass, cog_m=cog,
                description=doc.get(None, "description", str, default=""), path=doc.path,
                collision=shapes)


# ---- cells -------------------------------------------------------------------------------------

def load_cell(name_or_path: str | None = None, *, robot: str | None = None,
              tool: str | None = None) -> Cell:
    """The cell by packaged name (models/cells) or TOML path; None = the default cell. `robot`
    and `tool` replace the file's robot / tool (names or, for the tool, a path)."""
    doc = _read(_CELLS_PACKAGE, "cell", name_or_path or DEFAULT_CELL)
    doc.check_keys(None, {"name", "description", "robot", "tool", "base", "wobj", "motion",
                          "signals", "rapid"})
    name = doc.get(None, "name", str, default=Path(doc.path).stem)
    robot_name = doc.get(None, "robot", str, required=True)
    base_dir = Path(doc.path).parent
    if robot is None:
        try:
            rob = load_robot(robot_name)
        except InputError as e:
            raise doc.error(e.message, None, "robot") from None
    else:
        rob = load_robot(robot)
    if tool is None:
        tool_ref = doc.get(None, "tool", str, required=True)
        try:
            tl = load_tool(tool_ref, base_dir)
        except InputError as e:
            if e.path is not None:
                raise
            raise doc.error(e.message, None, "tool") from None
    else:
        tl = load_tool(tool)

    base = doc.pose("base") if "base" in doc.data else np.eye(4)
    wobj = doc.pose("wobj")

    doc.check_keys("motion", {"vel_scale", "acc_deg_s2"})
    vel_scale = float(doc.get("motion", "vel_scale", (int, float), default=1.0))
    if not 0 < vel_scale <= 1:
        raise doc.error("vel_scale must be in (0, 1]", "motion", "vel_scale")
    acc = None if robot is not None else doc.vector("motion", "acc_deg_s2", 6)
    if acc is not None:
        if np.any(acc <= 0):
            raise doc.error("acc_deg_s2 must be positive", "motion", "acc_deg_s2")
        acc = np.radians(acc)
        rob = rob.with_acc(acc)
    else:
        acc = rob.acc_rad_s2

    signals = doc.table("signals", required=False)
    for k, v in signals.items():
        if not isinstance(v, str) or not re.fullmatch(r"[A-Za-z][A-Za-z0-9_]{0,31}", v):
            raise doc.error(f"signal '{k}' must be a RAPID identifier (letter first, at most 32 "
                            f"letters, digits or _), not {v!r}", "signals", k)
    for k in ("extruder_ao", "extruder_do"):
        if k not in signals:
            raise doc.error(f"missing signal '{k}' in [signals]", "signals")

    rapid = _rapid_settings(doc)
    for a in (base, wobj, acc):
        a.setflags(write=False)
    return Cell(name=name, robot=rob, base=base, wobj=wobj, tool=tl, vel_scale=vel_scale,
                acc_rad_s2=acc, extruder_ao=signals["extruder_ao"],
                extruder_do=signals["extruder_do"],
                description=doc.get(None, "description", str, default=""), path=doc.path,
                signals=dict(signals), rapid=rapid)


# what the RAPID export reads from [rapid], with its defaults
RAPID_SETTINGS = {"ao_scale": 1.0,      # analog value per filament mm/s
                  "scale_lag_s": 0.0,   # TriggSpeed ScaleLag: the extruder's delay behind the signal
                  "dip_lag_s": 0.0,     # TriggSpeed \DipLag: earlier output at decelerations
                  "load_dir": "HOME:"}  # controller folder the part modules are copied to


def _rapid_settings(doc: _Doc) -> dict:
    if "rapid" not in doc.data:
        return dict(RAPID_SETTINGS)
    doc.check_keys("rapid", set(RAPID_SETTINGS))
    out = {}
    for k, default in RAPID_SETTINGS.items():
        if isinstance(default, str):
            v = doc.get("rapid", k, str, default=default)
            if not v.strip() or any(not 32 <= ord(c) < 127 for c in v) or '"' in v:
                raise doc.error(f"{k} must be a printable controller path without quotes, "
                                f"not {v!r}", "rapid", k)
        else:
            v = float(doc.get("rapid", k, (int, float), default=default))
            low_ok = v > 0 if k == "ao_scale" else v >= 0
            if not (low_ok and np.isfinite(v)):
                raise doc.error(f"{k} must be {'positive' if k == 'ao_scale' else '>= 0'}, "
                                f"not {v}", "rapid", k)
        out[k] = v
    return out


# ---- tool orientations and reach ---------------------------------------------------------------

def tool_rotations(axis, spin_rad) -> np.ndarray:
    """Tool orientations with z along `axis` ((N, 3), unit) spun by `spin_rad` ((S,)) about it:
    (N, S, 3, 3). Spin 0 has tool x along the projection of the frame's x axis (y where the axis
    is along x)."""
    d = np.asarray(axis, dtype=float).reshape(-1, 3)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    ref = np.where((np.abs(d[:, 0]) > 0.9)[:, None], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0])
    x0 = ref - np.sum(ref * d, axis=1, keepdims=True) * d
    x0 /= np.linalg.norm(x0, axis=1, keepdims=True)
    y0 = np.cross(d, x0)
    c = np.cos(np.asarray(spin_rad, dtype=float))[None, :, None]
    s = np.sin(np.asarray(spin_rad, dtype=float))[None, :, None]
    x = c * x0[:, None] + s * y0[:, None]
    y = -s * x0[:, None] + c * y0[:, None]
    return np.stack([x, y, np.broadcast_to(d[:, None], x.shape)], axis=-1)


@dataclass(frozen=True)
class Reach:
    """Best IK solution per target over spins, branches and 360 deg equivalents."""
    score_rad: np.ndarray      # (N,) min(joint margin - joint_margin, |q5| - wrist_min); >= 0 ok
    limit_rad: np.ndarray      # (N,) joint-limit margin of that solution
    wrist_rad: np.ndarray      # (N,) |q5| of that solution
    q_rad: np.ndarray          # (N, 6), NaN where no solution at all
    branch: np.ndarray         # (N,) int, -1 where none
    spin_rad: np.ndarray       # (N,)


def reach(cell: Cell, xyz_m, axis, spin_rad, joint_margin_rad: float = 0.0,
          wrist_min_rad: float = 0.0) -> Reach:
    """How well the cell reaches TCP targets at xyz_m (N, 3) with tool z along axis (N, 3), both
    in the wobj frame, choosing the best spin of `spin_rad` (S,) per target. Vectorised."""
    rob = cell.robot
    p = np.asarray(xyz_m, dtype=float).reshape(-1, 3)
    rots = tool_rotations(axis, spin_rad)                        # (N, S, 3, 3)
    n, s = rots.shape[:2]
    tcp = np.zeros((n, s, 4, 4))
    tcp[..., :3, :3] = rots
    tcp[..., :3, 3] = p[:, None]
    tcp[..., 3, 3] = 1.0
    flange = cell.wobj @ tcp @ inv_pose(cell.tool.tcp)
    sol = ik(rob, flange.reshape(-1, 4, 4))                      # (N*S, 8, 6)
    # the equivalent nearest the middle of the range has the largest joint-limit margin
    mid = 0.5 * (rob.lower_rad + rob.upper_rad)
    q = nearest_in_limits(rob, sol, mid, 0.0)
    lim = np.minimum(q - rob.lower_rad, rob.upper_rad - q).min(axis=-1)
    wrist = np.abs(q[..., 4])
    score = np.minimum(lim - joint_margin_rad, wrist - wrist_min_rad)
    score = np.where(np.isnan(score), -np.inf, score).reshape(n, s * 8)
    best = np.argmax(score, axis=1)
    rows = np.arange(n)
    qb = q.reshape(n, s * 8, 6)[rows, best]
    none = ~np.isfinite(score[rows, best])
    return Reach(score_rad=score[rows, best], limit_rad=np.where(none, np.nan, lim.reshape(n, -1)[rows, best]),
                 wrist_rad=np.where(none, np.nan, wrist.reshape(n, -1)[rows, best]), q_rad=qb,
                 branch=np.where(none, -1, best % 8),
                 spin_rad=np.asarray(spin_rad, dtype=float)[best // 8])
