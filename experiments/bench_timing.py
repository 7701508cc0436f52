"""Benchmark of planner.timing: seconds for 100k and 1M extrusion points (1000-point runs).

Synthetic part: circles of 10-40 mm radius, 1000 points each (about 0.1-0.25 mm apart), 40 mm/s,
ten runs per layer, joints from a smooth polar stand-in for the robot (no kinematics.py needed).
Prints the load average, seconds (best of 3 runs, sizes interleaved), microseconds per point, the
ratio of per-point costs 1M / 100k, and the share of the travel timing (Cartesian paths, IK, one
ruckig profile per leg) with its leg count and planned travel time.
Usage: python experiments/bench_timing.py [--toppra]
"""
from __future__ import annotations

import os
import sys
import time

import numpy as np

import planner.timing as timing
from planner.timing import TimingLimits, TravelSpec, time_trajectory
from planner.trajectory import Trajectory

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))
from polar_robot import fk, ik  # noqa: E402  the tests' stand-in robot

def part(n_runs: int, per_run: int = 1000) -> Trajectory:
    r = np.arange(n_runs)
    ang = np.linspace(0, 2 * np.pi, per_run)
    rad = 0.01 + 0.005 * (r % 7)
    cx, cy = 0.05 * np.cos(r), 0.05 * np.sin(r)
    z = 0.0003 * (r // 10)
    xyz = np.stack([cx[:, None] + rad[:, None] * np.cos(ang), cy[:, None] + rad[:, None] * np.sin(ang),
                    np.broadcast_to(z[:, None], (n_runs, per_run))], 2).reshape(-1, 3)
    M = xyz.shape[0]
    ext = np.ones((n_runs, per_run), bool)
    ext[:, 0] = False
    run = np.broadcast_to(r[:, None], (n_runs, per_run)).astype(np.int32).copy()
    run[:, 0] = -1
    q = ik(xyz)
    q[:, 0] = np.unwrap(q[:, 0])
    q[:, 5] = -q[:, 0] + 0.2 * xyz[:, 0]
    return Trajectory(xyz_m=xyz, quat_wxyz=np.tile([0.0, 1.0, 0.0, 0.0], (M, 1)),
                      normal=np.tile([0, 0, 1.0], (M, 1)), tilt_deg=np.zeros(M), q_rad=q,
                      extrude=ext.ravel(), layer=np.repeat(r // 10, per_run).astype(np.int32),
                      run=run.ravel(), feed_m_s=np.full(M, 0.04), e_per_m=np.full(M, 33.0),
                      source_row=np.arange(M), branch=np.zeros(M, np.int8), unreachable=np.zeros(M, np.int8))


def main() -> None:
    lim = TimingLimits(vel_rad_s=np.radians([175, 175, 175, 250, 250, 360]), acc_rad_s2=np.full(6, 10.0),
                       tcp_acc_m_s2=2.0)
    travel = TravelSpec(ik=ik, fk=fk)
    solver = "toppra" if "--toppra" in sys.argv else "reachability"
    sizes = (100_000,) if solver == "toppra" else (100_000, 1_000_000)
    reps = 3
    trajs = {n: part(n // 1000) for n in sizes}
    best = {n: np.inf for n in sizes}
    last = {}
    travel_best = {n: np.inf for n in sizes}
    legs = {}
    inner = timing._time_travels
    clock = {}

    def time_travels(*a, **k):
        t0 = time.perf_counter()
        out = inner(*a, **k)
        clock["travel"] = time.perf_counter() - t0
        clock["legs"] = out["legs"]["travel"].size
        return out

    timing._time_travels = time_travels
    print(f"load average before: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    # sizes interleaved and the best of a few runs each: the machine is shared, and the minimum
    # is the least disturbed run; interleaving keeps a burst of load from hitting one size only
    for _ in range(reps):
        for n in sizes:
            t0 = time.perf_counter()
            last[n] = time_trajectory(trajs[n], lim, travel, solver=solver)
            best[n] = min(best[n], time.perf_counter() - t0)
            travel_best[n] = min(travel_best[n], clock["travel"])
            legs[n] = clock["legs"]
    print(f"load average after:  {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    for n in sizes:
        out, rep = last[n]
        dt = best[n]
        print(f"{solver}: {n:>9,} points  {dt:7.2f} s  {dt / n * 1e6:6.2f} us/point  grid {rep.grid_points:,}  "
              f"rows out {len(out):,}  within 2 %: {rep.within_tol_fraction:.4f}  dips {len(rep.dips)}  "
              f"chained {rep.chained_travels}  cycle {rep.cycle_s:.0f} s")
        print(f"  travel timing {travel_best[n]:.3f} s for {legs[n]:,} ruckig legs "
              f"({travel_best[n] / max(legs[n], 1) * 1e6:.0f} us/leg); planned travel {rep.travel_s:.1f} s")
    if len(sizes) == 2:
        print(f"per-point cost 1M / 100k: {best[1_000_000] / 1_000_000 / (best[100_000] / 100_000):.2f}")


if __name__ == "__main__":
    main()
