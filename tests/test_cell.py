"""Cells and tools: loading, errors with file and line, and the default cell's workspace."""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from planner import kinematics as kin
from planner.cell import (DEFAULT_CELL, load_cell, load_tool, list_cells, list_robots, list_tools,
                          reach, rpy_to_quat, tool_rotations)
from planner.errors import InputError

SPINS = np.radians(np.arange(0, 360, 10))


def _axis_angle_deg(a, b):
    return math.degrees(math.acos(np.clip(np.dot(a, b), -1, 1)))


def test_listings_and_default_cell():
    assert DEFAULT_CELL in list_cells()
    assert {"nozzle_straight", "nozzle_angled30"} <= set(list_tools())
    assert "irb4600_60_205" in list_robots()
    cell = load_cell()
    assert cell.name == DEFAULT_CELL
    assert cell.robot.name == "irb4600_60_205"
    assert cell.tool.name == "nozzle_angled30"
    assert cell.extruder_ao and cell.extruder_do
    assert cell.vel_scale == 1.0
    np.testing.assert_allclose(cell.vel_rad_s, cell.robot.vel_rad_s)
    np.testing.assert_allclose(cell.robot.acc_rad_s2, cell.acc_rad_s2)
    np.testing.assert_allclose(cell.wobj[:3, :3], np.eye(3))
    assert 1.3 <= cell.wobj[0, 3] <= 1.7
    np.testing.assert_allclose(cell.base, np.eye(4))


