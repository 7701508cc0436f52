"""Deposition direction where a layer is not a sheet lying on the part: walls, spiral vases, tracks.

A wall bead rests on the bead printed beneath it (the previous turn of a spiral, the previous
layer of a wall), so its deposition direction is the direction from that point to the bead, made
perpendicular to the path tangent: vertical on a straight wall, tilted outward on a flared one,
tilted along the path where the layer rises and falls. Where other tracks pass beneath or beside
the bead (a CAM part's lead-ins and sheet edges next to its contours), the track it rests on is
the one running alongside it, most directly beneath (`from_beneath`).

Which points are walls: on a non-planar layer, a point where the layer is not a height field over
the bed: it stands up (points close in XY far apart in Z: a spiral's turns, a wall's layers), or
the layer is a lone track there (its XY neighbours lie on one line: nothing beside the bead to
make a sheet), or its sheet normal is steep. A layer where most points are such is a wall layer
and all its points take the direction from beneath; elsewhere only the steep ones do.
"""
from __future__ import annotations

import numpy as np
from numba import njit
from scipy.spatial import cKDTree

from ..toolpath import Toolpath

STEEP_NZ = 0.5          # a sheet normal tilted more than 60 deg from vertical: the layer stands up
WALL_LAYER_SHARE = 0.5  # more than this share of a layer's points are open fan or steep: a wall layer
_MIN_RISE_MM = 0.02     # a point beneath must be at least this far across the track
_MAX_LEAN = 0.5         # ... and rise at least this fraction of that distance (within 60 deg of up)
_ALONGSIDE_COS = np.cos(np.radians(30.0))  # a track within 30 deg of the bead's direction runs alongside
_AS_NEAR = 1.1          # tracks within this factor of the nearest one's distance are as near
_CHUNK = 100_000        # points whose candidates are weighed at once
_SMOOTH_POINTS = 2      # directions averaged over this many neighbours each way along the track


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


_STAND_SLOPE = np.tan(np.radians(60.0))   # steeper than this between XY neighbours: standing up
_STAND_MM = 0.05        # ... by more than this (the file's rounding, a retrace a hair above)
_LINE_MM = 0.1          # XY neighbours within this of one line: a lone track
_PROBES = 300


def standing(cloud: np.ndarray, tree: cKDTree, query: np.ndarray, radius_mm: float = 1.5,
             near_mm: float = 0.5, k: int = 12) -> np.ndarray:
    """(q,) bool: where the layer (points `cloud`, XY tree `tree`) is not a height field at the
    `query` points: a neighbour within `near_mm` in XY lies more than 60 deg above or below, or
    the neighbours within `radius_mm` lie along one line (a lone track)."""
    if len(query) == 0:
        return np.zeros(0, dtype=bool)
    k = max(2, min(k, len(cloud)))
    d, j = tree.query(query[:, :2], k=k, distance_upper_bound=radius_mm)
    ok = np.isfinite(d)
    jj = np.where(ok, j, 0)
    nb = cloud[jj]
    dz = np.abs(nb[..., 2] - query[:, None, 2])
    steep = (ok & (d <= near_mm) & (dz > _STAND_SLOPE * d + _STAND_MM)).any(axis=1)
    cnt = np.maximum(ok.sum(axis=1), 1)
    dx = np.where(ok, nb[..., 0] - query[:, None, 0], 0.0)
    dy = np.where(ok, nb[..., 1] - query[:, None, 1], 0.0)
    mx, my = dx.sum(axis=1) / cnt, dy.sum(axis=1) / cnt
    sxx = (np.where(ok, dx - mx[:, None], 0.0) ** 2).sum(axis=1) / cnt
    syy = (np.where(ok, dy - my[:, None], 0.0) ** 2).sum(axis=1) / cnt
    sxy = (np.where(ok, (dx - mx[:, None]) * (dy - my[:, None]), 0.0)).sum(axis=1) / cnt
    lam_min = 0.5 * (sxx + syy) - np.sqrt(0.25 * (sxx - syy) ** 2 + sxy ** 2)
    line = np.sqrt(np.maximum(lam_min, 0.0)) < _LINE_MM
    return steep | line


def layer_standing(cloud: np.ndarray, tree: cKDTree, real: np.ndarray) -> np.ndarray:
    """`standing` at a layer's real points, looked at only where a spread of probe points finds
    some: a sheet layer costs one small query."""
    n = len(real)
    probe = np.linspace(0, n - 1, min(n, _PROBES)).astype(np.int64)
    if not standing(cloud, tree, real[probe]).any():
        return np.zeros(n, dtype=bool)
    return standing(cloud, tree, real)


