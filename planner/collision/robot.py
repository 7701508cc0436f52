"""The robot's links against the bed: capsules along the kinematic skeleton (upper arm joint 2 ->
joint 3, elbow joint 3 -> joint 4, forearm joint 4 -> wrist centre, wrist centre -> flange) with
the radii of the robot model's <nps_links> (models/make_urdfs.py), and the bed as the table slab
under z = 0 of the wobj over its area (the whole plane where the cell gives no area); the elbow
and forearm also against the tool's shapes (the wrist against the tool it carries).

The distance from a segment to the slab is convex along the segment, so its minimum is found by a
vectorised golden-section search (32 sections: within a micrometre on a 2 m link); less the capsule radius it
is the clearance (>= -radius: a capsule through the table reads as touching).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..kinematics import inv_pose, joint_frames

LINKS = (("upper arm", 1, 2, 0), ("elbow", 2, 3, 1), ("forearm", 3, 4, 1), ("wrist", 4, 5, 2))
TOOL_LINKS = ("elbow", "forearm")     # checked against the tool's shapes too
_GOLD = (np.sqrt(5.0) - 1.0) / 2.0


@dataclass(frozen=True)
class LinkClearance:
    distance_m: np.ndarray   # (N,) min over the links of the distance to the bed slab / tool
    link: np.ndarray         # (N,) index into LINKS of the nearest link (-1: no shapes)
    against: np.ndarray      # (N,) -1: the bed, else the index of the tool shape
    tool_names: list | None = None

    def describe(self, i: int) -> str:
        if self.link[i] < 0:
            return ""
        k = int(self.against[i])
        other = "bed" if k < 0 or not self.tool_names else self.tool_names[k]
        return f"robot {LINKS[int(self.link[i])][0]} vs {other}"


def _slab_distance(p: np.ndarray, half_xy: np.ndarray | None) -> np.ndarray:
    """Distance from points (..., 3) in the wobj frame to {z <= 0, |x|, |y| <= half_xy}."""
    up = np.maximum(p[..., 2], 0.0)
    if half_xy is None:
        return up
    dx = np.maximum(np.abs(p[..., 0]) - half_xy[0], 0.0)
    dy = np.maximum(np.abs(p[..., 1]) - half_xy[1], 0.0)
    return np.sqrt(dx * dx + dy * dy + up * up)


def segment_slab_distance(a: np.ndarray, b: np.ndarray, half_xy: np.ndarray | None,
                          iterations: int = 32) -> np.ndarray:
    """min over t in [0, 1] of the slab distance of a + t (b - a), for segments (..., 3)."""
    return _segment_min(lambda p: _slab_distance(p, half_xy), a, b, iterations)


def _segment_min(dist, a: np.ndarray, b: np.ndarray, iterations: int = 32) -> np.ndarray:
    """min over t in [0, 1] of dist(a + t (b - a)) for a distance to a convex set (convex along
    the segment), by golden sections."""
    lo = np.zeros(a.shape[:-1])
    hi = np.ones(a.shape[:-1])

    def f(t):
        return dist(a + t[..., None] * (b - a))

    for _ in range(iterations):
        c = hi - _GOLD * (hi - lo)
        d = lo + _GOLD * (hi - lo)
        left = f(c) <= f(d)          # a convex function has its minimum in [lo, d]
        hi = np.where(left, d, hi)
        lo = np.where(left, lo, c)
    return np.minimum(f((lo + hi) / 2), np.minimum(f(np.zeros_like(lo)), f(np.ones_like(lo))))


def wrist_cut(a: np.ndarray, b: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Ends (..., L, 3) of the links for the tool check: the forearm ends its radius plus the
    wrist's before the wrist centre (the elbow is kept whole)."""
    b = b.copy()
    k = [n for n, (name, *_) in enumerate(LINKS) if name == "forearm"][0]
    seg = b[..., k, :] - a[..., k, :]
    length = np.linalg.norm(seg, axis=-1, keepdims=True)
    cut = r[k] + r[-1]
    b[..., k, :] = a[..., k, :] + seg * np.clip(1 - cut / np.maximum(length, 1e-12), 0, 1)
    return b