def test_tools():
    straight = load_tool("nozzle_straight")
    angled = load_tool("nozzle_angled30")
    for t in (straight, angled):
        R = t.tcp[:3, :3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
        assert t.mass_kg > 0 and t.cog_m.shape == (3,)
        assert 0.1 < np.linalg.norm(t.tcp[:3, 3]) < 0.3       # tip 100..300 mm from the flange
    assert _axis_angle_deg(straight.tcp[:3, 2], [0, 0, 1]) == pytest.approx(0, abs=1e-6)
    np.testing.assert_allclose(straight.tcp[:2, 3], 0)
    assert _axis_angle_deg(angled.tcp[:3, 2], [0, 0, 1]) == pytest.approx(30, abs=1e-6)
    # the tip lies on the nozzle axis drawn from the bracket point on the flange axis
    tip = angled.tcp[:3, 3]
    off = tip - np.dot(tip - [0, 0, 0.06], angled.tcp[:3, 2]) * angled.tcp[:3, 2]
    np.testing.assert_allclose(off, [0, 0, 0.06], atol=1e-9)


def test_overrides_and_other_cell():
    cell = load_cell(None, robot="irb2600", tool="nozzle_straight")
    assert cell.robot.name == "irb2600_12_185" and cell.tool.name == "nozzle_straight"
    np.testing.assert_allclose(cell.acc_rad_s2, kin.load_robot("irb2600").acc_rad_s2)
    straight = load_cell("irb4600_straight")
    assert straight.tool.name == "nozzle_straight"
    with pytest.raises(InputError, match="unknown cell 'nope'.*irb4600_angled"):
        load_cell("nope")
    with pytest.raises(InputError, match="unknown robot"):
        load_cell(None, robot="nope")


def _write(tmp_path, text, name="cell.toml"):
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return str(p)


GOOD = """\
name = "test"
robot = "irb1200"
tool = "mytool.toml"

[wobj]
position_mm = [400.0, 0.0, 100.0]
rpy_deg = [0.0, 0.0, 90.0]

[motion]
vel_scale = 0.5
acc_deg_s2 = [100, 100, 100, 200, 200, 300]

[signals]
extruder_ao = "AO_Feed"
extruder_do = "DO_On"
"""

TOOL = """\
name = "mytool"
mass_kg = 1.0
cog_mm = [0, 0, 50]
[tcp]
position_mm = [0, 0, 120]
quaternion_wxyz = [1, 0, 0, 0]
"""


def test_cell_from_path_with_relative_tool(tmp_path):
    _write(tmp_path, TOOL, "mytool.toml")
    cell = load_cell(_write(tmp_path, GOOD))
    assert cell.robot.name == "irb1200_5_90" and cell.tool.name == "mytool"
    np.testing.assert_allclose(cell.wobj[:3, 3], [0.4, 0, 0.1])
    np.testing.assert_allclose(cell.wobj[:3, 0], [0, 1, 0], atol=1e-12)   # yaw 90 deg
    np.testing.assert_allclose(np.degrees(cell.acc_rad_s2), [100, 100, 100, 200, 200, 300])
    np.testing.assert_allclose(cell.robot.acc_rad_s2, cell.acc_rad_s2)
    np.testing.assert_allclose(cell.vel_rad_s, 0.5 * cell.robot.vel_rad_s)
    np.testing.assert_allclose(cell.tool.tcp[:3, 3], [0, 0, 0.12])


@pytest.mark.parametrize("edit, message, line", [
    (("vel_scale = 0.5", "vel_scale = 0.5 0.3"), "bad TOML", 10),
    (("vel_scale = 0.5", "vel_scale = 2"), "vel_scale must be in", 10),
    (("vel_scale = 0.5", "velscale = 0.5"), "unknown key 'velscale'", 10),
    (('robot = "irb1200"', 'robot = "abc"'), "unknown robot 'abc'", 2),
    (("rpy_deg = [0.0, 0.0, 90.0]", "quaternion_wxyz = [1, 0, 0.1, 0]"), "not unit", 7),
    (("rpy_deg = [0.0, 0.0, 90.0]", "rpy_deg = [0.0, 90.0]"), "list of 3 numbers", 7),
    (('extruder_do = "DO_On"', 'extruder_do = "1bad name"'), "RAPID identifier", 15),
    (('extruder_do = "DO_On"', ''), "missing signal 'extruder_do'", 13),
    (('tool = "mytool.toml"', 'tool = "missing.toml"'), "cannot read tool file", None),
])
def test_bad_cell_files(tmp_path, edit, message, line):
    _write(tmp_path, TOOL, "mytool.toml")
    path = _write(tmp_path, GOOD.replace(*edit))
    with pytest.raises(InputError, match=message) as e:
        load_cell(path)
    if line is not None:
        assert e.value.path == path and e.value.line == line, str(e.value)


def test_bad_tool_file_and_missing_cell_file(tmp_path):
    bad = _write(tmp_path, TOOL.replace("mass_kg = 1.0", "mass_kg = \"heavy\""), "t.toml")
    with pytest.raises(InputError, match="mass_kg") as e:
        load_tool(bad)
    assert e.value.line == 2
    with pytest.raises(InputError, match="cannot read cell file"):
        load_cell(str(tmp_path / "absent.toml"))


def test_rpy_matches_quaternion():
    rpy = np.radians([10.0, -20.0, 30.0])
    R = kin.quat_to_matrix(rpy_to_quat(rpy))
    from scipy.spatial.transform import Rotation
    np.testing.assert_allclose(R, Rotation.from_euler("xyz", rpy).as_matrix(), atol=1e-12)


def test_tool_rotations():
    rng = np.random.default_rng(0)
    axis = rng.normal(size=(50, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    axis[0] = [1, 0, 0]
    R = tool_rotations(axis, SPINS)
    assert R.shape == (50, len(SPINS), 3, 3)
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2),
                               np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1, atol=1e-12)
    np.testing.assert_allclose(R[..., 2], np.broadcast_to(axis[:, None], R[..., 2].shape))
    # spin k is a rotation of spin 0 about the tool axis by SPINS[k]
    c = np.einsum("nki,ni->nk", R[..., 0], R[:, 0, :, 0])
    np.testing.assert_allclose(c, np.broadcast_to(np.cos(SPINS), c.shape), atol=1e-12)


# ---- the default cell's workspace -----------------------------------------------------------

def _workspace_samples(n, seed=0, tilt_max_deg=40.0):
    """TCP targets in the 300 x 300 x 150 mm box on the bed and nozzle directions in the 40 deg
    cone about -wobj z: uniform samples plus every corner with the cone's rim and its axis."""
    rng = np.random.default_rng(seed)
    lo, hi = np.array([-0.15, -0.15, 0.0]), np.array([0.15, 0.15, 0.15])
    tmax = math.radians(tilt_max_deg)
    p = rng.uniform(lo, hi, (n, 3))
    tilt = np.arccos(rng.uniform(math.cos(tmax), 1.0, n))     # uniform over the cone's area
    az = rng.uniform(0, 2 * math.pi, n)
    corners = np.array(np.meshgrid(*zip(lo, hi), indexing="ij")).reshape(3, -1).T
    rim = np.radians(np.arange(0, 360, 30))
    p = np.vstack([p, np.repeat(corners, len(rim) + 1, axis=0)])
    tilt = np.concatenate([tilt, np.tile(np.r_[np.full(len(rim), tmax), 0.0], len(corners))])
    az = np.concatenate([az, np.tile(np.r_[rim, 0.0], len(corners))])
    d = np.column_stack([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), -np.cos(tilt)])
    return p, d, tilt


