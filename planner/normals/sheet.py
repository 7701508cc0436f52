"""Sheet normals of every extrusion point, layer by layer (the walls stage then replaces them
where a layer is not a sheet lying on the part: see `planner.normals`).

Planar layers get exactly (0, 0, 1). A non-planar layer is a height field over the bed. With the
default method "fit" every point gets a local weighted least-squares height fit (`fit`) of its XY
neighbours within `fit_radius_mm` (estimation points resampled along long segments included; one
point per XY position, so retraced lines add nothing): a quadric where the disc holds two points
per term, narrow weights; a point whose neighbours lie on one line is fitted over twice the
radius. Method "delaunay" meshes the points by an XY Delaunay triangulation instead: triangles
that bridge holes or gaps (edges longer than a few line widths) and slivers are dropped; a vertex
normal is the angle-weighted mean of its triangles' normals; where a vertex's fan of triangles is
not closed (the outline, hole edges, the mouth of a U) the one-sided fan is biased by curvature,
so those points get the local fit instead.

Either way a layer whose measured z roughness exceeds `noise_switch_mm` switches to a wider fit
(a cubic), with a radius chosen from the measured noise and point density (a warning says so); a
wide fit is solved once per cell of a quarter radius. The roughness is the smaller residual of a
quadric over 1.5 mm and a cubic over about 60 points: the surface's own shape shrinks with the
order, noise does not. A layer of several runs that stands up (walls) or reads as noisy with
points over others is first split into passes (`passes`): stacked sheets under one layer comment,
each estimated on its own.

The seed's two corrections are options: `verify` (chords to the nearest x / y neighbours must be
perpendicular to the normal, else the neighbours' mean normal) and `border_mm` (normals within this
band of the outline replaced by the band's mean). `seed_normals` is the seed's own method, kept as
the baseline for experiments.
"""
from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import Delaunay, QhullError, cKDTree

from ..progress import Progress
from ..toolpath import Toolpath
from .fit import fit_at_centres as _fit_at_centres, quadric_fit as _quadric_fit
from .passes import split_passes
from .walls import STEEP_NZ, WALL_LAYER_SHARE, deposition_on_walls, layer_standing, wall_points

UP = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class NormalOptions:
    method: str = "fit"               # "fit" | "delaunay"
    fit_radius_mm: float = 1.0        # radius of the local fit (method fit; the mesh's outline points)
    verify: bool = False              # the seed's chord check
    verify_dot: float = 0.15          # |n . chord| must stay below this
    border_mm: float = 0.0            # the seed's border filter band (0 = off)
    resample_mm: float = 1.0          # extra estimation points along longer segments
    line_width_mm: float = 0.45
    max_edge_widths: float = 3.0      # triangles with a longer XY edge bridge gaps: dropped
    min_quality: float = 0.08         # 2 area / longest edge^2 below this is a sliver: dropped
    planar_tol_mm: float = 0.05       # a layer whose Z spread stays below this is planar
    noise_switch_mm: float = 0.004    # delaunay layers rougher than this use the fit (0 = never)
    noise_slope_rad: float = 0.002    # slope noise (rad) the noise-adapted fit radius aims at
    walls: bool = True                # walls and spirals: deposition direction from the point beneath


@dataclass(frozen=True)
class Normals:
    rows: np.ndarray            # (M,) int64 Toolpath rows that get a normal (extrusion points)
    normal: np.ndarray          # (M, 3) unit, away from the part
    corrected: int              # normals replaced by the verification / border passes
    planar_layer: np.ndarray    # (n_layers,) bool
    warnings: tuple[str, ...] = field(default_factory=tuple)
    outline: np.ndarray | None = None   # (M,) bool, point sits on an open fan (outline / hole edge)
    wall: np.ndarray | None = None      # (M,) bool, direction from the point beneath (walls, spirals)


# ---- small geometry helpers ------------------------------------------------------------------------

def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


def _point_layer(tp: Toolpath, rows: np.ndarray) -> np.ndarray:
    """A run's start point is a travel end: it belongs to the layer of the run it starts."""
    nxt = np.minimum(rows + 1, len(tp) - 1)
    return np.where(tp.extrude[rows], tp.layer[rows], tp.layer[nxt])


