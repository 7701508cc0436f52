"""Normals against the exact ones of analytic parts, plus the corner cases of real input."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from planner.export import write_points_csv
from planner.normals import NormalOptions, _verify, estimate_normals, seed_normals
from planner.synth import make_part, score_normals
from planner.toolpath import Toolpath, runs_from_extrude

CLEAN = [("sphere", "ring"), ("sine", "u"), ("saddle", "square"), ("ramp", "ring"), ("sine", "ring")]


@pytest.fixture(scope="module")
def clean_parts():
    return {c: make_part(*c) for c in CLEAN}


def _check_unit_up(nr, tp):
    assert np.array_equal(nr.rows, tp.extrusion_points())
    assert np.allclose(np.linalg.norm(nr.normal, axis=1), 1.0, atol=1e-9)
    assert nr.normal[:, 2].min() > 0.0


@pytest.mark.parametrize("combo", CLEAN)
def test_accuracy_on_clean_parts(clean_parts, combo):
    p = clean_parts[combo]
    tp = p.to_toolpath()
    nr = estimate_normals(tp)
    _check_unit_up(nr, tp)
    s = score_normals(p, nr.rows, nr.normal).summary()
    i, o = s["interior"], s["outline"]
    assert i["n"] > 5000 and o["n"] > 1000
    assert i["mean"] <= 0.2 and i["p99"] <= 1.0 and i["max"] <= 2.0, s
    assert o["p99"] <= 3.0 and o["max"] <= 8.0, s
    assert nr.corrected == 0 and nr.warnings == ()


def test_fit_method_on_clean_part(clean_parts):
    p = clean_parts[("sphere", "ring")]
    nr = estimate_normals(p.to_toolpath(), NormalOptions(method="fit"))
    s = score_normals(p, nr.rows, nr.normal).summary()
    assert s["interior"]["p99"] <= 1.0 and s["outline"]["max"] <= 8.0, s


def test_planar_layers_are_exact(clean_parts):
    p = clean_parts[("sine", "u")]
    tp = p.to_toolpath()
    nr = estimate_normals(tp)
    assert np.array_equal(nr.planar_layer, ~p.nonplanar_layer)
    lay = p.point_layer(nr.rows)
    flat = ~p.nonplanar_layer[lay]
    assert flat.sum() > 1000
    assert np.all(nr.normal[flat] == [0.0, 0.0, 1.0])


def test_ring_hole_does_not_bend_normals(clean_parts):
    """Triangles across the hole are what ruins the seed's method; ours must not see them."""
    p = clean_parts[("sphere", "ring")]
    tp = p.to_toolpath()
    rows = tp.extrusion_points()
    xy = p.xyz_mm[rows, :2] - 100.0
    lay = p.point_layer(rows)
    hole_edge = p.nonplanar_layer[lay] & (np.hypot(*xy.T) < 0.2 * 40.0 + 1.0)
    assert hole_edge.sum() > 300
    ours = estimate_normals(tp)
    seed = seed_normals(tp)
    err = lambda n: np.degrees(np.arccos(np.clip(np.sum(n[hole_edge] * p.normal[rows][hole_edge], 1), -1, 1)))
    assert err(ours.normal).max() <= 3.0
    assert err(seed.normal).max() > 3.0 * err(ours.normal).max()   # the baseline does get bent


@pytest.mark.parametrize("combo", [("sphere", "square"), ("sine", "ring")])
def test_noise_switches_to_fit_and_meets_the_bar(combo):
    p = make_part(*combo, noise_mm=0.02, seed=1)
    tp = p.to_toolpath()
    nr = estimate_normals(tp)
    assert any("z noise" in w for w in nr.warnings)
    s = score_normals(p, nr.rows, nr.normal).summary()["interior"]
    assert s["mean"] <= 0.3 and s["p95"] <= 1.0, s
    # and the plain mesh (switch off) is visibly worse on the same input
    raw = estimate_normals(tp, NormalOptions(noise_switch_mm=0.0))
    r = score_normals(p, raw.rows, raw.normal).summary()["interior"]
    assert r["p95"] > 2 * s["p95"]


