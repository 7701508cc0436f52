"""Benchmark: closed-form OPW IK of 1M tool0 poses, all 8 branches (target: <= 3 s).

    python experiments/bench_ik.py [N] [ROBOT]
Prints wall and CPU time of fk, ik and ik_in_limits (best of `repeat` runs: the machine is shared,
so the best run is the one least disturbed) and the round-trip error on the solved poses.
"""
from __future__ import annotations

import sys
import time

import numpy as np

from planner.kinematics import fk, ik, ik_in_limits, load_robot


def _best(f, repeat: int):
    wall, cpu, out = [], [], None
    for _ in range(repeat):
        out = None  # free the previous result first
        w0, c0 = time.perf_counter(), time.process_time()
        out = f()
        wall.append(time.perf_counter() - w0)
        cpu.append(time.process_time() - c0)
    return out, min(wall), min(cpu)


def main(n: int = 1_000_000, robot_name: str = "irb4600_60_205", repeat: int = 3) -> None:
    robot = load_robot(robot_name)
    rng = np.random.default_rng(1)
    q = rng.uniform(robot.lower_rad, robot.upper_rad, (n, 6))
    T, w_fk, c_fk = _best(lambda: fk(robot, q), repeat)
    sol, w_ik, c_ik = _best(lambda: ik(robot, T), repeat)
    lim, w_lim, c_lim = _best(lambda: ik_in_limits(robot, T, margin_rad=np.radians(5.0)), repeat)
    found = ~np.isnan(sol[:, :, 0])
    m = min(n, 100_000)  # round trip on a slice keeps the check's memory small
    back = fk(robot, np.nan_to_num(sol[:m].reshape(-1, 6))).reshape(m, 8, 4, 4)
    err_mm = np.abs(back[..., :3, 3] - T[:m, None, :3, 3]).max(axis=-1)[found[:m]].max() * 1e3
    print(f"robot {robot.name}: {n:,} poses, best of {repeat} (wall / cpu)")
    print(f"  fk            {w_fk:6.3f} s / {c_fk:6.3f} s")
    print(f"  ik (8 branch) {w_ik:6.3f} s / {c_ik:6.3f} s   {found.sum():,} solutions "
          f"({found.mean() * 8:.2f} per pose)")
    print(f"  ik_in_limits  {w_lim:6.3f} s / {c_lim:6.3f} s   "
          f"{(~np.isnan(lim[:, :, 0])).sum():,} within limits (5 deg margin)")
    print(f"  round trip (first {m:,}): max position error {err_mm:.3g} mm")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 1_000_000,
         sys.argv[2] if len(sys.argv) > 2 else "irb4600_60_205")
