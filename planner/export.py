"""CSV writers: the seed's RoboDK curve file (x,y,z,i,j,k) and the executed trajectory."""
from __future__ import annotations

import os
from typing import IO

import numpy as np

from .atomic import atomic_write
from .fastfmt import format_column, join_rows
from .trajectory import Trajectory

TRAJ_COLUMNS = ("t,x,y,z,qw,qx,qy,qz,nx,ny,nz,tilt,q1,q2,q3,q4,q5,q6,v,extrude,layer").split(",")
_CHUNK = 200_000  # rows formatted at once: bounds the temporary byte tables


def _write(f: IO, header: str, n: int, columns_of) -> None:
    f.write((header + "\n").encode())
    for a in range(0, n, _CHUNK):
        f.write(join_rows(columns_of(a, min(n, a + _CHUNK))))


def write_points_csv(path: str | os.PathLike, xyz_mm: np.ndarray, normal: np.ndarray,
                     stream: IO | None = None) -> None:
    """RoboDK curve CSV: header `x,y,z,i,j,k`, one row per point, mm with 3 decimals, normal with 6."""
    xyz = np.asarray(xyz_mm, dtype=np.float64).reshape(-1, 3)
    nrm = np.asarray(normal, dtype=np.float64).reshape(-1, 3)
    if len(xyz) != len(nrm):
        raise ValueError(f"{len(xyz)} points but {len(nrm)} normals")

    def cols(a, b):
        return [format_column(xyz[a:b, k], 3) for k in range(3)] + \
               [format_column(nrm[a:b, k], 6) for k in range(3)]

    if stream is not None:
        _write(stream, "x,y,z,i,j,k", len(xyz), cols)
        return
    with atomic_write(path, "wb") as f:
        _write(f, "x,y,z,i,j,k", len(xyz), cols)


def write_traj_csv(path: str | os.PathLike, traj: Trajectory, stream: IO | None = None) -> None:
    """PART_traj.csv (DESIGN.md): t s, xyz mm, tool quaternion, normal, tilt deg, joints deg,
    TCP speed mm/s, extrude 1/0, layer. t is blank and v is 0 on an untimed (infeasible) plan."""
    n = len(traj)
    xyz = traj.xyz_m * 1e3
    q_deg = np.degrees(traj.q_rad)
    q_deg = np.where(np.isfinite(q_deg), q_deg, 0.0)  # unreachable rows carry no joints
    quat = traj.quat_wxyz / np.linalg.norm(traj.quat_wxyz, axis=1, keepdims=True)
    v = traj.v_m_s * 1e3 if traj.v_m_s is not None else np.zeros(n)

    def cols(a, b):
        m = b - a
        out = [format_column(traj.t_s[a:b], 6) if traj.t_s is not None
               else np.zeros((m, 1), np.uint8)]
        out += [format_column(xyz[a:b, k], 3) for k in range(3)]
        out += [format_column(quat[a:b, k], 6) for k in range(4)]
        out += [format_column(traj.normal[a:b, k], 6) for k in range(3)]
        out += [format_column(traj.tilt_deg[a:b], 3)]
        out += [format_column(q_deg[a:b, k], 4) for k in range(6)]
        out += [format_column(v[a:b], 3),
                np.where(traj.extrude[a:b, None], ord("1"), ord("0")).astype(np.uint8),
                format_column(traj.layer[a:b], 0)]
        return out

    header = ",".join(TRAJ_COLUMNS)
    if stream is not None:
        _write(stream, header, n, cols)
        return
    with atomic_write(path, "wb") as f:
        _write(f, header, n, cols)


def write_clearance_csv(stream: IO, clearance_mm: np.ndarray) -> None:
    """PART_clearance.csv: one `clearance` value (mm) per row of PART_traj.csv, in its order (the
    collision stage's column; see README "Collision-aware printing")."""
    c = np.asarray(clearance_mm, dtype=np.float64)
    _write(stream, "clearance", len(c), lambda a, b: [format_column(c[a:b], 3)])