def wall_points(rows_layer: np.ndarray, layer_nonplanar: np.ndarray, sheet_normal: np.ndarray,
                stands: np.ndarray, n_layers: int) -> np.ndarray:
    """(M,) bool: points whose deposition direction comes from beneath (see the module text).

    `rows_layer` is each point's layer, `layer_nonplanar` flags its layer as non-planar, `stands`
    is `standing` at the point."""
    steep = layer_nonplanar & (sheet_normal[:, 2] < STEEP_NZ)
    cand = layer_nonplanar & (stands | steep)
    li = rows_layer + 1                                  # layer -1 (before the first) too
    total = np.bincount(li, minlength=n_layers + 1)
    share = np.bincount(li, weights=cand, minlength=n_layers + 1) / np.maximum(total, 1)
    wall_layer = share > WALL_LAYER_SHARE
    # a few standing points in a sheet layer are the sheet's own small features (short zigzags of a
    # post-processed curved layer): only steep sheet normals leave a sheet layer
    return steep | (layer_nonplanar & wall_layer[li])


def tangents(tp: Toolpath, rows: np.ndarray) -> np.ndarray:
    """Unit path tangent at each point: central difference along its extrusion run, one-sided at
    the run's ends."""
    n = len(tp)
    xyz = tp.xyz_mm
    prev = np.maximum(rows - 1, 0)
    nxt = np.minimum(rows + 1, n - 1)
    has_prev = tp.extrude[rows] & (rows > 0)
    has_next = (rows + 1 < n) & tp.extrude[nxt]
    a = np.where(has_prev[:, None], xyz[prev], xyz[rows])
    b = np.where(has_next[:, None], xyz[nxt], xyz[rows])
    return _unit(b - a)


