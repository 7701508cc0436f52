"""Synthetic non-planar parts on analytic surfaces: the normals' test oracle and the bundled example.

A part is a stack of planar layers (perimeters along the outline + raster infill), planar "fill"
layers that carry infill only where the top surface rises above them, and a few non-planar top
layers whose Z follows the surface (each one the surface shifted down by a whole number of layers),
written as Slic3r-verbose G-code like the non-planar fork's output. The exact unit normal of every
point comes with it: (0, 0, 1) on planar layers, the analytic surface normal on non-planar ones.

Coordinates are local to the part centre (x, y in [-size/2, size/2]) and shifted to the print
centre only when written.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .atomic import atomic_write
from .toolpath import ROLE_INDEX, Toolpath, runs_from_extrude

# ---- surfaces: height f(x, y) >= 0 over the part and its gradient, scaled to the part size ---------


@dataclass(frozen=True)
class Surface:
    name: str
    height: Callable[[np.ndarray, np.ndarray, float], np.ndarray]              # f(x, y, size)
    gradient: Callable[[np.ndarray, np.ndarray, float], tuple[np.ndarray, np.ndarray]]
    about: str


def _sphere_h(x, y, s):
    r_sphere = 2.0 * s                       # R 80 mm on a 40 mm part, like the sample dome
    rim = np.sqrt(r_sphere**2 - 0.5 * s * s)  # height at the square's corners
    return np.sqrt(r_sphere**2 - x * x - y * y) - rim


def _sphere_g(x, y, s):
    w = np.sqrt((2.0 * s) ** 2 - x * x - y * y)
    return -x / w, -y / w


def _saddle_k(s):
    return 2.0 / (0.5 * s) ** 2              # +-2 mm at the corners of a 40 mm part


def _saddle_h(x, y, s):
    return _saddle_k(s) * (x * x - y * y) + _saddle_k(s) * (0.5 * s) ** 2


def _saddle_g(x, y, s):
    k = _saddle_k(s)
    return 2 * k * x, -2 * k * y


def _sine_h(x, y, s):
    a, w = s / 20.0, 2 * np.pi / s           # 2 mm amplitude, one wavelength across the part
    return a * (1.0 + np.sin(w * x) * np.cos(w * y))


def _sine_g(x, y, s):
    a, w = s / 20.0, 2 * np.pi / s
    return a * w * np.cos(w * x) * np.cos(w * y), -a * w * np.sin(w * x) * np.sin(w * y)


_RAMP_SLOPE = np.tan(np.radians(15.0))


def _ramp_h(x, y, s):
    return _RAMP_SLOPE * (x + 0.5 * s)


def _ramp_g(x, y, s):
    return np.full_like(x, _RAMP_SLOPE), np.zeros_like(y)


SURFACES: dict[str, Surface] = {
    "sphere": Surface("sphere", _sphere_h, _sphere_g, "spherical cap, radius 2 x size"),
    "saddle": Surface("saddle", _saddle_h, _saddle_g, "hyperbolic paraboloid, +-size/20 at the corners"),
    "sine": Surface("sine", _sine_h, _sine_g, "size/20 x sin(2 pi x/size) cos(2 pi y/size)"),
    "ramp": Surface("ramp", _ramp_h, _ramp_g, "plane tilted 15 deg about y"),
}


# ---- outlines: loops (CCW outer, CW holes) and the distance of a point to the outline ---------------


@dataclass(frozen=True)
class Outline:
    name: str
    loops: Callable[[float, float, float], list[np.ndarray]]   # (size, inset, chord) -> closed loops
    distance: Callable[[np.ndarray, np.ndarray, float], np.ndarray]  # signed, > 0 inside
    about: str


def _offset_polygon(poly: np.ndarray, d: float) -> np.ndarray:
    """Mitred inward offset of a CCW polygon (fine for the right-angled outlines here)."""
    t = np.roll(poly, -1, axis=0) - poly
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    n_next = np.column_stack((-t[:, 1], t[:, 0]))      # inward (left) normal of edge i -> i+1
    n_prev = np.roll(n_next, 1, axis=0)
    m = n_prev + n_next
    return poly + d * m / (1.0 + np.sum(n_prev * n_next, axis=1))[:, None]


def _square_loops(s, inset, chord):
    h = 0.5 * s - inset
    return [np.array([[-h, -h], [h, -h], [h, h], [-h, h]])] if h > 0 else []


def _square_dist(x, y, s):
    return 0.5 * s - np.maximum(np.abs(x), np.abs(y))


def _ring_radii(s):
    return 0.5 * s, 0.2 * s


def _circle(r, chord, ccw=True):
    n = max(12, int(np.ceil(2 * np.pi * r / chord)))
    a = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    if not ccw:
        a = -a
    return np.column_stack((r * np.cos(a), r * np.sin(a)))


def _ring_loops(s, inset, chord):
    ro, ri = _ring_radii(s)
    if ro - inset <= ri + inset:
        return []
    return [_circle(ro - inset, chord), _circle(ri + inset, chord, ccw=False)]


def _ring_dist(x, y, s):
    ro, ri = _ring_radii(s)
    r = np.hypot(x, y)
    return np.minimum(ro - r, r - ri)


def _u_slot(s):
    return s / 6.0, -s / 6.0          # slot half width, slot bottom (open at +y)


def _u_polygon(s):
    a = 0.5 * s
    w, b = _u_slot(s)
    return np.array([[-a, -a], [a, -a], [a, a], [w, a], [w, b], [-w, b], [-w, a], [-a, a]])


def _u_loops(s, inset, chord):
    w, b = _u_slot(s)
    if 0.5 * s - w <= 2 * inset:
        return []
    return [_offset_polygon(_u_polygon(s), inset)]


def _u_dist(x, y, s):
    w, b = _u_slot(s)
    # distance to the slot (a box open above the part), negative inside it
    dx, dy = np.abs(x) - w, b - y
    out = np.hypot(np.maximum(dx, 0), np.maximum(dy, 0))
    inside_slot = np.maximum(dx, dy)
    slot = np.where((dx < 0) & (dy < 0), inside_slot, out)
    return np.minimum(_square_dist(x, y, s), slot)


OUTLINES: dict[str, Outline] = {
    "square": Outline("square", _square_loops, _square_dist, "square of side size"),
    "ring": Outline("ring", _ring_loops, _ring_dist, "annulus, outer radius size/2, hole radius size/5"),
    "u": Outline("u", _u_loops, _u_dist, "square with a slot size/3 wide cut half way in (concave)"),
}


# ---- the part ----------------------------------------------------------------------------------------

TRAVEL, PERIMETER, INFILL = ROLE_INDEX["travel"], ROLE_INDEX["perimeter"], ROLE_INDEX["infill"]


@dataclass(frozen=True)
class SynthPart:
    """A generated part: the G-code and, per move end point (Toolpath row order), the exact normal."""
    gcode: str
    xyz_mm: np.ndarray          # (N, 3) move end points as written (rounded, noise included)
    extrude: np.ndarray         # (N,) bool
    layer: np.ndarray           # (N,) int32
    role: np.ndarray            # (N,) int16
    feed_mm_s: np.ndarray       # (N,)
    e_mm: np.ndarray            # (N,) relative filament per move
    normal: np.ndarray          # (N, 3) exact unit surface normal at the point
    outline_mm: np.ndarray      # (N,) XY distance to the part outline (> 0 inside)
    nonplanar_layer: np.ndarray  # (n_layers,) bool
    surface: str = ""
    outline: str = ""
    size_mm: float = 0.0
    centre_mm: tuple[float, float] = (100.0, 100.0)
    info: dict = field(default_factory=dict)

    def to_toolpath(self) -> Toolpath:
        """The Toolpath a G-code reader should produce (E-only moves carry no row)."""
        return Toolpath(xyz_mm=self.xyz_mm, e_mm=self.e_mm, feed_mm_s=self.feed_mm_s,
                        layer=self.layer, role=self.role, extrude=self.extrude,
                        run=runs_from_extrude(self.extrude), line=np.arange(1, len(self.xyz_mm) + 1),
                        source="synth", dialect="slic3r")

    def points(self) -> np.ndarray:
        """Rows that get a normal: extrusion points including run starts (Toolpath.extrusion_points)."""
        return self.to_toolpath().extrusion_points()

    def point_layer(self, rows: np.ndarray) -> np.ndarray:
        """Layer of extrusion points; a run start belongs to the layer of the run it starts."""
        nxt = np.minimum(rows + 1, len(self.layer) - 1)
        return np.where(self.extrude[rows], self.layer[rows], self.layer[nxt])


def _runs_of_mask(mask: np.ndarray) -> list[tuple[int, int]]:
    """(start, stop) index pairs of the True runs of a 1-D mask."""
    d = np.diff(np.concatenate(([0], mask.astype(np.int8), [0])))
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)))


def _subdivide(poly: np.ndarray, step: float) -> np.ndarray:
    """Points along an open polyline, no segment longer than `step` (vertices kept)."""
    seg = np.diff(poly, axis=0)
    n = np.maximum(1, np.ceil(np.linalg.norm(seg, axis=1) / step - 1e-9).astype(int))
    t = np.concatenate([np.arange(k) / k for k in n])
    base = np.repeat(np.arange(len(seg)), n)
    return np.vstack((poly[base] + t[:, None] * seg[base], poly[-1:]))


def _raster(dist: Callable, inset: float, s: float, spacing: float, along_x: bool,
            region: Callable | None, sample: float = 0.02) -> list[np.ndarray]:
    """Boustrophedon raster segments (2, 2) inside {dist >= inset} (and `region`)."""
    h = 0.5 * s
    u = np.arange(-h, h + 1e-9, sample)
    lines = np.arange(-h + inset + 0.5 * spacing, h - inset, spacing)
    segs = []
    for k, c in enumerate(lines):
        x, y = (u, np.full_like(u, c)) if along_x else (np.full_like(u, c), u)
        g = dist(x, y, s) - inset
        if region is not None:
            g = np.minimum(g, region(x, y))
        inside = g >= 0
        line_segs = []
        for a, b in _runs_of_mask(inside):
            # put the ends on the zero crossing of g, linear between samples
            ua = u[a] if a == 0 else u[a - 1] + (u[a] - u[a - 1]) * (-g[a - 1]) / (g[a] - g[a - 1])
            ub = u[b - 1] if b == len(u) else u[b - 1] + (u[b] - u[b - 1]) * g[b - 1] / (g[b - 1] - g[b])
            if ub - ua < spacing:          # too short to print
                continue
            p = np.array([[ua, c], [ub, c]]) if along_x else np.array([[c, ua], [c, ub]])
            line_segs.append(p)
        if k % 2:
            line_segs = [p[::-1] for p in line_segs[::-1]]
        segs.extend(line_segs)
    return segs


def _chain(segs: list[np.ndarray], link_mm: float) -> list[np.ndarray]:
    """Join consecutive raster segments whose ends are close into one extrusion path."""
    paths: list[list[np.ndarray]] = []
    for p in segs:
        if paths and np.linalg.norm(paths[-1][-1][-1] - p[0]) <= link_mm:
            paths[-1].append(p)
        else:
            paths.append([p])
    return [np.vstack(ps) for ps in paths]


@dataclass
class _Writer:
    """Accumulates rows and G-code lines in Slic3r's verbose form (absolute E)."""
    cx: float
    cy: float
    e_per_mm: float
    feed_print: float = 1800.0
    feed_travel: float = 7800.0
    retract_mm: float = 2.0
    lines: list = field(default_factory=list)
    rows: list = field(default_factory=list)   # per block: (xyz, extrude, role, feed, e, layer)
    e: float = 0.0
    pos: np.ndarray = field(default_factory=lambda: np.zeros(3))
    layer: int = -1

    def _row(self, xyz, extrude, role, feed, e):
        xyz = np.atleast_2d(xyz)
        n = len(xyz)
        self.rows.append((xyz, np.full(n, extrude), np.full(n, role, np.int16), np.full(n, feed / 60.0),
                          np.broadcast_to(e, (n,)).astype(float), np.full(n, self.layer, np.int32)))
        self.pos = xyz[-1].copy()

    def _fmt(self, v):
        return f"{v:.3f}"

    def header(self, info: str):
        self.lines += [f"; generated by nps synth ({info})", "",
                       "; external perimeters extrusion width = 0.45mm",
                       "; perimeters extrusion width = 0.45mm", "; infill extrusion width = 0.45mm", "",
                       "M107 ; disable fan", "M104 S200 ; set temperature", "G28 ; home all axes",
                       "G1 Z5 F5000 ; lift nozzle", "M109 S200 ; set temperature and wait for it to be reached",
                       "G21 ; set units to millimeters", "G90 ; use absolute coordinates",
                       "M82 ; use absolute distances for extrusion", "G92 E0 ; reset extrusion distance"]
        self._row(np.array([0.0, 0.0, 5.0]), False, TRAVEL, 5000.0, 0.0)  # G28 then Z5

    def new_layer(self, k: int, z: float):
        self.layer = k
        self.lines.append(f"G1 Z{z:.3f} F{self.feed_travel:.3f} ; move to next layer ({k})")
        self._row(np.array([self.pos[0], self.pos[1], z]), False, TRAVEL, self.feed_travel, 0.0)
        self.layer_z = z

    def path(self, xyz: np.ndarray, role: int, nonplanar: bool):
        """Travel to xyz[0] (retracting if far), then extrude along xyz[1:] (part-local xyz)."""
        # rows hold exactly what the G-code says: bed coordinates rounded to 0.001 mm
        xyz = np.round(xyz + np.array([self.cx, self.cy, 0.0]), 3) + 0.0
        word = "perimeter" if role == PERIMETER else "infill"
        far = np.linalg.norm(xyz[0, :2] - self.pos[:2]) > 2.0
        ft = self.feed_travel
        if far:
            self.lines += [f"G1 E{self.e - self.retract_mm:.5f} F2400.00000 ; retract extruder 0",
                           "G92 E0 ; reset extrusion distance"]
            self.e = 0.0
        x, y, z = xyz[0]
        if nonplanar and abs(z - self.pos[2]) > 1e-9:
            top = self.layer_z
            self.lines += [f"G1 Z{top:.3f} F{ft:.3f} ; Move up before moving",
                           f"G1 X{x:.3f} Y{y:.3f} F{ft:.3f} ; move to first {word} point",
                           f"G1 Z{z:.3f} F{ft:.3f} ; Move down after moving"]
            self._row(np.array([[self.pos[0], self.pos[1], top], [xyz[0, 0], xyz[0, 1], top], xyz[0]]),
                      False, TRAVEL, ft, 0.0)
        else:
            self.lines.append(f"G1 X{x:.3f} Y{y:.3f} Z{z:.3f} F{ft:.3f} ; move to first {word} point")
            self._row(xyz[0], False, TRAVEL, ft, 0.0)
        if far:
            self.lines.append(f"G1 E{self.retract_mm:.5f} F2400.00000 ; unretract extruder 0")
            self.e = self.retract_mm
        self.lines.append(f"G1 F{self.feed_print:.0f}")
        de = self.e_per_mm * np.linalg.norm(np.diff(xyz, axis=0), axis=1)
        e_abs = self.e + np.cumsum(de)
        self.e = float(e_abs[-1])
        p = xyz[1:].tolist()
        self.lines.extend([f"G1 X{a:.3f} Y{b:.3f} Z{c:.3f} E{ee:.5f} ; {word}"
                           for (a, b, c), ee in zip(p, e_abs.tolist())])
        self._row(xyz[1:], True, role, self.feed_print, de)

    def footer(self):
        self.lines += [f"G1 E{self.e - self.retract_mm:.5f} F2400.00000 ; retract extruder 0",
                       "G92 E0 ; reset extrusion distance", "M107 ; disable fan",
                       "M104 S0 ; turn off temperature", "G28 X0 ; home X axis", "M84 ; disable motors", ""]


