"""Is the rim of the dome that meets the bed printable with 1 mm clearance (or the slope beside a
wall, --part wall)? For every row the
collision stage leaves unresolved, every tool orientation within the tilt cone is tried (a dense
grid of axes: tilt 0..max in 1 deg steps, azimuth every 5 deg, spin every 15 deg; robot reach
ignored, so this bounds what any planner could do) and the best clearance is kept, with what is
nearest in that best pose.

usage: python experiments/dome_rim.py [--max-tilt 40] [--clearance 1] [--layers 1] [--part wall]
       [--spacing MM]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from planner.cell import load_cell, tool_rotations  # noqa: E402
from planner.collision import CollisionOptions, clearance, tool_shapes  # noqa: E402
from planner.collision.stage import printing_rows  # noqa: E402
from planner.kinematics import matrix_to_quat  # noqa: E402
from planner.orient import OrientOptions, plan_orientation  # noqa: E402
from planner.pipeline import PlanOptions, _collision_stage  # noqa: E402


def orientations(max_tilt_deg: float) -> np.ndarray:
    """(M, 3, 3) tool rotations: axis (z, pointing into the part) within max_tilt of straight
    down, every spin."""
    axes = [np.array([0.0, 0.0, -1.0])]
    for tilt in np.radians(np.arange(1.0, max_tilt_deg + 1e-9, 1.0)):
        az = np.radians(np.arange(0.0, 360.0, 5.0))
        axes += list(np.stack([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az),
                               np.full_like(az, -np.cos(tilt))], axis=1))
    return tool_rotations(np.array(axes), np.radians(np.arange(0.0, 360.0, 15.0))
                          ).reshape(-1, 3, 3)


def best_over_orientations(traj, rows, shapes, part, cap_m, Rs):
    quat = matrix_to_quat(Rs)
    printing = printing_rows(traj)
    out = []
    for i in rows:
        M = len(Rs)
        c = clearance(np.repeat(traj.xyz_m[i:i + 1], M, 0), quat, np.full(M, i),
                      np.full(M, printing[i]), shapes, part.grid, cap_m)
        k = int(np.argmax(c.distance_m))
        out.append((i, float(c.distance_m[k] * 1e3), c.describe(k, shapes.names),
                    float(np.degrees(np.arccos(-Rs[k][2, 2])))))
    return out


def main() -> int:
    import collision_parts as cp
    ap = argparse.ArgumentParser()
    ap.add_argument("--max-tilt", type=float, default=40.0)
    ap.add_argument("--clearance", type=float, default=1.0)
    ap.add_argument("--layers", type=int, default=1)
    ap.add_argument("--rows", type=int, default=20, help="unresolved rows to search (spread)")
    ap.add_argument("--part", choices=("dome", "wall"), default="dome",
                    help="the dome meeting the bed, or the wall beside a 35 deg slope")
    ap.add_argument("--spacing", type=float, default=4.0, help="dome: mm between raster lines")
    a = ap.parse_args()
    cell = load_cell()
    tp, nr = (cp.dome_on_bed(layers=a.layers, spacing_mm=a.spacing) if a.part == "dome"
              else cp.wall_beside_slope(height=20.0, layers=a.layers))
    oo = OrientOptions(max_tilt_deg=a.max_tilt)
    traj, _ = plan_orientation(tp, nr, cell, oo)
    copts = CollisionOptions(clearance_mm=a.clearance)
    out, rep, part = _collision_stage(traj, cell, PlanOptions(orient=oo, collision=copts))
    bad = [u["index"] for u in rep.unresolved]
    print(f"rows {len(traj)}; under {a.clearance} mm before avoidance {rep.under_before_mm}; "
          f"moved {rep.points_moved}; unresolved {len(bad)}")
    if not bad:
        return 0
    pick = np.array(bad)[np.linspace(0, len(bad) - 1, min(a.rows, len(bad))).astype(int)]
    Rs = orientations(a.max_tilt)
    shapes = tool_shapes(cell, copts)
    res = best_over_orientations(traj, pick, shapes, part, copts.cap * 1e-3, Rs)
    print(f"{len(Rs)} orientations per row")
    print("| row | layer | tip z mm | best clearance mm | nearest at best | tilt at best deg |")
    print("|---|---|---|---|---|---|")
    for i, d, what, tilt in res:
        print(f"| {i} | {traj.layer[i]} | {traj.xyz_m[i, 2] * 1e3:.2f} | {d:.3f} | {what} | "
              f"{tilt:.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
