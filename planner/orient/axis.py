"""Axis stage of the orientation planner: the tool z axis per point, in the wobj frame.

The wanted axis is d* = -n. Axes are handled as a *tilt vector* p = tilt * (cos az, sin az): the
azimuthal-equidistant chart around -wobj z. In that chart the tilt cone is the disc |p| <= max_tilt
(convex), clipping is a radial projection, and smoothing is linear. The smoother solves, per
extrusion run, the discretised functional
    int |p - p0|^2 ds + L^2 int |dp/ds|^2 ds + C^4 int |d2p/ds2|^2 ds
in one banded solve for all runs, decoupled at run borders. The first-order term alone gives a
tridiagonal M-matrix whose solution is a convex combination of the p0 (it never leaves a convex set
holding them). The curvature term (C > 0) evens out the rate at which the axis turns, which is what
the wrist has to accelerate through at speed; it can overshoot a little where the wanted axis
bends sharply, so the result is projected back into the cone afterwards.
"""
from __future__ import annotations

import numpy as np
from scipy.linalg import solve_banded

from .runs import arc_steps_mm

DOWN = np.array([0.0, 0.0, -1.0])


def tilt_vector(axis: np.ndarray) -> np.ndarray:
    """(N,3) unit axes -> (N,2) tilt vectors (rad); tilt = angle between axis and -z."""
    a = np.asarray(axis, float)
    tilt = np.arccos(np.clip(-a[:, 2], -1.0, 1.0))
    h = np.hypot(a[:, 0], a[:, 1])
    safe = h > 1e-15
    ux = np.where(safe, a[:, 0] / np.where(safe, h, 1.0), 1.0)
    uy = np.where(safe, a[:, 1] / np.where(safe, h, 1.0), 0.0)
    return np.stack([tilt * ux, tilt * uy], axis=1)


def axis_from_tilt_vector(p: np.ndarray) -> np.ndarray:
    """(N,2) tilt vectors -> (N,3) unit axes."""
    p = np.asarray(p, float)
    t = np.hypot(p[:, 0], p[:, 1])
    s = np.sin(t)
    safe = t > 1e-15
    f = np.where(safe, s / np.where(safe, t, 1.0), 1.0)
    return np.stack([p[:, 0] * f, p[:, 1] * f, -np.cos(t)], axis=1)


def tilt_deg(axis: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip(-np.asarray(axis)[:, 2], -1.0, 1.0)))


