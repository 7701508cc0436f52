"""End-to-end scaling: `plan_gcode` + `write_outputs` on synthetic non-planar parts of about 10k,
100k and 1M extrusion points.

Run: python experiments/bench_scaling.py [--sizes 10000,100000,1000000]
     [--profile auto|always|never] [--json experiments/scaling.json] [--md experiments/scaling.md]

The parts are planner.synth spherical caps on a square (perimeters + raster infill, planar base
and fill layers, non-planar top layers split every 0.5 mm); the part grows in side length and in
top layers with the target. Generating the G-code is not timed and runs in a process of its own
(--generate). Each size is planned in a fresh Python process (--child), so its peak RSS
(getrusage ru_maxrss) belongs to that size alone: the parent never imports the planner, and
ru_maxrss starts from the parent's RSS at fork. Per stage: wall seconds (PlanResult.stage_s),
CPU seconds and the peak RSS so far (marked through plan_gcode's progress_for hook). Writes the
JSON and the markdown table and prints the table; the load average is recorded because the
machine is shared. The bar: 1M points end to end <= 90 s and <= 4 GB peak, and the per-point
cost at 1M at most 1.3 x that at 100k; where a size breaks it, that size is run again under
cProfile (top entries by own time) with an RSS sampler that records the call stack at the peak.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# target points -> (side mm, non-planar top layers); about 5 x side^2 points per top layer
PARTS = {10_000: (28.0, 2), 100_000: (70.0, 4), 1_000_000: (150.0, 9)}
BAR_S, BAR_GB, BAR_RATIO = 90.0, 4.0, 1.3
STAGES = ("cell", "read", "normals", "orient", "reduce", "collision", "timing", "rapid", "export")


def part_for(target: int) -> tuple[float, int]:
    if target in PARTS:
        return PARTS[target]
    # other sizes: same shape family, side from the points-per-layer estimate
    k = max(2, min(9, round(target / 110_000)))
    return float(round((target / (5.0 * k)) ** 0.5, 1)), k


def write_part(target: int, path: Path) -> dict:
    from planner.synth import make_part
    side, k = part_for(target)
    part = make_part("sphere", "square", size_mm=side, n_nonplanar=k)
    path.write_text(part.gcode)
    return dict(part.info, side_mm=side, gcode_mb=path.stat().st_size / 1e6)


# ---- child: one size, one process ----------------------------------------------------------------

def watch_peak(stop, out: dict, main_id: int, period_s: float = 0.005) -> None:
    """Poll this process's RSS; at every new maximum keep the main thread's Python stack, so the
    peak can be attributed to a function (cProfile says nothing about memory)."""
    import traceback
    page = os.sysconf("SC_PAGE_SIZE")
    best = 0
    with open("/proc/self/statm") as f:
        while not stop.is_set():
            f.seek(0)
            rss = int(f.read().split()[1]) * page
            if rss > best:
                best = rss
                frame = sys._current_frames().get(main_id)
                if frame is not None:
                    out["stack"] = [f"{Path(fs.filename).name}:{fs.lineno}({fs.name})"
                                    for fs in traceback.extract_stack(frame)][-10:]
                out["rss_mb"] = rss / 2**20
            stop.wait(period_s)


def child(gcode: str, outdir: str, profile_out: str | None) -> None:
    import resource

    def peak_mb() -> float:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0   # Linux: KiB

    def run() -> dict:
        from planner.pipeline import plan_gcode, write_outputs
        # plan_gcode asks for each stage's progress callback just before running the stage: that
        # marks the stage boundaries for the peak RSS and CPU seconds (load-independent) per stage
        marks: list[tuple[str, float, float]] = []

        def progress_for(stage: str):
            marks.append((stage, peak_mb(), time.process_time()))
            return None

        t0, c0 = time.perf_counter(), time.process_time()
        res = plan_gcode(gcode, progress_for=progress_for)
        t1 = time.perf_counter()
        marks.append(("write", peak_mb(), time.process_time()))
        paths = write_outputs(res, outdir)
        t2, c2 = time.perf_counter(), time.process_time()
        marks.append(("end", peak_mb(), c2))
        stage_s = dict(res.stage_s)
        stage_s["export"] = (t2 - t1) - stage_s.get("rapid", 0.0)
        # the stage that ends at a mark: before "read" is the cell, before "normals" the read...
        # (reduce and collision ask for no progress bar: their CPU and peak count in "orient")
        ends = {"read": "cell", "normals": "read", "orient": "normals", "timing": "orient",
                "write": "timing" if res.timing is not None else "orient", "end": "write"}
        peak_by_stage = {ends[m[0]]: m[1] for m in marks}
        cpu, prev = {}, c0
        for m in marks:
            cpu[ends[m[0]]] = m[2] - prev
            prev = m[2]
        return dict(points=int(res.orient.points), rows=int(len(res.toolpath)),
                    layers=int(res.toolpath.n_layers), runs=int(res.toolpath.n_runs),
                    feasible=bool(res.feasible), unreachable=int(res.orient.unreachable_count),
                    cycle_s=None if res.timing is None else float(res.timing.cycle_s),
                    stage_s=stage_s, orient_stage_s=dict(res.orient.stage_s),
                    stage_cpu_s=cpu, peak_rss_mb_after=peak_by_stage,
                    plan_s=t1 - t0, write_s=t2 - t1, total_s=t2 - t0, cpu_s=c2 - c0,
                    out_mb=sum(p.stat().st_size for p in paths) / 1e6)

    if profile_out:
        import cProfile
        import threading
        peak: dict = {}
        stop = threading.Event()
        watcher = threading.Thread(target=watch_peak, args=(stop, peak, threading.get_ident()),
                                   daemon=True)
        watcher.start()
        prof = cProfile.Profile()
        try:
            out = prof.runcall(run)
        finally:
            stop.set()
            watcher.join()
        prof.dump_stats(profile_out)
        out["peak_stack"] = peak
    else:
        out = run()
    out["peak_rss_mb"] = peak_mb()
    print("RESULT " + json.dumps(out))


def generate(target: int, path: Path) -> dict:
    """The part's G-code, written by a separate process: the parent stays small, and a child's
    ru_maxrss (which starts from the parent's RSS at fork) is its own."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--generate", str(target), str(path)]
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    if p.returncode != 0:
        raise RuntimeError(f"generating {target} points failed:\n{p.stderr[-4000:]}")
    return json.loads([ln for ln in p.stdout.splitlines() if ln.startswith("RESULT ")][-1][7:])


def run_child(gcode: Path, outdir: Path, profile_out: Path | None = None) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", str(gcode), str(outdir)]
    if profile_out:
        cmd += ["--profile-out", str(profile_out)]
    t = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    wall = time.perf_counter() - t
    if p.returncode != 0:
        raise RuntimeError(f"child failed ({p.returncode}) for {gcode}:\n{p.stderr[-4000:]}")
    line = [ln for ln in p.stdout.splitlines() if ln.startswith("RESULT ")][-1]
    out = json.loads(line[len("RESULT "):])
    out["process_wall_s"] = wall        # includes interpreter start and imports
    return out


def profile_top(stats_file: Path, n: int = 15) -> list[dict]:
    import pstats
    st = pstats.Stats(str(stats_file))
    rows = []
    for (file, line, func), (cc, nc, tt, ct, _) in st.stats.items():
        rows.append(dict(function=f"{Path(file).name}:{line}({func})", calls=int(nc),
                         tottime_s=float(tt), cumtime_s=float(ct)))
    rows.sort(key=lambda r: r["tottime_s"], reverse=True)
    return rows[:n]


# ---- parent -------------------------------------------------------------------------------------

def markdown(report: dict) -> str:
    res = report["results"]
    lines = [
        "# End-to-end scaling (`plan_gcode` + `write_outputs`)",
        "",
        f"Machine: {report['machine']['cpus']} CPUs, Python {report['machine']['python']}; "
        f"shared with other jobs (load average 1/5/15 min at start "
        f"{'/'.join(f'{v:.2f}' for v in report['loadavg_start'])}, at end "
        f"{'/'.join(f'{v:.2f}' for v in report['loadavg_end'])}).",
        f"Command: `{report['command']}`",
        "",
        "Parts: synthetic spherical cap on a square (planner.synth), default cell and options; "
        "one fresh process per size. Seconds per stage; 'export' = CSV + report JSON/HTML; "
        "'total' = plan_gcode + write_outputs (no interpreter start or imports); 'CPU s' = process "
        "time of the same span.",
        "",
        "| target | points | G-code rows | layers | " + " | ".join(STAGES)
        + " | total s | CPU s | us/point | peak RSS MB | load 1 min | feasible |",
        "|" + "---|" * (len(STAGES) + 10),
    ]
    for r in res:
        st = r["stage_s"]
        lines.append(
            f"| {r['target']:,} | {r['points']:,} | {r['rows']:,} | {r['layers']} | "
            + " | ".join(f"{st.get(s, 0.0):.2f}" for s in STAGES)
            + f" | {r['total_s']:.2f} | {r['cpu_s']:.2f} | {r['us_per_point']:.1f} | "
            f"{r['peak_rss_mb']:.0f} | "
            f"{r['loadavg_before'][0]:.2f} | {'yes' if r['feasible'] else 'NO'} |")
    lines += ["", "Orientation sub-stages (s): " + "; ".join(
        f"{r['target']:,}: " + ", ".join(f"{k} {v:.2f}" for k, v in r["orient_stage_s"].items())
        for r in res), ""]
    lines += ["CPU seconds per stage (process time: less sensitive to the machine's load than the "
              "wall seconds above): " + "; ".join(
                  f"{r['target']:,}: " + ", ".join(f"{k} {v:.2f}" for k, v in r["stage_cpu_s"].items())
                  for r in res), ""]
    lines += ["Peak RSS (MB) at the end of each stage: " + "; ".join(
        f"{r['target']:,}: " + ", ".join(f"{k} {v:.0f}" for k, v in r["peak_rss_mb_after"].items())
        for r in res), ""]
    b = report["bar"]
    lines.append("Bar: " + "; ".join(b["checks"]) + f" -> **{'PASS' if b['pass'] else 'FAIL'}**")
    for prof in report.get("profiles", []):
        lines += ["", f"cProfile of the {prof['target']:,}-point run (top by own time):", "",
                  "| function | calls | own s | cumulative s |", "|---|---|---|---|"]
        lines += [f"| `{p['function']}` | {p['calls']:,} | {p['tottime_s']:.2f} | "
                  f"{p['cumtime_s']:.2f} |" for p in prof["top"]]
        if any("_thread.lock" in p["function"] for p in prof["top"]):
            lines += ["", "cProfile follows the main thread only: `acquire` of `_thread.lock` is the "
                      "main thread waiting for worker threads (planner.normals triangulates layers "
                      "in a thread pool), whose own work does not appear above."]
        pk = prof.get("peak_stack") or {}
        if pk.get("stack"):
            lines += ["", f"Peak RSS of that run ({pk['rss_mb']:.0f} MB, sampled every 5 ms) was "
                      "reached in (innermost first, each called from the next): " + " <- ".join(
                          f"`{f}`" for f in reversed(pk["stack"]))]
    return "\n".join(lines) + "\n"


def check_bar(res: list[dict]) -> dict:
    by = {r["target"]: r for r in res}
    checks, ok, breaking = [], True, set()
    if 1_000_000 in by:
        r = by[1_000_000]
        t_ok, m_ok = r["total_s"] <= BAR_S, r["peak_rss_mb"] <= BAR_GB * 1024
        checks.append(f"1M end to end {r['total_s']:.1f} s (<= {BAR_S:g}: {'ok' if t_ok else 'NO'})")
        checks.append(f"peak {r['peak_rss_mb'] / 1024:.2f} GB (<= {BAR_GB:g}: "
                      f"{'ok' if m_ok else 'NO'})")
        ok &= t_ok and m_ok
        if not (t_ok and m_ok):
            breaking.add(1_000_000)
    if 1_000_000 in by and 100_000 in by:
        ratio = by[1_000_000]["us_per_point"] / by[100_000]["us_per_point"]
        r_ok = ratio <= BAR_RATIO
        checks.append(f"per-point cost 1M / 100k = {ratio:.2f} (<= {BAR_RATIO:g}: "
                      f"{'ok' if r_ok else 'NO'})")
        ok &= r_ok
        if not r_ok:
            breaking.add(1_000_000)
        cpu = ((by[1_000_000]["cpu_s"] / by[1_000_000]["points"])
               / (by[100_000]["cpu_s"] / by[100_000]["points"]))
        checks.append(f"(for information: per-point CPU seconds 1M / 100k = {cpu:.2f}, "
                      f"1M CPU {by[1_000_000]['cpu_s']:.1f} s)")
    if not checks:
        checks.append("needs the 100k and 1M sizes")
    return {"pass": bool(ok), "checks": checks, "breaking_targets": sorted(breaking)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="10000,100000,1000000")
    ap.add_argument("--json", default=str(ROOT / "experiments" / "scaling.json"))
    ap.add_argument("--md", default=str(ROOT / "experiments" / "scaling.md"))
    ap.add_argument("--profile", choices=("auto", "always", "never"), default="auto",
                    help="cProfile the sizes that break the bar (auto), every size, or none")
    ap.add_argument("--child", nargs=2, metavar=("GCODE", "OUTDIR"), help=argparse.SUPPRESS)
    ap.add_argument("--profile-out", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--generate", nargs=2, metavar=("TARGET", "PATH"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.generate:
        print("RESULT " + json.dumps(write_part(int(args.generate[0]), Path(args.generate[1]))))
        return
    if args.child:
        child(args.child[0], args.child[1], args.profile_out)
        return

    targets = [int(v) for v in args.sizes.split(",")]
    report = {"command": "python experiments/bench_scaling.py " + " ".join(sys.argv[1:]),
              "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                          "platform": platform.platform()},
              "loadavg_start": list(os.getloadavg()), "bar": {}, "results": [], "profiles": []}
    with tempfile.TemporaryDirectory(prefix="nps_scaling_") as tmp:
        tmp = Path(tmp)
        parts = {}
        for target in targets:
            gcode = tmp / f"sphere_{target}.gcode"
            info = generate(target, gcode)
            parts[target] = (gcode, info)
            la = list(os.getloadavg())
            out = run_child(gcode, tmp / f"out_{target}")
            out.update(target=target, part=info, loadavg_before=la,
                       us_per_point=1e6 * out["total_s"] / max(out["points"], 1))
            report["results"].append(out)
            print(f"{target:>9,}: {out['points']:,} points, {out['total_s']:.2f} s, "
                  f"{out['us_per_point']:.1f} us/point, peak {out['peak_rss_mb']:.0f} MB "
                  f"(load {la[0]:.2f})", file=sys.stderr)
        report["bar"] = check_bar(report["results"])
        to_profile = (targets if args.profile == "always" else
                      report["bar"]["breaking_targets"] if args.profile == "auto" else [])
        for target in to_profile:
            stats = tmp / f"prof_{target}.pstats"
            out = run_child(parts[target][0], tmp / f"prof_out_{target}", stats)
            report["profiles"].append({"target": target, "top": profile_top(stats),
                                       "peak_stack": out.get("peak_stack", {})})
    report["loadavg_end"] = list(os.getloadavg())
    text = markdown(report)
    Path(args.json).write_text(json.dumps(report, indent=1) + "\n")
    Path(args.md).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
