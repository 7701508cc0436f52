"""Collision stage: tool shapes from TOML, clearance against an independent brute force, avoidance
on a dome whose rim meets the bed, and a part nothing can clear (exit 3, reason collision)."""
from __future__ import annotations

import json
from dataclasses import replace
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
import collision_parts as cp  # noqa: E402

from planner.cell import load_cell, load_tool  # noqa: E402
from planner.collision import (CollisionOptions, bead_samples, build_grid, clearance,  # noqa: E402
                               tool_shapes)
from planner.collision.stage import printing_rows  # noqa: E402
from planner.errors import InputError  # noqa: E402
from planner.kinematics import quat_to_matrix  # noqa: E402
from planner.orient import OrientOptions, plan_orientation  # noqa: E402
from planner.pipeline import PlanOptions, _collision_stage  # noqa: E402


# ---- brute force: dense samples over the surface of each shape ---------------------------------

def _surface_points(p, step=0.15e-3):
    """Points on the surface of a primitive (its own frame), about `step` apart."""
    s = p.size_m
    out = []
    if p.shape == "box":
        h = s / 2
        for k in range(3):
            i, j = [a for a in range(3) if a != k]
            u = np.arange(-h[i], h[i] + 1e-12, step)
            v = np.arange(-h[j], h[j] + 1e-12, step)
            U, V = np.meshgrid(u, v, indexing="ij")
            for sign in (-1, 1):
                pts = np.zeros((U.size, 3))
                pts[:, i], pts[:, j], pts[:, k] = U.ravel(), V.ravel(), sign * h[k]
                out.append(pts)
        return np.concatenate(out)
    if p.shape == "sphere":
        n = int(4 * np.pi * s[0] ** 2 / step ** 2) + 100
        g = np.arange(n) + 0.5
        phi, th = np.arccos(1 - 2 * g / n), np.pi * (1 + 5 ** 0.5) * g
        return s[0] * np.stack([np.cos(th) * np.sin(phi), np.sin(th) * np.sin(phi), np.cos(phi)], 1)
    length = s[-1]
    r0, r1 = (s[0], s[0]) if p.shape != "cone" else (s[0], s[1])
    zs = np.arange(0.0, length + 1e-12, step)
    for z in zs:            # side: rings
        r = r0 + (r1 - r0) * z / length
        th = np.linspace(0, 2 * np.pi, max(8, int(2 * np.pi * r / step)), endpoint=False)
        out.append(np.stack([r * np.cos(th), r * np.sin(th), np.full_like(th, -z)], 1))
    for z, r in ((0.0, r0), (length, r1)):    # caps (capsule: hemispheres)
        if p.shape == "capsule":
            n = int(2 * np.pi * r ** 2 / step ** 2) + 50
            g = np.arange(n) + 0.5
            phi, th = np.arccos(1 - g / n), np.pi * (1 + 5 ** 0.5) * g
            hemi = r * np.stack([np.cos(th) * np.sin(phi), np.sin(th) * np.sin(phi), np.cos(phi)], 1)
            out.append(hemi if z == 0 else hemi * [1, 1, -1] + [0, 0, -z])
            continue
        for rr in np.arange(0.0, r + 1e-12, step):
            th = np.linspace(0, 2 * np.pi, max(1, int(2 * np.pi * rr / step)), endpoint=False)
            out.append(np.stack([rr * np.cos(th), rr * np.sin(th), np.full_like(th, -z)], 1))
    return np.concatenate(out)


def _brute(prims, names, xyz, quat, beads, up_to_row, cap):
    """min over shapes of (distance from surface samples to bead centres - bead radius), and the
    lowest surface point over the bed. A shape whose bounding sphere stays farther than the cap
    from every bead is only checked against the bed (it cannot bring the answer under the cap)."""
    from scipy.spatial import cKDTree
    R = quat_to_matrix(quat)
    past = beads.row <= up_to_row
    tree = cKDTree(beads.xyz_m[past]) if past.any() else None
    rad = beads.radius_m[past]
    best = np.inf
    for p in prims:
        c, r = p.bounding_sphere()
        far = tree is None or tree.query(R @ c + xyz)[0] - r - rad.max() > cap
        pts = _surface_points(p, 0.5e-3 if far else 0.14e-3) @ p.rotation.T + p.position_m
        w = pts @ R.T + xyz
        best = min(best, float(w[:, 2].min()))
        if not far:
            d, i = tree.query(w, k=2)
            best = min(best, float((d - rad[i]).min()))
    return best


