"""Analytic test parts for the orientation planner: points on known surfaces with exact normals,
laid out as a slicer would (perimeters and rasters, several runs and layers, travel between)."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from planner.toolpath import Toolpath, runs_from_extrude


def dome(R: float = 40.0, radius: float = 30.0, layers: int = 2, step_mm: float = 0.5,
         spacing_mm: float = 3.0, centre=(100.0, 100.0)):
    """Spherical cap of radius R over a disc: slope reaches asin(radius/R) at the rim (48.6 deg
    for the defaults, beyond a 40 deg cone). Each layer: two perimeters, then x-rasters."""
    def surf(x, y, layer):
        z = np.sqrt(np.maximum(R * R - x * x - y * y, 0.0)) - (R - 15.0) - 0.3 * layer
        n = np.stack([x, y, np.sqrt(np.maximum(R * R - x * x - y * y, 0.0))], axis=-1) / R
        return z, n
    return _layout(surf, radius, layers, step_mm, spacing_mm, centre, outline="circle")


def saddle(k: float = 0.01, half: float = 25.0, layers: int = 2, step_mm: float = 0.5,
           spacing_mm: float = 3.0, centre=(100.0, 100.0)):
    """z = 10 + k (x^2 - y^2) over a square: slopes up to atan(2 k half sqrt 2) ~ 35 deg."""
    def surf(x, y, layer):
        z = 10.0 + k * (x * x - y * y) - 0.3 * layer
        n = np.stack([-2 * k * x, 2 * k * y, np.ones_like(x)], axis=-1)
        return z, n / np.linalg.norm(n, axis=-1, keepdims=True)
    return _layout(surf, half, layers, step_mm, spacing_mm, centre, outline="square")


def wing(chord: float = 80.0, span: float = 40.0, t: float = 0.15, layers: int = 2,
         step_mm: float = 0.5, spacing_mm: float = 2.0, centre=(100.0, 100.0)):
    """NACA 00xx upper surface along x, extruded along y; the nose is steep (d* far outside the
    cone); rasters run along the chord (x) so each run crosses the steep leading edge."""
    def yt(xc):
        u = np.clip(xc / chord, 1e-6, 1.0)
        return 5 * t * chord * (0.2969 * np.sqrt(u) - 0.1260 * u - 0.3516 * u ** 2
                                + 0.2843 * u ** 3 - 0.1015 * u ** 4)

    def surf(x, y, layer):
        xc = x + chord / 2
        z = 1.0 + yt(xc) - 0.3 * layer
        h = 1e-4
        dz = (yt(xc + h) - yt(xc - h)) / (2 * h)
        n = np.stack([-dz, np.zeros_like(x), np.ones_like(x)], axis=-1)
        return z, n / np.linalg.norm(n, axis=-1, keepdims=True)
    runs, normals, layer_of = [], [], []
    for L in range(layers):
        ys = np.arange(-span / 2 + 1, span / 2 - 1 + 1e-9, spacing_mm)
        for j, y in enumerate(ys):
            x = np.arange(-chord / 2 + 1.0, chord / 2 - 1.0 + 1e-9, step_mm)
            if j % 2:
                x = x[::-1]
            yy = np.full_like(x, y)
            _add_run(runs, normals, layer_of, surf, x, yy, L, centre)
    return build(runs, normals, layer_of)


def _add_run(runs, normals, layer_of, surf, x, y, layer, centre):
    """One run on the surface at xy (mm, part frame) and its exact normals, moved to centre."""
    z, nn = surf(x, y, layer)
    runs.append(np.stack([x + centre[0], y + centre[1], z], axis=1))
    normals.append(nn)
    layer_of.append(layer)


def _layout(surf, size, layers, step_mm, spacing_mm, centre, outline):
    runs, normals, layer_of = [], [], []
    for L in range(layers):
        for inset in (0.5, 1.0):       # two perimeters
            if outline == "circle":
                r = size - inset
                th = np.arange(0.0, 2 * np.pi, step_mm / r)
                th = np.append(th, 2 * np.pi)
                x, y = r * np.cos(th), r * np.sin(th)
            else:
                h = size - inset
                edge = np.arange(-h, h, step_mm)
                x = np.concatenate([edge, np.full_like(edge, h), -edge, np.full_like(edge, -h),
                                    [-h]])
                y = np.concatenate([np.full_like(edge, -h), edge, np.full_like(edge, h), -edge,
                                    [-h]])
            _add_run(runs, normals, layer_of, surf, x, y, L, centre)
        inner = size - 1.5
        for j, y0 in enumerate(np.arange(-inner + spacing_mm / 2, inner, spacing_mm)):
            half = np.sqrt(max(inner ** 2 - y0 ** 2, 0.0)) if outline == "circle" else inner
            if half < 2 * step_mm:
                continue
            x = np.arange(-half, half + 1e-9, step_mm)
            if j % 2:
                x = x[::-1]
            y = np.full_like(x, y0)
            _add_run(runs, normals, layer_of, surf, x, y, L, centre)
    return build(runs, normals, layer_of)


def build(runs, normals, layer_of):
    """Toolpath with a travel row to each run's first point, then the run's extrusion rows.
    Returns (toolpath, normals namespace with rows/normal like planner.normals.Normals)."""
    xyz = [np.array([[0.0, 0.0, 50.0]])]
    ext = [np.array([False])]
    lay = [np.array([-1])]
    nrm = [np.full((1, 3), np.nan)]
    for pts, nn, L in zip(runs, normals, layer_of):
        xyz.append(pts)
        e = np.ones(len(pts), bool)
        e[0] = False                    # travel to the start point
        ext.append(e)
        lay.append(np.full(len(pts), L))
        nrm.append(nn)
    xyz = np.concatenate(xyz)
    ext = np.concatenate(ext)
    lay = np.concatenate(lay).astype(np.int32)
    nrm = np.concatenate(nrm)
    n = len(xyz)
    seg = np.zeros(n)
    seg[1:] = np.linalg.norm(np.diff(xyz, axis=0), axis=1)
    tp = Toolpath(xyz_mm=xyz, e_mm=np.where(ext, 0.033 * seg, 0.0),
                  feed_mm_s=np.where(ext, 30.0, 150.0), layer=lay,
                  role=np.where(ext, 4, 1).astype(np.int16), extrude=ext,
                  run=runs_from_extrude(ext), line=np.arange(1, n + 1, dtype=np.int64))
    rows = tp.extrusion_points()
    return tp, SimpleNamespace(rows=rows, normal=nrm[rows])