def _toolpath(segments: list[np.ndarray]) -> Toolpath:
    """Each array is one layer's polyline: a travel to its first point, extrusions along the rest."""
    xyz, ext, layer = [np.zeros((1, 3))], [np.zeros(1, bool)], [np.full(1, -1)]
    for k, pl in enumerate(segments):
        xyz.append(pl)
        e = np.ones(len(pl), bool)
        e[0] = False
        ext.append(e)
        layer.append(np.full(len(pl), k))
    xyz, ext, layer = np.vstack(xyz), np.concatenate(ext), np.concatenate(layer).astype(np.int32)
    n = len(xyz)
    return Toolpath(xyz_mm=xyz, e_mm=ext * 0.05, feed_mm_s=np.full(n, 30.0), layer=layer,
                    role=np.where(ext, 4, 1).astype(np.int16), extrude=ext, run=runs_from_extrude(ext),
                    line=np.arange(1, n + 1))


def test_degenerate_layers_get_sensible_normals_and_a_warning():
    t = np.linspace(0, 10, 21)
    sloped_line = np.column_stack((t, 0.5 * t, 1.0 + 0.2 * t))            # one straight, rising line
    two_points = np.array([[0, 0, 2.0], [1, 0, 2.5]])
    zigzag_on_line = np.column_stack((t, t, 3 + np.sin(t)))               # collinear in XY, wavy Z
    flat = np.array([[0, 0, 4.0], [5, 0, 4.0], [5, 5, 4.0], [0, 5, 4.0]])
    tp = _toolpath([sloped_line, two_points, zigzag_on_line, flat])
    nr = estimate_normals(tp)
    _check_unit_up(nr, tp)
    assert any("single line" in w for w in nr.warnings)
    lay = tp.layer[np.minimum(nr.rows + 1, len(tp) - 1)]
    lay = np.where(tp.extrude[nr.rows], tp.layer[nr.rows], lay)
    # a normal of a lone line is perpendicular to the line and in its vertical plane
    d = sloped_line[-1] - sloped_line[0]
    d /= np.linalg.norm(d)
    n0 = nr.normal[lay == 0]
    assert np.abs(n0 @ d).max() < 1e-3       # within 0.06 deg
    side = np.cross(d, [0, 0, 1.0])
    assert np.abs(n0 @ side).max() < 1e-3
    assert np.all(nr.normal[lay == 3] == [0, 0, 1.0]) and nr.planar_layer[3]


def test_verification_pass_repairs_bad_normals(clean_parts):
    p = clean_parts[("sphere", "ring")]
    rows = p.points()
    lay = p.point_layer(rows)
    sel = rows[lay == int(np.flatnonzero(p.nonplanar_layer)[-1])]
    xyz, exact = p.xyz_mm[sel], p.normal[sel].copy()
    bad = np.zeros(len(sel), bool)
    bad[::97] = True
    broken = exact.copy()
    broken[bad] = [0.7071, 0.0, 0.7071]                  # 45 deg off
    fixed, n = _verify(xyz, broken, 0.15)
    assert n >= bad.sum() and n <= bad.sum() + 0.01 * len(sel)
    err = np.degrees(np.arccos(np.clip(np.sum(fixed[bad] * exact[bad], 1), -1, 1)))
    assert err.max() < 5.0
    # on good normals the check rarely fires
    assert _verify(xyz, exact, 0.15)[1] <= 0.01 * len(sel)


def test_verify_and_border_options_report_counts(clean_parts):
    p = clean_parts[("sphere", "ring")]
    tp = p.to_toolpath()
    plain = estimate_normals(tp)
    ver = estimate_normals(tp, NormalOptions(verify=True))
    border = estimate_normals(tp, NormalOptions(border_mm=2.0))
    assert plain.corrected == 0
    assert 0 <= ver.corrected < 0.01 * len(ver.rows)
    lay = p.point_layer(border.rows)
    on = p.nonplanar_layer[lay]
    band = on & (p.outline_mm[border.rows] <= 2.0)
    # the band (outer edge and hole edge) is replaced; the count is its size, within a line width
    assert abs(border.corrected - band.sum()) < 0.15 * band.sum()
    changed = np.any(border.normal != plain.normal, axis=1)
    assert changed.sum() == pytest.approx(border.corrected, rel=0.01)
    assert not changed[~on].any()