def _resample(a: np.ndarray, b: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Points strictly inside segments a->b, at most `step` apart (estimation only), and the
    segment of each."""
    if step <= 0 or len(a) == 0:
        return np.empty((0, 3)), np.empty(0, np.int64)
    n = np.floor(np.linalg.norm(b - a, axis=1) / step - 1e-9).astype(np.int64)
    n = np.maximum(n, 0)
    tot = int(n.sum())
    if tot == 0:
        return np.empty((0, 3)), np.empty(0, np.int64)
    seg = np.repeat(np.arange(len(a)), n)
    first = np.repeat(np.cumsum(n) - n, n)
    k = np.arange(tot) - first + 1
    t = (k / (n[seg] + 1))[:, None]
    return a[seg] + t * (b[seg] - a[seg]), seg


def _unique_xy(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """First index of each distinct XY position (0.1 um grid) and the inverse map."""
    q = np.round(pts[:, :2] * 1e4).astype(np.int64)
    q -= q.min(axis=0)
    key = q[:, 0] * (int(q[:, 1].max()) + 1) + q[:, 1]
    _, first, inv = np.unique(key, return_index=True, return_inverse=True)
    return first, inv.reshape(-1)


def _ranges(layers: list[int]) -> str:
    if not layers:
        return ""
    out, a, b = [], layers[0], layers[0]
    for x in layers[1:] + [None]:
        if x is not None and x == b + 1:
            b = x
            continue
        out.append(f"{a}" if a == b else f"{a}-{b}")
        if x is not None:
            a = b = x
    return ", ".join(out)


# ---- Delaunay vertex normals -----------------------------------------------------------------------

_SHEAR = 1e-7       # 0.00001 mm across 100 mm: far below the files' 0.001 mm


def _triangulate(xy: np.ndarray, shear: bool = True) -> np.ndarray | None:
    """XY Delaunay triangles. Sliced layers are rasters: the corners of their quads lie on circles,
    and Qhull spends about a third of its time on those ties, then splits each quad either way. A
    tiny shear breaks every tie the same way (the quad's shorter diagonal after the shear), which is
    faster and gives smoother vertex normals; the triangles keep the true points."""
    try:
        c = xy - xy.mean(axis=0)
        if not shear:
            return Delaunay(c).simplices
        c = c + _SHEAR * np.column_stack((c[:, 1], 0.5 * c[:, 0]))
        # fed in 5 mm strips (the same triangles: no ties are left), Qhull runs 15-20 % faster
        order = np.lexsort((c[:, 1], np.floor(c[:, 0] / 5.0)))
        return order[Delaunay(c[order]).simplices]
    except (QhullError, ValueError):
        return None


def _mesh_normals(cloud: np.ndarray, opts: NormalOptions) -> tuple[np.ndarray, np.ndarray] | None:
    """Angle-weighted vertex normals of the filtered XY Delaunay mesh, and the open-fan mask."""
    s = _triangulate(cloud[:, :2])
    if s is None:
        return None
    # per-component 1-D arrays: reductions along a short second axis are numpy's slow case
    x, y, z = (np.ascontiguousarray(cloud[:, j]) for j in range(3))
    i0, i1, i2 = s[:, 0], s[:, 1], s[:, 2]
    ax, ay = x[i1] - x[i0], y[i1] - y[i0]        # edge p0 -> p1
    bx, by = x[i2] - x[i1], y[i2] - y[i1]        # edge p1 -> p2
    cx, cy = x[i0] - x[i2], y[i0] - y[i2]        # edge p2 -> p0
    longest2 = np.maximum(np.maximum(ax * ax + ay * ay, bx * bx + by * by), cx * cx + cy * cy)
    a_xy = -(ax * cy - ay * cx)                  # (p1 - p0) x (p2 - p0), z: twice the XY area
    max_edge = max(opts.max_edge_widths * opts.line_width_mm, 1.5 * opts.resample_mm)
    keep = np.flatnonzero((longest2 <= max_edge**2) & (np.abs(a_xy) >= opts.min_quality * longest2))
    i0, i1, i2 = i0[keep], i1[keep], i2[keep]
    ax, ay, bx, by, cx, cy, a_xy = ax[keep], ay[keep], bx[keep], by[keep], cx[keep], cy[keep], a_xy[keep]
    az, bz = z[i1] - z[i0], z[i2] - z[i1]
    cz = -(az + bz)
    # normal (p1 - p0) x (p2 - p0), turned up (a height field's top faces up)
    up = np.where(a_xy < 0, -1.0, 1.0)
    nx, ny, nz = -(ay * cz - az * cy) * up, -(az * cx - ax * cz) * up, a_xy * up
    area2 = np.sqrt(nx * nx + ny * ny + nz * nz)
    inv = 1.0 / np.where(area2 > 0, area2, 1.0)
    # the angle at each corner: both edges there share the triangle's |cross| (twice its area)
    d3 = (-(ax * cx + ay * cy + az * cz), -(bx * ax + by * ay + bz * az), -(cx * bx + cy * by + cz * bz))
    d2 = (-(ax * cx + ay * cy), -(bx * ax + by * ay), -(cx * bx + cy * by))
    ang = np.concatenate([np.arctan2(area2, d) for d in d3])
    fan_ang = np.concatenate([np.arctan2(np.abs(a_xy), d) for d in d2])
    corner = np.concatenate((i0, i1, i2))
    m = len(cloud)
    acc = np.column_stack([np.bincount(corner, weights=ang * np.tile(c * inv, 3), minlength=m)
                           for c in (nx, ny, nz)])
    fan = np.bincount(corner, weights=fan_ang, minlength=m)
    open_fan = fan < 2 * np.pi - 1e-3
    return _unit(acc), open_fan


# ---- the seed's corrections ------------------------------------------------------------------------

def _verify(xyz: np.ndarray, normal: np.ndarray, max_dot: float, k: int = 8) -> tuple[np.ndarray, int]:
    """The seed's check: chords to the nearest neighbour along x and along y must be (nearly)
    perpendicular to the normal; failing points take the mean normal of their neighbours."""
    if len(xyz) < 3:
        return normal, 0
    # look a little wider for the x / y neighbours than for the replacement mean (along a raster
    # line the nearest few points can all lie on the line itself)
    _, idx = cKDTree(xyz[:, :2]).query(xyz[:, :2], k=min(2 * k + 1, len(xyz)))
    idx = idx[:, 1:]
    chord = xyz[idx] - xyz[:, None, :]
    along_x = np.abs(chord[..., 0]) >= np.abs(chord[..., 1])
    apart = np.hypot(chord[..., 0], chord[..., 1]) > 1e-6     # a loop's closing point repeats its start
    bad = np.zeros(len(xyz), dtype=bool)
    for mask in (along_x & apart, ~along_x & apart):
        has = mask.any(axis=1)
        first = np.argmax(mask, axis=1)                    # nearest neighbour in that direction
        c = _unit(chord[np.arange(len(xyz)), first])
        bad |= has & (np.abs(np.sum(c * normal, axis=1)) >= max_dot)
    out = normal.copy()
    if bad.any():
        out[bad] = _unit(normal[idx[bad, :k]].mean(axis=1))
    return out, int(bad.sum())


def _border(xyz: np.ndarray, normal: np.ndarray, outline: np.ndarray, band_mm: float) -> tuple[np.ndarray, int]:
    """The seed's border filter: normals within `band_mm` of the outline become the band's mean."""
    if band_mm <= 0 or not outline.any():
        return normal, 0
    d, _ = cKDTree(xyz[outline, :2]).query(xyz[:, :2], k=1)
    band = d <= band_mm
    out = normal.copy()
    out[band] = _unit(normal[band].mean(axis=0))
    return out, int(band.sum())


# ---- per layer -------------------------------------------------------------------------------------

@dataclass
class _Notes:
    degenerate: list = field(default_factory=list)
    noisy: list = field(default_factory=list)
    walls: list = field(default_factory=list)
    outliers: list = field(default_factory=list)
    mesh_failed: list = field(default_factory=list)
    passes: list = field(default_factory=list)     # (layer, passes) of layers split into sheets


# a layer that passed the noise check has no noise to average: two neighbours per term of the
# quadric suffice, so a 1 mm disc on a 0.45 mm raster already takes the curvature out of the
# slope, and narrow weights (sharp) keep the third-order shape's bias down
_CLEAN_PER_TERM = 2.0
# centroid offset / radius of a one-sided disc at that radius: the outline's points sit at about
# 0.2 (their own line runs along the edge), interior ones below 0.1
_ONE_SIDED = 0.15
_THIN_SPREAD = 0.1       # neighbours' spread across (/ radius) below which a point is fitted wider
_CUBIC_SUPPORT = 60      # neighbours a cubic probe fit aims at (4 per term is where its ridge lets go)


def _shape_free_noise(real: np.ndarray, tree: cKDTree, probe: np.ndarray, rho: float,
                      radius: float) -> float:
    """Median residual of a cubic fit at the probes over a disc holding about `_CUBIC_SUPPORT`
    points (density `rho` per mm^2). A quadric over 1.5 mm leaves the third-order shape of a short
    wave (0.005 mm on a 2 mm / 20 mm wave) as residual, which is no noise; rounding to 0.001 mm
    leaves 0.0003 mm rms. Noise does not shrink with a higher-order fit, shape does: the smaller of
    the two residuals bounds the noise. Where the points are too sparse for that disc to stay
    within two fit radii (long segments, as on the fork's tops) the cubic would span more shape
    than the quadric: inf, the quadric's figure stands."""
    rc = float(np.sqrt(_CUBIC_SUPPORT / (np.pi * max(rho, 1e-6))))
    if rc > 2.0 * radius:
        return float("inf")
    f = _quadric_fit(real, tree, probe, max(rc, radius), cubic=True, residuals=True)
    return float(np.median(f.rms))


@dataclass(frozen=True)
class _LayerRuns:
    """Which extrusion run the layer's points, estimation points and segments belong to."""
    point: np.ndarray       # (n,) run of each point (a start point: the run it starts)
    extra: np.ndarray       # (e,) run of each estimation point
    seg_a: np.ndarray       # (s, 3) extrusion segments of the layer, start ...
    seg_b: np.ndarray       # (s, 3) ... and end
    seg: np.ndarray         # (s,) their run


def _by_passes(pts: np.ndarray, extra: np.ndarray, opts: NormalOptions, layer: int, notes: _Notes,
               runs: _LayerRuns) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """A wall-looking layer of stacked sheets (`passes`), each pass estimated as a layer of its
    own; None when the layer is one pass."""
    ids = np.unique(runs.seg)
    pass_of = split_passes(runs.seg_a, runs.seg_b, runs.seg)
    if pass_of.max() == 0:
        return None
    look = lambda r: pass_of[np.clip(np.searchsorted(ids, r), 0, ids.size - 1)]   # noqa: E731
    p_pt, p_ex = look(runs.point), look(runs.extra)
    normal = np.empty((len(pts), 3))
    open_fan = np.zeros(len(pts), bool)
    stands = np.zeros(len(pts), bool)
    for p in np.unique(p_pt).tolist():
        m = p_pt == p
        n_p, o_p, s_p = _layer_normals(pts[m], extra[p_ex == p], opts, layer, notes)
        # stands, for a layer of passes: the pass is a wall (as `walls.wall_points` decides per
        # layer); a sheet pass keeps its sheet normals but for steep points
        normal[m], open_fan[m], stands[m] = n_p, o_p, s_p.mean() > WALL_LAYER_SHARE
    notes.passes.append((layer, int(pass_of.max()) + 1))
    return normal, open_fan, stands


def _layer_normals(pts: np.ndarray, extra: np.ndarray, opts: NormalOptions, layer: int,
                   notes: _Notes, runs: _LayerRuns | None = None
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Normals, open-fan flags and standing-up flags (`walls.standing`) of one non-planar layer's
    points `pts` (+ `extra` estimation points); with `runs`, a layer that stands up is first
    split into passes that may each be a sheet."""
    # one point per XY position over the points and the resampled ones together: retraced lines
    # (ironing, repeated passes) would otherwise stack coincident estimation points, which Qhull
    # drops and which zero the neighbour spacing; at a shared position the real point is kept
    both = np.vstack((pts, extra)) if len(extra) else pts
    first, inv = _unique_xy(both)
    is_real = first < len(pts)
    order = np.argsort(~is_real, kind="stable")  # real positions first, each in key order
    cloud = both[first[order]]
    at = np.empty_like(order)
    at[order] = np.arange(len(order))
    inv = at[inv[:len(pts)]]
    nr = int(is_real.sum())
    real = cloud[:nr]
    centred = cloud[:, :2] - cloud[:, :2].mean(axis=0)
    sv = np.linalg.svd(centred, compute_uv=False) if len(cloud) >= 2 else np.zeros(2)
    thin = len(cloud) < 3 or sv[-1] <= 1e-6 * max(sv[0], 1e-12) * np.sqrt(len(cloud))
    tree = cKDTree(cloud[:, :2])
    r = opts.fit_radius_mm
    if thin:
        # a lone line (or fewer than 3 points): neighbour fit tilts the normal along the line only
        notes.degenerate.append(layer)
        f = _quadric_fit(cloud, tree, real, max(r, 2 * opts.resample_mm))
        return f.normal[inv], np.ones(len(pts), dtype=bool), np.ones(len(pts), dtype=bool)
    stands = layer_standing(cloud, tree, real)[inv] if opts.walls else np.zeros(len(pts), dtype=bool)
    if stands.mean() > WALL_LAYER_SHARE:
        split = _by_passes(pts, extra, opts, layer, notes, runs) if runs is not None else None
        if split is not None:
            return split
        # a wall layer: the walls stage gives every point its direction, no sheet to estimate
        return np.tile(UP, (len(pts), 1)), np.ones(len(pts), dtype=bool), stands
    noisy, radius = False, r
    if opts.noise_switch_mm > 0 and nr >= 30:
        # roughness of the layer: quadric residual at a spread of sample points (real points only)
        r_probe = max(r, 1.5)
        rtree = cKDTree(real[:, :2])
        probe = real[np.linspace(0, nr - 1, min(nr, 300)).astype(np.int64)]
        pf = _quadric_fit(real, rtree, probe, r_probe, residuals=True)
        noise = float(np.median(pf.rms))
        rho = float(np.median(pf.count)) / (np.pi * r_probe ** 2)
        if noise > opts.noise_switch_mm:
            noise = min(noise, _shape_free_noise(real, rtree, probe, rho, r_probe))
        if noise > opts.noise_switch_mm and runs is not None and stands.any():
            # sheets stacked a layer apart read as noise of half a layer, and some of their
            # points stand over others (noise alone does not): passes first
            split = _by_passes(pts, extra, opts, layer, notes, runs)
            if split is not None:
                return split
        if noise > opts.noise_switch_mm:
            noisy = True
            # slope noise of a quadric disc fit ~ 2 sigma / (r^2 sqrt(pi rho)); the cubic fit used
            # here (wide discs would bend the slope by third-order terms) needs ~1.67 x that radius
            want = 1.67 * np.sqrt(2 * noise / (opts.noise_slope_rad * np.sqrt(np.pi * rho)))
            radius = float(np.clip(want, r_probe, 4 * r_probe))
            notes.noisy.append((layer, noise, radius))
    if noisy:
        fit = _fit_at_centres if radius >= 2.0 * r_probe else _quadric_fit   # wide: per cell
        f = fit(cloud, tree, real, radius, cubic=True)
        return f.normal[inv], (f.offset > 0.3)[inv], stands
    if opts.method == "fit":
        f = _quadric_fit(cloud, tree, real, r, per_term=_CLEAN_PER_TERM, sharp=True)
        normal, offset = f.normal, f.offset
        # a point whose disc holds one line of points (lines further apart than the radius, a
        # lone line) has no slope across it: those points are fitted over twice the radius
        sparse = np.flatnonzero(f.spread < _THIN_SPREAD)
        if sparse.size:
            fs = _quadric_fit(cloud, tree, real[sparse], 2 * r, per_term=_CLEAN_PER_TERM, sharp=True)
            normal[sparse], offset[sparse] = fs.normal, fs.offset
        return normal[inv], (offset > _ONE_SIDED)[inv], stands
    mesh = _mesh_normals(cloud, opts)
    if mesh is None:
        notes.mesh_failed.append(layer)
        f = _quadric_fit(cloud, tree, real, r)
        return f.normal[inv], (f.offset > 0.3)[inv], stands
    normal, open_fan = mesh[0][:nr].copy(), mesh[1][:nr]
    if open_fan.any():
        normal[open_fan] = _quadric_fit(cloud, tree, real[open_fan], r).normal
    return normal[inv], open_fan[inv], stands


def estimate_normals(tp: Toolpath, opts: NormalOptions = NormalOptions(), progress: Progress = None) -> Normals:
    """Unit normal of every extrusion point of `tp` (see the module text for the method)."""
    if opts.method not in ("delaunay", "fit"):
        raise ValueError(f"unknown normal method {opts.method!r}")
    rows = tp.extrusion_points().astype(np.int64)
    m = len(rows)
    normal = np.tile(UP, (m, 1))
    outline = np.zeros(m, dtype=bool)
    n_layers = tp.n_layers
    planar = np.ones(n_layers, dtype=bool)
    if m == 0:
        return Normals(rows, normal, 0, planar, ())
    lay = _point_layer(tp, rows)
    xyz = tp.xyz_mm[rows]
    # extrusion segments for resampling, grouped by layer like the points
    seg = np.flatnonzero(tp.extrude)
    seg = seg[seg > 0]
    seg_layer = tp.layer[seg]
    order = np.argsort(lay, kind="stable")
    bounds = np.searchsorted(lay[order], np.arange(-1, n_layers + 1))
    sorder = np.argsort(seg_layer, kind="stable")
    sbounds = np.searchsorted(seg_layer[sorder], np.arange(-1, n_layers + 1))
    notes = _Notes()
    stands = np.zeros(m, dtype=bool)
    corrected = 0
    done = 0
    jobs = []   # (layer, rows of its points) of the non-planar layers
    for li in range(-1, n_layers):
        sel = order[bounds[li + 1]:bounds[li + 2]]
        if len(sel) == 0:
            continue
        z = xyz[sel, 2]
        spread = float(z.max() - z.min())
        if len(z) >= 200:
            lo, hi = np.quantile(z, [0.005, 0.995])
            robust = float(hi - lo)
        else:
            robust = spread
        if robust < opts.planar_tol_mm:
            # planar layers are exact; a few strays off the layer plane do not make it non-planar
            if spread >= opts.planar_tol_mm and li >= 0:
                notes.outliers.append((li, spread))
            done += len(sel)
            continue
        if li >= 0:
            planar[li] = False
        jobs.append((li, sel))
    if progress:
        progress(done, m)

    def one_layer(job):
        li, sel = job
        p = xyz[sel]
        ss = seg[sorder[sbounds[li + 1]:sbounds[li + 2]]]
        extra, e_seg = _resample(tp.xyz_mm[ss - 1], tp.xyz_mm[ss], opts.resample_mm)
        own = _Notes()   # per layer, merged in layer order: the warnings stay deterministic
        runs = None
        if opts.walls and len(ss):
            r = rows[sel]
            pt_run = np.where(tp.extrude[r], tp.run[r], tp.run[np.minimum(r + 1, len(tp) - 1)])
            runs = _LayerRuns(pt_run, tp.run[ss][e_seg], tp.xyz_mm[ss - 1], tp.xyz_mm[ss], tp.run[ss])
        n_l, o_l, st_l = _layer_normals(p, extra, opts, li, own, runs)
        c = 0
        if opts.verify:
            n_l, c1 = _verify(p, n_l, opts.verify_dot)
            c += c1
        if opts.border_mm > 0:
            n_l, c1 = _border(p, n_l, o_l, opts.border_mm)
            c += c1
        return n_l, o_l, st_l, c, own

    # Qhull and most of numpy release the GIL: layers go two at a time on two cores
    workers = max(1, min(2, os.cpu_count() or 1, len(jobs)))
    with ThreadPoolExecutor(max_workers=workers) as pool:
        for (li, sel), (n_l, o_l, st_l, c, own) in zip(jobs, pool.map(one_layer, jobs)):
            normal[sel] = n_l
            outline[sel] = o_l
            stands[sel] = st_l
            corrected += c
            for name in ("degenerate", "noisy", "outliers", "mesh_failed", "passes"):
                getattr(notes, name).extend(getattr(own, name))
            done += len(sel)
            if progress:
                progress(done, m)
    notes.outliers.sort()
    wall = np.zeros(m, dtype=bool)
    walls_lonely = 0
    if opts.walls and jobs:
        nonplanar_pt = np.zeros(m, dtype=bool)
        for _, sel in jobs:
            nonplanar_pt[sel] = True
        wall = wall_points(lay, nonplanar_pt, normal, stands, n_layers)
        if notes.passes:      # layers split into passes: wall passes, and steep points elsewhere
            split = np.isin(lay, [x[0] for x in notes.passes])
            wall[split] = stands[split] | (normal[split, 2] < STEEP_NZ)
        if wall.any():
            d_wall, defined, lonely = deposition_on_walls(tp, rows, wall)
            at = np.flatnonzero(wall)[defined]
            normal[at] = d_wall[defined]
            wall[:] = False
            wall[at] = True
            notes.walls = sorted(set(lay[wall].tolist()))
            walls_lonely = lonely
    warnings = []
    if notes.walls:
        extra_note = (f"; {walls_lonely:,} with nothing printed beneath them (vertical across the track)"
                      if walls_lonely else "")
        warnings.append(f"normals: layers {_ranges(notes.walls)}: walls or spirals ({int(wall.sum()):,} points): "
                        f"deposition direction from the point beneath{extra_note}")
    if notes.passes:
        warnings.append(f"normals: layers {_ranges([x[0] for x in notes.passes])}: stacked sheets under "
                        f"one layer comment, estimated as {sum(x[1] for x in notes.passes):,} passes "
                        f"(a run over an earlier one of its pass starts the next)")
    if notes.degenerate:
        warnings.append(f"normals: layers {_ranges(sorted(set(notes.degenerate)))}: points on a single "
                        f"line (or fewer than 3): normals from neighbours along the line")
    if notes.mesh_failed:
        warnings.append(f"normals: layers {_ranges(sorted(set(notes.mesh_failed)))}: triangulation "
                        f"failed, local fit used")
    if notes.noisy:
        ls = sorted(set(x[0] for x in notes.noisy))
        sig = max(x[1] for x in notes.noisy)
        rad = max(x[2] for x in notes.noisy)
        usual = "the mesh" if opts.method == "delaunay" else f"the {opts.fit_radius_mm:g} mm fit"
        warnings.append(f"normals: layers {_ranges(ls)}: z noise up to {sig:.3f} mm, local fit over "
                        f"{rad:.1f} mm used instead of {usual}")
    if notes.outliers:
        worst = max(x[1] for x in notes.outliers)
        warnings.append(f"normals: layers {_ranges([x[0] for x in notes.outliers])}: a few points off the "
                        f"layer plane (spread up to {worst:.2f} mm); layer treated as planar")
    return Normals(rows, normal, corrected, planar, tuple(warnings), outline, wall)


# ---- the seed's method (baseline) ------------------------------------------------------------------

def seed_normals(tp: Toolpath) -> Normals:
    """The seed's method as described: per layer XY Delaunay of the points, unit triangle normals by
    cross product, point normal = mean of its triangles' normals weighted by the distance from the
    point to each triangle's centre. No filtering, no resampling. (Triangles are oriented up; the
    seed's text does not say how it oriented them.)"""
    rows = tp.extrusion_points().astype(np.int64)
    lay = _point_layer(tp, rows)
    xyz = tp.xyz_mm[rows]
    normal = np.tile(UP, (len(rows), 1))
    planar = np.ones(tp.n_layers, dtype=bool)
    for li in np.unique(lay):
        sel = np.flatnonzero(lay == li)
        p = xyz[sel]
        first, inv = _unique_xy(p)
        q = p[first]
        s = _triangulate(q[:, :2], shear=False) if len(q) >= 3 else None
        if s is None:
            continue
        if li >= 0:
            planar[li] = np.ptp(p[:, 2]) < 0.05
        a, b, c = q[s[:, 0]], q[s[:, 1]], q[s[:, 2]]
        n = np.cross(b - a, c - a)
        n = _unit(n * np.where(n[:, 2] < 0, -1.0, 1.0)[:, None])
        centre = (a + b + c) / 3.0
        acc = np.zeros((len(q), 3))
        for col in range(3):
            w = np.linalg.norm(q[s[:, col]] - centre, axis=1)
            for j in range(3):
                acc[:, j] += np.bincount(s[:, col], weights=w * n[:, j], minlength=len(q))
        out = _unit(acc)
        out[np.linalg.norm(acc, axis=1) == 0] = UP
        normal[sel] = out[inv]
    return Normals(rows, normal, 0, planar, ())
