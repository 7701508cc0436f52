"""Analytic parts for the collision stage: a dome whose rim meets the bed, a bowl, a wall beside a
slope; each a Toolpath with exact normals, in the layout of tests/orient_parts.py."""
from __future__ import annotations

import numpy as np

from orient_parts import _add_run, _layout, build


def dome_on_bed(diameter: float = 80.0, R: float = 50.0, layers: int = 2, step_mm: float = 1.0,
                spacing_mm: float = 4.0):
    """A spherical cap of radius R whose rim (diameter) stands on the bed: the slope at the rim is
    asin(diameter / 2 R) (53 deg for the defaults), beyond a 40 deg tilt cone, right at z ~ 0."""
    a = diameter / 2
    rim = np.sqrt(R * R - a * a)

    def surf(x, y, layer):
        r2 = np.minimum(x * x + y * y, a * a)
        z = np.sqrt(R * R - r2) - rim + 0.3 + 0.3 * layer
        n = np.stack([x, y, np.sqrt(R * R - r2)], axis=-1) / R
        return z, n
    return _layout(surf, a, layers, step_mm, spacing_mm, (100.0, 100.0), outline="circle")


def bowl(radius: float = 30.0, R: float = 45.0, layers: int = 2, step_mm: float = 1.0,
         spacing_mm: float = 4.0):
    """The inside of a spherical bowl: the rim stands above the nozzle where it prints the floor."""
    def surf(x, y, layer):
        r2 = np.minimum(x * x + y * y, radius * radius)
        z = R - np.sqrt(R * R - r2) + 0.3 + 0.3 * layer
        n = np.stack([-x, -y, np.sqrt(R * R - r2)], axis=-1) / R
        return z, n
    return _layout(surf, radius, layers, step_mm, spacing_mm, (100.0, 100.0), outline="circle")


def wall_beside_slope(height: float = 30.0, layers: int = 2, step_mm: float = 1.0):
    """A vertical wall (printed first, x = 0, 'height' tall) and then a 35 deg slope right beside
    it: a tool leaning toward the wall meets it."""
    runs, normals, layer_of = [], [], []
    ys = np.arange(-20.0, 20.0 + 1e-9, step_mm)
    for k, z in enumerate(np.arange(0.3, height, 0.3)):
        y = ys if k % 2 == 0 else ys[::-1]
        _add_run(runs, normals, layer_of,
                 lambda x, yy, L: (np.full_like(x, z), np.tile([0.0, 0.0, 1.0], (len(x), 1))),
                 np.zeros_like(y), y, 0, (100.0, 100.0))
    slope = np.radians(35.0)
    for L in range(layers):
        for j, x0 in enumerate(np.arange(2.0, 30.0, 2.0)):
            y = ys if j % 2 == 0 else ys[::-1]

            def surf(x, yy, layer, x0=x0):
                z = 0.3 + 0.3 * L + (x - 2.0) * np.tan(slope)
                n = np.tile([-np.sin(slope), 0.0, np.cos(slope)], (len(x), 1))
                return z, n
            _add_run(runs, normals, layer_of, surf, np.full_like(y, x0), y, 1 + L,
                     (100.0, 100.0))
    return build(runs, normals, layer_of)



def channel_beside_post(tilt_deg: float = 20.0, channel_mm: float = 20.0, post_x: float = 36.0,
                        end_x: float = 46.0, step_mm: float = 1.0):
    """A line printed last on the bed between two walls 31 mm apart (printed first, 25 mm tall,
    `channel_mm` long), then out of the channel past a post on one side. Its normals lean
    `tilt_deg` toward one wall: tilted so, the heat sink (radius 15 mm, 15 mm up) is in that
    wall; upright it passes 0.5 mm from each (no orientation keeps 1 mm); past the channel the
    tilted tool passes the post, an upright one meets it."""
    runs, normals, layer_of = [], [], []
    xs = np.arange(0.0, channel_mm + 1e-9, step_mm)
    px = np.arange(post_x, post_x + 4.0 + 1e-9, step_mm)
    for k in range(84):
        def flat(x, yy, L, z=0.3 + 0.3 * k):
            return np.full_like(x, z), np.tile([0.0, 0.0, 1.0], (len(x), 1))
        for x, y0 in ((xs, -15.5), (xs[::-1], 15.5), (px, 12.0)):
            _add_run(runs, normals, layer_of, flat, x, np.full_like(x, y0), 0, (100.0, 100.0))
    t = np.radians(tilt_deg)

    def leaning(x, yy, L):
        return np.full_like(x, 0.3), np.tile([0.0, -np.sin(t), np.cos(t)], (len(x), 1))
    x = np.arange(-5.0, end_x + 1e-9, step_mm)
    _add_run(runs, normals, layer_of, leaning, x, np.zeros_like(x), 1, (100.0, 100.0))
    return build(runs, normals, layer_of)
