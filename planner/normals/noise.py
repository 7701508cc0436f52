"""Z noise of a layer, measured along its tracks.

A smooth layer is smooth along every track, however curved the surface: a cubic in arc length
through five consecutive points leaves only what is not smooth (noise, and the file's rounding),
while a disc fit across tracks also leaves the surface's own higher-order shape and took short
waves for noise. The rounding a file's decimals imply is not noise either: it is the floor.
"""
from __future__ import annotations

import numpy as np

_WINDOW = 5                 # points per window: a cubic leaves one degree of freedom
_CHI2_1_MEDIAN = 0.45494    # median of chi-square with 1 dof


def z_quantum_mm(z: np.ndarray) -> float:
    """Step of the file's Z decimals (0.001 for three decimals), 0 if finer than 1e-6 mm."""
    if len(z) == 0:
        return 0.0
    for d in range(0, 7):
        q = 10.0 ** -d
        r = z / q
        if np.all(np.abs(r - np.round(r)) < 1e-3):
            return q
    return 0.0


def track_noise_mm(pts: np.ndarray, linked: np.ndarray, max_windows: int = 20000) -> tuple[float, int]:
    """Robust z noise sigma (mm) of points along tracks, and the number of windows it used.

    `linked[i]` says point i is reached from point i-1 by an extrusion move. Windows are
    `_WINDOW` consecutive linked points; each gets a least-squares cubic z(s) in XY arc length s,
    its residual sum of squares is sigma^2 times a chi-square with one degree of freedom."""
    n = len(pts)
    if n < _WINDOW:
        return 0.0, 0
    link = np.asarray(linked, dtype=np.int64)
    c = np.cumsum(np.concatenate(([0], link)))
    # window starting at i needs linked[i+1 .. i+W-1]
    starts = np.arange(n - _WINDOW + 1)
    ok = (c[starts + _WINDOW] - c[starts + 1]) == _WINDOW - 1
    idx = np.flatnonzero(ok)
    if len(idx) == 0:
        return 0.0, 0
    if len(idx) > max_windows:
        idx = idx[np.linspace(0, len(idx) - 1, max_windows).astype(np.int64)]
    w = pts[idx[:, None] + np.arange(_WINDOW)]                   # (m, W, 3)
    step = np.hypot(np.diff(w[..., 0], axis=1), np.diff(w[..., 1], axis=1))
    s = np.concatenate((np.zeros((len(w), 1)), np.cumsum(step, axis=1)), axis=1)
    span = s[:, -1]
    good = step.min(axis=1) > 1e-3 * np.maximum(span, 1e-12)     # coincident points: no abscissa
    good &= span > 1e-3
    w, s, span = w[good], s[good], span[good]
    if len(w) == 0:
        return 0.0, 0
    u = 2.0 * s / span[:, None] - 1.0
    A = np.stack((np.ones_like(u), u, u * u, u * u * u), axis=-1)  # (m, W, 4)
    z = w[..., 2] - w[:, :1, 2]
    M = np.matmul(A.transpose(0, 2, 1), A)
    rhs = np.matmul(A.transpose(0, 2, 1), z[..., None])
    beta = np.linalg.solve(M, rhs)
    res = z - np.matmul(A, beta)[..., 0]
    rss = np.sum(res * res, axis=1)
    return float(np.sqrt(np.median(rss) / _CHI2_1_MEDIAN)), int(len(w))
