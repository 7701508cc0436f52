"""A CAM-written curved part under one layer comment, with exact normals (the test oracle of
stacked passes).

NX writes the part of `prusaslicer_support_plus_nxcam_nonplanar.gcode` this way: all its curved
layers after one layer comment; per curved layer a raster whose rows are separate runs joined by
z-hop travels, then a contour loop on the flank, entered by a short lead-in that comes down from
the sheet's edge. Here every curved layer is the same sphere cap shifted up by `layer_mm` (a
CAM's constant-z offset), over a disc; the contours stack into a vertical cylinder a little
outside the raster and below the sheet's edge, so they stand next to the raster (their own
pass) and each loop rests on the loop beneath it.

Exact normals: a raster point's is the sphere's normal; a contour point's deposition direction
is vertical (a vertical wall of horizontal loops). Lead-in points have neither (they come down
the flank) and are flagged.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planner.toolpath import Toolpath, runs_from_extrude


@dataclass(frozen=True)
class CamStack:
    toolpath: Toolpath
    normal: np.ndarray      # (N, 3) exact unit normal per row (extrusion points)
    kind: np.ndarray        # (N,) 0 travel, 1 raster, 2 contour loop, 3 lead-in
    pass_index: np.ndarray  # (N,) pass the row belongs to: 2 k raster of layer k, 2 k + 1 its contour
    n_passes: int


def _height(x: np.ndarray, y: np.ndarray, sphere_mm: float) -> np.ndarray:
    return np.sqrt(sphere_mm**2 - x * x - y * y) - sphere_mm


def cam_stack(n_layers: int = 6, *, layer_mm: float = 0.3, sphere_mm: float = 40.0,
              disc_mm: float = 12.0, row_mm: float = 0.45, step_mm: float = 0.5,
              contour_gap_mm: float = 0.15, contour_drop_mm: float = 0.9, contour_step_mm: float = 1.0,
              lead_in_mm: float = 1.2, hop_mm: float = 0.4, base_z_mm: float = 5.0) -> CamStack:
    """The part described in the module text; coordinates rounded to 0.001 mm as a file holds
    them. The contour's seam turns by the golden angle from layer to layer, so every loop runs
    over the lead-ins of the loops beneath it."""
    pts, ext, kind, pas = [], [], [], []

    def add(p, e, k, pi):
        pts.append(np.atleast_2d(p))
        n = len(pts[-1])
        ext.append(np.full(n, e))
        kind.append(np.full(n, k))
        pas.append(np.full(n, pi))

    r_c = disc_mm + contour_gap_mm
    for k in range(n_layers):
        z0 = base_z_mm + k * layer_mm
        # rows and points fall elsewhere in XY from layer to layer (a CAM's raster follows each
        # layer's own outline), so the stacked passes' points lie over each other, not on
        phase = (0.618 * k) % 1.0
        ys = np.arange(-disc_mm + phase * row_mm, disc_mm, row_mm)
        for j, y in enumerate(ys):
            half = np.sqrt(disc_mm**2 - y * y)
            if 2 * half < 2 * step_mm:
                continue
            x = np.linspace(-half, half, int(np.ceil(2 * half / step_mm)) + 1)
            if j % 2:
                x = x[::-1]
            row = np.column_stack((x, np.full_like(x, y), z0 + _height(x, y, sphere_mm)))
            last = pts[-1][-1] if pts else row[0] + [0, 0, hop_mm]
            # z-hop travel: up, across, down onto the row's start (which starts the run)
            add([last + [0, 0, hop_mm], row[0] + [0, 0, hop_mm]], False, 0, 2 * k)
            add(row[0], False, 1, 2 * k)
            add(row[1:], True, 1, 2 * k)
        seam = k * np.radians(137.50776)
        z_loop = z0 + _height(r_c, 0.0, sphere_mm) - contour_drop_mm
        # lead-in: from the sheet's edge, along the flank and down onto the loop's start
        lead_ang = lead_in_mm / r_c
        a = np.linspace(seam - lead_ang, seam, 4)
        rad = np.linspace(disc_mm, r_c, 4)
        z_edge = z0 + _height(disc_mm, 0.0, sphere_mm)
        lead = np.column_stack((rad * np.cos(a), rad * np.sin(a), np.linspace(z_edge, z_loop, 4)))
        n_loop = int(np.ceil(2 * np.pi * r_c / contour_step_mm))
        b = seam + np.linspace(0.0, 2 * np.pi, n_loop + 1)[1:]
        loop = np.column_stack((r_c * np.cos(b), r_c * np.sin(b), np.full(n_loop, z_loop)))
        last = pts[-1][-1]
        add([last + [0, 0, hop_mm], lead[0] + [0, 0, hop_mm]], False, 0, 2 * k + 1)
        add(lead[0], False, 3, 2 * k + 1)
        add(lead[1:], True, 3, 2 * k + 1)
        add(loop, True, 2, 2 * k + 1)
    xyz = np.round(np.vstack(pts) + [100.0, 100.0, 0.0], 3) + 0.0
    extrude = np.concatenate(ext)
    kind_a = np.concatenate(kind)
    normal = np.zeros_like(xyz)
    normal[:, 2] = 1.0
    sheet = kind_a == 1
    x, y = xyz[sheet, 0] - 100.0, xyz[sheet, 1] - 100.0
    g = np.column_stack((x, y, np.sqrt(sphere_mm**2 - x * x - y * y)))
    normal[sheet] = g / np.linalg.norm(g, axis=1, keepdims=True)
    n = len(xyz)
    # one layer comment over the whole part (layer 0), as the CAM file has it
    tp = Toolpath(xyz_mm=xyz, e_mm=extrude * 0.02, feed_mm_s=np.where(extrude, 50.0, 150.0),
                  layer=np.zeros(n, np.int32), role=np.where(extrude, 4, 1).astype(np.int16),
                  extrude=extrude, run=runs_from_extrude(extrude), line=np.arange(1, n + 1))
    return CamStack(tp, normal, kind_a, np.concatenate(pas), 2 * n_layers)
