"""Tool collision shapes: `[[collision]]` primitives of a tool TOML, their signed distance and
their lowest point.

Every primitive lives in the TCP frame (z out of the tip, so "up the nozzle" is -z). A cylinder,
cone or capsule starts at `position` (the end nearest the tip) and extends along its own -z;
a box or sphere is centred on `position`. Inside, metres.
"""
from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

SHAPES = {"box": 3, "cylinder": 2, "cone": 3, "sphere": 1, "capsule": 2}
SIZE_MEANING = {"box": "full extents [x, y, z]", "cylinder": "[radius, length]",
                "cone": "[tip radius, base radius, length]", "sphere": "[radius]",
                "capsule": "[radius, length]"}
_KEYS = {"name", "shape", "size_mm", "position_mm", "quaternion_wxyz"}
_QUAT_TOL = 1e-3


@dataclass(frozen=True)
class Primitive:
    name: str
    shape: str               # box | cylinder | cone | sphere | capsule
    size_m: np.ndarray       # as size_mm, in metres
    position_m: np.ndarray   # (3,) in the TCP frame
    rotation: np.ndarray     # (3, 3) the shape's axes in the TCP frame

    def bounding_sphere(self) -> tuple[np.ndarray, float]:
        """Centre (TCP frame) and radius of a sphere holding the whole shape."""
        s = self.size_m
        if self.shape == "box":
            return self.position_m.copy(), float(np.linalg.norm(s) / 2)
        if self.shape == "sphere":
            return self.position_m.copy(), float(s[0])
        length = float(s[-1])
        radius = float(max(s[0], s[1])) if self.shape == "cone" else float(s[0])
        centre = self.position_m - self.rotation[:, 2] * length / 2
        extra = radius if self.shape == "capsule" else 0.0
        return centre, float(np.hypot(radius, length / 2) + extra)

    def pieces(self, max_length_m: float) -> list["Primitive"]:
        """The shape cut along its axis (cylinder, cone, capsule) or along each side (box) into
        pieces no longer than max_length_m: smaller bounding spheres for the broad phase. The
        union of the pieces is the shape."""
        s = self.size_m
        if self.shape == "sphere":
            return [self]
        if self.shape == "box":
            n = np.maximum(1, np.ceil(s / max_length_m - 1e-9).astype(int))
            if n.prod() == 1:
                return [self]
            size = s / n
            grid = np.stack(np.meshgrid(*[(np.arange(k) + 0.5) / k - 0.5 for k in n],
                                        indexing="ij"), -1).reshape(-1, 3) * s
            return [Primitive(self.name, "box", size, self.position_m + self.rotation @ g,
                              self.rotation) for g in grid]
        length = float(s[-1])
        n = int(np.ceil(length / max_length_m - 1e-9))
        if n <= 1:
            return [self]
        step = length / n
        out = []
        for i in range(n):
            size = s.copy()
            size[-1] = step
            if self.shape == "cone":
                size[0] = s[0] + (s[1] - s[0]) * i / n
                size[1] = s[0] + (s[1] - s[0]) * (i + 1) / n
            out.append(Primitive(self.name, self.shape, size,
                                 self.position_m - self.rotation[:, 2] * step * i,
                                 self.rotation))
        return out


def _header_lines(text: str) -> list[int]:
    return [i for i, raw in enumerate(text.splitlines(), start=1)
            if re.match(r"\s*\[\[\s*collision\s*\]\]", raw)]


def _key_line(text: str, header: int | None, key: str) -> int | None:
    if header is None:
        return None
    lines = text.splitlines()
    for i in range(header, len(lines)):
        s = lines[i].strip()
        if s.startswith("["):
            break
        if re.match(rf"{re.escape(key)}\s*=", s):
            return i + 1
    return header


