"""Why the NX CAM part's normals turn fast along its beads, and where the tool axis leaves them.

    python experiments/nx_passes.py [--gcode FILE]

The part of `public/prusaslicer_support_plus_nxcam_nonplanar.gcode` is one layer comment of
stacked curved layers, split into passes (README "Stacked sheets under one layer comment"). Per
kind of pass (rasters: the passes of more than 1000 points; wall passes: directed from beneath;
small sheet passes: the shaft's few rows) this prints:

- the normal's turn between neighbouring points along the beads (median, share over 3 and 10 deg)
  and how much of it reverses (a point whose two turns, to the point before and after, undo each
  other: t(i-1, i+1) < (t(i-1, i) + t(i, i+1)) / 2 over triples turning 2 deg or more): jitter
  reverses, a surface's curvature does not;
- on the rasters, by position from the end of the run (0 = its first / last point), the
  normal's tilt and its angle to the plane perpendicular to the path (0 for a normal of the
  surface the bead lies on);
- the deviation of the orientation stage's axis (its axis smoothing at the default options, no
  joints) from the clipped normal, by kind and by position from the run's end;
- the sheet fit's noise probe on the raster passes: the share of probes whose 1.5 mm disc holds
  too few points for a quadric (fewer than 4 per term: the fit is a plane there) and the median
  residual of those that hold enough;
- what-ifs: every wall direction exactly vertical across its track (what a perfect walls stage
  could give), the 1 mm sheet fit instead of the noise-switched wide one, and other smoothing
  lengths of the axis stage (`--smooth`, `--smooth-turn`).
"""
from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from planner.gcode import read_gcode
from planner.normals import NormalOptions, estimate_normals
from planner.normals.fit import quadric_fit
from planner.normals.passes import split_passes
from planner.normals.walls import tangents
from planner.orient.axis import plan_axes
from planner.orient.options import OrientOptions
from planner.orient.plan import groups_of

DEFAULT = (Path(__file__).resolve().parents[2] / "shared" / "data" / "gcode" / "public"
           / "prusaslicer_support_plus_nxcam_nonplanar.gcode")
RASTER_POINTS = 1000


def _deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=1), -1.0, 1.0)))


def _passes(tp, rows: np.ndarray, last: np.ndarray) -> np.ndarray:
    """Pass index of every point of the last layer (-1 elsewhere), as the normals stage splits it."""
    layer = int(tp.layer.max())
    seg = np.flatnonzero(tp.extrude)
    seg = seg[(seg > 0) & (tp.layer[seg] == layer)]
    ids = np.unique(tp.run[seg])
    pass_of = split_passes(tp.xyz_mm[seg - 1], tp.xyz_mm[seg], tp.run[seg])
    nxt = np.minimum(rows + 1, len(tp) - 1)
    run = np.where(tp.extrude[rows], tp.run[rows], tp.run[nxt])
    out = np.full(len(rows), -1)
    out[last] = pass_of[np.clip(np.searchsorted(ids, run[last]), 0, ids.size - 1)]
    return out