def test_points_csv_format(tmp_path):
    xyz = np.array([[1.23456, -0.0001, 100.0], [0.0, 2.5, 3.0004]])
    n = np.array([[0.0, -1e-9, 1.0], [0.6, 0.0, 0.8]])
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    write_points_csv(a, xyz, n)
    write_points_csv(b, xyz, n)
    assert a.read_bytes() == b.read_bytes()
    assert a.read_text().splitlines() == [
        "x,y,z,i,j,k",
        "1.235,0.000,100.000,0.000000,0.000000,1.000000",
        "0.000,2.500,3.000,0.600000,0.000000,0.800000",
    ]
    assert not list(tmp_path.glob(".*tmp"))
    with pytest.raises(ValueError):
        write_points_csv(tmp_path / "c.csv", xyz, n[:1])


def _ramp_raster(step_x: float = 5.0, spacing: float = 0.45, slope: float = 0.3) -> np.ndarray:
    """A serpentine raster on the plane z = 2 + slope*y, with points `step_x` apart along x."""
    gy = np.arange(0, 10, spacing)
    xr, yr = np.meshgrid(np.arange(0, 10 + 1e-9, step_x), gy)
    xr[1::2] = xr[1::2, ::-1]
    return np.column_stack((xr.ravel(), yr.ravel(), 2 + slope * yr.ravel()))


def test_repeated_passes_over_the_same_lines(recwarn):
    """Ironing-like layers retrace their lines (points 5 mm apart, so the resampled estimation points
    of every pass coincide): no numpy warnings leak out, and the normals stay those of one pass."""
    p = _ramp_raster()
    exact = np.array([0.0, -0.3, 1.0]) / np.hypot(0.3, 1.0)
    once = estimate_normals(_toolpath([p]))
    again = estimate_normals(_toolpath([np.vstack([p] * 20)]))
    assert not [w for w in recwarn if issubclass(w.category, RuntimeWarning)]
    for nr in (once, again):
        err = np.degrees(np.arccos(np.clip(nr.normal @ exact, -1, 1)))
        assert np.isfinite(nr.normal).all() and err.max() < 0.1, err.max()


# ---- walls and spiral vases: the deposition direction -------------------------------------------

VASE_CASES = [("straight", "turns"), ("flared", "turns"), ("wavy", "turns"), ("straight", "one"),
              ("wavy", "one")]


@pytest.mark.parametrize("shape,layers", VASE_CASES)
def test_vase_deposition_direction_meets_the_bar(shape, layers):
    """Read from the G-code as a user's file would be: the wall's n is the build direction within
    the wall (vertical, 20 deg outward, tilted along the path on the wavy rim), not its surface."""
    from planner.gcode import parse_gcode_text
    from planner.synth_vase import make_vase
    part = make_vase(shape, layers=layers)
    tp = parse_gcode_text(part.gcode, "vase.gcode")
    rows = part.points()
    assert np.allclose(tp.xyz_mm[tp.extrusion_points()], part.xyz_mm[rows])
    assert tp.n_layers == (70 if layers == "turns" else 4)
    nr = estimate_normals(tp)
    _check_unit_up(nr, tp)
    s = score_normals(part, rows, nr.normal).summary()
    i = s["interior"]
    assert i["n"] > 10000 and i["mean"] <= 0.5 and i["p99"] <= 2.0, s
    lay = part.point_layer(rows)
    wall = part.nonplanar_layer[lay]
    assert np.array_equal(nr.wall, wall)
    assert np.all(nr.normal[~wall] == [0.0, 0.0, 1.0])          # the solid bottom: planar layers
    assert any("walls or spirals" in w for w in nr.warnings)
    tilt = np.degrees(np.arccos(nr.normal[wall & (part.outline_mm[rows] > 1.0), 2]))
    want = {"straight": (0.0, 0.5), "flared": (19.5, 20.5), "wavy": (0.0, 30.0)}[shape]
    assert want[0] <= np.median(tilt) <= want[1] and tilt.max() <= want[1] + 1.0
    if shape == "wavy":
        assert tilt.max() > 20.0     # the rim's layers rise and fall by up to 26.6 deg


def test_sheets_keep_their_normals_beside_walls(clean_parts):
    """Turning the walls stage off changes nothing on parts made of sheets."""
    p = clean_parts[("sine", "u")]
    tp = p.to_toolpath()
    a = estimate_normals(tp)
    b = estimate_normals(tp, NormalOptions(walls=False))
    assert not a.wall.any() and np.array_equal(a.normal, b.normal)