def _foot(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    t = np.sum((p - a) * ab, axis=1) / np.maximum(np.sum(ab * ab, axis=1), 1e-18)
    return a + np.clip(t, 0.0, 1.0)[:, None] * ab


@njit(cache=True, nogil=True)
def _nearer_foot(px, py, pz, ax, ay, az, bx, by, bz, best, d2):
    """The foot of p on segment a -> b into best[0:3] where it is nearer than d2; new d2."""
    ux, uy, uz = bx - ax, by - ay, bz - az
    uu = ux * ux + uy * uy + uz * uz
    s = ((px - ax) * ux + (py - ay) * uy + (pz - az) * uz) / max(uu, 1e-18)
    s = min(max(s, 0.0), 1.0)
    fx, fy, fz = ax + s * ux, ay + s * uy, az + s * uz
    df = (px - fx) ** 2 + (py - fy) ** 2 + (pz - fz) ** 2
    if df < d2:
        best[0], best[1], best[2] = fx, fy, fz
        return df
    return d2


@njit(cache=True, nogil=True)
def _pick_kernel(xyz, extrude, rows, tangent, p, t, p_rows, jj, valid, alongside_cos, as_near,
                 min_rise, max_lean, out_r, out_found, out_across):
    """Per point p (tangent t): of its candidates jj (rows[jj] printed before p_rows), the track
    it rests on (see `from_beneath`), measured from each candidate track's nearest point."""
    q, k = jj.shape
    n = xyz.shape[0]
    ok = np.empty(k, np.bool_)
    beside = np.empty(k, np.bool_)
    dist = np.empty(k)
    lean = np.empty(k)
    acr = np.empty((k, 3))
    foot = np.empty(3)
    for a in range(q):
        px, py, pz = p[a, 0], p[a, 1], p[a, 2]
        tx, ty, tz = t[a, 0], t[a, 1], t[a, 2]
        any_ok = False
        any_beside = False
        for b in range(k):
            c = jj[a, b]
            r = rows[c]
            # offset from the candidate's track: its nearest point on the segments into and out
            # of the candidate (a track's long chords are as near as a dense track's vertices)
            x0, y0, z0 = xyz[r, 0], xyz[r, 1], xyz[r, 2]
            foot[0], foot[1], foot[2] = x0, y0, z0
            d2 = (px - x0) ** 2 + (py - y0) ** 2 + (pz - z0) ** 2
            if extrude[r] and r > 0:
                d2 = _nearer_foot(px, py, pz, x0, y0, z0, xyz[r - 1, 0], xyz[r - 1, 1],
                                  xyz[r - 1, 2], foot, d2)
            if r + 1 < n and extrude[r + 1]:
                d2 = _nearer_foot(px, py, pz, x0, y0, z0, xyz[r + 1, 0], xyz[r + 1, 1],
                                  xyz[r + 1, 2], foot, d2)
            ox, oy, oz = px - foot[0], py - foot[1], pz - foot[2]
            al = ox * tx + oy * ty + oz * tz
            cx, cy, cz = ox - al * tx, oy - al * ty, oz - al * tz
            da = np.sqrt(cx * cx + cy * cy + cz * cz)
            acr[b, 0], acr[b, 1], acr[b, 2] = cx, cy, cz
            ok[b] = valid[a, b] and r < p_rows[a] and da > min_rise and cz > max_lean * da
            dist[b] = np.sqrt(ox * ox + oy * oy + oz * oz)
            lean[b] = cz / max(da, 1e-12)
            beside[b] = ok[b] and abs(tangent[c, 0] * tx + tangent[c, 1] * ty
                                      + tangent[c, 2] * tz) >= alongside_cos
            any_ok = any_ok or ok[b]
            any_beside = any_beside or beside[b]
        best = 0
        if any_ok:
            # tracks alongside the bead before those crossing beneath it; of them the nearest,
            # or of those as near the one most directly beneath
            near = np.inf
            for b in range(k):
                use = beside[b] if any_beside else ok[b]
                if use and dist[b] < near:
                    near = dist[b]
            top = -np.inf
            for b in range(k):
                use = beside[b] if any_beside else ok[b]
                if use and dist[b] <= as_near * near and lean[b] > top:
                    top = lean[b]
                    best = b
        out_r[a] = rows[jj[a, best]]
        out_found[a] = any_ok
        out_across[a, 0], out_across[a, 1], out_across[a, 2] = acr[best, 0], acr[best, 1], acr[best, 2]


def _pick_beneath(tp: Toolpath, rows: np.ndarray, tree: cKDTree, tangent: np.ndarray, p: np.ndarray,
                  t: np.ndarray, p_rows: np.ndarray, k: int, radius_mm: float
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Row of the point each point p (tangent t, row p_rows) rests on (see `from_beneath`),
    whether it found one, and its offset across the track from that track's nearest point."""
    d, j = tree.query(p, k=k, distance_upper_bound=radius_mm)
    d, j = d.reshape(len(p), -1), j.reshape(len(p), -1)
    valid = np.isfinite(d)
    jj = np.where(valid, j, 0)
    r = np.empty(len(p), np.int64)
    found = np.empty(len(p), np.bool_)
    across = np.empty((len(p), 3))
    _pick_kernel(np.ascontiguousarray(tp.xyz_mm, dtype=np.float64), np.ascontiguousarray(tp.extrude),
                 np.ascontiguousarray(rows, dtype=np.int64), np.ascontiguousarray(tangent, dtype=np.float64),
                 np.ascontiguousarray(p, dtype=np.float64), np.ascontiguousarray(t, dtype=np.float64),
                 np.ascontiguousarray(p_rows, dtype=np.int64), np.ascontiguousarray(jj, dtype=np.int64),
                 valid, float(_ALONGSIDE_COS), _AS_NEAR, _MIN_RISE_MM, _MAX_LEAN, r, found, across)
    return r, found, across


def from_beneath(tp: Toolpath, rows: np.ndarray, query: np.ndarray, tangent: np.ndarray,
                 radius_mm: float = 2.0, k: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """Deposition direction of points `rows[query]` from the nearest earlier-printed point under
    them, and a mask of the points that found one (the others get the vertical made
    perpendicular to the tangent: the bed, or nothing printed below).

    Candidates are the tracks through the k nearest extrusion points (3-D, within `radius_mm`)
    printed earlier whose offset across the track, from the track's nearest point, rises (within
    60 deg of up). Tracks running alongside the bead go before those crossing beneath it; of them
    the nearest wins, or of those within 10 % of its distance the one most directly beneath (a
    wall rests on the wall below it, not on a sheet's edge standing beside it). The point beneath
    is then on that track, through the candidate point."""
    xyz = tp.xyz_mm
    pts = xyz[rows]
    p = pts[query]
    t = tangent[query]
    tree = cKDTree(pts)
    k = max(1, min(k, len(pts)))
    r = np.empty(len(p), np.int64)
    found = np.empty(len(p), bool)
    fallback = np.empty((len(p), 3))
    # in chunks: the (chunk, k) neighbour lists stay bounded on a million-point spiral
    for c in range(0, len(p), _CHUNK):
        sl = slice(c, c + _CHUNK)
        r[sl], found[sl], fallback[sl] = _pick_beneath(tp, rows, tree, tangent, p[sl], t[sl],
                                                       rows[query[sl]], k, radius_mm)
    # the point beneath: on the track through the candidate, a quadratic through it and its two
    # neighbours (a chord would cut inside a curved track by its sagitta, tilting the direction);
    # at a track's end, the nearer foot on its one segment
    n = len(tp)
    r_prev, r_next = np.maximum(r - 1, 0), np.minimum(r + 1, n - 1)
    q0, qa, qb = xyz[r], xyz[r_prev], xyz[r_next]
    has_a = tp.extrude[r]
    has_b = (r + 1 < n) & tp.extrude[r_next]
    d1 = 0.5 * (qb - qa)
    curv = 0.5 * (qb - 2.0 * q0 + qa)
    u = np.clip(np.sum((p - q0) * d1, axis=1) / np.maximum(np.sum(d1 * d1, axis=1), 1e-18), -1.0, 1.0)
    on_curve = q0 + u[:, None] * d1 + (u * u)[:, None] * curv
    fa = np.where(has_a[:, None], _foot(p, qa, q0), q0)
    fb = np.where(has_b[:, None], _foot(p, q0, qb), q0)
    feet = np.stack((q0, fa, fb), axis=1)
    pick = np.argmin(np.sum((p[:, None, :] - feet) ** 2, axis=2), axis=1)
    under = np.where((has_a & has_b)[:, None], on_curve, feet[np.arange(len(p)), pick])
    off = p - under
    off = off - np.sum(off * t, axis=1)[:, None] * t
    # a foot that does not rise (a sharp turn of the track beneath) keeps the candidate's offset
    off = np.where((off[:, 2] > _MAX_LEAN * np.linalg.norm(off, axis=1))[:, None], off, fallback)
    up = np.array([0.0, 0.0, 1.0])
    off = np.where(found[:, None], off, up - t[:, 2:3] * t)
    return _unit(off), found


def smooth_along_tracks(direction: np.ndarray, tangent: np.ndarray, track: np.ndarray,
                        half: int = _SMOOTH_POINTS) -> np.ndarray:
    """Mean over +-`half` neighbours in the same track (consecutive equal ids, points in path
    order), again perpendicular to the tangent: takes the file's rounding out of single points."""
    m = len(direction)
    if m == 0 or half <= 0:
        return direction
    new = np.ones(m, dtype=bool)
    new[1:] = track[1:] != track[:-1]
    start = np.flatnonzero(new)
    gid = np.cumsum(new) - 1
    stop = np.append(start[1:], m)
    lo = np.maximum(np.arange(m) - half, start[gid])
    hi = np.minimum(np.arange(m) + half + 1, stop[gid])
    cs = np.vstack((np.zeros((1, 3)), np.cumsum(direction, axis=0)))
    mean = cs[hi] - cs[lo]
    mean = mean - np.sum(mean * tangent, axis=1)[:, None] * tangent
    bad = np.linalg.norm(mean, axis=1) < 1e-9
    out = _unit(mean)
    out[bad] = direction[bad]
    return out


def deposition_on_walls(tp: Toolpath, rows: np.ndarray, wall: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray, int]:
    """Deposition direction of the wall points `rows[wall]` (see `from_beneath`), smoothed along
    their tracks; a mask of those where it is defined (not where the track itself is vertical);
    and how many found nothing beneath."""
    q = np.flatnonzero(wall)
    if len(q) == 0:
        return np.empty((0, 3)), np.zeros(0, dtype=bool), 0
    tan = tangents(tp, rows)
    direction, found = from_beneath(tp, rows, q, tan)
    # a track: consecutive wall points joined by extrusion moves
    r = rows[q]
    joined = np.zeros(len(q), dtype=bool)
    joined[1:] = (r[1:] == r[:-1] + 1) & tp.extrude[r[1:]]
    track = np.cumsum(~joined)
    out = smooth_along_tracks(direction, tan[q], track)
    return out, (np.linalg.norm(out, axis=1) > 0.5) & (out[:, 2] > 0), int((~found).sum())
