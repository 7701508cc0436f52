"""Small rotation helpers the avoidance shares (stage.py, lessen.py): turns about axes, the tool
axis turned part of the way to a target, the tilt from vertical."""
from __future__ import annotations

import numpy as np


def rotate_about(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotation matrices (K, 3, 3) by angle (K,) about unit axes (K, 3) (Rodrigues)."""
    a = axis / np.maximum(np.linalg.norm(axis, axis=1, keepdims=True), 1e-15)
    c, s = np.cos(angle)[:, None, None], np.sin(angle)[:, None, None]
    K = np.zeros((len(a), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -a[:, 2], a[:, 1], -a[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = a[:, 2], -a[:, 1], a[:, 0]
    return np.eye(3) + s * K + (1 - c) * (K @ K)


def toward(R: np.ndarray, target: np.ndarray, frac: np.ndarray) -> np.ndarray:
    """R with its z axis turned `frac` (K,) of the way to `target` (K, 3) by the smallest turn."""
    z = R[:, :, 2]
    axis = np.cross(z, target)
    ang = np.arctan2(np.linalg.norm(axis, axis=1), np.einsum("ij,ij->i", z, target))
    axis = np.where(np.linalg.norm(axis, axis=1, keepdims=True) > 1e-12, axis, [1.0, 0.0, 0.0])
    return rotate_about(axis, ang * frac) @ R


def spun(R: np.ndarray, spin_rad: np.ndarray) -> np.ndarray:
    """R turned by spin_rad (K,) about its own z (the tool axis)."""
    return R @ rotate_about(np.broadcast_to([0.0, 0.0, 1.0], (len(R), 3)), spin_rad)


def tilt_deg(R: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip(-R[:, 2, 2], -1, 1)))


def between(Ra: np.ndarray, Rb: np.ndarray, frac: float) -> np.ndarray:
    """(K, 3, 3) the orientations `frac` of the way from Ra to Rb (K, 3, 3) along the shortest
    turn (a half turn: about Ra's own x)."""
    rel = np.swapaxes(Ra, 1, 2) @ Rb
    w = np.stack([rel[:, 2, 1] - rel[:, 1, 2], rel[:, 0, 2] - rel[:, 2, 0],
                  rel[:, 1, 0] - rel[:, 0, 1]], axis=1)
    ang = np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0))
    axis = np.where(np.linalg.norm(w, axis=1, keepdims=True) > 1e-9, w, [1.0, 0.0, 0.0])
    return Ra @ rotate_about(axis, ang * frac)
