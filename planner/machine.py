"""Five-axis printers: the machine file (TOML) and the machine -> part frame transform.

A machine file lists the rotary axes from the machine frame outward: the first is mounted on the
machine, each next one rides on the one before. Table axes carry the part, head axes the nozzle.
Conventions (DESIGN.md "Contract additions"): at all-zero angles the part frame is the machine
frame and the nozzle points down (-z); X Y Z are the nozzle tip in machine coordinates, so the
part-frame tip is T_table^-1 * tip with T_table = T_1(a_1) T_2(a_2) ... over the table axes in
the listed order, and the direction from the tip back up the nozzle is R_table^-1 R_head (0,0,1)
(the tool axis, out of the tip, is its negative).

Some printers do not move the tip when a head axis turns: their X Y Z place the head's carriage,
i.e. where the tip would be at zero head angles, and the tip swings about the head axes' lines
(S4_Slicer's polar printer writes its G-code that way). `xyz = "carriage"` in the file says so;
the default `xyz = "tip"` is the contract's form.
"""
from __future__ import annotations

import importlib.resources
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .cell import _Doc
from .errors import InputError

ROTARY_LETTERS = "ABCUVW"
_MACHINES_PACKAGE = "planner.models.machines"
_XYZ_MODES = ("tip", "carriage")


@dataclass(frozen=True)
class Axis:
    letter: str                 # the G-code word
    on: str                     # "table" | "head"
    direction: np.ndarray       # (3,) unit, machine frame at all-zero angles
    point_mm: np.ndarray        # (3,) a point on the axis line, machine frame at all-zero angles
    sign: float                 # +1: a positive word turns right-handed about direction


@dataclass(frozen=True)
class Machine:
    name: str
    axes: tuple[Axis, ...]
    xyz: str = "tip"            # what X Y Z place: the nozzle tip, or the head's carriage
    path: str | None = None

    @property
    def letters(self) -> str:
        return "".join(a.letter for a in self.axes)

    def to_part(self, xyz_mm: np.ndarray, angles_deg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Machine words -> (part-frame tip (N, 3) mm, unit direction from the tip back up the
        nozzle (N, 3)); angles_deg is (N, len(axes)) in the machine file's axis order."""
        xyz_mm = np.asarray(xyz_mm, float)
        r_table, t_table = _chain(self.axes, angles_deg, "table")
        r_head, t_head = _chain(self.axes, angles_deg, "head")
        tip = xyz_mm + t_head if self.xyz == "carriage" else xyz_mm
        # inverse of a rigid transform: R^T (p - t)
        part = np.einsum("nji,nj->ni", r_table, tip - t_table)
        up = np.einsum("nji,nj->ni", r_table, r_head[:, :, 2])
        return part, up

    def from_part(self, part_mm: np.ndarray, angles_deg: np.ndarray) -> np.ndarray:
        """The X Y Z words that put the tip on part-frame points at the given angles."""
        r_table, t_table = _chain(self.axes, angles_deg, "table")
        r_head, t_head = _chain(self.axes, angles_deg, "head")
        tip = np.einsum("nij,nj->ni", r_table, np.asarray(part_mm, float)) + t_table
        return tip - t_head if self.xyz == "carriage" else tip


def _rotations(axis: Axis, angle_deg: np.ndarray) -> np.ndarray:
    """(N, 3, 3) right-handed rotations about axis.direction by sign * angle (Rodrigues)."""
    th = np.radians(axis.sign * np.asarray(angle_deg, float))
    d = axis.direction
    k = np.array([[0.0, -d[2], d[1]], [d[2], 0.0, -d[0]], [-d[1], d[0], 0.0]])
    c, s = np.cos(th)[:, None, None], np.sin(th)[:, None, None]
    return c * np.eye(3) + s * k + (1.0 - c) * np.outer(d, d)


def _chain(axes: tuple[Axis, ...], angles_deg: np.ndarray,
           on: str) -> tuple[np.ndarray, np.ndarray]:
    """T_1(a_1) T_2(a_2) ... over the axes mounted `on` table or head: rotations (N, 3, 3) and
    translations (N, 3); each T_k turns about its line through point_mm."""
    a = np.atleast_2d(np.asarray(angles_deg, float))
    n = a.shape[0]
    rot = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    trans = np.zeros((n, 3))
    for k, axis in enumerate(axes):
        if axis.on != on:
            continue
        r = _rotations(axis, a[:, k])
        t = axis.point_mm - r @ axis.point_mm          # (N, 3): p - R p
        # (R, t) <- (R, t) * (r, t_k) = (R r, R t_k + t)
        trans = np.einsum("nij,nj->ni", rot, t) + trans
        rot = rot @ r
    return rot, trans


# ---- the machine file --------------------------------------------------------------------------

def list_machines() -> list[str]:
    root = importlib.resources.files(_MACHINES_PACKAGE)
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".toml"))


