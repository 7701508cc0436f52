"""Normal accuracy on the analytic parts: the seed's method against ours, as a markdown table.

    python experiments/normals_accuracy.py [--size 40] [--noise 0 0.02]

Angle error (deg) against the exact normals, on the non-planar layers only; "interior" = points
more than 1 mm inside the outline, "outline" = within 1 mm of it (outer edge, hole edge, U mouth).
0.45 mm raster, 0.3 mm layers, coordinates rounded to 0.001 mm, optional Gaussian z noise.
"ours" is the default (`delaunay`, which switches noisy layers to the local fit by itself).

Then the spiral vases (`planner.synth_vase`, 30 mm diameter, 20 mm wall on a 0.9 mm solid bottom),
scored against their exact deposition directions on the spiral: "outline" there is the first and
last millimetre of the wall's height; the outline column says how the layers are marked (a layer
per turn, or one layer for the whole spiral).
"""
from __future__ import annotations

import argparse

from planner.normals import NormalOptions, estimate_normals, seed_normals
from planner.synth import OUTLINES, SURFACES, make_part, score_normals
from planner.synth_vase import VASES, make_vase


def _cells(s: dict) -> str:
    i, o = s["interior"], s["outline"]
    return f"{i['mean']:.2f} / {i['p99']:.2f} / {i['max']:.2f} | {o['p99']:.2f} / {o['max']:.2f}"


def _row(label: str, part, method: str) -> str:
    tp = part.to_toolpath()
    seed = seed_normals(tp)
    ours = estimate_normals(tp, NormalOptions(method=method))
    return (f"| {label} | {_cells(score_normals(part, seed.rows, seed.normal).summary())} | "
            f"{_cells(score_normals(part, ours.rows, ours.normal).summary())} |")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=float, default=40.0)
    ap.add_argument("--noise", type=float, nargs="*", default=[0.0, 0.02])
    ap.add_argument("--method", default="fit", help="our method: fit (default) or delaunay")
    ap.add_argument("--no-vases", action="store_true", help="leave out the spiral vase rows")
    a = ap.parse_args()
    print("| surface | outline | z noise mm | seed: interior mean / p99 / max | seed: outline p99 / max "
          "| ours: interior mean / p99 / max | ours: outline p99 / max |")
    print("|---|---|---|---|---|---|---|")
    for noise in a.noise:
        for sname in SURFACES:
            for oname in OUTLINES:
                part = make_part(sname, oname, size_mm=a.size, noise_mm=noise, seed=0)
                print(_row(f"{sname} | {oname} | {noise:g}", part, a.method))
    if a.no_vases:
        return
    for layers in ("turns", "one"):
        for shape in VASES:
            marks = "layer per turn" if layers == "turns" else "one layer"
            print(_row(f"vase {shape} | spiral, {marks} | 0", make_vase(shape, layers=layers), a.method))


if __name__ == "__main__":
    main()
