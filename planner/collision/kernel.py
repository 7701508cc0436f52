"""Compiled inner loop of the clearance to the part (numba): for every pose and shape, the blocks
and cells of the bead grid its box (grown by the best distance so far) reaches are visited; a
block or cell whose lower bound (the shape's signed distance at the centre of its balls' box,
less that box's reach) is not under the best so far is skipped, and so is everything printed
after the pose's row. What is left is the exact signed distance of the shape at each ball centre
less the ball radius.

Shapes come as arrays: kind (SHAPE_KIND), size (3,), position (3,) and rotation (3, 3) in the
TCP frame. The loops are per pose in compiled code; nothing here allocates per pose.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

SHAPE_KIND = {"box": 0, "cylinder": 1, "cone": 2, "sphere": 3, "capsule": 4}


@njit(cache=True, error_model="numpy")
def _sdf(kind, s0, s1, s2, x, y, z):
    """Signed distance of a point in the shape's own frame (see shapes.signed_distance)."""
    if kind == 0:
        qx = abs(x) - s0 / 2
        qy = abs(y) - s1 / 2
        qz = abs(z) - s2 / 2
        out = math.sqrt(max(qx, 0.0) ** 2 + max(qy, 0.0) ** 2 + max(qz, 0.0) ** 2)
        return out + min(max(qx, max(qy, qz)), 0.0)
    if kind == 1:
        dr = math.hypot(x, y) - s0
        dz = abs(z + s1 / 2) - s1 / 2
        return min(max(dr, dz), 0.0) + math.hypot(max(dr, 0.0), max(dz, 0.0))
    if kind == 2:
        r0, r1, length = s0, s1, s2
        rho = math.hypot(x, y)
        a = -z
        e_r = r1 - r0
        t = ((rho - r0) * e_r + a * length) / (e_r * e_r + length * length)
        t = min(max(t, 0.0), 1.0)
        d = math.hypot(rho - (r0 + t * e_r), a - t * length)
        d = min(d, math.hypot(max(rho - r0, 0.0), a))
        d = min(d, math.hypot(max(rho - r1, 0.0), a - length))
        if 0.0 < a < length and rho < r0 + e_r * (a / length):
            return -d
        return d
    if kind == 3:
        return math.sqrt(x * x + y * y + z * z) - s0
    zc = min(max(z, -s1), 0.0)
    return math.sqrt(x * x + y * y + (z - zc) ** 2) - s0


@njit(cache=True, error_model="numpy")
def _place(t, R, k, pos, rot, pw, Rw):
    """The shape of pose k in the world: x_world = pw + Rw x_shape."""
    for i in range(3):
        pw[i] = t[k, i] + R[k, i, 0] * pos[0] + R[k, i, 1] * pos[1] + R[k, i, 2] * pos[2]
        for j in range(3):
            Rw[i, j] = R[k, i, 0] * rot[0, j] + R[k, i, 1] * rot[1, j] + R[k, i, 2] * rot[2, j]


@njit(cache=True, error_model="numpy")
def _sdf_world(kind, s0, s1, s2, pw, Rw, x, y, z):
    dx, dy, dz = x - pw[0], y - pw[1], z - pw[2]
    return _sdf(kind, s0, s1, s2, Rw[0, 0] * dx + Rw[1, 0] * dy + Rw[2, 0] * dz,
                Rw[0, 1] * dx + Rw[1, 1] * dy + Rw[2, 1] * dz,
                Rw[0, 2] * dx + Rw[1, 2] * dy + Rw[2, 2] * dz)


@njit(cache=True, inline="always", error_model="numpy")
def _far(kind, s0, s1, s2, cz, hx, hy, hz, pw, Rw, centre, half, radius, reach, best):
    """Whether every ball of a box of balls (centres within centre +- half, radii <= radius) is
    at least `best` from the shape: first the shape's own box along each of its axes (the balls'
    box seen along that axis), then the exact distance at the centre less the half diagonal."""
    dx, dy, dz = centre[0] - pw[0], centre[1] - pw[1], centre[2] - pw[2]
    lim = best + radius
    lz = Rw[0, 2] * dx + Rw[1, 2] * dy + Rw[2, 2] * dz
    ez = abs(Rw[0, 2]) * half[0] + abs(Rw[1, 2]) * half[1] + abs(Rw[2, 2]) * half[2]
    if abs(lz - cz) - hz - ez >= lim:
        return True
    lx = Rw[0, 0] * dx + Rw[1, 0] * dy + Rw[2, 0] * dz
    ex = abs(Rw[0, 0]) * half[0] + abs(Rw[1, 0]) * half[1] + abs(Rw[2, 0]) * half[2]
    if abs(lx) - hx - ex >= lim:
        return True
    ly = Rw[0, 1] * dx + Rw[1, 1] * dy + Rw[2, 1] * dz
    ey = abs(Rw[0, 1]) * half[0] + abs(Rw[1, 1]) * half[1] + abs(Rw[2, 1]) * half[2]
    if abs(ly) - hy - ey >= lim:
        return True
    return _sdf(kind, s0, s1, s2, lx, ly, lz) - reach >= best


@njit(cache=True, error_model="numpy")
def _local_box(kind, s):
    """Centre z and half extents of the shape's own bounding box (x, y centred on 0)."""
    if kind == 0:
        return 0.0, s[0] / 2, s[1] / 2, s[2] / 2
    if kind == 3:
        return 0.0, s[0], s[0], s[0]
    if kind == 1:
        return -s[1] / 2, s[0], s[0], s[1] / 2
    if kind == 2:
        r = max(s[0], s[1])
        return -s[2] / 2, r, r, s[2] / 2
    return -s[1] / 2, s[0], s[0], s[1] / 2 + s[0]


