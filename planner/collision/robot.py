"""The robot's links against the bed: capsules along the kinematic skeleton (upper arm joint 2 ->
joint 3, elbow joint 3 -> joint 4, forearm joint 4 -> wrist centre, wrist centre -> flange) with
the radii of the robot model's <nps_links> (models/make_urdfs.py), and the bed as the table slab
under z = 0 of the wobj over its area (the whole plane where the cell gives no area).

The distance from a segment to the slab is convex along the segment, so its minimum is found by a
vectorised golden-section search (exact to well under a micrometre); less the capsule radius it
is the clearance (>= -radius: a capsule through the table reads as touching).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..kinematics import inv_pose, joint_frames

LINKS = (("upper arm", 1, 2, 0), ("elbow", 2, 3, 1), ("forearm", 3, 4, 1), ("wrist", 4, 5, 2))
_GOLD = (np.sqrt(5.0) - 1.0) / 2.0


@dataclass(frozen=True)
class LinkClearance:
    distance_m: np.ndarray   # (N,) min over the links of the distance to the bed slab
    link: np.ndarray         # (N,) index into LINKS of the nearest link (-1: no shapes)

    def describe(self, i: int) -> str:
        return f"robot {LINKS[int(self.link[i])][0]} vs bed" if self.link[i] >= 0 else ""


def _slab_distance(p: np.ndarray, half_xy: np.ndarray | None) -> np.ndarray:
    """Distance from points (..., 3) in the wobj frame to {z <= 0, |x|, |y| <= half_xy}."""
    up = np.maximum(p[..., 2], 0.0)
    if half_xy is None:
        return up
    dx = np.maximum(np.abs(p[..., 0]) - half_xy[0], 0.0)
    dy = np.maximum(np.abs(p[..., 1]) - half_xy[1], 0.0)
    return np.sqrt(dx * dx + dy * dy + up * up)


def segment_slab_distance(a: np.ndarray, b: np.ndarray, half_xy: np.ndarray | None,
                          iterations: int = 60) -> np.ndarray:
    """min over t in [0, 1] of the slab distance of a + t (b - a), for segments (..., 3)."""
    lo = np.zeros(a.shape[:-1])
    hi = np.ones(a.shape[:-1])

    def f(t):
        return _slab_distance(a + t[..., None] * (b - a), half_xy)

    for _ in range(iterations):
        c = hi - _GOLD * (hi - lo)
        d = lo + _GOLD * (hi - lo)
        left = f(c) <= f(d)          # a convex function has its minimum in [lo, d]
        hi = np.where(left, d, hi)
        lo = np.where(left, lo, c)
    return np.minimum(f((lo + hi) / 2), np.minimum(f(np.zeros_like(lo)), f(np.ones_like(lo))))


def link_clearance(cell, q_rad: np.ndarray) -> LinkClearance | None:
    """Clearance of the robot's link capsules to the bed at joint positions (N, 6); None where
    the robot model has no link radii."""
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
    d = segment_slab_distance(a, b, half) - r
    d[~np.isfinite(q).all(axis=1)] = np.inf
    k = np.argmin(d, axis=1)
    return LinkClearance(distance_m=d[np.arange(len(d)), k], link=k.astype(np.int64))