def test_default_cell_reaches_the_print_volume():
    """Every target of the box, nozzle anywhere in the 40 deg cone, best spin of a 10 deg sweep:
    >= 5 deg from every joint limit and |q5| >= 10 deg, with room to spare."""
    cell = load_cell()
    p, d, tilt = _workspace_samples(3000)
    assert math.degrees(tilt.max()) == pytest.approx(40)
    r = reach(cell, p, d, SPINS, joint_margin_rad=math.radians(5), wrist_min_rad=math.radians(10))
    worst_limit = math.degrees(np.min(r.limit_rad))
    worst_wrist = math.degrees(np.min(r.wrist_rad))
    print(f"\ndefault cell over {len(p)} targets: worst joint-limit margin {worst_limit:.1f} deg, "
          f"worst |q5| {worst_wrist:.1f} deg, worst spare {math.degrees(r.score_rad.min()):.1f} "
          f"deg, branches used {np.unique(r.branch).tolist()}")
    assert np.all(np.isfinite(r.q_rad))
    assert worst_limit >= 5 and worst_wrist >= 10
    assert math.degrees(r.score_rad.min()) >= 15        # room to spare
    # the chosen solutions really put the TCP on the target with the wanted axis
    T = kin.fk(cell.robot, r.q_rad) @ cell.tool.tcp
    target = np.linalg.inv(cell.wobj) @ T
    np.testing.assert_allclose(target[:, :3, 3], p, atol=1e-9)
    np.testing.assert_allclose(target[:, :3, 2], d, atol=1e-9)
    assert np.all(r.q_rad >= cell.robot.lower_rad) and np.all(r.q_rad <= cell.robot.upper_rad)


def test_straight_nozzle_cannot_avoid_the_wrist_singularity():
    """Why the default tool is angled: with the nozzle on the flange axis spin cannot move q5,
    and somewhere in the same box |q5| falls under 10 deg (REFERENCE.md section 7)."""
    cell = load_cell("irb4600_straight")
    p, d, _ = _workspace_samples(1000, seed=1)
    r = reach(cell, p, d, SPINS, joint_margin_rad=math.radians(5), wrist_min_rad=math.radians(10))
    assert r.score_rad.min() < 0
    # the same targets with the angled nozzle are fine
    ok = reach(replace(cell, tool=load_tool("nozzle_angled30")), p, d, SPINS,
               joint_margin_rad=math.radians(5), wrist_min_rad=math.radians(10))
    assert ok.score_rad.min() > 0


def test_rapid_settings_from_the_cell_file_reach_the_program(tmp_path):
    """ao_scale, the TriggSpeed lags and the load folder come from the cell's [rapid] table."""
    from planner.pipeline import rapid_cell
    from planner.rapid import render_rapid
    from rapid_synth import helix_trajectory
    _write(tmp_path, TOOL, "mytool.toml")
    text = GOOD + '\n[rapid]\nao_scale = 2.5\nscale_lag_s = 0.03\nload_dir = "HOME:/prints"\n'
    cell = load_cell(_write(tmp_path, text))
    assert cell.rapid == {"ao_scale": 2.5, "scale_lag_s": 0.03, "dip_lag_s": 0.0,
                          "load_dir": "HOME:/prints"}
    assert load_cell().rapid["ao_scale"] == 1.0 and load_cell().rapid["load_dir"] == "HOME:"
    rc = rapid_cell(cell)
    assert rc.ao_scale == 2.5
    traj, conf = helix_trajectory(n_runs=3, pts_per_run=40, seed=1)
    files = render_rapid("p", traj, rc, conf, max_lines=120, load_dir=cell.rapid["load_dir"],
                         scale_lag_s=cell.rapid["scale_lag_s"], extruder="triggspeed")
    main = files["p_main.mod"]
    assert 'CONST string nps_dir := "HOME:/prints/";' in main
    assert "TriggSpeed nps_off, 0, 0.030, AO_Feed, 0;" in main
    for bad, msg in (("ao_scale = 0", "ao_scale must be positive"),
                     ("dip_lag_s = -1", "dip_lag_s must be >= 0"),
                     ('load_dir = "A\\"B"', "load_dir must be"),
                     ("speed = 1", "unknown key 'speed'")):
        path = _write(tmp_path, GOOD + "\n[rapid]\n" + bad + "\n", "bad.toml")
        with pytest.raises(InputError, match=msg) as e:
            load_cell(path)
        assert e.value.path == path and e.value.line == GOOD.count("\n") + 3, (bad, str(e.value))