@njit(cache=True, error_model="numpy")
def part_clearance(t, R, up_to_row, use_printing, best_in,
                   kind_p, size_p, pos_p, rot_p, name_p,
                   kind_w, size_w, pos_w, rot_w, name_w,
                   origin, g, dims, block, start, bxyz, brad, brow, blayer,
                   cell_first, cell_centre, cell_half, cell_radius, cell_reach,
                   block_first, block_centre, block_half, block_radius, block_reach,
                   rho_max, tol, best, shape_out, layer_out):
    """Lower best (K,) (initialised by the caller: the cap or the bed) to the distance to the part
    where that is nearer; shape_out / layer_out say what. Shapes are taken in the order given.
    Whatever is less than `tol` nearer than the best so far is not looked at: the result is within
    tol of the exact distance (many beads under the nozzle are all at nearly the same distance;
    telling them apart costs time and changes nothing)."""
    K = t.shape[0]
    ny, nz = dims[1], dims[2]
    bny, bnz = ny // block, nz // block
    Rw = np.empty((3, 3))
    pw = np.empty(3)
    lo_c = np.empty(3, np.int64)
    hi_c = np.empty(3, np.int64)
    warm_q, warm_s, warm_set = -1, -1, False     # the previous pose's nearest ball and shape
    for k in range(K):
        r = up_to_row[k]
        b_best = best_in[k]
        if use_printing[k]:
            kind, size, pos, rot, name = kind_p, size_p, pos_p, rot_p, name_p
        else:
            kind, size, pos, rot, name = kind_w, size_w, pos_w, rot_w, name_w
        hit_q, hit_s = -1, -1
        # neighbouring poses are near each other: the last nearest ball, measured first, sets a
        # tight bound for the walk (found again there, it is not counted twice)
        if warm_q >= 0 and warm_set == use_printing[k] and brow[warm_q] <= r:
            s = warm_s
            _place(t, R, k, pos[s], rot[s], pw, Rw)
            d = _sdf_world(kind[s], size[s, 0], size[s, 1], size[s, 2], pw, Rw,
                           bxyz[warm_q, 0], bxyz[warm_q, 1], bxyz[warm_q, 2]) - brad[warm_q]
            if d < b_best:
                b_best = d
                hit_q, hit_s = warm_q, s
        for s in range(kind.shape[0]):
            _place(t, R, k, pos[s], rot[s], pw, Rw)
            cz, hx, hy, hz = _local_box(kind[s], size[s])
            s0, s1, s2 = size[s, 0], size[s, 1], size[s, 2]
            grow = b_best + rho_max
            empty = False
            for i in range(3):
                c = pw[i] + Rw[i, 2] * cz
                h = abs(Rw[i, 0]) * hx + abs(Rw[i, 1]) * hy + abs(Rw[i, 2]) * hz + grow
                a = int(math.floor((c - h - origin[i]) / g[i]))
                b = int(math.floor((c + h - origin[i]) / g[i]))
                n = dims[i]
                a = max(a, 0)
                b = min(b, n - 1)
                if a > b:
                    empty = True
                lo_c[i] = a
                hi_c[i] = b
            if empty:
                continue
            for bi in range(lo_c[0] // block, hi_c[0] // block + 1):
                for bj in range(lo_c[1] // block, hi_c[1] // block + 1):
                    for bk in range(lo_c[2] // block, hi_c[2] // block + 1):
                        bb = (bi * bny + bj) * bnz + bk
                        if block_first[bb] > r:
                            continue
                        if _far(kind[s], s0, s1, s2, cz, hx, hy, hz, pw, Rw, block_centre[bb],
                                block_half[bb], block_radius[bb], block_reach[bb], b_best - tol):
                            continue
                        for ci in range(max(bi * block, lo_c[0]), min(bi * block + block, hi_c[0] + 1)):
                            for cj in range(max(bj * block, lo_c[1]),
                                            min(bj * block + block, hi_c[1] + 1)):
                                base = (ci * ny + cj) * nz
                                for ck in range(max(bk * block, lo_c[2]),
                                                min(bk * block + block, hi_c[2] + 1)):
                                    c = base + ck
                                    if cell_first[c] > r:
                                        continue
                                    if _far(kind[s], s0, s1, s2, cz, hx, hy, hz, pw, Rw,
                                            cell_centre[c], cell_half[c], cell_radius[c],
                                            cell_reach[c], b_best - tol):
                                        continue
                                    for q in range(start[c], start[c + 1]):
                                        if brow[q] > r:
                                            break
                                        dx = bxyz[q, 0] - pw[0]
                                        dy = bxyz[q, 1] - pw[1]
                                        dz = bxyz[q, 2] - pw[2]
                                        # the shape's own box bounds its distance from below;
                                        # along the shape's axis first (under the nozzle)
                                        lim = b_best - tol + brad[q]
                                        lz = Rw[0, 2] * dx + Rw[1, 2] * dy + Rw[2, 2] * dz
                                        if abs(lz - cz) - hz >= lim:
                                            continue
                                        lx = Rw[0, 0] * dx + Rw[1, 0] * dy + Rw[2, 0] * dz
                                        if abs(lx) - hx >= lim:
                                            continue
                                        ly = Rw[0, 1] * dx + Rw[1, 1] * dy + Rw[2, 1] * dz
                                        if abs(ly) - hy >= lim:
                                            continue
                                        d = _sdf(kind[s], s0, s1, s2, lx, ly, lz) - brad[q]
                                        if d < b_best:
                                            b_best = d
                                            hit_q, hit_s = q, s
        best[k] = b_best
        if hit_q >= 0:
            shape_out[k] = name[hit_s]
            layer_out[k] = blayer[hit_q]
            warm_q, warm_s, warm_set = hit_q, hit_s, use_printing[k]