def test_wide_fit_per_cell_matches_the_fit_per_point():
    """The noise-averaging fit is solved once per cell of a quarter radius; each point evaluates
    its cell's polynomial at its own position: as accurate as solving at every point."""
    from scipy.spatial import cKDTree
    from planner.normals.fit import fit_at_centres as _fit_at_centres, quadric_fit as _quadric_fit
    part = make_part("sine", "square", size_mm=40.0, noise_mm=0.02, n_nonplanar=1)
    rows = part.points()
    top = part.point_layer(rows) == int(np.flatnonzero(part.nonplanar_layer)[-1])
    pts = part.xyz_mm[rows[top]]
    inner = part.outline_mm[rows[top]] > 4.0
    tree = cKDTree(pts[:, :2])
    exact = part.normal[rows[top]]
    errs = []
    for fit in (_quadric_fit, _fit_at_centres):
        n = fit(pts, tree, pts, 3.8, cubic=True).normal
        errs.append(np.degrees(np.arccos(np.clip(np.sum(n * exact, axis=1), -1, 1)))[inner])
    per_point, per_cell = errs
    assert per_point.mean() <= 0.3, per_point.mean()
    assert per_cell.mean() <= per_point.mean() + 0.02, (per_point.mean(), per_cell.mean())
    assert np.quantile(per_cell, 0.99) <= np.quantile(per_point, 0.99) + 0.1


PUBLIC = Path(__file__).resolve().parents[2] / "shared" / "data" / "gcode" / "public"


@pytest.mark.parametrize("name", ["CE3V3SE_willow_CURVED.gcode", "fork_wave_no_ironing.gcode"])
def test_real_sheet_prints_keep_their_sheet_normals(name):
    """Curved-bed and fork prints are sheets lying on the part: the walls stage leaves them alone."""
    from planner.gcode import read_gcode
    src = PUBLIC / name
    if not src.exists():
        pytest.skip(f"{src} not present")
    tp = read_gcode(src)
    a = estimate_normals(tp)
    b = estimate_normals(tp, NormalOptions(walls=False))
    assert not a.wall.any() and np.array_equal(a.normal, b.normal)
    assert not a.planar_layer.all()


def test_cam_part_in_one_layer_is_split_into_sheet_passes():
    """The CAM-written part of this file lands in one layer comment: its curved layers stack up
    inside that layer. Split into passes (a run over an earlier run of its pass starts the next),
    the raster passes are sheets again and keep sheet normals; the passes that stand (contours on
    the flanks) are directed from beneath. The normals then turn little from point to point along
    the beads (taken all as walls: 8.9 deg at the median)."""
    from planner.gcode import read_gcode
    src = PUBLIC / "prusaslicer_support_plus_nxcam_nonplanar.gcode"
    if not src.exists():
        pytest.skip(f"{src} not present")
    tp = read_gcode(src)
    nr = estimate_normals(tp)
    assert np.isfinite(nr.normal).all()
    assert np.allclose(np.linalg.norm(nr.normal, axis=1), 1.0, atol=1e-9)
    assert (nr.normal[:, 2] > 0).all()
    lay = tp.layer[np.minimum(nr.rows + 1, len(tp) - 1)]
    lay = np.where(tp.extrude[nr.rows], tp.layer[nr.rows], lay)
    last = lay == lay.max()
    assert last.sum() > 50000
    assert any("stacked sheets" in w and "passes" in w for w in nr.warnings)
    assert 0.1 < nr.wall[last].mean() < 0.5
    n, r = nr.normal, nr.rows
    along = (tp.run[r[1:]] == tp.run[r[:-1]]) & tp.extrude[r[1:]] & tp.extrude[r[:-1]] & last[1:]
    turn = np.degrees(np.arccos(np.clip(np.sum(n[1:] * n[:-1], axis=1), -1, 1)))[along]
    assert np.median(turn) < 5.0


_WAVE_W = 2 * np.pi / 20.0


