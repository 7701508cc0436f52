"""End to end: `nps plan` on the bundled example and the shared sample files, as a user checks it."""
from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from planner import kinematics as kin
from planner.cli import main
from planner.export import TRAJ_COLUMNS

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "dome_square.gcode"
DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "gcode"
CHECK = Path(__file__).resolve().parents[2] / "shared" / "tools" / "check_contract.py"


def _traj(path: Path) -> dict[str, np.ndarray]:
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    assert rows[0] == TRAJ_COLUMNS
    a = np.array(rows[1:], dtype=float)
    return {name: a[:, i] for i, name in enumerate(TRAJ_COLUMNS)}


@pytest.fixture(scope="module")
def example_plan(tmp_path_factory):
    out = tmp_path_factory.mktemp("plan")
    rc = main(["-q", "plan", str(EXAMPLE), "-o", str(out), "--max-tilt", "40"])
    assert rc == 0
    return out


def test_outputs_keep_the_contract(example_plan):
    if not CHECK.exists():
        pytest.skip("shared/tools/check_contract.py not present")
    r = subprocess.run([sys.executable, str(CHECK), str(example_plan)], capture_output=True,
                       text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "contract ok" in r.stdout
    names = {p.name for p in example_plan.iterdir()}
    assert {"dome_square.csv", "dome_square_traj.csv", "dome_square_report.json",
            "dome_square_report.html"} <= names
    assert "dome_square.mod" in names or "dome_square_main.mod" in names
    assert not [n for n in names if n.endswith(".tmp")]


def test_plan_meets_tilt_reach_and_speed(example_plan):
    t = _traj(example_plan / "dome_square_traj.csv")
    rep = json.loads((example_plan / "dome_square_report.json").read_text())
    assert rep["feasible"] is True
    # tilt never above the limit, measured from the tool quaternion itself
    R = kin.quat_to_matrix(np.stack([t["qw"], t["qx"], t["qy"], t["qz"]], 1))
    ext = t["extrude"] == 1
    tilt = np.degrees(np.arccos(np.clip(-R[:, 2, 2], -1, 1)))
    assert tilt[ext].max() <= 40.0 + 1e-3
    assert np.allclose(tilt, t["tilt"], atol=2e-3)
    # time strictly increasing; v agrees with the positions on steady extrusion segments
    dt = np.diff(t["t"])
    assert (dt > 0).all()
    xyz = np.stack([t["x"], t["y"], t["z"]], 1)
    seg_v = np.linalg.norm(np.diff(xyz, axis=0), axis=1) / dt
    steady = ext[1:] & ext[:-1] & (np.abs(t["v"][1:] - t["v"][:-1]) < 1e-3) & (t["v"][1:] > 5)
    # ... at the layer's top speed: between two slowed short moves (the point reduction's
    # minimum move time) a long segment speeds up and slows down again with equal end speeds
    layer = t["layer"].astype(int)
    top = np.zeros(layer.max() + 1)
    np.maximum.at(top, layer[ext], t["v"][ext])
    steady &= t["v"][1:] >= top[layer[1:]] - 1e-3
    # ... a short move slowed to last the minimum (20 ms) dips in its middle from the speed its
    # ends share: its mean speed is its length over 20 ms, below that
    dipped = steady & (np.abs(dt - 0.02) < 2e-6) & (seg_v < t["v"][1:] * 0.99)
    assert dipped.any() and (dt[dipped] >= 0.02 - 1e-6).all()
    steady &= ~dipped
    assert steady.sum() > 1000
    assert np.allclose(seg_v[steady], t["v"][1:][steady], rtol=0.01, atol=0.01)
    # joints: inside the limits with the margin, |q5| above the wrist margin while extruding
    robot = kin.load_robot(rep["cell"]["robot"])
    q = np.radians(np.stack([t[f"q{k}"] for k in range(1, 7)], 1))
    margin = np.radians(5.0) - 1e-6
    assert (q[ext] >= robot.lower_rad + margin).all() and (q[ext] <= robot.upper_rad - margin).all()
    assert np.abs(np.degrees(q[ext, 4])).min() >= 10.0 - 1e-6
    # joint speeds from finite differences never exceed the limits (CSV has 4 decimals in deg)
    qd = np.abs(np.diff(q, axis=0)) / dt[:, None]
    assert (qd <= robot.vel_rad_s * 1.02 + np.radians(2e-4) / dt[:, None]).all()


def test_joints_realise_the_poses(example_plan):
    """FK(q) * tool = wobj * pose for every row: the report's cell frames and the CSV agree."""
    t = _traj(example_plan / "dome_square_traj.csv")
    rep = json.loads((example_plan / "dome_square_report.json").read_text())
    cell = rep["cell"]

    def pose(p):
        return kin.pose_matrix(np.array(p["position_mm"]) * 1e-3, np.array(p["quaternion_wxyz"]))

    wobj, tool = pose(cell["wobj"]), pose(cell["tool"])
    robot = kin.load_robot(cell["robot"])
    q = np.radians(np.stack([t[f"q{k}"] for k in range(1, 7)], 1))
    lhs = kin.fk(robot, q) @ tool
    rhs = wobj @ kin.pose_matrix(np.stack([t["x"], t["y"], t["z"]], 1) * 1e-3,
                                 np.stack([t["qw"], t["qx"], t["qy"], t["qz"]], 1))
    pos_err_mm = np.linalg.norm(lhs[:, :3, 3] - rhs[:, :3, 3], axis=1) * 1e3
    # the CSV rounds joints to 1e-4 deg: ~2 m of reach makes that a few microns
    assert pos_err_mm.max() < 0.02
    cos = (np.einsum("nij,nij->n", lhs[:, :3, :3], rhs[:, :3, :3]) - 1) / 2
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))).max() < 0.01