def _point_segment(c: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from points c (..., 3) to segments a-b (..., 3)."""
    ab = b - a
    t = np.clip(np.sum((c - a) * ab, axis=-1) / np.maximum(np.sum(ab * ab, axis=-1), 1e-18),
                0.0, 1.0)
    return np.linalg.norm(a + t[..., None] * ab - c, axis=-1)


CAP_M = 0.05     # link distances above this are reported as this (nothing that close)


def link_clearance(cell, q_rad: np.ndarray, tool=None, cap_m: float = CAP_M
                   ) -> LinkClearance | None:
    """Clearance of the robot's link capsules to the bed at joint positions (N, 6), and with
    `tool` = (xyz_m (N, 3), quat_wxyz (N, 4), shapes) of the elbow and forearm to the tool's
    shapes (the wrist link carries the tool and is left out); None where the robot model has no
    link radii. Exact where under cap_m (a cheap lower bound skips the rest: a link's lowest
    end for the bed, the distance to a shape's bounding sphere for the tool)."""
    radii = cell.robot.link_radius_m
    if not radii:
        return None
    q = np.asarray(q_rad, float).reshape(-1, 6)
    F = joint_frames(cell.robot, np.nan_to_num(q))          # base frame
    to_wobj = inv_pose(cell.wobj)
    p = F[:, :, :3, 3] @ to_wobj[:3, :3].T + to_wobj[:3, 3]  # joint origins in the wobj frame
    half = None if cell.area_mm is None else np.asarray(cell.area_mm, float) * 0.5e-3
    a = np.stack([p[:, i] for _, i, _, _ in LINKS], axis=1)
    b = np.stack([p[:, j] for _, _, j, _ in LINKS], axis=1)
    r = np.array([radii[k] for *_, k in LINKS])
    d = np.full(a.shape[:2], cap_m)
    near = np.maximum(np.minimum(a[..., 2], b[..., 2]), 0.0) - r < cap_m
    if near.any():
        d[near] = np.minimum(segment_slab_distance(a[near], b[near], half)
                             - r[np.nonzero(near)[1]], cap_m)
    what = np.full(d.shape, -1, np.int64)
    if tool is not None:
        from ..kinematics import quat_to_matrix
        from .shapes import signed_distance
        xyz, quat, prims = tool
        R = quat_to_matrix(np.asarray(quat, float).reshape(-1, 4)).reshape(-1, 3, 3)
        t = np.asarray(xyz, float).reshape(-1, 3)
        # link ends in the TCP frame: R^T (p - t); the forearm stops short of the wrist centre
        # by its and the wrist's radius (the tool turns about the wrist centre: what stays at a
        # fixed distance from it is the wrist housing, not a collision)
        bc = wrist_cut(a, b, r)
        at = np.einsum("nji,nlj->nli", R, a - t[:, None])
        bt = np.einsum("nji,nlj->nli", R, bc - t[:, None])
        spheres = [prim.bounding_sphere() for prim in prims]
        # one sphere round the whole tool first: most poses keep the arm far from all of it
        c_all = np.mean([c for c, _ in spheres], axis=0)
        rho_all = max(float(np.linalg.norm(c - c_all)) + rho for c, rho in spheres)
        for link in (k for k, (name, *_) in enumerate(LINKS) if name in TOOL_LINKS):
            near = np.flatnonzero(_point_segment(c_all, at[:, link], bt[:, link]) - rho_all
                                  - r[link] < d[:, link])
            for s_idx, prim in enumerate(prims):
                c, rho = spheres[s_idx]
                rows = near[_point_segment(c, at[near, link], bt[near, link]) - rho
                            - r[link] < d[near, link]]
                if rows.size == 0:
                    continue
                dt = _segment_min(lambda x: signed_distance(prim, (x - prim.position_m)
                                                            @ prim.rotation),
                                  at[rows, link], bt[rows, link]) - r[link]
                closer = dt < d[rows, link]
                d[rows[closer], link] = dt[closer]
                what[rows[closer], link] = s_idx
    d[~np.isfinite(q).all(axis=1)] = np.inf
    k = np.argmin(d, axis=1)
    n = np.arange(len(d))
    names = None if tool is None else [p.name for p in tool[2]]
    return LinkClearance(distance_m=d[n, k], link=np.where(d[n, k] < cap_m, k, -1),
                         against=what[n, k], tool_names=names)