@pytest.fixture
def short_wave(monkeypatch):
    """A 2 mm high wave of 20 mm period (the clean-wave benchmark's surface): over 1.5 mm a
    quadric leaves 0.005 mm of its third-order shape, more than the noise switch."""
    from planner import synth
    monkeypatch.setitem(synth.SURFACES, "wave", synth.Surface(
        "wave", lambda x, y, s: 2.0 * (1.0 + np.sin(_WAVE_W * x) * np.cos(_WAVE_W * y)),
        lambda x, y, s: (2.0 * _WAVE_W * np.cos(_WAVE_W * x) * np.cos(_WAVE_W * y),
                         -2.0 * _WAVE_W * np.sin(_WAVE_W * x) * np.sin(_WAVE_W * y)), "test wave"))
    return lambda noise_mm: make_part("wave", "ring", size_mm=60.0, n_base=1, n_nonplanar=1,
                                      noise_mm=noise_mm, seed=3)


def _noise_note(nr) -> float | None:
    import re
    for w in nr.warnings:
        m = re.search(r"z noise up to ([0-9.]+) mm", w)
        if m:
            return float(m.group(1))
    return None


def test_clean_short_wave_raises_no_noise_alarm_and_noisy_one_does(short_wave):
    """The file's rounding (0.001 mm: 0.0003 mm rms) is no noise: the clean wave keeps the 1 mm
    fit, as accurate as the mesh within 0.05 deg on average and better at the p99 (its third-order
    shape is the worst case of the table's surfaces); the same wave with 0.01 mm z noise switches
    and names about that noise."""
    clean = short_wave(0.0)
    nr = estimate_normals(clean.to_toolpath())
    assert _noise_note(nr) is None, nr.warnings
    s = score_normals(clean, nr.rows, nr.normal).summary()["interior"]
    mesh = estimate_normals(clean.to_toolpath(), NormalOptions(method="delaunay"))
    m = score_normals(clean, mesh.rows, mesh.normal).summary()["interior"]
    assert s["mean"] <= m["mean"] + 0.05 and s["p99"] <= m["p99"], (s, m)
    assert s["mean"] <= 0.25 and s["p99"] <= 1.0, s
    noisy = short_wave(0.01)
    nn = estimate_normals(noisy.to_toolpath())
    sigma = _noise_note(nn)
    assert sigma is not None and 0.007 <= sigma <= 0.013, nn.warnings
    s = score_normals(noisy, nn.rows, nn.normal).summary()["interior"]
    assert s["mean"] <= 0.3, s


def test_stacked_sheets_under_one_layer_comment_get_their_sheet_normals():
    """Two curved layers of a dome written under one layer comment (as a CAM system does): the
    layer stands up as a whole, its passes are sheets, and their normals are the exact ones."""
    from dataclasses import replace
    part = make_part("sphere", "square", size_mm=30.0, n_base=1, n_nonplanar=2)
    tp = part.to_toolpath()
    top = np.flatnonzero(part.nonplanar_layer)
    assert top.size == 2
    merged = replace(tp, layer=np.where(tp.layer == top[1], top[0], tp.layer).astype(tp.layer.dtype))
    nr = estimate_normals(merged)
    assert any("stacked sheets" in w and "2 passes" in w for w in nr.warnings), nr.warnings
    assert not nr.wall.any()
    s = score_normals(part, nr.rows, nr.normal).summary()
    ref = score_normals(part, *(lambda x: (x.rows, x.normal))(estimate_normals(tp))).summary()
    assert s["interior"]["mean"] <= ref["interior"]["mean"] + 0.01
    assert s["interior"]["max"] <= 2 * ref["interior"]["max"] + 0.1