def test_same_input_same_bytes(example_plan, tmp_path):
    assert main(["-q", "plan", str(EXAMPLE), "-o", str(tmp_path)]) == 0
    for p in example_plan.iterdir():
        assert (tmp_path / p.name).read_bytes() == p.read_bytes(), p.name


def test_infeasible_placement_exits_3_with_report_and_no_rapid(tmp_path, capsys):
    rc = main(["-q", "plan", str(EXAMPLE), "-o", str(tmp_path), "--place", "3000,0"])
    assert rc == 3
    err = capsys.readouterr().err
    assert "cannot be reached" in err and "mm: out of reach" in err
    assert not list(tmp_path.glob("*.mod"))
    rep = json.loads((tmp_path / "dome_square_report.json").read_text())
    assert rep["feasible"] is False
    pts = rep["unreachable"]["points"]
    assert rep["unreachable"]["count"] > 0 and pts
    assert {"index", "layer", "xyz_mm", "reason"} <= set(pts[0])
    assert pts[0]["reason"] == "out of reach"
    assert (tmp_path / "dome_square_report.html").exists()


@pytest.mark.parametrize("args, message", [
    (["--max-tilt", "120"], "--max-tilt"),
    (["--place", "nowhere"], "--place"),
    (["--robot", "irb9999"], "irb9999"),
    (["--extruder", "laser"], "extruder"),
])
def test_bad_options_exit_2_one_line(tmp_path, capsys, args, message):
    rc = main(["plan", str(EXAMPLE), "-o", str(tmp_path / "out")] + args)
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("nps: error:") and message in err[0]
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


def test_bad_gcode_exits_2_and_writes_nothing(tmp_path, capsys):
    bad = tmp_path / "bad.gcode"
    bad.write_text("G21\nG90\nG1 X1.2.3 Y4 E1\n")
    rc = main(["plan", str(bad), "-o", str(tmp_path / "out")])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{bad}:3:" in err[0]
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