def make_part(surface: str = "sphere", outline: str = "square", *, size_mm: float = 40.0,
              raster_mm: float = 0.45, layer_mm: float = 0.3, noise_mm: float = 0.0, seed: int = 0,
              n_base: int = 4, n_nonplanar: int = 3, n_perimeters: int = 2, step_mm: float = 0.5,
              centre_mm: tuple[float, float] = (100.0, 100.0)) -> SynthPart:
    """Generate a part: `n_base` planar layers, planar fill layers under the raised surface, then
    `n_nonplanar` layers following the surface. Non-planar moves are split every `step_mm`;
    `noise_mm` adds Gaussian z noise (deterministic `seed`) to the non-planar layers only."""
    if surface not in SURFACES:
        raise ValueError(f"unknown surface {surface!r} (one of {', '.join(sorted(SURFACES))})")
    if outline not in OUTLINES:
        raise ValueError(f"unknown outline {outline!r} (one of {', '.join(sorted(OUTLINES))})")
    sf, ol, s, w = SURFACES[surface], OUTLINES[outline], float(size_mm), float(raster_mm)
    rng = np.random.default_rng(seed)
    e_per_mm = w * layer_mm / (np.pi * 0.875**2)      # 1.75 mm filament
    wr = _Writer(centre_mm[0], centre_mm[1], e_per_mm)
    wr.header(f"surface={surface} outline={outline} size={s:g}mm noise={noise_mm:g}mm seed={seed}")
    infill_inset = (n_perimeters + 0.5) * w
    base_z = n_base * layer_mm

    def perimeters(region=None):
        loops = []
        for j in range(n_perimeters):
            for lp in ol.loops(s, (j + 0.5) * w, step_mm):
                closed = _subdivide(np.vstack((lp, lp[:1])), step_mm if region is not None else 1e9)
                if region is None:
                    loops.append(closed)
                    continue
                for a, b in _runs_of_mask(region(closed[:, 0], closed[:, 1]) >= 0):
                    if b - a >= 2:
                        loops.append(closed[a:b])
        return loops

    def planar(k, z, region=None):
        wr.new_layer(k, z)
        for lp in perimeters(region):
            wr.path(np.column_stack((lp, np.full(len(lp), z))), PERIMETER, False)
        for p in _chain(_raster(ol.distance, infill_inset, s, w, k % 2 == 0, region), 2.5 * w):
            wr.path(np.column_stack((p, np.full(len(p), z))), INFILL, False)

    k = 0
    for i in range(n_base):
        planar(k, (i + 1) * layer_mm)
        k += 1
    # fill layers: planar, only where the lowest non-planar layer is at least a layer above them
    f_max = float(sf.height(*np.meshgrid(np.linspace(-s / 2, s / 2, 201), np.linspace(-s / 2, s / 2, 201)), s).max())
    m = 1
    while m * layer_mm <= f_max - layer_mm:
        lvl = m * layer_mm
        planar(k, base_z + lvl, region=lambda x, y, lvl=lvl: sf.height(x, y, s) - lvl)
        k += 1
        m += 1
    n_planar_layers = k
    for j in range(n_nonplanar):
        shift = base_z + (j + 1) * layer_mm

        def lift(xy, shift=shift):
            xy = _subdivide(xy, step_mm)
            z = sf.height(xy[:, 0], xy[:, 1], s) + shift
            if noise_mm > 0:
                z = z + rng.normal(0.0, noise_mm, len(z))
            return np.column_stack((xy, z))

        paths = [(lift(lp), PERIMETER) for lp in perimeters()]
        paths += [(lift(p), INFILL) for p in _chain(_raster(ol.distance, infill_inset, s, w, k % 2 == 0, None), 2.5 * w)]
        top = max(float(np.round(p[:, 2], 3).max()) for p, _ in paths)
        wr.new_layer(k, top)                     # the fork's layer Z is the highest Z of the layer
        for p, role in paths:
            wr.path(p, role, True)
        k += 1
    wr.footer()

    xyz, ext, role, feed, e, lay = (np.concatenate(c) for c in zip(*wr.rows))
    local = xyz - np.array([centre_mm[0], centre_mm[1], 0.0])
    nonplanar_layer = np.arange(k) >= n_planar_layers
    normal = np.zeros_like(xyz)
    normal[:, 2] = 1.0
    on_np = (lay >= 0) & nonplanar_layer[np.maximum(lay, 0)]
    gx, gy = sf.gradient(local[on_np, 0], local[on_np, 1], s)
    nv = np.column_stack((-gx, -gy, np.ones_like(gx)))
    normal[on_np] = nv / np.linalg.norm(nv, axis=1, keepdims=True)
    outline_mm = ol.distance(local[:, 0], local[:, 1], s)
    text = "\n".join(wr.lines)
    info = {"layers": k, "nonplanar_layers": int(nonplanar_layer.sum()),
            "extrusion_points": None, "z_max_mm": float(xyz[:, 2].max())}
    part = SynthPart(gcode=text, xyz_mm=xyz, extrude=ext, layer=lay, role=role, feed_mm_s=feed,
                     e_mm=e, normal=normal, outline_mm=outline_mm, nonplanar_layer=nonplanar_layer,
                     surface=surface, outline=outline, size_mm=s, centre_mm=tuple(centre_mm), info=info)
    info["extrusion_points"] = int(len(part.points()))
    return part