def _deviation(tp, rows, n, group, smooth_mm: float, curve_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Angle (deg) of the axis stage's tool axis from -n, and the points inside the cone."""
    axis, clipped = plan_axes(n, tp.xyz_mm[rows], group, OrientOptions().max_tilt_deg, smooth_mm,
                              curve_mm, 0.0)
    return _deg(axis, -n), ~clipped


def _tilt_off_plane(n: np.ndarray, tangent: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Tilt from vertical, and angle off the plane across the path (0: perpendicular to it), deg."""
    tilt = np.degrees(np.arccos(np.clip(n[:, 2], -1, 1)))
    return tilt, np.abs(90.0 - np.degrees(np.arccos(np.clip(np.sum(n * tangent, axis=1), -1, 1))))


def _line(label: str, dev: np.ndarray, inside: np.ndarray) -> str:
    d = dev[inside]
    return f"{label}: deviation mean / p95 {d.mean():.2f} / {np.percentile(d, 95):.2f} deg"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--gcode", type=Path, default=DEFAULT)
    a = ap.parse_args()
    if not a.gcode.exists():
        print(f"{a.gcode} not present: nothing to measure")
        return
    tp = read_gcode(a.gcode)
    t = time.perf_counter()
    nr = estimate_normals(tp)
    print(f"normals: {len(nr.rows):,} points in {time.perf_counter() - t:.1f} s")
    order = np.argsort(nr.rows, kind="stable")
    rows, n, wall = nr.rows[order], nr.normal[order], nr.wall[order]
    nxt = np.minimum(rows + 1, len(tp) - 1)
    lay = np.where(tp.extrude[rows], tp.layer[rows], tp.layer[nxt])
    last = lay == lay.max()
    pas = _passes(tp, rows, last)
    size = np.bincount(pas[last])
    raster = last & np.isin(pas, np.flatnonzero(size > RASTER_POINTS))
    kinds = {"rasters": raster, "wall passes": last & ~raster & wall,
             "small sheet passes": last & ~raster & ~wall}
    print(f"layer {lay.max()}: {last.sum():,} points in {size.size} passes")
    group = groups_of(tp, rows)
    same = group[1:] == group[:-1]
    turn = _deg(n[1:], n[:-1])
    t02 = _deg(n[2:], n[:-2])
    both = turn[:-1] + turn[1:]
    triple = same[:-1] & same[1:] & (both >= 2.0)
    reverses = triple & (t02 < 0.5 * both)
    new = np.r_[True, ~same]
    start = np.flatnonzero(new)
    gid = np.cumsum(new) - 1
    length = np.bincount(gid)
    pos = np.arange(len(group)) - start[gid]
    from_end = np.minimum(pos, length[gid] - 1 - pos)
    o = OrientOptions()
    dev, inside = _deviation(tp, rows, n, group, o.smooth_mm, o.curve_mm)
    print(_line("all points", dev, inside))
    on_layer = same & last[1:]
    print(f"layer {lay.max()}: turn along the beads median {np.median(turn[on_layer]):.2f} deg, "
          f"> 3 deg {np.mean(turn[on_layer] > 3):.0%}, > 10 deg {np.mean(turn[on_layer] > 10):.0%}")
    for name, m in kinds.items():
        tm = same & m[1:]
        rm = triple & m[1:-1]
        share = dev[inside & m].sum() / dev[inside].sum()
        back = reverses & rm
        back_deg = float(np.median(both[back])) if back.any() else 0.0
        print(f"{name}: {m.sum():,} points; turn along the beads median {np.median(turn[tm]):.2f} deg, "
              f"> 3 deg {np.mean(turn[tm] > 3):.0%}, > 10 deg {np.mean(turn[tm] > 10):.0%}; "
              f"reversing {back.sum() / max(rm.sum(), 1):.1%} of {rm.sum():,} turning triples "
              f"(their two turns add up to {back_deg:.1f} deg at the median); "
              + _line("axis", dev, inside & m) + f", {share:.0%} of the sum")
    tan = tangents(tp, rows)
    tilt, off_plane = _tilt_off_plane(n, tan)
    for k in range(5):
        m = raster & (from_end == k)
        print(f"  rasters, point {k} from the run's end: {m.sum():,} points, tilt {tilt[m].mean():.1f} deg, "
              f"off the plane across the path {off_plane[m].mean():.1f} deg, "
              + _line("axis", dev, inside & m))
    # the noise probe of a raster pass, as the sheet stage runs it (real points, 1.5 mm discs)
    big = np.flatnonzero(size > RASTER_POINTS)
    share, resid = [], []
    for p in big[:: max(1, big.size // 8)]:
        real = tp.xyz_mm[rows[pas == p]]
        tree = cKDTree(real[:, :2])
        probe = real[np.linspace(0, len(real) - 1, min(len(real), 300)).astype(np.int64)]
        f = quadric_fit(real, tree, probe, 1.5, residuals=True)
        full = f.count >= 24
        share.append(1 - full.mean())
        resid.append((np.median(f.rms), np.median(f.rms[full]) if full.any() else np.nan))
    r = np.array(resid)
    print(f"noise probe on {len(share)} raster passes: {np.mean(share):.0%} of the probes fit a plane "
          f"(fewer than 24 points in 1.5 mm); median residual {np.median(r[:, 0]):.3f} mm, "
          f"{np.nanmedian(r[:, 1]):.3f} mm over the probes that fit a quadric")
    # what-ifs
    up = np.array([0.0, 0.0, 1.0])
    v = up - tan[:, 2:3] * tan
    n_up = n.copy()
    n_up[wall] = v[wall] / np.linalg.norm(v[wall], axis=1, keepdims=True)
    print(_line("what-if: every wall direction vertical across its track",
                *_deviation(tp, rows, n_up, group, o.smooth_mm, o.curve_mm)))
    t = time.perf_counter()
    fine = estimate_normals(tp, replace(NormalOptions(), noise_switch_mm=0.0))
    n_fine = fine.normal[np.argsort(fine.rows, kind="stable")]
    dev_f, in_f = _deviation(tp, rows, n_fine, group, o.smooth_mm, o.curve_mm)
    tilt_f, off_f = _tilt_off_plane(n_fine, tan)
    for k in range(2):
        m = raster & (from_end == k)
        print(f"  1 mm fit, rasters point {k} from the run's end: tilt {tilt_f[m].mean():.1f} deg, "
              f"off the plane across the path {off_f[m].mean():.1f} deg")
    print(_line(f"what-if: the 1 mm fit, no noise switch ({time.perf_counter() - t:.1f} s), "
                f"{(~in_f).sum():,} points outside the cone", dev_f, in_f))
    for smooth, curve in ((0.0, 2.0), (0.0, 1.0), (0.5, 0.5)):
        print(_line(f"what-if: --smooth {smooth:g} --smooth-turn {curve:g}",
                    *_deviation(tp, rows, n, group, smooth, curve)))


if __name__ == "__main__":
    main()