def clip_tilt_vector(p: np.ndarray, max_tilt_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """Radial projection into the disc; returns (clipped p, mask of points that were outside)."""
    t = np.hypot(p[:, 0], p[:, 1])
    out = t > max_tilt_rad
    scale = np.where(out, max_tilt_rad / np.where(out, t, 1.0), 1.0)
    return p * scale[:, None], out


def _energy_bands(ds_mm: np.ndarray, group: np.ndarray, length_mm: float,
                  weight: np.ndarray | None, min_step_mm: float,
                  curve_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Banded matrix (solve_banded layout, bands +2 .. -2) of the smoothing energy and the point
    weights w: the energy of x is x^T M x - 2 (w v)^T x + const (see smooth_along_runs)."""
    n = len(ds_mm)
    same = np.zeros(n, bool)
    same[1:] = group[1:] == group[:-1]
    step = np.maximum(ds_mm, min_step_mm)
    c = np.where(same, max(length_mm, 0.0) ** 2 / step, 0.0)  # coupling of edge (i-1, i), c[0] = 0
    w = np.zeros(n)
    half = 0.5 * np.where(same, step, 0.0)
    w += half
    w[:-1] += half[1:]
    w = np.maximum(w, min_step_mm)                       # isolated points keep their value
    if weight is not None:
        w = w * weight
    cn = np.zeros(n)
    cn[:-1] = c[1:]                                      # coupling to the next point
    ab = np.zeros((5, n))
    ab[1, 1:] = -c[1:]
    ab[2] = w + c + cn
    ab[3, :-1] = -c[1:]
    if curve_mm > 0 and n > 2:
        # divided second difference at interior point i: a x_{i-1} + b x_i + e x_{i+1}, on the
        # true steps: a step floored coarser would make the term ask for a turn across a
        # micro-segment as if it were that long (the fork writes 6 um moves), and the joints
        # would then have to turn within microns
        h = np.maximum(ds_mm, min_step_mm)
        inner = np.zeros(n, bool)
        inner[1:-1] = same[1:-1] & same[2:]
        h0 = h
        h1 = np.zeros(n)
        h1[:-1] = h[1:]
        hm = np.where(inner, 0.5 * (h0 + h1), 1.0)
        a = np.where(inner, 1.0 / (h0 * hm), 0.0)
        e = np.where(inner, 1.0 / (np.where(inner, h1, 1.0) * hm), 0.0)
        b = -(a + e)
        r = np.where(inner, curve_mm ** 4 * hm, 0.0)
        # r (a, b, e)^T (a, b, e) added at rows/cols (i-1, i, i+1)
        ra, rb, re_ = r * a, r * b, r * e
        ab[2, :-1] += (ra * a)[1:]
        ab[2] += rb * b
        ab[2, 1:] += (re_ * e)[:-1]
        up1 = np.zeros(n)                                # M[j, j+1]
        up1[:-1] += (ra * b)[1:]
        up1 += rb * e
        up2 = np.zeros(n)                                # M[j, j+2]
        up2[:-1] += (ra * e)[1:]
        ab[1, 1:] += up1[:-1]
        ab[3, :-1] += up1[:-1]
        ab[0, 2:] += up2[:-2]
        ab[4, :-2] += up2[:-2]
    return ab, w


def smooth_along_runs(values: np.ndarray, ds_mm: np.ndarray, group: np.ndarray,
                      length_mm: float, weight: np.ndarray | None = None,
                      min_step_mm: float = 1e-3, curve_mm: float = 0.0) -> np.ndarray:
    """Minimise  sum_i w_i |x_i - v_i|^2 + L^2 sum_edges |x_i - x_{i-1}|^2 / ds
                 + C^4 sum_interior |x''_i|^2 h_i  per group.

    w_i is the arc length a point stands for (half its two steps), so the result does not depend on
    how densely the slicer sampled the path. The curvature term (C = curve_mm, x'' the divided
    second difference, h_i the half sum of its two steps) penalises changes of the rate dx/ds: it
    keeps a steady turn as it is and removes the wobble that the robot's wrist would have to
    accelerate through; without it (C = 0) the result is a convex combination of the values.
    `values` (N,k); one banded solve for all groups.
    """
    v = np.asarray(values, float)
    n = len(v)
    if n == 0 or (length_mm <= 0 and curve_mm <= 0):
        return v.copy()
    ab, w = _energy_bands(ds_mm, group, length_mm, weight, min_step_mm, curve_mm)
    rhs = v * w[:, None] if v.ndim == 2 else v * w
    return solve_banded((2, 2), ab, rhs, check_finite=False)


def _bands_to_sparse(ab: np.ndarray, rows: np.ndarray):
    from scipy import sparse
    n = ab.shape[1]
    diags = {d: ab[2 - d] for d in (-2, -1, 0, 1, 2)}   # M[i, i + d] stored at column i + d
    data = np.stack([diags[d] for d in (-2, -1, 0, 1, 2)])
    M = sparse.dia_matrix((data, [-2, -1, 0, 1, 2]), shape=(n, n)).tocsr()
    return M[rows][:, rows]


def cone_qp(M, b: np.ndarray, tmax: float, fixed: np.ndarray, fixed_p: np.ndarray,
            max_rounds: int = 8) -> tuple[np.ndarray, int]:
    """min x^T M x - 2 b^T x over tilt vectors x (m,2) with x_i = fixed_p_i where `fixed` and
    |x_i| <= tmax elsewhere, by OSQP.

    The disc is a cone and OSQP takes linear constraints: each point that leaves the disc gets
    the tangent half-plane at its own azimuth (u_i . x_i <= tmax), moved to where the solution
    sits until no point is outside (cutting planes: a handful of warm-started solves).
    Returns (x, solves)."""
    import osqp
    from scipy import sparse
    m = M.shape[0]
    P = sparse.triu(sparse.block_diag((M, M)), format="csc") * 2.0
    q = -2.0 * np.concatenate((b[:, 0], b[:, 1]))
    fi = np.flatnonzero(fixed)
    eq = sparse.csc_matrix((np.ones(2 * fi.size), (np.arange(2 * fi.size),
                                                   np.concatenate((fi, fi + m)))),
                           shape=(2 * fi.size, 2 * m))
    eq_v = np.concatenate((fixed_p[fi, 0], fixed_p[fi, 1]))
    active = np.zeros(m, bool)
    az = np.zeros(m)
    x = None
    solves = 0
    for _ in range(max_rounds):
        idx = np.flatnonzero(active)
        k = idx.size
        cut = sparse.csc_matrix((np.concatenate((np.cos(az[idx]), np.sin(az[idx]))),
                                 (np.tile(np.arange(k), 2), np.concatenate((idx, idx + m)))),
                                shape=(k, 2 * m))
        A = sparse.vstack((eq, cut), format="csc")
        lo = np.concatenate((eq_v, np.full(k, -np.inf)))
        hi = np.concatenate((eq_v, np.full(k, tmax)))
        solver = osqp.OSQP()
        solver.setup(P, q, A, lo, hi, verbose=False, eps_abs=1e-10, eps_rel=1e-10,
                     max_iter=50000, polishing=False)
        if x is not None:
            solver.warm_start(x=x)
        res = solver.solve(raise_error=False)
        solves += 1
        x = np.asarray(res.x, float)
        if not np.all(np.isfinite(x)):       # never expected on this convex QP; stay safe
            raise RuntimeError(f"OSQP failed on the tilt-cone QP: {res.info.status}")
        r = np.hypot(x[:m], x[m:])
        over = (r > tmax * (1 + 1e-7)) & ~fixed
        if not over.any():
            break
        # a cut moves to the azimuth where its point now presses on the disc
        new = over | active
        az[new] = np.where(r[new] > 0.5 * tmax, np.arctan2(x[m:], x[:m])[new], az[new])
        active = new
    return np.stack((x[:m], x[m:]), axis=1), solves


_DEV_ROUNDS = 6      # reweighting rounds of the deviation bound
_DEV_GAIN = 8.0      # weight growth per round of a point beyond it


def plan_axes(normal: np.ndarray, xyz_mm: np.ndarray, group: np.ndarray, max_tilt_deg: float,
              smooth_mm: float, curve_mm: float = 0.0,
              max_dev_deg: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Tool axis per point: d* clipped to the cone and smoothed along each run, inside the cone.

    The first banded solve smooths the clipped wanted tilt vectors, which gives every point
    whose d* is outside the cone a smooth azimuth. Those points are then held on the cone
    boundary at that azimuth, and the rest is smoothed against them: the axis reaches the
    boundary over a smoothing length rather than in one step, even next to an isolated outlier.
    Without the curvature term that is one more banded solve whose result is a convex combination
    of points of the disc. The curvature term can overshoot where the wanted axis bends sharply;
    the runs where it does are solved as a sparse QP with the cone as a hard constraint
    (cone_qp, OSQP) rather than projected back after smoothing, which would put a kink there.
    Returns (axis (N,3), mask of points whose d* is outside the cone)."""
    tmax = np.radians(max_tilt_deg)
    p0, clipped = clip_tilt_vector(tilt_vector(-np.asarray(normal, float)), tmax)
    if (smooth_mm <= 0 and curve_mm <= 0) or len(p0) == 0:
        return axis_from_tilt_vector(p0), clipped
    ds = arc_steps_mm(xyz_mm, group)
    p1 = smooth_along_runs(p0, ds, group, smooth_mm, curve_mm=curve_mm)
    target = p0.copy()
    r1 = np.hypot(p1[:, 0], p1[:, 1])
    keep_az = clipped & (r1 > 1e-9)
    target[keep_az] = p1[keep_az] * (tmax / r1[keep_az])[:, None]
    weight = np.where(clipped, 1e9, 1.0)
    p = smooth_along_runs(target, ds, group, smooth_mm, weight=weight, curve_mm=curve_mm)
    if max_dev_deg > 0:
        # where the smoothing strays further than max_dev_deg from the wanted axis (a direction
        # that turns fast along the path: a 5-axis file's own tool vectors), those points weigh
        # more and the runs are solved again: the axis follows the turn within the bound instead
        # of cutting it over a smoothing length
        cos_dev = np.cos(np.radians(max_dev_deg))
        want = axis_from_tilt_vector(target)
        for _ in range(_DEV_ROUNDS):
            far = np.sum(axis_from_tilt_vector(p) * want, axis=1) < cos_dev
            if not far.any():
                break
            weight = np.where(far, weight * _DEV_GAIN, weight)
            p = smooth_along_runs(target, ds, group, smooth_mm, weight=weight, curve_mm=curve_mm)
    r = np.hypot(p[:, 0], p[:, 1])
    over = (r > tmax * (1 + 1e-9)) & ~clipped
    if over.any():
        rows = np.flatnonzero(np.isin(group, np.unique(group[over])))
        ab, w = _energy_bands(ds, group, smooth_mm, None, 1e-3, curve_mm)
        p[rows], _ = cone_qp(_bands_to_sparse(ab, rows), p0[rows] * w[rows, None], tmax,
                             clipped[rows], target[rows])
    p, _ = clip_tilt_vector(p, tmax)                     # solver tolerance
    r = np.hypot(p[:, 0], p[:, 1])
    on = clipped & (r > 1e-12)
    p[on] *= (tmax / r[on])[:, None]                     # exactly on the boundary
    return axis_from_tilt_vector(p), clipped


def seed_axes_rotation(normal: np.ndarray) -> np.ndarray:
    """The seed's tool rotation (REFERENCE.md 1): tool pointing down, then one rotation about wobj x
    by angle(z, n) with the sign of (z x n).x. Returns (N,3,3) tool rotations in the wobj frame."""
    n = np.asarray(normal, float)
    ang = np.arccos(np.clip(n[:, 2], -1.0, 1.0))
    sx = -n[:, 1]                                        # (z x n).x = -n_y
    phi = np.where(sx < 0, -ang, ang)
    c, s = np.cos(phi), np.sin(phi)
    R = np.zeros((len(n), 3, 3))
    # Rx(phi) @ diag(1, -1, -1)
    R[:, 0, 0] = 1.0
    R[:, 1, 1] = -c
    R[:, 1, 2] = s
    R[:, 2, 1] = -s
    R[:, 2, 2] = -c
    return R


def tool_rotation(axis: np.ndarray, spin: np.ndarray) -> np.ndarray:
    """Tool rotations (N,3,3) in the wobj frame with tool z = axis and spin about it.

    spin = 0 is the tool pointing down with x along wobj x (diag(1,-1,-1)) carried to `axis` by the
    shortest rotation from -z; that frame is smooth over the whole tilt cone (singular only at +z).
    Broadcasts: axis (N,3) with spin (N,) or (N,K) -> (N,3,3) or (N,K,3,3).
    """
    a = np.asarray(axis, float)
    spin = np.asarray(spin, float)
    # shortest rotation taking -z to a: axis k = (-z) x a, cos = -a_z
    ax, ay, az = a[:, 0], a[:, 1], a[:, 2]
    cth = -az
    # Rodrigues with k unnormalised: R = I + [v]x + [v]x^2 / (1 + c), v = (-z) x a = (ay, -ax, 0)
    vx, vy = ay, -ax
    f = 1.0 / np.maximum(1.0 + cth, 1e-12)
    Rm = np.zeros((len(a), 3, 3))
    Rm[:, 0, 0] = 1.0 - vy * vy * f
    Rm[:, 0, 1] = vx * vy * f
    Rm[:, 0, 2] = vy
    Rm[:, 1, 0] = vx * vy * f
    Rm[:, 1, 1] = 1.0 - vx * vx * f
    Rm[:, 1, 2] = -vx
    Rm[:, 2, 0] = -vy
    Rm[:, 2, 1] = vx
    Rm[:, 2, 2] = 1.0 - (vx * vx + vy * vy) * f
    # columns of Rm @ diag(1,-1,-1): x0 = Rm e1, y0 = -Rm e2, z0 = -Rm e3 (= a)
    x0 = Rm[:, :, 0]
    y0 = -Rm[:, :, 1]
    z0 = -Rm[:, :, 2]
    if spin.ndim == 1:
        c, s = np.cos(spin)[:, None], np.sin(spin)[:, None]
        R = np.empty((len(a), 3, 3))
        R[:, :, 0] = c * x0 + s * y0
        R[:, :, 1] = -s * x0 + c * y0
        R[:, :, 2] = z0
        return R
    c, s = np.cos(spin)[:, :, None], np.sin(spin)[:, :, None]
    R = np.empty(spin.shape + (3, 3))
    R[..., :, 0] = c * x0[:, None] + s * y0[:, None]
    R[..., :, 1] = -s * x0[:, None] + c * y0[:, None]
    R[..., :, 2] = np.broadcast_to(z0[:, None], spin.shape + (3,))
    return R


def spin_of(R: np.ndarray) -> np.ndarray:
    """Inverse of tool_rotation for the spin: angle of the tool x axis from the spin-0 x axis."""
    a = R[:, :, 2]
    R0 = tool_rotation(a, np.zeros(len(a)))
    x = R[:, :, 0]
    return np.arctan2(np.einsum("ij,ij->i", x, R0[:, :, 1]), np.einsum("ij,ij->i", x, R0[:, :, 0]))


def axis_turn_deg(axis: np.ndarray) -> np.ndarray:
    """Angle (deg) the axis turns on each step from the point before (0 at the first point)."""
    ang = np.zeros(len(axis))
    if len(axis) > 1:
        dots = np.clip(np.einsum("ij,ij->i", axis[1:], axis[:-1]), -1.0, 1.0)
        ang[1:] = np.degrees(np.arccos(dots))
    return ang


def axis_rate_deg_mm(axis: np.ndarray, ds_mm: np.ndarray, min_step_mm: float = 0.05) -> np.ndarray:
    """Angle change of the axis per mm on each step (0 at group starts, where ds = 0)."""
    return np.where(ds_mm > 0, axis_turn_deg(axis) / np.maximum(ds_mm, min_step_mm), 0.0)
