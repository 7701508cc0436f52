"""Synthetic spiral vases with exact deposition directions (the walls' test oracle).

A vase is a few planar bottom layers (two perimeters and raster infill on a disc), then one
continuous spiral wall: the nozzle climbs one layer per turn while it extrudes, as a slicer's
vase mode (spiralize) writes it. Shapes of the wall, with the height H climbing from the bottom's
top z0 by one layer per turn (angle theta along the spiral):

- straight: a cylinder of radius R;
- flared: the radius grows with H at `flare_deg` from vertical (an overhang leaning out);
- wavy: a cylinder whose layers rise and fall along the path, z = H + A (H - z0) / height
  sin(k theta): flat at the bottom, a wavy rim of amplitude A at the top.

The exact deposition direction at a wall point is, on the wall surface P(theta, H), the direction
across the layers (dP/dH) made perpendicular to the path tangent dP/dtheta + dP/dH L / (2 pi):
it lies in the wall, is perpendicular to the bead, and points away from the turn beneath. The
bottom layers' is (0, 0, 1).

`layers="turns"` writes a layer-change comment at every turn (as slicers' vase modes do),
`layers="one"` one for the whole spiral (as a script that writes a spiral does).
"""
from __future__ import annotations

import numpy as np

from .synth import INFILL, PERIMETER, SynthPart, _chain, _circle, _raster, _subdivide, _Writer, write_part

VASES = ("straight", "flared", "wavy")


def _wall(shape: str, theta: np.ndarray, h: np.ndarray, *, radius_mm: float, z0: float,
          height_mm: float, flare_deg: float, wave_mm: float, waves: int):
    """Points P(theta, H) of the wall and the partial derivatives dP/dtheta, dP/dH."""
    tan_f = np.tan(np.radians(flare_deg)) if shape == "flared" else 0.0
    amp = wave_mm / height_mm if shape == "wavy" else 0.0
    r = radius_mm + tan_f * (h - z0)
    c, s = np.cos(theta), np.sin(theta)
    wave = np.sin(waves * theta)
    z = h + amp * (h - z0) * wave
    p = np.column_stack((r * c, r * s, z))
    p_t = np.column_stack((-r * s, r * c, amp * (h - z0) * waves * np.cos(waves * theta)))
    p_h = np.column_stack((tan_f * c, tan_f * s, 1.0 + amp * wave))
    return p, p_t, p_h