def write_part(part: SynthPart, path, normals_csv=None) -> None:
    """Write a generated part's G-code and, if asked, its exact normals (x,y,z,i,j,k)."""
    from .export import write_points_csv
    with atomic_write(path) as f:
        f.write(part.gcode)
    if normals_csv:
        rows = part.points()
        write_points_csv(normals_csv, part.xyz_mm[rows], part.normal[rows])


def write_example(path, *, surface: str = "sphere", outline: str = "square", size_mm: float = 40.0,
                  normals_csv=None, **kw) -> str:
    """Write a synthetic part's G-code (and optionally its exact normals as x,y,z,i,j,k); one-line summary."""
    part = make_part(surface, outline, size_mm=size_mm, **kw)
    write_part(part, path, normals_csv)
    i = part.info
    return (f"{surface} on {outline}, {size_mm:g} mm: {i['layers']} layers "
            f"({i['nonplanar_layers']} non-planar), {i['extrusion_points']:,} extrusion points, "
            f"z max {i['z_max_mm']:.2f} mm")


@dataclass(frozen=True)
class NormalScore:
    """Angle errors (deg) of estimated normals against a part's exact ones, on its non-planar layers."""
    interior: np.ndarray     # errors of points more than `band_mm` inside the outline
    outline: np.ndarray      # errors of points within `band_mm` of the outline (or hole, or U mouth)

    def summary(self) -> dict:
        def st(e):
            if len(e) == 0:
                return {"n": 0, "mean": np.nan, "p95": np.nan, "p99": np.nan, "max": np.nan}
            return {"n": int(len(e)), "mean": float(e.mean()), "p95": float(np.quantile(e, 0.95)),
                    "p99": float(np.quantile(e, 0.99)), "max": float(e.max())}
        return {"interior": st(self.interior), "outline": st(self.outline)}


def score_normals(part: SynthPart, rows: np.ndarray, normal: np.ndarray, band_mm: float = 1.0) -> NormalScore:
    """Compare normals given for Toolpath rows `rows` of `part.to_toolpath()` with the exact ones."""
    rows = np.asarray(rows)
    lay = part.point_layer(rows)
    on = (lay >= 0) & part.nonplanar_layer[np.maximum(lay, 0)]
    cosang = np.clip(np.sum(normal * part.normal[rows], axis=1), -1.0, 1.0)
    err = np.degrees(np.arccos(cosang))
    inner = part.outline_mm[rows] > band_mm
    return NormalScore(interior=err[on & inner], outline=err[on & ~inner])
