"""Seconds to read and estimate normals for a synthetic part of about a million extrusion points.

    python experiments/bench_normals.py [--size 165] [--nonplanar 10] [--surface sphere] [--outline ring]
    python experiments/bench_normals.py --surface wave --size 190 --nonplanar 3 --base 4   # the clean wave

Most of the points sit on non-planar layers (the expensive case: planar layers are exact and cheap).
"wave" (this script's own surface) is a short wave, 2 mm high with a 20 mm period: a quadric disc
fit leaves about 0.005 mm of the surface's own shape, which the old noise check took for noise.
"plain" is the per-layer Delaunay method without any filtering or fit (`seed_normals`) on the same
points: reading plus our normals should take no longer than it (the bar line). `--repeat N` runs
read, normals and plain N times each, interleaved, and keeps each one's fastest wall time (the
machine is shared: the fastest run is the one least disturbed) and its CPU time.
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from planner.normals import NormalOptions, estimate_normals, seed_normals
from planner import synth
from planner.synth import make_part, score_normals

_W = 2 * np.pi / 20.0
synth.SURFACES.setdefault("wave", synth.Surface(
    "wave", lambda x, y, s: 2.0 * (1.0 + np.sin(_W * x) * np.cos(_W * y)),
    lambda x, y, s: (2.0 * _W * np.cos(_W * x) * np.cos(_W * y), -2.0 * _W * np.sin(_W * x) * np.sin(_W * y)),
    "2 mm high, 20 mm period (bench only)"))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=float, default=165.0)
    ap.add_argument("--nonplanar", type=int, default=10)
    ap.add_argument("--method", default="fit", help="our method: fit (default) or delaunay")
    ap.add_argument("--surface", default="sphere")
    ap.add_argument("--outline", default="ring")
    ap.add_argument("--base", type=int, default=2, help="planar base layers")
    ap.add_argument("--noise", type=float, default=0.0, help="z noise (mm) on the non-planar layers")
    ap.add_argument("--no-plain", action="store_true", help="skip timing the plain Delaunay method")
    ap.add_argument("--repeat", type=int, default=1, help="interleaved runs of each step, fastest kept")
    a = ap.parse_args()
    t = time.perf_counter()
    part = make_part(a.surface, a.outline, size_mm=a.size, n_nonplanar=a.nonplanar, n_base=a.base,
                     noise_mm=a.noise)
    t_gen = time.perf_counter() - t
    rows = part.points()
    on = part.nonplanar_layer[part.point_layer(rows)]
    print(f"part: {len(rows):,} extrusion points ({on.sum():,} on {part.nonplanar_layer.sum()} non-planar "
          f"layers), {len(part.gcode) / 1e6:.1f} MB G-code, generated in {t_gen:.1f} s")
    tp = part.to_toolpath()
    best: dict = {}     # step -> fastest wall seconds
    cpu: dict = {}      # step -> CPU seconds of that run

    def timed(name, fn):
        t, c = time.perf_counter(), time.process_time()
        out = fn()
        wall, c = time.perf_counter() - t, time.process_time() - c
        if name not in cpu or wall < best[name]:
            best[name], cpu[name] = wall, c
        return out

    from planner.gcode import read_gcode
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "bench.gcode"
        path.write_text(part.gcode)
        for _ in range(max(1, a.repeat)):
            tp_read = timed("read", lambda: read_gcode(path))
            if len(tp_read.extrusion_points()) == len(rows):
                tp = tp_read
            nr = timed("normals", lambda: estimate_normals(tp, NormalOptions(method=a.method)))
            if not a.no_plain:
                timed("plain", lambda: seed_normals(tp))
    read_s, normals_s, plain_s = best.get("read"), best["normals"], best.get("plain")
    for w in nr.warnings:
        print(f"warning: {w}")
    # the reader may keep rows the synth does not (E-only moves): extrusion points line up in order
    s = score_normals(part, rows, nr.normal).summary()
    runs = f", fastest of {a.repeat}" if a.repeat > 1 else ""
    print(f"read:    {read_s:.2f} s (CPU {cpu['read']:.2f} s{runs})")
    print(f"normals: {normals_s:.2f} s (CPU {cpu['normals']:.2f} s; {1e6 * normals_s / len(rows):.1f} us per "
          f"point, method {a.method})")
    print(f"total:   {read_s + normals_s:.2f} s")
    if plain_s is not None:
        print(f"plain:   {plain_s:.2f} s (CPU {cpu['plain']:.2f} s; per-layer Delaunay normals alone, "
              f"seed_normals)")
        ratio = (read_s + normals_s) / plain_s
        print(f"bar:     read + normals / plain = {ratio:.2f} (<= 1: {'ok' if ratio <= 1 else 'NOT met'})")
    print(f"check:   interior mean {s['interior']['mean']:.3f} deg, max {s['interior']['max']:.2f}; "
          f"outline max {s['outline']['max']:.2f} deg")


if __name__ == "__main__":
    np.seterr(all="ignore")
    main()