@pytest.fixture(scope="module")
def dome():
    cell = load_cell()
    tp, nr = cp.dome_on_bed(layers=2, diameter=40.0, R=26.0, spacing_mm=4.0)
    traj, orep = plan_orientation(tp, nr, cell, OrientOptions(max_tilt_deg=40))
    return cell, traj


def test_tool_shapes_load_and_bad_keys_name_file_and_line(tmp_path):
    tool = load_tool("nozzle_angled30")
    names = [p.name for p in tool.collision]
    assert names[:4] == ["nozzle", "heater block", "heat sink", "extruder"]
    heater = tool.collision[1]
    assert heater.shape == "box" and np.allclose(heater.size_m, [0.02, 0.02, 0.01])
    assert np.allclose(heater.position_m, [0, 0, -0.01])
    text = Path(tool.path).read_text()
    bad = tmp_path / "t.toml"
    bad.write_text(text.replace('shape = "box"', 'shape = "pyramid"', 1))
    with pytest.raises(InputError) as e:
        load_tool(str(bad))
    assert e.value.path == str(bad) and "shape" in e.value.message
    assert bad.read_text().splitlines()[e.value.line - 1].strip().startswith("shape")
    bad.write_text(text.replace("size_mm = [20.0, 20.0, 10.0]", "size_mm = [20.0, 10.0]", 1))
    with pytest.raises(InputError) as e:
        load_tool(str(bad))
    assert "size_mm" in e.value.message and "size_mm" in bad.read_text().splitlines()[e.value.line - 1]


