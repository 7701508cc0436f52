"""Time the RAPID writer on a synthetic million-point trajectory (and read a sample back).

    python experiments/bench_rapid.py [--points 1000000] [--max-lines 20000]

Prints seconds (wall clock, and CPU time of this process in brackets: on a shared machine the
wall clock also counts other jobs) for the reduction, for rendering and for writing per extruder
mode, the number of modules and lines, and MB written. Reading back (planner.rapid_read) is pure Python and much slower, so
only the first few part modules are parsed as a check.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from rapid_synth import helix_trajectory  # noqa: E402

from planner.rapid import RapidCell, render_rapid, write_rapid  # noqa: E402
from planner.rapid_read import parse_module  # noqa: E402
from planner.reduce import reduce_points  # noqa: E402

CELL = RapidCell(robot_name="IRB 4600-60/2.05", tool_name="tNozzle", tcp_mm=(0, 0, 180),
                 tcp_quat_wxyz=(0.9659258, 0, 0.258819, 0), tool_mass_kg=3.0,
                 tool_cog_mm=(0, 0, 90), wobj_mm=(1500, 0, 300), wobj_quat_wxyz=(1, 0, 0, 0))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=1_000_000)
    ap.add_argument("--max-lines", type=int, default=20000)
    ap.add_argument("--modes", default="ao,triggspeed,do")
    args = ap.parse_args()

    n_runs = max(1, args.points // 2000)
    t0 = time.perf_counter()
    traj, conf = helix_trajectory(n_runs=n_runs, pts_per_run=args.points // n_runs, seed=0)
    print(f"synthetic trajectory: {len(traj):,} rows ({n_runs} runs) in "
          f"{time.perf_counter() - t0:.2f} s")
    # point reduction (planner/reduce.py) on the same rows: the stage before timing
    t0, c0 = time.perf_counter(), time.process_time()
    reduced, rep = reduce_points(traj)
    print(f"reduce: {rep.targets_before:,} -> {rep.targets_after:,} targets in "
          f"{time.perf_counter() - t0:.2f} s ({time.process_time() - c0:.2f} s CPU) (max "
          f"deviation {rep.max_path_dev_mm:.4f} mm, {rep.max_orient_dev_deg:.3f} deg)")
    for mode in args.modes.split(","):
        t0, c0 = time.perf_counter(), time.process_time()
        files = render_rapid("bench", traj, CELL, conf, max_lines=args.max_lines, extruder=mode)
        t_render = time.perf_counter() - t0
        c_render = time.process_time() - c0
        lines = sum(t.count("\n") for t in files.values())
        mb = sum(len(t) for t in files.values()) / 1e6
        with tempfile.TemporaryDirectory(prefix="nps_bench_rapid_") as tmp:
            t0 = time.perf_counter()
            write_rapid(tmp, "bench", traj, CELL, conf, max_lines=args.max_lines, extruder=mode)
            t_write = time.perf_counter() - t0
        t0 = time.perf_counter()
        sample = sorted(files)[:3]
        for name in sample:
            parse_module(files[name], name)
        t_parse = time.perf_counter() - t0
        print(f"{mode:>10}: render {t_render:.2f} s ({c_render:.2f} s CPU), render+write "
              f"{t_write:.2f} s, "
              f"{len(files)} modules, {lines:,} lines, {mb:.0f} MB; "
              f"parsed {len(sample)} modules in {t_parse:.2f} s")


if __name__ == "__main__":
    main()