def make_vase(shape: str = "straight", *, radius_mm: float = 15.0, height_mm: float = 20.0,
              layer_mm: float = 0.3, raster_mm: float = 0.45, step_mm: float = 0.5,
              n_bottom: int = 3, flare_deg: float = 20.0, wave_mm: float = 1.5, waves: int = 5,
              layers: str = "turns", centre_mm: tuple[float, float] = (100.0, 100.0)) -> SynthPart:
    """Generate a spiral vase (see the module text); coordinates rounded to 0.001 mm as written."""
    if shape not in VASES:
        raise ValueError(f"unknown vase {shape!r} (one of {', '.join(VASES)})")
    if layers not in ("turns", "one"):
        raise ValueError(f"unknown layer marking {layers!r} (turns or one)")
    w = float(raster_mm)
    e_per_mm = w * layer_mm / (np.pi * 0.875**2)
    wr = _Writer(centre_mm[0], centre_mm[1], e_per_mm)
    wr.header(f"vase={shape} radius={radius_mm:g}mm height={height_mm:g}mm layers={layers}")

    def dist(x, y, s):
        return radius_mm - np.hypot(x, y)

    for k in range(n_bottom):
        z = (k + 1) * layer_mm
        wr.new_layer(k, z)
        for j in range(2):
            lp = _circle(radius_mm - j * w, step_mm)
            lp = _subdivide(np.vstack((lp, lp[:1])), 1e9)
            wr.path(np.column_stack((lp, np.full(len(lp), z))), PERIMETER, False)
        for p in _chain(_raster(dist, 1.5 * w, 2 * radius_mm, w, k % 2 == 0, None), 2.5 * w):
            wr.path(np.column_stack((p, np.full(len(p), z))), INFILL, False)
    z0 = n_bottom * layer_mm
    turns = height_mm / layer_mm
    d_theta = step_mm / radius_mm
    theta = np.arange(0.0, 2 * np.pi * turns + 1e-9, d_theta)
    h = z0 + layer_mm * theta / (2 * np.pi)
    geo = dict(radius_mm=radius_mm, z0=z0, height_mm=height_mm, flare_deg=flare_deg,
               wave_mm=wave_mm, waves=waves)
    p, p_t, p_h = _wall(shape, theta, h, **geo)
    tangent = p_t + p_h * (layer_mm / (2 * np.pi))
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    across = p_h - np.sum(p_h * tangent, axis=1)[:, None] * tangent
    exact = across / np.linalg.norm(across, axis=1, keepdims=True)
    turn = np.floor(theta / (2 * np.pi) + 1e-9).astype(np.int64)

    wr.new_layer(n_bottom, float(np.round(p[0, 2], 3)))
    n_before = len(wr.lines)
    wr.path(p, PERIMETER, True)
    if layers == "turns":
        # one layer per turn: a layer-change comment where each turn begins, and the rows' layers
        ext_lines = wr.lines[len(wr.lines) - (len(p) - 1):]
        head = wr.lines[n_before:len(wr.lines) - (len(p) - 1)]
        out = []
        for i, line in enumerate(ext_lines, start=1):
            if turn[i] != turn[i - 1]:
                out.append(f"; move to next layer ({n_bottom + int(turn[i])})")
            out.append(line)
        wr.lines[n_before:] = head + out
        xyz_r, ext_r, role_r, feed_r, e_r, lay_r = wr.rows[-1]
        wr.rows[-1] = (xyz_r, ext_r, role_r, feed_r, e_r, (n_bottom + turn[1:]).astype(np.int32))
        wr.layer = n_bottom + int(turn[-1])
    wr.footer()

    xyz, ext, role, feed, e, lay = (np.concatenate(c) for c in zip(*wr.rows))
    n_layers = int(lay.max()) + 1
    normal = np.zeros_like(xyz)
    normal[:, 2] = 1.0
    # the spiral is the last path: its first point (a travel end) and its extrusions end the rows
    spiral_rows = np.arange(len(xyz) - len(p), len(xyz))
    normal[spiral_rows] = exact
    local = xyz - np.array([centre_mm[0], centre_mm[1], 0.0])
    outline_mm = radius_mm - np.hypot(local[:, 0], local[:, 1])
    # on the wall, "outline" is the band near its ends: the first and last millimetre of height
    outline_mm[spiral_rows] = np.minimum(h - z0, z0 + height_mm - h)
    nonplanar_layer = np.arange(n_layers) >= n_bottom
    info = {"layers": n_layers, "nonplanar_layers": int(nonplanar_layer.sum()), "extrusion_points": None,
            "z_max_mm": float(xyz[:, 2].max())}
    part = SynthPart(gcode="\n".join(wr.lines), xyz_mm=xyz, extrude=ext, layer=lay, role=role,
                     feed_mm_s=feed, e_mm=e, normal=normal, outline_mm=outline_mm,
                     nonplanar_layer=nonplanar_layer, surface=f"vase {shape}", outline=layers,
                     size_mm=2 * radius_mm, centre_mm=tuple(centre_mm), info=info)
    info["extrusion_points"] = int(len(part.points()))
    return part


def write_vase(path, shape: str = "straight", *, normals_csv=None, **kw) -> str:
    """Write a vase's G-code (and optionally its exact deposition directions); one-line summary."""
    part = make_vase(shape, **kw)
    write_part(part, path, normals_csv)
    i = part.info
    return (f"{shape} spiral vase, radius {part.size_mm / 2:g} mm: {i['layers']} layers "
            f"({i['nonplanar_layers']} in the spiral), {i['extrusion_points']:,} extrusion points, "
            f"z max {i['z_max_mm']:.2f} mm")