class _MachineDoc(_Doc):
    """The parsed TOML (bad TOML: an InputError with its line, as for cells) that can say on
    which line a key of the n-th [[axis]] table is, for error messages."""

    def line(self, axis: int | None, key: str | None) -> int | None:
        """Line of `key` in the axis-th [[axis]] table (None: top level), or of that header."""
        k = -1
        for i, raw in enumerate(self.text.splitlines(), start=1):
            s = raw.strip()
            if re.match(r"\[\[\s*axis\s*\]\]", s):
                k += 1
                if axis == k and key is None:
                    return i
                continue
            if s.startswith("["):
                k = 10**9                       # some other table: nothing of ours below
                continue
            inside = (axis is None and k == -1) or (axis is not None and k == axis)
            if inside and key is not None and re.match(rf"{re.escape(key)}\s*=", s):
                return i
        return None

    def error(self, message: str, axis: int | None = None, key: str | None = None) -> InputError:
        return InputError(message, self.path, self.line(axis, key))


def _vector(doc: _MachineDoc, table: dict, i: int, key: str, what: str) -> np.ndarray:
    v = table[key]
    if not (isinstance(v, list) and len(v) == 3 and
            all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)):
        raise doc.error(f"{what}: '{key}' must be a list of 3 numbers, not {v!r}", i, key)
    a = np.array(v, float)
    if not np.isfinite(a).all():
        raise doc.error(f"{what}: '{key}' must be finite", i, key)
    return a


def _parse(doc: _MachineDoc) -> Machine:
    top = doc.data
    for key in top:
        if key not in ("name", "description", "xyz", "axis"):
            raise doc.error(f"unknown key '{key}' at the top level (expected name, description, "
                            f"xyz, [[axis]])", None, key)
    name = top.get("name", Path(doc.path).stem)
    if not isinstance(name, str):
        raise doc.error(f"'name' must be a string, not {name!r}", None, "name")
    xyz = top.get("xyz", "tip")
    if xyz not in _XYZ_MODES:
        raise doc.error(f"'xyz' must be one of {', '.join(_XYZ_MODES)}, not {xyz!r}", None, "xyz")
    raw = top.get("axis")
    if not isinstance(raw, list) or not raw or not all(isinstance(t, dict) for t in raw):
        raise doc.error("no rotary axis: add at least one [[axis]] table", None, "axis")
    axes: list[Axis] = []
    for i, t in enumerate(raw):
        what = f"axis {i + 1}"
        for key in t:
            if key not in ("letter", "on", "direction", "point_mm", "sign"):
                raise doc.error(f"{what}: unknown key '{key}' (expected letter, on, direction, "
                                f"point_mm, sign)", i, key)
        for key in ("letter", "on", "direction"):
            if key not in t:
                raise doc.error(f"{what}: missing key '{key}'", i, None)
        letter = t["letter"]
        if not (isinstance(letter, str) and len(letter) == 1 and letter.upper() in ROTARY_LETTERS):
            raise doc.error(f"{what}: 'letter' must be one of {', '.join(ROTARY_LETTERS)}, not "
                            f"{letter!r}", i, "letter")
        letter = letter.upper()
        what = f"axis {i + 1} ({letter})"
        if letter in (a.letter for a in axes):
            raise doc.error(f"{what}: letter {letter} is listed twice", i, "letter")
        on = t["on"]
        if on not in ("table", "head"):
            raise doc.error(f"{what}: 'on' must be \"table\" or \"head\", not {on!r}", i, "on")
        direction = _vector(doc, t, i, "direction", what)
        norm = float(np.linalg.norm(direction))
        if norm < 1e-9:
            raise doc.error(f"{what}: 'direction' must not be zero", i, "direction")
        if "point_mm" in t:
            point = _vector(doc, t, i, "point_mm", what)
        elif on == "head" and xyz == "tip":
            point = np.zeros(3)                 # a head axis's line does not move the tip then
        else:
            raise doc.error(f"{what}: missing key 'point_mm'", i, None)
        sign = t.get("sign", 1)
        if sign not in (1, -1) or isinstance(sign, bool):
            raise doc.error(f"{what}: 'sign' must be 1 or -1, not {sign!r}", i, "sign")
        for a in (direction, point):
            a.setflags(write=False)
        axes.append(Axis(letter=letter, on=on, direction=direction / norm, point_mm=point,
                         sign=float(sign)))
    return Machine(name=name, axes=tuple(axes), xyz=xyz, path=doc.path)


def load_machine(name_or_path: str) -> Machine:
    """A packaged machine by name (models/machines) or a machine TOML file."""
    looks_like_path = name_or_path.endswith(".toml") or "/" in name_or_path or "\\" in name_or_path
    if not looks_like_path:
        res = importlib.resources.files(_MACHINES_PACKAGE) / f"{name_or_path}.toml"
        if not res.is_file():
            raise InputError(f"unknown machine '{name_or_path}' (known: "
                             f"{', '.join(list_machines())}; or give a .toml path)")
        return _parse(_MachineDoc(str(res), res.read_text(encoding="utf-8")))
    path = Path(name_or_path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"cannot read machine file: {e.strerror if isinstance(e, OSError) else e}",
                         str(path)) from None
    return _parse(_MachineDoc(str(path), text))
