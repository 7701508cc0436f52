"""Local weighted least-squares height fit z = c + g.(dx, dy) + quadratic (+ cubic) terms around
query points, from their XY neighbours in a k-d tree: the sheet normal of a layer's interior
(`sheet`), of its outline, and the noise probe.

The neighbour lists come from scipy's k-d tree; the normal equations are accumulated and solved
per point in compiled code (numba): a layer of 100k points costs about what its neighbour query
costs, and neither holds the GIL, so the layer threads of `sheet` run side by side.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit
from scipy.spatial import cKDTree

# (i, j): the term u^i v^j; the first three are the plane, then the quadric, then the cubic
EXPONENTS = ((0, 0), (1, 0), (0, 1), (2, 0), (1, 1), (0, 2), (3, 0), (2, 1), (1, 2), (0, 3))


@dataclass(frozen=True)
class Fit:
    normal: np.ndarray      # (q, 3)
    rms: np.ndarray         # (q,) weighted residual rms of the fit (mm), NaN unless asked for
    count: np.ndarray       # (q,) neighbours within the radius
    offset: np.ndarray      # (q,) |weighted centroid - query| / radius: one-sided neighbourhoods
    spread: np.ndarray      # (q,) weighted rms spread of the neighbours across their narrowest
                            # direction / radius: near 0 where they lie on one line


def neighbour_k(tree: cKDTree, xy: np.ndarray, radius: float) -> int:
    """Neighbours to ask for so that a radius-r disc is covered (from the sampled point density)."""
    n = len(xy)
    if n <= 16:
        return n
    probe = xy[np.linspace(0, n - 1, min(n, 256)).astype(np.int64)]
    d, _ = tree.query(probe, k=16)
    rho = 15.0 / (np.pi * max(float(np.median(d[:, -1])), 1e-4) ** 2)   # floor: coincident points
    return int(min(n, max(16, min(512, np.ceil(1.3 * rho * np.pi * radius**2) + 6))))


@njit(cache=True, nogil=True)
def _terms(u, v, p, phi):
    """The first p terms of EXPONENTS at (u, v), into phi."""
    phi[0], phi[1], phi[2] = 1.0, u, v
    if p > 3:
        phi[3], phi[4], phi[5] = u * u, u * v, v * v
    if p > 6:
        phi[6], phi[7], phi[8], phi[9] = u * u * u, u * u * v, u * v * v, v * v * v


@njit(cache=True, nogil=True)
def _neighbour(cloud, j, qx, qy, qz, dist, radius, sharp, p, phi):
    """Weight, offsets (in radii) and height difference of neighbour j; its terms into phi."""
    d = dist / radius
    w = 1.0 - d * d
    w = (w * w if sharp else w) + 1e-3
    u = (cloud[j, 0] - qx) / radius
    v = (cloud[j, 1] - qy) / radius
    _terms(u, v, p, phi)
    return w, u, v, cloud[j, 2] - qz


@njit(cache=True, nogil=True)
def _cholesky_solve(m, rhs, p):
    """Solve m x = rhs for symmetric positive definite m (lower triangle used), x into rhs."""
    for t in range(p):
        s_ = m[t, t]
        for r in range(t):
            s_ -= m[t, r] * m[t, r]
        m[t, t] = np.sqrt(max(s_, 1e-300))
        for r in range(t + 1, p):
            s2 = m[r, t]
            for c in range(t):
                s2 -= m[r, c] * m[t, c]
            m[r, t] = s2 / m[t, t]
    for t in range(p):                      # forward: L y = rhs
        s_ = rhs[t]
        for c in range(t):
            s_ -= m[t, c] * rhs[c]
        rhs[t] = s_ / m[t, t]
    for t in range(p - 1, -1, -1):          # back: L^T x = y
        s_ = rhs[t]
        for c in range(t + 1, p):
            s_ -= m[c, t] * rhs[c]
        rhs[t] = s_ / m[t, t]


@njit(cache=True, nogil=True, error_model="numpy")
def _solve_points(cloud, query, idx, dist, radius, p, per_term, sharp, want_rms, normal, rms, count, offset,
                  spread, coef):
    """The fit at every query row of (idx, dist): normal equations of the weighted terms, a ridge
    that keeps thin neighbourhoods solvable, Cholesky solve; outputs written in place."""
    q, k = idx.shape
    n_cloud = cloud.shape[0]
    phi = np.empty(p)
    m = np.empty((p, p))
    rhs = np.empty(p)
    for a in range(q):
        qx, qy, qz = query[a, 0], query[a, 1], query[a, 2]
        m[:, :] = 0.0
        rhs[:] = 0.0
        sw = 0.0
        su = 0.0
        sv = 0.0
        cnt = 0
        for b in range(k):
            j = idx[a, b]
            if j >= n_cloud:         # past the radius: the tree pads with n
                continue
            w, u, v, dz = _neighbour(cloud, j, qx, qy, qz, dist[a, b], radius, sharp, p, phi)
            for t in range(p):
                wt = w * phi[t]
                rhs[t] += wt * dz
                for s in range(t + 1):
                    m[t, s] += wt * phi[s]
            sw += w
            su += w * u
            sv += w * v
            cnt += 1
        count[a] = cnt
        if cnt == 0:
            normal[a, 0], normal[a, 1], normal[a, 2] = 0.0, 0.0, 1.0
            rms[a] = np.nan
            offset[a] = 0.0
            spread[a] = 0.0
            coef[a, :] = 0.0
            continue
        # the smaller eigenvalue of the neighbours' weighted XY covariance (before the ridge)
        cu, cv = su / sw, sv / sw
        cuu, cuv, cvv = m[1, 1] / sw - cu * cu, m[2, 1] / sw - cu * cv, m[2, 2] / sw - cv * cv
        half = 0.5 * (cuu + cvv)
        spread[a] = np.sqrt(max(half - np.sqrt(max(half * half - (cuu * cvv - cuv * cuv), 0.0)), 0.0))
        # higher terms need a spread of points; small neighbourhoods fall back to a plane
        hi = 1e-4 if cnt >= per_term * p else 1e4
        for t in range(p):
            m[t, t] += sw * (0.0 if t == 0 else (1e-6 if t < 3 else hi))
        if m[0, 0] <= 0.0:
            m[0, 0] = 1e-12
        _cholesky_solve(m, rhs, p)
        for t in range(p):
            coef[a, t] = rhs[t]
        gx, gy = rhs[1] / radius, rhs[2] / radius
        nn = np.sqrt(gx * gx + gy * gy + 1.0)
        normal[a, 0], normal[a, 1], normal[a, 2] = -gx / nn, -gy / nn, 1.0 / nn
        offset[a] = np.sqrt(su * su + sv * sv) / sw
        if want_rms:
            acc = 0.0
            for b in range(k):
                j = idx[a, b]
                if j >= n_cloud:
                    continue
                w, u, v, res = _neighbour(cloud, j, qx, qy, qz, dist[a, b], radius, sharp, p, phi)
                for t in range(p):
                    res -= rhs[t] * phi[t]
                acc += w * res * res
            dof = max(cnt - p, 1) / cnt
            rms[a] = np.sqrt(acc / sw / dof)
        else:
            rms[a] = np.nan


def quadric_fit(cloud: np.ndarray, tree: cKDTree, query: np.ndarray, radius: float,
                k: int | None = None, chunk: int = 20000, cubic: bool = False,
                coef: np.ndarray | None = None, residuals: bool = False, per_term: float = 4.0,
                sharp: bool = False) -> Fit:
    """Weighted (1 - (d/r)^2) least-squares height field around each query point over the radius-r
    disc of its XY neighbours in `cloud` (`tree` built on cloud's XY). The quadratic terms take
    curvature out of the slope; cubic ones also the third-order bias that a wide (noise-averaging)
    radius picks up, at the price of more variance; fewer than 4 neighbours per term fall back to
    a plane. `coef` (q, terms), if given, receives the fitted coefficients (in units of the
    radius); `rms` is computed only with `residuals` (NaN otherwise). `sharp` squares the weights:
    a narrower effective disc, less bias from the surface's third-order shape, more from noise.

    A small ridge on the slope keeps thin (collinear) neighbourhoods solvable: the slope across a
    single line of points stays 0, so its normal is the vertical tilted only along the line."""
    q = len(query)
    k = k or neighbour_k(tree, cloud[:, :2], radius)
    k = max(1, min(k, len(cloud)))
    p = 10 if cubic else 6
    normal = np.empty((q, 3))
    rms, count, offset, spread = np.empty(q), np.empty(q, np.int64), np.empty(q), np.empty(q)
    out_coef = coef if coef is not None else np.empty((q, p))
    cl = np.ascontiguousarray(cloud, dtype=np.float64)
    qu = np.ascontiguousarray(query, dtype=np.float64)
    chunk = max(256, min(chunk, 2_000_000 // k))   # bounds the (chunk, k) neighbour arrays
    for a in range(0, q, chunk):
        sl = slice(a, min(a + chunk, q))
        d, idx = tree.query(qu[sl, :2], k=k, distance_upper_bound=radius)
        d, idx = d.reshape(-1, k), idx.reshape(-1, k)
        _solve_points(cl, qu[sl], idx, d, float(radius), p, float(per_term), sharp, residuals, normal[sl], rms[sl],
                      count[sl], offset[sl], spread[sl], out_coef[sl])
    return Fit(normal, rms, count.astype(np.float64), offset, spread)


_CENTRE_OFFSET = 0.1     # a cell's fit this one-sided (centroid offset / radius) is solved per point
_CENTRE_RMS = 1.5        # ... and one whose residual is this many times the layer's median


def fit_at_centres(cloud: np.ndarray, tree: cKDTree, query: np.ndarray, radius: float,
                   cubic: bool) -> Fit:
    """`quadric_fit` for a wide radius, solved once per grid cell of radius / 4 (at one query point
    of the cell) instead of at every point: each point takes the slope of its nearest centre's
    polynomial at its own position. A wide fit's polynomial holds over a quarter radius, and its
    neighbour lists are what cost."""
    cell = radius / 4.0
    key = np.floor(query[:, :2] / cell).astype(np.int64)
    key -= key.min(axis=0)
    _, first = np.unique(key[:, 0] * (int(key[:, 1].max()) + 1) + key[:, 1], return_index=True)
    centres = query[np.sort(first)]
    beta = np.empty((len(centres), 10 if cubic else 6))
    f = quadric_fit(cloud, tree, centres, radius, cubic=cubic, coef=beta, residuals=True)
    _, near = cKDTree(centres[:, :2]).query(query[:, :2], k=1)
    u = (query[:, 0] - centres[near, 0]) / radius
    v = (query[:, 1] - centres[near, 1]) / radius
    b = beta[near]
    gu = b[:, 1] + 2 * b[:, 3] * u + b[:, 4] * v
    gv = b[:, 2] + b[:, 4] * u + 2 * b[:, 5] * v
    if cubic:
        gu += 3 * b[:, 6] * u * u + 2 * b[:, 7] * u * v + b[:, 8] * v * v
        gv += b[:, 7] * u * u + 2 * b[:, 8] * u * v + 3 * b[:, 9] * v * v
    n = np.column_stack((-gu / radius, -gv / radius, np.ones(len(query))))
    normal = n / np.linalg.norm(n, axis=1, keepdims=True)
    rms, count, offset, spread = f.rms[near], f.count[near], f.offset[near], f.spread[near]
    # near the outline a one-sided polynomial, and at a crease of the surface (a residual well
    # above the layer's typical one) a misfitting one, does not hold a quarter radius away:
    # solve at those points themselves
    edge = np.flatnonzero((offset > _CENTRE_OFFSET) | (rms > _CENTRE_RMS * np.median(f.rms)))
    if len(edge):
        fe = quadric_fit(cloud, tree, query[edge], radius, cubic=cubic)
        normal[edge], offset[edge], count[edge], spread[edge] = fe.normal, fe.offset, fe.count, fe.spread
    return Fit(normal, rms, count, offset, spread)