def parse_collision(entries, path: str, text: str) -> tuple[Primitive, ...]:
    """The `[[collision]]` array of a tool file -> primitives; an error names file, line and key."""
    from ..errors import InputError
    from ..kinematics import quat_to_matrix

    if entries is None:
        return ()
    heads = _header_lines(text)
    if not isinstance(entries, list) or not all(isinstance(e, dict) for e in entries):
        raise InputError("'collision' must be an array of tables ([[collision]])", path,
                         heads[0] if heads else None)
    out = []
    for k, e in enumerate(entries):
        head = heads[k] if k < len(heads) else None

        def err(msg, key=None):
            return InputError(f"[[collision]] #{k + 1}: {msg}", path,
                              _key_line(text, head, key) if key else head)

        for key in e:
            if key not in _KEYS:
                raise err(f"unknown key '{key}' (expected one of: {', '.join(sorted(_KEYS))})",
                          key)
        for key in ("shape", "size_mm", "position_mm"):
            if key not in e:
                raise err(f"missing key '{key}'")
        name = e.get("name", f"shape {k + 1}")
        if not isinstance(name, str) or not name:
            raise err("'name' must be a non-empty string", "name")
        shape = e["shape"]
        if shape not in SHAPES:
            raise err(f"'shape' must be one of {', '.join(SHAPES)}, not {shape!r}", "shape")

        def numbers(key, n):
            v = e[key]
            if not isinstance(v, list) or len(v) != n or not all(
                    isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
                what = f" ({SIZE_MEANING[shape]})" if key == "size_mm" else ""
                raise err(f"'{key}' must be a list of {n} numbers{what}", key)
            a = np.array(v, dtype=float)
            if not np.all(np.isfinite(a)):
                raise err(f"'{key}' must be finite", key)
            return a

        size = numbers("size_mm", SHAPES[shape])
        if shape == "cone":
            if size[0] < 0 or size[1] < 0 or size[2] <= 0 or max(size[0], size[1]) <= 0:
                raise err("cone 'size_mm' needs radii >= 0 (not both 0) and a length > 0",
                          "size_mm")
        elif np.any(size <= 0):
            raise err(f"'size_mm' must be positive ({SIZE_MEANING[shape]})", "size_mm")
        pos = numbers("position_mm", 3)
        quat = numbers("quaternion_wxyz", 4) if "quaternion_wxyz" in e else np.array([1.0, 0, 0, 0])
        norm = float(np.linalg.norm(quat))
        if abs(norm - 1.0) > _QUAT_TOL:
            raise err(f"'quaternion_wxyz' is not unit (norm {norm:.6g})", "quaternion_wxyz")
        R = quat_to_matrix(quat / norm)
        R.setflags(write=False)
        out.append(Primitive(name=name, shape=shape, size_m=size * 1e-3, position_m=pos * 1e-3,
                             rotation=R))
    return tuple(out)


def without_tip(prims: tuple[Primitive, ...], exclude_m: float) -> tuple[Primitive, ...]:
    """The shapes less the slice within exclude_m of the tip along the tool axis (the nozzle
    touches the bead it lays): a cone, cylinder or capsule along the tool axis that starts closer
    is shortened (a cone keeps its taper); a shape wholly inside the slice is dropped; others stay."""
    out = []
    for p in prims:
        axial = p.shape in ("cone", "cylinder", "capsule") and abs(p.rotation[2, 2]) > 1 - 1e-9
        if not axial:
            out.append(p)
            continue
        up = p.rotation[2, 2] > 0           # the shape's -z is the tool's -z: it goes up
        near = -p.position_m[2] if up else -p.position_m[2] - p.size_m[-1]
        far = near + p.size_m[-1]
        cut = exclude_m - near
        if cut <= 0:
            out.append(p)
            continue
        if far <= exclude_m:
            continue
        size = p.size_m.copy()
        size[-1] -= cut
        pos = p.position_m.copy()
        if up:
            pos[2] -= cut
            if p.shape == "cone":
                size[0] = p.size_m[0] + (p.size_m[1] - p.size_m[0]) * cut / p.size_m[-1]
        elif p.shape == "cone":
            size[1] = p.size_m[1] + (p.size_m[0] - p.size_m[1]) * cut / p.size_m[-1]
        out.append(Primitive(p.name, p.shape, size, pos, p.rotation))
    return tuple(out)


# ---- signed distance in the shape's own frame --------------------------------------------------

def _box(p, s):
    q = np.abs(p) - s / 2
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
    return outside + np.minimum(q.max(axis=-1), 0.0)


def _cylinder(p, s):
    r, length = s
    d = np.stack([np.hypot(p[..., 0], p[..., 1]) - r, np.abs(p[..., 2] + length / 2) - length / 2],
                 axis=-1)
    return np.minimum(d.max(axis=-1), 0.0) + np.linalg.norm(np.maximum(d, 0.0), axis=-1)


def _capsule(p, s):
    r, length = s
    z = np.clip(p[..., 2], -length, 0.0)
    return np.sqrt(p[..., 0] ** 2 + p[..., 1] ** 2 + (p[..., 2] - z) ** 2) - r


def _cone(p, s):
    """Exact distance to a truncated cone: radial/axial half-plane picture (rho, a), a = height
    above the tip end; the surface is the segment (r_tip, 0)-(r_base, L) plus the two caps."""
    r0, r1, length = s
    rho = np.hypot(p[..., 0], p[..., 1])
    a = -p[..., 2]
    # nearest point on the slanted side segment
    e_r, e_a = r1 - r0, length
    t = np.clip(((rho - r0) * e_r + a * e_a) / (e_r * e_r + e_a * e_a), 0.0, 1.0)
    d_side = np.hypot(rho - (r0 + t * e_r), a - t * e_a)
    # nearest point on each cap disc
    d_tip = np.hypot(np.maximum(rho - r0, 0.0), a)
    d_base = np.hypot(np.maximum(rho - r1, 0.0), a - length)
    d = np.minimum(d_side, np.minimum(d_tip, d_base))
    inside = (a > 0) & (a < length) & (rho < r0 + e_r * np.clip(a / length, 0, 1))
    return np.where(inside, -d, d)


_SDF = {"box": _box, "cylinder": _cylinder, "capsule": _capsule, "cone": _cone,
        "sphere": lambda p, s: np.linalg.norm(p, axis=-1) - s[0]}


def signed_distance(prim: Primitive, p_local: np.ndarray) -> np.ndarray:
    """Signed distance (m, < 0 inside) from points given in the shape's own frame."""
    return _SDF[prim.shape](p_local, prim.size_m)


def lowest_offset(prim: Primitive, down_tcp: np.ndarray) -> np.ndarray:
    """min over the shape of x . u in the TCP frame, for unit directions u = down_tcp (K, 3):
    with u the world z axis expressed in the TCP frame, tip_z + this is the shape's lowest z."""
    u = down_tcp @ prim.rotation                      # u in the shape's own frame
    base = down_tcp @ prim.position_m
    s = prim.size_m
    radial = np.hypot(u[:, 0], u[:, 1])
    if prim.shape == "box":
        return base - np.abs(u) @ (s / 2)
    if prim.shape == "sphere":
        return base - s[0]
    length = s[-1]
    if prim.shape == "capsule":
        return base + np.minimum(0.0, -length * u[:, 2]) - s[0]
    r0, r1 = (s[0], s[0]) if prim.shape == "cylinder" else (s[0], s[1])
    return base + np.minimum(-r0 * radial, -length * u[:, 2] - r1 * radial)
