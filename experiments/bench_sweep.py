"""nps sweep and --place auto, measured.

1. A study of 24 plans on the sample files (2 parts x 3 smoothing lengths x 2 tilt limits x 2
   cells): wall time on a LocalCluster of 1 worker and of 2 workers (ratio), and the overhead per
   task against `nps plan` run in a loop on the same 24 combinations. Writes the study's figure
   to docs/sweep_study.png.
2. --place auto on hard cells (small robot, wrist-singular straight nozzle, edge of reach):
   placement found, feasibility and margins against --place center, seconds.

Run: .venv/bin/python experiments/bench_sweep.py [--skip-loop] [--skip-place]
Prints markdown tables; run it once (it takes minutes on 2 cores).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "gcode"
PARTS = ["fork-nonplanar/wing.gcode", "public/fork_wave_no_ironing.gcode"]
GRID = {"smooth": [0.0, 1.5, 4.0], "max_tilt": [20.0, 40.0],
        "cell": ["irb4600_angled", "irb4600_straight"]}
FIXED = {"no_rapid": True}
HARD = [  # (label, nps plan options)
    ("IRB 1200 on the IRB 4600 bed (small robot)", ["--robot", "irb1200"]),
    ("IRB 2600 on the IRB 4600 bed (edge of reach)", ["--robot", "irb2600"]),
    ("IRB 4600, straight nozzle (wrist-singular)", ["--cell", "irb4600_straight"]),
]
NPS = str(Path(sys.executable).parent / "nps")


def sweep_wall(study, workers: int) -> tuple[float, object]:
    from planner.sweep import run
    with tempfile.TemporaryDirectory() as out:
        t = time.perf_counter()
        df = run(study, outdir=out, workers=workers)
        return time.perf_counter() - t, df


def loop_wall(study) -> float:
    from planner.sweep import _argv, _plan_flags
    flags = _plan_flags()
    t = time.perf_counter()
    with tempfile.TemporaryDirectory() as out:
        for spec in study.plans():
            subprocess.run([NPS, "-q", "plan", spec.gcode_path, "-o", out,
                            *_argv(spec.options, flags)], check=False)
    return time.perf_counter() - t


def place_row(part: Path, opts: list[str], mode: str) -> dict:
    with tempfile.TemporaryDirectory() as out:
        t = time.perf_counter()
        rc = subprocess.run([NPS, "-q", "plan", str(part), "--no-rapid", "-o", out, "--place",
                             mode, *opts], check=False).returncode
        dt = time.perf_counter() - t
        rep = json.loads((Path(out) / f"{part.stem}_report.json").read_text())
    m = rep["metrics"]
    pl = m.get("placement")
    return {"exit": rc, "s": dt, "unreachable": m["unreachable_points"],
            "jm": min((v for v in m["orient"]["joint_margin_min_deg"] if v is not None),
                      default=float("nan")),
            "q5": m["orient"]["q5_min_abs_deg"] if m["orient"]["q5_min_abs_deg"] is not None
            else float("nan"),
            "cycle": m.get("cycle_time_s"),
            "where": (f"({pl['x_mm']:.0f}, {pl['y_mm']:.0f}) mm, {pl['rotation_deg']:.0f} deg, "
                      f"{pl['candidates']} candidates") if pl else "bed centre"}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--skip-loop", action="store_true", help="no `nps plan` loop")
    ap.add_argument("--skip-place", action="store_true", help="no --place auto table")
    args = ap.parse_args()
    files = [DATA / p for p in PARTS]
    if not all(f.is_file() for f in files):
        sys.exit(f"sample files not found under {DATA}")
    from planner.sweep import load_study, plot_smoothing
    study = load_study({"gcode": PARTS, "grid": GRID, "fixed": FIXED}, base_dir=DATA)
    n = len(study.plans())
    w1, df1 = sweep_wall(study, 1)
    w2, df2 = sweep_wall(study, 2)
    same = df1.drop(columns="seconds").equals(df2.drop(columns="seconds"))
    task_s = float(df2["seconds"].sum())
    print(f"| study | plans | 1 worker s | 2 workers s | ratio 2/1 | sum of task s | "
          f"tables equal |\n|---|---|---|---|---|---|---|\n"
          f"| {' + '.join(Path(p).stem for p in PARTS)} | {n} | {w1:.1f} | {w2:.1f} | "
          f"{w2 / w1:.2f} | {task_s:.1f} | {same} |")
    counts = df2["exit"].value_counts().sort_index().to_dict()
    # the ratio means little when other jobs share the cores: say how busy the machine was
    print(f"exit codes: {counts}; load average (1, 5, 15 min) at the end: "
          f"{', '.join(f'{v:.1f}' for v in os.getloadavg())} on {os.cpu_count()} cores")
    if not args.skip_loop:
        wl = loop_wall(study)
        print(f"\n`nps plan` in a loop over the same {n} combinations: {wl:.1f} s; overhead per "
              f"task of the 1-worker sweep: {(w1 - wl) / n:+.2f} s")
    fig = plot_smoothing(df2)
    fig.savefig(ROOT / "docs" / "sweep_study.png", dpi=80, metadata={"Software": None})
    print(f"\nwrote {ROOT / 'docs' / 'sweep_study.png'}")
    if args.skip_place:
        return
    part = files[0]
    print(f"\n--place auto on {PARTS[0]}:\n\n| cell | place | exit | unreachable | min joint "
          f"margin deg | min abs J5 deg | cycle s | where | s |\n|---|---|---|---|---|---|---|---|---|")
    for label, opts in HARD:
        for mode in ("center", "auto"):
            r = place_row(part, opts, mode)
            cyc = "—" if r["cycle"] is None else f"{r['cycle']:.1f}"
            print(f"| {label} | {mode} | {r['exit']} | {r['unreachable']:,} | {r['jm']:.1f} | "
                  f"{r['q5']:.1f} | {cyc} | {r['where']} | {r['s']:.1f} |", flush=True)


if __name__ == "__main__":
    main()