def test_compiled_fit_matches_a_direct_weighted_least_squares():
    """The compiled normal equations against numpy's lstsq on the same neighbours and weights."""
    from scipy.spatial import cKDTree
    from planner.normals.fit import quadric_fit
    rng = np.random.default_rng(7)
    xy = rng.uniform(0, 10, (3000, 2))
    z = 0.2 * xy[:, 0] - 0.1 * xy[:, 1] + 0.03 * xy[:, 0] ** 2 + 0.02 * xy[:, 0] * xy[:, 1]
    cloud = np.column_stack((xy, z + rng.normal(0, 0.01, len(z))))
    tree = cKDTree(xy)
    query = cloud[rng.choice(len(cloud), 40, replace=False)]
    radius = 1.5
    for sharp in (False, True):
        f = quadric_fit(cloud, tree, query, radius, k=400, sharp=sharp, residuals=True)
        for q, n in zip(query, f.normal):
            idx = tree.query_ball_point(q[:2], radius)
            d = np.linalg.norm(cloud[idx, :2] - q[:2], axis=1) / radius
            w = (1 - d * d) ** (2 if sharp else 1) + 1e-3
            u, v = (cloud[idx, 0] - q[0]) / radius, (cloud[idx, 1] - q[1]) / radius
            a = np.column_stack((np.ones_like(u), u, v, u * u, u * v, v * v)) * np.sqrt(w)[:, None]
            # the fit's ridge as extra rows: 1e-6 on the slope, 1e-4 on the quadric terms
            ridge = np.diag(np.sqrt(w.sum() * np.array([0, 1e-6, 1e-6, 1e-4, 1e-4, 1e-4])))
            b = np.concatenate(((cloud[idx, 2] - q[2]) * np.sqrt(w), np.zeros(6)))
            beta = np.linalg.lstsq(np.vstack((a, ridge)), b, rcond=None)[0]
            g = beta[1:3] / radius
            ref = np.array([-g[0], -g[1], 1.0]) / np.sqrt(1 + g @ g)
            assert np.degrees(np.arccos(min(1.0, float(n @ ref)))) < 1e-3


def test_cam_stack_passes_keep_exact_normals_and_turn_smoothly_along_the_beads():
    """A CAM-like part under one layer comment (`cam_parts.cam_stack`: six curved layers of a
    40 mm sphere cap, each a raster of separate rows joined by z-hop travels, then a contour loop
    on the vertical flank beside the sheets' edges, entered by a lead-in from the sheet): the
    layer splits into a raster and a contour pass per curved layer; the rasters keep the sphere's
    normals and the loops the vertical of the wall they stand on, and neither turns along the
    beads more than the exact normal does. Beside each loop stand the edges of the sheets below
    (0.15 mm away, 0.25 mm lower), as near as the loop beneath but not what the loop rests on."""
    from cam_parts import cam_stack
    part = cam_stack()
    tp = part.toolpath
    nr = estimate_normals(tp)
    assert any("stacked sheets" in w and "12 passes" in w for w in nr.warnings), nr.warnings
    kind = part.kind[nr.rows]
    exact = part.normal[nr.rows]
    err = np.degrees(np.arccos(np.clip(np.sum(nr.normal * exact, axis=1), -1, 1)))
    raster, loop = kind == 1, kind == 2
    # one short edge row of the top layer is missed by the split (it lies over the layer below
    # across a 0.5 mm cell border, and joins the contour pass before it): it is directed from
    # beneath; the bounds allow for its 5 points
    assert nr.wall[raster].mean() <= 0.001 and nr.wall[loop].all()
    assert err[raster].mean() <= 0.1 and np.percentile(err[raster], 99) <= 0.5, err[raster].max()
    # the first loop rests on nothing printed (the vertical, exact); the others on the loop below
    assert err[loop].mean() <= 0.5 and np.percentile(err[loop], 99) <= 3.0, (
        err[loop].mean(), np.percentile(err[loop], 99))
    r = nr.rows
    along = (tp.run[r[1:]] == tp.run[r[:-1]]) & (kind[1:] == kind[:-1])
    turn = np.degrees(np.arccos(np.clip(np.sum(nr.normal[1:] * nr.normal[:-1], axis=1), -1, 1)))
    turn_exact = np.degrees(np.arccos(np.clip(np.sum(exact[1:] * exact[:-1], axis=1), -1, 1)))
    on_rows, on_loops = along & raster[1:], along & loop[1:]
    assert np.percentile(turn[on_rows], 99) <= np.percentile(turn_exact[on_rows], 99) + 0.2
    assert np.percentile(turn[on_loops], 99) <= 1.0, np.percentile(turn[on_loops], 99)


def test_wall_directions_do_not_depend_on_the_chunk_they_are_weighed_in(monkeypatch):
    """The walls stage weighs its points' candidates in chunks (bounded memory on a long spiral):
    chunks of 100 points give the directions of one chunk for all."""
    from cam_parts import cam_stack
    from planner.normals import walls
    tp = cam_stack(n_layers=3).toolpath
    whole = estimate_normals(tp)
    monkeypatch.setattr(walls, "_CHUNK", 100)
    chunked = estimate_normals(tp)
    assert whole.wall.sum() > 200
    assert np.array_equal(whole.normal, chunked.normal)