def test_console_script_runs(tmp_path):
    exe = Path(sys.executable).with_name("nps")
    if not exe.exists():
        pytest.skip("console script not installed beside this interpreter")
    r = subprocess.run([str(exe), "--version"], capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.startswith("nps ")


@pytest.mark.parametrize("name", ["fork-nonplanar/wing.gcode", "fork-nonplanar/dome_box.gcode",
                                  "public/wing_test_rel_ext.gcode"])
def test_shared_nonplanar_parts_plan_feasibly(tmp_path, name):
    """Orientation and timing on the shared parts (collision checks: test_collision.py; with
    them the wings' steep noses next to the bed are infeasible at 1 mm, README)."""
    src = DATA / name
    if not src.exists():
        pytest.skip(f"{src} not present")
    assert main(["-q", "plan", str(src), "-o", str(tmp_path), "--no-collision"]) == 0
    rep = json.loads((tmp_path / f"{src.stem}_report.json").read_text())
    m = rep["metrics"]["orient"]
    assert rep["feasible"] and m["branch_changes_in_runs"] == 0
    assert m["tilt_max_deg"] <= 40.0 + 1e-6
    assert min(m["joint_margin_min_deg"]) >= 5.0 and m["q5_min_abs_deg"] >= 10.0
    assert m["deviation_mean_deg"] <= 1.0 and m["deviation_p95_deg"] <= 3.0
    # the robot never comes to a standstill in the middle of a bead: between two extruding rows
    # the TCP moves (1 mm/s is 2-5 % of these feeds)
    t = _traj(tmp_path / f"{src.stem}_traj.csv")
    ext = t["extrude"] == 1
    inner = ext[1:-1] & ext[:-2] & ext[2:]
    assert inner.sum() > 5000 and t["v"][1:-1][inner].min() >= 1.0


def test_rapid_program_replays_the_trajectory(example_plan):
    """Read the written program back, run it, and compare every move with PART_traj.csv."""
    from planner.rapid_read import read_program
    rep = json.loads((example_plan / "dome_square_report.json").read_text())
    reading = read_program(example_plan, signals=("AO_ExtruderSpeed", "DO_ExtruderOn"),
                           ao_signal="AO_ExtruderSpeed")
    assert reading.problems == []
    mv = reading.moves
    t = _traj(example_plan / "dome_square_traj.csv")
    assert len(mv) == len(t["t"])                      # one move per executed target
    cart = np.isfinite(mv.xyz_mm[:, 0])
    xyz = np.stack([t["x"], t["y"], t["z"]], 1)
    assert np.abs(mv.xyz_mm[cart] - xyz[cart]).max() <= 0.005
    quat = np.stack([t["qw"], t["qx"], t["qy"], t["qz"]], 1)
    a = mv.quat_wxyz[cart] / np.linalg.norm(mv.quat_wxyz[cart], axis=1, keepdims=True)
    b = quat[cart] / np.linalg.norm(quat[cart], axis=1, keepdims=True)
    b *= np.sign(np.einsum("ij,ij->i", a, b))[:, None]
    # rotation angle between the two, from the chord (arccos of a dot is ill-conditioned near 1)
    angle = 4 * np.arcsin(np.clip(np.linalg.norm(a - b, axis=1) / 2, 0, 1))
    assert np.degrees(angle).max() <= 0.01
    robot = kin.load_robot(rep["cell"]["robot"])
    q = np.radians(np.stack([t[f"q{k}"] for k in range(1, 7)], 1))
    # a joint within 0.01 deg of a quadrant boundary (q1 = 0 on the robot's x axis, q6 = 0 at
    # spin 0) carries its neighbours' quadrant (and runs under ConfL \Off); anywhere else they
    # agree
    differ = (mv.conf[cart] != kin.confdata(robot, q[cart]))[:, :3]
    quad = np.degrees(q[cart][:, [0, 3, 5]])
    on_edge = np.abs(quad - 90.0 * np.round(quad / 90.0)) <= 0.01 + 1e-4
    assert not (differ & ~on_edge).any()
    assert (mv.conf[cart][:, 3] == kin.confdata(robot, q[cart])[:, 3]).all()
    ext = t["extrude"] == 1
    planned = np.diff(t["t"])[ext[1:]].sum()
    assert abs(np.nansum(mv.t_s[ext]) - planned) <= 1e-3 * planned
    # the moves and the waits at standstill (the G-code's retract / prime) take the cycle time
    waits = mv.instr == "WaitTime"
    assert waits.sum() > 0 and np.all(mv.zone[np.flatnonzero(waits) - 1] == "fine")
    assert abs(np.nansum(mv.t_s) - rep["metrics"]["cycle_time_s"]) <= 1e-4
    acts = rep["metrics"]["extruder_actions"]
    assert acts["retracts"] == int((mv.ao[waits] < 0).sum()) > 0
    assert acts["primes"] == int((mv.ao[waits] > 0).sum()) > 0
    assert abs(acts["standstill_s"] - mv.t_s[waits].sum()) <= 1e-4
    modules = sorted(p.name for p in example_plan.glob("*.mod"))
    for name in modules:
        assert len((example_plan / name).read_text().splitlines()) <= 20000


def test_fork_z_drop_bug_is_refused_then_repaired(tmp_path, capsys):
    """The fork's seam-aligned file sends 10 moves of two planar layers to Z 0: the nozzle would
    dive through the part. Planning stops with the line; --fix-z-drops repairs and plans."""
    src = DATA / "fork-nonplanar" / "quirks" / "ring_dome_seam-aligned_zdrop.gcode"
    if not src.exists():
        pytest.skip(f"{src} not present")
    rc = main(["plan", str(src), "-o", str(tmp_path / "a")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and f"{src}:29454:" in err[0] and "--fix-z-drops" in err[0]
    assert not (tmp_path / "a").exists()
    assert main(["-q", "plan", str(src), "-o", str(tmp_path / "b"), "--fix-z-drops"]) == 0
    t = _traj(tmp_path / "b" / f"{src.stem}_traj.csv")
    ext = t["extrude"] == 1
    # the repaired planar layers print flat again: no extrusion dives to the bed above layer 0
    assert t["z"][ext & (t["layer"] >= 2)].min() > 0.5
    rep = json.loads((tmp_path / "b" / f"{src.stem}_report.json").read_text())
    assert rep["metrics"]["orient"]["tilt_max_deg"] < 25


def test_travel_never_dips_into_the_printed_part(example_plan):
    """Between runs the controller moves joint-space (MoveAbsJ) from row to row: along that
    motion, FK of the interpolated joints, the nozzle stays above what is printed near it (a
    joint-space move between the lifted points alone dipped 9 mm into the dome)."""
    t = _traj(example_plan / "dome_square_traj.csv")
    rep = json.loads((example_plan / "dome_square_report.json").read_text())
    cell = rep["cell"]

    def pose(p):
        return kin.pose_matrix(np.array(p["position_mm"]) * 1e-3, np.array(p["quaternion_wxyz"]))

    wobj_inv, tool = kin.inv_pose(pose(cell["wobj"])), pose(cell["tool"])
    robot = kin.load_robot(cell["robot"])
    q = np.radians(np.stack([t[f"q{k}"] for k in range(1, 7)], 1))
    xyz = np.stack([t["x"], t["y"], t["z"]], 1)
    ext = t["extrude"] == 1
    trav = np.flatnonzero(~ext)[1:]
    assert trav.size > 250          # travel samples are 5 mm apart (20 ms at the travel speed)
    f = np.linspace(0.0, 1.0, 5)
    qi = (q[trav - 1][:, None, :] * (1 - f)[None, :, None] + q[trav][:, None, :] * f[None, :, None])
    tcp = (wobj_inv @ kin.fk(robot, qi.reshape(-1, 6)) @ tool)[:, :3, 3].reshape(-1, f.size, 3) * 1e3
    worst = np.inf
    for j, i in enumerate(trav):
        done = xyz[:i][ext[:i]]
        if not done.size:
            continue
        for p in tcp[j]:
            near = np.hypot(done[:, 0] - p[0], done[:, 1] - p[1]) <= 0.5
            if near.any():
                worst = min(worst, p[2] - done[near, 2].max())
    # within half a mm the printed surface of a 30 deg slope rises 0.3 mm: the nozzle lowering
    # onto a run start beside a higher neighbour is that much "below" it, never more
    assert worst >= -0.3
    # the lifted crossings stand the clearance above the part
    assert rep["options"]["lift_mm"] == 2.0


def test_one_segment_file_plans_and_deposits_its_filament(tmp_path):
    from planner.pipeline import plan_gcode
    g = tmp_path / "one.gcode"
    g.write_text("; generated by Slic3r 1.3.0\nG21\nG90\nM82\nG92 E0\n"
                 "G1 Z0.300 F7800.000 ; move to next layer (0)\n"
                 "G1 X100 Y100 F7800 ; move to first perimeter point\n"
                 "G1 X120 Y100 E1.0 F1800 ; perimeter\n")
    assert main(["-q", "plan", str(g), "-o", str(tmp_path / "out")]) == 0
    res = plan_gcode(g)
    tr = res.trajectory
    pushed = tr.e_rate_mm_s[1:] * np.diff(tr.t_s)
    deposited = float(np.sum(pushed[tr.extrude[1:]]))
    assert deposited == pytest.approx(1.0, rel=1e-6)
    # the depart pulls the filament back by the retract amount, nothing else moves it
    assert float(np.sum(pushed[~tr.extrude[1:]])) == pytest.approx(-1.0, rel=1e-6)
    # 20 mm at 30 mm/s plus the ramps at 2 m/s^2 (a grid interval at each end), besides the
    # approach from above and the depart upward
    printing = res.timing.cycle_s - res.timing.approach_s - res.timing.depart_s
    assert 20 / 30 < printing < 20 / 30 + 0.1
    assert res.timing.approach_s > 0 and res.timing.depart_s > 0


@pytest.mark.parametrize("args, message", [
    (["--lift", "nan"], "--lift"), (["--lift", "inf"], "--lift"), (["--lift", "-1"], "--lift"),
    (["--speed", "inf"], "--speed"), (["--speed", "0"], "--speed"),
    (["--speed-scale", "nan"], "--speed-scale"), (["--speed-scale", "inf"], "--speed-scale"),
    (["--tcp-acc", "inf"], "--tcp-acc"), (["--tcp-acc", "0"], "--tcp-acc"),
    (["--acc-scale", "0"], "--acc-scale"), (["--acc-scale", "nan"], "--acc-scale"),
    (["--vel-scale", "nan"], "--vel-scale"), (["--vel-scale", "1.5"], "--vel-scale"),
])
def test_bad_timing_options_exit_2_one_line(tmp_path, capsys, args, message):
    rc = main(["plan", str(EXAMPLE), "-o", str(tmp_path / "out")] + args)
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("nps: error:") and message in err[0]
    assert not (tmp_path / "out").exists()


def test_acc_scale_gives_the_robot_its_real_accelerations(tmp_path):
    """A lab that measured its robot sets the axis accelerations with one flag: the report
    states them, the joints stay within them, and a sharper-cornered plan holds its feed more."""
    src = DATA / "stock-slic3r" / "wing.gcode"
    if not src.exists():
        pytest.skip(f"{src} not present")
    out = {}
    for scale in (1.0, 2.0):
        d = tmp_path / f"x{scale:g}"
        assert main(["-q", "plan", str(src), "-o", str(d), "--no-rapid", "--acc-scale", str(scale)]) == 0
        out[scale] = json.loads((d / "wing_report.json").read_text())
    acc1 = np.array(out[1.0]["limits"]["joint_acc_deg_s2"])
    acc2 = np.array(out[2.0]["limits"]["joint_acc_deg_s2"])
    assert np.allclose(acc2, 2 * acc1)
    f1 = out[1.0]["metrics"]["timing"]["speed_within_2pct_fraction"]
    f2 = out[2.0]["metrics"]["timing"]["speed_within_2pct_fraction"]
    # (by less than before the point reduction: the short moves it slows to 20 ms are bound by
    # that, not by the accelerations)
    assert f2 >= f1 + 0.002
    assert out[2.0]["metrics"]["timing"]["cycle_s"] < out[1.0]["metrics"]["timing"]["cycle_s"]


def test_zero_feed_is_an_error_at_its_gcode_line(tmp_path, capsys):
    g = tmp_path / "f0.gcode"
    g.write_text("G21\nG90\nM82\nG92 E0\nG1 Z0.3 F7800\nG1 X100 Y100\nG1 X120 Y100 E1 F0\n")
    rc = main(["plan", str(g), "-o", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith(f"nps: error: {g}:7:") and "feed" in err[0]
    assert main(["-q", "plan", str(g), "-o", str(tmp_path / "out"), "--speed", "20"]) == 0


def test_unplannable_travel_exits_3_with_report_and_no_rapid(tmp_path, capsys, monkeypatch):
    """When the timing stage finds a travel it cannot plan, the user gets what an unreachable
    point gives: exit 3, the report saying why, the CSVs, no RAPID."""
    import planner.pipeline as pipeline
    from planner.errors import InfeasiblePlan

    def refuse(*a, **k):
        raise InfeasiblePlan("1 travels have no safe path (test)")

    monkeypatch.setattr(pipeline, "time_trajectory", refuse)
    rc = main(["plan", str(EXAMPLE), "-o", str(tmp_path)])
    err = capsys.readouterr().err
    assert rc == 3 and "no safe path (test)" in err
    assert not list(tmp_path.glob("*.mod"))
    rep = json.loads((tmp_path / "dome_square_report.json").read_text())
    assert rep["feasible"] is False
    assert any("no safe path (test)" in w for w in rep["warnings"])
    assert (tmp_path / "dome_square_traj.csv").exists()


def test_extrusion_never_runs_faster_than_its_feed():
    """A bead is laid at the G-code's feed or slower (the extruder follows), never faster: also
    where a run is flown into a short travel with a higher feed (the shared corner blend)."""
    from planner.pipeline import plan_gcode
    src = DATA / "fork-nonplanar" / "dome_box.gcode"
    res = plan_gcode(src if src.exists() else EXAMPLE)
    tr = res.trajectory
    assert res.timing.chained_travels > 0
    seg = np.linalg.norm(np.diff(tr.xyz_m, axis=0), axis=1)
    mean_v = seg / np.diff(tr.t_s)
    ext = tr.extrude[1:]
    assert (mean_v[ext] <= tr.feed_m_s[1:][ext] * 1.02).all()
    # a move slowed to the minimum may enter and leave faster than its mean (feed_end_m_s),
    # never faster than the G-code's feed of the line it ends on
    allowed = np.maximum(tr.feed_m_s, tr.feed_end_m_s if tr.feed_end_m_s is not None else 0.0)
    assert (tr.v_m_s[tr.extrude] <= allowed[tr.extrude] * 1.02).all()
    gcode = res.toolpath.feed_mm_s[tr.source_row[tr.extrude]] * 1e-3
    assert (allowed[tr.extrude] <= gcode * (1 + 1e-9)).all()
    assert res.timing.max_overspeed <= 0.02


def test_stale_program_goes_when_a_new_plan_is_infeasible(tmp_path):
    """A folder never keeps a RAPID program that does not match its report; other files stay."""
    assert main(["-q", "plan", str(EXAMPLE), "-o", str(tmp_path), "--max-lines", "100000"]) == 0
    assert (tmp_path / "dome_square.mod").exists()
    other = tmp_path / "dome_square_notes.mod"
    other.write_text("MODULE notes\nENDMODULE\n")
    assert main(["-q", "plan", str(EXAMPLE), "-o", str(tmp_path), "--place", "3000,0"]) == 3
    assert not (tmp_path / "dome_square.mod").exists()
    assert other.exists()


def test_straight_spiral_vase_plans_with_the_nozzle_upright(tmp_path):
    """A continuous spiral vase written as one layer (a script's output): the nozzle builds the
    wall from above, it does not lie against the wall it prints."""
    g = tmp_path / "vase.gcode"
    assert main(["-q", "example", str(g), "--vase", "straight", "--vase-layers", "one"]) == 0
    out = tmp_path / "vase_nps"
    assert main(["-q", "plan", str(g), "-o", str(out), "--max-tilt", "40"]) == 0
    pts = np.loadtxt(out / "vase.csv", delimiter=",", skiprows=1)
    wall = pts[:, 2] > 1.5                        # above the 0.9 mm solid bottom
    assert wall.sum() > 10000
    n_tilt = np.degrees(np.arccos(np.clip(pts[wall, 5], -1, 1)))
    assert n_tilt.max() < 1.0
    t = _traj(out / "vase_traj.csv")
    ext = t["extrude"] == 1
    R = kin.quat_to_matrix(np.stack([t["qw"], t["qx"], t["qy"], t["qz"]], 1))
    tilt = np.degrees(np.arccos(np.clip(-R[ext, 2, 2], -1, 1)))
    assert tilt.max() < 1.0 and np.allclose(tilt, t["tilt"][ext], atol=0.01)