def test_clearance_matches_brute_force_on_random_poses(dome):
    cell, traj = dome
    opts = CollisionOptions()
    shapes = tool_shapes(cell, opts)
    beads = bead_samples(traj)
    grid = build_grid(beads)
    rng = np.random.default_rng(7)
    cap = 3.0e-3
    K = 16
    rows = np.sort(rng.choice(np.arange(len(traj) // 3, len(traj)), K, replace=False))
    # random orientations within 60 deg of vertical, tips 0.5 .. 4 mm above a printed point
    axis = rng.normal(size=(K, 3)) * [0.6, 0.6, 0.0] + [0, 0, -1.0]
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    spin = rng.uniform(-np.pi, np.pi, K)
    from planner.cell import tool_rotations
    from planner.kinematics import matrix_to_quat
    Rm = np.stack([tool_rotations(axis[k:k + 1], spin[k:k + 1])[0, 0] for k in range(K)])
    quat = matrix_to_quat(Rm)
    xyz = traj.xyz_m[rows] + rng.uniform(0.5e-3, 4e-3, (K, 1)) * [0, 0, 1]
    printing = np.zeros(K, bool)              # whole tool, cone tip included
    got = clearance(xyz, quat, rows, printing, shapes, grid, cap).distance_m
    want = np.array([_brute(shapes.whole, shapes.names, xyz[k], quat[k], beads, rows[k], cap)
                     for k in range(K)])
    near = (want > 0) & (want < cap - 1e-4)
    assert near.sum() >= K // 4               # the poses do come close to the part
    assert np.abs(got[near] - want[near]).max() < 0.1e-3
    # in contact the surface samples only see the contact (>= -bead radius); the shape's own
    # signed distance goes on to the depth
    touch = want <= 0
    assert touch.sum() >= 2 and np.all(got[touch] <= want[touch] + 0.1e-3)
    assert np.all(got[want >= cap] >= cap - 0.1e-3)


def test_dome_meeting_the_bed_plans_without_touching_it(dome):
    cell, traj = dome
    opts = PlanOptions(collision=CollisionOptions(enabled=True, clearance_mm=0.0))
    _plans_clear(cell, traj, opts, 0.0)


@pytest.mark.parametrize("spacing_mm", [4.0, 0.5])
def test_dome_meeting_the_bed_keeps_1_mm_by_per_row_orientations(spacing_mm):
    """The issue's dome (80 mm, R 50, 40 deg cone), its rasters 4 mm apart and 0.5 mm (9,881
    rows): its rim rows clear 1 mm only at tilts of 28-40 deg, each row at its own axis
    (experiments/dome_rim.py); the plan finds such a sequence, within the cone, on the runs' IK
    branches, no joint stepping more than 30 deg. On the dense dome the orientations an earlier
    stretch took, carried round in the slope's frame, keep that within the stage's pose bound."""
    cell = load_cell()
    tp, nr = cp.dome_on_bed(layers=1, spacing_mm=spacing_mm)
    traj, _ = plan_orientation(tp, nr, cell, OrientOptions(max_tilt_deg=40))
    assert len(traj) > (9000 if spacing_mm < 1 else 1500)
    opts = PlanOptions(orient=OrientOptions(max_tilt_deg=40),
                       collision=CollisionOptions(enabled=True, clearance_mm=1.0))
    out = _plans_clear(cell, traj, opts, 1.0)
    same = (out.run[1:] == out.run[:-1]) & (out.run[1:] >= 0)
    assert np.degrees(np.abs(np.diff(out.q_rad, axis=0)))[same].max() <= 30.0 + 1e-6
    assert np.array_equal(out.branch, traj.branch)


def test_a_small_cone_leaves_what_it_cannot_clear_listed():
    """Under --max-tilt 10 the dome's rim rows (clear only at 28-40 deg) cannot be leaned clear:
    the avoidance tries the cone's edge (its grids are in degrees for a 40 deg cone and had no
    tilt left to try: an IndexError, exit 1) and leaves those rows listed, inside the cone."""
    cell = load_cell()
    tp, nr = cp.dome_on_bed(layers=1, spacing_mm=4.0)
    oo = OrientOptions(max_tilt_deg=10)
    traj, _ = plan_orientation(tp, nr, cell, oo)
    opts = PlanOptions(orient=oo, collision=CollisionOptions(enabled=True, clearance_mm=1.0))
    out, rep, _ = _collision_stage(traj, cell, opts)
    assert rep.unresolved_count > 0
    assert np.all(out.tilt_deg <= 10 + 1e-6)


def _plans_clear(cell, traj, opts, limit_mm):
    """The stage's plan of traj has no row under limit_mm (measured anew on the plan's poses)."""
    out, rep, _ = _collision_stage(traj, cell, opts)
    assert rep.under_before_mm["min"] < -1.0          # the plain plan drives into the bed
    assert rep.unresolved_count == 0 and rep.points_moved > 0
    shapes = tool_shapes(cell, opts.collision)
    beads = bead_samples(out)
    c = clearance(out.xyz_m, out.quat_wxyz, np.arange(len(out)), printing_rows(out), shapes,
                  build_grid(beads), limit_mm * 1e-3 + 1e-3)
    assert c.distance_m.min() >= limit_mm * 1e-3 - 1e-9
    assert np.all(out.tilt_deg <= 40 + 1e-6)
    return out


def test_nothing_clears_exit_3_with_reason_collision(tmp_path):
    """A first layer under a tool with a 40 mm radius plate 1.6 mm up the nozzle and a 2.5 mm
    clearance: the nozzle cone stays 1.4 mm over its neighbour bead, any lean brings the plate
    lower on one side and a spin changes nothing, so nothing clears; the CLI exits 3 and lists
    the points with reason collision and what is nearest."""
    gcode = tmp_path / "flat.gcode"
    lines = ["G21", "G90", "M83", "G1 Z0.3 F600", "G1 X100 Y100 F3000"]
    lines += [f"G1 X{100 + k} Y100 E0.05 F1200" for k in range(1, 11)]
    gcode.write_text("\n".join(lines) + "\n")
    tool = Path(load_tool("nozzle_straight").path).read_text()
    tool += ('\n[[collision]]\nname = "skirt plate"\nshape = "cylinder"\n'
             'size_mm = [40.0, 1.0]\nposition_mm = [0.0, 0.0, -1.6]\n'
             'quaternion_wxyz = [1.0, 0.0, 0.0, 0.0]\n')
    tfile = tmp_path / "tool.toml"
    tfile.write_text(tool)
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "planner", "-q", "plan", str(gcode), "-o", str(out),
                        "--tool", str(tfile), "--clearance", "2.5"],   # checks on by default
                       capture_output=True,
                       text=True)
    assert r.returncode == 3, r.stderr
    assert "collision (nozzle vs" in r.stderr
    rep = json.loads((out / "flat_report.json").read_text())
    pts = rep["unreachable"]["points"]
    assert pts and all(p["reason"] == "collision" for p in pts)
    assert all(" vs " in p["what"] and p["clearance_mm"] < 2.5 for p in pts)
    assert not list(out.glob("*.mod"))
    assert rep["metrics"]["collision"]["enabled"] and rep["metrics"]["collision"]["checked"]
    clear = (out / "flat_clearance.csv").read_text().splitlines()
    traj_rows = (out / "flat_traj.csv").read_text().splitlines()
    assert clear[0] == "clearance" and len(clear) == len(traj_rows)
    # --no-collision: the same plan goes through and the report says it was not checked
    out = tmp_path / "off"
    r = subprocess.run([sys.executable, "-m", "planner", "-q", "plan", str(gcode), "-o", str(out),
                        "--tool", str(tfile), "--clearance", "2.5", "--no-collision"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    rep = json.loads((out / "flat_report.json").read_text())
    assert rep["metrics"]["collision"]["enabled"] is False
    assert "not checked" in (out / "flat_report.html").read_text()
    assert not (out / "flat_clearance.csv").exists()


def test_robot_link_capsules_to_the_bed_match_dense_samples():
    """The link clearance (golden-section minimum along each capsule axis) against the slab
    distance of 4,001 points along every link, over random joint positions: within 1 um; some
    positions put a link through the table (negative), and the report carries the minimum."""
    from planner.collision.robot import LINKS, link_clearance
    from planner.kinematics import inv_pose, joint_frames
    cell = load_cell()
    assert len(cell.robot.link_radius_m) == 3
    rng = np.random.default_rng(3)
    q = rng.uniform(cell.robot.lower_rad, cell.robot.upper_rad, (400, 6))
    got = link_clearance(cell, q, cap_m=10.0).distance_m
    F = joint_frames(cell.robot, q)
    T = inv_pose(cell.wobj)
    p = F[:, :, :3, 3] @ T[:3, :3].T + T[:3, 3]
    half = np.array(cell.area_mm) * 0.5e-3
    want = np.full(len(q), np.inf)
    t = np.linspace(0.0, 1.0, 4001)[None, :, None]
    for _, i, j, k in LINKS:
        pts = p[:, i, None] + t * (p[:, j, None] - p[:, i, None])
        dx = np.maximum(np.abs(pts[..., 0]) - half[0], 0.0)
        dy = np.maximum(np.abs(pts[..., 1]) - half[1], 0.0)
        up = np.maximum(pts[..., 2], 0.0)
        want = np.minimum(want, np.sqrt(dx * dx + dy * dy + up * up).min(axis=1)
                          - cell.robot.link_radius_m[k])
    assert np.abs(got - want).max() < 1e-6
    assert (want < 0).sum() >= 10 and (want > 0.1).sum() >= 100


def test_short_hops_at_print_height_count_as_printing():
    """A travel of 0.4 mm to the next line at print height keeps the tip slice excluded (the
    nozzle may brush the bead it just laid, as on any printer that does not lift for a hop); a
    travel 10 mm long does not."""
    from planner.trajectory import Trajectory
    x = np.r_[np.arange(0, 5.0, 1.0), [4.0, 4.0], np.arange(4.0, -1, -1.0),
              np.arange(0.5, 10.0, 0.5)] * 1e-3
    y = np.r_[np.zeros(5), [0.2e-3, 0.4e-3], np.full(5, 0.4e-3), np.full(19, 5e-3)]
    n = len(x)
    extrude = np.r_[np.ones(5, bool), [False, False], np.ones(5, bool), np.zeros(19, bool)]
    extrude[0] = False
    z = np.zeros(n)
    traj = Trajectory(xyz_m=np.c_[x, y, z], quat_wxyz=np.tile([0.0, 1.0, 0.0, 0.0], (n, 1)),
                      normal=np.tile([0.0, 0.0, 1.0], (n, 1)), tilt_deg=np.zeros(n),
                      q_rad=np.zeros((n, 6)), extrude=extrude, layer=np.zeros(n, np.int32),
                      run=np.zeros(n, np.int32), feed_m_s=np.full(n, 0.02),
                      e_per_m=np.where(extrude, 30.0, 0.0), source_row=np.arange(n),
                      branch=np.zeros(n, np.int32), unreachable=np.zeros(n, np.int8))
    p = printing_rows(traj, 1.5)
    assert p[5] and p[6]                      # the 0.4 mm hop between the two lines
    assert not p[-10:].any()                  # far along the 10 mm travel
    assert not printing_rows(traj, 0.0)[5]


def test_forearm_against_the_tool_matches_dense_samples():
    """Elbow and forearm capsules against the tool's shapes (poses from FK): the golden-section
    minimum along each link (the forearm stopping short of the wrist centre) against 2,001
    points per link, within 1 um; a wrist bent far puts the extruder near the forearm."""
    from planner.collision.robot import LINKS, TOOL_LINKS, link_clearance, wrist_cut
    from planner.collision.shapes import signed_distance
    from planner.kinematics import inv_pose, joint_frames, quat_to_matrix
    from planner.pipeline import tcp_fk
    cell = load_cell()
    shapes = tool_shapes(cell, CollisionOptions())
    rng = np.random.default_rng(5)
    q = rng.uniform(cell.robot.lower_rad, cell.robot.upper_rad, (150, 6))
    xyz, quat = tcp_fk(cell, q)
    got = link_clearance(cell, q, (xyz, quat, shapes.whole), cap_m=10.0)
    F = joint_frames(cell.robot, q)
    T = inv_pose(cell.wobj)
    p = F[:, :, :3, 3] @ T[:3, :3].T + T[:3, 3]
    R = quat_to_matrix(quat).reshape(-1, 3, 3)
    a = np.stack([p[:, i] for _, i, _, _ in LINKS], axis=1)
    b = wrist_cut(a, np.stack([p[:, j] for _, _, j, _ in LINKS], axis=1),
                  np.array([cell.robot.link_radius_m[k] for *_, k in LINKS]))
    t = np.linspace(0.0, 1.0, 2001)[None, :, None]
    want = np.full(len(q), np.inf)
    for n, (name, i, j, k) in enumerate(LINKS):
        if name not in TOOL_LINKS:
            continue
        pts = a[:, n, None] + t * (b[:, n, None] - a[:, n, None])
        local = np.einsum("nji,nmj->nmi", R, pts - xyz[:, None])
        for prim in shapes.whole:
            d = signed_distance(prim, (local - prim.position_m) @ prim.rotation).min(axis=1)
            want = np.minimum(want, d - cell.robot.link_radius_m[k])
    tool_rows = got.against >= 0
    assert tool_rows.sum() >= 5
    assert np.abs(got.distance_m[tool_rows] - want[tool_rows]).max() < 1e-6
    assert np.all(got.distance_m <= want + 1e-9)
    assert " vs " in got.describe(int(np.flatnonzero(tool_rows)[0]))


def _stacked_walls(pitch_mm=0.25, lines=12, e_per_mm=0.033):
    """Two walls of straight lines stacked pitch_mm apart, the second on a pedestal 10 mm up,
    labelled as two layers (as a file whose layers are read from Z reads a curved shell): the
    layer labels' medians are 10 mm apart, the beads pitch_mm."""
    from orient_parts import build
    runs, normals, layer_of = [], [], []
    x = np.arange(-10.0, 10.0 + 1e-9, 1.0)
    for wall, (y0, z0) in enumerate(((-5.0, 0.0), (5.0, 10.0))):
        for k in range(lines):
            xs = x if k % 2 == 0 else x[::-1]
            runs.append(np.stack([xs + 100.0, np.full_like(xs, y0 + 100.0),
                                  np.full_like(xs, z0 + pitch_mm * (k + 1))], axis=1))
            normals.append(np.tile([0.0, 0.0, 1.0], (len(xs), 1)))
            layer_of.append(wall)
    tp, nr = build(runs, normals, layer_of)
    tp = replace(tp, e_mm=tp.e_mm * (e_per_mm / 0.033))
    traj, _ = plan_orientation(tp, nr, load_cell(), OrientOptions(max_tilt_deg=40))
    return traj


def test_bead_height_is_measured_on_the_part_not_read_from_layer_labels():
    """S4_Slicer's file reads as 2 layers 15 mm apart: the bead height must come from the beads
    beneath (here 0.25 mm), and every ball stays under the tip that laid it."""
    from planner.collision.part import layer_height_mm
    traj = _stacked_walls(pitch_mm=0.25)
    assert layer_height_mm(traj) == pytest.approx(1.0)     # what the labels give (clipped)
    beads = bead_samples(traj)
    assert beads.height_mm == pytest.approx(0.25, abs=0.01)
    tip_z = traj.xyz_m[beads.row, 2]
    assert np.all(beads.xyz_m[:, 2] + beads.radius_m <= tip_z + 1e-9)
    # a 0.32 x 0.25 mm bead: one ball of (w + h) / 4 = 0.14 mm (the labels' 1 mm gave 0.5 mm)
    assert beads.radius_m.max() == pytest.approx((0.033 * FILAMENT / 0.25 + 0.25) / 4e3, rel=0.02)


def test_strings_are_threads_and_ooze_is_no_obstacle():
    """Less filament than fills an h x h square is a round thread of that area under the tip;
    a tenth of that (a turntable sweep laying 0.01 mm over 20 mm) is no obstacle at all."""
    h = 0.25
    full = _stacked_walls(pitch_mm=h, lines=4, e_per_mm=0.45 * h / FILAMENT)
    thread = _stacked_walls(pitch_mm=h, lines=4, e_per_mm=0.5 * h * h / FILAMENT)
    ooze = _stacked_walls(pitch_mm=h, lines=4, e_per_mm=0.05 * h * h / FILAMENT)
    bf, bt, bo = (bead_samples(t, height_mm=h) for t in (full, thread, ooze))
    assert bf.radius_m.max() == pytest.approx((0.45 + h) / 4 * 1e-3)   # a bead 0.45 x 0.25
    r = np.sqrt(0.5 * h * h / np.pi) * 1e-3
    assert np.allclose(bt.radius_m, r, rtol=1e-3)
    assert np.allclose(bt.xyz_m[:, 2] + bt.radius_m, thread.xyz_m[bt.row, 2], atol=1e-9)
    assert len(bo) == 0 and len(bf) > 0


FILAMENT = np.pi * 0.875 ** 2


def test_a_prime_on_the_way_down_before_the_first_layer_is_no_bead_in_the_air(tmp_path):
    """The MK4S start code primes 7 mm of filament while it moves from Z 15 down to the bed:
    that material lands on the bed, so nothing of it is modelled above the first layer's height
    (a 45 deg bead in the air met the nozzle of the first layer's first point)."""
    gcode = tmp_path / "prime.gcode"
    lines = ["G21", "G90", "M83", "G0 X90 Y100 Z15 F3000", "G0 E7 X105 Z0.2 F500",
             "G0 X140 Z0.2 E5 F1000", ";LAYER_CHANGE", ";Z:0.2", "G1 Z0.2 F600"]
    lines += [f"G1 X{110 + k} Y{100 + (k % 2) * 0.4} E0.03 F1200" for k in range(20)]
    gcode.write_text("\n".join(lines) + "\n")
    from planner.gcode import read_gcode
    from planner.pipeline import plan_normals
    tp = read_gcode(gcode)
    traj, _ = plan_orientation(tp, plan_normals(tp, PlanOptions().normals), load_cell(),
                               OrientOptions(max_tilt_deg=40))
    beads = bead_samples(traj)
    assert len(beads) > 20
    assert (beads.xyz_m[:, 2] + beads.radius_m).max() <= 0.6e-3 + 1e-9
    assert (beads.layer < 0).any()                  # the purge line on the bed stays


def test_what_nothing_clears_is_leaned_where_that_lessens_the_contact():
    """The wall beside a 35 deg slope cannot be cleared (experiments/dome_rim.py --part wall);
    its rows stay listed, but a stretch that stands upright comes less close is moved so, and no
    row comes closer than it was (or under the limit from above it)."""
    cell = load_cell()
    tp, nr = cp.wall_beside_slope(height=20.0, layers=1)
    traj, _ = plan_orientation(tp, nr, cell, OrientOptions(max_tilt_deg=40))
    opts = PlanOptions(orient=OrientOptions(max_tilt_deg=40),
                       collision=CollisionOptions(enabled=True, clearance_mm=1.0))
    out, rep, _ = _collision_stage(traj, cell, opts)
    assert rep.unresolved_count > 0
    shapes = tool_shapes(cell, opts.collision)
    grid = build_grid(bead_samples(traj))
    rows = np.arange(len(traj))
    pr = printing_rows(traj)
    before = clearance(traj.xyz_m, traj.quat_wxyz, rows, pr, shapes, grid, 2e-3).distance_m
    after = clearance(out.xyz_m, out.quat_wxyz, rows, pr, shapes, grid, 2e-3).distance_m
    assert np.all(after >= np.minimum(before, 1e-3) - 1e-9)
    listed = np.array([u["index"] for u in rep.unresolved])
    gain = after[listed] - before[listed]
    assert (gain >= 0.1e-3 - 1e-9).sum() >= 10
    assert np.all(after[listed] < 1e-3)


def test_a_stretch_whose_upright_fade_meets_a_post_is_leaned_row_by_row():
    """A line in a channel whose walls its tilted heat sink enters (upright it passes 0.5 mm
    from each: nothing keeps 1 mm), then past a post an upright tool meets. Leaned upright as
    one change faded over 8 mm, the fade meets the post, so that stretch kept its contact
    (lessening off); row by row the channel rows stand upright and the post's rows stay tilted:
    no row is in contact where the vertical nozzle is not, none comes closer than it was."""
    cell = load_cell()
    tp, nr = cp.channel_beside_post(channel_mm=12.0, post_x=28.0, end_x=36.0)
    oo = OrientOptions(max_tilt_deg=40)
    traj, _ = plan_orientation(tp, nr, cell, oo)
    shapes = tool_shapes(cell, CollisionOptions())
    grid = build_grid(bead_samples(traj))
    rows, pr = np.arange(len(traj)), printing_rows(traj)
    line = np.flatnonzero(traj.layer == 1)

    def clear_mm(t, sel=slice(None)):
        return clearance(t.xyz_m[sel], t.quat_wxyz[sel], rows[sel], pr[sel], shapes, grid,
                         2e-3).distance_m * 1e3
    from planner.cell import tool_rotations
    from planner.kinematics import matrix_to_quat
    upright = np.max([clearance(traj.xyz_m[line], matrix_to_quat(np.repeat(Rk[None], len(line), 0)),
                                rows[line], pr[line], shapes, grid, 2e-3).distance_m * 1e3
                      for Rk in tool_rotations(np.array([[0.0, 0.0, -1.0]]),
                                               np.radians(np.arange(0, 360, 45.0)))[0]], axis=0)
    before = clear_mm(traj)

    def plan(**kw):
        out, rep, _ = _collision_stage(traj, cell, PlanOptions(
            orient=oo, collision=CollisionOptions(**kw)))
        return out, rep, clear_mm(out)
    _, _, c_off = plan(lessen_poses=0, lessen_passes=0)
    assert ((c_off[line] < 0) & (upright >= 0)).sum() >= 10
    out, rep, c = plan()
    assert rep.unresolved_count > 0                         # 1 mm stays out of reach
    assert not np.any((c[line] < 0) & (upright >= 0))
    assert (c[line] < 0).sum() <= (upright < 0).sum()
    assert np.all(c >= np.minimum(before, 1.0) - 1e-6)
    assert np.all(out.tilt_deg <= 40 + 1e-6) and np.array_equal(out.branch, traj.branch)
    moved = np.any(out.quat_wxyz != traj.quat_wxyz, axis=1)
    pair = (out.run[1:] == out.run[:-1]) & (out.run[1:] >= 0) & (moved[1:] | moved[:-1])
    assert pair.any()
    assert np.degrees(np.abs(np.diff(out.q_rad, axis=0)))[pair].max() <= 30.0 + 1e-6
